"""Stage 1's learning curve on what moves: ``pcflow train --stage1-only`` scored as it trains.

Collects a push data set (MuJoCo, 64x64, 100 episodes of 30 steps, split 80/10/10) unless it exists,
trains the world model's default stage 1 alone with the library's recipe (``pcflow train
--stage1-only``: :mod:`pcflow.training.recipe`; every option of ``pcflow train`` is an option here)
and every ``eval_every`` steps scores it as ``pcflow eval`` does (:func:`pcflow.jobs.evaluate.evaluate_stage1`):
the end-point error on *moving* points (ground-truth flow > 1 mm), for all of them and for the
effector's and the objects' points apart (:mod:`pcflow.data.bodies`), each as a ratio to predicting
zero flow on the same points (1.0 = learnt nothing), on the true frames of the test episodes and
over ``window``-step rollouts of stage 1 alone. The run folder is a ``pcflow train`` run: re-running
the command resumes it, and ``pcflow eval`` / ``pcflow plan --model OUT --cost flow`` read it. The same
numbers come from two commands::

    pcflow train --stage1-only --data data/stage1_push64 --out outputs/stage1_push64
    pcflow eval --ckpt outputs/stage1_push64 --data data/stage1_push64 --out outputs/stage1_push64/eval

Run from the repository root (the defaults: about 14 minutes on 2 CPU cores, collection included)::

    python benchmarks/stage1_learning.py
    python benchmarks/stage1_learning.py --recipe paper --out outputs/stage1_paper     # the paper's set-up
    python benchmarks/stage1_learning.py --seed 1 --threads 1 --out outputs/stage1_push64_s1

With a mirror-symmetric task (push) the last score is also given without mirror averaging (the same
weights, one pass). The last line is ``moving-point EPE / zero flow: X`` (all moving test points,
true frames). ``main(...)`` returns the curve.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file, this folder would come first and shadow the `backbones` package
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import tyro  # noqa: E402

from pcflow.data.store import is_store  # noqa: E402
from pcflow.io import atomic_write_bytes  # noqa: E402
from pcflow.jobs.evaluate import EvalConfig, evaluate, evaluate_stage1  # noqa: E402
from pcflow.training.checkpoints import load_model  # noqa: E402
from pcflow.training.trainer import TrainConfig, train  # noqa: E402

#: the curve's columns: (metrics.json key, header)
COLUMNS = (("flow_moving_ratio_true_frames", "all / zero"), ("flow_moving_ratio_true_frames_effector", "effector / zero"),
           ("flow_moving_ratio_true_frames_objects", "objects / zero"), ("flow_moving_ratio", "rollout / zero"))


@dataclasses.dataclass
class Benchmark:
    """The benchmark's own options (the rest are ``pcflow train``'s).

    Attributes:
        task, image_size, episodes, episode_steps, collect_workers: what to collect when ``--data`` is missing.
        test_data: score on this store's test episodes instead of ``--data``'s (e.g. to compare stores of
            different sizes on the same transitions).
        window: steps of the test rollouts (non-overlapping windows, as ``pcflow eval``).
        eval_every: steps between scores.
    """

    task: str = "push"
    image_size: int = 64
    episodes: int = 100
    episode_steps: int = 30
    collect_workers: int = 2
    test_data: Path | None = None
    window: int = 15
    eval_every: int = 500


def _row(step: int, seconds: float, metrics: dict) -> dict:
    return {"step": step, "seconds": seconds, **{key: metrics.get(key) for key, _ in COLUMNS},
            "flow_epe_moving_true_frames_mm": 10 * (metrics.get("flow_epe_moving_true_frames_cm") or float("nan")),
            "flow_epe_static_true_frames_mm": 10 * (metrics.get("flow_epe_static_true_frames_cm") or float("nan"))}


def _ratio(value: float | None) -> str:
    return "–" if value is None else f"{value:.3f}"


def _print_row(row: dict) -> None:
    cells = [_ratio(row[key]) for key, _ in COLUMNS]
    print(f"| {row['step']} | {row['seconds']:.0f} | {row['flow_epe_moving_true_frames_mm']:.2f} | " + " | ".join(cells)
          + f" | {row['flow_epe_static_true_frames_mm']:.3f} |", flush=True)


def main(run: TrainConfig, bench: Benchmark) -> dict:
    """Collect if missing, train and score (see the module docstring); returns ``{"options", "curve", ...}``,
    also written to ``OUT/curve.json``."""
    if bench.test_data is not None and not is_store(bench.test_data):
        raise SystemExit(f"--test-data {bench.test_data} is not an episode store")
    if not is_store(run.data):
        from pcflow.jobs.collect import CollectConfig, collect

        collect(CollectConfig(out=run.data, task=bench.task, episodes=bench.episodes, steps=bench.episode_steps,
                              seed=0, workers=bench.collect_workers, image_size=bench.image_size,
                              split_fractions=(0.8, 0.1, 0.1)))
    test_data = run.data if bench.test_data is None else bench.test_data
    curve, start = [], time.perf_counter()
    print(f"stage 1 of {run.preset} on {run.data}, recipe {run.recipe}: {run.steps} steps x batch {run.batch_size}, "
          f"lr {run.lr:g} ({run.lr_decay}, warm-up {run.warmup_steps}), "
          + (f"{run.crop_size}x{run.crop_size} crops but the last {run.whole_frame_steps} steps, "
             if run.crop_size else "whole frames, ")
          + f"objects drawn {run.object_oversample:g}x, seed {run.seed}; scored on {test_data}'s test episodes")
    print("| step | s | moving EPE mm (all) | " + " | ".join(header for _, header in COLUMNS) + " | static EPE mm |")
    print("|---:|---:|---:|" + "---:|" * len(COLUMNS) + "---:|")

    with tempfile.TemporaryDirectory() as scratch:
        def score(backbone, out: Path) -> dict:
            return evaluate_stage1(EvalConfig(data=test_data, out=out, window=bench.window), backbone, progress=False)

        def record(step: int, model, _batch, _losses) -> None:
            if step % bench.eval_every == 0 and step != run.steps:  # the last is scored from the saved model
                curve.append(_row(step, time.perf_counter() - start, score(model.backbone, Path(scratch))))
                _print_row(curve[-1])

        result = train(run, step_callback=record)
    if not result.finished:
        raise SystemExit(f"{run.out} stopped at step {result.step} of {run.steps}: re-run the command to resume it")
    final = evaluate(EvalConfig(ckpt=run.out, data=test_data, out=run.out / "eval", window=bench.window))
    curve.append(_row(result.step, time.perf_counter() - start, final))
    _print_row(curve[-1])
    plain = None
    backbone = load_model(run.out)
    if backbone.config.mirror is not None:  # the same weights with one pass, for the ratio the averaging makes
        backbone.set_mirror_average(None)
        with tempfile.TemporaryDirectory() as scratch:
            plain = evaluate_stage1(EvalConfig(data=test_data, out=Path(scratch), window=bench.window),
                                    backbone.eval(), progress=False)
        print("without mirror averaging (the same weights, one pass): " + ", ".join(
            f"{header} {_ratio(plain.get(key))}" for key, header in COLUMNS[:3]))
    report = {"options": {**run.to_dict(), **dataclasses.asdict(bench), "test_data": str(test_data)},
              "curve": curve, "final": final, "final_without_mirror_average": plain}
    atomic_write_bytes(run.out / "curve.json", json.dumps(report, indent=2, default=str).encode())
    print(f"effector moving-point EPE / zero flow: {_ratio(final['flow_moving_ratio_true_frames_effector'])}; "
          f"objects: {_ratio(final['flow_moving_ratio_true_frames_objects'])}")
    print(f"over {bench.window}-step rollouts of stage 1 alone: {_ratio(final['flow_moving_ratio'])}")
    print(f"moving-point EPE / zero flow: {_ratio(final['flow_moving_ratio_true_frames'])}")
    return report


#: the benchmark's defaults of ``pcflow train`` options, given before the command line's (the last given wins)
DEFAULT_ARGS = ["--stage1-only", "--data", "data/stage1_push64", "--out", "outputs/stage1_push64", "--no-progress",
                "--no-tensorboard", "--checkpoint-every", "500"]

if __name__ == "__main__":
    main(*tyro.cli(tuple[tyro.conf.OmitArgPrefixes[TrainConfig], tyro.conf.OmitArgPrefixes[Benchmark]],
                   args=DEFAULT_ARGS + sys.argv[1:]))
