"""Data benchmark: collection throughput and data-loader throughput, zarr store vs paper format.

Run::

    .venv/bin/python benchmarks/data.py --task push --episodes 4 --steps 20 --image-size 128

Prints (1) collection transitions/s with 1 and 2 worker processes (start-up
of the worker processes included), and (2) DataLoader samples/s of
:class:`~pcflow.data.datasets.TransitionDataset` (batch 16, shuffled, 2
workers) reading the collected store and the same episodes converted to the
paper's folder format (H.264 mp4 + TIFF stacks), with their ratio, and (3)
the in-process loader (no workers, as ``benchmarks/stage1_learning.py`` reads
stage 1's transitions with the previous step's flow) with and without
``cache=True``, after a first epoch that fills the cache, with their ratio.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def loader_samples_per_second(root: Path, epochs: int, workers: int, batch_size: int, warm_epoch: bool = False,
                              **dataset_options) -> float:
    """Samples/s over ``epochs`` shuffled epochs of the train transitions at ``root``, after one warm-up
    batch (``warm_epoch``: a whole epoch). ``dataset_options`` go to ``TransitionDataset``."""
    import torch
    from torch.utils.data import DataLoader

    from pcflow.data.datasets import TransitionDataset

    dataset = TransitionDataset(root, "train", **dataset_options)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, num_workers=workers,
                        collate_fn=dataset.collate, persistent_workers=workers > 0,
                        generator=torch.Generator().manual_seed(0))
    if warm_epoch:
        for _ in loader:
            pass
    else:
        next(iter(loader))  # start the workers
    start, samples = time.perf_counter(), 0
    for _ in range(epochs):
        for batch in loader:
            samples += batch.batch_size
    return samples / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> dict:
    from pcflow.jobs.collect import CollectConfig, ConvertConfig, collect, convert

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="push")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--loader-workers", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=16)
    args = parser.parse_args(argv)
    results: dict = {"task": args.task, "episodes": args.episodes, "steps": args.steps,
                     "image_size": args.image_size}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for workers in (1, 2):
            report = collect(CollectConfig(out=tmp / f"store{workers}", task=args.task, episodes=args.episodes,
                                           steps=args.steps, workers=workers, image_size=args.image_size,
                                           split_fractions=(1.0, 0.0, 0.0), progress=False))
            results[f"collect_transitions_per_s_{workers}w"] = report.transitions_per_second
        convert(ConvertConfig(src=tmp / "store1", dst=tmp / "paper", progress=False))
        for name, root in (("store", tmp / "store1"), ("paper", tmp / "paper")):
            results[f"loader_samples_per_s_{name}"] = loader_samples_per_second(
                root, args.epochs, args.loader_workers, args.batch_size)
        for cache in (False, True):
            results[f"stage1_loader_samples_per_s_{'cached' if cache else 'uncached'}"] = loader_samples_per_second(
                tmp / "store1", args.epochs, 0, args.batch_size, warm_epoch=True, previous_flow=True, cache=cache)
    results["loader_ratio_store_over_paper"] = results["loader_samples_per_s_store"] / results[
        "loader_samples_per_s_paper"]
    results["stage1_loader_ratio_cached_over_uncached"] = results["stage1_loader_samples_per_s_cached"] / results[
        "stage1_loader_samples_per_s_uncached"]
    print(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
