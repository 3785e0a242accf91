"""Goal observations for planning: render a task's goal configuration in the simulator.

VP2 plans toward a goal *image*. The built-in tasks define goals as object
positions (push: block centres; drawer: an opening), so the goal image and the
goal point cloud are rendered from a copy of the current state with the
objects moved to their goals and the end-effector where a straight push or
pull would leave it (VP2's goal images likewise come from the end of a
scripted episode, robot included). The task defines that configuration
(``goal_state``, ``goal_body_names``); this
module only renders it. The real state is restored afterwards, exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pcflow.geometry.depth import carry_flow
from pcflow.geometry.frames import RGBDFrame
from pcflow.sim import TASKS, body_poses, scene_flow

__all__ = ["Goal", "Observation", "body_centroids", "goal_bodies", "goal_state", "observed_previous_flow",
           "render_goal", "to_rgbd"]


@dataclass(frozen=True)
class Observation:
    """What a planning model sees at one step.

    Attributes:
        frame: the rendered ``SimFrame`` (rgb, depth, segmentation, camera).
        state: ``(S,)`` the simulator state; only the simulator oracle reads it.
        past_actions: ``(t, A)`` the actions executed so far in the episode, oldest first (None: none);
            models with an action history start their imagined sequences from them.
        previous_flow: ``(H, W, 3)`` metres, the last executed step's motion on ``frame``'s pixels
            (``observed_previous_flow``; None: nothing moved); a stage 1 with ``use_previous_flow``
            starts its imagined sequences from it.
    """

    frame: object
    state: np.ndarray
    past_actions: np.ndarray | None = None
    previous_flow: np.ndarray | None = None


@dataclass(frozen=True)
class Goal:
    """A goal observation and its per-body summary.

    Attributes:
        rgb: ``(3, H, W)`` float goal image in ``[0, 1]``.
        frame: the goal ``SimFrame``.
        body_ids: ``(K,)`` the bodies the 3-D cost tracks: the goal objects, then the effector.
        body_weights: ``(K,)`` their weights in the 3-D cost.
        body_positions: ``(K, 3)`` world positions of those bodies in the goal state (the oracle's target).
        body_centroids: ``(K, 3)`` centroids of their *visible* goal points, world frame
            (a learned model's target: it only knows points); NaN where a body is not seen.
        cloud: ``(P, 3)`` the goal point cloud in the world frame.
        push_offset: for pushing tasks, how far behind an object (away from its goal, in
            the table plane) the effector should be to push it there, metres; None
            (drawer): the effector is drawn toward its place beside the object in the goal
            configuration, carried along with the object (see ``BodyCost``).
    """

    rgb: torch.Tensor
    frame: object
    body_ids: np.ndarray
    body_weights: np.ndarray
    body_positions: np.ndarray
    body_centroids: np.ndarray
    cloud: torch.Tensor
    push_offset: float | None = None


def observed_previous_flow(previous_frame, frame) -> np.ndarray:
    """``(H, W, 3)`` float32 metres: the motion between two consecutive renders (``SimFrame``,
    one static camera) on the later one's pixels, the simulator's counterpart of a flow estimated from the
    last two camera frames (``scene_flow`` carried by ``carry_flow``)."""
    flow, valid = scene_flow(previous_frame, frame)
    rgbd = to_rgbd(previous_frame)
    points = rgbd.to_points(with_colors=False)
    known = torch.from_numpy(flow * valid[..., None]).permute(2, 0, 1)[None].to(rgbd.depth)
    return carry_flow(points, points.sample_image(known))[0].permute(1, 2, 0).numpy()


def to_rgbd(frame) -> RGBDFrame:
    """A one-sample ``RGBDFrame`` from a ``SimFrame``."""
    return RGBDFrame.from_numpy(frame.rgb, frame.depth, frame.intrinsics, frame.T_world_camera)


def body_centroids(frame, body_ids: np.ndarray) -> np.ndarray:
    """``(K, 3)`` world-frame centroid of each body's visible points in ``frame`` (NaN if unseen)."""
    rgbd = to_rgbd(frame)
    cloud = rgbd.to_points(with_colors=False)
    world = cloud.to_world().positions.double().numpy()
    labels = frame.segmentation.reshape(-1)[cloud.pixel_idx.numpy()]
    out = np.full((len(body_ids), 3), np.nan)
    for k, body in enumerate(body_ids):
        mask = labels == body
        if mask.any():
            out[k] = world[mask].mean(axis=0)
    return out


def _from_task(env, what: str, get):
    """``get()``, with a task that does not define ``what`` reported as a ValueError naming its class."""
    try:
        return get()
    except NotImplementedError as err:

        raise ValueError(f"no {what} known for {type(env).__name__}; built-in tasks: {', '.join(TASKS)}") from err


def goal_bodies(env) -> tuple[np.ndarray, np.ndarray]:
    """``(body_ids, weights)`` the 3-D cost tracks for a built-in task: its objects (weight 1), the effector.

    The objects are the task's ``goal_body_names``.
    The effector's term (see ``BodyCost``) guides it
    to where it can move an object while no sampled sequence moves one yet, as
    the robot in a VP2 goal image does; weight 0.5 keeps it below the objects'.
    """
    names = list(_from_task(env, "goal bodies", lambda: env.goal_body_names))
    ids = [env.body_names.index(name) for name in [*names, env.effector_body]]
    return np.array(ids), np.array([1.0] * len(names) + [0.5])


def goal_state(env) -> np.ndarray:
    """``(S,)`` the current state with the task's objects at their goals and the effector beside them.

    See ``goal_state``; ``env``'s state is left untouched.
    """
    return _from_task(env, "goal configuration", env.goal_state)


def render_goal(env) -> Goal:
    """Render the goal configuration of ``env``'s current episode; ``env``'s state is restored exactly."""
    body_ids, weights = goal_bodies(env)
    current = env.get_state()
    try:
        env.set_state(goal_state(env))
        frame = env.render()

        positions = body_poses(env.data)[body_ids, :3, 3].copy()
    finally:
        env.set_state(current)
    rgbd = to_rgbd(frame)
    return Goal(
        rgb=rgbd.rgb[0],
        frame=frame,
        body_ids=body_ids,
        body_weights=weights,
        body_positions=positions,
        body_centroids=body_centroids(frame, body_ids),
        cloud=rgbd.to_points(with_colors=False).to_world().positions,
        push_offset=_push_offset(env),
    )


def _push_offset(env) -> float | None:
    """A pushing task's contact distance (see ``Goal.push_offset``); None for other tasks."""
    return getattr(env, "push_contact_distance", None)
