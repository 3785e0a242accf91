"""robosuite (Panda arm) scenes as pcflow tasks: ``robosuite-lift`` (any robosuite environment) and ``robosuite-push``.

robosuite builds and steps the scene (its robot models, its controllers); pcflow
renders it with ``MujocoRGBDCamera`` straight from robosuite's
MuJoCo ``MjModel``/``MjData``, so frames carry depth, body segmentation and
ground-truth flow like the built-in tasks. robosuite 1.5 needs MuJoCo 3.x
(``pip install 'pcflow[robosuite]'``); it is imported on first use only.

Actions are ``(dx, dy, dz, grip)``: an end-effector displacement in metres in the
robot base frame (world axes in robosuite's table scenes), at most
``max_delta`` per axis, fed to robosuite's ``OSC_POSITION`` controller, and a
gripper command whose sign closes (+) or opens (-) it (robosuite's grippers
act on the sign). See ``docs/robosuite.md``.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import numpy as np

from pcflow._checks import check_int
from pcflow._optional import require
from pcflow.sim._mujoco import import_mujoco
from pcflow.sim.camera import MujocoRGBDCamera
from pcflow.sim.env import TASKS, MujocoTaskEnv, TaskConfig
from pcflow.sim.push import PALETTE

__all__ = ["PUSH_ENV_NAME", "RobosuiteConfig", "RobosuiteEnv", "RobosuiteLiftEnv", "RobosuitePushConfig",
           "RobosuitePushEnv", "VP2_CAMERA"]

#: the robosuite environment class ``robosuite-push`` registers (robosuite keeps a registry by class name)
PUSH_ENV_NAME = "PcflowPush"

#: VP2's robosuite camera, added to the push scene: name, position and (w, x, y, z) orientation
#: as in the table arena of VP2's robosuite fork (github s-tian/robosuite)
VP2_CAMERA = ("agentview_shift_2", (0.6758858572576728, 0.0, 1.251269639768581),
              (0.6325998902320862, 0.31593844294548035, 0.31593817472457886, 0.6326003670692444))

#: controllers an action maps onto: (dx, dy, dz) through robosuite's operational-space position controller
CONTROLLERS = ("OSC_POSITION",)

# Block density, kg/m^3: an 8 cm block weighs 0.1 kg, light enough for the arm to push at ~1 cm a step
# (VP2's fork tried densities from 125 to 1000).
_BLOCK_DENSITY = 200

# Height of the Panda hand's underside above the eef site, plus a margin, metres.
_HAND_CLEARANCE = 0.028

# Friction of the blocks on the table and the fingers. It is theirs, not the table's 1.0 (MuJoCo takes
# the larger of two geoms' unless one has priority): with 1.0, a block pushed on its upper half tips.
_BLOCK_FRICTION = 0.5

# How many times over the scripted policies command the remaining displacement (see _move_toward).
_REACH_GAIN = 3.0

# Most steps the arm may take at reset to get behind the block to push (it covers ~1 cm a step).
_APPROACH_STEPS = 80

# Layouts robosuite draws (in the seeded stream) until one makes a push task.
_LAYOUT_TRIES = 5

# Half the thickness of the Panda's closed fingers seen from a block face, metres (with a little clearance).
_FINGER_REACH = 0.02


@dataclass(frozen=True)
class _RobosuiteOptions(TaskConfig):
    """Options shared by the robosuite tasks (and ``TaskConfig``'s).

    Attributes:
        robot: a robosuite robot with one arm (``robosuite.ALL_ROBOTS``), e.g. ``"Panda"``, ``"Sawyer"``.
        controller: how ``(dx, dy, dz)`` drives the arm; ``"OSC_POSITION"`` (robosuite's
            operational-space position controller, delta input; it holds the
            orientation of each step's start, so the gripper can drift slowly).
        max_delta: largest end-effector displacement commanded per step and axis, metres
            (the controller's ``output_max``; the arm covers ~25 % of it in a 20 Hz step).
        control_dt: seconds per action (robosuite's ``1 / control_freq``).
        physics_dt: robosuite's MuJoCo timestep; it is fixed at 0.002 s.
        camera: a camera of the scene (robosuite's: ``agentview``, ``frontview``, ``birdview``,
            ``sideview``, ``robot0_robotview``, ``robot0_eye_in_hand``).
        hide_helpers: render robosuite's visual meshes only (geom group 1): its collision
            geoms (group 0), its visualisation geoms (group 2: the mocap target markers),
            every site (grip indicators) and every transparent geom are left out of RGB,
            depth and segmentation alike.
        workspace_low, workspace_high: ``(x, y, z)`` box the end effector is kept in, relative
            to the table top's centre, metres.
        initialization_noise: std of robosuite's Gaussian noise on the initial joint angles, radians.
    """

    robot: str = "Panda"
    controller: str = "OSC_POSITION"
    max_delta: float = 0.05
    control_dt: float = 0.05
    physics_dt: float = 0.002
    camera: str = "agentview"
    hide_helpers: bool = True
    workspace_low: tuple[float, float, float] = (-0.3, -0.3, 0.0)
    workspace_high: tuple[float, float, float] = (0.3, 0.3, 0.35)
    initialization_noise: float = 0.02

    def __post_init__(self) -> None:
        super().__post_init__()
        name = type(self).__name__
        if self.physics_dt != 0.002:
            raise ValueError(f"{name}.physics_dt must be 0.002: robosuite fixes its timestep, got {self.physics_dt}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"{name}.controller must be one of {list(CONTROLLERS)}, got {self.controller!r}")
        low, high = np.asarray(self.workspace_low, float), np.asarray(self.workspace_high, float)
        if low.shape != (3,) or high.shape != (3,) or not (low < high).all():
            raise ValueError(f"{name}.workspace_low must lie below workspace_high on x, y and z, got "
                             f"{self.workspace_low} and {self.workspace_high}")
        if not isinstance(self.hide_helpers, bool):
            raise ValueError(f"{name}.hide_helpers must be True or False, got {self.hide_helpers!r}")
        if not (isinstance(self.initialization_noise, (int, float)) and 0 <= self.initialization_noise <= 0.5):
            raise ValueError(f"{name}.initialization_noise must lie in [0, 0.5] rad, got {self.initialization_noise!r}")

    @property
    def control_freq(self) -> float:
        return 1.0 / self.control_dt


@TASKS.register("robosuite-lift")
@dataclass(frozen=True)
class RobosuiteConfig(_RobosuiteOptions):
    """``robosuite-lift``: any robosuite environment as a pcflow task (and ``_RobosuiteOptions``).

    Attributes:
        env_name: a robosuite environment (``robosuite.ALL_ENVIRONMENTS``), ``"Lift"`` by default.
            ``Lift`` has a goal (the cube ``lift_height`` above its start), success (robosuite's)
            and a scripted pick; other environments record robosuite's success and have no
            goal objects or expert.
        lift_height: ``Lift``'s goal height of the cube above its start, metres.
        success_tolerance: ``Lift``: the cube is at its goal within this distance, metres.
    """

    env_name: str = "Lift"
    lift_height: float = 0.1
    success_tolerance: float = 0.05

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.02 <= self.lift_height <= 0.3:
            raise ValueError(f"RobosuiteConfig.lift_height must lie in [0.02, 0.3] m, got {self.lift_height}")
        if not self.success_tolerance > 0:
            raise ValueError(f"RobosuiteConfig.success_tolerance must be > 0, got {self.success_tolerance}")

    def build(self, image_size: int = 128) -> RobosuiteEnv:
        """Build the environment (reset to seed 0)."""
        return (RobosuiteLiftEnv if self.env_name == "Lift" else RobosuiteEnv)(self, image_size)


@TASKS.register("robosuite-push")
@dataclass(frozen=True)
class RobosuitePushConfig(_RobosuiteOptions):
    """``robosuite-push``: VP2's robosuite push task (and ``_RobosuiteOptions``).

    A Panda pushes one of ``num_blocks`` coloured blocks; the others must stay put. As in
    VP2, each task starts part-way into a scripted push (the gripper behind the block) and
    its goal is the state that push reaches after ``goal_steps`` more steps, rendered with
    the robot in it.

    Attributes:
        num_blocks: blocks on the table, 1 to 3; block 0 is pushed.
        block_half_size: half the edge of the cubic blocks, metres (VP2's cubes: 0.04 and 0.06).
        success_tolerance: every block within this 3-D distance of its goal (VP2: 0.05).
        goal_steps: steps of the scripted push that defines the goal.
        min_goal_distance: the push direction is the first (of the block's four face normals, in
            seeded order) along which the scripted push moves the block this far, metres.
        camera: VP2's ``agentview_shift_2`` by default.
    """

    num_blocks: int = 2
    block_half_size: float = 0.04
    success_tolerance: float = 0.05
    goal_steps: int = 15
    min_goal_distance: float = 0.08
    camera: str = VP2_CAMERA[0]

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.num_blocks, bool) or self.num_blocks not in (1, 2, 3):
            raise ValueError(f"RobosuitePushConfig.num_blocks must be 1, 2 or 3, got {self.num_blocks!r}")
        if not 0.02 <= self.block_half_size <= 0.06:
            raise ValueError(f"RobosuitePushConfig.block_half_size must lie in [0.02, 0.06] m, got "
                             f"{self.block_half_size}")
        if not self.success_tolerance > 0:
            raise ValueError(f"RobosuitePushConfig.success_tolerance must be > 0, got {self.success_tolerance}")
        check_int("RobosuitePushConfig.goal_steps", self.goal_steps)
        if not 0 <= self.min_goal_distance <= 0.2:
            raise ValueError(f"RobosuitePushConfig.min_goal_distance must lie in [0, 0.2] m, got "
                             f"{self.min_goal_distance}")

    def build(self, image_size: int = 128) -> RobosuitePushEnv:
        """Build the environment (reset to seed 0)."""
        return RobosuitePushEnv(self, image_size)


def import_robosuite():
    """robosuite, imported after MuJoCo's headless backend is chosen.

    Its log is kept to errors: at import it warns that it has no private macro file and
    no optional robot models, and at every build about controller parts a one-arm robot
    lacks. (A filter, because robosuite sets its logger's level when it is imported.)
    """
    import_mujoco()
    logging.getLogger("robosuite_logs").addFilter(_errors_only)
    return require("robosuite")


def _errors_only(record: logging.LogRecord) -> bool:
    return record.levelno >= logging.ERROR


@functools.cache
def _register_push_env() -> None:
    """Define robosuite's ``PcflowPush`` environment class (robosuite registers it by its class name).

    Built on robosuite's own pieces (``ManipulationEnv``, ``TableArena``, ``BoxObject``,
    ``UniformRandomSampler``) after VP2's description: a 0.8 x 0.8 m table 0.8 m high,
    blocks placed at x in [-0.1, 0.3], y in [-0.15, 0.15] m from the table centre with a
    random yaw, VP2's camera added to the arena.
    """
    import_robosuite()
    from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
    from robosuite.models.arenas import TableArena
    from robosuite.models.objects import BoxObject
    from robosuite.models.tasks import ManipulationTask
    from robosuite.utils.placement_samplers import UniformRandomSampler

    class PcflowPush(ManipulationEnv):
        table_full_size = (0.8, 0.8, 0.05)

        def __init__(self, robots, num_blocks=2, block_half_size=0.04, **kwargs):
            self.num_blocks, self.block_half_size = num_blocks, block_half_size
            self.table_offset = np.array((0.0, 0.0, 0.8))
            super().__init__(robots=robots, **kwargs)

        def _load_model(self):
            super()._load_model()
            robot = self.robots[0].robot_model
            robot.set_base_xpos(robot.base_xpos_offset["table"](self.table_full_size[0]))
            arena = TableArena(table_full_size=self.table_full_size, table_friction=(1.0, 5e-3, 1e-4),
                               table_offset=self.table_offset)
            arena.set_origin([0, 0, 0])
            name, pos, quat = VP2_CAMERA
            arena.set_camera(camera_name=name, pos=list(pos), quat=list(quat))
            h = self.block_half_size
            self.blocks = [BoxObject(name=f"block{i}", size=[h, h, h], rgba=[1, 1, 1, 1], density=_BLOCK_DENSITY)
                           for i in range(self.num_blocks)]
            self.placement_initializer = UniformRandomSampler(
                name="BlockSampler", mujoco_objects=self.blocks, x_range=[-0.1, 0.3], y_range=[-0.15, 0.15],
                rotation=None, ensure_object_boundary_in_range=False, ensure_valid_placement=True,
                reference_pos=self.table_offset, z_offset=0.002, rng=self.rng)
            self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[robot], mujoco_objects=self.blocks)

        def _reset_internal(self):
            super()._reset_internal()
            for position, quat, block in self.placement_initializer.sample().values():
                self.sim.data.set_joint_qpos(block.joints[0], np.concatenate([position, quat]))

        def reward(self, action=None):
            return 0.0

    PcflowPush.__name__ = PcflowPush.__qualname__ = PUSH_ENV_NAME


class RobosuiteEnv(MujocoTaskEnv):
    """A robosuite environment behind pcflow's task interface (see ``MujocoTaskEnv``).

    It reuses the base class's state vector, renderer and goal-state helper on
    robosuite's MuJoCo model; it does not call its ``__init__``, which builds a
    pcflow MJCF scene with a mocap effector: robosuite builds the scene and its
    controller moves the arm. The state adds the gripper's command memory to
    MuJoCo's (robosuite's grippers integrate the sign of the gripper action), so
    ``set_state`` restores a step exactly.

    Attributes:
        suite_env: the robosuite environment (``suite.make``).
        effector_body: the body whose motion the planning cost tracks (that of the gripper's eef site).
        table_top: ``(3,)`` world position of the table top's centre.
    """

    action_dim = 4

    def __init__(self, config: _RobosuiteOptions, image_size: int = 128) -> None:
        robosuite = import_robosuite()
        self._mujoco = import_mujoco()
        self.config = config
        self.suite_env = self._make(robosuite, config)
        self.model, self.data = self.suite_env.sim.model._model, self.suite_env.sim.data._data
        self.robot = self.suite_env.robots[0]
        self.gripper = self.robot.gripper[self.robot.arms[0]]
        self._eef_site = self.robot.eef_site_id[self.robot.arms[0]]
        filters = dict(geom_groups=(1,), site_groups=(), hide_alpha_below=1.0) if config.hide_helpers else {}
        try:
            self.camera = MujocoRGBDCamera(self.model, config.camera, width=image_size, height=image_size, **filters)
        except ValueError:  # an unknown camera or image size: the robosuite env is not handed out, free it
            self.suite_env.close()
            raise
        mj = self._mujoco
        self.body_names = [mj.mj_id2name(self.model, mj.mjtObj.mjOBJ_BODY, i) or f"body{i}"
                           for i in range(self.model.nbody)]
        self.effector_body = self.body_names[int(self.model.site_bodyid[self._eef_site])]
        # the whole arm moves with the actions, not the eef's body alone (the mount stands still either way)
        self._arm_bodies = [name for name in self.body_names if name.startswith(("robot0_", "gripper0_", "mount0_"))]
        # robosuite's table scenes keep their table top's centre here; the others get the usual table
        table = getattr(self.suite_env, "table_offset", np.array([0.0, 0.0, 0.8]))
        self.table_top = np.asarray(table, dtype=np.float64)
        self.action_high = np.array([config.max_delta] * 3 + [1.0])
        self.action_low = -self.action_high
        self.effector_low = np.array([*(self.table_top + config.workspace_low), -1.0])
        self.effector_high = np.array([*(self.table_top + config.workspace_high), 1.0])
        self._bind()
        self.reset(0)

    @staticmethod
    def _make(robosuite, config: _RobosuiteOptions):
        env_name = PUSH_ENV_NAME if isinstance(config, RobosuitePushConfig) else config.env_name
        if env_name == PUSH_ENV_NAME:
            _register_push_env()
        if env_name not in robosuite.ALL_ENVIRONMENTS:
            raise ValueError(f"unknown robosuite environment {env_name!r}; robosuite's environments are "
                             f"{sorted(e for e in robosuite.ALL_ENVIRONMENTS if e != PUSH_ENV_NAME)}")
        if config.robot not in robosuite.ALL_ROBOTS:
            raise ValueError(f"unknown robosuite robot {config.robot!r}; robosuite's robots are "
                             f"{sorted(robosuite.ALL_ROBOTS)}")
        from robosuite.controllers import load_composite_controller_config

        controller = load_composite_controller_config(controller="BASIC", robot=config.robot)
        arms = [part for part in ("right", "left") if part in controller["body_parts"]]
        controller["body_parts"][arms[0]].update(type=config.controller, input_max=1, input_min=-1,
                                                 output_max=config.max_delta, output_min=-config.max_delta)
        options = {"num_blocks": config.num_blocks, "block_half_size": config.block_half_size} \
            if env_name == PUSH_ENV_NAME else {}
        try:
            env = robosuite.make(
                env_name, robots=config.robot, controller_configs=controller, has_renderer=False,
                has_offscreen_renderer=False, use_camera_obs=False, control_freq=config.control_freq,
                ignore_done=True, hard_reset=False, seed=0,
                initialization_noise={"magnitude": config.initialization_noise, "type": "gaussian"}, **options)
        except (AssertionError, TypeError, ValueError) as error:
            raise ValueError(f"robosuite could not build {env_name!r} with robot {config.robot!r} "
                             f"(robosuite {robosuite.__version__} needs MuJoCo 3.x and, for most tasks, a single-arm "
                             f"robot): {type(error).__name__}: {error}") from error
        if len(env.robots) != 1 or env.action_dim != 4:
            env.close()
            raise ValueError(f"robosuite task {env_name!r} with robot {config.robot!r} takes {env.action_dim}-D "
                             "actions; pcflow's robosuite tasks need one arm with a one-DoF gripper (4-D actions)")
        return env

    # ------------------------------------------------------------------ API
    def reset(self, seed: int) -> None:
        """robosuite's reset with its random stream restarted from ``seed`` (same seed, same episode)."""
        self.seed = check_int("seed", seed, minimum=None)
        rng = np.random.default_rng(self.seed & (2**63 - 1))
        # robosuite's samplers hold the env's generator: reseed it in place rather than replace it
        self.suite_env.rng.bit_generator.state = rng.bit_generator.state
        self.suite_env.reset()
        # A gripper's command memory starts as zeros(dof) and takes the shape of its finger command at
        # the first step ((2,) for the Panda's); a zero command gives it that shape now, its values unchanged.
        self.gripper.format_action(np.zeros(self.gripper.dof))
        self._randomize(rng)
        self._mujoco.mj_forward(self.model, self.data)

    def _randomize(self, rng: np.random.Generator) -> None:
        """What a task adds to robosuite's randomisation (colours, goals); nothing by default."""

    @property
    def effector_bodies(self) -> list[str]:
        """Every body of the robot (arm links, gripper, mount): what the actions move."""
        return list(self._arm_bodies)

    def effector_position(self) -> np.ndarray:
        """``(4,)`` the gripper's end-effector site position (world, metres) and its grip command memory in [-1, 1]."""
        return np.array([*self.data.site_xpos[self._eef_site], self.gripper.current_action[-1]])

    def step(self, action) -> None:
        """One ``(dx, dy, dz, grip)`` action (clipped; the target kept in the workspace) for ``control_dt`` seconds."""
        action = self.check_action(action)
        action = np.clip(action, self.action_low, self.action_high)
        eef = self.data.site_xpos[self._eef_site]
        delta = np.clip(eef + action[:3], self.effector_low[:3], self.effector_high[:3]) - eef
        self.suite_env.step(np.array([*(delta / self.config.max_delta), action[3]]))
        # robosuite's lite physics leaves the kinematics at the last substep's start
        self._mujoco.mj_forward(self.model, self.data)

    def get_state(self) -> np.ndarray:
        """``(S,)`` float64: MuJoCo's state (``MujocoTaskEnv.get_state``), then the gripper's command memory."""
        return np.concatenate([super().get_state(), np.asarray(self.gripper.current_action, dtype=np.float64)])

    def set_state(self, state) -> None:
        """Restore a state from ``get_state`` (of an env of the same task and config)."""
        state = np.asarray(state, dtype=np.float64)
        dof = len(self.gripper.current_action)
        size = self._state_slices()["mocap_quat"].stop + dof
        if state.shape != (size,):
            raise ValueError(f"state must have shape ({size},) for this task, got {state.shape}")
        self.gripper.current_action = state[-dof:].copy()
        super().set_state(state[:-dof])

    def close(self) -> None:
        """Free the renderer and robosuite's environment."""
        super().close()
        self.suite_env.close()

    # ------------------------------------------------------------ goals
    #: the bodies the goal is about (names in ``body_names``)
    _goal_bodies: tuple[str, ...] = ()

    @property
    def goal_body_names(self) -> tuple[str, ...]:
        return self._goal_bodies

    def _goal_body_positions(self) -> np.ndarray:
        """``(K, 3)`` world positions of ``goal_body_names``."""
        ids = [self.body_names.index(name) for name in self._goal_bodies]
        return self.data.xpos[ids].copy()

    def goal(self) -> np.ndarray:
        """``(K, 3)`` goal positions of ``goal_body_names`` (none for a generic environment)."""
        return np.empty((0, 3))

    def goal_distance(self) -> np.ndarray:
        """``(K,)`` 3-D distance of each goal body to its goal, metres."""
        return np.linalg.norm(self._goal_body_positions() - self.goal(), axis=1)

    def success(self) -> bool:
        """robosuite's own success check of the environment."""
        return bool(self.suite_env._check_success())

    def expert_action(self) -> np.ndarray:
        raise NotImplementedError(f"robosuite environment {self.suite_env.__class__.__name__!r} has no scripted "
                                  "policy in pcflow (robosuite-lift with env_name='Lift', and robosuite-push, have)")

    # ------------------------------------------------------------ scripted motion
    def _move_toward(self, target: np.ndarray, grip: float) -> np.ndarray:
        """``(4,)`` the action moving the effector straight toward ``target`` (``(3,)``), shortened to fit
        ``max_delta`` with its direction kept, and the gripper command ``grip``.

        The displacement is commanded ``_REACH_GAIN`` times over: the controller covers only a
        fraction of it per step, and near the target, joint friction would stall a plain one.
        """
        delta = _REACH_GAIN * (target - self.data.site_xpos[self._eef_site])
        largest = np.abs(delta).max()
        if largest > self.config.max_delta:
            delta = delta * (self.config.max_delta / largest)
        return np.array([*delta, grip])


class RobosuiteLiftEnv(RobosuiteEnv):
    """robosuite's ``Lift``: the goal is the cube ``lift_height`` above where it starts; a scripted pick."""

    _goal_bodies = ("cube_main",)

    def _randomize(self, rng: np.random.Generator) -> None:
        self._goal = self._goal_body_positions() + [0.0, 0.0, self.config.lift_height]

    def goal(self) -> np.ndarray:
        return self._goal.copy()

    def success(self) -> bool:
        """The cube within ``success_tolerance`` of its goal."""
        return bool((self.goal_distance() <= self.config.success_tolerance).all())

    def expert_action(self) -> np.ndarray:
        """Above the cube with the gripper open, down, close, lift to the goal height; reopen if it slipped."""
        cube = self._goal_body_positions()[0]
        eef = self.data.site_xpos[self._eef_site]
        closed = self.gripper.current_action[-1] >= 0.99
        offset = cube - eef
        if closed and offset[2] > -0.02:
            return self._move_toward(self._goal[0], 1.0)  # holding it: lift
        if closed:
            return self._move_toward(eef + [0.0, 0.0, 0.03], -1.0)  # slipped: reopen, back off upward
        if np.linalg.norm(offset[:2]) > 0.008:
            hover = np.array([*cube[:2], max(eef[2], cube[2] + 0.06)])
            return self._move_toward(hover, -1.0)
        if offset[2] < -0.005:
            return self._move_toward(cube, -1.0)
        return np.array([0.0, 0.0, 0.0, 1.0])  # round the cube: close


class RobosuitePushEnv(RobosuiteEnv):
    """VP2's robosuite push: the Panda pushes block 0 to its goal; the other blocks must stay where they are."""

    def _bind(self) -> None:
        self._goal_bodies = tuple(block.root_body for block in self.suite_env.blocks)
        geoms = self.model.geom_bodyid
        blocks = [geoms == self.body_names.index(name) for name in self._goal_bodies]
        self._block_geoms = [np.nonzero(block & (self.model.geom_group == 1))[0] for block in blocks]
        collision = np.nonzero(np.any(blocks, axis=0) & (self.model.geom_group == 0))[0]
        self.model.geom_priority[collision] = 1
        self.model.geom_friction[collision, 0] = _BLOCK_FRICTION

    @property
    def push_contact_distance(self) -> float:
        """Centre distance of block and end effector when the closed fingers touch a face, metres."""
        return self.config.block_half_size + _FINGER_REACH

    @property
    def _push_height(self) -> float:
        """World height of the effector site while pushing: the fingers on the block's upper face, low
        enough to push it and high enough that the hand (~3.5 cm above the site) clears its top."""
        return self.table_top[2] + max(2 * self.config.block_half_size - _HAND_CLEARANCE, 0.015)

    def _randomize(self, rng: np.random.Generator) -> None:
        c = self.config
        colours = np.clip(PALETTE[rng.permutation(len(PALETTE))[: c.num_blocks]]
                          + rng.uniform(-0.05, 0.05, (c.num_blocks, 3)), 0, 1)
        for geoms, colour in zip(self._block_geoms, colours, strict=True):
            self.model.geom_rgba[geoms, :3] = colour
        # VP2's tasks start part-way into a scripted push and take its end as the goal. A layout
        # no push of which makes a task is replaced by robosuite's next one (same seeded stream).
        for _ in range(_LAYOUT_TRIES):
            self._mujoco.mj_forward(self.model, self.data)
            if self._make_push_task(rng):
                return
            self.suite_env.reset()
            self.gripper.format_action(np.zeros(self.gripper.dof))

    def _make_push_task(self, rng: np.random.Generator) -> bool:
        """Try the block's face normals in seeded order; keep the first whose scripted push makes a task.

        A push makes a task when the block and the arm behind it stay on the table, and the push
        moves the block ``min_goal_distance``, leaves it upright and in view (``_in_view``).
        Sets the start state (the arm behind the block), the goal state and the goal; returns
        whether a push made a task (if none did, the last one tried is kept).
        """
        c = self.config
        block_id = self.body_names.index(self._goal_bodies[0])
        block, resting_height = self.data.xpos[block_id, :2].copy(), self.data.xpos[block_id, 2]
        quat = self.data.xquat[block_id]
        yaw = 2 * math.atan2(quat[3], quat[0])  # the blocks only turn about z
        layout = start = self._goal_state = self.get_state()
        self._goal = self._goal_body_positions()
        made = False
        for quarter in rng.permutation(4):
            direction = np.array([math.cos(yaw + quarter * math.pi / 2), math.sin(yaw + quarter * math.pi / 2)])
            if not (np.abs(block + 0.15 * direction - self.table_top[:2]).max() < 0.35
                    and np.abs(block - self.push_contact_distance * direction - self.table_top[:2]).max() < 0.3):
                continue
            self.set_state(layout)
            push_toward = block + 0.5 * direction  # far: the scripted push goes on for all goal_steps
            for _ in range(_APPROACH_STEPS):
                if self._behind_block(push_toward):
                    break
                self.step(self._push_action(push_toward))
            start = self.get_state()
            for _ in range(c.goal_steps):
                self.step(self._push_action(push_toward))
            self._goal = self._goal_body_positions()
            self._goal_state = self.get_state()
            made = (np.linalg.norm(self._goal[0, :2] - block) >= c.min_goal_distance
                    and abs(self._goal[0, 2] - resting_height) < 0.005
                    and self._in_view(block_id))
            if made:
                break
        self.set_state(start)
        return made

    def _in_view(self, body: int) -> bool:
        """Whether the camera sees ``body``'s centre: inside the middle 90 % of the image and first hit
        by the ray from the camera (visual geoms only), whatever the image size."""
        pose = self.camera.T_world_camera(self.data)
        centre = np.linalg.inv(pose) @ np.r_[self.data.xpos[body], 1.0]
        half_fov = math.radians(float(self.model.cam_fovy[self.camera.camera_id])) / 2
        if centre[2] <= 0 or np.abs(centre[:2] / centre[2]).max() > 0.9 * math.tan(half_fov):
            return False
        ray = self.data.xpos[body] - pose[:3, 3]
        geom = np.full(1, -1, dtype=np.int32)
        visual = np.array([0, 1, 0, 0, 0, 0], dtype=np.uint8)
        self._mujoco.mj_ray(self.model, self.data, pose[:3, 3], ray / np.linalg.norm(ray), visual, 1, -1, geom)
        return geom[0] >= 0 and int(self.model.geom_bodyid[geom[0]]) == body

    def goal(self) -> np.ndarray:
        return self._goal.copy()

    def goal_state(self) -> np.ndarray:
        """The end state of the scripted push that defines the goal (VP2's goal), robot included."""
        return self._goal_state.copy()

    def success(self) -> bool:
        """Every block within ``success_tolerance`` of its goal (VP2)."""
        return bool((self.goal_distance() <= self.config.success_tolerance).all())

    def expert_action(self) -> np.ndarray:
        """Push block 0 to its goal, then hold still."""
        return self._push_action(self._goal[0, :2])

    def _behind_block(self, goal_xy: np.ndarray) -> bool:
        """Whether the effector is low, behind block 0 and on its line to ``goal_xy``."""
        block = self._goal_body_positions()[0, :2]
        eef = self.data.site_xpos[self._eef_site]
        direction = (goal_xy - block) / max(np.linalg.norm(goal_xy - block), 1e-9)
        lateral = np.array([-direction[1], direction[0]])
        along, across = (eef[:2] - block) @ direction, (eef[:2] - block) @ lateral
        h = self.config.block_half_size
        return (-self.push_contact_distance - 0.03 < along < -h and abs(across) < 0.4 * h
                and eef[2] < self._push_height + 0.02)

    def _push_action(self, goal_xy: np.ndarray) -> np.ndarray:
        """Fly over to behind block 0 at a safe height, drop behind it, push it along the block-goal line."""
        block = self._goal_body_positions()[0, :2]
        eef = self.data.site_xpos[self._eef_site]
        distance = np.linalg.norm(goal_xy - block)
        if distance <= 0.3 * self.config.success_tolerance:
            return np.array([0.0, 0.0, 0.0, 1.0])
        direction = (goal_xy - block) / distance
        lateral = np.array([-direction[1], direction[0]])
        behind = block - direction * (self.push_contact_distance + 0.01)
        if self._behind_block(goal_xy):
            across = (eef[:2] - block) @ lateral
            target_xy = eef[:2] + direction * self.config.max_delta - lateral * across
            return self._move_toward(np.array([*target_xy, self._push_height]), 1.0)
        safe_height = self.table_top[2] + 2 * self.config.block_half_size + 0.04
        if np.linalg.norm(eef[:2] - behind) < 0.03:  # above the spot: drop
            return self._move_toward(np.array([*behind, self._push_height]), 1.0)
        if eef[2] < safe_height - 0.02 and np.linalg.norm(eef[:2] - block) < 0.1:  # low beside it: rise first
            return self._move_toward(np.array([*eef[:2], safe_height]), 1.0)
        return self._move_toward(np.array([*behind, safe_height]), 1.0)
