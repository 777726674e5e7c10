"""Type stubs for the compiled extension ``cdl._core`` (built from ``crates/cdl-py``).

The Python modules of ``cdl`` wrap these functions; prefer those public APIs.
"""

from typing import Any

import numpy as np
import numpy.typing as npt
from typing_extensions import final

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

# --- cdl-chemical ----------------------------------------------------------------------------

@final
class ChemicalCore:
    """``B`` chemical environments in Rust (Python API: ``cdl.envs.ChemicalEnv``)."""

    def __new__(
        cls,
        num_envs: int,
        num_objects: int,
        num_colors: int,
        graph: str | None,
        adjacency: npt.NDArray[np.bool_] | None,
        seed: int,
        position_std: float,
        ood_position_std: float | None,
        episode_length: int,
        goal_interventions: int,
        num_threads: int | None,
    ) -> ChemicalCore: ...
    @staticmethod
    def from_params(
        w1: npt.NDArray[np.float32],
        b1: npt.NDArray[np.float32],
        w2: npt.NDArray[np.float32],
        b2: npt.NDArray[np.float32],
        dag: npt.NDArray[np.bool_],
        num_envs: int,
        seed: int,
        position_std: float,
        ood_position_std: float | None,
        episode_length: int,
        goal_interventions: int,
        num_threads: int | None,
    ) -> ChemicalCore:
        """Envs from explicit CPT parameters (torch layout) and DAG."""
    @property
    def num_envs(self) -> int: ...
    @property
    def num_objects(self) -> int: ...
    @property
    def num_colors(self) -> int: ...
    @property
    def position_std(self) -> float: ...
    @property
    def episode_length(self) -> int: ...
    @property
    def goal_interventions(self) -> int: ...
    @property
    def ood_position_std(self) -> float | None: ...
    @ood_position_std.setter
    def ood_position_std(self, std: float | None) -> None: ...
    def reset(
        self,
        obs: npt.NDArray[np.float32],
        seeds: npt.NDArray[np.uint64] | None,
        mask: npt.NDArray[np.bool_] | None,
    ) -> None:
        """Reset the envs of ``mask`` (all if None), reseeding from ``seeds``; write ``obs``."""
    def step(
        self,
        actions: npt.NDArray[np.int64],
        obs: npt.NDArray[np.float32],
        reward: npt.NDArray[np.float64],
        terminated: npt.NDArray[np.bool_],
        truncated: npt.NDArray[np.bool_],
    ) -> None:
        """One step of every env, written into the buffers (NEXT_STEP autoreset)."""
    def set_state(self, obs: npt.NDArray[np.float32]) -> None:
        """Put env ``i`` into state ``obs[i]`` and start a fresh episode there."""
    def observe(self) -> npt.NDArray[np.float32]:
        """The current observations ``[B, 3N]``."""
    def ground_truth_graph(self) -> npt.NDArray[np.bool_]:
        """The exact one-step graph ``(3N, 3N + 1)``."""
    def dag(self) -> npt.NDArray[np.bool_]:
        """The object DAG ``(N, N)``, row = child, column = parent."""
    def goals(self) -> npt.NDArray[np.int64]:
        """The goal colors ``[B, N]``."""
    def set_goals(self, goals: npt.NDArray[np.int64]) -> None:
        """Replace the goal colors ``[B, N]``."""
    def elapsed_steps(self) -> npt.NDArray[np.int64]:
        """Steps taken in the current episode of each env ``[B]``."""
    def snapshot(
        self,
    ) -> tuple[
        npt.NDArray[np.uint8],
        npt.NDArray[np.uint8],
        npt.NDArray[np.float32],
        npt.NDArray[np.int64],
        npt.NDArray[np.bool_],
        npt.NDArray[np.uint64],
    ]:
        """The dynamic state ``(colors [B, N], goals [B, N], positions [B, 2N], elapsed [B],
        needs_reset [B], rng_states [B, 2])`` (the streams' states as high, low words)."""
    def restore(
        self,
        colors: npt.NDArray[np.uint8],
        goals: npt.NDArray[np.uint8],
        positions: npt.NDArray[np.float32],
        elapsed: npt.NDArray[np.int64],
        needs_reset: npt.NDArray[np.bool_],
        rng_states: npt.NDArray[np.uint64],
    ) -> None:
        """Put every env into a state that :meth:`snapshot` returned (checked first)."""
    def export_params(
        self,
    ) -> tuple[
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.bool_],
    ]:
        """``(w1, b1, w2, b2, dag)``: CPT parameters in torch layout and the DAG."""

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

def max_features_top2(
    x: npt.NDArray[np.float32],
    w: npt.NDArray[np.float32],
    b: npt.NDArray[np.float32],
    slot_start: npt.NDArray[np.int64],
    mask: npt.NDArray[np.bool_],
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int32], npt.NDArray[np.float32]]:
    """``max_features_forward`` plus the second largest feature ``[J, N, F]``."""

def max_features_dropped(
    x: npt.NDArray[np.float32],
    w: npt.NDArray[np.float32],
    b: npt.NDArray[np.float32],
    slot_start: npt.NDArray[np.int64],
) -> npt.NDArray[np.float32]:
    """Pooled features ``[J, S + 1, N, F]``: block 0 pools every slot, block ``1 + s`` every
    slot but ``s`` (the inputs of CMI estimation, from one top-2 pass)."""

def max_features_backward(
    x: npt.NDArray[np.float32],
    w: npt.NDArray[np.float32],
    slot_start: npt.NDArray[np.int64],
    arg: npt.NDArray[np.int32],
    grad: npt.NDArray[np.float32],
    input_grad: npt.NDArray[np.bool_],
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """``(grad_w [J, K, F], grad_b [J, S, F], grad_x [N, K])`` of ``sum(grad * pooled)``."""

@final
class FactoredNetwork:
    """CDL's fused network over one fixed layout (Python API: ``cdl.models.CDL``), built once.

    ``slot_start [S + 1]``: slot ``s`` owns input columns ``slot_start[s] .. slot_start[s + 1]``;
    ``state_slot [d]``: each state variable's slot (the remaining slot is the action's);
    ``classes [d]``: the classes of each variable, 0 for a continuous one; ``features``: ``F``;
    ``layers``: each layer's ``(outputs, inputs)``, first to last; ``log_std = (min, span)`` of
    the Normal heads; ``isa``: ``"scalar"``, ``"avx2"``, ``"avx512"`` or None (the widest the
    CPU has, which also replaces a wider one asked for). An inconsistent layout raises
    ValueError naming the part at fault.

    The methods take ``params``: ``w [J, K, F]``, ``b [J, S, F]``, then each layer's
    ``[J, out, in]`` weight and ``[J, out, 1]`` bias (float32, C-contiguous), and
    ``norm [d, 4]`` = (input loc, input scale, target loc, target scale) per variable.
    """

    def __new__(
        cls,
        slot_start: npt.NDArray[np.int64],
        state_slot: npt.NDArray[np.int64],
        classes: npt.NDArray[np.int64],
        features: int,
        layers: list[tuple[int, int]],
        log_std: tuple[float, float],
        isa: str | None = None,
    ) -> FactoredNetwork: ...
    @property
    def isa(self) -> str:
        """The instruction set the passes run on."""
    def step(
        self,
        params: list[npt.NDArray[np.float32]],
        norm: npt.NDArray[np.float32],
        states: npt.NDArray[np.float32],
        actions: npt.NDArray[np.int32],
        mask: npt.NDArray[np.bool_],
        gumbel: npt.NDArray[np.float32],
        variants: int,
    ) -> tuple[npt.NDArray[np.float64], list[npt.NDArray[np.float32]]]:
        """One fused training pass (``cdl.models.CDL.loss_backward``): the ``H``-step rollout of
        ``variants`` masked copies of ``states [B, H + 1, d]``, ``actions [B, H]`` under
        ``mask [V * B, J, S]`` (true = use the slot) with the Gumbel noise ``gumbel [H - 1, J,
        C, V * B]`` (``C`` = the most classes, at least 1). Returns the negative
        log-likelihood ``[H, V]`` and the gradient of its sum for every parameter, in the order
        and shapes of ``params``. Invalid shapes or values raise ValueError naming the
        argument."""
    def update(
        self,
        params: list[npt.NDArray[np.float32]],
        norm: npt.NDArray[np.float32],
        states: npt.NDArray[np.float32],
        actions: npt.NDArray[np.int32],
        mask: npt.NDArray[np.bool_],
        gumbel: npt.NDArray[np.float32],
        variants: int,
        exp_avgs: list[npt.NDArray[np.float32]],
        exp_avg_sqs: list[npt.NDArray[np.float32]],
        step: int,
        lr: float,
        beta1: float,
        beta2: float,
        eps: float,
    ) -> npt.NDArray[np.float64]:
        """:meth:`step` followed by :func:`adam_step` on its gradients, in one call
        (``cdl.models.CDL.update``; the same values bit for bit): ``params`` (writeable) and
        their moving averages ``exp_avgs``, ``exp_avg_sqs`` (in the order of ``params``) are
        updated in place. Returns the negative log-likelihood ``[H, V]``. Invalid arguments
        raise ValueError before anything is changed."""
    def cmi(
        self,
        params: list[npt.NDArray[np.float32]],
        norm: npt.NDArray[np.float32],
        states: npt.NDArray[np.float32],
        actions: npt.NDArray[np.int32],
    ) -> npt.NDArray[np.float64]:
        """CMI estimates ``[J, S]`` (slot order) on the transitions ``states [B, 2, d]``
        (``s``, ``s'``), ``actions [B]``: the batch mean of ``log p(s_j' | all) - log p(s_j' |
        all but slot s)`` (paper Eq. 2)."""

def adam_step(
    params: list[npt.NDArray[np.float32]],
    grads: list[npt.NDArray[np.float32]],
    exp_avgs: list[npt.NDArray[np.float32]],
    exp_avg_sqs: list[npt.NDArray[np.float32]],
    step: int,
    lr: float,
    beta1: float,
    beta2: float,
    eps: float,
) -> None:
    """One Adam step of every ``params[i]`` in place (the update of ``torch.optim.Adam``
    without weight decay, AMSGrad or maximisation; Python API: :func:`cdl.optim.adam_step`),
    with its gradient ``grads[i]`` and the moving averages ``exp_avgs[i]``, ``exp_avg_sqs[i]``
    (updated in place; all float32, C-contiguous, one shape per ``i``). ``step`` counts from 1.
    Runs on the Rust thread pool; elementwise, so the result is the same for any thread count."""

# --- cdl-physical ----------------------------------------------------------------------------

PHYSICAL_OUTCOMES: tuple[str, ...]
PHYSICAL_EXACT_LIMIT: int
PHYSICAL_DEFAULT_SAMPLES: int

@final
class PhysicalCore:
    """``B`` physical environments in Rust (Python API: ``cdl.envs.PhysicalEnv``)."""

    def __new__(
        cls,
        num_envs: int,
        width: int,
        height: int,
        num_objects: int,
        num_random_objects: int,
        weights: list[int] | None,
        seed: int,
        episode_length: int,
        goal_steps: int,
        num_threads: int | None,
    ) -> PhysicalCore: ...
    @property
    def num_envs(self) -> int: ...
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def num_objects(self) -> int: ...
    @property
    def num_random_objects(self) -> int: ...
    @property
    def weights(self) -> list[int]:
        """Weight ranks of all objects (controllable, then random; higher is heavier)."""
    @property
    def episode_length(self) -> int: ...
    @property
    def goal_steps(self) -> int: ...
    def reset(
        self,
        obs: npt.NDArray[np.float32],
        seeds: npt.NDArray[np.uint64] | None,
        mask: npt.NDArray[np.bool_] | None,
    ) -> None:
        """Reset the envs of ``mask`` (all if None), reseeding from ``seeds``; write ``obs``."""
    def step(
        self,
        actions: npt.NDArray[np.int64],
        obs: npt.NDArray[np.float32],
        reward: npt.NDArray[np.float64],
        terminated: npt.NDArray[np.bool_],
        truncated: npt.NDArray[np.bool_],
    ) -> None:
        """One step of every env, written into the buffers (NEXT_STEP autoreset)."""
    def set_state(self, obs: npt.NDArray[np.float32]) -> None:
        """Put env ``i`` into state ``obs[i]`` and start a fresh episode there (goal unchanged)."""
    def observe(self) -> npt.NDArray[np.float32]:
        """The current observations ``[B, d]``."""
    def success(self, out: npt.NDArray[np.bool_]) -> None:
        """Write whether each env's controllable objects are all on their goal cells."""
    def goals(self) -> npt.NDArray[np.int64]:
        """Goal cells ``[B, 2N]`` (``x, y`` of every controllable object)."""
    def set_goals(self, goals: npt.NDArray[np.int64]) -> None:
        """Replace the goal cells ``[B, 2N]``."""
    def elapsed_steps(self) -> npt.NDArray[np.int64]:
        """Steps taken in the current episode of each env ``[B]``."""
    def snapshot(self) -> tuple[npt.NDArray[Any], ...]:
        """The dynamic state ``(cells [B, M], goals [B, N], elapsed [B], needs_reset [B],
        success [B], rng_states [B, 2], policy_rng_states [B, 2], scripts [B, 7],
        agent_counts [B, 7], random_counts [B, 7])``."""
    def restore(
        self,
        cells: npt.NDArray[np.uint16],
        goals: npt.NDArray[np.uint16],
        elapsed: npt.NDArray[np.int64],
        needs_reset: npt.NDArray[np.bool_],
        success: npt.NDArray[np.bool_],
        rng_states: npt.NDArray[np.uint64],
        policy_rng_states: npt.NDArray[np.uint64],
        scripts: npt.NDArray[np.uint16],
        agent_counts: npt.NDArray[np.uint64],
        random_counts: npt.NDArray[np.uint64],
    ) -> None:
        """Put every env into a state that :meth:`snapshot` returned (checked first)."""
    def move_counts(self) -> npt.NDArray[np.uint64]:
        """Move outcomes ``[2, 7]`` (agent, random objects) in ``PHYSICAL_OUTCOMES`` order."""
    def clear_counts(self) -> None: ...
    def policy_actions(self, policy: str, out: npt.NDArray[np.int64]) -> None:
        """Write the actions of ``"scripted"`` or ``"uniform"`` for the current states."""
    def ground_truth_graph(self) -> npt.NDArray[np.bool_]:
        """The one-step graph ``(d, d + 1)`` (cached per board and process)."""

def physical_ground_truth(
    width: int,
    height: int,
    num_objects: int,
    num_random_objects: int,
    weights: list[int] | None,
    method: str,
    samples: int,
    seed: int,
    prune: bool,
    cache_dir: str | None,
) -> tuple[npt.NDArray[np.bool_], bool, int]:
    """``(graph, exact, transitions)`` of a board (``method``: auto, exact or sample)."""

@final
class CemCore:
    """``B`` cross-entropy-method planning problems (``cdl.plan.CEM`` is the Python API)."""

    def __new__(
        cls,
        num_actions: int | None,
        low: npt.NDArray[np.float32] | None,
        high: npt.NDArray[np.float32] | None,
        horizon: int,
        candidates: int,
        elites: int,
        num_problems: int,
        seed: int,
        first_index: int,
        init_mean: npt.NDArray[np.float32] | None,
        init_std: npt.NDArray[np.float32] | None,
        min_std: float,
        noise_std: float,
        random_prob: float,
        warm_start: bool,
    ) -> CemCore: ...
    @property
    def num_problems(self) -> int: ...
    @property
    def discrete(self) -> bool: ...
    def sample_discrete(self, out: npt.NDArray[np.int64]) -> None:
        """Draw the candidates into ``out`` ``[B, J, L]``."""
    def sample_continuous(self, out: npt.NDArray[np.float32]) -> None:
        """Draw the candidates into ``out`` ``[B, J, L, dim]``."""
    def tell(self, returns: npt.NDArray[np.float32]) -> None:
        """Refit the beliefs to the top-K candidates by ``returns`` ``[B, J]``."""
    def act_discrete(self, out: npt.NDArray[np.int64]) -> None:
        """The planned actions into ``out`` ``[B]``; the beliefs move on one step."""
    def act_continuous(self, out: npt.NDArray[np.float32]) -> None:
        """The planned actions into ``out`` ``[B, dim]``; the beliefs move on one step."""
    def reset(self, mask: npt.NDArray[np.bool_] | None = None) -> None:
        """Reset the beliefs where ``mask`` is true (all with ``None``)."""
    def belief(self, index: int) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Problem ``index``'s belief: ``(mean, std)`` or ``(probabilities, empty)``."""

@final
class TableTopCore:
    """``B`` rapier table-top scenes in Rust (Python API: ``cdl.envs.TableTopEnv``)."""

    def __new__(
        cls,
        num_envs: int,
        episode_length: int,
        min_separation: float,
        seed: int,
        num_threads: int | None,
    ) -> TableTopCore: ...
    @property
    def num_envs(self) -> int: ...
    @property
    def episode_length(self) -> int: ...
    @property
    def min_separation(self) -> float: ...
    def reset(
        self,
        obs: npt.NDArray[np.float32],
        seeds: npt.NDArray[np.uint64] | None,
        mask: npt.NDArray[np.bool_] | None,
    ) -> None:
        """Reset the envs of ``mask`` (all if None), reseeding from ``seeds``; write ``obs``."""
    def step(
        self,
        actions: npt.NDArray[np.float32],
        obs: npt.NDArray[np.float32],
        reward: npt.NDArray[np.float64],
        terminated: npt.NDArray[np.bool_],
        truncated: npt.NDArray[np.bool_],
    ) -> None:
        """One step of every env (``actions`` ``[B, 4]``), written into the buffers; reward and
        ``terminated`` are zeroed (NEXT_STEP autoreset)."""
    def set_state(self, obs: npt.NDArray[np.float32]) -> None:
        """Put env ``i`` into state ``obs[i]`` and start a fresh episode there."""
    def observe(self) -> npt.NDArray[np.float32]:
        """The current observations ``[B, 23]``."""
    def elapsed_steps(self) -> npt.NDArray[np.int64]:
        """Steps taken in the current episode of each env ``[B]``."""
    def ground_truth_graph(self) -> npt.NDArray[np.bool_]:
        """The structural graph ``(23, 24)``."""
    def snapshot(
        self,
    ) -> tuple[
        npt.NDArray[np.float32],
        npt.NDArray[np.int64],
        npt.NDArray[np.bool_],
        npt.NDArray[np.uint64],
    ]:
        """``(states [B, 23], elapsed [B], needs_reset [B], rng_states [B, 2])``."""
    def restore(
        self,
        states: npt.NDArray[np.float32],
        elapsed: npt.NDArray[np.int64],
        needs_reset: npt.NDArray[np.bool_],
        rng_states: npt.NDArray[np.uint64],
    ) -> None:
        """Restore a :meth:`snapshot` of an env with the same number of envs."""

def tabletop_structural_graph() -> npt.NDArray[np.bool_]:
    """The table-top scene's structural graph ``(23, 24)``."""

def tabletop_check_graph(
    samples: int, seed: int, tolerance: float, num_threads: int | None
) -> tuple[npt.NDArray[np.uint32], npt.NDArray[np.bool_]]:
    """Interventional check: ``(seen [23, 24], structural [23, 24])``."""
