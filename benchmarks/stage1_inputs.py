"""Which input degrades stage 1 over a rollout: stage 2's predicted RGB, or the predicted depth?

In a rollout, step ``t`` of stage 1 reads the frame the model itself predicted
at ``t - 1``: stage 2's RGB and the flow-warped depth. For a trained world model
(a ``pcflow train`` run folder or its ``model/``) and held-out windows, this
rolls the model out once and, at every step, runs stage 1 again on the four
mixes of predicted and ground-truth RGB and depth, scoring each against the
ground-truth flow of that step (moving-point EPE over zero flow, the points whose
true flow exceeds 1 mm). Step 1 reads the true context frame in all four.
The rollout's own scores are also split by pixel: where its predicted depth is
still within ``agree_mm`` of the true depth (the state is right there) and
where it is not (an object is predicted somewhere else): a rollout's error
that grows only where the state has drifted is compounding, not a stage 1
that fails on predicted inputs.

Run from the repository root::

    python benchmarks/stage1_inputs.py --ckpt runs/flowdreamer --data data/push

The last line is the mean ratio over the window with predicted RGB and with the
true RGB (both with the predicted depth).
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a file, this folder would come first and shadow the `backbones` package
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import torch  # noqa: E402

from pcflow.data.actions import push_action  # noqa: E402
from pcflow.data.datasets import WindowDataset, open_source  # noqa: E402
from pcflow.geometry.frames import RGBDFrame  # noqa: E402
from pcflow.io import markdown_table  # noqa: E402
from pcflow.jobs.evaluate import flow_valid, rollout_windows  # noqa: E402
from pcflow.metrics import FlowErrors  # noqa: E402
from pcflow.progress import progress_bar  # noqa: E402
from pcflow.training.checkpoints import load_checkpoint_model  # noqa: E402

#: (label, RGB source, depth source) of each mix
MIXES = (("predicted RGB, predicted depth (the rollout)", "predicted", "predicted"),
         ("true RGB, predicted depth", "true", "predicted"),
         ("predicted RGB, true depth", "predicted", "true"),
         ("true RGB, true depth", "true", "true"))
AGREES = "the rollout, where its depth is still the true one"
DISAGREES = "the rollout, where its depth is not"


@torch.no_grad()
def main(ckpt: Path, data: Path, split: str = "test", window: int = 15, max_windows: int = 0, batch_size: int = 8,
         seed: int = 0, copy_static_mm: float | None = None, agree_mm: float = 5.0,
         threads: int = 1) -> dict[str, list[float]]:
    """Score stage 1 on each mix of predicted and true inputs (see the module docstring).

    Args:
        ckpt: a run folder or a saved world model with a stage 1.
        data: the episode store it was trained on.
        split: held-out split (``test`` or ``val``).
        window: rollout length.
        max_windows: windows to roll out (0: all of the split).
        batch_size: windows rolled out together.
        seed: sampling seed of the rollout (batch ``i`` uses ``seed + i``, as ``pcflow eval``).
        copy_static_mm: roll out with the static scene copied (``pcflow eval --copy-static-mm``).
        agree_mm: a pixel's predicted depth within this of the true depth counts as a state still right there.
        threads: torch CPU threads.

    Returns:
        per mix label, the moving-point EPE / zero flow at each step.
    """
    torch.set_num_threads(threads)
    model = load_checkpoint_model(ckpt).eval()
    if model.backbone is None:
        raise ValueError(f"{ckpt} is a {model.variant} model: it has no stage 1 to score")
    dataset = WindowDataset(open_source(data), split, length=window, stride=window,
                            action_history=model.config.action_history)
    count = len(dataset) if not max_windows else min(max_windows, len(dataset))
    if count == 0:
        raise ValueError(f"no {split} episode of {data} has {window} steps: lower --window")
    errors = {label: [FlowErrors() for _ in range(window)] for label in (*(m[0] for m in MIXES), AGREES, DISAGREES)}
    for i, begin in enumerate(progress_bar(range(0, count, batch_size), desc="stage 1 inputs", unit="batch")):
        windows = dataset.collate([dataset[j] for j in range(begin, min(begin + batch_size, count))])
        rollout = rollout_windows(model, windows, seed + i,
                                  copy_static_threshold_m=None if copy_static_mm is None else copy_static_mm / 1e3)
        valid, context = flow_valid(windows), windows.frame(0)
        past = windows.past_actions
        for t in range(window):
            sources = {("rgb", "true"): windows.rgb[:, t], ("depth", "true"): windows.depth[:, t],
                       ("rgb", "predicted"): windows.rgb[:, 0] if t == 0 else rollout.rgb[:, t - 1].clamp(0, 1),
                       ("depth", "predicted"): windows.depth[:, 0] if t == 0 else rollout.depths[:, t - 1]}
            for label, rgb, depth in MIXES:
                if label == MIXES[0][0]:  # the rollout's own flow, split by whether its state is still right there
                    image = rollout.flows[:, t].to(windows.flow.device)
                    agrees = (sources["depth", "predicted"] - windows.depth[:, t]).abs() < agree_mm / 1e3
                    for where, mask in ((AGREES, agrees), (DISAGREES, ~agrees)):
                        errors[where][t].update(image, windows.flow[:, t], valid[:, t] & mask)
                else:
                    frame = RGBDFrame(sources["rgb", rgb], sources["depth", depth], context.intrinsics,
                                      context.T_world_camera)
                    image = model.backbone(frame, windows.actions[:, t], past_actions=past).image
                errors[label][t].update(image, windows.flow[:, t], valid[:, t])
            if past is not None:
                past = push_action(past, windows.actions[:, t])
    ratios = {label: [e.summary()["moving_ratio"] for e in per_step] for label, per_step in errors.items()}
    steps = [t for t in (1, 2, 5, 10, window) if t <= window]
    print(f"{ckpt} on {count} {split} windows of {data}: moving-point EPE / zero flow of stage 1 per step")
    print(markdown_table(["Stage 1 reads", *(f"t+{t}" for t in steps), "mean"],
                         [[label, *(f"{r[t - 1]:.3f}" for t in steps), f"{sum(r) / window:.3f}"]
                          for label, r in ratios.items()]))
    mean = {label: sum(r) / window for label, r in ratios.items()}
    print(f"rollout moving-point EPE / zero flow: {mean[MIXES[0][0]]:.3f} with predicted RGB, "
          f"{mean[MIXES[1][0]]:.3f} with the true RGB")
    return ratios


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
