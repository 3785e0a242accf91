"""Episodes of a ray-cast tabletop (no physics), with exact ground-truth scene flow.

A stand-in data source that needs only Open3D: the objects of
``pcflow.data.synthetic.tabletop_scene`` move by random planar pushes, the
action is the push of object 1. It exercises the store, the collection
machinery and the flow estimator without a simulator; the task name is
``raycast-tabletop``.
"""

from __future__ import annotations

import numpy as np
import torch

from pcflow.data.episode import Episode
from pcflow.data.synthetic import look_at, move_about_origins, planar_pose, tabletop_scene
from pcflow.geometry.camera import CameraIntrinsics, unproject_depth
from pcflow.geometry.flow import rigid_body_flow
from pcflow.io import to_uint8

__all__ = ["raycast_episode", "RAYCAST_TASK"]

RAYCAST_TASK = "raycast-tabletop"
#: bounds of the actions (dx, dy metres, dyaw radians) the episodes draw uniformly
ACTION_LOW, ACTION_HIGH = (-0.02, -0.02, -0.15), (0.02, 0.02, 0.15)


def raycast_episode(seed: int, num_steps: int, image_size: int = 64, num_objects: int = 3) -> Episode:
    """A tabletop episode of ``num_steps`` random pushes, deterministic per ``seed``.

    Actions are ``(T, 3)`` float32 ``(dx, dy, dyaw)`` of object 1 (metres,
    radians, world frame); the other objects drift by smaller random pushes.
    Every object rotates about its own centre. Flow is exact (rigid bodies);
    ``flow_valid`` is where frame t has depth.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if image_size < 8:
        raise ValueError(f"image_size must be >= 8, got {image_size}")
    rng = np.random.default_rng(seed)
    scene, poses0 = tabletop_scene(seed=seed, num_objects=num_objects)
    intrinsics = CameraIntrinsics.from_fov(fovy_deg=55.0, width=image_size, height=image_size)
    T_wc = look_at(eye=(0.0, -0.6, 0.7), target=(0.0, 0.0, 0.0)).double()
    N = scene.num_bodies
    poses = [poses0.double()]
    actions = rng.uniform(ACTION_LOW, ACTION_HIGH, size=(num_steps, 3))
    for t in range(num_steps):
        motions = np.tile(np.eye(4), (N, 1, 1))  # the table (body 0) stays
        for i in range(1, N):
            dx, dy, dyaw = actions[t] if i == 1 else rng.uniform([-0.01, -0.01, -0.1], [0.01, 0.01, 0.1])
            motions[i] = planar_pose(dx, dy, 0.0, dyaw)
        poses.append(move_about_origins(poses[-1], torch.from_numpy(motions)))

    rgb, depth, seg = [], [], []
    for p in poses:
        frame, body = scene.render(p, intrinsics, T_wc)
        rgb.append(to_uint8(frame.rgb[0].permute(1, 2, 0)))
        depth.append(frame.depth[0, 0].numpy())
        seg.append(body[0, 0].numpy().astype(np.int32))
    H = W = image_size
    flow = np.zeros((num_steps, H, W, 3), dtype=np.float32)
    valid = np.zeros((num_steps, H, W), dtype=bool)
    for t in range(num_steps):
        mask = depth[t] > 0
        points = unproject_depth(torch.from_numpy(depth[t]).double(), intrinsics)[torch.from_numpy(mask)]
        body_id = torch.from_numpy(seg[t][mask]).long()
        f = rigid_body_flow(points, body_id, poses[t], poses[t + 1], T_wc)
        flow[t][mask] = f.float().numpy()
        valid[t] = mask
    body_poses = torch.stack(poses).numpy()
    yaw = np.arctan2(body_poses[:, :, 1, 0], body_poses[:, :, 0, 0])
    states = np.concatenate([body_poses[:, :, :2, 3].reshape(num_steps + 1, -1), yaw], axis=1)
    return Episode(
        rgb=np.stack(rgb), depth=np.stack(depth).astype(np.float32), segmentation=np.stack(seg),
        flow=flow, flow_valid=valid, actions=actions.astype(np.float32), intrinsics=intrinsics,
        T_world_camera=np.repeat(T_wc.numpy()[None], num_steps + 1, axis=0), body_poses=body_poses,
        states=states.astype(np.float64),
        metadata={"task": RAYCAST_TASK, "seed": int(seed), "num_objects": num_objects,
                  "body_names": ["table"] + [f"object{i}" for i in range(1, N)],
                  "action_space": "dx, dy, dyaw of object 1 (world frame)",
                  "action_low": list(ACTION_LOW), "action_high": list(ACTION_HIGH)},
    )
