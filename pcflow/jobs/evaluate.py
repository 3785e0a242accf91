"""The paper's video-prediction protocol: ``pcflow eval``.

Held-out episodes (the ``test`` split by default; never ``train``) are cut
into non-overlapping windows of ``window`` steps (15 in the paper). Each window
is rolled out autoregressively from **one** ground-truth context frame (its
first frame) and its actions; the predicted frames ``1 .. L`` are compared
with the ground truth: PSNR, SSIM, the 3D flow end-point error of stage 1,
and LPIPS / FID / FVD / DINOv2 / CLIP where local weights are given
(``FeatureMetricPaths``). ``gtflow`` is fed the
ground-truth flow of every step (it is the upper bound, not a world model).

Little of a tabletop frame moves, so full-frame PSNR and all-points EPE mostly
measure the static scene. Beside them: PSNR / SSIM on the moving region of
each step (``moving_region``), the EPE on moving points
beside the zero-flow EPE on the same points
(``FlowErrors``), and the copy-the-context-frame
reference on the same windows.

Writes to ``out``: ``metrics.json`` (means, per-step PSNR/SSIM, per-window
values, the copy-the-frame reference, the episodes used), ``metrics.md`` (the
paper's table layout with the reference row, and per-step PSNR of the model vs
copying the frame),
``rollout_XX.gif`` and ``.png`` (GT | prediction | GT flow | predicted flow),
``flow_legend.png``, and ``rollouts/`` (an episode store of the predicted
frames, depths and flows: ``pcflow view OUT/rollouts``).

Each run replaces ``rollouts/`` only when it is eval's own store (marked with
``ROLLOUT_STORE_MARK``) and refuses an ``out`` that is a file, a
``rollouts/`` that is anything else, or report files it did not write
(``docs/reliability.md``, "What jobs write and never delete").
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from backbones import FlowBackbone, own_rollout
from pcflow._checks import check_positive
from pcflow.data.bodies import BODY_GROUPS, group_maps
from pcflow.data.datasets import WindowDataset, open_source
from pcflow.data.episode import Episode
from pcflow.data.store import EpisodeStore, replace_job_store
from pcflow.errors import OutputFolderError
from pcflow.geometry.flow import flow_to_rgb
from pcflow.io import (
    atomic_write_bytes,
    check_output_dir,
    markdown_table,
    read_json,
    save_gif,
    save_png,
    to_uint8,
    trained_on,
    training_differences,
)
from pcflow.locks import writer_lock
from pcflow.metrics import (
    PSNR_CAP_DB,
    FeatureMetricPaths,
    FeatureMetrics,
    FlowErrors,
    masked_psnr,
    masked_ssim,
    moving_region,
    psnr,
    ssim,
)
from pcflow.progress import progress_bar
from pcflow.signals import raise_if_interrupted
from pcflow.training.checkpoints import load_model, model_folder
from viz import save_flow_legend

__all__ = ["EvalConfig", "evaluate", "flow_valid", "rollout_windows", "metrics_table", "METRIC_COLUMNS", "score_next_frame"]

#: the paper's columns: (key in metrics.json, header, format)
METRIC_COLUMNS = (
    ("psnr", "PSNR ↑", "{:.2f}"),
    ("psnr_moving", "PSNR moving ↑", "{:.2f}"),
    ("ssim", "SSIM ↑", "{:.3f}"),
    ("lpips", "LPIPS ↓", "{:.3f}"),
    ("fid", "FID ↓", "{:.1f}"),
    ("fvd", "FVD ↓", "{:.1f}"),
    ("dinov2", "DINOv2 L2 ↓", "{:.3f}"),
    ("clip", "CLIP ↑", "{:.3f}"),
    ("flow_epe_cm", "flow EPE (cm) ↓", "{:.2f}"),
    ("flow_epe_moving_cm", "EPE moving (cm) ↓", "{:.2f}"),
    ("flow_moving_ratio", "EPE / zero flow (moving) ↓", "{:.2f}"),
    ("flow_moving_ratio_effector", "effector ↓", "{:.2f}"),
    ("flow_moving_ratio_objects", "objects ↓", "{:.2f}"),
)

#: per predicted frame: full-frame and moving-region PSNR / SSIM
IMAGE_METRICS = ("psnr", "ssim", "psnr_moving", "ssim_moving")

COPY_FRAME_NAME = "Copy the context frame (reference)"

#: the collection record that marks ``out/rollouts`` as eval's own store (only such a store is ever deleted)
ROLLOUT_STORE_MARK = {"written_by": "pcflow eval", "predicted": True}
#: files eval writes into ``out`` (beside rollout_XX.gif/.png and rollouts/)
_REPORT_FILES = ("metrics.json", "metrics.md", "flow_legend.png")


@dataclass
class EvalConfig:
    """Options of ``evaluate`` (``pcflow eval --help``).

    Attributes:
        ckpt: a run folder of ``pcflow train`` (its ``model/`` or latest checkpoint) or a model folder.
        data: the episode store or paper-format folder.
        out: report folder.
        split: held-out split to evaluate (``test``; ``val`` for model selection).
        window: steps per rollout window (non-overlapping; the paper: 15).
        batch_size: windows rolled out together.
        max_windows: evaluate at most this many windows (0: all), taken in order.
        seed: sampling noise (window batch ``i`` uses ``seed + i``).
        num_inference_steps: sampler steps (None: the model's; the pixel presets': 2).
        scheduler: sampler (None: the model's; the pixel presets': DDIM).
        reverse_flow: feed stage 2 the negated flow (the paper's analysis).
        copy_static_mm: copy frame t outside the pixels that points moving more than this many
            millimetres touch (``WorldModelConfig.copy_static_threshold_m``; None: the checkpoint's setting).
        carry_stage1_colors: stage 1 reads the context frame's colours carried along by its flow instead of
            stage 2's frames (``WorldModelConfig.carry_stage1_colors``; None: the checkpoint's setting).
        context_motion: for a stage 1 that reads the previous step's flow, start each window from the
            true flow of the step before its context frame (the motion a flow estimate on the last two
            camera frames gives); ``--no-context-motion`` starts from zero, as if the scene were still, so
            the model sees one frame as Vanilla does.
        gifs: how many windows get a GIF and a PNG strip.
        gif_scale: nearest-neighbour upscaling of the GIF frames.
        device: ``auto`` = CUDA if available, else CPU.
        name: the method's name in the table (None: the model's variant).
        metrics: local weights of the learned metrics.
    """

    ckpt: Path = Path("runs/flowdreamer")
    data: Path = Path("data/push")
    out: Path = Path("outputs/eval")
    split: Literal["test", "val"] = "test"
    window: int = 15
    batch_size: int = 8
    max_windows: int = 0
    seed: int = 0
    num_inference_steps: int | None = None
    scheduler: Literal["pndm", "ddim"] | None = None
    reverse_flow: bool = False
    copy_static_mm: float | None = None
    carry_stage1_colors: bool | None = None
    context_motion: bool = True
    gifs: int = 2
    gif_scale: int = 4
    device: str = "auto"
    name: str | None = None
    metrics: FeatureMetricPaths = field(default_factory=FeatureMetricPaths)

    def __post_init__(self) -> None:
        if self.split == "train":
            raise ValueError("evaluation uses held-out episodes: split must be 'test' or 'val'")
        for key in ("window", "batch_size", "gif_scale"):
            if getattr(self, key) < 1:
                raise ValueError(f"{key} must be >= 1, got {getattr(self, key)}")
        if self.max_windows < 0 or self.gifs < 0:
            raise ValueError("max_windows and gifs must be >= 0")
        if self.copy_static_mm is not None:
            self.copy_static_mm = check_positive("copy_static_mm", self.copy_static_mm)


def rollout_windows(model, windows, seed: int, num_inference_steps: int | None = None,
                    scheduler: str | None = None, reverse_flow: bool = False,
                    copy_static_threshold_m: float | None = None, carry_stage1_colors: bool | None = None):
    """Roll a ``WindowBatch`` out from its first frame only.

    The model sees frame 0 (RGB, depth, camera), the ``L`` actions (and the window's
    ``past_actions``, for a model with an action history, and the flow of the step before frame 0,
    for a stage 1 that reads it); frames
    ``1 .. L`` are never passed, except that ``gtflow`` is given the
    ground-truth flows. Returns the ``Rollout``.
    """
    device = model.device
    flows = (windows.flow * windows.flow_valid).to(device) if model.spec.gt_flow else None
    past = None if windows.past_actions is None else windows.past_actions.to(device)
    previous_flow = None if windows.previous_flow is None else windows.previous_flow[:, 0].to(device)
    return model.rollout(windows.frame(0).to(device), windows.actions.to(device), seed=seed, flows=flows,
                         num_inference_steps=num_inference_steps, scheduler=scheduler, reverse_flow=reverse_flow,
                         past_actions=past, copy_static_threshold_m=copy_static_threshold_m,
                         carry_stage1_colors=carry_stage1_colors, previous_flow=previous_flow)


def _format(value: float | None, fmt: str, spread: float | None = None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    text = fmt.format(value)
    return text + (" ± " + fmt.format(spread) if spread is not None and not math.isnan(spread) else "")


def metrics_table(rows: list[tuple[str, dict[str, Any]]], spreads: dict[str, dict[str, float]] | None = None) -> str:
    """The paper's table: one row per method; ``spreads[name][metric]`` adds ``± spread``.

    Columns without a value in any row are left out.
    """
    columns = [c for c in METRIC_COLUMNS if any(r.get(c[0]) is not None for _, r in rows)]
    return markdown_table(["Method", *(h for _, h, _ in columns)],
                          [[name, *(_format(row.get(k), f, (spreads or {}).get(name, {}).get(k)) for k, _, f in columns)]
                           for name, row in rows])


def _strip(gt: torch.Tensor, pred: torch.Tensor, gt_flow: torch.Tensor, pred_flow: torch.Tensor,
           flow_max: float, scale: int) -> torch.Tensor:
    """``(T, 3, H, 4W*scale...)`` frames: GT | prediction | GT flow | predicted flow, side by side."""
    panels = [gt, pred, flow_to_rgb(gt_flow, flow_max)[0], flow_to_rgb(pred_flow, flow_max)[0]]
    frames = torch.cat(panels, dim=3)
    return frames.repeat_interleave(scale, 2).repeat_interleave(scale, 3)


def _write_rollout_store(root: Path, windows, rollout, split: str) -> None:
    """Predicted windows as episodes (context frame + predictions, predicted flows) for ``pcflow view``."""
    store = EpisodeStore(root, mode="a")
    B, L = windows.actions.shape[:2]
    for b in range(B):
        rgb = torch.cat([windows.rgb[b, :1], rollout.rgb[b]]).clamp(0, 1)
        depth = torch.cat([windows.depth[b, :1], rollout.depths[b]])
        intrinsics = windows.intrinsics[b] if isinstance(windows.intrinsics, tuple) else windows.intrinsics
        episode = Episode(
            rgb=to_uint8(rgb.permute(0, 2, 3, 1)),
            depth=depth[:, 0].numpy().astype(np.float32),
            segmentation=np.full(depth[:, 0].shape, -1, dtype=np.int32),
            flow=rollout.flows[b].permute(0, 2, 3, 1).numpy().astype(np.float32),
            flow_valid=(depth[:-1, 0] > 0).numpy(),
            actions=windows.actions[b].numpy().astype(np.float32),
            intrinsics=intrinsics,
            T_world_camera=windows.T_world_camera[b].numpy().astype(np.float64),
            metadata={"predicted": True, "source_episode": windows.episode_ids[b], "start": windows.starts[b]})
        store.write_episode(split, f"{windows.episode_ids[b]}_{windows.starts[b]:04d}", episode, overwrite=True)


def _finite_or_none(value) -> float | None:
    """A float for metrics.json; None where it is undefined (NaN: e.g. no moving pixel or point)."""
    value = float(value)
    return value if math.isfinite(value) else None


def flow_valid(windows) -> torch.Tensor:
    """``(B, L, 1, H, W)`` bool: where each step's ground-truth flow is defined and frame t has depth."""
    return windows.flow_valid & (windows.depth[:, :-1] > 0)


def _moving_regions(windows) -> torch.Tensor:
    """``(B, L, 1, H, W)`` bool: for predicted frame ``k`` (1 .. L), the moving region of the ground-truth
    step ``k-1 -> k``."""
    rgb = windows.rgb
    regions = moving_region(rgb[:, :-1].flatten(0, 1), rgb[:, 1:].flatten(0, 1), windows.flow.flatten(0, 1),
                            flow_valid(windows).flatten(0, 1))
    return regions.view(windows.flow_valid.shape)


def _image_metrics(pred: torch.Tensor, gt: torch.Tensor, regions: torch.Tensor) -> dict[str, torch.Tensor]:
    """``{key of IMAGE_METRICS: (B, L)}`` for ``(B, L, 3, H, W)`` predicted and ground-truth frames and
    ``(B, L, 1, H, W)`` moving regions; PSNRs capped at ``PSNR_CAP_DB``, NaN where a region is empty."""
    B, L = gt.shape[:2]
    pred, gt, regions = pred.flatten(0, 1).clamp(0, 1), gt.flatten(0, 1), regions.flatten(0, 1)
    values = {"psnr": psnr(pred, gt).clamp(max=PSNR_CAP_DB), "ssim": ssim(pred, gt),
              "psnr_moving": masked_psnr(pred, gt, regions).clamp(max=PSNR_CAP_DB),
              "ssim_moving": masked_ssim(pred, gt, regions)}
    return {key: value.view(B, L) for key, value in values.items()}


def _copy_frame_metrics(windows, regions: torch.Tensor) -> dict[str, torch.Tensor]:
    """``_image_metrics`` of predicting "nothing moves": each window's context frame repeated."""
    gt = windows.rgb[:, 1:]
    return _image_metrics(windows.rgb[:, :1].expand_as(gt), gt, regions)


def _summarise_images(values: dict[str, torch.Tensor]) -> dict[str, Any]:
    """Means over every window and step, and per-step means (``<key>_per_step``), of ``{key: (N, L)}``;
    NaNs (empty moving regions) are left out of the means."""
    means = {key: _finite_or_none(v.nanmean()) for key, v in values.items()}
    per_step = {f"{key}_per_step": [_finite_or_none(x) for x in v.nanmean(0)] for key, v in values.items()}
    return {**means, **per_step}


def _flow_report(errors: FlowErrors, suffix: str = "") -> dict[str, float | None]:
    """metrics.json's flow keys (cm) from pooled errors, ``flow_epe{suffix}_cm`` etc.; None where undefined."""
    summary = errors.summary()

    def cm(metres: float) -> float | None:
        return _finite_or_none(100 * metres)

    return {f"flow_epe{suffix}_cm": cm(summary["epe_m"]),
            f"flow_epe_moving{suffix}_cm": cm(summary["epe_moving_m"]),
            f"flow_epe_static{suffix}_cm": cm(summary["epe_static_m"]),
            f"zero_flow_epe_moving{suffix}_cm": cm(summary["zero_flow_epe_moving_m"]),
            f"flow_moving_ratio{suffix}": _finite_or_none(summary["moving_ratio"]),
            f"flow_moving_fraction{suffix}": summary["points_moving"] / summary["points"] if summary["points"] else None}


def _concatenate(batches: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """``{key: (N, L)}`` from window batches of ``{key: (B, L)}``."""
    return {key: torch.cat([batch[key] for batch in batches]) for key in batches[0]}


def _per_step_table(name: str, metrics: dict[str, Any], copy_frame: dict[str, Any]) -> str:
    """Full-frame and moving-region PSNR of a model vs copying the context frame at steps t+1, t+5, t+L."""
    length = len(metrics["psnr_per_step"])
    steps = sorted({1, 5, length} & set(range(1, length + 1)))
    rows = [[f"t+{k}", *(_format(source[key][k - 1], "{:.2f}") for key in ("psnr_per_step", "psnr_moving_per_step")
                         for source in (metrics, copy_frame))] for k in steps]
    return markdown_table(["Step", f"{name} PSNR ↑", "Copy PSNR ↑", f"{name} PSNR moving ↑", "Copy PSNR moving ↑"], rows)


@torch.no_grad()
def score_next_frame(model, batch, seed: int = 0, num_inference_steps: int | None = None,
                     scheduler: str | None = None) -> dict[str, float | None]:
    """Teacher-forced one-step scores of ``model`` on a ``TransitionBatch``.

    Cheap enough to call during training (a learning curve) or per sampler
    setting: full-frame and moving-region PSNR / SSIM of the predicted frame
    t+1, the same for copying frame t, and (with a stage 1) the moving-point
    flow EPE and its ratio to zero flow. ``gtflow`` is fed the batch's flow.
    """
    device = model.device
    batch = batch.to(device)
    flow = batch.flow * batch.flow_valid if model.spec.gt_flow else None
    prediction = model.predict(batch.frame, batch.actions, seed=seed, flow=flow,
                               num_inference_steps=num_inference_steps, scheduler=scheduler,
                               past_actions=batch.past_actions, previous_flow=batch.previous_flow)
    valid = batch.flow_valid & (batch.frame.depth > 0)
    regions = moving_region(batch.frame.rgb, batch.next_frame.rgb, batch.flow, valid)[:, None]
    gt = batch.next_frame.rgb[:, None]
    scores = {key: _finite_or_none(v.nanmean()) for key, v in
              _image_metrics(prediction.next_rgb[:, None], gt, regions).items()}
    copy = _image_metrics(batch.frame.rgb[:, None], gt, regions)
    scores.update({f"copy_frame_{key}": _finite_or_none(v.nanmean()) for key, v in copy.items()})
    if model.backbone is not None:
        scores.update(_flow_report(FlowErrors().update(prediction.flow, batch.flow, valid)))
    return scores


@torch.no_grad()
def copy_frame_baseline(data: str | Path, window: int, split: str = "test") -> dict[str, Any]:
    """Full-frame and moving-region PSNR / SSIM (means and ``<key>_per_step``) of predicting "nothing moves"
    (the context frame repeated) on the windows ``evaluate`` rolls out: the level a world model must beat
    to have learned anything (as ``copy_frame`` of metrics.json). Also ``windows``, their number."""

    dataset = WindowDataset(open_source(data), split, length=window, stride=window)
    windows = dataset.collate([dataset[i] for i in range(len(dataset))])
    return {**_summarise_images(_copy_frame_metrics(windows, _moving_regions(windows))), "windows": len(dataset)}


def _is_earlier_rollout_store(store) -> bool:
    """Stores of versions before ``ROLLOUT_STORE_MARK``: eval's when every episode says ``"predicted": True``."""
    return all(store.metadata(split, eid).get("predicted") is True for split, eid in store.episodes())


def _prepare_report_folder(out: Path) -> None:
    """Check ``out`` can take the report, and create it: ``out`` must not be a file, nor hold report files
    (metrics.json, ...) that are not an earlier eval report's."""
    check_output_dir(out)
    if out.is_dir():
        earlier = (out / "metrics.json").is_file()
        if earlier:
            try:
                keys = set(read_json(out / "metrics.json", ""))  # a world model's report, or a stage 1's
                earlier = {"per_window", "copy_frame"} <= keys or {"variant", "flow_moving_ratio_per_step"} <= keys
            except ValueError:
                earlier = False
        foreign = [name for name in _REPORT_FILES if (out / name).exists()] if not earlier else []
        if foreign:
            raise OutputFolderError(f"--out {out} holds {foreign} that are not an earlier pcflow eval report's (no "
                                    "eval metrics.json); eval would overwrite them, so it refuses: pass a new or "
                                    "empty --out folder", out)
    out.mkdir(parents=True, exist_ok=True)


def _windows(config: EvalConfig, action_history: int, previous_flow: bool) -> tuple[WindowDataset, int]:
    """The evaluated windows of ``config`` (non-overlapping, ``window`` steps, loaded with what the model
    reads) and how many are scored; a clear ``ValueError`` when there are none."""
    dataset = WindowDataset(open_source(config.data), config.split, length=config.window, stride=config.window,
                            action_history=action_history, previous_flow=previous_flow)
    count = len(dataset) if not config.max_windows else min(config.max_windows, len(dataset))
    if count == 0 and not dataset.source.episode_ids(config.split):
        raise ValueError(f"{config.data} has no {config.split} episodes: collect more episodes, or give the split "
                         "a share (pcflow collect --split-fractions)")
    if count == 0:
        raise ValueError(f"no {config.split} episode of {config.data} has {config.window} steps: "
                         "collect longer episodes or lower --window")
    return dataset, count


def _update_groups(errors: dict[tuple[str, bool], FlowErrors], flows: torch.Tensor, targets: torch.Tensor,
                   valid: torch.Tensor, groups: torch.Tensor) -> None:
    """Add ``(B, L, 3, H, W)`` predicted and true flows on ``(B, L, 1, H, W)`` ``valid`` pixels to the
    ``BODY_GROUPS`` errors of every step (``(name, False)``) and of the first
    (``(name, True)``), the pixels told apart by ``(B, L, H, W)`` group codes."""
    for code, name in enumerate(BODY_GROUPS, start=1):
        mask = valid & (groups[:, :, None] == code).to(valid.device)
        errors[name, False].update(flows.flatten(0, 1), targets.flatten(0, 1), mask.flatten(0, 1))
        errors[name, True].update(flows[:, 0], targets[:, 0], mask[:, 0])


def _group_reports(errors: dict[tuple[str, bool], FlowErrors], every_step: str = "",
                   first_step: str | None = "_first_step") -> dict[str, float | None]:
    """metrics.json's per-body flow keys of ``_update_groups``' errors, every step's under
    ``flow_moving_ratio{every_step}_effector`` etc., the first step's under ``first_step``'s suffix (None:
    left out)."""
    report: dict[str, float | None] = {}
    for (name, first), group in errors.items():
        if not first or first_step is not None:
            report.update(_flow_report(group, f"{first_step if first else every_step}_{name}"))
    return report


def _body_table(metrics: dict[str, Any], columns: tuple[tuple[str, str], ...]) -> str:
    """Moving-point EPE (mm) and its ratio to zero flow, for all moving points and per body group (rows),
    at each ``(suffix, header)`` of ``columns`` (e.g. ``("_first_step", "first step")``)."""
    def cell(key: str, suffix: str) -> str:
        epe, ratio = metrics.get(f"flow_epe_moving{suffix}{key}_cm"), metrics.get(f"flow_moving_ratio{suffix}{key}")
        return "–" if epe is None or ratio is None else f"{10 * epe:.2f} mm ({ratio:.3f}x)"
    rows = [[label, *(cell(key, suffix) for suffix, _ in columns)]
            for key, label in (("", "all moving points"), *((f"_{g}", g) for g in BODY_GROUPS))]
    return markdown_table(["Points", *(f"EPE moving ({header}; / zero flow)" for _, header in columns)], rows)


@torch.no_grad()
def evaluate_stage1(config: EvalConfig, backbone, progress: bool = True) -> dict[str, Any]:
    """Stage 1 trained alone (a ``FlowBackbone``), on the windows ``evaluate`` rolls out.

    Scores its flow on moving points beside zero flow, for all of them and per body group
    (``pcflow.data.bodies``): on the true frame of every step (``_true_frames``: teacher forced, each
    test transition once), on each window's first step, and rolled out alone over the window from its
    first frame (``backbones.own_rollout``: its flow moves the depth and carries the colours, as a
    world model's rollout with ``carry_stage1_colors``; the keys without a suffix, and per step). A stage
    1 that reads the previous flow starts each window from the true one. Writes ``metrics.json`` and
    ``metrics.md``; ``progress``: show a progress bar.
    """
    dataset, count = _windows(config, backbone.config.action_history, backbone.config.use_previous_flow)
    out = Path(config.out)
    _prepare_report_folder(out)
    device = next(backbone.parameters()).device
    was_training = backbone.training
    backbone.eval()
    true_frames, rollout, first_step = FlowErrors(), FlowErrors(), FlowErrors()
    per_step = [FlowErrors() for _ in range(config.window)]
    groups_true, groups_rollout = ({(name, first): FlowErrors() for name in BODY_GROUPS for first in (False, True)}
                                   for _ in range(2))
    for begin in progress_bar(range(0, count, config.batch_size), desc=f"eval stage 1 ({backbone.config.name})",
                              unit="batch", disable=not progress):
        windows = dataset.collate([dataset[j] for j in range(begin, min(begin + config.batch_size, count))]).to(device)
        steps, predictions = own_rollout(backbone, windows, config.window - 1)
        predictions.append(backbone.predict_transitions(steps[-1]))  # the step the rollout ends on
        rolled = torch.stack([p.image for p in predictions], 1)
        forced = torch.stack([backbone.predict_transitions(windows.transition(t)).image
                              for t in range(config.window)], 1)
        valid = flow_valid(windows)
        rollout.update(rolled.flatten(0, 1), windows.flow.flatten(0, 1), valid.flatten(0, 1))
        true_frames.update(forced.flatten(0, 1), windows.flow.flatten(0, 1), valid.flatten(0, 1))
        first_step.update(forced[:, 0], windows.flow[:, 0], valid[:, 0])
        for t, errors in enumerate(per_step):
            errors.update(rolled[:, t], windows.flow[:, t], valid[:, t])
        groups = group_maps(dataset.source, config.split, windows.episode_ids, windows.starts, config.window)
        if groups is not None:
            _update_groups(groups_rollout, rolled, windows.flow, valid, groups)
            _update_groups(groups_true, forced, windows.flow, valid, groups)
    metrics: dict[str, Any] = {
        "name": config.name or f"{backbone.config.name} stage 1",
        "variant": "stage1",
        "backbone": backbone.config.name,
        **_flow_report(rollout),
        **_group_reports(groups_rollout, first_step=None),
        **_flow_report(true_frames, "_true_frames"),
        **_flow_report(first_step, "_first_step"),
        **_group_reports(groups_true, every_step="_true_frames"),
        "flow_moving_ratio_per_step": [_finite_or_none(e.summary()["moving_ratio"]) for e in per_step],
        "windows": count,
        "split": config.split,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(config).items()
                   if k != "metrics"},
    }
    backbone.train(was_training)
    atomic_write_bytes(out / "metrics.json", json.dumps(metrics, indent=2, default=str).encode())
    per_step_ratios = metrics["flow_moving_ratio_per_step"]
    shown = sorted({1, 5, config.window} & set(range(1, config.window + 1)))
    report = [f"# {metrics['name']}: scene flow on {config.split} windows of {config.window} steps ({count})\n",
              _body_table(metrics, (("_true_frames", "true frames"), ("", f"{config.window}-step rollout"))),
              "True frames: every step from its ground-truth frame. Rollout: stage 1 alone from each window's "
              "first frame, its flow moving the depth and carrying the colours.\n",
              markdown_table(["Step", "EPE / zero flow (moving), rollout"],
                             [[f"t+{k}", _format(per_step_ratios[k - 1], "{:.3f}")] for k in shown])]
    atomic_write_bytes(out / "metrics.md", "\n".join(report).encode())
    return metrics


def evaluate(config: EvalConfig, model=None) -> dict[str, Any]:
    """Run the protocol of the module docstring; returns the metrics (also in ``out/metrics.json``).

    ``model`` (a ``WorldModel``) is used instead of loading ``config.ckpt``. Holds the
    writer lock of ``config.out`` (``pcflow.locks``) while it writes.
    """
    check_output_dir(config.out)
    if model is None:
        _warn_if_trained_elsewhere(config)
    with writer_lock(config.out, "pcflow eval"):
        return _evaluate(config, model)


def _warn_if_trained_elsewhere(config: EvalConfig) -> None:
    """Warn (scoring on other data can be the point) when the data differ from what the model trained on."""
    source = open_source(config.data)
    ids = source.episode_ids(config.split)
    if not ids:
        return  # _windows names the empty split
    metadata = source.metadata(config.split, ids[0])
    size = metadata.get("image_size")
    differences = training_differences(trained_on(model_folder(config.ckpt)), metadata.get("task"),
                                       metadata.get("config"), None if size is None else (size, size))
    if differences:
        warnings.warn(f"--ckpt {config.ckpt} was trained on other episodes than --data {config.data} holds "
                      f"({'; '.join(differences)}): its scores here say how it transfers", stacklevel=3)


def _evaluate(config: EvalConfig, model=None) -> dict[str, Any]:
    device = torch.device(config.device if config.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))
    if model is None:
        model = load_model(config.ckpt, device)
    model = model.to(device).eval()
    if isinstance(model, FlowBackbone):
        return evaluate_stage1(config, model)
    copy_static = None if config.copy_static_mm is None else config.copy_static_mm / 1e3
    if copy_static is not None and not model.spec.uses_flow:
        raise ValueError(f"--copy-static-mm needs a model with flow; the {model.variant} model has none")
    if config.carry_stage1_colors and model.backbone is None:
        raise ValueError(f"--carry-stage1-colors needs a model with a stage 1; the {model.variant} model has none")
    dataset, count = _windows(config, model.config.action_history, model.reads_previous_flow and config.context_motion)
    out = Path(config.out)
    _prepare_report_folder(out)
    # an existing out/rollouts is deleted only when it is eval's rollout store (else refused, untouched)
    replace_job_store(out / "rollouts", ROLLOUT_STORE_MARK, "pcflow eval", "rollout store",
                      is_own=_is_earlier_rollout_store)
    features = FeatureMetrics(config.metrics, device) if config.metrics.any else None
    has_stage1 = model.backbone is not None
    per_window: dict[str, list] = {key: [] for key in ("episode", "start", *IMAGE_METRICS, "flow_epe",
                                                       "flow_epe_moving", "zero_flow_epe_moving")}
    model_batches, copy_batches, region_fractions, gif_windows = [], [], [], []
    # every evaluated step, and the first step of each window alone (its input frame is the true context
    # frame: the clean measure of stage 1)
    flow_errors, first_step_errors = FlowErrors(), FlowErrors()
    group_errors = {(name, first): FlowErrors() for name in BODY_GROUPS for first in (False, True)}
    for i, begin in enumerate(progress_bar(range(0, count, config.batch_size), desc=f"eval {model.variant}",
                                          unit="batch")):
        raise_if_interrupted()
        windows = dataset.collate([dataset[j] for j in range(begin, min(begin + config.batch_size, count))])
        rollout = rollout_windows(model, windows, config.seed + i, config.num_inference_steps, config.scheduler,
                                  config.reverse_flow, copy_static, config.carry_stage1_colors)
        rollout = type(rollout)(*(x.cpu() for x in rollout))
        gt = windows.rgb[:, 1:]
        B = gt.shape[0]
        regions = _moving_regions(windows)
        values = _image_metrics(rollout.rgb, gt, regions)
        model_batches.append(values)
        copy_batches.append(_copy_frame_metrics(windows, regions))
        region_fractions.append(regions.float().mean((2, 3, 4)))
        if has_stage1:
            valid = flow_valid(windows)
            flow_errors.update(rollout.flows.flatten(0, 1), windows.flow.flatten(0, 1), valid.flatten(0, 1))
            first_step_errors.update(rollout.flows[:, 0], windows.flow[:, 0], valid[:, 0])
            groups = group_maps(dataset.source, config.split, windows.episode_ids, windows.starts, config.window)
            if groups is not None:
                _update_groups(group_errors, rollout.flows, windows.flow, valid, groups)
            window_flow = [FlowErrors().update(rollout.flows[b], windows.flow[b], valid[b]).summary() for b in range(B)]
        else:
            window_flow = [FlowErrors().summary()] * B  # no predicted flow: every flow entry is None
        per_window["episode"] += windows.episode_ids
        per_window["start"] += windows.starts
        for key in IMAGE_METRICS:
            per_window[key] += [_finite_or_none(v) for v in values[key].nanmean(1)]
        for key, summary_key in (("flow_epe", "epe_m"), ("flow_epe_moving", "epe_moving_m"),
                                 ("zero_flow_epe_moving", "zero_flow_epe_moving_m")):
            per_window[key] += [_finite_or_none(w[summary_key]) for w in window_flow]
        if features is not None:
            features.update(rollout.rgb.clamp(0, 1), gt)
        for b in range(B):
            if len(gif_windows) < config.gifs:
                gif_windows.append((windows.rgb[b, 1:], rollout.rgb[b].clamp(0, 1), windows.flow[b] * windows.flow_valid[b],
                                    rollout.flows[b], windows.episode_ids[b], windows.starts[b]))
        _write_rollout_store(out / "rollouts", windows, rollout, config.split)

    images = _summarise_images(_concatenate(model_batches))
    copy_frame = {**_summarise_images(_concatenate(copy_batches)), "windows": count}
    flow_max = max([float(g[2].norm(dim=1).max()) for g in gif_windows] + [1e-6])
    files = {}
    for k, (gt, pred, gt_flow, pred_flow, episode, start) in enumerate(gif_windows):
        strip = _strip(gt, pred, gt_flow, pred_flow, flow_max, config.gif_scale)
        save_gif(out / f"rollout_{k:02d}.gif", strip)
        save_png(out / f"rollout_{k:02d}.png", torch.cat(list(strip[:: max(1, len(strip) // 5)]), dim=1))
        files[f"rollout_{k:02d}.gif"] = f"episode {episode} steps {start}..{start + config.window}: GT | prediction | " \
                                        "GT flow | predicted flow"
    save_flow_legend(out / "flow_legend.png", flow_max)
    metrics: dict[str, Any] = {
        "name": config.name or model.variant,
        "variant": model.variant,
        **{key: images[key] for key in IMAGE_METRICS},
        "moving_region_fraction": float(torch.cat(region_fractions).mean()),
        **_flow_report(flow_errors),
        **_flow_report(first_step_errors, "_first_step"),
        **_group_reports(group_errors),
        **(features.compute() if features is not None else {}),
        **{key: value for key, value in images.items() if key.endswith("_per_step")},
        "copy_frame": copy_frame,
        "windows": count,
        "split": config.split,
        "episodes": sorted(set(per_window["episode"])),
        "context_frames": 1,
        "per_window": per_window,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(config).items()
                   if k != "metrics"},
        "files": {**files, "metrics.md": "the paper's table with the copy-the-frame reference; PSNR per step",
                  "flow_legend.png": f"flow colours (max {flow_max:.4f} m)",
                  "rollouts/": "episode store of the predictions: pcflow view " + str(out / "rollouts")},
    }
    atomic_write_bytes(out / "metrics.json", json.dumps(metrics, indent=2, default=str).encode())
    report = [metrics_table([(metrics["name"], metrics), (COPY_FRAME_NAME, copy_frame)]),
              "PSNR per predicted step, full frame and on the moving region (the pixels that change or move in the "
              "ground-truth step; docs/training.md, 'Metrics on what moves'):\n",
              _per_step_table(metrics["name"], metrics, copy_frame)]
    if has_stage1:
        report += ["\nStage 1's flow on moving points, all of them and per body (effector: what the action moves; "
                   "objects: every other body), on each window's first step (the true context frame) and over "
                   "the rollout (stage 1 on the world model's own frames):\n",
                   _body_table(metrics, (("_first_step", "first step"), ("", f"{config.window}-step rollout")))]
    atomic_write_bytes(out / "metrics.md", "\n".join(report).encode())
    return metrics
