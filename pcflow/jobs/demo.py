"""The demos: the end-to-end world-model demo (``run_world_model_demo``, ``pcflow demo``) and the
geometry demo (``run_demo``, ``pcflow demo --geometry-only``, also a part of the first).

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
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from pcflow._checks import check_positive
from pcflow.data.synthetic import look_at, move_about_origins, planar_pose, tabletop_scene
from pcflow.geometry.camera import CameraIntrinsics, project_points
from pcflow.geometry.flow import flow_to_rgb, rigid_body_flow
from pcflow.geometry.points import PointCloud
from pcflow.geometry.splat import intrinsics_matrices, sample_depth
from pcflow.io import atomic_write_bytes, check_output_dir, markdown_table, save_png
from pcflow.jobs.collect import CollectConfig, collect, known_tasks
from pcflow.jobs.evaluate import EvalConfig, evaluate
from pcflow.locks import writer_lock
from pcflow.progress import progress_bar
from pcflow.training.trainer import TrainConfig, train
from pcflow.zoo import shipped_models

__all__ = ["DemoConfig", "depth_consistency", "run_demo", "run_world_model_demo"]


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
        dx, dy = rng.uniform(-0.02, 0.02, 2)
        motions[i] = planar_pose(dx, dy, 0.0, yaw)
    if num_bodies > 1:  # one object also rises and tilts: non-planar flow
        motions[1, 2, 3] = 0.01
        tilt = 0.08
        Rx = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
        motions[1, :3, :3] = motions[1, :3, :3] @ Rx
    return torch.from_numpy(motions).float()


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
    for t in progress_bar(range(steps), desc="demo: render + flow", unit="step"):
        next_poses = move_about_origins(poses, motion)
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

            tmp = out / ".cloud_t0.tmp.ply"  # written beside, then renamed in: readers never see half a file
            o3d.t.io.write_point_cloud(str(tmp), cloud.to_open3d(tensor=True))
            tmp.replace(out / "cloud_t0.ply")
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


@dataclass
class DemoConfig:
    """Options of ``pcflow demo``: collect -> train FlowDreamer (and Vanilla beside it) -> evaluate -> report.

    Attributes:
        out: report folder (``data/``, ``run/``, ``eval/``, ``vanilla/``, ``geometry/``, ``report.json``,
            ``README.md``).
        seed: data, initialisation, training and sampling.
        size: image side in pixels (with ``geometry_only``, e.g. 128).
        episodes: push episodes to collect (split 60/10/30 so the test split holds whole rollout windows).
        episode_steps: transitions per episode (the evaluation window is ``min(15, episode_steps)``).
        train_steps: optimiser steps: past stage 1's zero-flow plateau with the default (balanced) flow loss
            and normalised actions, far from converged.
        batch_size: samples per step.
        lr: AdamW learning rate (10x the paper's, for the short budget).
        warmup_steps: its linear warm-up.
        threads: torch CPU threads per training process (0: torch's default).
        model_size: world-model size preset (``small``: the default of ``pcflow train``).
        compare_vanilla: also train Vanilla (no flow stage) on the same data and budget, in a second
            process at the same time, for the "does the flow help" row.
        num_inference_steps: DDIM steps per predicted frame in the evaluation.
        copy_static_mm: also evaluate FlowDreamer copying frame t outside the pixels its points moving
            more than this many millimetres touch (``pcflow eval --copy-static-mm``; the row "FlowDreamer,
            static copied"); None: not.
        geometry_only: run only the geometry demo (ray-cast RGB-D -> point clouds -> ground-truth scene
            flow -> splatting, checked physically against the next frame's depth; ``run_demo``).
    """

    out: Path = Path("outputs/demo")
    seed: int = 0
    size: int = 64
    episodes: int = 40
    episode_steps: int = 20
    train_steps: int = 600
    batch_size: int = 8
    lr: float = 1e-3
    warmup_steps: int = 50
    threads: int = 1
    model_size: Literal["tiny", "small"] = "small"
    compare_vanilla: bool = True
    num_inference_steps: int = 2
    copy_static_mm: float | None = 10.0
    geometry_only: bool = False

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.copy_static_mm is not None:  # checked before the training, not at the evaluation after it
            self.copy_static_mm = check_positive("copy_static_mm", self.copy_static_mm)


def _evaluate_with_threads(config: EvalConfig, threads: int) -> dict:
    """``evaluate`` in a worker process with ``threads`` torch threads (0: torch's default)."""
    if threads:
        torch.set_num_threads(threads)
    return evaluate(config)


def run_world_model_demo(config: DemoConfig) -> dict:
    """Collect -> train -> evaluate -> report (see ``DemoConfig``), in under 8 minutes on 2 CPU cores (3.7-3.9 min
    measured over seeds 0-2). Holds the writer lock of ``config.out`` (``pcflow.locks``) throughout.

    Returns:
        the report (also ``out/report.json``).
    """
    check_output_dir(config.out)
    with writer_lock(config.out, "pcflow demo"):
        return _world_model_demo(config)


def _world_model_demo(config: DemoConfig) -> dict:
    import time
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    out, seed, size, episodes, episode_steps = config.out, config.seed, config.size, config.episodes, config.episode_steps
    train_steps, batch_size, lr, warmup_steps = config.train_steps, config.batch_size, config.lr, config.warmup_steps
    threads, model_size, compare_vanilla = config.threads, config.model_size, config.compare_vanilla
    num_inference_steps = config.num_inference_steps
    start = time.perf_counter()
    if threads:
        torch.set_num_threads(threads)  # the geometry check here, after the worker processes
    # MuJoCo's push task when it is installed; the ray-cast tabletop (no simulator) otherwise
    task = "push" if "push" in known_tasks() else "raycast-tabletop"
    data = out / "data"
    print(f"[1/4] collecting {episodes} {task} episodes of {episode_steps} steps at {size}x{size} -> {data}", flush=True)
    collect(CollectConfig(out=data, task=task, episodes=episodes, steps=episode_steps, seed=seed, workers=2,
                          image_size=size, split_fractions=(0.6, 0.1, 0.3), progress=False))
    variants = {"flowdreamer": out / "run", **({"vanilla": out / "vanilla"} if compare_vanilla else {})}
    configs = {variant: TrainConfig(data=data, out=run, preset=variant, size=model_size, steps=train_steps,
                                    batch_size=batch_size, lr=lr, warmup_steps=warmup_steps, seed=seed,
                                    threads=threads, checkpoint_every=max(1, train_steps // 3), log_every=10,
                                    progress=False, tensorboard=False)
               for variant, run in variants.items()}
    print(f"[2/4] training {' and '.join(configs)} ({model_size}) for {train_steps} steps x batch {batch_size}, "
          f"{'in parallel processes' if len(configs) > 1 else 'one process'}", flush=True)
    # one process per variant: each trains single-threaded, so two share two cores without contention
    with ProcessPoolExecutor(max_workers=len(configs), mp_context=get_context("spawn")) as pool:
        trained = dict(zip(configs, pool.map(train, configs.values())))
    print("[3/4] evaluating: rollouts from one context frame on the test episodes", flush=True)
    window = min(15, episode_steps)
    evaluations = {variant: (run, None) for variant, run in variants.items()}
    if config.copy_static_mm is not None:
        evaluations["flowdreamer_static_copied"] = (variants["flowdreamer"], config.copy_static_mm)
    shipped = _SHIPPED_MODEL in shipped_models() and task == "push" and size == 64
    if shipped:  # what a trained model looks like on the same test windows (pcflow/zoo/push64/README.md)
        evaluations[_SHIPPED_MODEL] = (Path(_SHIPPED_MODEL), None)
    eval_configs = [EvalConfig(ckpt=run, data=data, out=out / ("eval" if name == "flowdreamer" else f"eval_{name}"),
                               window=window, seed=seed, num_inference_steps=num_inference_steps, scheduler="ddim",
                               copy_static_mm=copy_static_mm, gifs=2 if name in ("flowdreamer", _SHIPPED_MODEL) else 0)
                    for name, (run, copy_static_mm) in evaluations.items()]
    # two at a time, one thread each, as the training
    with ProcessPoolExecutor(max_workers=min(2, len(eval_configs)), mp_context=get_context("spawn")) as pool:
        results = dict(zip(evaluations, pool.map(partial(_evaluate_with_threads, threads=threads), eval_configs)))
    print("[4/4] geometry check: point clouds, ground-truth scene flow, splatting", flush=True)
    geometry = run_demo(out / "geometry", seed=seed, size=64, steps=3)
    wall = time.perf_counter() - start
    metrics, copy = results["flowdreamer"], results["flowdreamer"]["copy_frame"]
    report = {
        "task": task, "size": size, "episodes": episodes, "train_steps": train_steps, "batch_size": batch_size,
        "model_size": model_size, "windows": metrics["windows"], "copy_static_mm": config.copy_static_mm,
        "train_samples_per_second": {v: r.samples_per_second for v, r in trained.items()},
        "stage1_first_step": {k: metrics[k] for k in ("flow_epe_moving_first_step_cm", "zero_flow_epe_moving_first_step_cm",
                                                     "flow_moving_ratio_first_step", "flow_epe_static_first_step_cm",
                                                     "flow_moving_ratio_first_step_effector",
                                                     "flow_moving_ratio_first_step_objects")},
        "stage1_rollout": {k: metrics[k] for k in ("flow_moving_ratio", "flow_moving_ratio_effector",
                                                  "flow_moving_ratio_objects")},
        "shipped": None if not shipped else {
            "name": _SHIPPED_MODEL, **{k: results[_SHIPPED_MODEL][k] for k in (
                "flow_moving_ratio_first_step", "flow_moving_ratio_first_step_effector",
                "flow_moving_ratio_first_step_objects", "flow_moving_ratio", "flow_moving_ratio_effector",
                "flow_moving_ratio_objects")}},
        "t+1": {"psnr_moving": {v: r["psnr_moving_per_step"][0] for v, r in results.items()} | {
                    "copy_frame": copy["psnr_moving_per_step"][0]},
                "psnr": {v: r["psnr_per_step"][0] for v, r in results.items()} | {"copy_frame": copy["psnr_per_step"][0]}},
        "window_mean": {v: {k: r[k] for k in ("psnr", "psnr_moving", "ssim")} for v, r in results.items()}
        | {"copy_frame": {k: copy[k] for k in ("psnr", "psnr_moving", "ssim")}},
        "geometry_median_depth_error_m": geometry["median_depth_error_m"],
        "wall_seconds": wall,
        "files": {"eval/metrics.md": "FlowDreamer's table", "eval/metrics.json": "all metrics",
                  "eval/rollout_00.gif": "GT | prediction | GT flow | predicted flow",
                  "eval/rollouts/": "predicted RGB-D + flow as an episode store (pcflow view)",
                  "run/log.csv": "training losses and moving-point flow errors", "geometry/": "the geometry demo",
                  "data/": "the collected store",
                  **({"eval_vanilla/metrics.md": "Vanilla's table"} if compare_vanilla else {}),
                  **({f"eval_{_SHIPPED_MODEL}/rollout_00.gif": f"the shipped {_SHIPPED_MODEL} model on the same "
                      "test windows (GT | prediction | GT flow | predicted flow)"} if shipped else {}),
                  **({"eval_flowdreamer_static_copied/metrics.md": "FlowDreamer's, frame t copied outside the "
                      "predicted motion"} if config.copy_static_mm is not None else {})},
    }
    atomic_write_bytes(out / "report.json", json.dumps(report, indent=2).encode())
    readme = _demo_readme(report, (out / "eval" / "metrics.md").read_text(), window, wall)
    atomic_write_bytes(out / "README.md", readme.encode())
    return report


#: the shipped model the demo scores beside the one it trains (pcflow.zoo), and its name in the report
_SHIPPED_MODEL = "push64"
_SHIPPED_LABEL = "push64 (shipped)"


def _ratio(value: float | None) -> str:
    return "–" if value is None else f"{value:.2f}x"


def _demo_readme(report: dict, metrics_md: str, window: int, wall: float) -> str:
    """The demo's README.md: what stage 1 learnt on moving points, t+1 on the moving region, the tables."""
    stage1, t1, shipped = report["stage1_first_step"], report["t+1"], report["shipped"]

    def dB(value) -> str:
        return "–" if value is None else f"{value:.2f} dB"

    rows = [[name, dB(t1["psnr_moving"].get(key)), dB(t1["psnr"].get(key)),
             dB(report["window_mean"][key]["psnr_moving"]), dB(report["window_mean"][key]["psnr"])]
            for key, name in (("flowdreamer", "FlowDreamer"), ("flowdreamer_static_copied", "FlowDreamer, static copied"),
                              ("vanilla", "Vanilla"), (_SHIPPED_MODEL, _SHIPPED_LABEL), ("copy_frame", "Copy frame t"))
            if key in t1["psnr"]]
    table = markdown_table(["", "t+1 moving region", "t+1 full frame", "window, moving region", "window, full frame"],
                           rows)
    ratio = stage1["flow_moving_ratio_first_step"]
    lines = [
        "# pcflow demo report\n",
        f"{report['episodes']} {report['task']} episodes at {report['size']}x{report['size']}; "
        f"{' and '.join(report['train_samples_per_second'])} ({report['model_size']}) trained "
        f"{report['train_steps']} steps x batch {report['batch_size']}; {report['windows']} test window(s) of "
        f"{window} steps rolled out from one context frame. Wall time {wall / 60:.1f} min.\n",
        "## Stage 1: does the predicted flow move what the action moves?\n",
        "On the test windows' first steps (true context frame), on the points whose ground-truth flow exceeds "
        f"1 mm: end-point error **{10 * stage1['flow_epe_moving_first_step_cm']:.1f} mm** against "
        f"{10 * stage1['zero_flow_epe_moving_first_step_cm']:.1f} mm for predicting no motion "
        f"(ratio **{ratio:.2f}**; 1.0 = nothing learnt). Static points: "
        f"{10 * stage1['flow_epe_static_first_step_cm']:.2f} mm.\n" if ratio is not None else
        "No moving point in the test windows.\n",
        "Per body, as EPE / zero flow on the moving points, on the first steps and over the whole rollout (stage 1 "
        "fed the world model's own frames):\n",
        markdown_table(["", "first step", f"{window}-step rollout",
                        *([f"{_SHIPPED_LABEL}: first step", "rollout"] if shipped else [])],
                       [[name, _ratio(stage1.get(f"flow_moving_ratio_first_step{key}")),
                         _ratio(report["stage1_rollout"].get(f"flow_moving_ratio{key}")),
                         *([_ratio(shipped.get(f"flow_moving_ratio_first_step{key}")),
                            _ratio(shipped.get(f"flow_moving_ratio{key}"))] if shipped else [])]
                        for key, name in (("", "all moving points"), ("_effector", "effector (the pusher)"),
                                          ("_objects", "objects (the blocks)"))]),
        "## Next frames\n",
        "PSNR on the moving region (the pixels that change or move in each ground-truth step) and on the full "
        "frame, at t+1 and over the whole window:\n",
        table,
        *([f"\"Static copied\": FlowDreamer's prediction kept only where its flow moves points by more than "
           f"{report['copy_static_mm']:g} mm (where they are and where they land), frame t elsewhere.\n"]
          if report["copy_static_mm"] is not None else []),
        "FlowDreamer's full table (`eval/metrics.md`):\n", metrics_md,
        "\nFiles:\n", *[f"- `{k}`: {v}" for k, v in report["files"].items()],
        "\nA demo budget, trained with pcflow's recipe (`pcflow train --recipe pcflow`): the models are far from "
        "converged; docs/results.md, \"The world model on push\", has the ablation.\n",
        *([f"\n{_SHIPPED_LABEL}: the FlowDreamer model that ships with pcflow, trained with the same recipe for "
           f"longer on other push episodes (its card: `pcflow/zoo/{_SHIPPED_MODEL}/README.md`), scored on the same "
           f"test windows; its rollout: `eval_{_SHIPPED_MODEL}/rollout_00.gif`.\n"] if shipped else []),
    ]
    return "\n".join(lines)
