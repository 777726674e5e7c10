"""The causal table-top scene of the paper's manipulation environment, on robosuite.

Sec. 4.1 and App. C.1.2 of Wang et al. (2022): a robot arm (UR5e with a two-finger Rethink
gripper, OSC_POSITION control at 10 Hz) on a table with

* ``mov``: a cube the robot can push, grasp and lift (a free body);
* ``unm``: a cube fixed to the table (a mocap body placed once per episode: nothing moves it);
* ``rand``: a cube on a random walk the robot cannot move (a mocap body: it is kinematic, so it
  pushes ``mov`` and blocks the arm, but contacts never move it);
* ``mkr1-3``: three flat visual markers (no collision geometry) on random walks.

Coordinates are in the *table frame*: the centre of the table top is ``(0, 0, 0)``, ``x`` along
the table's width (away from the robot), ``y`` along its length, ``z`` up. Per episode the three
cubes reset uniformly in ``[-0.3, 0.3] x [-0.4, 0.4]`` with their centres at least
``min_separation`` apart (rejection sampling), the markers in ``[-0.35, 0.35] x [-0.5, 0.5]``.
Every step ``rand`` moves by ``N(0, 4e-6)`` (variance) per horizontal axis and each marker by
``N(0, 1e-4)``, both clipped to their reset ranges. The commanded end-effector displacement is
clipped so that the target stays in the box ``[-0.3, 0.3] x [-0.4, 0.4] x [0, 0.2]``.

The state is read straight from mujoco's ``sim.data`` arrays (robosuite's observables are
disabled: they cost time and are not needed), see :meth:`TableTopScene.state`.
"""

from __future__ import annotations

import copy
import logging
import os
from collections import OrderedDict
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numba
import numpy as np
import numpy.typing as npt
import robosuite.macros
from robosuite.controllers import load_composite_controller_config, load_part_controller_config
from robosuite.environments.manipulation.manipulation_env import (
    ManipulationEnv as _RobosuiteManipulationEnv,
)
from robosuite.models.arenas import TableArena
from robosuite.models.objects import BoxObject, CylinderObject
from robosuite.models.tasks import ManipulationTask
from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error

from cdl.envs.manipulation.layout import (
    CUBE_HALF_SIZE,
    EEF_HIGH,
    EEF_LOW,
    MARKER_HALF_HEIGHT,
    MARKER_HIGH,
    MARKER_LOW,
    MARKER_RADIUS,
    MARKER_STEP_VARIANCE,
    MAX_DISPLACEMENT,
    OBJECT_HIGH,
    OBJECT_LOW,
    RAND_STEP_VARIANCE,
)

logging.getLogger("robosuite_logs").setLevel(logging.WARNING)

__all__ = [
    "CUBE_HALF_SIZE",
    "EEF_HIGH",
    "EEF_LOW",
    "MARKER_HIGH",
    "MARKER_LOW",
    "MAX_DISPLACEMENT",
    "OBJECT_HIGH",
    "OBJECT_LOW",
    "TableTopScene",
    "osc_position_config",
]

TABLE_TOP = np.array([0.0, 0.0, 0.8])
TABLE_FULL_SIZE = (0.8, 1.2, 0.05)
ROBOT_BASE_X = -0.5
"""World x of the robot base: 6 cm nearer the table than robosuite's default so that the UR5e
reaches every corner of the end-effector box."""


def osc_position_config(robot: str = "UR5e") -> dict[str, Any]:
    """robosuite 1.5 composite controller config: the robot's BASIC config with its arm on
    OSC_POSITION (delta input in ``[-1, 1]``, ``MAX_DISPLACEMENT`` metres per unit) and the
    default GRIP gripper controller (``-1`` open, ``+1`` closed)."""
    config = load_composite_controller_config(robot=robot)
    arm = load_part_controller_config(default_controller="OSC_POSITION")
    arm["gripper"] = {"type": "GRIP"}
    arm["output_max"] = [MAX_DISPLACEMENT] * 3
    arm["output_min"] = [-MAX_DISPLACEMENT] * 3
    config["body_parts"]["right"] = arm
    return config


def _absolute_gripper_command(action: npt.NDArray[np.floating]) -> npt.NDArray[np.floating]:
    """Map the gripper action straight to the two finger actuators (``-1`` open, ``+1`` closed).

    robosuite's Rethink gripper *integrates* its action (``+-0.2`` per step), a hidden state the
    23 variables do not show; an absolute command keeps the state Markov and matches the paper's
    "degree to which the gripper is opened".
    """
    command = float(np.clip(action[0], -1.0, 1.0))
    return np.array([command, -command])


@numba.njit(cache=True)
def _osc_kernel(
    jacp: np.ndarray,
    jacr: np.ndarray,
    mass_full: np.ndarray,
    qpos: np.ndarray,
    qvel: np.ndarray,
    site_xpos: np.ndarray,
    site_xmat: np.ndarray,
    qfrc_bias: np.ndarray,
    site: int,
    qpos_index: np.ndarray,
    qvel_index: np.ndarray,
    origin_pos: np.ndarray,
    origin_ori: np.ndarray,
    goal_pos: np.ndarray,
    goal_ori: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    initial_joint: np.ndarray,
    ctrl: np.ndarray,
    actuators: np.ndarray,
    ctrl_low: np.ndarray,
    ctrl_high: np.ndarray,
) -> None:
    """The arm torques of robosuite's OSC controller (``OSC.run_controller`` with fixed
    impedance, no interpolator, decoupled position / orientation, a base fixed to the world),
    operation for operation, on mujoco's full Jacobians and mass matrix of the current state.

    It calls robosuite's own numba-compiled ``orientation_error``, ``opspace_matrices`` and
    ``nullspace_torques`` and keeps robosuite's array layouts (C-ordered Jacobians, ``J.T`` as a
    transposed view), so that BLAS takes the same paths and the result is bit-identical. The
    torques are clipped to the actuators' control range and written to ``ctrl``, as robosuite's
    ``FixedBaseRobot.control`` does.
    """
    n = qvel_index.shape[0]
    j_pos = np.empty((3, n))
    j_ori = np.empty((3, n))
    j_full = np.empty((6, n))
    for r in range(3):
        for c in range(n):
            j_pos[r, c] = jacp[r, qvel_index[c]]
            j_ori[r, c] = jacr[r, qvel_index[c]]
            j_full[r, c] = j_pos[r, c]
            j_full[r + 3, c] = j_ori[r, c]
    pos_vel = np.dot(jacp, qvel)
    ori_vel = np.dot(jacr, qvel)
    mass = np.empty((n, n))
    q = np.empty(n)
    qd = np.empty(n)
    bias = np.empty(n)
    for r in range(n):
        q[r] = qpos[qpos_index[r]]
        qd[r] = qvel[qvel_index[r]]
        bias[r] = qfrc_bias[qvel_index[r]]
        for c in range(n):
            mass[r, c] = mass_full[qvel_index[r], qvel_index[c]]
    ref_pos = site_xpos[site].copy()
    ref_ori = site_xmat[site].copy().reshape((3, 3))
    desired_pos = origin_pos + np.dot(origin_ori, goal_pos)
    ori_error = orientation_error(np.dot(origin_ori, goal_ori), ref_ori)
    # The controller's base site is fixed to the world: its velocity is exactly zero.
    force = (desired_pos - ref_pos) * kp[0:3] + (-(pos_vel - 0.0)) * kd[0:3]
    torque = ori_error * kp[3:6] + (-(ori_vel - 0.0)) * kd[3:6]
    _, lambda_pos, lambda_ori, nullspace = opspace_matrices(mass, j_full, j_pos, j_ori)
    wrench = np.concatenate((np.dot(lambda_pos, force), np.dot(lambda_ori, torque)))
    torques = np.dot(j_full.T, wrench) + bias
    torques += nullspace_torques(mass, nullspace, initial_joint, q, qd)
    for k in range(actuators.shape[0]):
        ctrl[actuators[k]] = min(max(torques[k], ctrl_low[k]), ctrl_high[k])


def _plain_value(value: Any, views: list[npt.NDArray[Any]]) -> bool:
    """Whether a controller attribute is state a snapshot copies: an array that is not a view
    of ``MjData`` (those are restored with the data), a scalar, a string or None."""
    if isinstance(value, np.ndarray):
        return not any(np.may_share_memory(value, v) for v in views)
    return value is None or isinstance(value, (bool, int, float, str, np.generic))


class TableTopScene(_RobosuiteManipulationEnv):
    """One robosuite simulation of the causal table-top scene (not a gymnasium env; see
    :class:`cdl.envs.manipulation.ManipulationEnv`).

    Args:
        robot: robosuite robot name (the paper: UR5e).
        horizon: episode length in steps (truncation is handled by the caller).
        control_freq: policy steps per second (the paper: 10 Hz).
        min_separation: smallest distance between the reset centres of two cubes (metres).
        seed: seed of the scene's random stream (robot noise, placements, random walks).
        fast: step through :meth:`_fast_step` (robosuite's OSC arithmetic compiled in one
            numba kernel for the sub-steps that are not policy steps; the trajectories are
            bit-identical, a test checks it). False uses robosuite's own ``step``.
    """

    def __init__(
        self,
        robot: str = "UR5e",
        horizon: int = 250,
        control_freq: int = 10,
        min_separation: float = 0.1,
        seed: int | None = None,
        fast: bool = True,
    ) -> None:
        self.min_separation = float(min_separation)
        # The kernel calls robosuite's control utilities, which are numba functions unless
        # robosuite's macros turn numba off; then robosuite's own step is used.
        self.fast = bool(fast) and bool(robosuite.macros.ENABLE_NUMBA)
        super().__init__(
            robots=robot,
            controller_configs=osc_position_config(robot),
            gripper_types="RethinkGripper",
            initialization_noise="default",
            use_camera_obs=False,
            has_renderer=False,
            has_offscreen_renderer=False,
            control_freq=control_freq,
            horizon=horizon,
            ignore_done=True,
            hard_reset=False,
            seed=seed,
        )

    # --- robosuite hooks --------------------------------------------------------------------

    def _load_model(self) -> None:
        super()._load_model()
        robot = self.robots[0]
        robot.robot_model.set_base_xpos([ROBOT_BASE_X, 0.0, 0.0])
        robot.gripper["right"].format_action = _absolute_gripper_command
        arena = TableArena(table_full_size=TABLE_FULL_SIZE, table_offset=TABLE_TOP)
        arena.set_origin([0, 0, 0])
        size = [CUBE_HALF_SIZE] * 3
        self.mov = BoxObject("mov", size=size, rgba=[0.85, 0.1, 0.1, 1], density=500)
        self.unm = BoxObject("unm", size=size, rgba=[0.1, 0.7, 0.1, 1], joints=None)
        self.rand = BoxObject("rand", size=size, rgba=[0.1, 0.2, 0.85, 1], joints=None)
        colors = ([0.9, 0.9, 0.1, 1], [0.9, 0.5, 0.1, 1], [0.7, 0.1, 0.8, 1])
        self.markers = [
            CylinderObject(
                f"mkr{k + 1}",
                size=[MARKER_RADIUS, MARKER_HALF_HEIGHT],
                rgba=rgba,
                joints=None,
                obj_type="visual",
            )
            for k, rgba in enumerate(colors)
        ]
        for obj in (self.unm, self.rand, *self.markers):
            obj.get_obj().set("mocap", "true")
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[r.robot_model for r in self.robots],
            mujoco_objects=[self.mov, self.unm, self.rand, *self.markers],
        )

    def _setup_references(self) -> None:
        super()._setup_references()
        model = self.sim.model
        robot = self.robots[0]
        self._eef_site = robot.eef_site_id["right"]
        self._gripper_qpos = np.array(robot._ref_gripper_joint_pos_indexes["right"])
        self._gripper_qvel = np.array(robot._ref_gripper_joint_vel_indexes["right"])
        self._arm_qpos = np.array(robot._ref_joint_pos_indexes, dtype=np.int64)
        self._arm_qvel = np.array(robot._ref_joint_vel_indexes, dtype=np.int64)
        joint = model.joint_name2id(self.mov.joints[0])
        self._mov_qpos = int(model.jnt_qposadr[joint])
        self._mov_qvel = int(model.jnt_dofadr[joint])
        self._mov_body = model.body_name2id(self.mov.root_body)
        bodies = [model.body_name2id(o.root_body) for o in (self.unm, self.rand, *self.markers)]
        self._mocap = np.array([model._model.body_mocapid[b] for b in bodies])
        self._mj_model, self._mj_data = model._model, self.sim.data._data
        self._arm_actuators = np.array(robot._ref_actuators_indexes_dict["right"], dtype=np.int64)
        self._arm_ctrl_range = model.actuator_ctrlrange[self._arm_actuators].T.copy()
        self._gripper_actuators = np.array(robot._ref_actuators_indexes_dict["right_gripper"])
        self._gripper_ctrl_range = model.actuator_ctrlrange[self._gripper_actuators].T.copy()
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._mass = np.zeros((model.nv, model.nv))
        self._substeps = round(self.control_timestep / self.model_timestep)
        self._mocap_z = np.array(
            [CUBE_HALF_SIZE, CUBE_HALF_SIZE] + [MARKER_HALF_HEIGHT] * len(self.markers)
        )

    def _setup_observables(self) -> OrderedDict[str, Any]:
        return OrderedDict()

    def _reset_internal(self) -> None:
        super()._reset_internal()
        cubes = self._sample_cube_positions()
        data = self.sim.data
        data.qpos[self._mov_qpos : self._mov_qpos + 7] = [*(TABLE_TOP + cubes[0]), 1, 0, 0, 0]
        data.qvel[self._mov_qvel : self._mov_qvel + 6] = 0.0
        markers = self.rng.uniform(MARKER_LOW, MARKER_HIGH, size=(len(self.markers), 2))
        xy = np.concatenate([cubes[1:, :2], markers])
        pos = np.concatenate([xy, self._mocap_z[:, None]], axis=1)
        data.mocap_pos[self._mocap] = TABLE_TOP + pos

    def reward(self, action: object = None) -> float:
        """robosuite's per-step reward; unused (tasks live in :mod:`.tasks`)."""
        return 0.0

    def _check_success(self) -> bool:
        return False

    # --- cdl API ----------------------------------------------------------------------------

    def seed_scene(self, seed: int) -> None:
        """Restart the scene's random stream (used before :meth:`reset`)."""
        self.rng = np.random.default_rng(seed)

    def state(self, out: npt.NDArray[np.floating] | None = None) -> npt.NDArray[np.floating]:
        """The 23 state variables in table coordinates: eef (3), gripper finger joints (2),
        mov, unm, rand, mkr1, mkr2, mkr3 positions (3 each)."""
        data = self.sim.data
        if out is None:
            out = np.empty(23)
        out[0:3] = data.site_xpos[self._eef_site] - TABLE_TOP
        out[3:5] = data.qpos[self._gripper_qpos]
        out[5:8] = data.qpos[self._mov_qpos : self._mov_qpos + 3] - TABLE_TOP
        out[8:23] = (data.mocap_pos[self._mocap] - TABLE_TOP).ravel()
        return out

    def step_atomic(self, action: npt.NDArray[np.floating]) -> None:
        """One control step (``1 / control_freq`` s): random walks, then the clipped action.

        ``action`` is ``(dx, dy, dz, gripper)`` in ``[-1, 1]``; the displacement is clipped so
        that the end-effector's target ``eef + MAX_DISPLACEMENT * (dx, dy, dz)`` stays in the
        box ``EEF_LOW .. EEF_HIGH``.
        """
        data = self.sim.data
        eef = data.site_xpos[self._eef_site] - TABLE_TOP
        command = np.clip(action, -1.0, 1.0)
        target = np.clip(eef + MAX_DISPLACEMENT * command[:3], EEF_LOW, EEF_HIGH)
        command[:3] = np.clip((target - eef) / MAX_DISPLACEMENT, -1.0, 1.0)
        self._random_walks()
        if self.fast:
            self._fast_step(command)
        else:
            self.step(command)

    def set_state(self, state: npt.NDArray[np.floating]) -> None:
        """Put the scene into ``state`` (23 table-frame values) and restart the episode clock.

        The arm is placed by damped least-squares inverse kinematics on the end-effector
        position (keeping the current gripper orientation), the finger joints, ``mov`` (upright,
        at rest) and the mocap bodies are set directly; all velocities are zeroed.
        """
        data = self.sim.data
        self._inverse_kinematics(TABLE_TOP + state[0:3])
        data.qpos[self._gripper_qpos] = state[3:5]
        data.qpos[self._mov_qpos : self._mov_qpos + 7] = [*(TABLE_TOP + state[5:8]), 1, 0, 0, 0]
        data.qvel[:] = 0.0
        data.mocap_pos[self._mocap] = TABLE_TOP + state[8:23].reshape(-1, 3)
        self.sim.forward()
        self.robots[0].part_controllers["right"].reset_goal()
        self.timestep = 0
        self.cur_time = 0.0

    # --- exact copies -----------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """Everything the scene's next steps depend on, as plain picklable values.

        * MuJoCo: the integration state (``mj_getState`` with ``mjSTATE_INTEGRATION``: time,
          ``qpos``, ``qvel``, ``act``, ``ctrl``, ``qacc_warmstart``, applied forces, mocap
          poses, ...) and every other fixed-size array of ``MjData``, the derived quantities of
          the last sub-step included. Those matter: after ``mj_step`` the positions
          (``site_xpos``, read by :meth:`state` and :meth:`step_atomic`) belong to the ``qpos``
          of the last sub-step before its integration, so recomputing them from the restored
          ``qpos`` would give other numbers. The arena (contacts, constraint rows) is not
          copied: ``mj_step`` rebuilds it from the state before reading it.
        * robosuite: the plain attributes (arrays and scalars) of the composite controller, its
          part controllers (OSC goal position and orientation, reference pose, joint state,
          Jacobians, mass matrix, ``new_update``) and the gripper models, copied together so
          that arrays shared between attributes stay shared; the robot's history buffers; the
          episode clock (``timestep``, ``cur_time``, ``done``).
        * the scene's random stream (random walks, placements, initialization noise).

        Raises TypeError for a controller with an interpolator: its state is not copied.
        """
        model, data = self._mj_model, self._mj_data
        robot = self.robots[0]
        for name, part in robot.composite_controller.part_controllers.items():
            for attr in ("interpolator", "interpolator_pos", "interpolator_ori"):
                if getattr(part, attr, None) is not None:
                    raise TypeError(
                        f"TableTopScene cannot be copied exactly: controller {name!r} has an "
                        f"{attr}, whose state a snapshot does not hold"
                    )
        kind = mujoco.mjtState.mjSTATE_INTEGRATION
        integration = np.empty(mujoco.mj_stateSize(model, kind))
        mujoco.mj_getState(model, data, integration, kind)
        derived = {name: np.array(getattr(data, name)) for name in self._fixed_data_fields()}
        views = [v for v in (getattr(data, n) for n in dir(data)) if isinstance(v, np.ndarray)]
        plain = {
            key: {k: v for k, v in vars(obj).items() if _plain_value(v, views)}
            for key, obj in self._controller_objects().items()
        }
        history = {k: v for k, v in vars(robot).items() if k.startswith("recent_")}
        return {
            "integration": integration,
            "derived": derived,
            "controllers": copy.deepcopy(plain),
            "history": copy.deepcopy(history),
            "clock": (int(self.timestep), float(self.cur_time), bool(self.done)),
            "rng": copy.deepcopy(self.rng.bit_generator.state),
        }

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Put the scene into the state of a :meth:`snapshot` of a scene built with the same
        arguments (robot, control frequency); it then steps exactly as the snapshotted one."""
        model, data = self._mj_model, self._mj_data
        kind = mujoco.mjtState.mjSTATE_INTEGRATION
        integration = np.asarray(snapshot["integration"], dtype=np.float64)
        if integration.shape != (mujoco.mj_stateSize(model, kind),):
            raise ValueError(
                f"snapshot's integration state has shape {integration.shape}, this scene's "
                f"model needs ({mujoco.mj_stateSize(model, kind)},): another robot or model"
            )
        derived = snapshot["derived"]
        fields = self._fixed_data_fields()
        if set(derived) != set(fields):
            raise ValueError("snapshot's MjData fields differ from this scene's: another mujoco")
        for name in fields:
            if np.shape(derived[name]) != getattr(data, name).shape:
                raise ValueError(
                    f"snapshot's MjData.{name} has shape {np.shape(derived[name])}, this "
                    f"scene's {getattr(data, name).shape}: another robot or model"
                )
        mujoco.mj_setState(model, data, integration, kind)
        for name in fields:
            getattr(data, name)[...] = derived[name]
        plain = copy.deepcopy(snapshot["controllers"])
        for key, obj in self._controller_objects().items():
            for attr, value in plain[key].items():
                setattr(obj, attr, value)
        for attr, value in copy.deepcopy(snapshot["history"]).items():
            setattr(self.robots[0], attr, value)
        self.timestep, self.cur_time, self.done = snapshot["clock"]
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = copy.deepcopy(snapshot["rng"])

    # --- internals --------------------------------------------------------------------------

    def _fixed_data_fields(self) -> tuple[str, ...]:
        """Names of the ``MjData`` arrays whose size the model fixes (non-empty in a fresh
        ``MjData``; the arena's contact and constraint arrays are empty there)."""
        fields: tuple[str, ...] | None = getattr(self, "_data_fields", None)
        if fields is None:
            fresh = mujoco.MjData(self._mj_model)
            fields = tuple(
                name
                for name in dir(fresh)
                if not name.startswith("_")
                and isinstance(value := getattr(fresh, name), np.ndarray)
                and value.size > 0
            )
            self._data_fields = fields
        return fields

    def _controller_objects(self) -> dict[str, Any]:
        robot = self.robots[0]
        composite = robot.composite_controller
        objects: dict[str, Any] = {"composite": composite}
        objects.update({f"part:{k}": v for k, v in composite.part_controllers.items()})
        objects.update({f"gripper:{k}": v for k, v in robot.gripper.items()})
        return objects

    def _fast_step(self, action: npt.NDArray[np.floating]) -> None:
        """robosuite's ``step`` (lite physics, no observables, no renderer) with a lean path for
        the sub-steps that are not policy steps.

        At the first sub-step robosuite's own controllers set the OSC goal and the gripper
        command and compute the torques (the robot's history buffers, which only robosuite's
        observables read, are skipped). At every later sub-step robosuite recomputes only the
        arm's OSC torques (the gripper command is constant within a control step):
        :func:`_osc_kernel` repeats that arithmetic in one compiled call.
        """
        model, data = self._mj_model, self._mj_data
        robot = self.robots[0]
        composite = robot.composite_controller
        arm, gripper = (
            composite.part_controllers["right"],
            composite.part_controllers["right_gripper"],
        )
        low, high = self._arm_ctrl_range
        self.timestep += 1
        mujoco.mj_step1(model, data)
        composite.update_state()
        composite.set_goal(action)
        data.ctrl[self._arm_actuators] = np.clip(arm.run_controller(), low, high)
        grip_low, grip_high = self._gripper_ctrl_range
        data.ctrl[self._gripper_actuators] = np.clip(gripper.run_controller(), grip_low, grip_high)
        mujoco.mj_step2(model, data)
        for _ in range(self._substeps - 1):
            mujoco.mj_step1(model, data)
            self._osc_control(arm)
            mujoco.mj_step2(model, data)
        self.cur_time += self.control_timestep

    def _osc_control(self, arm: Any) -> None:
        """Write the arm's OSC torques for the current state into ``data.ctrl``."""
        model, data = self._mj_model, self._mj_data
        mujoco.mj_jacSite(model, data, self._jacp, self._jacr, self._eef_site)
        mujoco.mj_fullM(model, self._mass, data.qM)
        _osc_kernel(
            self._jacp,
            self._jacr,
            self._mass,
            data.qpos,
            data.qvel,
            data.site_xpos,
            data.site_xmat,
            data.qfrc_bias,
            self._eef_site,
            self._arm_qpos,
            self._arm_qvel,
            arm.origin_pos,
            arm.origin_ori,
            arm.goal_pos,
            arm.goal_ori,
            arm.kp,
            arm.kd,
            arm.initial_joint,
            data.ctrl,
            self._arm_actuators,
            self._arm_ctrl_range[0],
            self._arm_ctrl_range[1],
        )

    def _sample_cube_positions(self) -> npt.NDArray[np.float64]:
        while True:
            xy = self.rng.uniform(OBJECT_LOW, OBJECT_HIGH, size=(3, 2))
            gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1)[np.triu_indices(3, 1)]
            if gaps.min() >= self.min_separation:
                return np.concatenate([xy, np.full((3, 1), CUBE_HALF_SIZE)], axis=1)

    def place_markers(self, xy: npt.ArrayLike) -> None:
        """Put the markers' ``x, y`` (table frame, ``[3, 2]``) anywhere, also outside their
        range: the out-of-distribution start states of the tasks. A coordinate outside its
        range walks unclipped (see :meth:`step_atomic`), so it stays out of distribution."""
        points = np.asarray(xy, dtype=np.float64)
        markers = self._mocap[2:]
        if points.shape != (len(markers), 2) or not np.isfinite(points).all():
            raise ValueError(f"xy must be {len(markers)} x 2 finite numbers, got {xy!r}")
        self.sim.data.mocap_pos[markers, :2] = TABLE_TOP[:2] + points

    def _random_walks(self) -> None:
        # The mocap positions are in the world frame: the walks' ranges are shifted there.
        pos = self.sim.data.mocap_pos
        table = TABLE_TOP[:2]
        rand = self._mocap[1]
        step = self.rng.normal(0.0, np.sqrt(RAND_STEP_VARIANCE), 2)
        pos[rand, :2] = _walk(pos[rand, :2], step, table + OBJECT_LOW, table + OBJECT_HIGH)
        markers = self._mocap[2:]
        steps = self.rng.normal(0.0, np.sqrt(MARKER_STEP_VARIANCE), (len(markers), 2))
        pos[markers, :2] = _walk(pos[markers, :2], steps, table + MARKER_LOW, table + MARKER_HIGH)

    def _inverse_kinematics(self, target: npt.NDArray[np.floating], iterations: int = 100) -> None:
        model, data = self.sim.model._model, self.sim.data._data
        site = self._eef_site
        rotation = data.site_xmat[site].reshape(3, 3).copy()
        jacp = np.zeros((3, model.nv))
        jacr = np.zeros((3, model.nv))
        cols = self._arm_qvel
        for _ in range(iterations):
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            err_pos = target - data.site_xpos[site]
            current = data.site_xmat[site].reshape(3, 3)
            err_rot = 0.5 * (
                np.cross(current[:, 0], rotation[:, 0])
                + np.cross(current[:, 1], rotation[:, 1])
                + np.cross(current[:, 2], rotation[:, 2])
            )
            err = np.concatenate([err_pos, err_rot])
            if np.linalg.norm(err_pos) < 1e-4 and np.linalg.norm(err_rot) < 1e-3:
                break
            mujoco.mj_jacSite(model, data, jacp, jacr, site)
            jac = np.concatenate([jacp[:, cols], jacr[:, cols]])
            delta = jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), err)
            data.qpos[self._arm_qpos] += delta


def _walk(
    p: npt.NDArray[np.float64],
    step: npt.NDArray[np.float64],
    low: npt.NDArray[np.float64],
    high: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]:
    """A random-walk step clipped to ``[low, high]``; a coordinate already outside the range
    (an out-of-distribution start state) walks unclipped."""
    inside = (p >= low) & (p <= high)
    return np.where(inside, np.clip(p + step, low, high), p + step)
