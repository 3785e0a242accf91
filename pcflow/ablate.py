"""The paper's comparison: ``pcflow ablate`` trains every variant on the same data, budget and seeds, then evaluates.

Writes to ``out``:

* ``runs/<variant>_s<seed>/``: each training run and its ``eval/`` report
  (``eval_reversed/`` for the reversed-flow experiment on FlowDreamer);
* ``results.md`` / ``results.json``: the paper's table (mean ± standard
  deviation over seeds), the correlation of the flow end-point error with
  PSNR / SSIM (LPIPS when given) over all evaluated windows of the variants
  with a flow stage, and the reversed-flow experiment;
* ``flow_vs_image.png``: the scatter plot of that correlation.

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

from pcflow.evaluate import EvalConfig, copy_frame_baseline, evaluate, markdown_table
from pcflow.io import atomic_write_bytes
from pcflow.metrics import FeatureMetricPaths, pearson_r
from pcflow.train import TrainConfig, train

__all__ = ["AblationConfig", "ablate"]

#: table order (the paper's: the baselines first, the method, then the oracle)
ORDER = ("vanilla", "minknet", "septrain", "flowdreamer", "gtflow")
NAMES = {"vanilla": "Vanilla", "minknet": "MinkNet", "septrain": "SepTrain", "flowdreamer": "FlowDreamer",
         "gtflow": "GT flow (upper bound)"}


@dataclass
class AblationConfig:
    """Options of :func:`ablate` (``pcflow ablate --help``); the defaults fit a 2-core CPU.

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
        lr: AdamW learning rate (above the paper's 1e-4 because a CPU budget is a few hundred steps).
        size: model size preset.
        window: rollout window of the evaluation.
        num_inference_steps: sampler steps in the evaluation.
        scheduler: sampler of the evaluation.
        eval_batch_size: windows rolled out together.
        reversed_flow: also evaluate FlowDreamer with the negated flow fed to stage 2.
        threads: torch CPU threads (1 avoids oversubscribing a shared CPU; 0: torch's default).
        aggregate_only: do not train or evaluate; tabulate the runs that are finished.
        metrics: local weights of the learned metrics (LPIPS etc.), if any.
    """

    data: Path | None = None
    out: Path = Path("outputs/ablation")
    task: str = "push"
    episodes: int = 12
    episode_steps: int = 30
    image_size: int = 64
    collect_workers: int = 2
    variants: tuple[str, ...] = ("flowdreamer", "vanilla", "septrain", "gtflow", "minknet")
    seeds: tuple[int, ...] = (0, 1, 2)
    steps: int = 800
    stage1_steps: int = 0
    batch_size: int = 4
    lr: float = 1e-3
    size: Literal["tiny", "small"] = "small"
    window: int = 15
    num_inference_steps: int = 10
    scheduler: Literal["pndm", "ddim"] = "ddim"
    eval_batch_size: int = 8
    reversed_flow: bool = True
    threads: int = 1
    aggregate_only: bool = False
    metrics: FeatureMetricPaths = field(default_factory=FeatureMetricPaths)

    def __post_init__(self) -> None:
        self.data = Path(self.data if self.data is not None else f"data/ablation_{self.task}{self.image_size}")
        self.out = Path(self.out)
        unknown = set(self.variants) - set(ORDER)
        if unknown:
            raise ValueError(f"unknown variant(s) {sorted(unknown)}; variants: {list(ORDER)}")
        if not self.seeds:
            raise ValueError("at least one seed is needed")


def _ensure_data(config: AblationConfig) -> None:
    from pcflow.data.store import is_store

    if is_store(config.data):
        return
    from pcflow.data.collect import collect

    collect(config.data, config.task, config.episodes, num_steps=config.episode_steps, seed=0,
            workers=config.collect_workers, image_size=config.image_size, split_fractions=(0.7, 0.1, 0.2))


def _run(config: AblationConfig, variant: str, seed: int) -> dict[str, Any] | None:
    """Train and evaluate one (variant, seed); a finished run is read back instead (None: not finished and
    ``aggregate_only``)."""
    run = config.out / "runs" / f"{variant}_s{seed}"
    done = run / "ablation_run.json"
    if done.is_file():
        return json.loads(done.read_text())
    if config.aggregate_only:
        return None
    start = time.perf_counter()
    result = train(TrainConfig(data=config.data, out=run, preset=variant, size=config.size, steps=config.steps,
                               batch_size=config.batch_size, lr=config.lr, stage1_steps=config.stage1_steps, seed=seed,
                               checkpoint_every=max(1, config.steps // 4), log_every=max(1, config.steps // 20),
                               tensorboard=False))
    train_s = time.perf_counter() - start

    def eval_config(name: str, reverse: bool) -> EvalConfig:
        return EvalConfig(ckpt=run, data=config.data, out=run / name, split="test", window=config.window,
                          batch_size=config.eval_batch_size, seed=seed, num_inference_steps=config.num_inference_steps,
                          scheduler=config.scheduler, reverse_flow=reverse, gifs=1, name=NAMES[variant],
                          metrics=config.metrics)

    metrics = evaluate(eval_config("eval", False))
    record = {"variant": variant, "seed": seed, "train_seconds": train_s,
              "samples_per_second": result.samples_per_second, "metrics": metrics}
    if config.reversed_flow and variant == "flowdreamer":
        record["reversed"] = evaluate(eval_config("eval_reversed", True))
    atomic_write_bytes(done, json.dumps(record, default=str).encode())
    return record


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
        axes[0].scatter(epe, p, s=12, alpha=0.7, label=NAMES[variant])
        axes[1].scatter(epe, s, s=12, alpha=0.7, label=NAMES[variant])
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
    """Run the ablation of the module docstring; returns ``results.json``'s content."""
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
    for variant in (v for v in ORDER if v in records):
        runs = [r["metrics"] for r in records[variant]]
        keys = ("psnr", "ssim", "flow_epe_cm", "lpips", "fid", "fvd", "dinov2", "clip")
        stats = {k: _mean_std([m.get(k) for m in runs]) for k in keys}
        name = f"{NAMES[variant]} (n={len(runs)})"
        table_rows.append((name, {k: v[0] for k, v in stats.items()}))
        spreads[name] = {k: v[1] for k, v in stats.items() if v[1] is not None}
        summary[variant] = {"seeds": [r["seed"] for r in records[variant]],
                            **{k: {"mean": v[0], "std": v[1]} for k, v in stats.items() if v[0] is not None},
                            "samples_per_second": _mean_std([r["samples_per_second"] for r in records[variant]])[0],
                            "train_seconds": _mean_std([r["train_seconds"] for r in records[variant]])[0]}

    copy = copy_frame_baseline(config.data, config.window)
    table_rows.append(("Copy the context frame (reference)", {"psnr": copy["psnr"], "ssim": copy["ssim"]}))
    summary["copy_context_frame"] = copy

    # correlation over every evaluated window of the variants that predict flow
    points: dict[str, tuple[list[float], list[float], list[float]]] = {}
    for variant in (v for v in ("flowdreamer", "septrain", "minknet") if v in records):
        epe, p, s = [], [], []
        for record in records[variant]:
            window = record["metrics"]["per_window"]
            for e, pv, sv in zip(window["flow_epe"], window["psnr"], window["ssim"]):
                if e is not None:
                    epe.append(100 * e)
                    p.append(pv)
                    s.append(sv)
        points[variant] = (epe, p, s)
    all_epe = [e for v in points.values() for e in v[0]]
    correlation = {"psnr": pearson_r(np.array(all_epe), np.array([x for v in points.values() for x in v[1]])),
                   "ssim": pearson_r(np.array(all_epe), np.array([x for v in points.values() for x in v[2]])),
                   "windows": len(all_epe)}
    if points:
        _scatter(config.out / "flow_vs_image.png", points, correlation)

    reversed_rows = []
    if "flowdreamer" in records and all("reversed" in r for r in records["flowdreamer"]):
        forward = [r["metrics"] for r in records["flowdreamer"]]
        backward = [r["reversed"] for r in records["flowdreamer"]]
        for label, runs in (("FlowDreamer, predicted flow", forward), ("FlowDreamer, reversed flow", backward)):
            reversed_rows.append((label, {k: _mean_std([m[k] for m in runs])[0] for k in ("psnr", "ssim")}))
    wall = time.perf_counter() - start

    lines = [f"# Ablation: {config.task}, {config.image_size}x{config.image_size}, {config.steps} steps x batch "
             f"{config.batch_size}, lr {config.lr:g}, model size {config.size}, seeds {list(config.seeds)}\n",
             f"Test split, {next(iter(records.values()))[0]['metrics']['windows']} rollout windows of {config.window} "
             f"steps from one context frame, {config.scheduler.upper()} {config.num_inference_steps} steps. "
             "Mean ± sample standard deviation over seeds.\n", markdown_table(table_rows, spreads),
             f"\nFlow error vs image quality over {correlation['windows']} windows (FlowDreamer, SepTrain, MinkNet): "
             f"r(EPE, PSNR) = {correlation['psnr']:.2f}, r(EPE, SSIM) = {correlation['ssim']:.2f} "
             "(paper: -0.67, -0.82). Scatter: flow_vs_image.png\n"]
    if reversed_rows:
        lines += ["\nReversed-flow experiment (stage 2 fed -flow):\n", markdown_table(reversed_rows)]
    lines.append(f"\nWall time of this invocation: {wall / 60:.1f} min.\n")
    text = "\n".join(lines)
    results = {"config": {k: str(v) if isinstance(v, Path) else v for k, v in vars(config).items() if k != "metrics"},
               "summary": summary, "correlation": correlation,
               "reversed": {label: row for label, row in reversed_rows}, "wall_seconds": wall}
    atomic_write_bytes(config.out / "results.json", json.dumps(results, indent=2, default=str).encode())
    atomic_write_bytes(config.out / "results.md", text.encode())
    print(text)
    return results
