"""The base of the built-in tasks: a MuJoCo scene, a mocap end-effector, a camera, oracle state.

Every task moves a kinematic (mocap) end-effector by delta actions: each
control step the target ``clip(position + clip(action), bounds)`` is reached
linearly over the physics substeps, so contacts stay gentle and stable.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from pcflow._checks import check_int
from pcflow.data.augment import Mirror
from pcflow.registry import Registry
from pcflow.sim._mujoco import import_mujoco
from pcflow.sim.camera import MujocoRGBDCamera, SimFrame

__all__ = ["TASKS", "TaskConfig", "MujocoTaskEnv"]


#: task name -> its config dataclass; ``TASKS.config(name, **options).build(image_size)`` makes the env
TASKS: Registry[TaskConfig] = Registry("task")


@dataclass(frozen=True)
class TaskConfig:
    """Options shared by every task.

    Attributes:
        max_delta: actions are clipped to ``[-max_delta, max_delta]`` metres per
            control step on every axis.
        control_dt: seconds per control step (one action, one frame).
        physics_dt: MuJoCo timestep; ``control_dt / physics_dt`` substeps per action.
        camera: name of the camera that renders the frames.
    """

    name: ClassVar[str] = ""
    PRESETS: ClassVar[dict[str, dict]] = {}

    max_delta: float = 0.03
    control_dt: float = 0.1
    physics_dt: float = 0.002
    camera: str = "front"

    def __post_init__(self) -> None:
        for name in ("max_delta", "control_dt", "physics_dt"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{type(self).__name__}.{name} must be a positive number, got {value!r}")
        substeps = self.control_dt / self.physics_dt
        if abs(substeps - round(substeps)) > 1e-6:
            raise ValueError(
                f"control_dt ({self.control_dt}) must be a whole multiple of physics_dt ({self.physics_dt})"
            )

    @property
    def mirror(self) -> Mirror | None:
        """The task's reflection symmetry as a data augmentation (``pcflow.data.augment``), or None
        when its scene or physics are not mirror-symmetric."""
        return None

    def build(self, image_size: int = 128) -> MujocoTaskEnv:
        """The environment, rendering ``image_size`` square frames (reset to seed 0)."""
        raise NotImplementedError(f"{type(self).__name__} must implement build()")


class MujocoTaskEnv:
    """A built-in task. Subclasses define the scene, its randomisation, the goal and an expert.

    Use ``pcflow.sim.make_env`` to build one. ``step`` does not render:
    call ``render`` for a frame (it costs far more than the physics).

    Attributes:
        config: the task's config dataclass.
        model, data: the MuJoCo model and data.
        camera: the ``MujocoRGBDCamera`` that renders ``config.camera``.
        action_dim: length of an action; ``action_low`` / ``action_high`` its bounds.
        effector_low, effector_high: ``(action_dim,)`` bounds of the end-effector position.
    """

    #: the mocap body moved by the actions (a body name in the XML)
    effector_body = "effector"

    def __init__(self, config: TaskConfig, image_size: int = 128) -> None:
        mujoco = import_mujoco()
        self._mujoco = mujoco
        self.config = config
        self.model = mujoco.MjModel.from_xml_string(self._xml())
        self.model.opt.timestep = config.physics_dt
        self.data = mujoco.MjData(self.model)
        self.substeps = int(round(config.control_dt / config.physics_dt))
        self.camera = MujocoRGBDCamera(self.model, config.camera, width=image_size, height=image_size)
        effector_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, self.effector_body)
        self._mocap_id = int(self.model.body_mocapid[effector_id])
        self.action_high = np.full(self.action_dim, config.max_delta)
        self.action_low = -self.action_high
        self.body_names = [mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, i) or f"body{i}"
                           for i in range(self.model.nbody)]
        self._bind()
        self.reset(0)

    @property
    def effector_bodies(self) -> list[str]:
        """The bodies that move with the actions (names in ``body_names``): the mocap effector here;
        recorded in each episode's metadata, so metrics and training tell the effector from the objects
        (``pcflow.data.bodies``)."""
        return [self.effector_body]

    # ------------------------------------------------------------ to override
    action_dim: int
    effector_low: np.ndarray
    effector_high: np.ndarray

    def _xml(self) -> str:
        """The task's MJCF (a camera named ``config.camera`` and a mocap body ``effector``)."""
        raise NotImplementedError

    def _bind(self) -> None:
        """Look up the task's ids in the freshly built model (before the first reset)."""

    def _randomize(self, rng: np.random.Generator) -> None:
        """Set a random layout, colours and goal in ``self.data`` / ``self.model`` after ``mj_resetData``."""
        raise NotImplementedError

    def goal_distance(self) -> np.ndarray:
        """``(K,)`` distance of each goal object to its goal, metres."""
        raise NotImplementedError

    def success(self) -> bool:
        """Whether every object is within the task's tolerance of its goal."""
        raise NotImplementedError

    def expert_action(self) -> np.ndarray:
        """``(action_dim,)`` a scripted goal-directed action from the current state."""
        raise NotImplementedError

    def goal(self) -> np.ndarray:
        """The goal of the current episode (task-specific layout, float64)."""
        raise NotImplementedError

    @property
    def goal_body_names(self) -> tuple[str, ...]:
        """The bodies ``goal_distance`` measures, in its order (names in ``body_names``)."""
        raise NotImplementedError(f"{type(self).__name__} defines no goal bodies")

    def goal_state(self) -> np.ndarray:
        """``(S,)`` the current state with the task's objects at their goals, velocities zero, the
        effector where a straight push/pull would leave it; feed it to ``set_state``.

        The live state is left untouched (build it with ``_state_with``).
        """
        raise NotImplementedError(f"{type(self).__name__} defines no goal configuration")

    # ------------------------------------------------------------------ API
    def reset(self, seed: int) -> None:
        """Reset to the seeded initial layout and goal (same seed, same episode)."""
        self.seed = check_int("seed", seed, minimum=None)
        self._mujoco.mj_resetData(self.model, self.data)
        self._randomize(np.random.default_rng(self.seed))
        self._mujoco.mj_forward(self.model, self.data)

    def effector_position(self) -> np.ndarray:
        """``(action_dim,)`` the end-effector's position on the actuated axes."""
        return self.data.mocap_pos[self._mocap_id, : self.action_dim].copy()

    def _toward(self, target: np.ndarray) -> np.ndarray:
        """The action moving the effector straight toward ``target``, shortened to fit the bounds.

        Scaled rather than clipped per axis, so its direction is kept.
        """
        delta = target - self.effector_position()
        largest = np.abs(delta).max()
        return delta if largest <= self.config.max_delta else delta * (self.config.max_delta / largest)

    def check_action(self, action) -> np.ndarray:
        """``action`` as a float64 ``(action_dim,)`` array, or a ``ValueError`` naming what is wrong."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError(f"action must be finite, got {action}")
        return action

    def step(self, action) -> None:
        """Apply one ``(action_dim,)`` delta action (clipped) for ``control_dt`` seconds."""
        action = self.check_action(action)
        start = self.effector_position()
        target = np.clip(start + np.clip(action, self.action_low, self.action_high),
                         self.effector_low, self.effector_high)
        for k in range(1, self.substeps + 1):
            self.data.mocap_pos[self._mocap_id, : self.action_dim] = start + (k / self.substeps) * (target - start)
            self._mujoco.mj_step(self.model, self.data)
        # mj_step leaves the kinematics (xpos, cam_xpos) at the pre-integration
        # state; recompute them so renders and poses show the state after the step.
        self._mujoco.mj_forward(self.model, self.data)

    def render(self) -> SimFrame:
        """RGB, depth, segmentation, camera and body poses of the current state."""
        return self.camera.render(self.data)

    def _state_slices(self) -> dict[str, slice]:
        """Where each part of ``get_state`` sits, keyed by its ``MjData`` field, in order."""
        m = self.model
        sizes = {"time": 1, "qpos": m.nq, "qvel": m.nv, "act": m.na, "qacc_warmstart": m.nv, "ctrl": m.nu,
                 "mocap_pos": 3 * m.nmocap, "mocap_quat": 4 * m.nmocap}
        slices, start = {}, 0
        for name, size in sizes.items():
            slices[name] = slice(start, start + int(size))
            start += int(size)
        return slices

    def get_state(self) -> np.ndarray:
        """``(S,)`` float64 full simulator state: time, qpos, qvel, act, warm start, ctrl, mocap.

        The solver's warm start is included so ``set_state`` reproduces
        the following steps bitwise.
        """
        d = self.data
        return np.concatenate([np.ravel(getattr(d, name)) for name in self._state_slices()]).astype(np.float64)

    def set_state(self, state) -> None:
        """Restore a state from ``get_state`` (of an env of the same task and config)."""
        state = np.asarray(state, dtype=np.float64)
        m, d = self.model, self.data
        where = self._state_slices()
        size = where["mocap_quat"].stop
        if state.shape != (size,):
            raise ValueError(f"state must have shape ({size},) for this task, got {state.shape}")
        d.time = state[where["time"]][0]
        for name in ("qpos", "qvel", "act", "qacc_warmstart", "ctrl"):
            getattr(d, name)[:] = state[where[name]]
        d.mocap_pos[:] = state[where["mocap_pos"]].reshape(-1, 3)
        d.mocap_quat[:] = state[where["mocap_quat"]].reshape(-1, 4)
        self._mujoco.mj_forward(m, d)

    def _state_with(self, qpos: dict | None = None, effector=None) -> np.ndarray:
        """``(S,)`` the current state with the velocities zeroed and the given positions set.

        The helper of ``goal_state``; the live state is left untouched.

        Args:
            qpos: ``{address: values}``: ``qpos[address : address + len(values)] = values`` (a
                scalar sets one entry); addresses as in ``model.jnt_qposadr``.
            effector: the effector's mocap position on its first ``len(effector)`` axes (the
                others kept); None keeps it.
        """
        state = self.get_state()
        where = self._state_slices()
        state[where["qvel"]] = 0.0
        for address, values in (qpos or {}).items():
            values = np.atleast_1d(np.asarray(values, dtype=np.float64))
            if values.ndim != 1 or not 0 <= address <= self.model.nq - len(values):
                raise ValueError(f"qpos[{address}:{address + len(values)}] lies outside qpos ({self.model.nq},)")
            start = where["qpos"].start + address
            state[start: start + len(values)] = values
        if effector is not None:
            effector = np.asarray(effector, dtype=np.float64)
            if effector.ndim != 1 or len(effector) > 3:
                raise ValueError(f"effector must have at most 3 coordinates, got shape {effector.shape}")
            start = where["mocap_pos"].start + 3 * self._mocap_id
            state[start: start + len(effector)] = effector
        return state

    def close(self) -> None:
        """Free the renderer."""
        self.camera.close()
