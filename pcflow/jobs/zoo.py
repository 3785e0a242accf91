"""The shipped models' promises: their one-line summaries, and the fresh-episode check of each card.

Every model card (``pcflow/zoo/<name>/card.json``) records a check: a few episodes collected
from a seed none of its training episodes used, the metrics the model scored on them when it was
shipped, and how far a rerun may stray (``CHECK_TOLERANCE``). Collection is deterministic by
seed, so ``check_shipped_model`` on any machine collects the same episodes and scores the same
model on them; only floating-point rounding differs between CPUs.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

from pcflow.jobs.collect import CollectConfig, collect
from pcflow.jobs.evaluate import EvalConfig, evaluate
from pcflow.zoo import shipped_card, shipped_models

__all__ = ["CHECK_TOLERANCE", "check_failures", "check_shipped_model", "score_fresh_episodes", "shipped_lines"]

#: how far a rerun of a card's check may stray: ratios to zero flow relatively, PSNR in dB
CHECK_TOLERANCE = {"ratio": 0.05, "psnr_db": 0.2}


def score_fresh_episodes(model: str | Path, check: dict, work: Path) -> dict[str, float]:
    """Collect ``check["collect"]`` (the options of ``CollectConfig``) into
    ``work/episodes``, score ``model`` on their test split with ``check["eval"]`` (options of
    ``EvalConfig``) and return the metrics named in ``check["metrics"]``."""
    work = Path(work)
    collect(CollectConfig(out=work / "episodes", workers=1, progress=False, **check["collect"]))
    metrics = evaluate(EvalConfig(ckpt=Path(model), data=work / "episodes", out=work / "eval", gifs=0, device="cpu",
                                  **check["eval"]))
    return {key: metrics[key] for key in check["metrics"]}


def check_failures(expected: dict[str, float], scored: dict[str, float]) -> list[str]:
    """What of ``scored`` strays from ``expected`` beyond ``CHECK_TOLERANCE`` (empty: the check passes)."""
    failures = []
    for key, value in expected.items():
        got = scored.get(key)
        psnr = key.startswith("psnr")
        allowed = CHECK_TOLERANCE["psnr_db"] if psnr else CHECK_TOLERANCE["ratio"] * abs(value)
        if got is None or not math.isfinite(got) or abs(got - value) > allowed:
            failures.append(f"{key}: card {value:.4f}, scored {got} (allowed +- {allowed:.4f})")
    return failures


def check_shipped_model(name: str, work: Path | None = None) -> list[str]:
    """Rerun the card check of the shipped model ``name``; the list of failures (empty: it holds its promise)."""
    check = shipped_card(name)["check"]
    with tempfile.TemporaryDirectory(prefix=f"pcflow-check-{name}-") as scratch:
        scored = score_fresh_episodes(name, check, Path(work or scratch))
    return check_failures(check["metrics"], scored)


def shipped_lines() -> list[str]:
    """One line per shipped model, ``name  kind, task: summary``, for ``pcflow info``."""
    lines = []
    for name in shipped_models():
        card = shipped_card(name)
        lines.append(f"{name}  {card['kind']}, {card['task']}: {card['summary']}")
    return lines
