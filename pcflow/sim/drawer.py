"""``drawer``: a 3-D end-effector opens or closes a drawer (slide joint) to a goal opening."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pcflow.sim.env import TASKS, MujocoTaskEnv, TaskConfig

__all__ = ["DrawerConfig", "DrawerEnv"]

EFFECTOR_RADIUS = 0.015
DRAWER_HALF = (0.1, 0.1, 0.04)  # x, y, z half extents of the drawer box
DRAWER_Z = 0.09                 # drawer centre height
FRONT_Y = -0.05                 # closed drawer's front face (it opens toward -y, the camera)
HANDLE_OFFSET = 0.055           # handle bar centre in front of the face: a gap the effector fits in
HANDLE_RADIUS = 0.008
MAX_OPENING = 0.16


@TASKS.register("drawer")
@dataclass(frozen=True)
class DrawerConfig(TaskConfig):
    """``drawer`` task options (and those of ``TaskConfig``).

    Actions are ``(dx, dy, dz)`` displacements of a spherical end-effector, in
    metres, clipped to ``[-max_delta, max_delta]``. The drawer opens along -y
    (toward the camera) from 0 to 0.16 m; it is pulled open by its handle and
    pushed closed.

    Attributes:
        success_tolerance: success when ``|opening - goal| <= success_tolerance`` metres.
        min_goal_change: each goal opening differs from the initial one by at least this.
        damping: slide-joint damping (N s/m): how far the drawer coasts.
    """

    success_tolerance: float = 0.02
    min_goal_change: float = 0.05
    damping: float = 5.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.success_tolerance > 0:
            raise ValueError(f"DrawerConfig.success_tolerance must be > 0, got {self.success_tolerance}")
        if not 0 <= self.min_goal_change <= 0.1:
            raise ValueError(f"DrawerConfig.min_goal_change must lie in [0, 0.1] m, got {self.min_goal_change}")
        if not self.damping >= 0:
            raise ValueError(f"DrawerConfig.damping must be >= 0, got {self.damping}")

    def build(self, image_size: int = 128) -> DrawerEnv:
        """Build the environment (reset to seed 0)."""
        return DrawerEnv(self, image_size)


class DrawerEnv(MujocoTaskEnv):
    """Open or close a drawer in a cabinet to a goal opening with a free-flying sphere."""

    action_dim = 3
    effector_low = np.array([-0.2, -0.4, 0.02])
    effector_high = np.array([0.2, -0.02, 0.3])

    def _xml(self) -> str:
        c = self.config
        hx, hy, hz = DRAWER_HALF
        cy = FRONT_Y + hy  # closed drawer centre y
        bar_y = -hy - HANDLE_OFFSET
        # Cabinet geoms do not collide with the drawer (the slide joint guides it);
        # the mocap effector, kinematic, only touches the drawer.
        shell = 'contype="0" conaffinity="0" rgba="0.45 0.3 0.2 1"'
        return f"""
<mujoco model="pcflow_drawer">
  <option timestep="{c.physics_dt}" integrator="implicitfast"/>
  <statistic extent="1" center="0 0 0"/>
  <visual><global offwidth="1024" offheight="1024"/><quality shadowsize="1024"/></visual>
  <worldbody>
    <light pos="0.4 -0.6 1.2" dir="-0.3 0.5 -1" diffuse="0.7 0.7 0.7" castshadow="true"/>
    <light pos="-0.4 -0.2 1.0" dir="0.3 0.1 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.75 0.75 0.72 1"/>
    <geom name="cabinet_bottom" type="box" pos="0 {cy + 0.01} {DRAWER_Z - hz - 0.03}"
          size="{hx + 0.03} {hy + 0.01} 0.025" {shell}/>
    <geom name="cabinet_top" type="box" pos="0 {cy + 0.01} {DRAWER_Z + hz + 0.015}" size="{hx + 0.03} {hy + 0.01} 0.01" {shell}/>
    <geom name="cabinet_left" type="box" pos="{-hx - 0.02} {cy + 0.01} {DRAWER_Z}" size="0.01 {hy + 0.01} {hz + 0.025}" {shell}/>
    <geom name="cabinet_right" type="box" pos="{hx + 0.02} {cy + 0.01} {DRAWER_Z}" size="0.01 {hy + 0.01} {hz + 0.025}" {shell}/>
    <geom name="cabinet_back" type="box" pos="0 {cy + hy + 0.02} {DRAWER_Z}" size="{hx + 0.03} 0.01 {hz + 0.025}" {shell}/>
    <body name="drawer" pos="0 {cy} {DRAWER_Z}">
      <joint name="drawer_slide" type="slide" axis="0 -1 0" range="0 {MAX_OPENING}" damping="{c.damping}"
             armature="0.05" limited="true"/>
      <geom name="drawer_box" type="box" size="{hx} {hy} {hz}" mass="1" rgba="0.8 0.6 0.4 1"/>
      <geom name="handle_bar" type="capsule" fromto="-0.06 {bar_y} 0 0.06 {bar_y} 0" size="{HANDLE_RADIUS}"
            rgba="0.7 0.7 0.75 1"/>
      <geom type="box" pos="-0.06 {-hy - HANDLE_OFFSET / 2} 0" size="0.006 {HANDLE_OFFSET / 2} 0.006" rgba="0.7 0.7 0.75 1"/>
      <geom type="box" pos="0.06 {-hy - HANDLE_OFFSET / 2} 0" size="0.006 {HANDLE_OFFSET / 2} 0.006" rgba="0.7 0.7 0.75 1"/>
    </body>
    <body name="effector" mocap="true" pos="0 -0.3 0.2">
      <geom type="sphere" size="{EFFECTOR_RADIUS}" rgba="0.15 0.15 0.15 1"/>
    </body>
    <camera name="front" pos="0.35 -0.75 0.5" xyaxes="0.886 0.463 0 -0.225 0.43 0.874" fovy="45"/>
  </worldbody>
</mujoco>"""

    def _bind(self) -> None:
        mj = self._mujoco
        joint = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_JOINT, "drawer_slide")
        self._slide_qpos = int(self.model.jnt_qposadr[joint])
        self._drawer_geom = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_GEOM, "drawer_box")

    def _randomize(self, rng: np.random.Generator) -> None:
        c = self.config
        start = rng.uniform(0.0, 0.12)
        for _ in range(10_000):  # a goal at least min_goal_change away
            goal = rng.uniform(0.0, MAX_OPENING - 0.01)
            if abs(goal - start) >= c.min_goal_change:
                break
        self._goal = float(goal)
        self.data.qpos[self._slide_qpos] = start
        # the effector starts in front of and above the drawer, clear of it
        front = FRONT_Y - start - HANDLE_OFFSET - 0.05
        low = np.array([-0.15, -0.35, 0.05])
        self.data.mocap_pos[self._mocap_id] = rng.uniform(low, [0.15, min(front, -0.2), 0.25])
        self.model.geom_rgba[self._drawer_geom, :3] = rng.uniform([0.5, 0.3, 0.2], [0.95, 0.8, 0.6])

    # ------------------------------------------------------------------ goals
    def opening(self) -> float:
        """How far the drawer is open, metres."""
        return float(self.data.qpos[self._slide_qpos])

    def goal(self) -> np.ndarray:
        """``(1,)`` goal opening, metres."""
        return np.array([self._goal])

    def goal_distance(self) -> np.ndarray:
        return np.array([abs(self.opening() - self._goal)])

    @property
    def goal_body_names(self) -> tuple[str, ...]:
        return ("drawer",)

    def goal_state(self) -> np.ndarray:
        """The drawer at its goal opening; the effector at drawer height in the gap behind the
        handle bar, whether the drawer was pulled open or pushed closed.

        From the gap the effector both pulls the bar (opening) and pushes the face (closing),
        so it can stop a drawer that coasts past its goal (~4 cm after a full-speed stroke)
        and bring it back. Pushed closed from in front of the bar, the drawer could not be
        pulled back: planning toward that place overshot intermediate closing goals by
        2-3 cm (``docs/planning.md``).
        """
        goal = float(self.goal()[0])
        effector = np.clip([0.0, FRONT_Y - goal - HANDLE_OFFSET / 2, DRAWER_Z], self.effector_low, self.effector_high)
        return self._state_with({self._slide_qpos: goal}, effector)

    def success(self) -> bool:
        return bool(self.goal_distance()[0] <= self.config.success_tolerance)

    def expert_action(self) -> np.ndarray:
        """Open: drop into the gap behind the handle from above and pull. Close: push the handle."""
        error = self._goal - self.opening()
        if abs(error) <= 0.4 * self.config.success_tolerance:
            return np.zeros(3)
        face_y = FRONT_Y - self.opening()
        bar_y = face_y - HANDLE_OFFSET
        position = self.effector_position()
        if error > 0:  # open: the effector sits in the gap between face and bar, then pulls
            grip = np.array([0.0, face_y - HANDLE_OFFSET / 2, DRAWER_Z])
            above = grip + [0.0, 0.0, 0.08]
            in_gap = np.abs(position[:2] - grip[:2]).max() < 0.006
            if in_gap and position[2] < DRAWER_Z + 0.005:
                target = grip - [0.0, min(self.config.max_delta, error), 0.0]
            elif in_gap:
                target = grip
            elif position[2] < above[2] - 0.005:  # rise first, so the way to the gap is clear
                target = np.array([*position[:2], above[2]])
            else:
                target = above
        else:  # close: push the bar from the front, at its height
            contact = bar_y - HANDLE_RADIUS - EFFECTOR_RADIUS
            start = np.array([0.0, contact - 0.03, DRAWER_Z])
            if abs(position[0]) < 0.006 and abs(position[2] - DRAWER_Z) < 0.006 and position[1] <= contact + 0.005:
                target = np.array([0.0, contact + min(self.config.max_delta, -error), DRAWER_Z])
            elif position[1] < contact - 0.02:
                target = start
            else:  # above or beside the handle: back off toward the camera first
                target = np.array([*position[:2], max(position[2], DRAWER_Z + 0.06)]) - [0.0, 0.03, 0.0]
        return self._toward(target)
