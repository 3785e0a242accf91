"""Flow-backbone benchmark: size, speed and flow accuracy of every registered backbone.

Two tables, in one run on this machine's CPU:

1. Parameters (at the benchmarked width and at the paper width) and
   forward+backward milliseconds per sample at 64x64 and 128x128 frames of
   rendered push scenes (median of ``repeats`` timed passes after one warm-up).
2. The first backbone-ablation table: flow end-point error (mm) after the same
   training budget (``train_steps`` AdamW steps, same lr, same batches, tiny
   presets) on a fixed set of push transitions, on those training batches and
   on held-out pushes, next to the zero-flow EPE.

Run from the repository root::

    python -m benchmarks.backbones            # or: python benchmarks/backbones.py

``main(...)`` takes the options as keyword arguments and returns the results.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

if __package__ in (None, ""):  # run as a file, this folder would come first and shadow the `backbones` package
    sys.path[0] = str(Path(__file__).resolve().parents[1])
# MinkowskiEngine's short OpenMP regions spin-wait between calls; passive
# waiting is 5-10x faster on a small CPU (must be set before torch loads).
os.environ.setdefault("GOMP_SPINCOUNT", "0")

import torch  # noqa: E402

from backbones import available_backbones, evaluate_backbone, make_backbone, train_backbone  # noqa: E402
from backbones.pushes import push_batches  # noqa: E402


def _time_ms(backbone, batch, repeats: int) -> float:
    """Median forward+backward wall time of one batch, in milliseconds."""
    times = []
    for i in range(repeats + 1):
        start = time.perf_counter()
        backbone.loss(backbone(batch.frame, batch.actions), batch).backward()
        if i:  # the first pass builds caches (kernel maps, allocator): not timed
            times.append(time.perf_counter() - start)
        backbone.zero_grad(set_to_none=True)
    return 1e3 * statistics.median(times)


def main(
    sizes: tuple[int, ...] = (64, 128),
    batch_size: int = 2,
    widths: dict[str, dict] | None = None,
    repeats: int = 2,
    train_steps: int = 120,
    train_batches: int = 4,
    train_size: int = 32,
    lr: float = 3e-3,
    threads: int | None = None,
    out: str | None = None,
) -> dict:
    """Run both tables, print them as markdown, and return ``{"speed": [...], "ablation": [...]}``.

    Args:
        sizes: frame sizes (square) for the speed table.
        batch_size: samples per timed batch.
        widths: per-backbone options for the speed table (default: U-Net base 32,
            MinkUNet34B at its exact width).
        repeats: timed passes per cell.
        train_steps, train_batches, train_size, lr: the ablation's training budget
            (``train_batches`` batches of 4 pushes of ``train_size`` pixels; as
            many held-out batches from another seed).
        threads: ``torch.set_num_threads`` for the run (default: leave it).
        out: also write the results as JSON here.
    """
    warnings.filterwarnings("ignore", category=DeprecationWarning)  # MinkowskiEngine's autograd style
    if threads is not None:
        torch.set_num_threads(threads)
    widths = widths or {"unet2d": {"base_channels": 32}, "minkunet34b": {}}
    names = available_backbones()
    speed = []
    for name in names:
        torch.manual_seed(0)
        paper = make_backbone(name).num_parameters()
        backbone = make_backbone(name, **widths.get(name, {}))
        for size in sizes:
            batch = push_batches(1, batch_size, image_size=size, seed=0)[0]
            ms = _time_ms(backbone, batch, repeats) / batch_size
            speed.append({"backbone": name, "options": widths.get(name, {}), "size": size,
                          "params": backbone.num_parameters(), "paper_params": paper, "ms_per_sample": ms})
            print(f"speed {name} {size}x{size}: {ms:.0f} ms/sample", flush=True)

    train = push_batches(train_batches, 4, image_size=train_size, seed=0)
    held_out = push_batches(train_batches, 4, image_size=train_size, seed=1)
    ablation = []
    for name in names:
        torch.manual_seed(0)
        backbone = make_backbone(name, preset="tiny")
        start = time.perf_counter()
        history = train_backbone(backbone, train, steps=train_steps, lr=lr, seed=0)
        seconds = time.perf_counter() - start
        fit, test = evaluate_backbone(backbone, train), evaluate_backbone(backbone, held_out)
        ablation.append({"backbone": name, "params": backbone.num_parameters(), "steps": train_steps,
                         "train_s": seconds, "final_loss": history[-1],
                         "train_epe_mm": 1e3 * fit["epe_m"], "held_out_epe_mm": 1e3 * test["epe_m"],
                         "zero_flow_epe_mm": 1e3 * test["zero_flow_epe_m"]})
        print(f"ablation {name}: held-out EPE {1e3 * test['epe_m']:.2f} mm", flush=True)

    print("\n| backbone | options | frame | params | paper-width params | fwd+bwd ms/sample |")
    print("|---|---|---|---:|---:|---:|")
    for r in speed:
        print(f"| {r['backbone']} | {r['options'] or 'paper width'} | {r['size']}x{r['size']} | "
              f"{r['params'] / 1e6:.2f} M | {r['paper_params'] / 1e6:.2f} M | {r['ms_per_sample']:.0f} |")
    print("\n| backbone (tiny preset) | params | steps | train s | train EPE mm | held-out EPE mm | zero-flow EPE mm |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in ablation:
        print(f"| {r['backbone']} | {r['params'] / 1e6:.2f} M | {r['steps']} | {r['train_s']:.0f} | "
              f"{r['train_epe_mm']:.2f} | {r['held_out_epe_mm']:.2f} | {r['zero_flow_epe_mm']:.2f} |")
    results = {"speed": speed, "ablation": ablation, "threads": torch.get_num_threads()}
    if out:
        Path(out).write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
