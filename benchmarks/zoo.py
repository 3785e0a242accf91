"""Benchmark: loading each shipped model by name and its first prediction, beside the same model built in memory.

For every model in ``pcflow/zoo`` (``pcflow info`` lists them): the seconds to load it by name
(``WorldModel.from_pretrained(name)`` / ``load_backbone(name)``: read, sha256 check, fp16 -> fp32)
and to predict once on a 64x64 frame (a stage 1: its flow; a world model: flow and the next frame
with its own sampler steps), next to the same prediction of an untrained model of the same config
built in this process (the reference: what loading adds). One thread, as on a loaded CPU.

Run from the repository root::

    .venv/bin/python benchmarks/zoo.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file, this folder would come first and shadow the `backbones` package
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import torch  # noqa: E402

__all__ = ["main"]


def _predict(model, frame) -> None:
    """One prediction from ``frame`` with a zero action (the cost does not depend on the action)."""
    from backbones import FlowBackbone

    actions = torch.zeros(1, model.config.action_dim)
    with torch.no_grad():
        if isinstance(model, FlowBackbone):
            model(frame, actions)
        else:
            model.predict(frame, actions, seed=0)


def main(threads: int = 1) -> list[dict]:
    from backbones import FlowBackbone
    from backbones.pushes import push_batches
    from pcflow.models import WorldModel
    from pcflow.training.checkpoints import load_model
    from pcflow.zoo import shipped_card, shipped_models

    torch.set_num_threads(threads)
    frame = push_batches(1, batch_size=1, image_size=64, seed=0)[0].frame
    rows = []
    for name in shipped_models():
        start = time.perf_counter()
        model = load_model(name).eval()
        loaded = time.perf_counter() - start
        start = time.perf_counter()
        _predict(model, frame)
        first = time.perf_counter() - start
        reference = (model.config.build() if isinstance(model, FlowBackbone) else WorldModel(model.config)).eval()
        _predict(reference, frame)  # warm-up, as the shipped model's first call is not
        start = time.perf_counter()
        _predict(reference, frame)
        built = time.perf_counter() - start
        rows.append({"name": name, "kind": shipped_card(name)["kind"], "load_s": loaded, "first_predict_s": first,
                     "total_s": loaded + first, "reference_predict_s": built})
    print("| model | kind | load by name (s) | first prediction (s) | load + predict (s) | same model built here, "
          "warm prediction (s) |")
    print("|---|---|---:|---:|---:|---:|")
    for row in rows:
        print(f"| {row['name']} | {row['kind']} | {row['load_s']:.2f} | {row['first_predict_s']:.2f} | "
              f"{row['total_s']:.2f} | {row['reference_predict_s']:.2f} |")
    return rows


if __name__ == "__main__":
    main()
