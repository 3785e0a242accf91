"""A small fixed set of rendered push transitions, for backbone tests and benchmarks.

Each transition: a table, a red box and a static green sphere (random places
per transition), rendered exactly (ray-cast depth and segmentation) at t; the
action ``a`` ``(2,)`` in ``[-1, 1]^2`` translates the box by ``max_push * a``
metres in the table plane; frame t+1 is rendered after the move, and the
ground-truth flow comes from the poses (``pcflow.rigid_body_flow``). The
flow is therefore a function of the action and of where the box is, so
"the action changes the flow" is learnable. Needs no simulator.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from pcflow.data.batch import TransitionBatch
from pcflow.data.synthetic import MeshScene, look_at, planar_pose
from pcflow.geometry.camera import CameraIntrinsics
from pcflow.geometry.flow import rigid_body_flow
from pcflow.geometry.frames import RGBDFrame

__all__ = ["push_batches"]


def _scene() -> MeshScene:
    import trimesh

    meshes = [trimesh.creation.box(extents=(0.8, 0.6, 0.04)),
              trimesh.creation.box(extents=(0.09, 0.07, 0.07)),
              trimesh.creation.icosphere(subdivisions=2, radius=0.035)]
    return MeshScene(meshes, np.array([(0.55, 0.45, 0.35), (0.85, 0.2, 0.2), (0.2, 0.7, 0.3)]))


def push_batches(
    num_batches: int, batch_size: int = 4, image_size: int = 32, seed: int = 0, max_push: float = 0.03
) -> list[TransitionBatch]:
    """``num_batches`` batches of ``batch_size`` push transitions, deterministic per ``seed``.

    Args:
        image_size: frames are ``image_size x image_size``.
        max_push: box displacement in metres at ``|a_i| = 1``.

    Returns:
        ``TransitionBatch`` es with ``actions`` ``(B, 2)``, flow in metres
        (camera frame of t), ``flow_valid`` = frame t's valid depth.
    """
    if num_batches <= 0 or batch_size <= 0:
        raise ValueError(f"num_batches and batch_size must be > 0, got {num_batches} and {batch_size}")
    rng = np.random.default_rng(seed)
    scene = _scene()
    intrinsics = CameraIntrinsics.from_fov(fovy_deg=40.0, width=image_size, height=image_size)
    T_world_camera = look_at(eye=(0.0, -0.3, 0.5), target=(0.0, 0.0, 0.0))
    batches = []
    for _ in range(num_batches):
        samples = []
        for _ in range(batch_size):
            box = planar_pose(rng.uniform(-0.1, 0.1), rng.uniform(-0.07, 0.07), 0.035, rng.uniform(-math.pi, math.pi))
            sphere = planar_pose(rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), 0.035, 0.0)
            poses = torch.from_numpy(np.stack([planar_pose(0, 0, -0.02, 0), box, sphere])).float()
            action = rng.uniform(-1.0, 1.0, 2).astype(np.float32)
            next_poses = poses.clone()
            next_poses[1, :2, 3] += max_push * torch.from_numpy(action)
            frame, body = scene.render(poses, intrinsics, T_world_camera)
            next_frame, _ = scene.render(next_poses, intrinsics, T_world_camera)
            cloud = frame.to_points(with_colors=False)
            flow = rigid_body_flow(cloud.positions, body.view(-1)[cloud.pixel_idx], poses, next_poses, T_world_camera)
            flow_image, valid = cloud.splat(flow)
            samples.append((frame, next_frame, torch.from_numpy(action), flow_image, valid))
        frames, next_frames, actions, flows, valids = zip(*samples)
        batches.append(TransitionBatch(_stack(frames), torch.stack(actions), torch.cat(flows),
                                       torch.cat(valids), _stack(next_frames)))
    return batches


def _stack(frames: tuple[RGBDFrame, ...]) -> RGBDFrame:
    """One-sample frames of one camera into a batch."""
    return RGBDFrame(torch.cat([f.rgb for f in frames]), torch.cat([f.depth for f in frames]),
                     frames[0].intrinsics, torch.cat([f.T_world_camera for f in frames]))
