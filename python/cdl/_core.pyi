"""Type stubs for the compiled extension ``cdl._core`` (built from ``crates/cdl-py``).

The Python modules of ``cdl`` wrap these functions; prefer those public APIs.
"""

import numpy as np
import numpy.typing as npt

__version__: str

# --- cdl-graph -------------------------------------------------------------------------------

def graph_from_scores(scores: npt.NDArray[np.float64], threshold: float) -> npt.NDArray[np.bool_]:
    """Boolean ``(d, d + 1)`` graph with an edge wherever ``score >= threshold``."""

def graph_partition(
    graph: npt.NDArray[np.bool_],
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """``(controllable, action_relevant, action_irrelevant)`` sorted index arrays."""

def graph_abstraction(
    graph: npt.NDArray[np.bool_],
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Kept variables (ascending) and the ``(k, k + 1)`` graph restricted to them."""

def graph_influence(graph: npt.NDArray[np.bool_], steps: int) -> npt.NDArray[np.bool_]:
    """``(steps, d, d + 1)``: which ``s_j(t + k)`` each ``s_i(t)`` / ``a(t)`` can affect."""

# --- cdl-nn ----------------------------------------------------------------------------------

def max_features_forward(
    x: npt.NDArray[np.float32],
    w: npt.NDArray[np.float32],
    b: npt.NDArray[np.float32],
    slot_start: npt.NDArray[np.int64],
    mask: npt.NDArray[np.bool_],
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int32]]:
    """Pooled per-input linear features ``[J, N, F]`` and their arg-max slots ``[J, N, F]``.

    ``x [N, K]``, ``w [J, K, F]``, ``b [J, S, F]``, ``slot_start [S + 1]``, ``mask [N, J, S]``.
    """

def max_features_backward(
    x: npt.NDArray[np.float32],
    w: npt.NDArray[np.float32],
    slot_start: npt.NDArray[np.int64],
    arg: npt.NDArray[np.int32],
    grad: npt.NDArray[np.float32],
    input_grad: npt.NDArray[np.bool_],
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """``(grad_w [J, K, F], grad_b [J, S, F], grad_x [N, K])`` of ``sum(grad * pooled)``."""
