"""Benchmark: milliseconds per predicted frame vs. the number of denoising steps.

For the default (``small``) FlowDreamer config — a 64x64 frame, pixel-space
latent (48 x 16x16), ~3.3 M-parameter UNet, small ``unet2d`` stage 1 and the
geometric next depth — time :meth:`pcflow.models.WorldModel.predict` end to end
(stage 1, sampling, decoding, next depth) for 1, 2, 4, 8 and 20 steps of PNDM
and DDIM, in one run. Weights are random: the cost does not depend on them.

Run from the repository root::

    .venv/bin/python benchmarks/world_model.py --threads 1     # tyro CLI over main()'s keyword arguments

``main(...)`` takes the options as keyword arguments and returns the results.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file, this folder would come first and shadow the `backbones` package
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import torch  # noqa: E402

__all__ = ["main"]


def main(steps: tuple[int, ...] = (1, 2, 4, 8, 20), schedulers: tuple[str, ...] = ("pndm", "ddim"),
         variant: str = "flowdreamer", size: str = "small", image_size: int = 64, batch_size: int = 1,
         repeats: int = 3, threads: int | None = None, seed: int = 0, out: str | Path | None = None) -> dict:
    """Time ``predict`` and print a markdown table; returns (and optionally writes as JSON) the results.

    Args:
        steps: numbers of denoising steps.
        schedulers: samplers to time.
        variant, size: the world-model preset (:func:`pcflow.models.world_model_config`).
        image_size: frames are ``image_size x image_size`` (ray-cast tabletop transitions).
        batch_size: frames predicted per call; the table reports ms per frame.
        repeats: timed calls per cell (the median is reported), after one warm-up call.
        threads: torch intra-op threads (None: torch's default).
        seed: model init and sampling seed.
        out: a JSON file to write the results to.
    """
    from backbones.pushes import push_batches
    from pcflow.models import WorldModel, world_model_config

    if threads is not None:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    model = WorldModel(world_model_config(variant, size)).eval()
    batch = push_batches(1, batch_size=batch_size, image_size=image_size, seed=seed)[0]
    params = {name: sum(p.numel() for p in module.parameters()) for name, module in
              (("stage1", model.backbone), ("generator", model.generator)) if module is not None}
    rows = []
    for scheduler in schedulers:
        for n in steps:
            model.predict(batch.frame, batch.actions, seed=seed, num_inference_steps=n, scheduler=scheduler)
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                model.predict(batch.frame, batch.actions, seed=seed, num_inference_steps=n, scheduler=scheduler)
                times.append(time.perf_counter() - start)
            ms = sorted(times)[len(times) // 2] * 1000 / batch_size
            rows.append({"scheduler": scheduler, "steps": n, "ms_per_frame": round(ms, 1)})
    result = {
        "variant": variant, "size": size, "image_size": image_size, "batch_size": batch_size,
        "threads": torch.get_num_threads(), "parameters": params, "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__, "rows": rows,
    }
    print(f"{variant}/{size}, {image_size}x{image_size}, batch {batch_size}, {result['threads']} threads, "
          f"params {params}")
    print("| steps | " + " | ".join(f"{s} ms/frame" for s in schedulers) + " |")
    print("|---:|" + "---:|" * len(schedulers))
    for n in steps:
        cells = [next(r["ms_per_frame"] for r in rows if r["scheduler"] == s and r["steps"] == n) for s in schedulers]
        print(f"| {n} | " + " | ".join(f"{c:.1f}" for c in cells) + " |")
    if out is not None:
        Path(out).write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
