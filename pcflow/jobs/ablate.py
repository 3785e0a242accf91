"""The paper's comparison: ``pcflow ablate`` trains every variant on the same data, budget and seeds, then evaluates.

Writes to ``out``:

* ``runs/<variant>_s<seed>/``: each training run and its ``eval/`` report
  (``eval_reversed/`` for the reversed-flow experiment on FlowDreamer);
* ``results.md`` / ``results.json``: the paper's table (mean ± standard
  deviation over seeds, with the moving-region PSNR and the moving-point EPE
  beside its zero-flow ratio), the correlation of the flow end-point error
  with PSNR / SSIM over all evaluated windows of the variants with a flow
  stage (and of the moving-point EPE with the moving-region PSNR), and the
  reversed-flow experiment;
* ``flow_vs_image.png``: the scatter plot of that correlation;
* ``learning_curves.png``: teacher-forced next-frame PSNR on the moving region
  (and the moving-point flow error) on held-out ``val`` transitions against the
  training step, per variant (mean and range over seeds), beside copying the frame.

Finished runs are skipped, so an interrupted ablation resumes by re-running
the same command (an interrupted training run resumes from its checkpoint).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pcflow._checks import check_positive
from pcflow.data.datasets import TransitionDataset, open_source
from pcflow.data.store import EpisodeStore, is_store
from pcflow.io import atomic_write_bytes, check_output_dir, read_json
from pcflow.jobs.collect import CollectConfig, CollectTask, collect
from pcflow.jobs.evaluate import (
    COPY_FRAME_NAME,
    EvalConfig,
    copy_frame_baseline,
    evaluate,
    metrics_table,
    score_next_frame,
)
from pcflow.locks import writer_lock
from pcflow.metrics import MOVING_THRESHOLD_M, FeatureMetricPaths, pearson_r
from pcflow.models.variants import VARIANTS, VariantName, get_variant
from pcflow.training.trainer import MODEL_DIR, REUSE_MAY_CHANGE, RUN_CONFIG, TrainConfig, changed_options, model_changes, train

__all__ = ["AblationConfig", "ablate"]



@dataclass
class AblationConfig:
    """Options of ``ablate`` (``pcflow ablate --help``); the defaults fit a 2-core CPU.

    Attributes:
        data: the episode store; collected first if it does not exist (default:
            ``data/ablation_{task}{image_size}``).
        out: the ablation folder.
        task: simulator task to collect when ``data`` is missing.
        episodes: episodes to collect (split 70/10/20 train/val/test).
        episode_steps: transitions per collected episode.
        image_size: square side of the collected images.
        collect_workers: collection processes.
        variants: which variants to run.
        seeds: one run per variant and seed (model init, data order, noise, sampling).
        steps: diffusion-stage optimiser steps per run (SepTrain first trains its flow stage ``stage1_steps``).
        stage1_steps: SepTrain's flow-only steps (0: ``steps``).
        batch_size: samples per step.
        lr: AdamW learning rate (above the paper's 1e-4 because a CPU budget is a few thousand steps).
        warmup_steps: linear learning-rate warm-up.
        action_history: the earlier actions both stages also see (``pcflow train --action-history``).
        stage1_rgb, stage1_xyz: what stage 1 reads besides depth (``pcflow train --no-stage1-rgb``,
            ``--stage1-xyz``).
        stage1_rgb_noise: stage 1's colour-noise augmentation (``pcflow train --stage1-rgb-noise``).
        stage1_previous_flow: stage 1 also reads the previous step's flow (``pcflow train
            --stage1-previous-flow``; variants with a stage 1 only, the others train as usual).
        mirror: train every variant on items mirrored at random in the task's symmetry plane
            (``pcflow train --mirror``; push only).
        stage1_unroll: train a jointly trained stage 1 on its own rollouts of up to this many steps too
            (``pcflow train --stage1-unroll``; 1: teacher forcing, the paper). Variants without one train as usual.
        carry_stage1_colors: evaluate with stage 1 reading the colours carried along its own flow
            (``pcflow eval --carry-stage1-colors``; variants with a stage 1; always on for a stage 1
            trained with ``stage1_unroll`` > 1).
        time_budget_s: also cap each run's training at this many seconds (0: steps only), to
            compare variants at equal wall-clock as well as at equal steps.
        context_noise_max, context_noise_sample: stage 2's context-frame noise augmentation
            (see ``pcflow train``).
        warped_context: stage 2 of the variants with flow also reads frame t warped by that flow
            (``pcflow train --warped-context``); Vanilla trains as usual.
        size: model size preset.
        window: rollout window of the evaluation.
        num_inference_steps: sampler steps in the evaluation.
        scheduler: sampler of the evaluation.
        eval_batch_size: windows rolled out together.
        reversed_flow: also evaluate FlowDreamer with the negated flow fed to stage 2.
        copy_static_mm: also evaluate every variant with flow copying frame t outside the pixels its
            points moving more than this many millimetres touch (``pcflow eval --copy-static-mm``; the
            rows "..., static copied"). A finished run gains that evaluation when the ablation is run again.
        threads: torch CPU threads (1 avoids oversubscribing a shared CPU; 0: torch's default).
        curve_points: learning-curve points per run (teacher-forced scores on ``val``).
        curve_transitions: ``val`` transitions each learning-curve point scores.
        aggregate_only: do not train or evaluate; tabulate the runs that are finished.
        metrics: local weights of the learned metrics (LPIPS etc.), if any.
    """

    data: Path | None = None
    out: Path = Path("outputs/ablation")
    task: CollectTask = "push"
    episodes: int = 100
    episode_steps: int = 30
    image_size: int = 64
    collect_workers: int = 2
    variants: tuple[VariantName, ...] = tuple(VARIANTS)
    seeds: tuple[int, ...] = (0, 1, 2)
    steps: int = 1200
    stage1_steps: int = 0
    batch_size: int = 8
    lr: float = 1e-3
    warmup_steps: int = 100
    action_history: int = 0
    stage1_rgb: bool = True
    stage1_xyz: bool = False
    stage1_rgb_noise: float = 0.0
    stage1_previous_flow: bool = False
    stage1_unroll: int = 1
    mirror: bool = False
    carry_stage1_colors: bool = False
    time_budget_s: float = 0.0
    context_noise_max: float = 0.0
    context_noise_sample: float = 0.0
    warped_context: bool = False
    size: Literal["tiny", "small"] = "small"
    window: int = 15
    num_inference_steps: int = 2
    scheduler: Literal["pndm", "ddim"] = "ddim"
    eval_batch_size: int = 8
    reversed_flow: bool = True
    copy_static_mm: float | None = None
    threads: int = 1
    curve_points: int = 10
    curve_transitions: int = 32
    aggregate_only: bool = False
    metrics: FeatureMetricPaths = field(default_factory=FeatureMetricPaths)

    def __post_init__(self) -> None:
        self.data = Path(self.data if self.data is not None else f"data/ablation_{self.task}{self.image_size}")
        self.out = Path(self.out)
        for variant in self.variants:
            get_variant(variant)
        if not self.seeds:
            raise ValueError("at least one seed is needed")
        if self.copy_static_mm is not None:  # checked before hours of training, not at the first evaluation
            self.copy_static_mm = check_positive("copy_static_mm", self.copy_static_mm)
        if self.curve_points < 0 or self.curve_transitions < 1:
            raise ValueError(f"curve_points must be >= 0 and curve_transitions >= 1, got {self.curve_points} "
                             f"and {self.curve_transitions}")


def _ensure_data(config: AblationConfig) -> None:

    if is_store(config.data):
        return

    collect(CollectConfig(out=config.data, task=config.task, episodes=config.episodes, steps=config.episode_steps,
                          seed=0, workers=config.collect_workers, image_size=config.image_size,
                          split_fractions=(0.7, 0.1, 0.2)))


def _data_title(data: Path) -> str:
    """What the runs were trained on, from the store's own record (the task options only say what would have been
    collected had the store been missing)."""
    collection = EpisodeStore(data).attrs.get("collection")
    if not collection:
        return f"episodes in {data}"
    size = collection.get("image_size")
    return f"{collection.get('task')}, {size}x{size}" if size else str(collection.get("task"))


def _run(config: AblationConfig, variant: str, seed: int) -> dict[str, Any] | None:
    """Train and evaluate one (variant, seed); a finished run is read back instead (None: not finished and
    ``aggregate_only``)."""
    run = config.out / "runs" / f"{variant}_s{seed}"
    done = run / "ablation_run.json"

    # a stage 1 trained on its own rollouts is evaluated on the rollout it was trained for
    carry = VARIANTS[variant].has_backbone and (config.carry_stage1_colors
                                                or (config.stage1_unroll > 1 and VARIANTS[variant].joint))

    def eval_config(name: str, reverse: bool = False, copy_static_mm: float | None = None) -> EvalConfig:
        return EvalConfig(ckpt=run, data=config.data, out=run / name, split="test", window=config.window,
                          batch_size=config.eval_batch_size, seed=seed, num_inference_steps=config.num_inference_steps,
                          scheduler=config.scheduler, reverse_flow=reverse, copy_static_mm=copy_static_mm,
                          carry_stage1_colors=carry, gifs=1, name=VARIANTS[variant].label, metrics=config.metrics)

    def evaluated(record: dict[str, Any]) -> dict[str, Any]:
        """``record`` with the evaluations this configuration asks for (a finished run gains them)."""
        changed = False
        if record.get("carried_colors", False) != carry and not config.aggregate_only:
            record["metrics"] = evaluate(eval_config("eval"))
            if "reversed" in record:
                record["reversed"] = evaluate(eval_config("eval_reversed", True))
            for stale in ("static_copied", "static_copied_mm"):  # evaluated with the other colours
                record.pop(stale, None)
            record["carried_colors"], changed = carry, True
        wanted = config.copy_static_mm is not None and VARIANTS[variant].uses_flow and not config.aggregate_only
        if wanted and record.get("static_copied_mm") != config.copy_static_mm:
            record["static_copied"] = evaluate(eval_config("eval_static_copied", copy_static_mm=config.copy_static_mm))
            record["static_copied_mm"], changed = config.copy_static_mm, True
        if changed:
            atomic_write_bytes(done, json.dumps(record, default=str).encode())
        return record

    train_config = TrainConfig(data=config.data, out=run, preset=variant, size=config.size, steps=config.steps,
                               batch_size=config.batch_size, lr=config.lr, stage1_steps=config.stage1_steps, seed=seed,
                               warmup_steps=config.warmup_steps, time_budget_s=config.time_budget_s,
                               action_history=config.action_history, stage1_rgb=config.stage1_rgb,
                               stage1_xyz=config.stage1_xyz, stage1_rgb_noise=config.stage1_rgb_noise,
                               stage1_previous_flow=config.stage1_previous_flow and VARIANTS[variant].has_backbone,
                               stage1_unroll=config.stage1_unroll if VARIANTS[variant].joint else 1,
                               mirror=config.mirror,
                               context_noise_max=config.context_noise_max,
                               context_noise_sample=config.context_noise_sample,
                               warped_context=config.warped_context and VARIANTS[variant].uses_flow,
                               checkpoint_every=max(1, config.steps // 4), log_every=max(1, config.steps // 20),
                               tensorboard=False).for_data(open_source(config.data))  # as train() records it
    if done.is_file():
        # a finished run is only reused for the options it was trained with, so a table never mislabels a run
        trained_with = read_json(run / RUN_CONFIG, "re-run that variant and seed in a new --out")
        details = (changed_options(trained_with, train_config, REUSE_MAY_CHANGE)
                   or model_changes(run / MODEL_DIR, train_config))
        if details:
            raise ValueError(f"{run} was trained with other options, or another version of pcflow built another "
                             f"model from them ({details}): pass the options it was trained with, or a new --out")
        return evaluated(json.loads(done.read_text()))
    if config.aggregate_only:
        return None
    curve, on_step = _learning_curve(config, seed)
    start = time.perf_counter()
    result = train(train_config, step_callback=on_step)
    train_s = time.perf_counter() - start
    metrics = evaluate(eval_config("eval"))
    record = {"variant": variant, "seed": seed, "train_seconds": train_s, "steps": result.step,
              "samples_per_second": result.samples_per_second, "metrics": metrics, "curve": curve,
              "carried_colors": carry}
    if config.reversed_flow and variant == "flowdreamer":
        record["reversed"] = evaluate(eval_config("eval_reversed", True))
    atomic_write_bytes(done, json.dumps(record, default=str).encode())
    return evaluated(record)


def _learning_curve(config: AblationConfig, seed: int):
    """``(rows, step_callback)``: the callback appends ``score_next_frame`` rows on fixed ``val``
    transitions ``curve_points`` times in a run (a resumed run has the rows of its last invocation)."""

    rows: list[dict[str, Any]] = []
    if not config.curve_points:
        return rows, None
    held_out = TransitionDataset(config.data, "val", action_history=config.action_history,
                                 previous_flow=config.stage1_previous_flow)
    if len(held_out) == 0:
        raise ValueError(f"{config.data} has no val transitions for the learning curves (set curve_points=0)")
    # spread over every val episode, not the first one or two
    picks = np.unique(np.linspace(0, len(held_out) - 1, min(config.curve_transitions, len(held_out))).round())
    batch = held_out.collate([held_out[int(i)] for i in picks])
    every = max(1, config.steps // config.curve_points)

    def on_step(step: int, model, _batch, losses: dict[str, float]) -> None:
        if step % every == 0 or step == config.steps:
            rows.append({"step": step, "loss": losses["loss"],
                         **score_next_frame(model, batch, seed=seed, num_inference_steps=config.num_inference_steps,
                                            scheduler=config.scheduler)})

    return rows, on_step


def _plot_curves(path: Path, records: dict[str, list[dict]]) -> None:
    """Moving-region PSNR and moving-point EPE ratio vs step: mean over seeds, shaded min..max."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=120)
    copy_level = []
    for variant in (v for v in VARIANTS if v in records):
        curves = [r.get("curve") or [] for r in records[variant]]
        steps = sorted(set.intersection(*[{row["step"] for row in c} for c in curves])) if all(curves) else []
        if not steps:
            continue
        for axis, key in zip(axes, ("psnr_moving", "flow_moving_ratio")):
            table = np.array([[next(row.get(key) for row in c if row["step"] == s) or np.nan for s in steps]
                              for c in curves], dtype=float)
            if np.isnan(table).all():
                continue
            axis.plot(steps, np.nanmean(table, 0), label=f"{VARIANTS[variant].label} (n={len(curves)})")
            axis.fill_between(steps, np.nanmin(table, 0), np.nanmax(table, 0), alpha=0.2)
        copy_level += [row["copy_frame_psnr_moving"] for c in curves for row in c if row.get("copy_frame_psnr_moving")]
    if copy_level:
        axes[0].axhline(float(np.mean(copy_level)), color="k", linestyle="--", label="copy frame t")
    axes[1].axhline(1.0, color="k", linestyle="--", label="zero flow")
    for axis, label in zip(axes, ("t+1 PSNR on the moving region (dB), val", "moving-point EPE / zero flow, val")):
        axis.set_xlabel("training step")
        axis.set_ylabel(label)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=7)
    figure.tight_layout()
    import io

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    plt.close(figure)
    atomic_write_bytes(path, buffer.getvalue())


def _mean_std(values: list[float | None]) -> tuple[float | None, float | None]:
    clean = [v for v in values if v is not None and not math.isnan(v)]
    if not clean:
        return None, None
    return float(np.mean(clean)), float(np.std(clean, ddof=1)) if len(clean) > 1 else float("nan")


def _scatter(path: Path, points: dict[str, tuple[list[float], list[float], list[float]]], r: dict[str, float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(9, 3.6), dpi=120)
    for variant, (epe, p, s) in points.items():
        axes[0].scatter(epe, p, s=12, alpha=0.7, label=VARIANTS[variant].label)
        axes[1].scatter(epe, s, s=12, alpha=0.7, label=VARIANTS[variant].label)
    for axis, metric in zip(axes, ("psnr", "ssim")):
        axis.set_xlabel("flow end-point error (cm), per rollout window")
        axis.set_ylabel(metric.upper())
        axis.set_title(f"r = {r[metric]:.2f}")
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    figure.tight_layout()
    import io

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    plt.close(figure)
    atomic_write_bytes(path, buffer.getvalue())


def ablate(config: AblationConfig) -> dict[str, Any]:
    """Run the ablation of the module docstring; returns ``results.json``'s content. Holds the writer lock
    of ``config.out`` (``pcflow.locks``) throughout."""
    check_output_dir(config.out)
    with writer_lock(config.out, "pcflow ablate"):
        return _ablate(config)


def _ablate(config: AblationConfig) -> dict[str, Any]:
    import torch

    start = time.perf_counter()
    if config.threads:
        torch.set_num_threads(config.threads)
    _ensure_data(config)
    records: dict[str, list[dict]] = {v: [] for v in config.variants}
    # seed-major order: an interrupted ablation has every variant at the seeds it finished
    for seed in config.seeds:
        for variant in config.variants:
            record = _run(config, variant, seed)
            if record is not None:
                records[variant].append(record)
    records = {v: r for v, r in records.items() if r}
    if not records:
        raise ValueError(f"no finished run in {config.out / 'runs'}")

    table_rows, spreads, summary = [], {}, {}

    def add_row(label: str, runs: list[dict[str, Any]]) -> dict[str, Any]:
        keys = ("psnr", "psnr_moving", "ssim", "ssim_moving", "flow_epe_cm", "flow_epe_moving_cm",
                "zero_flow_epe_moving_cm", "flow_moving_ratio", "flow_moving_ratio_effector",
                "flow_moving_ratio_objects", "lpips", "fid", "fvd", "dinov2", "clip")
        stats = {k: _mean_std([m.get(k) for m in runs]) for k in keys}
        name = f"{label} (n={len(runs)})"
        table_rows.append((name, {k: v[0] for k, v in stats.items()}))
        spreads[name] = {k: v[1] for k, v in stats.items() if v[1] is not None}
        return {k: {"mean": v[0], "std": v[1]} for k, v in stats.items() if v[0] is not None}

    for variant in (v for v in VARIANTS if v in records):
        summary[variant] = {"seeds": [r["seed"] for r in records[variant]],
                            **add_row(VARIANTS[variant].label, [r["metrics"] for r in records[variant]]),
                            "samples_per_second": _mean_std([r["samples_per_second"] for r in records[variant]])[0],
                            "train_seconds": _mean_std([r["train_seconds"] for r in records[variant]])[0]}
    for variant in (v for v in VARIANTS if v in records):
        copied = [r for r in records[variant] if r.get("static_copied_mm") == config.copy_static_mm]
        if config.copy_static_mm is not None and copied:
            summary[f"{variant}_static_copied"] = {
                "seeds": [r["seed"] for r in copied], "copy_static_mm": config.copy_static_mm,
                **add_row(f"{VARIANTS[variant].label}, static copied", [r["static_copied"] for r in copied])}

    copy = copy_frame_baseline(config.data, config.window)
    table_rows.append((COPY_FRAME_NAME, {k: copy[k] for k in ("psnr", "psnr_moving", "ssim")}))
    summary["copy_context_frame"] = copy

    # correlation over every evaluated window of the variants that predict flow; on moving points the
    # per-window moving-point EPE against the moving-region PSNR (windows where either is undefined left out)
    points: dict[str, tuple[list[float], list[float], list[float]]] = {}
    moving_epe, moving_psnr = [], []
    for variant in (v for v in VARIANTS if v in records and VARIANTS[v].predicts_flow):
        epe, p, s = [], [], []
        for record in records[variant]:
            window = record["metrics"]["per_window"]
            for e, pv, sv in zip(window["flow_epe"], window["psnr"], window["ssim"]):
                if e is not None:
                    epe.append(100 * e)
                    p.append(pv)
                    s.append(sv)
            # runs evaluated before the moving-point metrics existed have no such entries
            for e, pv in zip(window.get("flow_epe_moving", []), window.get("psnr_moving", [])):
                if e is not None and pv is not None:
                    moving_epe.append(100 * e)
                    moving_psnr.append(pv)
        points[variant] = (epe, p, s)
    all_epe = [e for v in points.values() for e in v[0]]
    correlation = {"psnr": pearson_r(np.array(all_epe), np.array([x for v in points.values() for x in v[1]])),
                   "ssim": pearson_r(np.array(all_epe), np.array([x for v in points.values() for x in v[2]])),
                   "windows": len(all_epe),
                   "psnr_moving": pearson_r(np.array(moving_epe), np.array(moving_psnr)),
                   "windows_moving": len(moving_epe)}
    if points:
        _scatter(config.out / "flow_vs_image.png", points, correlation)
    _plot_curves(config.out / "learning_curves.png", records)

    reversed_rows = []
    if "flowdreamer" in records and all("reversed" in r for r in records["flowdreamer"]):
        forward = [r["metrics"] for r in records["flowdreamer"]]
        backward = [r["reversed"] for r in records["flowdreamer"]]
        for label, runs in (("FlowDreamer, predicted flow", forward), ("FlowDreamer, reversed flow", backward)):
            reversed_rows.append((label, {k: _mean_std([m.get(k) for m in runs])[0]
                                          for k in ("psnr", "psnr_moving", "ssim")}))
    wall = time.perf_counter() - start

    carried = any(r.get("carried_colors") for runs in records.values() for r in runs)
    lines = [f"# Ablation: {_data_title(config.data)}, {config.steps} steps x batch "
             f"{config.batch_size}, lr {config.lr:g}, model size {config.size}, seeds {list(config.seeds)}"
             f"{f', action history {config.action_history}' if config.action_history else ''}"
             f"{'' if config.stage1_rgb else ', stage 1 without colours'}"
             f"{', stage 1 with the xyz map' if config.stage1_xyz else ''}"
             f"{f', stage 1 colour noise {config.stage1_rgb_noise:g}' if config.stage1_rgb_noise else ''}"
             f"{', stage 1 reading the previous flow' if config.stage1_previous_flow else ''}"
             f"{f', stage 1 also trained on its {config.stage1_unroll}-step rollouts' if config.stage1_unroll > 1 else ''}"
             f"{', stage 1 reading carried colours in the rollouts' if carried else ''}"
             f"{', stage 2 reading the flow-warped frame' if config.warped_context else ''}"
             f"{', trained on mirrored items too' if config.mirror else ''}"
             f"{f', context noise {config.context_noise_max:g}' if config.context_noise_max else ''}"
             f"{f' (sampled at {config.context_noise_sample:g})' if config.context_noise_max else ''}\n",
             f"Test split, {next(iter(records.values()))[0]['metrics']['windows']} rollout windows of {config.window} "
             f"steps from one context frame, {config.scheduler.upper()} {config.num_inference_steps} steps. "
             "Mean ± sample standard deviation over seeds. PSNR moving: on the pixels that change or move in each "
             "ground-truth step; EPE moving: on the points whose ground-truth flow exceeds "
             f"{MOVING_THRESHOLD_M * 1e3:g} mm; EPE / zero flow: that EPE over predicting no motion on the same "
             "points (1 = no better).\n",
             metrics_table(table_rows, spreads),
             f"\nFlow error vs image quality over {correlation['windows']} windows (FlowDreamer, SepTrain, MinkNet): "
             f"r(EPE, PSNR) = {correlation['psnr']:.2f}, r(EPE, SSIM) = {correlation['ssim']:.2f} "
             f"(paper: -0.67, -0.82); on what moves, over {correlation['windows_moving']} windows: "
             f"r(moving-point EPE, moving-region PSNR) = {correlation['psnr_moving']:.2f}. Scatter: flow_vs_image.png; "
             "learning curves: learning_curves.png\n"]
    if reversed_rows:
        lines += ["\nReversed-flow experiment (stage 2 fed -flow):\n", metrics_table(reversed_rows)]
    lines.append(f"\nWall time of this invocation: {wall / 60:.1f} min.\n")
    text = "\n".join(lines)
    results = {"config": {k: str(v) if isinstance(v, Path) else v for k, v in vars(config).items() if k != "metrics"},
               "summary": summary, "correlation": correlation,
               "reversed": {label: row for label, row in reversed_rows}, "wall_seconds": wall}
    atomic_write_bytes(config.out / "results.json", json.dumps(results, indent=2, default=str).encode())
    atomic_write_bytes(config.out / "results.md", text.encode())
    print(text)
    return results
