"""``cdl bench kernel``: the fused per-input-linear + masked-max kernel against torch."""

from __future__ import annotations

import argparse

import numpy as np

from cdl.bench.timing import best_time

__all__ = ["run"]


def run(args: argparse.Namespace) -> None:
    """The fused per-input-linear + masked-max kernel at the ``--fast`` training size (chemical
    collider10: 128 samples x 3 variants, 30 outputs, 31 inputs, d_f 64), against the tensor
    formulation (a matmul per input and a running ``torch.maximum``) in the same process."""
    import torch

    from cdl import _core

    rng = np.random.default_rng(0)
    n, j, f = args.steps or 384, 30, 64
    widths = [5, 1, 1] * 10 + [50]  # colour one-hot, x, y per object; the 50-way action
    starts = np.cumsum([0, *widths]).astype(np.int64)
    k, s = int(starts[-1]), len(widths)
    x = np.zeros((n, k), np.float32)
    for slot, width in enumerate(widths):
        cols = starts[slot] + (rng.integers(width, size=n) if width > 1 else np.zeros(n, int))
        x[np.arange(n), cols] = 1.0 if width > 1 else rng.standard_normal(n)
    w = rng.standard_normal((j, k, f)).astype(np.float32)
    b = rng.standard_normal((j, s, f)).astype(np.float32)
    mask = rng.random((n, j, s)) < 0.97
    mask[:, :, 0] = True
    _, arg = _core.max_features_forward(x, w, b, starts, mask)
    grad = rng.standard_normal((j, n, f)).astype(np.float32)
    wanted = np.array([width != 50 for width in widths])

    xt, wt, bt = torch.from_numpy(x), torch.from_numpy(w), torch.from_numpy(b)
    keep = torch.from_numpy(mask).permute(1, 0, 2)  # [J, N, S]

    def tensor_forward() -> None:
        out = torch.full((j, n, f), float("-inf"))
        for slot in range(s):
            lo, hi = int(starts[slot]), int(starts[slot + 1])
            feat = torch.matmul(xt[:, lo:hi], wt[:, lo:hi]) + bt[:, slot : slot + 1]
            feat = feat.masked_fill(~keep[:, :, slot : slot + 1], float("-inf"))
            out = torch.maximum(out, feat)

    rows = [
        ("tensor formulation, forward", best_time(tensor_forward)),
        ("fused forward", best_time(lambda: _core.max_features_forward(x, w, b, starts, mask))),
        (
            "fused top-2 forward (CMI)",
            best_time(lambda: _core.max_features_top2(x, w, b, starts, mask)),
        ),
        (
            "fused backward, input gradient",
            best_time(lambda: _core.max_features_backward(x, w, starts, arg, grad, wanted)),
        ),
        (
            "fused backward, weights only",
            best_time(
                lambda: _core.max_features_backward(
                    x, w, starts, arg, grad, np.zeros(s, dtype=bool)
                )
            ),
        ),
    ]
    base = rows[0][1]
    print(
        f"fused kernel, N = {n}, J = {j}, S = {s}, F = {f}; torch threads {torch.get_num_threads()}"
    )
    print(f"{'pass':<34} {'ms':>8} {'vs tensor forward':>18}")
    for name, t in rows:
        print(f"{name:<34} {1e3 * t:>8.3f} {base / t:>17.1f}x")

    # CMI's input: all S + 1 pooled variants of one held-out batch (128, the --fast size).
    m = 128
    xm, full = x[:m], np.ones((m, j, s), dtype=bool)

    def top2_then_torch() -> None:
        top_n, arg_n, second_n = _core.max_features_top2(xm, w, b, starts, full)
        top, second = (torch.from_numpy(t).transpose(1, 2)[None] for t in (top_n, second_n))
        arg_t = torch.from_numpy(arg_n).transpose(1, 2)[None]
        ids = torch.arange(s).view(s, 1, 1, 1)
        rest = torch.where(arg_t == ids, second, top).permute(1, 2, 0, 3).reshape(j, f, -1)
        torch.cat([top[0], rest], dim=2)

    cmi_rows = [
        ("top-2 kernel, then torch where/cat", best_time(top2_then_torch)),
        ("fused dropped variants", best_time(lambda: _core.max_features_dropped(xm, w, b, starts))),
    ]
    print(f"\nCMI input, all {s + 1} variants of N = {m} samples")
    for name, t in cmi_rows:
        print(f"{name:<34} {1e3 * t:>8.3f} {cmi_rows[0][1] / t:>17.1f}x")
