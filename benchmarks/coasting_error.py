"""Stage 1's error per body, split by whether a pushed body was already moving the step before.

A body the effector only pushes (the drawer) keeps moving after the contact
ends, at a speed one frame does not show. This scores a trained stage 1 on the
moving points (ground-truth flow > 1 mm) of the effector and of that body,
over the test transitions, in two groups: the body still in the step before
(or at an episode's start) and the body moving in it (> 1 mm). Each cell is the
moving-point EPE as a ratio to predicting zero flow on the same points, with
zero flow's EPE beside it. ``--rigid-bodies`` scores each segmented body's
flow replaced by its best rigid motion first (what planning's advection uses),
which leaves out the per-pixel error at a body's edges. Run from the repository root::

    python benchmarks/coasting_error.py --model outputs/ablation_drawer/runs/minknet_s0 --data data/drawer64
    python benchmarks/coasting_error.py --model outputs/stage1_drawer --data data/drawer64
    python benchmarks/coasting_error.py --model outputs/stage1_push --data data/stage1_push64 --body block0 --rigid-bodies
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a file, this folder would come first and shadow the `backbones` package
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np  # noqa: E402
import torch  # noqa: E402

from backbones import FlowBackbone, point_errors  # noqa: E402
from pcflow.data.datasets import TransitionDataset, open_source  # noqa: E402
from pcflow.geometry.flow import fit_segment_motion  # noqa: E402
from pcflow.metrics import FlowErrors  # noqa: E402
from pcflow.training.checkpoints import load_model  # noqa: E402


def _stage1(model: Path):
    """The backbone of a world model (run folder or ``model/``) or a stage 1 trained alone (None: vanilla)."""
    loaded = load_model(model)
    return loaded if isinstance(loaded, FlowBackbone) else loaded.backbone


def _per_transition(source, split: str, dataset: TransitionDataset, read) -> torch.Tensor:
    """``(N, H, W)``: ``read(episode)`` ``(T + 1, H, W)`` at each transition's first frame, read once per episode."""
    maps, cache = [], {}
    for episode_id, start in dataset.index:
        if episode_id not in cache:
            cache = {episode_id: read(source.read_episode(split, episode_id))}
        maps.append(torch.from_numpy(cache[episode_id][start]))
    return torch.stack(maps)


def group_maps(source, split: str, dataset: TransitionDataset, groups: dict[str, tuple[str, ...]]) -> torch.Tensor:
    """``(N, H, W)`` int8 per transition of ``dataset``: ``k`` = a pixel of a body whose name starts with one
    of the prefixes of the ``k``-th group (from 1), 0 = anything else."""
    def read(episode):
        names = episode.metadata["body_names"]
        lookup = np.zeros(len(names) + 1, dtype=np.int8)  # index -1 (no body) -> the last entry, 0
        for code, prefixes in enumerate(groups.values(), start=1):
            for body, name in enumerate(names):
                if name.startswith(prefixes):
                    lookup[body] = code
        return lookup[episode.segmentation]
    return _per_transition(source, split, dataset, read)


def segment_maps(source, split: str, dataset: TransitionDataset) -> torch.Tensor:
    """``(N, H, W)`` int64 per transition of ``dataset``: the body index of each pixel, -1 for none."""
    return _per_transition(source, split, dataset, lambda episode: episode.segmentation.astype(np.int64))


@torch.no_grad()
def score(backbone, batches: list, groups: torch.Tensor, names: tuple[str, ...],
          segments: torch.Tensor | None = None) -> dict[str, dict[str, float]]:
    """:class:`FlowErrors` summaries on all points and per group (``names[k - 1]`` for code ``k`` of the
    :func:`group_maps` ``groups``), over the fixed test batches.

    ``segments`` ``(N, H, W)`` int64 (the transitions' segmentation, -1 for none): score each segment's
    flow replaced by its best rigid motion (:func:`~pcflow.geometry.flow.fit_segment_motion`), as
    planning's ``FlowAdvection`` uses it, instead of the flow point by point."""
    backbone.eval()
    errors = {"all": FlowErrors(), **{name: FlowErrors() for name in names}}
    offset = 0
    per_frame = int(segments.max()) + 2 if segments is not None else 0  # the bodies and "none"
    for batch in batches:
        prediction = backbone.predict_transitions(batch)
        error, valid = point_errors(prediction, batch)
        target = prediction.flow - error
        flow = prediction.flow
        points = prediction.points
        rows = slice(offset, offset + batch.batch_size)
        if segments is not None:
            labels = segments[rows].flatten(1)[points.batch_idx, points.pixel_idx] + 1
            flow = fit_segment_motion(points.positions, flow, points.batch_idx * per_frame + labels,
                                      batch.batch_size * per_frame)
        group = groups[rows].flatten(1)[points.batch_idx, points.pixel_idx]
        errors["all"].update(flow, target, valid)
        for code, name in enumerate(names, start=1):
            errors[name].update(flow, target, valid & (group == code))
        offset += batch.batch_size
    backbone.train()
    return {name: e.summary() for name, e in errors.items()}


def main(model: Path, data: Path = Path("data/drawer64"), split: str = "test", body: str = "drawer",
         effector: str = "effector", rigid_bodies: bool = False, batch_size: int = 32,
         threads: int = 1) -> dict[str, dict[str, float]]:
    """Score and print (see the module docstring); returns ``{group: FlowErrors summary}``
    (:func:`score`).

    Args:
        model: a world model (run folder or ``model/``) or a saved stage 1.
        data: the episode store (it records segmentation and body poses).
        split: the transitions scored.
        body: the pushed body whose earlier motion splits the transitions.
        effector: the effector's body name.
        rigid_bodies: score each segmented body's flow replaced by its best rigid motion (as planning's
            ``FlowAdvection`` uses it) instead of point by point.
        batch_size: transitions per backbone call.
        threads: torch CPU threads.
    """
    torch.set_num_threads(threads)
    backbone = _stage1(Path(model))
    if backbone is None:
        raise SystemExit(f"{model} has no stage 1 (the vanilla world model predicts no flow)")
    source = open_source(data)
    dataset = TransitionDataset(source, split, action_history=backbone.config.action_history,
                                previous_flow=backbone.config.use_previous_flow)
    if len(dataset) == 0:
        raise SystemExit(f"{data} has no {split} transitions")
    names = source.read_episode(split, dataset.index[0][0]).metadata["body_names"]
    for name in (effector, body):
        if name not in names:
            raise SystemExit(f"no body {name!r} in {data}; bodies: {list(names)}")
    moved_before, steps = [], {}
    for episode_id, start in dataset.index:
        if episode_id not in steps:
            poses = source.read_episode(split, episode_id).body_poses[:, list(names).index(body), :3, 3]
            steps[episode_id] = np.linalg.norm(np.diff(poses, axis=0), axis=1)
        moved_before.append(bool(start > 0 and steps[episode_id][start - 1] > 1e-3))
    moved_before = torch.tensor(moved_before)
    # codes 1, 2: the effector's and the body's pixels; 3, 4: the same after a step in which the body moved
    codes = group_maps(source, split, dataset, {effector: (effector,), body: (body,)})
    codes = torch.where(codes > 0, codes + 2 * moved_before[:, None, None].to(codes.dtype), codes)
    groups = [f"{name}, {body} {state} before" for state in ("still", "moving") for name in (effector, body)]
    batches = [dataset.collate([dataset[i] for i in range(begin, min(begin + batch_size, len(dataset)))])
               for begin in range(0, len(dataset), batch_size)]
    segments = segment_maps(source, split, dataset) if rigid_bodies else None
    summaries = score(backbone, batches, codes, groups, segments=segments)
    summaries.pop("all")
    counts = {"moving": int(moved_before.sum()), "still": int((~moved_before).sum())}
    print(f"{model} on {data} ({split}): {counts['still']} transitions with the {body} still the step before, "
          f"{counts['moving']} with it moving" + (", each body's flow fitted rigidly" if rigid_bodies else ""))
    print("| moving points of | EPE / zero flow | zero flow's EPE (mm) |")
    print("|---|---:|---:|")
    for name, summary in summaries.items():
        print(f"| {name} | {summary['moving_ratio']:.3f} | {1e3 * summary['zero_flow_epe_moving_m']:.1f} |")
    return summaries


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
