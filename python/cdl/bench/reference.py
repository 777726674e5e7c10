"""Reference figures of the authors' release (github.com/wangzizhao/CausalDynamicsLearning),
measured once and kept here as data, the one place the benchmarks read them from.

Every figure was measured on this project's machine kind, a 2-core x86-64 CPU (AVX-512F / BW /
DQ / VL, no GPU, 24 GiB), with the release's own code: the environments on one core, training
on two threads (:data:`MACHINE`). The benchmarks
print their ratios against these figures beside the ratios against baselines measured in the same
process; only the latter are independent of the machine a user runs on.
"""

from __future__ import annotations

__all__ = [
    "MACHINE",
    "RELEASE_CHEMICAL_STEPS_PER_S",
    "RELEASE_PHYSICAL_STEPS_PER_S",
    "RELEASE_UPDATES_PER_S",
]

MACHINE = "a 2-core x86-64 CPU (AVX-512F/BW/DQ/VL), no GPU, 24 GiB"
"""Where the release's figures were measured."""

RELEASE_UPDATES_PER_S = 3.1
"""CDL training updates/s of the release on chemical collider10 (batch 64, [64, 64] extractors,
H = 2, one env step and the periodic CMI evaluation per update; 2 threads)."""

RELEASE_CHEMICAL_STEPS_PER_S: dict[str, float] = {
    "full": 911.0,
    "chain": 860.0,
    "collider": 2592.0,
}
"""Steps/s of the release's Python chemical env (10 objects, resets included; one core) by
graph."""

RELEASE_PHYSICAL_STEPS_PER_S = 29_000.0
"""Steps/s of the release's Python physical env (5 objects, resets included; one core)."""
