"""Downstream task learning (paper Sec. 3.5, 4.4): a frozen dynamics model from a finished
``cdl train`` run, a reward predictor learned online, and CEM planning over both.

:func:`learn_task` reads the run's config and model (frozen), builds ``num_envs`` environments
with the run's mechanism, and repeats: plan every env's action with the CEM over the model's
(abstract) rollouts scored by the current :class:`~cdl.tasks.RewardPredictor`, step, store
``(phi(s_t), a_t, g, r_t)`` and take ``reward_updates`` Adam steps of the L1 loss on batches of
``batch_size`` stored transitions; the first ``random_steps`` steps act uniformly at random
instead of planning (the release's ``init_steps``). ``abstraction`` chooses the state the agent
plans and learns in: ``"learned"`` (the model's causal graph, Definitions 1-3: CDL, Reg),
``"full"`` (every variable: the dense models) or ``"true"`` (the environment's ground-truth
graph, a reference). With CDL's own abstraction the agent plans with
:meth:`cdl.models.CDL.abstract_model`, which evaluates only the kept variables' predictors;
otherwise the variables outside the abstraction are given to the model as zeros (a causal model
never reads them when predicting the kept ones).

Learning runs in episode rounds: every ``episode_length`` steps all envs start new episodes
from seeds of the round and the planner gets fresh streams seeded from it, so the end of a round
is a complete state of the loop. With ``out`` it is checkpointed there, and
``learn_task(config, resume=True)`` (``cdl task --resume DIR``) continues exactly; the run
directory's layout and checks are :mod:`cdl.tasks.run_dir`'s.

The agent is then evaluated on ``eval_episodes`` episodes from in-distribution start states and,
where the task has an ``ood_reset``, as many out-of-distribution ones (chemical: positions from
``N(0, 1000^2)``, as in the prediction evaluation; manipulation: markers from ``N(0, 1)``),
without exploration, beside the learned model planned with the task's true reward (where the
task gives one), the true-simulator planner (:class:`cdl.plan.SimulatorPlanner`, the ceiling,
where the family can copy its simulator), the task's scripted policy (where it has one:
manipulation) and uniformly random actions on the same episodes.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from cdl import graph as cgraph
from cdl._io import DirLock, atomic_json
from cdl._progress import progress
from cdl.envs.registry import load_params
from cdl.plan import CEM, CEMConfig, SimulatorPlanner, plan
from cdl.spec import VariableSpec
from cdl.tasks.config import TaskConfig
from cdl.tasks.reward import RewardPredictor

__all__ = ["Callback", "TaskAgent", "TaskConfig", "TaskResult", "learn_task"]


class _Restricted(torch.nn.Module):
    """A dynamics model on the kept variables: the dropped ones are given as zeros."""

    def __init__(self, model: Any, kept: npt.NDArray[np.int64], d: int) -> None:
        super().__init__()
        self.model, self.kept, self.d = model, torch.as_tensor(kept), d

    def rollout(self, obs: Tensor, actions: Tensor) -> Tensor:
        full = obs.new_zeros(obs.shape[0], self.d)
        full[:, self.kept] = obs
        return self.model.rollout(full, actions)[:, :, self.kept]


class TaskAgent:
    """A learned task policy: CEM over the frozen dynamics and the reward predictor, in the
    abstraction ``kept`` (state indices)."""

    def __init__(
        self,
        dynamics: Any,
        predictor: RewardPredictor,
        kept: npt.NDArray[np.int64],
        planner: CEMConfig,
        *,
        seed: int = 0,
        reward_input: str = "next",
    ) -> None:
        if reward_input not in ("next", "current"):
            raise ValueError(f"reward_input must be 'next' or 'current', got {reward_input!r}")
        self.dynamics, self.predictor = dynamics, predictor
        self.kept = np.asarray(kept, dtype=np.int64)
        self.planner = planner
        self.reward_input = reward_input
        self.seed = seed
        self._cem: CEM | None = None

    def reseed(self, seed: int) -> None:
        """Plan from fresh planner streams seeded with ``seed`` from the next :meth:`act` on
        (and fresh beliefs): :func:`learn_task` reseeds at every episode round, so that a
        resumed run plans with the streams the uninterrupted one had."""
        self.seed = seed
        self._cem = None

    def _reward(self, obs: Tensor, action: Tensor, next_obs: Tensor, goal: Tensor) -> Tensor:
        state = next_obs if self.reward_input == "next" else obs
        return self.predictor(state, action, goal)

    def act(self, obs: npt.ArrayLike, goal: npt.ArrayLike, *, explore: bool = True) -> Any:
        """The actions of ``B`` environments in states ``obs [B, d]`` with goals ``goal``."""
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32))[:, self.kept]
        g = torch.as_tensor(np.asarray(goal))
        config = self.planner if explore else _without_exploration(self.planner)
        if self._cem is None or self._cem.num_problems != len(o) or self._cem.config != config:
            self._cem = CEM(self.dynamics_action, len(o), config, seed=self.seed)
        with torch.no_grad():
            return plan(self.dynamics, self._reward, o, g, self._cem).copy()

    @property
    def dynamics_action(self) -> Any:
        return self.predictor.spec.action

    def save(self, path: str | Path) -> None:
        """The reward predictor's weights (safetensors) and the agent's settings (JSON)."""
        from safetensors.torch import save

        from cdl._io import atomic_write

        stem = Path(path)
        stem.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(stem.with_suffix(".safetensors"), save(self.predictor.state_dict()))
        atomic_json(
            stem.with_suffix(".json"),
            {
                "kept": self.kept.tolist(),
                "planner": dataclasses.asdict(self.planner),
                "goal_classes": list(self.predictor.goal_classes),
                "activations": list(self.predictor.activations),
                "reward_input": self.reward_input,
                "seed": self.seed,
            },
        )

    def load_predictor(self, path: str | Path) -> None:
        """Load reward-predictor weights written by :meth:`save` (no code is unpickled)."""
        from safetensors.torch import load_file

        self.predictor.load_state_dict(load_file(str(Path(path).with_suffix(".safetensors"))))


class _Store:
    """The task transitions so far, in tensors allocated once for ``capacity`` rows (adding a
    batch copies only that batch)."""

    def __init__(self, capacity: int) -> None:
        self.capacity, self.size = capacity, 0
        self.columns: dict[str, Tensor] = {}

    def add(self, **batch: Tensor) -> None:
        n = len(batch["reward"])
        if not self.columns:
            self.columns = {k: v.new_empty((self.capacity, *v.shape[1:])) for k, v in batch.items()}
        for k, v in batch.items():
            self.columns[k][self.size : self.size + n] = v
        self.size += n

    def view(self) -> dict[str, Tensor]:
        """The stored rows, column by column (views, no copy)."""
        return {k: v[: self.size] for k, v in self.columns.items()}

    def load(self, columns: dict[str, Tensor]) -> None:
        """Hold the rows of ``columns`` (as :meth:`view` returned them) and nothing else."""
        self.size = 0
        self.columns = {}
        if columns:
            self.add(**columns)


def _without_exploration(config: CEMConfig) -> CEMConfig:
    return dataclasses.replace(config, noise_std=0.0, random_prob=0.0)


@dataclasses.dataclass
class TaskResult:
    """What :func:`learn_task` produced (also written to ``result.json``)."""

    agent: TaskAgent
    summary: dict[str, Any]


def _kept(config: TaskConfig, model: Any, env: Any, d: int) -> npt.NDArray[np.int64]:
    if config.abstraction == "full":
        return np.arange(d, dtype=np.int64)
    g = model.causal_graph() if config.abstraction == "learned" else env.ground_truth_graph()
    if g is None:
        raise ValueError(
            f"abstraction={config.abstraction!r} needs a causal graph, and the model "
            f"{model.name!r} has none: use abstraction='full'"
        )
    return cgraph.abstraction(g).kept.astype(np.int64)


class _TrueRewardAgent(TaskAgent):
    """The agent's planner and model with the task's true reward instead of the predictor."""

    def __init__(self, agent: TaskAgent, columns: Tensor, reward: Any) -> None:
        super().__init__(
            agent.dynamics, agent.predictor, agent.kept, agent.planner, seed=agent.seed
        )
        self.columns, self.true_reward = columns, reward

    def _reward(self, obs: Tensor, action: Tensor, next_obs: Tensor, goal: Tensor) -> Tensor:
        return self.true_reward(next_obs[:, self.columns], goal)


def _true_reward_agent(task: Any, env: Any, agent: TaskAgent) -> TaskAgent | None:
    """The reference of the evaluation (:attr:`cdl.envs.TaskSpec.true_reward`), or ``None``
    when the task has no true reward or the agent's abstraction drops a variable it reads."""
    if task.true_reward is None:
        return None
    reads, reward = task.true_reward(env)
    where = {int(k): i for i, k in enumerate(agent.kept)}
    if any(int(r) not in where for r in reads):
        return None
    return _TrueRewardAgent(agent, torch.tensor([where[int(r)] for r in reads]), reward)


class _PerBatch:
    """A reference policy built afresh for each batch of evaluation episodes, which
    :func:`_run_episodes` runs on a new env: ``make(env) -> act(obs, goal)``. The batch's env
    is held, so that the next batch's cannot be mistaken for it."""

    def __init__(self, make: Callable[[Any], Callable[[Any, Any], Any]]) -> None:
        self.make = make
        self._env: Any = None
        self._act: Callable[[Any, Any], Any] | None = None

    def __call__(self, env: Any, obs: Any, goal: Any) -> Any:
        if self._act is None or env is not self._env:
            self._env, self._act = env, self.make(env)
        return self._act(obs, goal)


def _run_episodes(
    make_env: Any,
    episodes: int,
    num_envs: int,
    options: dict[str, Any],
    seed: int,
    act: Any,
    scale: float,
) -> list[float]:
    """Total task rewards of ``episodes`` episodes (``num_envs`` at a time, reset with
    ``options`` and seeds from ``seed``) under ``act(env, obs, goal)``."""
    totals: list[float] = []
    batch = 0
    while len(totals) < episodes:
        env = make_env()
        obs, _ = env.reset(seed=seed + 7919 * batch, options=dict(options))
        total = np.zeros(num_envs)
        for _ in range(env.episode_length):
            obs, reward, _, _, _ = env.step(act(env, obs, env.goal))
            total += reward * scale
        totals += total.tolist()
        batch += 1
    return totals[:episodes]


Callback = Callable[[int, "TaskAgent", dict[str, float]], None]
"""``callback(step, agent, info)``, called after every batched environment step."""


def _round_seed(seed: int, round_: int, stream: int) -> int:
    """The seed of episode round ``round_``'s env resets (``stream`` 0) or planner streams
    (``stream`` 1): below ``2**62``, so ``seed + i`` of every env never wraps."""
    state = np.random.SeedSequence([seed, round_, stream]).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(2))


def learn_task(
    config: TaskConfig,
    resume: bool = False,
    callback: Callback | None = None,
    *,
    overwrite: bool = False,
) -> TaskResult:
    """Learn the task's reward predictor online and evaluate the agent (module docstring).

    With ``config.out`` the run directory is locked for the run (:class:`cdl._io.DirLock`) and
    checkpointed at the ends of episode rounds (:mod:`cdl.tasks.run_dir`); ``resume=True``
    continues the run stored there from its newest checkpoint (from step 0 when it has none),
    exactly: the agent, the curve and ``result.json`` equal an uninterrupted run's. Without
    ``resume``, a directory holding a task run of another config is refused unless
    ``overwrite``; a run of the same config starts again from step 0."""
    config.validate()
    if config.out is None:
        if resume or overwrite:
            raise ValueError("resume and overwrite need config.out, the run directory")
        return _learn(config, None, False, False, callback)
    run_dir = Path(config.out)
    if resume:
        from cdl.tasks.run_dir import CONFIG

        if not (run_dir / CONFIG).exists():
            raise ValueError(f"{run_dir} is not a task run: {run_dir / CONFIG} does not exist")
    with DirLock(run_dir, "task run directory"):
        return _learn(config, run_dir, resume, overwrite, callback)


def _learn(
    config: TaskConfig,
    run_dir: Path | None,
    resume: bool,
    overwrite: bool,
    callback: Callback | None,
) -> TaskResult:
    from cdl.tasks import run_dir as task_dir
    from cdl.train import TrainConfig, load_run
    from cdl.train.checkpoint import checkpoint_dir

    run = Path(config.model)
    train_config = TrainConfig.from_run(run)
    family = train_config.family()
    config = config.with_task_of(family)
    if config.task not in family.tasks:
        raise ValueError(
            f"task must be one of {sorted(family.tasks)} for env {family.name!r}, got "
            f"{config.task!r}"
        )
    task = family.tasks[config.task]
    params_path = run / "env_params.npz"
    params = load_params(params_path) if params_path.exists() else None
    kwargs = {**train_config.env_arguments(), **task.env_kwargs}

    def make_env(n: int = config.num_envs) -> Any:
        """``n`` envs with the run's mechanism (the run's seed fixes it where no parameters
        are stored); episodes are seeded at reset."""
        return family.build(n, train_config.seed, kwargs, params)

    torch.manual_seed(config.seed)
    torch.set_num_threads(1)  # the sizes are small: more threads contend (see TrainConfig)
    model = load_run(run)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    env = make_env()
    spec: VariableSpec = env.variables
    d = len(spec)
    kept = _kept(config, model, env, d)  # before the run directory: a refusal writes nothing
    ident: task_dir.TaskIdentity | None = None
    if run_dir is not None:
        model_checkpoint = checkpoint_dir(run)
        assert model_checkpoint is not None  # load_run found it
        ident = task_dir.identity(config, model_checkpoint, params)
        task_dir.prepare(config, run_dir, ident, resume, overwrite)
    kept_spec = VariableSpec([spec.state[i] for i in kept], spec.action)
    dynamics: Any = model if len(kept) == d else _Restricted(model, kept, d)
    abstract_model = getattr(model, "abstract_model", None)
    if config.abstraction == "learned" and abstract_model is not None and len(kept) < d:
        dynamics = abstract_model()  # CDL: evaluates only the kept variables' predictors
    scale = task.reward_scale(env)
    predictor = RewardPredictor(
        kept_spec, task.goal_classes(env), task.reward_hidden, task.reward_activations
    )
    optimizer = torch.optim.Adam(predictor.parameters(), lr=config.lr)
    planner = CEMConfig(**dict(family.planner))
    agent = TaskAgent(
        dynamics, predictor, kept, planner, seed=config.seed, reward_input=config.reward_input
    )

    rng = np.random.default_rng(config.seed)
    store = _Store(config.env_steps * config.num_envs)
    finished: list[float] = []
    curve: list[dict[str, float]] = []
    losses: list[float] = []
    start, wall_time = 0, 0.0
    if resume:
        assert run_dir is not None and ident is not None
        restored = task_dir.restore(run_dir, predictor, optimizer, rng, ident)
        if restored is not None:
            start, wall_time = restored.step, restored.wall_time
            store.load(restored.loop["store"])
            finished, losses = restored.loop["finished"], restored.loop["losses"]
            curve = restored.loop["curve"]
    length = int(env.episode_length)
    if start % length and start != config.env_steps:
        raise ValueError(
            f"{run_dir}: its checkpoint is at step {start}, which ends no episode round of "
            f"{length} steps: not a checkpoint of this run"
        )

    fresh = np.zeros(config.num_envs, dtype=bool)  # this step only resets (NEXT_STEP)
    episode = np.zeros(config.num_envs)
    bar = progress(
        config.env_steps, initial=start, enabled=config.progress, unit="step", desc="task"
    )
    writer = None
    if run_dir is not None:
        from torch.utils.tensorboard import SummaryWriter

        purge = start * config.num_envs + 1 if start else 0  # keep the checkpoint's points
        writer = SummaryWriter(str(run_dir / "tb"), purge_step=purge)
    begin = time.perf_counter() - wall_time
    last_checkpoint = time.perf_counter()
    step = start
    obs: Any = None
    while step < config.env_steps:
        if step % length == 0:
            # An episode round: every env starts an episode from seeds of the round, and the
            # planner gets fresh streams, so a checkpoint here fixes everything after it.
            r = step // length
            obs, _ = env.reset(seed=_round_seed(config.seed, r, 0))
            agent.reseed(_round_seed(config.seed, r, 1))
            fresh[:] = False
            episode[:] = 0.0
        goal = env.goal
        if step < config.random_steps:
            actions = spec.action.sample(rng, config.num_envs)
        else:
            actions = agent.act(obs, goal)
        next_obs, reward, terminated, truncated, _ = env.step(actions)
        keep = ~fresh
        read = next_obs if config.reward_input == "next" else obs  # what the predictor reads
        store.add(
            obs=torch.from_numpy(np.asarray(read)[keep][:, kept]),
            action=torch.as_tensor(np.asarray(actions)[keep]),
            goal=torch.as_tensor(np.asarray(goal)[keep]),
            reward=torch.as_tensor(reward[keep] * scale, dtype=torch.float32),
        )
        episode[keep] += reward[keep] * scale
        ended = np.asarray(terminated) | np.asarray(truncated)
        finished += episode[ended].tolist()
        episode[ended] = 0.0
        fresh = ended
        obs = next_obs
        data = store.view()
        info: dict[str, float] = {}
        for _ in range(config.reward_updates):
            rows = torch.from_numpy(rng.integers(0, len(data["reward"]), config.batch_size))
            loss = predictor.loss(
                data["obs"][rows], data["action"][rows], data["goal"][rows], data["reward"][rows]
            )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()))
        info["reward_loss"] = losses[-1]
        step += 1
        if step % config.curve_every == 0 or step == config.env_steps:
            point = {
                "env_steps": step * config.num_envs,
                "reward_loss": float(np.mean(losses[-config.curve_every :])),
            }
            if finished:
                point["episode_reward"] = float(np.mean(finished[-config.num_envs :]))
            curve.append(point)
            if writer is not None:
                for key, value in point.items():
                    if key != "env_steps":
                        writer.add_scalar(f"task/{key}", value, int(point["env_steps"]))
            bar.set_postfix({k: f"{v:.3g}" for k, v in point.items() if k != "env_steps"})
        bar.update(1)
        wall_time = time.perf_counter() - begin
        round_end = step % length == 0
        due = round_end and (
            time.perf_counter() - last_checkpoint > 60 * config.checkpoint_minutes
            or (config.checkpoint_every > 0 and (step // length) % config.checkpoint_every == 0)
        )
        if run_dir is not None and ident is not None and (due or step == config.env_steps):
            loop = {"store": store.view(), "finished": finished, "losses": losses, "curve": curve}
            task_dir.save(run_dir, predictor, optimizer, rng, step, wall_time, ident, loop)
            last_checkpoint = time.perf_counter()
        if callback is not None:
            callback(step, agent, info)
    bar.close()
    if writer is not None:
        writer.close()

    summary: dict[str, Any] = {
        "config": config.to_dict(),
        "env": train_config.label(),
        "method": model.name,
        "task": task.name,
        "task_description": task.description,
        "kept": kept.tolist(),
        "variables": list(spec.names),
        "curve": curve,
        "learn_time_s": round(wall_time, 3),
    }
    n, b = config.eval_episodes, config.num_envs
    seed = config.seed + 1_000_003
    ceiling = _PerBatch(
        lambda env_: (
            SimulatorPlanner(env_, family, _without_exploration(planner), seed=config.seed).act
        )
    )
    scripted = _PerBatch(task.scripted) if task.scripted is not None else None

    random_rng = np.random.default_rng(config.seed + 2)

    def random_actions(env_: Any, o: Any, g: Any) -> Any:
        return spec.action.sample(random_rng, len(o))

    reference = _true_reward_agent(task, env, agent)
    summary["true_reward"] = (
        "the learned model with the task's true reward"
        if reference is not None
        else "not evaluated: the task has no true reward in torch, or the abstraction drops a "
        "variable it reads"
    )
    evaluation: dict[str, Any] = {}
    conditions: list[tuple[str, dict[str, Any]]] = [("id", {})]
    if task.ood_reset:  # a task without OOD start states is evaluated in distribution only
        conditions.append(("ood", dict(task.ood_reset)))
    for cond, options in conditions:
        # The same planner streams in both conditions, however learning ended: ID and OOD
        # differ only in their start states, so their difference is not the planner's noise.
        agent.reseed(config.seed)
        row: dict[str, Any] = {}
        row["agent"] = _run_episodes(
            make_env, n, b, options, seed, lambda e, o, g: agent.act(o, g, explore=False), scale
        )
        if reference is not None:
            reference.reseed(config.seed)
            row["true_reward"] = _run_episodes(
                make_env, n, b, options, seed, lambda e, o, g: reference.act(o, g, explore=False),
                scale,
            )  # fmt: skip
        if family.simulator is not None:
            row["ceiling"] = _run_episodes(make_env, n, b, options, seed, ceiling, scale)
        if scripted is not None:
            row["scripted"] = _run_episodes(make_env, n, b, options, seed, scripted, scale)
        row["random"] = _run_episodes(make_env, n, b, options, seed, random_actions, scale)
        evaluation[cond] = {k: {"mean": float(np.mean(v)), "episodes": v} for k, v in row.items()}
    summary["evaluation"] = evaluation
    if run_dir is not None:
        summary["run"] = ident
        agent.save(run_dir / "agent")
        atomic_json(run_dir / "result.json", summary)
        _figures(summary, run_dir)
    return TaskResult(agent, summary)


def _figures(summary: dict[str, Any], out: Path) -> None:
    """``curve.png`` (episode reward against environment steps) and ``rewards.png`` (ID and
    OOD episode rewards of the agent, the ceiling and random actions)."""
    from matplotlib import pyplot as plt
    from matplotlib.figure import Figure

    from cdl import plots

    points = [p for p in summary["curve"] if "episode_reward" in p]
    fig = Figure(figsize=(4.8, 3.2))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot([p["env_steps"] for p in points], [p["episode_reward"] for p in points], marker="o")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode reward")
    ax.set_title(f"{summary['method']} on {summary['env']}, {summary['task']}")
    fig.tight_layout()
    fig.savefig(out / "curve.png", dpi=120)
    bars = {
        who: {
            cond.upper(): summary["evaluation"][cond][who]["episodes"]
            for cond in summary["evaluation"]
        }
        for who in summary["evaluation"]["id"]
    }
    fig2 = plots.prediction_bars(
        bars, ylabel="episode reward", title=summary["task"], path=out / "rewards.png"
    )
    plt.close(fig2)
