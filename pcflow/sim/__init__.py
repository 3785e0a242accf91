"""MuJoCo RGB-D simulation with ground-truth scene flow, and built-in manipulation tasks.

Importing this package does not import MuJoCo (it loads on first use, headless
with ``MUJOCO_GL=osmesa`` unless set). See ``docs/sim.md``.

Example::

    from pcflow.sim import collect_episode, make_env

    episode = collect_episode("push", seed=0, num_steps=20, image_size=128, num_blocks=2)
    env = make_env("drawer", seed=3)
    env.step(env.expert_action()); frame = env.render()
"""

from __future__ import annotations

import dataclasses
from importlib.metadata import PackageNotFoundError, version
from typing import Literal

import numpy as np

from pcflow._checks import check_int
from pcflow.data.episode import Episode
from pcflow.sim.camera import MujocoRGBDCamera, SimFrame, body_poses, scene_flow
from pcflow.sim.drawer import DrawerConfig, DrawerEnv
from pcflow.sim.env import TASKS, MujocoTaskEnv, TaskConfig
from pcflow.sim.policies import POLICIES, ExpertPolicy, MixedPolicy, RandomPolicy, make_policy
from pcflow.sim.push import PushConfig, PushEnv

__all__ = [
    "SIM_VERSION", "TASKS", "DrawerConfig", "DrawerEnv", "ExpertPolicy", "MixedPolicy", "MujocoRGBDCamera",
    "MujocoTaskEnv", "POLICIES", "PushConfig", "PushEnv", "RandomPolicy", "SimFrame", "TaskConfig",
    "PolicyName", "TaskName", "body_poses", "collect_episode", "record_episode", "make_env", "make_policy", "scene_flow",
]

#: Version of the task definitions (scenes, randomisation, policies). Bump it
#: when a change makes the same seed give a different episode.
SIM_VERSION = 1

# robosuite tasks (pcflow[robosuite], MuJoCo 3.x): importing the module registers them; it imports robosuite
# only when an env is built
from pcflow.sim.robosuite import RobosuiteConfig, RobosuitePushConfig  # noqa: E402, F401

#: the registered tasks and policies as types, so that a command line lists them and names a typo
TaskName = Literal[tuple(TASKS.names())]
PolicyName = Literal[tuple(POLICIES)]

# Independent random streams derived from one episode seed.
_POLICY_STREAM = 1


def make_env(task: str, seed: int = 0, image_size: int = 128, **task_kwargs) -> MujocoTaskEnv:
    """Build a built-in task's environment, reset to ``seed``.

    Args:
        task: a name in ``TASKS`` (``"push"``, ``"drawer"``).
        seed: layout, colours and goal of the first episode.
        image_size: square render size in pixels.
        **task_kwargs: fields of the task's config, e.g. ``num_blocks=3`` for push.
    """
    env = TASKS.config(task, **task_kwargs).build(image_size)
    env.reset(seed)
    return env


def _package_version(name: str) -> str:
    try:
        return version(name)
    except PackageNotFoundError:
        return "unknown"


def collect_episode(task: str, seed: int, num_steps: int, image_size: int = 128, policy: str = "mixed",
                    **task_kwargs) -> Episode:
    """Run a scripted policy in a built-in task and record an ``Episode``.

    Deterministic: the same arguments give bitwise identical arrays. The
    episode's ``seed`` sets the layout and goal; the policy's noise comes from
    an independent stream of the same seed.

    Args:
        task: a name in ``TASKS``.
        seed: episode seed.
        num_steps: ``T``, the number of actions (``T + 1`` frames).
        image_size: square image size in pixels.
        policy: ``"mixed"`` (default), ``"expert"`` or ``"random"`` (see ``POLICIES``).
        **task_kwargs: fields of the task's config.

    Returns:
        the episode, flow in the camera frame of t; ``states`` is the oracle
        simulator state (``MujocoTaskEnv.get_state``), ``metadata`` holds
        task, seed, version, config, policy, goal, success and body names.
    """
    num_steps, seed = check_int("num_steps", num_steps), check_int("seed", seed, 0)
    actor = make_policy(policy, int(np.random.SeedSequence([seed, _POLICY_STREAM]).generate_state(1)[0]))
    env = make_env(task, seed=seed, image_size=image_size, **task_kwargs)
    try:
        frames: list[SimFrame] = [env.render()]
        states, actions = [env.get_state()], []
        for _ in range(num_steps):
            action = np.clip(actor(env), env.action_low, env.action_high)
            env.step(action)
            actions.append(action)
            frames.append(env.render())
            states.append(env.get_state())
        return record_episode(env, frames, states, actions, {"task": task, "seed": int(seed), "policy": policy})
    finally:
        env.close()


def record_episode(env: MujocoTaskEnv, frames: list[SimFrame], states: list[np.ndarray], actions: list[np.ndarray],
                   metadata: dict) -> Episode:
    """The ``Episode`` of ``T`` executed ``actions`` in ``env`` (a policy's or a planner's).

    Args:
        env: the environment, as it is after the last action (success and goal distance are read from it).
        frames: the ``T + 1`` rendered frames, the first before any action.
        states: the ``T + 1`` simulator states beside them.
        actions: the ``T`` actions.
        metadata: what produced the episode (at least ``task`` and ``seed``); the task's config, goal,
            success, body names, bounds, mirror symmetry (``from_metadata``)
            and versions are added.
    """
    if not (len(frames) == len(states) == len(actions) + 1):
        raise ValueError(f"an episode of {len(actions)} actions needs {len(actions) + 1} frames and states, "
                         f"got {len(frames)} and {len(states)}")
    flows = [scene_flow(a, b) for a, b in zip(frames[:-1], frames[1:], strict=True)]
    return Episode(
        rgb=np.stack([f.rgb for f in frames]),
        depth=np.stack([f.depth for f in frames]),
        segmentation=np.stack([f.segmentation for f in frames]),
        flow=np.stack([flow for flow, _ in flows]),
        flow_valid=np.stack([valid for _, valid in flows]),
        actions=np.stack(actions).astype(np.float32),
        intrinsics=env.camera.intrinsics,
        T_world_camera=np.stack([f.T_world_camera for f in frames]),
        body_poses=np.stack([f.body_poses for f in frames]),
        states=np.stack(states),
        metadata={
            **metadata,
            "version": SIM_VERSION,
            "config": dataclasses.asdict(env.config),
            "image_size": int(frames[0].rgb.shape[0]),
            "body_names": list(env.body_names),
            "effector_bodies": list(env.effector_bodies),
            "camera": env.config.camera,
            "goal": env.goal().tolist(),
            "success": env.success(),
            "final_goal_distance": env.goal_distance().tolist(),
            "action_low": env.action_low.tolist(),
            "action_high": env.action_high.tolist(),
            "control_dt": env.config.control_dt,
            "mirror": None if env.config.mirror is None else env.config.mirror.to_dict(),
            "pcflow_version": _package_version("pcflow"),
            "mujoco_version": _package_version("mujoco"),
        },
    )
