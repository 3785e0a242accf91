"""The demos: the end-to-end world-model demo (:func:`run_world_model_demo`, ``pcflow demo``) and the
geometry demo (:func:`run_demo`, ``pcflow demo --geometry-only``, also a part of the first).

World model: collect a small push data set in MuJoCo, train the default
FlowDreamer briefly, evaluate it by the paper's protocol and write a report
folder (metrics, the paper's table, rollout GIFs with flow, the geometry check).

Geometry: a tabletop of rigid objects moves for a few steps; every step is rendered
(ray-cast, exact depth and segmentation), unprojected to a point cloud, given
its ground-truth scene flow from the bodies' poses, and the flow is splatted
back onto the image grid. The report checks the flow physically: points moved
by the flow and z-buffered into the next frame must land on that frame's depth.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from pcflow.camera import CameraIntrinsics, project_points
from pcflow.flow import flow_to_rgb, rigid_body_flow
from pcflow.io import atomic_write_bytes, save_png
from pcflow.points import PointCloud
from pcflow.splat import intrinsics_matrices, sample_depth
from pcflow.synthetic import look_at, tabletop_scene

__all__ = ["run_demo", "run_world_model_demo", "depth_consistency"]


def depth_consistency(moved: PointCloud, next_depth: torch.Tensor, moving: torch.Tensor) -> float:
    """Median ``|z - D_{t+1}(u, v)|`` in metres of moving points projected into frame t+1.

    ``moved`` are frame t's points moved by a flow (camera frame, static
    camera); ``next_depth`` is ``(B, 1, H, W)`` frame t+1 depth, looked up
    bilinearly away from depth edges; ``moving`` is ``(P,)`` bool, the points
    whose body moves. Points hidden in frame t+1 raise a few errors; the
    median ignores them.
    """
    K = intrinsics_matrices(moved.intrinsics, moved.batch_size, moved.device, moved.positions.dtype)
    points, batch_idx = moved.positions[moving], moved.batch_idx[moving]
    uv, z = project_points(points, K[batch_idx])
    observed, valid = sample_depth(next_depth, uv, batch_idx)
    if not bool(valid.any()):
        return float("nan")
    return float((z[valid] - observed[valid]).abs().median())


def _random_motion(rng: np.random.Generator, num_bodies: int) -> torch.Tensor:
    """``(N, 4, 4)`` per-step world-frame motions: planar pushes, one lifted, tilting object."""
    motions = np.tile(np.eye(4), (num_bodies, 1, 1))
    for i in range(1, num_bodies):
        yaw = rng.uniform(-0.15, 0.15)
        c, s = math.cos(yaw), math.sin(yaw)
        motions[i, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        motions[i, :2, 3] = rng.uniform(-0.02, 0.02, 2)
    if num_bodies > 1:  # one object also rises and tilts: non-planar flow
        motions[1, 2, 3] = 0.01
        tilt = 0.08
        Rx = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
        motions[1, :3, :3] = motions[1, :3, :3] @ Rx
    return torch.from_numpy(motions).float()


def _apply_motion_about_centres(poses: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
    """Rotate each body about its own origin and translate it (body 0 stays)."""
    new = poses.clone()
    new[:, :3, :3] = motion[:, :3, :3] @ poses[:, :3, :3]
    new[:, :3, 3] = poses[:, :3, 3] + motion[:, :3, 3]
    return new


def run_demo(out: Path = Path("outputs/demo"), seed: int = 0, size: int = 128, steps: int = 6) -> dict:
    """Render a moving tabletop, compute and check its scene flow, write a report folder.

    Args:
        out: report folder (created).
        seed: scene layout and motions.
        size: image width and height in pixels.
        steps: number of transitions.

    Returns:
        the report as a dict (also written to ``out/report.json``).
    """
    from tqdm import tqdm

    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    scene, poses = tabletop_scene(seed=seed, num_objects=3)
    intrinsics = CameraIntrinsics.from_fov(fovy_deg=55.0, width=size, height=size)
    T_world_camera = look_at(eye=(0.0, -0.6, 0.7), target=(0.0, 0.0, 0.0))
    motion = _random_motion(rng, scene.num_bodies)

    frame, body = scene.render(poses, intrinsics, T_world_camera)
    rows, per_step = [], []
    for t in tqdm(range(steps), desc="demo: render + flow", unit="step"):
        next_poses = _apply_motion_about_centres(poses, motion)
        next_frame, next_body = scene.render(next_poses, intrinsics, T_world_camera)
        cloud = frame.to_points()
        body_id = body.view(-1)[cloud.pixel_idx]
        flow = rigid_body_flow(cloud.positions, body_id, poses, next_poses, T_world_camera)
        cloud = cloud.with_attributes(flow=flow)
        flow_image, _ = cloud.splat("flow")
        moving = flow.norm(dim=1) > 1e-6
        err_flow = depth_consistency(cloud.offset("flow"), next_frame.depth, moving)
        err_zero = depth_consistency(cloud, next_frame.depth, moving)
        per_step.append({"step": t, "points": cloud.num_points, "moving_points": int(moving.sum()),
                         "max_flow_m": float(flow.norm(dim=1).max()),
                         "median_depth_error_m": err_flow, "median_depth_error_zero_flow_m": err_zero})
        rows.append((frame.rgb, frame.depth, flow_image))
        if t == 0:
            import open3d as o3d

            o3d.t.io.write_point_cloud(str(out / "cloud_t0.ply"), cloud.to_open3d(tensor=True))
        frame, body, poses = next_frame, next_body, next_poses

    # One normalisation for every step, so a single legend reads all rows.
    flow_max = max(float(flow_image.norm(dim=1).max()) for _, _, flow_image in rows)
    depth_max = max(float(depth.max()) for _, depth, _ in rows)
    save_png(out / "frames.png", torch.cat([
        torch.cat([rgb, (depth / depth_max).expand(-1, 3, -1, -1), flow_to_rgb(flow_image, flow_max)[0]], dim=3)[0]
        for rgb, depth, flow_image in rows], dim=1))
    errors = [s["median_depth_error_m"] for s in per_step]
    zero = [s["median_depth_error_zero_flow_m"] for s in per_step]
    report = {
        "seed": seed, "size": size, "steps": steps,
        "median_depth_error_m": float(np.median(errors)),
        "median_depth_error_zero_flow_m": float(np.median(zero)),
        "flow_max_m": flow_max,
        "per_step": per_step,
        "files": {"frames.png": "rows: steps; columns: RGB | depth | flow (R,G,B = x,y,z / flow_max_m)",
                  "cloud_t0.ply": "frame 0 points with colors and flow (camera frame, metres)"},
    }
    atomic_write_bytes(out / "report.json", json.dumps(report, indent=2).encode())
    return report


def run_world_model_demo(out: Path = Path("outputs/demo"), seed: int = 0, size: int = 32, episodes: int = 8,
                         episode_steps: int = 20, train_steps: int = 400, batch_size: int = 4,
                         lr: float = 1e-3, threads: int = 1, model_size: str = "small") -> dict:
    """Collect -> train FlowDreamer -> evaluate -> report, in a few minutes on 2 CPU cores.

    Args:
        out: report folder (``data/``, ``run/``, ``eval/``, ``geometry/``, ``report.json``, ``README.md``).
        seed: data, initialisation, training and sampling.
        size: image side in pixels.
        episodes: push episodes to collect (split 60/10/30 so the test split holds whole rollout windows).
        episode_steps: transitions per episode (the evaluation window is ``min(15, episode_steps)``).
        train_steps: optimiser steps (a demo budget: the model is far from converged).
        batch_size: samples per step.
        lr: AdamW learning rate (10x the paper's, for the short budget).
        threads: torch CPU threads (1 avoids oversubscribing a busy CPU; 0: torch's default).
        model_size: world-model size preset (``small``: the default of ``pcflow train``).

    Returns:
        the report (also ``out/report.json``).
    """
    import time

    from pcflow.data.collect import collect, known_tasks
    from pcflow.evaluate import EvalConfig, copy_frame_baseline, evaluate
    from pcflow.train import TrainConfig, train

    out = Path(out)
    start = time.perf_counter()
    if threads:
        torch.set_num_threads(threads)
    # MuJoCo's push task when it is installed; the ray-cast tabletop (no simulator) otherwise
    task = "push" if "push" in known_tasks() else "raycast-tabletop"
    data = out / "data"
    print(f"[1/4] collecting {episodes} {task} episodes of {episode_steps} steps at {size}x{size} -> {data}")
    collect(data, task, episodes, num_steps=episode_steps, seed=seed, workers=2, image_size=size,
            split_fractions=(0.6, 0.1, 0.3))
    print(f"[2/4] training FlowDreamer ({model_size}) for {train_steps} steps")
    trained = train(TrainConfig(data=data, out=out / "run", preset="flowdreamer", size=model_size, steps=train_steps,
                                batch_size=batch_size, lr=lr, seed=seed, checkpoint_every=max(1, train_steps // 3),
                                log_every=5, tensorboard=False))
    print("[3/4] evaluating: rollouts from one context frame on the test episodes")
    window = min(15, episode_steps)
    metrics = evaluate(EvalConfig(ckpt=out / "run", data=data, out=out / "eval", window=window, seed=seed,
                                  num_inference_steps=10, scheduler="ddim", gifs=2))
    copy = copy_frame_baseline(data, window)
    print("[4/4] geometry check: point clouds, ground-truth scene flow, splatting")
    geometry = run_demo(out / "geometry", seed=seed, size=64, steps=3)
    wall = time.perf_counter() - start
    report = {
        "task": task, "size": size, "episodes": episodes, "train_steps": train_steps,
        "train_samples_per_second": trained.samples_per_second,
        "model_size": model_size, "psnr": metrics["psnr"], "ssim": metrics["ssim"],
        "flow_epe_cm": metrics["flow_epe_cm"], "copy_frame_psnr": copy["psnr"], "copy_frame_ssim": copy["ssim"],
        "windows": metrics["windows"], "geometry_median_depth_error_m": geometry["median_depth_error_m"],
        "wall_seconds": wall,
        "files": {"eval/metrics.md": "the paper's table", "eval/metrics.json": "all metrics",
                  "eval/rollout_00.gif": "GT | prediction | GT flow | predicted flow",
                  "eval/rollouts/": "predicted RGB-D + flow as an episode store (pcflow view)",
                  "run/log.csv": "training losses", "geometry/": "the geometry demo", "data/": "the collected store"},
    }
    atomic_write_bytes(out / "report.json", json.dumps(report, indent=2).encode())
    readme = ["# pcflow demo report\n", f"{episodes} {task} episodes at {size}x{size}; FlowDreamer ({model_size}) trained "
              f"{train_steps} steps x batch {batch_size}; {metrics['windows']} test window(s) of {window} steps rolled "
              f"out from one context frame. Wall time {wall / 60:.1f} min.\n",
              (out / "eval" / "metrics.md").read_text(),
              f"\nCopying the context frame (\"nothing moves\") scores {copy['psnr']:.2f} dB PSNR / "
              f"{copy['ssim']:.3f} SSIM on the same windows.\n", "\nFiles:\n",
              *[f"- `{k}`: {v}" for k, v in report["files"].items()],
              "\nA demo budget: the model is far from converged; see docs/results.md for the ablation.\n"]
    atomic_write_bytes(out / "README.md", "\n".join(readme).encode())
    return report
