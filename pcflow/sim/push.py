"""``push``: a Language-Table-like tabletop where a cylinder pusher pushes coloured blocks to goals."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pcflow.data.augment import Mirror
from pcflow.sim.env import TASKS, MujocoTaskEnv, TaskConfig

__all__ = ["PushConfig", "PushEnv"]

# Distinct block colours (RGB); each episode draws a seeded permutation, slightly jittered.
PALETTE = np.array([
    [0.85, 0.15, 0.15], [0.15, 0.65, 0.2], [0.15, 0.3, 0.85], [0.95, 0.8, 0.1],
    [0.6, 0.2, 0.75], [0.95, 0.5, 0.1],
])
TABLE_HALF = (0.4, 0.3)   # inner half extents of the walled board, metres
PUSHER_RADIUS = 0.015


@TASKS.register("push")
@dataclass(frozen=True)
class PushConfig(TaskConfig):
    """``push`` task options (and those of ``TaskConfig``).

    Actions are ``(dx, dy)`` pusher displacements in metres, clipped to
    ``[-max_delta, max_delta]``; the pusher stays inside a board margin wide
    enough that it can never squeeze a block into a wall.

    Attributes:
        num_blocks: blocks on the table, 1 to 4.
        block_half_size: half the edge of the cubic blocks, metres.
        success_tolerance: a block is at its goal within this planar distance (VP2: 0.05).
        min_goal_distance: each goal starts at least this far from its block.
    """

    num_blocks: int = 2
    block_half_size: float = 0.025
    success_tolerance: float = 0.05
    min_goal_distance: float = 0.1

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.num_blocks, bool) or self.num_blocks not in (1, 2, 3, 4):
            raise ValueError(f"PushConfig.num_blocks must be 1, 2, 3 or 4, got {self.num_blocks!r}")
        if not 0.01 <= self.block_half_size <= 0.04:
            raise ValueError(f"PushConfig.block_half_size must lie in [0.01, 0.04] m, got {self.block_half_size}")
        if not self.success_tolerance > 0:
            raise ValueError(f"PushConfig.success_tolerance must be > 0, got {self.success_tolerance}")
        if not 0 <= self.min_goal_distance <= 0.2:
            raise ValueError(f"PushConfig.min_goal_distance must lie in [0, 0.2] m, got {self.min_goal_distance}")

    @property
    def mirror(self) -> Mirror:
        """``x -> -x``: the board, its walls, the pusher's bounds and the layouts are symmetric in the
        plane ``x = 0`` and friction is isotropic, so a reflected step is a step of the task with the
        action ``(-dx, dy)``; both cameras lie on the plane, looking along it. The lights do not (a
        mirrored frame's shadows fall to the other side). Exact to round-off on MuJoCo 4; MuJoCo 3.3's
        contacts are symmetric to a few mm over a push."""
        return Mirror(world_normal=(1.0, 0.0, 0.0), action_signs=(-1.0, 1.0))

    def build(self, image_size: int = 128) -> PushEnv:
        """Build the environment (reset to seed 0)."""
        return PushEnv(self, image_size)


class PushEnv(MujocoTaskEnv):
    """Push ``num_blocks`` free blocks (they slide and turn) to their goal positions."""

    action_dim = 2

    def __init__(self, config: PushConfig, image_size: int = 128) -> None:
        h = config.block_half_size
        # The pusher keeps one block diagonal plus a margin away from the walls.
        margin = PUSHER_RADIUS + 2 * math.sqrt(2) * h + 0.005
        self.effector_high = np.array([TABLE_HALF[0] - margin, TABLE_HALF[1] - margin])
        self.effector_low = -self.effector_high
        # Blocks and goals start further in, so the pusher can always get behind them.
        self._layout_high = self.effector_high - (math.sqrt(2) * h + PUSHER_RADIUS + 0.03)
        super().__init__(config, image_size)

    def _bind(self) -> None:
        mj = self._mujoco
        self._block_ids = [mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_BODY, f"block{i}")
                           for i in range(self.config.num_blocks)]
        self._block_geoms = [int(np.nonzero(self.model.geom_bodyid == b)[0][0]) for b in self._block_ids]
        self._block_qpos = [int(self.model.jnt_qposadr[self.model.body_jntadr[b]]) for b in self._block_ids]

    def _xml(self) -> str:
        c, h = self.config, self.config.block_half_size
        wx, wy = TABLE_HALF
        blocks = "\n".join(
            f'<body name="block{i}" pos="0 0 {h}"><freejoint/>'
            f'<geom type="box" size="{h} {h} {h}" mass="0.2" friction="0.6 0.005 0.0001" rgba="1 1 1 1"/></body>'
            for i in range(c.num_blocks)
        )
        walls = "\n".join(
            f'<geom type="box" pos="{x} {y} 0.015" size="{sx} {sy} 0.015" rgba="0.35 0.25 0.2 1"/>'
            for x, y, sx, sy in ((wx + 0.01, 0, 0.01, wy + 0.02), (-wx - 0.01, 0, 0.01, wy + 0.02),
                                 (0, wy + 0.01, wx, 0.01), (0, -wy - 0.01, wx, 0.01))
        )
        return f"""
<mujoco model="pcflow_push">
  <option timestep="{c.physics_dt}" integrator="implicitfast"/>
  <statistic extent="1" center="0 0 0"/>
  <visual><global offwidth="1024" offheight="1024"/><quality shadowsize="1024"/></visual>
  <worldbody>
    <light pos="0.3 -0.3 1.2" dir="-0.2 0.2 -1" diffuse="0.7 0.7 0.7" castshadow="true"/>
    <light pos="-0.4 0.2 1.0" dir="0.3 -0.1 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.05" size="2 2 0.1" rgba="0.3 0.3 0.32 1"/>
    <geom name="table" type="box" pos="0 0 -0.025" size="{wx + 0.02} {wy + 0.02} 0.025"
          rgba="0.82 0.8 0.75 1" friction="0.6 0.005 0.0001"/>
    {walls}
    <body name="effector" mocap="true" pos="0 -0.15 {h + 0.003}">
      <geom type="cylinder" size="{PUSHER_RADIUS} {h}" rgba="0.2 0.2 0.2 1"/>
    </body>
    {blocks}
    <camera name="front" pos="0 -0.62 0.62" xyaxes="1 0 0 0 1 1" fovy="50"/>
    <camera name="top" pos="0 0 1.0" xyaxes="1 0 0 0 1 0" fovy="45"/>
  </worldbody>
</mujoco>"""

    def _sample_separated(self, rng: np.random.Generator, count: int, low: np.ndarray, high: np.ndarray,
                          avoid: np.ndarray, min_distance: float) -> np.ndarray:
        """``(count, 2)`` points in the box, pairwise and from ``avoid`` at least ``min_distance`` apart."""
        points: list[np.ndarray] = []
        for _ in range(10_000):
            p = rng.uniform(low, high)
            others = np.concatenate([avoid.reshape(-1, 2), np.reshape(points, (-1, 2))])
            if not len(others) or np.linalg.norm(others - p, axis=1).min() >= min_distance:
                points.append(p)
                if len(points) == count:
                    return np.array(points)
        raise RuntimeError("could not place the blocks; lower num_blocks or block_half_size")

    def _randomize(self, rng: np.random.Generator) -> None:
        c = self.config
        spacing = 2 * math.sqrt(2) * c.block_half_size + 0.02
        blocks = self._sample_separated(rng, c.num_blocks, -self._layout_high, self._layout_high,
                                        np.empty((0, 2)), spacing)
        goals = np.empty((c.num_blocks, 2))
        for i in range(c.num_blocks):  # a goal per block, far enough from it, goals apart
            for _ in range(10_000):
                g = rng.uniform(-self._layout_high, self._layout_high)
                if (np.linalg.norm(g - blocks[i]) >= c.min_goal_distance
                        and np.linalg.norm(goals[:i] - g, axis=1).min(initial=np.inf) >= spacing):
                    goals[i] = g
                    break
        self._goals = goals
        pusher = self._sample_separated(rng, 1, self.effector_low, self.effector_high, blocks, spacing)[0]
        self.data.mocap_pos[self._mocap_id, :2] = pusher
        colours = np.clip(PALETTE[rng.permutation(len(PALETTE))[: c.num_blocks]]
                          + rng.uniform(-0.05, 0.05, (c.num_blocks, 3)), 0, 1)
        for qadr, geom, xy, colour in zip(self._block_qpos, self._block_geoms, blocks, colours, strict=True):
            yaw = rng.uniform(-math.pi, math.pi)
            self.data.qpos[qadr: qadr + 7] = [*xy, c.block_half_size, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
            self.model.geom_rgba[geom, :3] = colour

    # ------------------------------------------------------------------ goals
    def block_positions(self) -> np.ndarray:
        """``(K, 2)`` planar block centres."""
        return np.array([self.data.xpos[b, :2] for b in self._block_ids])

    def goal(self) -> np.ndarray:
        """``(K, 2)`` goal positions of the blocks (planar; orientation is free, as in VP2)."""
        return self._goals.copy()

    def goal_distance(self) -> np.ndarray:
        return np.linalg.norm(self.block_positions() - self._goals, axis=1)

    @property
    def goal_body_names(self) -> tuple[str, ...]:
        return tuple(f"block{i}" for i in range(self.config.num_blocks))

    @property
    def push_contact_distance(self) -> float:
        """Centre distance of pusher and block when touching a face, plus 5 mm clearance, metres."""
        return self.config.block_half_size + PUSHER_RADIUS + 0.005

    def goal_state(self) -> np.ndarray:
        """Blocks at their goals (planar centres; height and yaw kept); the pusher behind the last
        block, on its push line, touching it (within the effector bounds)."""
        goals, blocks = self.goal(), self.block_positions()
        direction = goals[-1] - blocks[-1]
        direction /= max(np.linalg.norm(direction), 1e-9)
        effector = np.clip(goals[-1] - direction * self.push_contact_distance, self.effector_low, self.effector_high)
        return self._state_with(dict(zip(self._block_qpos, goals, strict=True)), effector)

    def success(self) -> bool:
        return bool((self.goal_distance() <= self.config.success_tolerance).all())

    def expert_action(self) -> np.ndarray:
        """Go round to behind the first unfinished block, then push it along the block-goal line."""
        c = self.config
        distance = self.goal_distance()
        todo = np.nonzero(distance > 0.4 * c.success_tolerance)[0]
        if not len(todo):
            return np.zeros(2)
        i = int(todo[0])
        block, pusher = self.block_positions()[i], self.effector_position()
        direction = (self._goals[i] - block) / max(distance[i], 1e-9)
        lateral = np.array([-direction[1], direction[0]])
        along, across = (pusher - block) @ direction, (pusher - block) @ lateral
        contact = c.block_half_size + PUSHER_RADIUS          # centre distance when touching a face
        clearance = math.sqrt(2) * c.block_half_size + PUSHER_RADIUS + 0.01  # clear of any corner
        if along < -contact + 0.01 and abs(across) < 0.4 * c.block_half_size:
            # behind and aligned: push, re-centring on the block-goal line every step
            target = block + direction * (-contact + min(c.max_delta, distance[i]))
        elif along > -0.9 * clearance:
            side = 1.0 if across >= 0 else -1.0
            if abs(across) < clearance:  # beside or in front: step out sideways first
                target = block + direction * along + lateral * side * 1.1 * clearance
            else:  # clear to the side: go back past the block
                target = block - direction * clearance + lateral * across
        else:  # behind but off the line: slide onto it
            target = block - direction * clearance
        return self._toward(target)
