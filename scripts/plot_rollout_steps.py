"""PSNR at each step of a rollout, for several ``pcflow eval`` reports side by side.

Each ``--reports`` entry is ``LABEL=GLOB``: the ``metrics.json`` files the glob
matches (one per seed, e.g. the ``eval/`` folders of ``pcflow ablate``'s runs)
are averaged step by step, with their min..max shaded. The first report's
"copy the context frame" reference is drawn dashed. Left: the moving region;
right: the full frame.

Run from the repository root::

    python scripts/plot_rollout_steps.py --out docs/images/rollout_steps.png --reports \\
        "Vanilla=outputs/ablation/runs/vanilla_s*/eval/metrics.json" \\
        "FlowDreamer=outputs/ablation/runs/flowdreamer_s*/eval/metrics.json"
"""

from __future__ import annotations

import glob
import io
import json
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np  # noqa: E402
import tyro  # noqa: E402

from pcflow.io import atomic_write_bytes  # noqa: E402


def read_reports(pattern: str) -> list[dict]:
    """The eval reports ``pattern`` matches (sorted), refusing a pattern that matches none."""
    paths = sorted(glob.glob(pattern))
    if not paths:
        raise SystemExit(f"no metrics.json matches {pattern!r}")
    return [json.loads(Path(p).read_text()) for p in paths]


def main(reports: tuple[str, ...], out: Path = Path("rollout_steps.png"), title: str = "") -> Path:
    """Plot the per-step PSNR of each ``LABEL=GLOB`` report to ``out`` (PNG, written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parsed = []
    for entry in reports:
        label, sep, pattern = entry.partition("=")
        if not sep or not label or not pattern:
            raise SystemExit(f"a report is LABEL=GLOB, got {entry!r}")
        parsed.append((label, read_reports(pattern)))
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=120)
    for axis, key, name in zip(axes, ("psnr_moving_per_step", "psnr_per_step"), ("moving region", "full frame")):
        for label, runs in parsed:
            table = np.array([run[key] for run in runs], dtype=float)
            steps = np.arange(1, table.shape[1] + 1)
            axis.plot(steps, table.mean(0), marker=".", label=f"{label} (n={len(runs)})")
            if len(runs) > 1:
                axis.fill_between(steps, table.min(0), table.max(0), alpha=0.2)
        copy = np.array(parsed[0][1][0]["copy_frame"][key], dtype=float)
        axis.plot(np.arange(1, len(copy) + 1), copy, "k--", label="copy the context frame")
        axis.set_xlabel("rollout step (t + k)")
        axis.set_ylabel(f"PSNR, {name} (dB)")
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    if title:
        figure.suptitle(title, fontsize=9)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    plt.close(figure)
    atomic_write_bytes(out, buffer.getvalue())
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    tyro.cli(main)
