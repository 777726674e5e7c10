"""The job runner of every grid (``cdl reproduce``, its task grid, the policy comparison):
each job in this process, or each as a Ray task of one CPU. It imports nothing of cdl, so any
grid module can use it."""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable, Sequence
from typing import Any

RAY_MISSING = (
    "cdl reproduce runs its grid on Ray: install the ray extra (pip install "
    "'causal-dynamics-learning[ray]', or '.[ray]' from the source tree), or pass --serial"
)

RAY_JOB_OPTIONS: dict[str, Any] = {
    "num_cpus": 1,
    "max_retries": 0,
    # One CPU per job, so one Rust thread too: rayon's pool and the fused passes' spinning
    # team would otherwise take every core in each worker process and contend.
    "runtime_env": {"env_vars": {"RAYON_NUM_THREADS": "1"}},
}
"""``ray.remote`` options of a grid job."""


def require_ray() -> None:
    """``RuntimeError`` (:data:`RAY_MISSING`) unless Ray can be imported; checked before the
    grid collects anything."""
    if importlib.util.find_spec("ray") is None:
        raise RuntimeError(RAY_MISSING)


def run_parallel(
    function: Callable[[Any], Any],
    jobs: Sequence[Any],
    *,
    serial: bool,
    address: str | None = None,
    num_cpus: int | None = None,
) -> list[str]:
    """Call ``function(job)`` for every job (each job has a ``label``): in this process with
    ``serial``, else as Ray tasks of one CPU each. A failing job is reported and the others go
    on; returns the failures. ``function`` may return a dict with ``wall_time_s``, which the
    progress line shows."""
    failures: list[str] = []

    def report(n: int, job: Any, info: Any, error: Exception | None) -> None:
        if error is None:
            took = info.get("wall_time_s") if isinstance(info, dict) else None
            tail = f" in {took:.0f} s" if took is not None else ""
            print(f"[{n}/{len(jobs)}] {job.label} done{tail}", flush=True)
        else:
            failures.append(f"{job.label}: {type(error).__name__}: {error}")
            print(f"[{n}/{len(jobs)}] {job.label} FAILED: {failures[-1]}", flush=True)

    if not jobs:
        return failures
    if serial:
        for n, job in enumerate(jobs, 1):
            try:
                report(n, job, function(job), None)
            except Exception as exc:
                report(n, job, None, exc)
        return failures
    require_ray()
    import ray

    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(
            num_cpus=num_cpus or os.cpu_count() or 1, include_dashboard=False, log_to_driver=False
        )
    try:
        remote = ray.remote(**RAY_JOB_OPTIONS)(function)
        pending = {remote.remote(job): job for job in jobs}
        count = 0
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            job = pending.pop(done[0])
            count += 1
            try:
                report(count, job, ray.get(done[0]), None)
            except Exception as exc:
                report(count, job, None, exc)
    finally:
        ray.shutdown()
    return failures
