"""Stage 1 past its plateau: the flow backbone's learning curve on what moves, on held-out episodes.

Collects a push data set (MuJoCo, 64x64 by default) unless it exists, trains
the world model's default stage 1 (``unet2d`` at the ``small`` size) on flow
alone with :func:`backbones.train_backbone`, and every ``eval_every`` steps
scores it on the test episodes: the end-point error on *moving* points
(ground-truth flow > 1 mm), for all of them and separately for the pusher's and
the blocks' points (from segmentation), each as a ratio to predicting zero
flow on the same points (1.0 = learnt nothing), beside the static-point EPE.
On data whose task records a mirror symmetry (push), stage 1 trains on items
mirrored at random too and is scored with mirror averaging (docs/backbones.md),
the last score also without it. Stage 1 trains on 32x32 crops around moving
pixels (a quarter of a whole frame's cost, :class:`~pcflow.data.augment.MovingCrops`)
but for its last ``whole_frame_steps``, on whole frames (docs/data.md, "Crops
around what moves"), and draws the transitions in which a block moves (16 % of
push's) ``block_oversample`` times as often as the others.

Run from the repository root (defaults: about 14 minutes on 2 CPU cores, collection included)::

    python benchmarks/stage1_learning.py
    python benchmarks/stage1_learning.py --loss mse --action-normalization none --warmup-steps 0 \
        --lr-decay constant --no-use-xyz --no-previous-flow --no-mirror --no-mirror-average \
        --crop-size 0 --block-oversample 1 --steps 1500                         # the paper's
    python benchmarks/stage1_learning.py --no-use-rgb --unroll 4 --crop-size 0 --block-oversample 1 \
        --steps 2500                                                            # on its own rollouts
    python benchmarks/stage1_learning.py --no-mirror --no-mirror-average    # without push's mirror symmetry
    python benchmarks/stage1_learning.py --crop-size 0 --block-oversample 1 --steps 2500   # whole frames, uniform
    python benchmarks/stage1_learning.py --data data/stage1_push64_1200 --init outputs/stage1_push1200_10k \
        --block-oversample 4 --lr 3e-4 --steps 6000 --crop-size 0     # a warm restart, block transitions drawn 4x

Stage 1 is also rolled out alone (:func:`backbones.own_rollout`: its flow moves
the depth and carries the colours, as in a world model's rollout with
``carry_stage1_colors``): every score also gives the mean moving-point ratio
over ``rollout_window``-step test rollouts, and ``--unroll K`` trains it on its
own rollouts of up to ``K`` steps (:func:`backbones.rollout_batches`; 1: on the
true frames).

The last line is ``moving-point EPE / zero flow: X`` (all moving test points).
``main(...)`` takes the options as keyword arguments and returns the curve.
"""

from __future__ import annotations

import itertools
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file, this folder would come first and shadow the `backbones` package
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.utils.data import DataLoader, WeightedRandomSampler  # noqa: E402

from backbones import (  # noqa: E402
    evaluate_backbone_rollout,
    load_backbone,
    make_backbone,
    point_errors,
    rollout_batches,
    train_backbone,
)
from pcflow.data.actions import action_bounds  # noqa: E402
from pcflow.data.augment import Mirror, MovingCrops  # noqa: E402
from pcflow.data.datasets import TransitionDataset, WindowDataset, open_source  # noqa: E402
from pcflow.geometry.flow import fit_segment_motion  # noqa: E402
from pcflow.metrics import FlowErrors  # noqa: E402
from pcflow.models import world_model_config  # noqa: E402

#: point groups scored separately: the body-name prefixes in the episode's ``body_names`` ("pusher": the
#: sphere of the built-in tasks, the Panda arm and gripper of the robosuite ones)
GROUPS = {"pusher": ("effector", "robot0_", "gripper0_"), "blocks": ("block",)}


def _per_transition(source, split: str, dataset: TransitionDataset, read) -> torch.Tensor:
    """``(N, H, W)``: ``read(episode)`` ``(T + 1, H, W)`` at each transition's first frame, read once per episode."""
    maps, cache = [], {}
    for episode_id, start in dataset.index:
        if episode_id not in cache:
            cache = {episode_id: read(source.read_episode(split, episode_id))}
        maps.append(torch.from_numpy(cache[episode_id][start]))
    return torch.stack(maps)


def group_maps(source, split: str, dataset: TransitionDataset,
               groups: dict[str, tuple[str, ...]] = GROUPS) -> torch.Tensor:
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


def blocks_moving(train_set) -> torch.Tensor:
    """``(N,)`` bool: a block moves in train transition ``i`` (from the store's recorded body poses)."""
    try:
        return torch.from_numpy(train_set.moves_bodies(GROUPS["blocks"]))
    except ValueError as error:
        raise SystemExit(f"{error}; or pass --block-oversample 1 to draw every transition alike") from None


@torch.no_grad()
def score(backbone, batches: list, groups: torch.Tensor, names=tuple(GROUPS),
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


def main(
    data: Path = Path("data/stage1_push64"),
    task: str = "push",
    image_size: int = 64,
    episodes: int = 100,
    episode_steps: int = 30,
    collect_workers: int = 2,
    steps: int = 4500,
    batch_size: int = 16,
    lr: float = 1e-3,
    warmup_steps: int = 100,
    lr_decay: str = "cosine",
    loss: str = "balanced",
    action_normalization: str = "bounds",
    use_rgb: bool = True,
    use_xyz: bool = True,
    base_channels: int | None = None,
    action_history: int = 0,
    previous_flow: bool = True,
    unroll: int = 1,
    rollout_window: int = 15,
    eval_every: int = 500,
    max_test_transitions: int = 480,
    test_data: Path | None = None,
    seed: int = 0,
    threads: int | None = None,
    cache: bool = True,
    block_oversample: float = 4.0,
    mirror: bool = True,
    mirror_average: bool = True,
    crop_size: int = 32,
    whole_frame_steps: int = 1000,
    init: Path | None = None,
    out: Path | None = None,
    save: Path | None = None,
) -> dict:
    """Train and score stage 1 (see the module docstring).

    Args:
        data: the episode store (collected here when missing: ``episodes`` of
            ``episode_steps`` steps, split 80/10/10).
        steps, batch_size, lr, warmup_steps: the AdamW run.
        lr_decay: after the linear warm-up, ``constant`` or ``cosine`` (to 0 at the last step).
        loss: ``balanced``, ``balanced_epe`` or ``mse`` (the backbone's ``loss`` option).
        action_normalization: ``bounds``, ``data`` or ``none`` (see :mod:`pcflow.data.actions`).
        use_rgb: feed the backbone the frame's colours (``--no-use-rgb``: depth and the action only).
        use_xyz: also feed the backbone the camera-frame point map.
        base_channels: the U-Net's first width (None: the ``small`` world model's, 16).
        action_history: also feed the backbone this many earlier actions of the episode
            (see :mod:`pcflow.data.actions`).
        previous_flow: also feed the backbone the previous step's flow (``use_previous_flow``: the
            ground truth on true frames, its own carried flow in its rollouts).
        unroll: train on the model's own rollouts of up to this many steps (1: the true frames).
        rollout_window: also score stage 1 rolled out alone over test windows of this many steps (0: not).
        eval_every: steps between scores on the test transitions.
        max_test_transitions: score at most this many test transitions (in order).
        test_data: score on this store's test episodes instead of ``data``'s (not collected here), e.g. to
            compare stores of different sizes on the same transitions: the test split of a larger store
            collected with the same seed holds more episodes, and scores differ with them.
        seed: model initialisation and data order.
        threads: torch CPU threads (None: torch's default, one per core; 1 to run two side by side).
        cache: keep the train transitions in memory once read (220 KB each at 64x64): after the first
            epoch a step reads no files, which halves the time per step on this machine.
        block_oversample: draw the train transitions in which a block moves this many times as often
            as the others, with replacement (1: each once per epoch, in a shuffled order; data in which
            no block moves, e.g. drawer's, is always drawn so).
        mirror: mirror a random half of each training batch in the symmetry plane of the task that
            collected ``data``, when it records one (``Mirror.from_metadata``; push: ``x -> -x``, the action
            ``(-dx, dy)``; ``--no-mirror``: never).
        mirror_average: score stage 1 with mirror averaging (``FlowBackbone.set_mirror_average``: the mean
            of its flow and, reflected back, its flow on the mirrored input; training is unchanged), and
            save it so, when the data records a symmetry; the last score is also given for one pass.
        crop_size: train on square crops of this side around moving pixels
            (:class:`~pcflow.data.augment.MovingCrops`; 0: whole frames), a quarter of a step's cost at 32
            of 64, except for the last ``whole_frame_steps``, on whole frames (a network trained on crops
            alone is miscalibrated on whole frames: its GroupNorm saw crops).
        whole_frame_steps: with ``crop_size``, the steps on whole frames at the end.
        init: train on from this saved stage 1 (a ``save`` folder) instead of a new one, with a new
            warm-up and decay of ``lr`` over ``steps`` (a warm restart); its saved options (inputs,
            loss, widths, action bounds) replace the ones given here.
        out: also write the curve as JSON here.
        save: also save the trained stage 1 here (``FlowBackbone.save_pretrained``; it plans with
            ``pcflow plan --model SAVE --cost flow``).
    """
    if unroll > 1 and (block_oversample != 1.0 or crop_size):
        raise SystemExit("block_oversample and crop_size act on single transitions: with unroll > 1 pass "
                         "--block-oversample 1 --crop-size 0 (and --steps 2500, the whole-frame budget)")
    if not block_oversample > 0:
        raise SystemExit(f"block_oversample must be > 0, got {block_oversample}")
    if crop_size and not 0 <= whole_frame_steps <= steps:
        raise SystemExit(f"whole_frame_steps must lie in [0, steps={steps}], got {whole_frame_steps}: pass a "
                         "smaller --whole-frame-steps, or --crop-size 0 to train on whole frames only")
    if threads is not None:
        torch.set_num_threads(threads)
    from pcflow.data.store import is_store

    if test_data is not None and not is_store(test_data):
        raise SystemExit(f"--test-data {test_data} is not an episode store")
    if not is_store(data):
        from pcflow.jobs.collect import CollectConfig, collect

        collect(CollectConfig(out=data, task=task, episodes=episodes, steps=episode_steps, seed=0,
                              workers=collect_workers, image_size=image_size, split_fractions=(0.8, 0.1, 0.1)))
    source = open_source(data)
    test_source = source if test_data is None else open_source(test_data)
    loads = {"action_history": action_history, "previous_flow": previous_flow}
    train_set = TransitionDataset(source, "train", cache=cache, **loads)
    test_set = TransitionDataset(test_source, "test", **loads)
    test_set.index = test_set.index[:max_test_transitions]
    groups = group_maps(test_source, "test", test_set)
    test_batches = [test_set.collate([test_set[j] for j in range(i, min(i + 32, len(test_set)))])
                    for i in range(0, len(test_set), 32)]
    low, high = action_bounds(source, "train", action_normalization)

    stage1 = world_model_config("flowdreamer", "small")
    options = {**stage1.backbone_options, **({} if base_channels is None else {"base_channels": base_channels})}
    torch.manual_seed(seed)
    if init is None:
        backbone = make_backbone(stage1.backbone, stage1.backbone_preset,
                                 action_dim=int(train_set[0].actions.shape[-1]), action_low=low, action_high=high,
                                 loss=loss, use_rgb=use_rgb, use_xyz=use_xyz, action_history=action_history,
                                 use_previous_flow=previous_flow, **options)
    else:
        backbone = load_backbone(init)
        config = backbone.config
        if (config.action_history, config.use_previous_flow) != (action_history, previous_flow):
            raise ValueError(f"{init} reads action_history={config.action_history}, previous_flow="
                             f"{config.use_previous_flow}: pass the same to load its inputs")
        loss, use_rgb, use_xyz = config.loss, config.use_rgb, config.use_xyz
        options["base_channels"] = getattr(config, "base_channels", None)  # a U-Net's; None for other backbones
    rolled_out = rollout_window > 0
    if rolled_out:
        windows = WindowDataset(test_source, "test", length=rollout_window, stride=rollout_window, **loads)
        test_windows = [windows.collate([windows[j] for j in range(i, min(i + 8, len(windows)))])
                        for i in range(0, len(windows), 8)]
    metadata = source.metadata("train", source.episode_ids("train")[0])
    symmetry = Mirror.from_metadata(metadata)
    if symmetry is None and (mirror or mirror_average):
        print(f"{data} records no mirror symmetry (task {metadata.get('task')!r}; push stores collected before "
              "2026-12-22 do not record theirs: collect again): training and scoring without it")
        mirror = mirror_average = False
    if mirror_average:
        backbone.set_mirror_average(symmetry)
    if unroll > 1:
        train_windows = WindowDataset(source, "train", length=unroll, stride=1, cache=cache, **loads)
        window_loader = DataLoader(train_windows, batch_size=batch_size, shuffle=True, drop_last=True,
                                   collate_fn=train_windows.collate, generator=torch.Generator().manual_seed(seed))
        if mirror:
            window_loader = symmetry.randomly(window_loader, seed)
        # every epoch reshuffled, for as many steps as the run takes
        loader = rollout_batches(backbone, itertools.chain.from_iterable(itertools.repeat(window_loader)),
                                 torch.Generator().manual_seed(seed))
    elif block_oversample != 1.0 and (moving := blocks_moving(train_set)).any():
        print(f"a block moves in {int(moving.sum())} of {len(moving)} train transitions, drawn "
              f"{block_oversample:g}x as often")
        sampler = WeightedRandomSampler(torch.where(moving, block_oversample, 1.0).double(), len(train_set),
                                        generator=torch.Generator().manual_seed(seed))
        loader = DataLoader(train_set, batch_size=batch_size, sampler=sampler, drop_last=True,
                            collate_fn=train_set.collate)
    else:
        loader = DataLoader(train_set, batch_size=batch_size, shuffle=True, drop_last=True,
                            collate_fn=train_set.collate, generator=torch.Generator().manual_seed(seed))
    if mirror and unroll == 1:
        loader = symmetry.randomly(loader, seed)
    if crop_size:
        loader = MovingCrops(crop_size).randomly(loader, seed, crop_batches=steps - whole_frame_steps)
    print(f"stage 1 on {data}: {len(train_set)} train / {len(test_set)} test transitions"
          f"{'' if test_data is None else f' (of {test_data})'}, {steps} steps x batch "
          f"{batch_size}, lr {lr:g} (warm-up {warmup_steps}, {lr_decay}), loss {loss}, actions {action_normalization}, "
          f"use_rgb {use_rgb}, use_xyz {use_xyz}, action history {action_history}, previous flow {previous_flow}, "
          f"unroll {unroll}, mirror {mirror}, mirror average {mirror_average}, " +
          (f"{crop_size}x{crop_size} crops but the last {whole_frame_steps} steps, " if crop_size else "") +
          (f"from {init}, " if init is not None else "") +
          f"{backbone.num_parameters() / 1e6:.2f} M parameters, seed {seed}")
    if crop_size:
        print(f"(the scores before step {steps - whole_frame_steps} rate on whole frames a network that has seen only "
              "crops: its GroupNorm is calibrated to crops until the whole-frame steps)")
    rollout_column = f" {rollout_window}-step rollout / zero |" if rolled_out else ""
    print(f"| step | s | moving EPE mm (all) | / zero | pusher / zero | blocks / zero | static EPE mm |{rollout_column}")
    print("|---:|---:|---:|---:|---:|---:|---:|" + ("---:|" if rolled_out else ""))
    curve, start = [], time.perf_counter()

    def record(step: int, _losses=None) -> None:
        if step % eval_every and step != steps:
            return
        scores = score(backbone, test_batches, groups)
        row = {"step": step, "seconds": time.perf_counter() - start, **{
            f"{name}_{key}": value for name, summary in scores.items() for key, value in summary.items()}}
        if rolled_out:
            row["rollout_moving_ratio_per_step"] = [s["moving_ratio"] for s in evaluate_backbone_rollout(backbone,
                                                                                                        test_windows)]
            row["rollout_moving_ratio"] = float(np.mean(row["rollout_moving_ratio_per_step"]))
        curve.append(row)
        print(f"| {step} | {row['seconds']:.0f} | {1e3 * row['all_epe_moving_m']:.2f} | {row['all_moving_ratio']:.3f} "
              f"| {row['pusher_moving_ratio']:.3f} | {row['blocks_moving_ratio']:.3f} | "
              f"{1e3 * row['all_epe_static_m']:.3f} |" + (f" {row['rollout_moving_ratio']:.3f} |" if rolled_out else ""),
              flush=True)

    record(0)
    train_backbone(backbone, loader, steps, lr=lr, seed=seed, warmup_steps=warmup_steps, lr_decay=lr_decay, on_step=record)
    final = curve[-1]
    plain = None
    if mirror_average:  # the same weights with one pass, for the ratio the averaging makes
        backbone.set_mirror_average(None)
        plain = {f"{name}_{key}": value for name, summary in score(backbone, test_batches, groups).items()
                 for key, value in summary.items()}
        backbone.set_mirror_average(symmetry)
    result = {"options": {"data": str(data), "test_data": None if test_data is None else str(test_data),
                          "steps": steps, "batch_size": batch_size, "lr": lr,
                          "warmup_steps": warmup_steps, "lr_decay": lr_decay, "loss": loss,
                          "action_normalization": action_normalization,
                          "use_rgb": use_rgb, "use_xyz": use_xyz, "base_channels": options["base_channels"],
                          "action_history": action_history, "previous_flow": previous_flow, "unroll": unroll,
                          "rollout_window": rollout_window, "block_oversample": block_oversample, "mirror": mirror,
                          "mirror_average": mirror_average, "crop_size": crop_size,
                          "whole_frame_steps": whole_frame_steps,
                          "init": None if init is None else str(init),
                          "seed": seed,
                          "zero_flow_epe_moving_mm": 1e3 * final["all_zero_flow_epe_moving_m"]},
              "curve": curve, "final_without_mirror_average": plain}
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(result, indent=2))
    if save is not None:
        backbone.save_pretrained(save)
    if plain is not None:
        print(f"without mirror averaging (the same weights, one pass): all {plain['all_moving_ratio']:.3f}, pusher "
              f"{plain['pusher_moving_ratio']:.3f}, blocks {plain['blocks_moving_ratio']:.3f}; averaged / one pass, "
              f"blocks: {final['blocks_moving_ratio'] / plain['blocks_moving_ratio']:.3f}")
    print(f"pusher moving-point EPE / zero flow: {final['pusher_moving_ratio']:.3f}; "
          f"blocks: {final['blocks_moving_ratio']:.3f}")
    if rolled_out:
        print(f"over {rollout_window}-step rollouts of stage 1 alone: {final['rollout_moving_ratio']:.3f}")
    print(f"moving-point EPE / zero flow: {final['all_moving_ratio']:.3f}")
    return result


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
