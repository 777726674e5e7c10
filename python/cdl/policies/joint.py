"""The joint loop: a collection policy learned online together with CDL (paper Sec. 3.4, 4.3).

Per iteration ``k`` (:func:`collect_jointly`):

1. **collect**: reset the ``num_envs`` envs with the seed ``(seed, k)`` and run one episode in
   each (the env's ``episode_length`` steps) with the current policy: the PPO agent
   (:class:`~cdl.policies.ppo.FactorisedAgent`, picking the intervened object and its colour)
   for ``preddiff`` / ``curiosity``, uniform random actions for ``uniform``; the transitions
   join the dataset (``DIR/data/chunk-K.npz``, one chunk per iteration);
2. **update CDL** on the growing dataset: ``updates_per_iteration`` training updates on
   segments of the training episodes (held out: every episode whose id is 9 mod 10, and the
   first iteration's last one), the CMI
   estimate on held-out transitions every ``eval_every`` updates, as in ``cdl train``;
3. **reward** the iteration's transitions with the current model
   (:class:`~cdl.policies.rewards.IntrinsicReward`; also computed, and logged, for ``uniform``);
4. **update the policy**: one PPO update (:func:`~cdl.policies.ppo.ppo_update`) on the
   iteration's rollout (each episode ends by truncation: its last state is bootstrapped).

The run directory ``DIR`` (locked while running)::

    DIR/collect_config.json    the CollectConfig (checked on resume)
    DIR/data/                  the dataset (cdl.data format; spec.json complete at the end),
                               ready for ``cdl train --data DIR/data``
    DIR/checkpoints/iter-K.pt  model, optimizers, agent, reward statistics, RNG states, timings
    DIR/checkpoint             name of the newest complete checkpoint (written last)
    DIR/tb/                    TensorBoard: intrinsic reward, object / colour choice
                               histograms, the current graph's F1 and accuracy
    DIR/result.json            final graph metrics, choice shares, phase timings

Randomness comes from torch's generator (CDL's masks, the agent's samples) and one numpy
generator (uniform actions, PPO minibatches), both seeded from ``seed`` once and saved in every
checkpoint, and from the env resets, seeded per iteration; so a run interrupted and resumed from
its checkpoints ends bit for bit as the uninterrupted run (tested).
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from cdl._io import DirLock, atomic_json, atomic_write
from cdl._progress import progress
from cdl.data.dataset import (
    CHUNK_PATTERN,
    SegmentSampler,
    TransitionDataset,
    _read_chunk,
    write_chunk,
    write_spec,
)
from cdl.models.cdl import CDL
from cdl.policies import POLICIES
from cdl.policies.hippo import STATE_DIM, HiPPOAgent, SkillRunner
from cdl.policies.ppo import FactorisedAgent, PPOConfig, Rollout, gae, ppo_update
from cdl.policies.rewards import IntrinsicReward, RewardKind
from cdl.train.config import TrainConfig

__all__ = ["POLICIES", "CollectConfig", "CollectResult", "collect_jointly"]

PHASES = ("env", "policy", "cdl", "reward", "ppo")
"""Phases whose wall time a run records: env steps, the policy's action sampling, CDL updates
(and CMI estimates), the intrinsic reward, the PPO update."""


@dataclasses.dataclass
class CollectConfig:
    """Settings of :func:`collect_jointly`. ``train`` holds the env (``env``, ``graph``,
    ``num_objects``, ...), the seed and CDL's training settings (``lr``, ``batch_size``,
    ``horizon``, ``eval_every``, ``eval_batch``, ``model``, ``num_threads``)."""

    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    policy: str = "preddiff"
    transitions: int = 20_000
    """Transitions to collect (rounded up to whole iterations of ``num_envs`` episodes)."""
    num_envs: int = 16
    updates_per_iteration: int = 100
    tau: float = 1.0
    normalize: bool = False
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    checkpoint_every: int = 1
    """Iterations between checkpoints."""
    progress: bool = True

    def validate(self) -> None:
        """Raise a ValueError naming the first bad field."""
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if self.train.method != "cdl":
            raise ValueError(
                f"train.method must be 'cdl' (the rewards read CDL's predictors), "
                f"got {self.train.method!r}"
            )
        for name in ("transitions", "num_envs", "updates_per_iteration", "checkpoint_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        IntrinsicReward(tau=self.tau)  # checks tau
        self.ppo.validate()
        # The joint loop makes the data: a family that trains on collected data only is fine.
        dataclasses.replace(self.train, data=self.train.data or "joint loop").validate()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings (``progress`` left out: it changes nothing)."""
        out = dataclasses.asdict(self)
        out["train"] = self.train.to_dict()
        out.pop("progress")
        return json.loads(json.dumps(out))

    def iterations(self, episode_length: int) -> int:
        """Iterations that collect at least :attr:`transitions` transitions."""
        per = self.num_envs * episode_length
        return -(-self.transitions // per)


@dataclasses.dataclass
class CollectResult:
    """What :func:`collect_jointly` returns (and writes to ``result.json``)."""

    dataset: TransitionDataset
    model: CDL
    summary: dict[str, Any]


def _seeded(seed: int, k: int) -> int:
    return int(np.random.SeedSequence([seed, k]).generate_state(1, np.uint32)[0])


def episode_length(env: Any) -> int:
    """Steps of one episode of ``env`` (``episode_length``, or ``horizon`` as the manipulation
    scene calls it); ``ValueError`` where it has neither."""
    steps = getattr(env, "episode_length", getattr(env, "horizon", None))
    if steps is None:
        raise ValueError(f"env {env!r} has no episode_length: the joint loop runs whole episodes")
    return int(steps)


def _factors(env: Any) -> tuple[int, int]:
    """``(objects, colours)`` of a factorised discrete action, or ``(n, 1)``."""
    n = int(env.variables.action.n)
    objects, colors = getattr(env, "num_objects", None), getattr(env, "num_colors", None)
    if objects is not None and colors is not None and int(objects) * int(colors) == n:
        return int(objects), int(colors)
    return n, 1


class _Run:
    """The state of one joint run (everything a checkpoint holds)."""

    def __init__(self, config: CollectConfig, env: Any) -> None:
        tc = config.train
        self.config = config
        self.env = env
        self.spec = env.variables
        self.hippo = not self.spec.action.is_discrete
        if self.hippo and (len(self.spec) != STATE_DIM or self.spec.action.n != 4):
            raise ValueError(
                f"a continuous-action env needs the manipulation layout ({STATE_DIM} variables, "
                f"a 4-D action) for the skill agent, got {len(self.spec)} and "
                f"{self.spec.action.n}"
            )
        torch.manual_seed(tc.seed)
        self.rng = np.random.default_rng(tc.seed)
        self.model = CDL(self.spec, tc.model_config())
        self.model.use_fused_step = tc.fused_update
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=tc.lr, fused=True)
        self.agent: FactorisedAgent | HiPPOAgent
        if self.hippo:
            self.agent = HiPPOAgent(config.ppo, skills=getattr(env, "skills", None))
            self.runner = SkillRunner(self.agent, config.num_envs)
        else:
            objects, colors = _factors(env)
            self.agent = FactorisedAgent(self.spec, objects, colors, config.ppo)
        self.actor_opt = torch.optim.Adam(self.agent.actor.parameters(), lr=config.ppo.lr)
        self.critic_opt = torch.optim.Adam(self.agent.critic.parameters(), lr=config.ppo.lr)
        kind: RewardKind = "curiosity" if config.policy == "curiosity" else "preddiff"
        self.reward = IntrinsicReward(kind, config.tau, config.normalize)
        self.iteration = 0
        self.updates = 0
        self.timing = dict.fromkeys(PHASES, 0.0)
        self.chunks: list[dict[str, npt.NDArray[Any]]] = []

    # -------------------------------------------------------------- checkpoints
    def state(self) -> dict[str, Any]:
        return {
            "config": self.config.to_dict(),
            "iteration": self.iteration,
            "updates": self.updates,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "agent": self.agent.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "reward": self.reward.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": self.rng.bit_generator.state,
            "timing": dict(self.timing),
        }

    def load(self, state: dict[str, Any], data_dir: Path) -> None:
        self.iteration, self.updates = int(state["iteration"]), int(state["updates"])
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.agent.load_state_dict(state["agent"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.reward = IntrinsicReward.from_state(state["reward"])
        torch.set_rng_state(state["torch_rng"])
        self.rng.bit_generator.state = state["numpy_rng"]
        self.timing = {k: float(v) for k, v in state["timing"].items()}
        self.chunks = [
            _read_chunk(data_dir / CHUNK_PATTERN.format(k)) for k in range(self.iteration)
        ]

    # -------------------------------------------------------------- one iteration
    def collect(self) -> tuple[dict[str, npt.NDArray[Any]], dict[str, torch.Tensor]]:
        """One episode per env with the current policy (step 1 of the module docstring)."""
        env, b, k = self.env, self.config.num_envs, self.iteration
        steps = episode_length(env)
        obs, _ = env.reset(seed=_seeded(self.config.train.seed, k))
        obs = np.asarray(obs, dtype=np.float32)
        rows: dict[str, list[Any]] = {"obs": [], "action": [], "next_obs": []}
        record: dict[str, list[torch.Tensor]] = {}
        act = self._policy()
        for _ in range(steps):
            t0 = time.perf_counter()
            action, choice = act(obs)
            for key, value in choice.items():
                record.setdefault(key, []).append(value)
            t1 = time.perf_counter()
            next_obs, _, _, _, _ = env.step(action)
            next_obs = np.asarray(next_obs, dtype=np.float32)
            self.timing["policy"] += t1 - t0
            self.timing["env"] += time.perf_counter() - t1
            rows["obs"].append(obs)
            rows["action"].append(action)
            rows["next_obs"].append(next_obs)
            obs = next_obs
        # Time-major [T, B] -> episode-major rows (each episode's steps consecutive).
        chunk = {
            key: np.stack(v, axis=1).reshape(b * steps, *v[0].shape[1:]) for key, v in rows.items()
        }
        chunk["episode"] = np.repeat(np.arange(k * b, (k + 1) * b, dtype=np.int64), steps)
        return chunk, {key: torch.stack(v) for key, v in record.items()}

    def _policy(self) -> Any:
        """``act(obs) -> (actions, choices)`` of this iteration's episodes: the agent's choices
        (time-major tensors to record) or uniform actions / skills (nothing to record)."""
        b, learned = self.config.num_envs, self.config.policy != "uniform"
        if self.hippo and learned:
            self.runner.reset()

            def skills(obs: npt.NDArray[np.float32]) -> tuple[Any, dict[str, torch.Tensor]]:
                action, chosen, choice, log_prob = self.runner.act(obs)
                return action, {**choice, "chosen": torch.from_numpy(chosen), "log_prob": log_prob}

            return skills
        if self.hippo:
            from cdl.envs.manipulation.skills import UniformPolicy

            uniform = [UniformPolicy(self.rng) for _ in range(b)]
            return lambda obs: (np.stack([u.act(o) for u, o in zip(uniform, obs, strict=True)]), {})
        agent = self.agent
        if learned and isinstance(agent, FactorisedAgent):

            def factored(obs: npt.NDArray[np.float32]) -> tuple[Any, dict[str, torch.Tensor]]:
                actions, choice, log_prob = agent.act(torch.from_numpy(obs))
                return actions.numpy().astype(np.int64), {**choice, "log_prob": log_prob}

            return factored
        n = self.spec.action.n
        return lambda obs: (self.rng.integers(0, n, size=b, dtype=np.int64), {})

    def dataset(self) -> TransitionDataset:
        tc = self.config.train
        data = {k: np.concatenate([c[k] for c in self.chunks]) for k in self.chunks[0]}
        return TransitionDataset(self.spec, **data, env=tc.env, env_kwargs=tc.env_arguments())

    def update_model(self) -> dict[str, float]:
        """CDL updates on the growing dataset (step 2)."""
        tc = self.config.train
        data = self.dataset()
        held = (data.episode % 10 == 9) | (data.episode == self.config.num_envs - 1)
        train = data.subset(np.flatnonzero(~held))
        if self.iteration == 0:
            self.model.fit_normalization(train.obs, train.next_obs)
        else:  # a variable still unchanged in the first chunks may have moved since
            self.model.mark_static_targets(train.obs, train.next_obs)
        seed = _seeded(tc.seed + 1, self.iteration)
        sampler = SegmentSampler(train, tc.horizon, seed=seed)
        heldout = SegmentSampler(data.subset(np.flatnonzero(held)), 1, seed=seed + 1)
        self.model.train()
        info: dict[str, float] = {}
        for _ in range(self.config.updates_per_iteration):
            obs, actions = sampler.sample(tc.batch_size)
            loss, info = self.model.update(obs, actions, self.updates, self.optimizer)
            self.updates += 1
            if self.updates % tc.eval_every == 0:
                self.model.on_eval(*heldout.sample_transitions(tc.eval_batch), self.updates)
            info["loss"] = loss
        self.model.eval()
        return info

    def rewards(self, chunk: dict[str, npt.NDArray[Any]]) -> npt.NDArray[np.float64]:
        """The intrinsic reward of each transition of the chunk (step 3)."""
        return self.reward(
            self.model,
            torch.from_numpy(chunk["obs"]),
            torch.from_numpy(chunk["action"]),
            torch.from_numpy(chunk["next_obs"]),
        )

    def update_policy(
        self,
        chunk: dict[str, npt.NDArray[Any]],
        record: dict[str, torch.Tensor],
        reward: npt.NDArray[np.float64],
    ) -> dict[str, float]:
        """One PPO update on the iteration's rollout (step 4). The chemical agent's critic reads
        the state, the skill agent's the state and the atomic action (and its actor counts the
        steps where a skill was chosen only: the HiPPO rule)."""
        b, steps = self.config.num_envs, episode_length(self.env)
        ppo = self.config.ppo
        obs = torch.from_numpy(chunk["obs"]).reshape(b, steps, -1)
        nxt = torch.from_numpy(chunk["next_obs"]).reshape(b, steps, -1)
        if self.hippo:
            act = torch.from_numpy(chunk["action"]).reshape(b, steps, -1)
            critic_in = torch.cat([obs, act], dim=2)
            last = torch.cat([nxt[:, -1:], act[:, -1:]], dim=2)  # bootstrap: the last action
            next_in = torch.cat([critic_in[:, 1:], last], dim=1)
        else:
            critic_in, next_in = obs, nxt
        with torch.no_grad():
            values = self.agent.value(critic_in.reshape(b * steps, -1)).reshape(b, steps)
            next_values = self.agent.value(next_in.reshape(b * steps, -1)).reshape(b, steps)
        r = torch.from_numpy(reward.astype(np.float32)).reshape(b, steps)
        zeros = torch.zeros(steps, b)
        adv, ret = gae(r.T, values.T, next_values.T, zeros, ppo.discount, ppo.gae_lambda)

        # record tensors are time-major [T, B, ...]; the chunk's rows are episode-major.
        def flat(x: torch.Tensor) -> torch.Tensor:
            return x.transpose(0, 1).reshape(b * steps, *x.shape[2:])

        choices = {k: flat(v) for k, v in record.items() if k not in ("log_prob", "chosen")}
        mask = (
            flat(record["chosen"])
            if "chosen" in record
            else torch.ones(b * steps, dtype=torch.bool)
        )
        rollout = Rollout(
            actor_inputs={"obs": obs.reshape(b * steps, -1), **choices},
            critic_inputs=critic_in.reshape(b * steps, -1),
            old_log_prob=flat(record["log_prob"]),
            advantages=adv.T.reshape(-1),
            returns=ret.T.reshape(-1),
            actor_mask=mask,
        )
        return ppo_update(self.agent, (self.actor_opt, self.critic_opt), ppo, rollout, self.rng)


def _log_choices(writer: Any, record: dict[str, torch.Tensor], step: int) -> None:
    """Histograms of the agent's choices (object / colour; skill / object where chosen)."""
    if not record:
        return
    chosen = record.get("chosen")
    for key in ("skill", "obj", "color"):
        if key in record:
            values = record[key] if chosen is None else record[key][chosen]
            writer.add_histogram(f"choices/{key}", values.reshape(-1), step)


def _graph_metrics(model: CDL, truth: npt.NDArray[np.bool_] | None) -> dict[str, float]:
    from cdl.eval.metrics import graph_metrics, score_metrics

    graph = model.causal_graph()
    if truth is None or graph is None:
        return {}
    out = {k: float(v) for k, v in graph_metrics(graph, truth).items() if k in ("accuracy", "f1")}
    out["roc_auc"] = float(score_metrics(model.cmi(), truth, model.threshold)["roc_auc"])
    return out


def _save(out: Path, run: _Run) -> None:
    ckpt = out / "checkpoints"
    ckpt.mkdir(exist_ok=True)
    name = f"iter-{run.iteration}.pt"
    buffer = io.BytesIO()
    torch.save(run.state(), buffer)
    atomic_write(ckpt / name, buffer.getvalue())
    atomic_write(out / "checkpoint", name + "\n")
    for old in ckpt.glob("iter-*.pt"):
        if old.name != name:
            old.unlink()


def _restore(out: Path, run: _Run) -> bool:
    pointer = out / "checkpoint"
    if not pointer.exists():
        return False
    path = out / "checkpoints" / pointer.read_text().strip()
    state = torch.load(path, weights_only=False)
    if state["config"] != {**run.config.to_dict()}:
        raise ValueError(f"{path} was written by another collection config; use another --out")
    run.load(state, out / "data")
    return True


def collect_jointly(
    config: CollectConfig,
    out: str | Path | None = None,
    *,
    resume: bool = True,
    stop_after: int | None = None,
    env: Any = None,
) -> CollectResult:
    """Run the joint loop of the module docstring and return the dataset, the jointly trained
    model and the summary. With ``out`` the run lives in that directory; a run found there with
    the same config continues from its newest checkpoint (``resume``). ``stop_after`` ends the
    call after that many iterations in total (an interruption, for tests). ``env`` is the
    batched env to collect in (``config.num_envs`` copies; default: built from
    ``config.train``); a continuous-action env with the manipulation layout gets the skill agent
    (:mod:`cdl.policies.hippo`; an ``env.skills`` module, where it has one, gives the skills).
    A resumed run needs the same env."""
    config.validate()
    if out is None:
        return _collect(config, None, False, stop_after, env)
    path = Path(out)
    path.mkdir(parents=True, exist_ok=True)
    with DirLock(path, "collection run"):
        return _collect(config, path, resume, stop_after, env)


def _collect(
    config: CollectConfig, out: Path | None, resume: bool, stop_after: int | None, env: Any
) -> CollectResult:
    tc = config.train
    torch.set_num_threads(tc.num_threads)
    if env is None:
        env = tc.family().build(config.num_envs, tc.seed, tc.env_arguments())
    elif int(env.num_envs) != config.num_envs:
        raise ValueError(f"env has {env.num_envs} copies but num_envs={config.num_envs}")
    truth = env.ground_truth_graph() if hasattr(env, "ground_truth_graph") else None
    run = _Run(config, env)
    total = config.iterations(episode_length(env))
    writer = None
    if out is not None:
        config_path = out / "collect_config.json"
        if resume and config_path.exists() and _restore(out, run):
            pass
        else:
            for stale in (out / "checkpoints").glob("iter-*.pt"):
                stale.unlink()
            (out / "checkpoint").unlink(missing_ok=True)
            atomic_json(config_path, config.to_dict())
        (out / "data").mkdir(exist_ok=True)
        write_spec(out / "data", run.spec, tc.env, tc.env_arguments())
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"), purge_step=run.iteration)
    bar = progress(
        total, initial=run.iteration, enabled=config.progress, unit="iter", desc="collect"
    )
    end = total if stop_after is None else min(total, stop_after)
    metrics: dict[str, float] = {}
    while run.iteration < end:
        chunk, record = run.collect()
        if out is not None:
            write_chunk(out / "data", run.iteration, **chunk)
        run.chunks.append(chunk)
        t0 = time.perf_counter()
        info = run.update_model()
        t1 = time.perf_counter()
        reward = run.rewards(chunk)
        t2 = time.perf_counter()
        ppo_info = run.update_policy(chunk, record, reward) if record else {}
        t3 = time.perf_counter()
        run.timing["cdl"] += t1 - t0
        run.timing["reward"] += t2 - t1
        run.timing["ppo"] += t3 - t2
        metrics = _graph_metrics(run.model, truth)
        if writer is not None:
            step = run.iteration
            writer.add_scalar("collect/intrinsic_reward", float(reward.mean()), step)
            writer.add_scalar("collect/cdl_loss", float(info.get("loss", np.nan)), step)
            for key, value in {**metrics, **ppo_info}.items():
                writer.add_scalar(f"collect/{key}", value, step)
            _log_choices(writer, record, step)
        bar.set_postfix(
            {"reward": f"{reward.mean():.3f}", "f1": f"{metrics.get('f1', 0):.3f}"}, refresh=False
        )
        bar.update(1)
        run.iteration += 1
        if out is not None and (
            run.iteration % config.checkpoint_every == 0 or run.iteration == end
        ):
            _save(out, run)
    bar.close()
    if writer is not None:
        writer.close()
    data = run.dataset()
    summary = _summary(config, run, data, truth)
    if out is not None and run.iteration == total:
        manifest = [(CHUNK_PATTERN.format(i), len(c["episode"])) for i, c in enumerate(run.chunks)]
        write_spec(out / "data", run.spec, tc.env, tc.env_arguments(), chunks=manifest)
        atomic_json(out / "result.json", summary)
    return CollectResult(data, run.model, summary)


def _summary(
    config: CollectConfig, run: _Run, data: TransitionDataset, truth: npt.NDArray[np.bool_] | None
) -> dict[str, Any]:
    from cdl.policies.procrastination import choice_shares

    return {
        "policy": config.policy,
        "transitions": len(data),
        "iterations": run.iteration,
        "updates": run.updates,
        "metrics": _graph_metrics(run.model, truth),
        "graph": None if (g := run.model.causal_graph()) is None else g.tolist(),
        "truth": None if truth is None else truth.tolist(),
        "choices": choice_shares(data, run.env),
        "timing_s": {k: round(v, 4) for k, v in run.timing.items()},
        "config": config.to_dict(),
    }
