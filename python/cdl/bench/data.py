"""``cdl bench data [N ...]``: sampling training segments from a dataset in memory vs packed
(memory-mapped, :mod:`cdl.data.mapped`), at each size ``N`` (default 1M and 30M transitions).

For each size a synthetic dataset directory is written the way collection writes one (chunks of
100,000 rows; 23 continuous variables and a 4-d continuous action, the manipulation layout;
episodes of 250 steps), then packed. Two fresh subprocesses each open it, one way each, split
it 90 / 10 by episode and draw batches of 32 three-step segments (the paper's training batch)
for a few seconds. They report the time to open and split, the batches per second, the
private memory the dataset takes (``RssAnon`` after sampling minus ``RssAnon`` after the imports
of torch and cdl), the file pages mapped at the end (``RssFile``: for the packed form, the
dataset's pages the batches touched, which the kernel may evict at any time) and the process's
peak resident memory (``VmHWM``, imports and mapped file pages included; loading in memory
concatenates the chunks, so its peak holds the data about twice). The ratios are packed / in memory,
measured in the same run. Linux only (``/proc/self/status``). The files go to a temporary
directory, removed afterwards.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["run", "write_synthetic"]

D, ACTION, EPISODE = 23, 4, 250
CHUNK = 100_000

_MEASURE = """
import json, sys, time
from pathlib import Path
import numpy as np
mode, path, seconds = sys.argv[1], Path(sys.argv[2]), float(sys.argv[3])
from cdl.data import SegmentSampler, TransitionDataset
from cdl.data.mapped import MappedSegmentSampler, MappedTransitions
def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
base = status("RssAnon")
start = time.perf_counter()
if mode == "memory":
    data = TransitionDataset.load(path)
    train, held = data.split(0.1, seed=0)
    sampler = SegmentSampler(train, 3, seed=1)
else:
    data = MappedTransitions(path)
    train, held = data.split(0.1, seed=0)
    sampler = MappedSegmentSampler(train, 3, seed=1)
opened = time.perf_counter() - start
sampler.sample(32)
batches, begin = 0, time.perf_counter()
while time.perf_counter() - begin < seconds:
    for _ in range(100):
        sampler.sample(32)
    batches += 100
rate = batches / (time.perf_counter() - begin)
print(json.dumps({"open_s": opened, "batches_per_s": rate, "anon": status("RssAnon") - base,
                  "file": status("RssFile"), "peak": status("VmHWM")}))
"""


def write_synthetic(out: Path, transitions: int, seed: int = 0) -> None:
    """A dataset directory of ``transitions`` random-walk transitions in the collection format."""
    from cdl.data.dataset import write_chunk, write_spec
    from cdl.spec import ActionSpec, Variable, VariableSpec

    spec = VariableSpec(
        [Variable(f"x{i}", "continuous") for i in range(D)], ActionSpec("continuous", ACTION)
    )
    out.mkdir(parents=True, exist_ok=True)
    write_spec(out, spec, "synthetic", {})
    rng = np.random.default_rng(seed)
    chunks = []
    state = rng.standard_normal(D).astype(np.float32)
    for index, start in enumerate(range(0, transitions, CHUNK)):
        n = min(CHUNK, transitions - start)
        rows = np.arange(start, start + n)
        steps = rng.standard_normal((n, D)).astype(np.float32) * 0.01
        walk = np.cumsum(steps, axis=0) + state
        obs = np.vstack([state[None], walk[:-1]])
        state = walk[-1]
        write_chunk(
            out,
            index,
            obs=obs,
            action=rng.uniform(-1, 1, (n, ACTION)).astype(np.float32),
            next_obs=walk,
            episode=(rows // EPISODE).astype(np.int64),
        )
        chunks.append((f"chunk-{index:06d}.npz", n))
    # Episodes are cut every EPISODE rows; the walk continues across them, which is harmless
    # (a new episode starts where the id changes).
    write_spec(out, spec, "synthetic", {}, chunks=chunks)


def _measure(mode: str, path: Path, seconds: float) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", _MEASURE, mode, str(path), str(seconds)],
        check=True,
        capture_output=True,
        text=True,
    )
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.iterdir() if f.is_file())


def run(args: argparse.Namespace) -> None:
    from cdl.data.mapped import pack

    sizes = [int(float(x)) for x in (args.rest or ["1e6", "3e7"])]
    root = Path(tempfile.mkdtemp(prefix="cdl-bench-data-"))
    seconds = 5.0
    print(
        f"sampling 32 segments of 3 steps per batch, {D} continuous "
        f"variables, {ACTION}-d action, episodes of {EPISODE} steps"
    )
    print(
        "| transitions | on disk: chunks / packed | open + split (s): memory / packed | "
        "batches/s: memory / packed (ratio) | private memory: memory / packed | "
        "mapped file pages: packed | process peak: memory / packed (ratio) |"
    )
    print("| ---: | --- | --- | --- | --- | --- | --- |")
    try:
        for n in sizes:
            src, packed = root / f"src-{n}", root / f"packed-{n}"
            write_synthetic(src, n)
            begin = time.perf_counter()
            pack(src, packed)
            pack_s = time.perf_counter() - begin
            mem = _measure("memory", src, seconds)
            mapped = _measure("mapped", packed, seconds)
            gib = 2**30
            print(
                f"| {n:,} | {_size(src) / gib:.2f} / {_size(packed) / gib:.2f} GiB (packed in "
                f"{pack_s:.0f} s) | {mem['open_s']:.1f} / {mapped['open_s']:.1f} | "
                f"{mem['batches_per_s']:,.0f} / {mapped['batches_per_s']:,.0f} "
                f"({mapped['batches_per_s'] / mem['batches_per_s']:.2f}x) | "
                f"{mem['anon'] / gib:.2f} / {mapped['anon'] / gib:.2f} GiB | "
                f"{mapped['file'] / gib:.2f} GiB | "
                f"{mem['peak'] / gib:.2f} / {mapped['peak'] / gib:.2f} GiB "
                f"({mapped['peak'] / mem['peak']:.2f}x) |",
                flush=True,
            )
            shutil.rmtree(src)
            shutil.rmtree(packed)
    finally:
        shutil.rmtree(root, ignore_errors=True)
