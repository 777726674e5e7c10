"""Collection policies (cdl.policies): intrinsic rewards on constructed cases, GAE, PPO on a
bandit, the joint loop's exact resume, and the statistical CI test of PredDiff on chemical."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.stats import mannwhitneyu

from cdl.models import CDL, CDLConfig
from cdl.policies.joint import CollectConfig, collect_jointly
from cdl.policies.ppo import FactorisedAgent, PPOConfig, Rollout, gae, ppo_update
from cdl.policies.rewards import IntrinsicReward
from cdl.spec import ActionSpec, Variable, VariableSpec
from cdl.train.config import TrainConfig


def _copy_model(n: int = 4096, updates: int = 400) -> tuple[CDL, tuple[torch.Tensor, ...]]:
    """A CDL trained on ``s0' ~ uniform, s1' = s0`` (two binary variables, an inert action),
    with every edge kept on (no CMI updates): its dense model knows ``s0 -> s1'``."""
    spec = VariableSpec(
        [Variable("s0", "categorical", 2), Variable("s1", "categorical", 2)],
        ActionSpec("discrete", 2),
    )
    torch.manual_seed(0)
    model = CDL(spec, CDLConfig(feature_dim=16, predictor_hidden=(16,)))
    gen = torch.Generator().manual_seed(1)
    obs = torch.randint(2, (n, 2), generator=gen).float()
    action = torch.randint(2, (n,), generator=gen)
    nxt = torch.stack([torch.randint(2, (n,), generator=gen).float(), obs[:, 0]], dim=1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for step in range(updates):
        rows = torch.randint(n, (64,), generator=gen)
        model.update(torch.stack([obs[rows], nxt[rows]], 1), action[rows, None], step, opt)
    model.eval()
    return model, (obs, action, nxt)


def test_preddiff_is_zero_where_the_predictors_agree_and_positive_for_a_missing_parent() -> None:
    model, batch = _copy_model()
    reward = IntrinsicReward("preddiff", tau=1.0)
    # The full graph: the causal model is the dense model, exactly.
    assert np.abs(reward(model, *batch)).max() == 0.0
    # A missing edge that does not matter (s1 -> s0'): the predictors still agree.
    with torch.no_grad():
        model.cmi_ema[0, 1] = 0.0
    assert abs(reward(model, *batch).mean()) < 0.05
    # The missing parent s0 -> s1': the dense model is right, the causal one guesses (log 2).
    with torch.no_grad():
        model.cmi_ema[1, 0] = 0.0
    r = reward(model, *batch)
    assert r.min() > 0.3 and abs(r.mean() - np.tanh(np.log(2))) < 0.1


def test_dense_and_causal_log_prob_are_the_models_own() -> None:
    model, (obs, action, nxt) = _copy_model(n=256, updates=20)
    with torch.no_grad():
        model.cmi_ema[1, 0] = 0.0
    dense, causal = model.dense_and_causal_log_prob(obs, action, nxt)
    assert torch.allclose(causal, model.log_prob(obs, action, nxt), atol=1e-5)
    with torch.no_grad():
        model.cmi_ema.fill_(1.0)
    assert torch.allclose(dense, model.log_prob(obs, action, nxt), atol=1e-5)


def test_curiosity_rewards_the_causal_models_surprises() -> None:
    model, (obs, action, nxt) = _copy_model()
    surprising = nxt.clone()
    surprising[:, 1] = 1 - obs[:, 0]  # s1' != s0: the model is sure it is wrong
    reward = IntrinsicReward("curiosity")
    both = reward(
        model, torch.cat([obs, obs]), torch.cat([action, action]), torch.cat([nxt, surprising])
    )
    n = len(obs)
    assert both[n:].mean() > both[:n].mean() + 0.5
    assert reward.batches == 1 and reward.state_dict()["mean"] != 0.0


@pytest.mark.parametrize(
    ("field", "value"), [("kind", "nope"), ("tau", 0.0), ("tau", float("nan"))]
)
def test_bad_reward_settings_are_named(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        IntrinsicReward(**{field: value})  # type: ignore[arg-type]


def test_gae_matches_the_recursion_by_hand() -> None:
    gen = torch.Generator().manual_seed(0)
    r, v, nv = (torch.rand(5, 2, generator=gen) for _ in range(3))
    dones = torch.zeros(5, 2)
    dones[2, 1] = 1.0
    adv, ret = gae(r, v, nv, dones, 0.9, 0.8)
    for b in range(2):
        running = 0.0
        for t in range(4, -1, -1):
            live = 1.0 - float(dones[t, b])
            delta = float(r[t, b]) + 0.9 * live * float(nv[t, b]) - float(v[t, b])
            running = delta + 0.9 * 0.8 * live * running
            assert abs(float(adv[t, b]) - running) < 1e-6
    assert torch.allclose(ret, adv + v)


def test_ppo_learns_a_factorised_bandit() -> None:
    """Reward 1 for intervening on object 2 with colour 1: PPO moves the policy there."""
    torch.manual_seed(0)
    spec = VariableSpec([Variable("c", "categorical", 2)], ActionSpec("discrete", 12))
    config = PPOConfig(lr=1e-2, entropy=0.01)
    agent = FactorisedAgent(spec, 4, 3, config)
    opts = (
        torch.optim.Adam(agent.actor.parameters(), lr=config.lr),
        torch.optim.Adam(agent.critic.parameters(), lr=config.lr),
    )
    rng = np.random.default_rng(0)
    obs = torch.zeros(128, 1)
    for _ in range(25):
        actions, choice, log_prob = agent.act(obs)
        reward = (actions == 2 * 3 + 1).float()
        with torch.no_grad():
            value = agent.value(obs)
        adv, ret = gae(
            reward[None], value[None], torch.zeros(1, 128), torch.ones(1, 128), 0.95, 0.98
        )
        rollout = Rollout(
            {"obs": obs, **choice}, obs, log_prob, adv[0], ret[0], torch.ones(128, dtype=torch.bool)
        )
        ppo_update(agent, opts, config, rollout, rng)
    actions, _, _ = agent.act(torch.zeros(1000, 1))
    assert (actions == 7).float().mean() > 0.5


def test_the_factorised_agent_checks_the_action_count() -> None:
    spec = VariableSpec([Variable("c", "categorical", 2)], ActionSpec("discrete", 12))
    with pytest.raises(ValueError, match="num_objects"):
        FactorisedAgent(spec, 5, 3, PPOConfig())


def _small(policy: str = "uniform", **kw: object) -> CollectConfig:
    train = TrainConfig(
        env="chemical", graph="collider", num_objects=3, seed=3, horizon=1, progress=False
    )
    settings: dict[str, object] = {"transitions": 600, "num_envs": 4, "updates_per_iteration": 20}
    return CollectConfig(train=train, policy=policy, progress=False, **{**settings, **kw})  # type: ignore[arg-type]


@pytest.mark.parametrize("policy", ["preddiff", "uniform"])
def test_an_interrupted_and_resumed_run_equals_the_uninterrupted_one(
    tmp_path: Path, policy: str
) -> None:
    whole = collect_jointly(_small(policy), tmp_path / "a")
    collect_jointly(_small(policy), tmp_path / "b", stop_after=1)
    assert (tmp_path / "b" / "checkpoint").read_text().strip() == "iter-1.pt"
    collect_jointly(_small(policy), tmp_path / "b", stop_after=2)
    resumed = collect_jointly(_small(policy), tmp_path / "b")
    for name in ("obs", "action", "next_obs", "episode"):
        assert np.array_equal(getattr(whole.dataset, name), getattr(resumed.dataset, name))
    for (k, a), b in zip(
        whole.model.state_dict().items(), resumed.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), k
    assert whole.summary["metrics"] == resumed.summary["metrics"]
    from cdl.data import TransitionDataset

    on_disk = TransitionDataset.load(tmp_path / "b" / "data")
    assert np.array_equal(on_disk.action, whole.dataset.action)


def test_a_resume_with_another_config_is_refused(tmp_path: Path) -> None:
    collect_jointly(_small("uniform"), tmp_path, stop_after=1)
    with pytest.raises(ValueError, match="another collection config"):
        collect_jointly(_small("uniform", tau=2.0), tmp_path)


@pytest.mark.parametrize(
    ("field", "value"), [("policy", "nope"), ("transitions", 0), ("num_envs", -1), ("tau", -1.0)]
)
def test_bad_collect_settings_are_named(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        settings: dict[str, object] = {"policy": "uniform", field: value}
        collect_jointly(_small(**settings))  # type: ignore[arg-type]


def test_preddiff_concentrates_on_transitions_that_expose_a_missed_edge() -> None:
    """Chemical collider over 3 objects ({0, 1} -> 2): after joint training, set the graph to
    the truth but for the true edge ``obj0.color -> obj2.color``. Interventions on object 1
    resample object 2 from the unchanged colour of object 0: they expose the missed edge;
    interventions on objects 0 and 2 do not. One-sided Mann-Whitney U test at alpha = 0.001
    (fixed seed): the PredDiff rewards of the exposing transitions are larger."""
    config = _small("uniform", transitions=2400, updates_per_iteration=200)
    result = collect_jointly(config)
    model, data = result.model, result.dataset
    truth = torch.from_numpy(np.array(result.summary["truth"], dtype=bool))
    with torch.no_grad():
        model.cmi_ema.copy_(truth.float())
        model.cmi_ema[6, 0] = 0.0  # obj2.color (row 6) misses obj0.color (column 0)
    batch = (torch.from_numpy(x) for x in (data.obs, data.action, data.next_obs))
    reward = IntrinsicReward("preddiff")(model, *batch)
    exposing = data.action // 5 == 1
    test = mannwhitneyu(reward[exposing], reward[~exposing], alternative="greater")
    assert test.pvalue < 1e-3
    assert reward[exposing].mean() > 1.5 * reward[~exposing].mean()


def test_cdl_collect_runs_the_joint_loop_on_chemical(tmp_path: Path) -> None:
    from cdl.cli import main
    from cdl.data import TransitionDataset

    argv = ["collect", "chemical", "--policy", "curiosity", "--num-objects", "3", "--graph"]
    argv += ["collider", "--transitions", "200", "--num-envs", "4", "--updates-per-iteration"]
    argv += ["10", "--out", str(tmp_path), "--no-progress"]
    assert main(argv) == 0
    data = TransitionDataset.load(tmp_path / "data")
    assert len(data) == 200 and data.env_kwargs["num_objects"] == 3
    assert (tmp_path / "result.json").exists() and any((tmp_path / "tb").iterdir())


def test_the_policy_comparison_trains_on_each_policys_data_and_skips_finished_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cdl.policies.compare import PolicyBudget, compare_policies

    budget = PolicyBudget("test", 400, 10, 20, 1, graph="collider", num_objects=3)
    report = compare_policies(tmp_path, budget, serial=True)
    text = report.read_text()
    for needle in ("PredDiff", "Uniform", "Curiosity", "ROC AUC", "descendant share", "ppo"):
        assert needle in text
    assert all((tmp_path / "figures" / f"{p}.png").exists() for p in ("preddiff", "uniform"))
    capsys.readouterr()
    compare_policies(tmp_path, budget, serial=True)
    assert "3 already finished" in capsys.readouterr().out
    with pytest.raises(ValueError, match="another budget"):
        compare_policies(tmp_path, PolicyBudget("test", 400, 10, 30, 1), serial=True)


class _PointMassTable:
    """A stand-in with the manipulation layout (23 variables, a 4-D action) and no robosuite:
    the end-effector moves by ``0.05 * a[:3]``, carries ``mov`` when within 4 cm, markers walk."""

    def __init__(self, num_envs: int) -> None:
        state = [Variable(f"v{i}", "continuous") for i in range(23)]
        self.variables = VariableSpec(state, ActionSpec("continuous", 4))
        self.num_envs, self.horizon = num_envs, 25
        self.rng = np.random.default_rng(0)
        self.obs = np.zeros((num_envs, 23), dtype=np.float32)

    def reset(self, seed: int) -> tuple[np.ndarray, dict]:
        self.rng = np.random.default_rng(seed)
        self.obs = self.rng.uniform(-0.3, 0.3, (self.num_envs, 23)).astype(np.float32)
        self.obs[:, 2] = 0.1
        return self.obs.copy(), {}

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        o = self.obs
        move = 0.05 * np.clip(action[:, :3], -1, 1)
        near = np.linalg.norm(o[:, 0:3] - o[:, 5:8], axis=1) < 0.04
        o[:, 0:3] += move
        o[near, 5:8] += move[near]
        o[:, 3:5] = 0.04 * action[:, 3:4]
        o[:, 14:23] += self.rng.normal(0, 0.01, (self.num_envs, 9))
        b = self.num_envs
        return o.copy(), np.zeros(b), np.zeros(b, bool), np.zeros(b, bool), {}


def test_the_skill_agent_runs_the_joint_loop_on_any_env_with_the_manipulation_layout(
    tmp_path: Path,
) -> None:
    """HiPPO rule: the actor's rows are the steps where a skill was chosen (a skill lasts
    several atomic steps), the critic's every step; resume is exact here too."""
    pytest.importorskip("robosuite")  # the skills module's constants come from the scene
    from cdl.policies.hippo import HiPPOAgent, SkillRunner

    agent = HiPPOAgent(PPOConfig())
    runner = SkillRunner(agent, 3)
    env = _PointMassTable(3)
    obs, _ = env.reset(seed=1)
    chosen = []
    for _ in range(25):
        action, fresh, choice, log_prob = runner.act(obs)
        assert action.shape == (3, 4) and np.all(np.abs(action) <= 1)
        chosen.append(fresh)
        chosen_at, obs = obs, env.step(action)[0]
    assert np.mean(chosen) < 0.8 and np.all(np.array(chosen)[0])
    inputs = {"obs": torch.from_numpy(chosen_at), **choice}
    lp, entropy = agent.log_prob_entropy(inputs)
    assert torch.allclose(lp, log_prob, atol=1e-5) and torch.isfinite(entropy).all()

    small = {"feature_dim": 16, "predictor_hidden": (16,)}
    train = TrainConfig(env="manipulation", seed=0, horizon=1, model=small, progress=False)
    settings = {"transitions": 150, "num_envs": 2, "updates_per_iteration": 3, "progress": False}
    config = CollectConfig(train=train, policy="preddiff", **settings)  # type: ignore[arg-type]
    whole = collect_jointly(config, tmp_path / "a", env=_PointMassTable(2))
    collect_jointly(config, tmp_path / "b", env=_PointMassTable(2), stop_after=1)
    resumed = collect_jointly(config, tmp_path / "b", env=_PointMassTable(2))
    assert np.array_equal(whole.dataset.action, resumed.dataset.action)
    assert {"moves_mov", "near_unm", "near_rand"} <= set(whole.summary["choices"])
