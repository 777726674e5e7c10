"""The batched CEM (``cdl.plan``): convergence, the torch reference, determinism, errors, and
the true-simulator planner on the chemical Match task (statistically against random actions)."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from cdl.envs import ChemicalEnv, get_family
from cdl.plan import CEM, CEMConfig, SimulatorPlanner, TorchCEM, plan
from cdl.spec import ActionSpec
from conftest import run_in_fork

BOX = ActionSpec("continuous", 2, -1.0, 1.0)
FIVE = ActionSpec("discrete", 5)


def quadratic(cand: np.ndarray, target: np.ndarray) -> np.ndarray:
    return -((cand - target) ** 2).sum(axis=(2, 3))


def test_cem_and_torch_cem_converge_to_the_optimum() -> None:
    target = np.array([0.4, -0.7], dtype=np.float32)
    config = CEMConfig(horizon=2, candidates=128, elites=16, iterations=10)
    cem = CEM(BOX, 4, config, seed=0)
    action = cem.optimize(lambda c: quadratic(c, target))
    np.testing.assert_allclose(action, np.tile(target, (4, 1)), atol=0.02)
    ref = TorchCEM(BOX, 4, config, seed=0)
    for _ in range(config.iterations):
        cand = ref.sample()
        ref.tell(torch.from_numpy(quadratic(cand.numpy(), target)))
    np.testing.assert_allclose(ref.act().numpy(), np.tile(target, (4, 1)), atol=0.02)
    # Discrete: the sequence (2, 0) by counts of matching steps.
    best = np.array([2, 0])
    config = CEMConfig(horizon=2, candidates=64, elites=16, iterations=5)
    for planner in (CEM(FIVE, 3, config, seed=1), TorchCEM(FIVE, 3, config, seed=1)):
        for _ in range(config.iterations):
            cand = planner.sample()
            arr = cand.numpy() if isinstance(cand, torch.Tensor) else cand
            returns = (arr == best).sum(axis=2).astype(np.float32)
            planner.tell(torch.from_numpy(returns) if isinstance(planner, TorchCEM) else returns)
        out = planner.act()
        assert list(np.asarray(out)) == [2, 2, 2]


def test_cem_first_round_matches_the_torch_reference_in_distribution() -> None:
    """Uniform categorical draws of both: chi-square of each against uniform, and of the two
    against each other (99.9% quantiles: 9 dof 27.88)."""
    config = CEMConfig(horizon=3, candidates=400, elites=10)
    ten = ActionSpec("discrete", 10)
    ours = np.bincount(CEM(ten, 20, config, seed=5).sample().ravel(), minlength=10)
    theirs = np.bincount(TorchCEM(ten, 20, config, seed=5).sample().numpy().ravel(), minlength=10)
    expected = ours.sum() / 10
    for counts in (ours, theirs):
        assert ((counts - expected) ** 2 / expected).sum() < 27.88
    pooled = (ours + theirs) / 2
    assert (((ours - pooled) ** 2 + (theirs - pooled) ** 2) / pooled).sum() < 27.88


def test_cem_is_deterministic_and_split_independent() -> None:
    config = CEMConfig(horizon=2, candidates=16, elites=4, iterations=3, noise_std=0.1)
    target = np.array([0.2, 0.1], dtype=np.float32)

    def actions(b: int, first: int, seed: int = 3) -> np.ndarray:
        return (
            CEM(BOX, b, config, seed=seed, first_index=first)
            .optimize(lambda c: quadratic(c, target))
            .copy()
        )

    whole = actions(6, 0)
    np.testing.assert_array_equal(whole, actions(6, 0))
    np.testing.assert_array_equal(whole, np.concatenate([actions(2, 0), actions(4, 2)]))
    assert not np.array_equal(whole, actions(6, 0, seed=4))


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_cem_plans_after_fork(fresh_process: bool) -> None:
    """rayon's global pool has no threads in a forked child: a planner used before the fork
    (the pool is up) and a new one must plan there on the calling thread, with the same
    actions, instead of waiting forever. Sizes large enough to be split over the pool."""
    if not fresh_process:
        return
    config = CEMConfig(horizon=3, candidates=64, elites=8, iterations=3)
    target = np.array([0.3, -0.2], dtype=np.float32)

    def actions(cem: CEM) -> np.ndarray:
        return cem.optimize(lambda c: quadratic(c, target)).copy()

    before = CEM(BOX, 512, config, seed=5)
    actions(before)

    def child() -> bytes:
        return np.stack([actions(before), actions(CEM(BOX, 512, config, seed=5))]).tobytes()

    data = run_in_fork(child, "planning")
    expected = actions(CEM(BOX, 512, config, seed=5))
    got = np.frombuffer(data, dtype=expected.dtype).reshape(2, *expected.shape)
    np.testing.assert_array_equal(got[0], actions(before))
    np.testing.assert_array_equal(got[1], expected)


def test_cem_errors_name_the_argument() -> None:
    with pytest.raises(ValueError, match="elites must be <= candidates"):
        CEM(FIVE, 1, CEMConfig(candidates=8, elites=9))
    with pytest.raises(ValueError, match="horizon must be an integer >= 1"):
        CEM(FIVE, 1, CEMConfig(horizon=0))
    with pytest.raises(ValueError, match=r"low\[0\] = 1, high\[0\] = -1"):
        CEM(ActionSpec("continuous", 1, 1.0, -1.0), 1)
    with pytest.raises(ValueError, match="num_problems"):
        CEM(FIVE, 0)
    with pytest.raises(ValueError, match="random_prob"):
        CEM(FIVE, 1, CEMConfig(random_prob=1.5))
    cem = CEM(FIVE, 2, CEMConfig(candidates=8, elites=2))
    with pytest.raises(ValueError, match="needs the candidates of a sample"):
        cem.tell(np.zeros((2, 8)))
    cem.sample()
    with pytest.raises(ValueError, match=r"returns must have shape \(2, 8\)"):
        cem.tell(np.zeros((2, 7)))
    bad = np.zeros((2, 8))
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match=r"returns\[1, 3\] is not finite"):
        cem.tell(bad)
    with pytest.raises(ValueError, match="mask must have shape"):
        cem.reset(np.ones(3, dtype=bool))
    with pytest.raises(ValueError, match="apply to continuous actions only"):
        CEM(FIVE, 1, CEMConfig(init_std=(1.0,)))


def _episode_rewards(env: ChemicalEnv, act, steps: int) -> np.ndarray:
    total = np.zeros(env.num_envs)
    for _ in range(steps):
        _, reward, _, _, _ = env.step(act())
        total += reward * env.num_objects  # Match: the count of objects on their goal colors
    return total / steps


def test_the_simulator_planner_beats_random_actions_on_match() -> None:
    """Chemical collider4 Match: mean reward per step of the true-simulator CEM against
    uniformly random actions on the same 64 start states and goals. The difference must exceed
    its 99.9% confidence bound (normal approximation over the 64 envs) and be at least 1 object
    on average."""
    family = get_family("chemical")
    steps, b = 10, 64
    env = ChemicalEnv(num_envs=b, num_objects=4, graph="collider", seed=0)
    env.reset(seed=1)
    start, goal = env.observation(), env.goal
    planner = SimulatorPlanner(env, family, seed=2)
    planned = _episode_rewards(env, lambda: planner.act(), steps)
    rng = np.random.default_rng(3)
    env.set_state(start)
    env.set_goal(goal)
    randomly = _episode_rewards(env, lambda: rng.integers(0, 20, b), steps)
    diff = planned - randomly
    bound = 3.29 * diff.std(ddof=1) / np.sqrt(b)
    assert diff.mean() > max(bound, 1.0), (planned.mean(), randomly.mean())
    assert planner.simulated_steps == steps * 5 * b * 64 * 3


def test_plan_scores_candidates_with_a_model() -> None:
    """With a model that knows the mechanism exactly (the action sets one coordinate), planning
    reaches the goal in one step."""

    class SetModel:
        def rollout(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
            states, state = [], obs
            for t in range(actions.shape[1]):
                state = state.clone()
                state[torch.arange(len(state)), actions[:, t] // 2] = (actions[:, t] % 2).float()
                states.append(state)
            return torch.stack(states, 1)

    def reward(obs, action, next_obs, goal):
        return (next_obs == goal).float().sum(dim=1)

    cem = CEM(ActionSpec("discrete", 6), 8, CEMConfig(horizon=1, candidates=32, elites=4))
    obs = torch.zeros(8, 3)
    goal = torch.zeros(8, 3)
    goal[:, 1] = 1.0
    actions = plan(SetModel(), reward, obs, goal, cem)
    assert list(actions) == [3] * 8  # coordinate 1 set to 1
    with pytest.raises(ValueError, match="one state per problem"):
        plan(SetModel(), reward, obs[:3], goal, cem)


def test_repeated_candidates_are_rolled_out_once_with_the_same_scores() -> None:
    """Discrete candidates drawn twice for a problem are scored once; every candidate's score
    equals the every-row scoring's, on a model whose output depends on state and action."""
    from cdl.plan import score_with_model

    torch.manual_seed(0)
    net = torch.nn.Linear(3 + 6, 3)

    class Model:
        def __init__(self) -> None:
            self.rows: list[int] = []

        def rollout(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
            self.rows.append(len(obs))
            states, state = [], obs
            for t in range(actions.shape[1]):
                one_hot = torch.nn.functional.one_hot(actions[:, t], 6).float()
                state = torch.tanh(net(torch.cat([state, one_hot], 1)))
                states.append(state)
            return torch.stack(states, 1)

    def reward(obs, action, next_obs, goal):
        return -(next_obs - goal).abs().sum(dim=1) + 0.1 * action.float()

    rng = np.random.default_rng(0)
    b, j, h = 5, 40, 2
    candidates = rng.integers(0, 3, (b, j, h))  # 9 distinct sequences: many repeats
    candidates[0] = 4  # one problem draws a single sequence
    obs, goal = torch.randn(b, 3), torch.randn(b, 3)
    model = Model()
    every = score_with_model(model, reward, obs, goal, candidates, unique=False)
    once = score_with_model(model, reward, obs, goal, candidates)
    distinct = sum(len(np.unique(candidates[i], axis=0)) for i in range(b))
    assert model.rows == [b * j, distinct] and distinct < b * j / 3
    np.testing.assert_allclose(once, every, rtol=1e-6, atol=1e-6)
    assert once.shape == (b, j) and once.dtype == np.float32
    assert len(np.unique(once[0])) == 1 and len(np.unique(once[1])) > 1
    # Continuous candidates are scored row by row (no two are equal).
    box = rng.uniform(-1, 1, (b, 4, 1, 6)).astype(np.float32)

    class Linear:
        def rollout(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
            return (obs[:, None, :] + actions[:, :, :3]).cumsum(1)

    got = score_with_model(Linear(), reward_box, obs, goal, box)
    want = -(obs[:, None] + torch.from_numpy(box[:, :, 0, :3]) - goal[:, None]).abs().sum(-1)
    np.testing.assert_allclose(got, want.numpy(), rtol=1e-6, atol=1e-6)


def test_stepwise_models_step_each_distinct_prefix_once() -> None:
    """A model whose rollout is its predict step by step is stepped once per distinct prefix
    (problem and first k actions); a CDL model and its abstraction score as every row does."""
    from cdl.models import CDL
    from cdl.plan import score_with_model

    torch.manual_seed(0)
    net = torch.nn.Linear(3 + 6, 3)

    class Stepwise:
        stepwise_rollout = True

        def __init__(self) -> None:
            self.rows: list[int] = []

        def predict(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
            self.rows.append(len(obs))
            one_hot = torch.nn.functional.one_hot(action, 6).float()
            return torch.tanh(net(torch.cat([obs, one_hot], 1)))

        def rollout(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
            states, state = [], obs
            for t in range(actions.shape[1]):
                state = self.predict(state, actions[:, t])
                states.append(state)
            return torch.stack(states, 1)

    def reward(obs, action, next_obs, goal):
        return -(next_obs - goal).abs().sum(dim=1) + 0.1 * action.float() + obs[:, 0]

    rng = np.random.default_rng(1)
    b, j, h = 4, 50, 3
    candidates = rng.integers(0, 4, (b, j, h))
    candidates[:, :, 0] = rng.integers(0, 2, (b, j))  # two first actions per problem
    obs, goal = torch.randn(b, 3), torch.randn(b, 3)
    model = Stepwise()
    every = score_with_model(model, reward, obs, goal, candidates, unique=False)
    assert model.rows == [b * j] * h
    model.rows.clear()
    once = score_with_model(model, reward, obs, goal, candidates)
    prefixes = [
        sum(len(np.unique(candidates[i, :, : t + 1], axis=0)) for i in range(b)) for t in range(h)
    ]
    assert model.rows == prefixes and prefixes[0] == 2 * b
    np.testing.assert_allclose(once, every, rtol=1e-5, atol=1e-5)

    # A CDL model of chemical collider4 with the true graph, and its abstraction.
    env = ChemicalEnv(num_envs=3, num_objects=4, graph="collider", seed=0)
    env.reset(seed=0)
    cdl = CDL(env.variables, CDL.Config.for_env("chemical", "collider"))
    cdl.cmi_ema.copy_(torch.from_numpy(env.ground_truth_graph().astype(np.float32)))
    cdl.eval()
    abstract = cdl.abstract_model()
    kept = torch.from_numpy(abstract.kept)
    states = torch.from_numpy(env.observation())
    goals = torch.from_numpy(env.goal)
    cand = rng.integers(0, env.variables.action.n, (3, 64, 3))
    cand[:, 32:] = cand[:, :32]  # repeats

    def match(o, a, n, g):
        return (n[:, : g.shape[1]] == g).sum(dim=1).float() + o[:, 0]

    for m, x in ((cdl, states), (abstract, states[:, kept])):
        want = score_with_model(m, match, x, goals, cand, unique=False)
        np.testing.assert_allclose(score_with_model(m, match, x, goals, cand), want, atol=1e-5)


def reward_box(obs, action, next_obs, goal):
    return -(next_obs - goal).abs().sum(dim=1)


def test_the_docs_planning_example_runs() -> None:
    """The Python block of docs/planning.md, as written."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "planning.md").read_text()
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    scope: dict[str, object] = {}
    exec(compile(code, "docs/planning.md", "exec"), scope)
    np.testing.assert_allclose(scope["action"], np.tile([0.4, -0.7], (4, 1)), atol=0.02)
    assert float(np.mean(scope["reward"])) > 0.6


def test_planner_sizes_beyond_memory_raise_memory_error() -> None:
    """The buffers' sizes come from the caller: an allocation that cannot succeed is a
    MemoryError naming the buffer (the process used to abort)."""
    from cdl.plan import CEM, CEMConfig
    from cdl.spec import ActionSpec

    config = CEMConfig(horizon=10, candidates=1000, elites=10)
    with pytest.raises(MemoryError, match="not enough memory for the planner's candidates"):
        CEM(ActionSpec("continuous", 4), 10**12, config)
