"""Benchmark: two costs of a world-model training step, each against what it replaced, in one process.

1. The default denoiser's attention heads, one of 32 channels per level against 32 of one channel.

diffusers' ``UNet2DConditionModel`` reads ``attention_head_dim`` as the
number of heads per level (a naming quirk it keeps for old configs). The
``small`` denoiser (widths 32-64-128) was configured with
``attention_head_dim=32`` until 2026-12-18, i.e. 32, 32 and 32 heads of 1, 2
and 4 channels; it is now ``[1, 2, 4]``, one head of 32 channels per level.
Both have the same parameters. This times, in one process and on the same
synthetic push batch, a FlowDreamer training step (forward and backward of
``WorldModel.training_step``) and ``predict`` with 2 DDIM steps, for both
layouts, and prints their ratio.

2. The optimiser step: AdamW with torch's fused kernel (``pcflow.optim.adamw``, the
default since 2026-12-18) against its per-tensor loop, on the same model's
parameters with random gradients.

Run from the repository root::

    .venv/bin/python benchmarks/training_step.py --threads 1

``main(...)`` takes the options as keyword arguments and returns the results.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file, this folder would come first and shadow the `backbones` package
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import torch  # noqa: E402

__all__ = ["main"]

#: diffusers' reading of the former ``attention_head_dim=32``: 32 heads at every level.
LEGACY_HEADS = 32


def _median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up: allocation, first-call dispatch
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def main(batch_size: int = 8, image_size: int = 64, repeats: int = 5, threads: int | None = None,
         seed: int = 0) -> dict:
    """Time both head layouts and both optimisers and print markdown tables; returns the seconds and ratios.

    Args:
        batch_size: samples per training step (the ablation's 8).
        image_size: frames are ``image_size x image_size``.
        repeats: timed calls per cell (the median is reported), after one warm-up call.
        threads: torch intra-op threads (None: torch's default).
        seed: model init and data seed.
    """
    from backbones.pushes import push_batches
    from pcflow.models import WorldModel, world_model_config
    from pcflow.models.generator import SMALL_UNET
    from pcflow.optim import adamw

    if threads is not None:
        torch.set_num_threads(threads)
    batch = push_batches(1, batch_size=batch_size, image_size=image_size, seed=seed)[0]
    layouts = {"default": SMALL_UNET["attention_head_dim"], "legacy": LEGACY_HEADS}
    seconds: dict[str, dict[str, float]] = {}
    for name, heads in layouts.items():
        torch.manual_seed(seed)
        model = WorldModel(world_model_config("flowdreamer", "small", action_dim=batch.actions.shape[-1],
                                              generator={"unet": {**SMALL_UNET, "attention_head_dim": heads}}))

        def train_step(model=model):
            model.zero_grad(set_to_none=True)
            model.training_step(batch, torch.Generator().manual_seed(seed))["loss"].backward()

        def predict(model=model):
            with torch.no_grad():
                model.predict(batch.frame, batch.actions, seed=seed, num_inference_steps=2, scheduler="ddim")

        model.train()
        seconds[name] = {"train_step_s": _median_seconds(train_step, repeats)}
        model.eval()
        seconds[name]["predict_s"] = _median_seconds(predict, repeats)
    ratios = {k: seconds["legacy"][k] / seconds["default"][k] for k in seconds["default"]}
    parameters = [p for p in model.parameters() if p.requires_grad]
    for p in parameters:
        p.grad = torch.randn_like(p)
    optimisers = {"fused": adamw(parameters, lr=1e-3),
                  "per-tensor": torch.optim.AdamW(parameters, lr=1e-3, foreach=False)}
    optimiser_s = {name: _median_seconds(optimiser.step, 4 * repeats) for name, optimiser in optimisers.items()}
    print(f"FlowDreamer small, {image_size}x{image_size}, batch {batch_size}, {torch.get_num_threads()} threads")
    print("| | heads per level | training step (s) | predict, 2 DDIM steps (s) |")
    print("|---|---|---:|---:|")
    for name, heads in layouts.items():
        print(f"| {name} | {heads} | {seconds[name]['train_step_s']:.3f} | {seconds[name]['predict_s']:.3f} |")
    print(f"| legacy / default | | {ratios['train_step_s']:.2f}x | {ratios['predict_s']:.2f}x |")
    print(f"\nAdamW step over {len(parameters)} tensors ({sum(p.numel() for p in parameters) / 1e6:.1f} M parameters):")
    print("| | ms per step |\n|---|---:|")
    for name, value in optimiser_s.items():
        print(f"| {name} | {1e3 * value:.1f} |")
    print(f"| per-tensor / fused | {optimiser_s['per-tensor'] / optimiser_s['fused']:.1f}x |")
    return {"seconds": seconds, "ratios": ratios, "optimiser_s": optimiser_s, "threads": torch.get_num_threads()}


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
