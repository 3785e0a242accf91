"""Training world models: ``pcflow train`` (AdamW, mixed precision, logs, atomic checkpoints, exact resume, DDP).

One job, ``train``, configured by ``TrainConfig``::

    pcflow train --preset flowdreamer --data data/push --out runs/fd --steps 2000
    torchrun --nproc-per-node 2 -m pcflow train --preset flowdreamer --data data/push --out runs/fd

Determinism and resume. Everything random in a step is a function of
``(seed, step)``: the data order comes from ``StepBatchSampler`` (a seeded
permutation per epoch, indexed by step), and the diffusion noise and timesteps
of every micro-batch come from a generator seeded by ``(seed, step, global
micro-batch index)``. A checkpoint therefore needs only the step, the weights,
the optimiser and scheduler states (plus torch/numpy/python RNG states for
anything else that draws), and a resumed run continues exactly as the
uninterrupted one would.

Data parallelism. The global batch of a step is ``batch_size * world_size``
samples, cut into ``world_size * grad_accum`` micro-batches in a fixed order;
rank ``r`` takes micro-batches ``r * grad_accum ...``. So the update does not
depend on how the global batch is spread over processes: 2 processes of batch
``B`` equal 1 process of batch ``2B`` with ``grad_accum=2``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Sampler

from backbones import FLOW_LOSSES
from pcflow._checks import check_int
from pcflow._optional import require
from pcflow.data.actions import action_bounds
from pcflow.data.augment import Mirror, MovingCrops
from pcflow.data.batch import TransitionBatch
from pcflow.data.datasets import TransitionDataset, WindowBatch, WindowDataset, open_source
from pcflow.errors import CheckpointError, DiskFullError, OutputFolderError, PcflowError, file_message
from pcflow.io import (
    atomic_write_bytes,
    check_output_dir,
    check_sha256,
    disk_full_message,
    is_disk_full,
    load_safetensors,
    read_json,
    save_safetensors,
)
from pcflow.locks import folder_entries, writer_lock
from pcflow.models.variants import VariantName, get_variant
from pcflow.optim import LR_DECAYS, adamw, lr_schedule
from pcflow.progress import progress_bar
from pcflow.signals import StopRequest, stop_requests
from pcflow.training.checkpoints import (
    CHECKPOINT_FILES,
    CHECKPOINTS,
    LATEST,
    MODEL_DIR,
    STATE_JSON,
    STATE_TENSORS,
    latest_checkpoint,
)
from pcflow.training.recipe import RecipeName, recipe

__all__ = ["TrainConfig", "StepBatchSampler", "TrainResult", "train", "micro_batch_seed"]

LOG_CSV = "log.csv"
RUN_CONFIG = "config.json"
#: entries of a run's config.json that mark a folder as a pcflow training run
_RUN_KEYS = frozenset({"data", "out", "preset", "size", "steps", "batch_size", "seed"})
#: the fix for a damaged checkpoint
_CHECKPOINT_FIX = ("the checkpoint is damaged: delete this step_* folder to resume from the one before it "
                   "(or re-copy the run)")


#: recipe options whose value depends on the data (``TrainConfig.for_data``)
_DATA_DEPENDENT = ("mirror", "mirror_average", "stage1_unroll", "action_history")

#: Options that name files: a relative and an absolute spelling of one path are the same option.
_PATH_OPTIONS = ("data", "pretrained_path")


@dataclass
class TrainConfig:
    """Options of ``train`` (``pcflow train --help``).

    Options marked *(recipe)* default to None, which ``recipe`` fills in (the value for stage 1
    alone or for the world model: ``pcflow.training.recipe``); giving one sets it. The recipe's
    ``mirror``, ``mirror_average``, ``stage1_unroll`` and ``action_history`` depend on the data: they
    stay None until ``for_data`` (which ``train`` calls) fills them in.

    Attributes:
        data: an episode store or a paper-format folder (its train split is used).
        out: run folder: ``log.csv``, ``config.json``, ``checkpoints/``, ``model/`` (final weights).
        recipe: where the options left unset come from: ``pcflow`` (what measured best here) or ``paper``
            (the FlowDreamer paper's set-up).
        stage1_only: train the preset's stage 1 alone on flow (its ``model/`` is a backbone folder, for
            ``pcflow plan --model OUT --cost flow`` and ``pcflow eval``) instead of the world model.
        preset: world-model variant (a name in ``pcflow.models.variants.VARIANTS``); with
            ``stage1_only``, whose stage 1 (``flowdreamer``: the 2-D U-Net, ``minknet``: MinkUNet34B).
        size: model size (``tiny`` for tests, ``small`` the CPU default, ``sd21`` with ``pretrained_path``).
        pretrained_path: a local Stable Diffusion 2.1 diffusers folder (``size=sd21``).
        steps: optimiser steps *(recipe)*; the paper: 60k.
        batch_size: samples per process per step *(recipe)*; the paper: 16 per GPU.
        grad_accum: micro-batches per process per step (``batch_size`` must divide by it).
        lr: AdamW learning rate *(recipe)*; the paper: 1e-4.
        weight_decay: AdamW weight decay.
        warmup_steps: linear warm-up steps *(recipe)*; the paper: none.
        lr_decay: the rate after the warm-up: ``constant`` (the paper) or ``cosine`` (to 0 at ``steps``)
            *(recipe)*.
        grad_clip_norm: global gradient-norm clip (0: none).
        alpha: weight of the flow loss in ``L_diff + alpha L_flow``.
        flow_loss: stage 1's loss *(recipe)*: ``balanced`` (the squared error of moving and static
            points averaged separately; leaves the zero-flow plateau much sooner),
            ``balanced_epe`` (the same with the end-point error) or ``mse`` (the paper).
        action_normalization: how actions are mapped to ``[-1, 1]`` inside the model *(recipe)*:
            ``bounds`` (the task's bounds recorded in the data, else the training
            actions' min/max), ``data`` (training min/max) or ``none`` (raw, the
            official code). The bounds are saved with the model.
        action_history: the earlier actions both stages also see (0: the paper) *(recipe: 1 for
            robosuite-push, whose arm's velocity carries over between steps, else 0;*
            ``pcflow.data.actions``).
        context_noise_max: context-frame noise augmentation of stage 2 (the
            largest noise level on the context latent; 0: off, the paper). Keeps
            autoregressive rollouts from drifting (docs/world_model.md).
        context_noise_sample: the fixed context-noise level when sampling.
        warped_context: stage 2 also reads frame t's colours carried along the flow it is given, and
            diffuses the change from that warped frame (``GeneratorConfig.warped_context``; variants with
            flow only; off: the paper, flow enters through ``c_t`` alone).
        stage1_steps: SepTrain's flow-only steps before the diffusion stage (0: same as ``steps``).
        stage1_rgb: stage 1 reads the frame's colours (the paper). ``--no-stage1-rgb`` predicts flow from
            depth and the action alone, so stage 2's predicted RGB cannot mislead it in a rollout (on push
            it is still the worse world model: docs/notes/2026-12-18-stage1-in-a-rollout.md, "A stage 1 that reads
            no colours").
        stage1_xyz: the 2-D U-Net also reads the camera-frame xyz point map *(recipe)* (MinkUNet34B
            always does: there it changes nothing).
        stage1_rgb_noise: colour-noise augmentation of stage 1's input in training (the largest noise
            standard deviation, RGB in [0, 1]; 0: off, the paper), so that it does not need colours as
            clean as the true frames' (``BackboneConfig.rgb_noise_max``; ignored with ``--no-stage1-rgb``).
        stage1_previous_flow: stage 1 also reads the previous step's flow on frame t's pixels *(recipe)*
            (``BackboneConfig.use_previous_flow``: the ground truth in training, its own carried flow in a
            rollout), for bodies that keep moving after a push (the drawer). Off: the paper.
        stage1_unroll: ``K`` > 1 also trains stage 1 on its own rollouts *(recipe)*: each batch is of
            ``K``-step windows, a step ``k < K`` is drawn, and stage 1's loss is the mean of its loss on
            true frame ``k`` and on its own ``k``-step rollout (``WorldModel.training_step``). 1: teacher
            forcing only (the paper). A world model saved so rolls out the way it was trained for, with
            ``carry_stage1_colors`` on (``pcflow eval --carry-stage1-colors False`` turns it off). The
            recipe's, for a world model: 4, or the longest train episode's steps where shorter.
        mirror: mirror each training item with probability 1/2 in the symmetry plane of the task that
            collected ``data`` (recorded in its episodes: ``Mirror.from_metadata``; push: ``x -> -x``, the action
            ``(-dx, dy)``), for both stages (``pcflow.data.augment``) *(recipe: for stage 1 alone,
            where the data records a symmetry)*. Off: the paper. ``--mirror`` is refused for data without a symmetry.
        mirror_average: stage 1 predicts the mean of its flow on the frame and, reflected back, on the
            frame's mirror image in eval mode (``BackboneConfig.mirror_normal``: exactly equivariant, two
            passes; training runs one), saved with the model *(recipe: for stage 1 alone, where the data
            records a symmetry)*. Off: the paper.
        object_oversample: draw the training items in which an object (a body other than the effector,
            ``pcflow.data.bodies``) moves this many times as often as the others, with replacement
            (1: each item once per epoch) *(recipe)*. Data without recorded body poses, or in which no
            object moves, is drawn uniformly.
        crop_size: train stage 1 alone on square crops of this side around moving pixels
            (``MovingCrops``; 0: whole frames) except for the last
            ``whole_frame_steps``, on whole frames (GroupNorm calibrated on crops alone is off on whole
            frames) *(recipe)*. With ``stage1_only`` and ``stage1_unroll`` 1 only.
        whole_frame_steps: with ``crop_size``, the steps on whole frames at the end *(recipe)*.
        seed: model initialisation, data order, diffusion noise, crops and which items are mirrored.
        precision: ``auto`` = bf16 autocast on CUDA, fp32 elsewhere.
        device: ``auto`` = the local CUDA device of the rank if there is one, else CPU.
        threads: CPU threads of torch's intra-op pool (0: torch's default). On a busy or shared
            CPU, 1 thread per process avoids oversubscription (measured here: 10x faster).
        num_workers: data-loader worker processes.
        cache_data: keep the training samples in memory once read (``WindowDataset``'s
            ``cache``; about 220 KB per 64x64 transition, per worker process), so later epochs read no files
            (halves a 64x64 stage-1 step here). None: when the train split takes under 2 GiB so.
        log_every: steps between log rows.
        checkpoint_every: steps between checkpoints (the last step is always saved).
        keep_checkpoints: how many recent checkpoints to keep.
        resume: continue from ``out/checkpoints/latest`` when it exists.
        max_steps_this_run: stop (with a checkpoint) after this many steps of this invocation,
            e.g. to fit a job's time limit; 0: no limit.
        time_budget_s: stop (with a checkpoint) once this invocation has trained this many
            seconds, e.g. to compare variants at equal wall-clock; 0: no limit. The run is then
            unfinished: ``pcflow eval`` reads its latest checkpoint, re-running resumes it.
        progress: show a progress bar (rank 0); where the output is not a terminal (a log file, a
            scheduler), also one line of every ``log_every`` row's metrics.
        tensorboard: also log to TensorBoard under ``out/tensorboard`` (opt in; needs
            ``pcflow[tensorboard]``, and a run that asks for it without it is refused at start).
    """

    data: Path = Path("data/push")
    out: Path = Path("runs/flowdreamer")
    recipe: RecipeName = "pcflow"
    stage1_only: bool = False
    preset: VariantName = "flowdreamer"
    size: Literal["tiny", "small", "sd21"] = "small"
    pretrained_path: Path | None = None
    steps: int | None = None
    batch_size: int | None = None
    grad_accum: int = 1
    lr: float | None = None
    weight_decay: float = 1e-2
    warmup_steps: int | None = None
    lr_decay: Literal["constant", "cosine"] | None = None
    grad_clip_norm: float = 1.0
    alpha: float = 1.0
    flow_loss: Literal["balanced", "balanced_epe", "mse"] | None = None
    action_normalization: Literal["bounds", "data", "none"] | None = None
    action_history: int | None = None
    context_noise_max: float = 0.0
    context_noise_sample: float = 0.0
    warped_context: bool = False
    stage1_steps: int = 0
    stage1_rgb: bool = True
    stage1_xyz: bool | None = None
    stage1_rgb_noise: float = 0.0
    stage1_previous_flow: bool | None = None
    stage1_unroll: int | None = None
    mirror: bool | None = None
    mirror_average: bool | None = None
    object_oversample: float | None = None
    crop_size: int | None = None
    whole_frame_steps: int | None = None
    seed: int = 0
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    device: str = "auto"
    threads: int = 0
    num_workers: int = 0
    cache_data: bool | None = None
    log_every: int = 10
    checkpoint_every: int = 100
    keep_checkpoints: int = 2
    resume: bool = True
    max_steps_this_run: int = 0
    time_budget_s: float = 0.0
    progress: bool = True
    tensorboard: bool = False

    def __post_init__(self) -> None:
        self.data, self.out = Path(self.data), Path(self.out)
        variant = get_variant(self.preset)
        defaults, off = recipe(self.recipe, self.stage1_only), recipe("paper", self.stage1_only)
        # a recipe's stage-1 options where the variant has no stage 1 for them: off, as the paper's
        usable = {"stage1_unroll": self.stage1_only or variant.joint, "stage1_xyz": variant.has_backbone,
                  "stage1_previous_flow": variant.has_backbone, "mirror_average": variant.has_backbone}
        unset = {option.name for option in dataclasses.fields(defaults) if getattr(self, option.name) is None}
        for name in unset:
            if not usable.get(name, True):
                setattr(self, name, getattr(off, name))
            elif name not in _DATA_DEPENDENT:  # what depends on the data stays None until for_data()
                setattr(self, name, getattr(defaults, name))
        # a recipe's warm-up and whole-frame steps are spans of its own budget: a run too short for them (a
        # cosine decay must start after the warm-up) gets a fifth and a quarter of its steps instead
        if isinstance(self.steps, int):
            if "warmup_steps" in unset and self.lr_decay == "cosine" and self.warmup_steps >= self.steps:
                self.warmup_steps = self.steps // 5
            if "whole_frame_steps" in unset and self.whole_frame_steps > self.steps:
                self.whole_frame_steps = self.steps // 4
        if self.stage1_only and not variant.has_backbone:
            raise ValueError(f"stage1_only trains a world model's stage 1 alone; the {self.preset} preset has none: "
                             "pass --preset flowdreamer (the 2-D U-Net) or minknet (MinkUNet34B)")
        self.crop_size = check_int("crop_size", self.crop_size, minimum=0)
        self.whole_frame_steps = check_int("whole_frame_steps", self.whole_frame_steps, minimum=0)
        if self.crop_size and not self.stage1_only:
            raise ValueError("crop_size trains stage 1 alone on crops (stage 2's latent of a crop would be a few "
                             "pixels): pass --crop-size 0 for a world model, or --stage1-only")
        if self.crop_size and (defaults.stage1_unroll if self.stage1_unroll is None else self.stage1_unroll) > 1:
            raise ValueError("crop_size crops single transitions, stage1_unroll trains on windows: pass "
                             "--crop-size 0 with --stage1-unroll > 1")
        if self.crop_size and self.whole_frame_steps > self.steps:
            raise ValueError(f"whole_frame_steps ({self.whole_frame_steps}) must be <= steps ({self.steps}): "
                             "pass a smaller --whole-frame-steps, or --crop-size 0 to train on whole frames only")
        if not (self.object_oversample > 0 and math.isfinite(self.object_oversample)):
            raise ValueError(f"object_oversample must be a finite number > 0, got {self.object_oversample!r}")
        if self.mirror_average and not variant.has_backbone:
            raise ValueError(f"mirror_average averages stage 1's flow; the {self.preset} preset has none: leave it off")
        for name in ("steps", "batch_size", "grad_accum", "log_every", "checkpoint_every", "keep_checkpoints"):
            setattr(self, name, check_int(name, getattr(self, name)))
        if self.action_history is not None:
            self.action_history = check_int("action_history", self.action_history, minimum=0)
        if self.stage1_unroll is not None:
            self.stage1_unroll = check_int("stage1_unroll", self.stage1_unroll)
        if self.stage1_unroll is not None and self.stage1_unroll > 1 and not (self.stage1_only or variant.joint):
            raise ValueError(f"stage1_unroll trains a jointly trained stage 1 on its own rollouts; the {self.preset} "
                             "preset has none: leave it 1")
        if self.stage1_previous_flow and not variant.has_backbone:
            raise ValueError(f"stage1_previous_flow is an input of stage 1; the {self.preset} preset has none: "
                             "leave it off")
        if self.warped_context and not variant.uses_flow:
            raise ValueError(f"warped_context warps frame t by the flow; the {self.preset} preset has no flow: "
                             "leave it off")
        if self.batch_size % self.grad_accum:
            raise ValueError(f"batch_size ({self.batch_size}) must be divisible by grad_accum ({self.grad_accum})")
        if self.lr <= 0 or self.weight_decay < 0 or self.grad_clip_norm < 0 or self.warmup_steps < 0:
            raise ValueError("lr must be > 0 and weight_decay, grad_clip_norm, warmup_steps >= 0")
        if self.lr_decay not in LR_DECAYS:
            raise ValueError(f"lr_decay must be one of {LR_DECAYS}, got {self.lr_decay!r}")
        if self.flow_loss not in FLOW_LOSSES:
            raise ValueError(f"flow_loss must be one of {FLOW_LOSSES}, got {self.flow_loss!r}")
        if not self.time_budget_s >= 0:
            raise ValueError(f"time_budget_s must be >= 0 (0: no limit), got {self.time_budget_s!r}")

    def for_data(self, source) -> TrainConfig:
        """This config with the options the recipe leaves to the data filled in from ``source``'s train
        episodes: the recipe's values for the task they record (``TASK_CHANGES``),
        ``mirror`` and ``mirror_average`` on only where they record a symmetry, ``stage1_unroll`` no longer
        than the longest episode.
        ``train`` runs, records and resumes the config this returns."""
        unset = [name for name in _DATA_DEPENDENT if getattr(self, name) is None]
        if not unset:
            return self
        train_ids = source.episode_ids("train")
        metadata = source.metadata("train", train_ids[0]) if train_ids else {}
        symmetry = Mirror.from_metadata(metadata)
        defaults = recipe(self.recipe, self.stage1_only, metadata.get("task"))
        longest = max((source.num_steps("train", e) for e in train_ids), default=defaults.stage1_unroll)
        filled = {"mirror": defaults.mirror and symmetry is not None,
                  "mirror_average": defaults.mirror_average and symmetry is not None,
                  "stage1_unroll": max(1, min(defaults.stage1_unroll, longest)),
                  "action_history": defaults.action_history}
        return dataclasses.replace(self, **{name: filled[name] for name in unset})

    def to_dict(self) -> dict[str, Any]:
        """JSON-able options; file options as absolute paths, so a run can be resumed from any directory."""
        return _resolve_paths({k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()})


def _resolve_paths(options: dict) -> dict:
    """``options`` with the file options as absolute paths (relative ones resolved against the cwd)."""
    return {k: str(Path(v).resolve()) if k in _PATH_OPTIONS and v is not None else v for k, v in options.items()}


@dataclass
class TrainResult:
    """What ``train`` returns (rank 0 has the paths; every rank the same step).

    Attributes:
        out: the run folder.
        model_dir: final weights (``WorldModel.from_pretrained``), written when the run reached ``steps``.
        step: optimiser steps done in total.
        history: per-step losses of this invocation (rank-0 view, averaged over ranks).
        samples_per_second: global training throughput of this invocation (excluding start-up).
        finished: whether ``step == steps``.
        interrupted: the signal (SIGINT, SIGTERM) that stopped the run early with a checkpoint, else None.
    """

    out: Path
    model_dir: Path | None
    step: int
    history: list[dict[str, float]] = field(default_factory=list)
    samples_per_second: float = 0.0
    finished: bool = False
    interrupted: int | None = None


def micro_batch_seed(seed: int, step: int, micro_batch: int) -> int:
    """The seed of the diffusion noise of one micro-batch: a fixed mix of its three integers."""
    return (int(seed) * 1_000_003 + int(step) * 10_007 + int(micro_batch)) % (2**63 - 1)


class StepBatchSampler(Sampler[list[int]]):
    """This rank's sample indices for every step from ``start_step``: the data order as a function of the step.

    Epoch ``e`` is a permutation of the ``n`` samples drawn from a generator
    seeded with ``(seed, e)``; step ``s`` takes global batch ``s mod
    batches_per_epoch`` of epoch ``s // batches_per_epoch`` (the tail that does
    not fill a global batch is dropped), and rank ``r`` its slice ``r * B ...
    (r + 1) * B``. Resuming at step ``s`` continues exactly where the run was. With ``weights``
    ``(n,)``, an epoch is ``n`` draws with replacement, item ``i`` drawn with probability proportional
    to ``weights[i]`` (``object_oversample``), from the same generator.
    """

    def __init__(self, n: int, batch_size: int, seed: int, start_step: int, end_step: int, rank: int = 0,
                 world_size: int = 1, weights: torch.Tensor | None = None) -> None:
        self.n, self.batch_size, self.seed = n, batch_size, seed
        if weights is not None and (weights.shape != (n,) or not bool((weights >= 0).all()) or not weights.sum() > 0):
            raise ValueError(f"weights must be ({n},) non-negative numbers with a positive sum")
        self.weights = None if weights is None else weights.double()
        self.start_step, self.end_step, self.rank, self.world_size = start_step, end_step, rank, world_size
        self.global_batch = batch_size * world_size
        if n < self.global_batch:
            raise ValueError(f"the data set has {n} samples, fewer than one global batch "
                             f"({batch_size} x {world_size} processes)")
        self.batches_per_epoch = n // self.global_batch

    def __len__(self) -> int:
        return max(0, self.end_step - self.start_step)

    def indices(self, step: int) -> list[int]:
        epoch, k = divmod(step, self.batches_per_epoch)
        generator = torch.Generator().manual_seed(self.seed * 7919 + epoch)
        if self.weights is None:
            order = torch.randperm(self.n, generator=generator)
        else:  # an epoch of n draws with replacement, item i with probability weights[i] / sum
            order = torch.multinomial(self.weights, self.n, replacement=True, generator=generator)
        begin = k * self.global_batch + self.rank * self.batch_size
        return order[begin:begin + self.batch_size].tolist()

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start_step, self.end_step):
            yield self.indices(step)


# ------------------------------------------------------------------ distributed
def _distributed() -> tuple[int, int, int]:
    """``(rank, world_size, local_rank)``, initialising the process group under torchrun."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size == 1:
        return 0, 1, 0
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
    return dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0"))


def _device(config: TrainConfig, local_rank: int) -> torch.device:
    if config.device != "auto":
        return torch.device(config.device)
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def _autocast(precision: str, device: torch.device):
    """bf16 autocast on CUDA (``auto`` or ``bf16``); fp32 on CPU, where bf16 is slow and hurts accuracy."""
    if precision == "bf16" or (precision == "auto" and device.type == "cuda"):
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return nullcontext()


class _StepModule(nn.Module):
    """``forward(batch, generator) -> losses``: DDP hooks its gradient reduction on ``forward``."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: TransitionBatch, generator: torch.Generator) -> dict[str, torch.Tensor]:
        return self.model.training_step(batch, generator=generator)


# ------------------------------------------------------------------ checkpoints
def _optimizer_to_tensors(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    """Split an optimiser ``state_dict`` into safetensors-able tensors and a JSON-able rest."""
    tensors, plain = {}, {"param_groups": state["param_groups"], "state": {}}
    for index, values in state["state"].items():
        plain["state"][str(index)] = []
        for name, value in values.items():
            if torch.is_tensor(value):
                tensors[f"optimizer.{index}.{name}"] = value.detach().cpu().contiguous()
                plain["state"][str(index)].append(name)
    return tensors, plain


def _optimizer_from_tensors(tensors: dict[str, torch.Tensor], plain: dict) -> dict:
    state = {int(index): {name: tensors[f"optimizer.{index}.{name}"] for name in names}
             for index, names in plain["state"].items()}
    return {"state": state, "param_groups": plain["param_groups"]}


def _save_checkpoint(out: Path, step: int, model, optimizer, scheduler, config: TrainConfig, keep: int,
                     trained_on: dict | None = None) -> Path:
    """Write ``checkpoints/step_{step:08d}`` atomically (a temp folder renamed), then point ``latest`` at it."""
    root = out / CHECKPOINTS
    name = f"step_{step:08d}"
    tmp = root / f".{name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    model.save_pretrained(tmp / MODEL_DIR, trained_on)
    tensors, plain = _optimizer_to_tensors(optimizer.state_dict())
    tensors["rng.torch"] = torch.get_rng_state()
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    tensors_sha256 = save_safetensors(tensors, tmp / STATE_TENSORS)
    np_state = np.random.get_state()
    py_state = random.getstate()
    document = {
        "step": step, "config": config.to_dict(), "optimizer": plain, "scheduler": scheduler.state_dict(),
        "rng": {"numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
                "python": [py_state[0], list(py_state[1]), py_state[2]]},
        "tensors_sha256": tensors_sha256,
    }
    atomic_write_bytes(tmp / STATE_JSON, json.dumps(document).encode())
    final = root / name
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    atomic_write_bytes(root / LATEST, name.encode())
    for old in sorted(p for p in root.glob("step_*") if p.is_dir())[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


#: Options that may change between an interrupted run and its resumption.
_RESUME_MAY_CHANGE = {"out", "recipe",
                      "steps", "max_steps_this_run", "time_budget_s", "progress", "tensorboard", "threads", "num_workers",
                      "cache_data", "log_every", "checkpoint_every", "keep_checkpoints", "resume", "device"}

#: Options a finished run may be asked for with other values and still be the run that was asked for
#: (its length and time budget are what it learnt from, so they are compared).
REUSE_MAY_CHANGE = _RESUME_MAY_CHANGE - {"steps", "time_budget_s"}

#: What runs recorded before these options existed did (they resume with them).
_OPTIONS_BEFORE_THEY_EXISTED = {"flow_loss": "mse", "action_normalization": "none", "context_noise_max": 0.0,
                                "context_noise_sample": 0.0, "lr_decay": "constant", "action_history": 0,
                                "stage1_rgb": True, "stage1_xyz": False, "stage1_rgb_noise": 0.0,
                                "stage1_unroll": 1, "warped_context": False, "stage1_previous_flow": False,
                                "mirror": False, "stage1_only": False, "mirror_average": False,
                                "object_oversample": 1.0, "crop_size": 0, "whole_frame_steps": 0}


def config_changes(recorded: dict, current: dict, ignore: set[str] = frozenset()) -> str:
    """The entries of ``current`` that differ from ``recorded``, nested dicts flattened to dotted keys and
    ``ignore`` left out, as ``"lr: 0.001 -> 0.002, generator.unet.attention_head_dim: 32 -> [1, 2, 4]"``
    ("" when none do). Both are compared as JSON (tuples as lists)."""
    def flat(document: dict, prefix: str = "") -> dict:
        out = {}
        for key, value in document.items():
            if isinstance(value, dict) and value:
                out.update(flat(value, f"{prefix}{key}."))
            else:
                out[prefix + key] = value
        return out

    old, new = (flat(json.loads(json.dumps(d, default=str))) for d in (recorded, current))
    changed = sorted(k for k in set(old) | set(new) if k not in ignore and old.get(k) != new.get(k))
    return ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in changed)


def changed_options(saved: dict, config: TrainConfig, may_change: set[str]) -> str:
    """The options of ``config`` that differ from a run's recorded ``saved`` ones, outside ``may_change``, as
    ``"lr: 0.001 -> 0.002, ..."`` ("" when none do)."""
    # runs recorded before paths were stored absolute, or before an option existed
    return config_changes({**_OPTIONS_BEFORE_THEY_EXISTED, **_resolve_paths(saved)}, config.to_dict(), may_change)


def model_changes(model_dir: Path, config: TrainConfig) -> str:
    """How the world model saved in ``model_dir`` (a run's ``model/`` or a checkpoint's) differs from the one
    ``config`` builds with this version of pcflow ("" when it does not): a changed default changes a run as
    much as a changed option does."""
    saved = _model_class(config).from_pretrained(model_dir)
    with torch.random.fork_rng(devices=[]):  # building seeds the initial weights: leave the caller's stream alone
        model = _build_model(config, open_source(config.data), saved.config.action_dim)
    return config_changes(saved.architecture(), model.architecture())


def _check_resumable(saved: dict, config, checkpoint: Path) -> None:
    """Refuse to resume with options that would make the run differ from an uninterrupted one."""
    # a cosine decay ends at ``steps``: a different total would change every remaining learning rate
    details = changed_options(saved, config, _RESUME_MAY_CHANGE - ({"steps"} if config.lr_decay == "cosine" else set()))
    if details:
        raise ValueError(f"cannot resume {checkpoint} with different options ({details}); "
                         "use the original options or a new --out")


def _load_checkpoint(path: Path, model, optimizer, scheduler) -> int:
    """Restore weights, optimiser, scheduler and RNG states from ``path`` into ``model`` (a world model or
    stage 1 alone, as the run trains); returns its step.

    A damaged or foreign file raises ``CheckpointError`` naming it.
    """
    document = read_json(path / STATE_JSON, _CHECKPOINT_FIX, keys=("step", "optimizer", "scheduler", "rng"),
                         error=CheckpointError)
    saved = type(model).from_pretrained(path / MODEL_DIR)
    bounds = (saved.config.action_low, saved.config.action_high)
    if bounds != (model.config.action_low, model.config.action_high):
        raise CheckpointError(file_message(
            path / MODEL_DIR, f"was trained with action bounds {bounds}, but the data now gives "
            f"{(model.config.action_low, model.config.action_high)} (did the training split change?)",
            "resume on the data the run started with, or start a new --out"), path / MODEL_DIR)
    details = config_changes(saved.architecture(), model.architecture())
    if details:
        raise CheckpointError(file_message(
            path / MODEL_DIR, f"holds another model than this version of pcflow builds from the run's options "
            f"({details})", "finish the run with the pcflow version that started it, or start a new --out"),
            path / MODEL_DIR)
    model.load_weights(saved.state_dict(), source=str(path / MODEL_DIR))
    tensors = load_safetensors(path / STATE_TENSORS, _CHECKPOINT_FIX, error=CheckpointError)
    check_sha256(path / STATE_TENSORS, document.get("tensors_sha256"), _CHECKPOINT_FIX, CheckpointError)
    try:
        optimizer.load_state_dict(_optimizer_from_tensors(tensors, document["optimizer"]))
        scheduler.load_state_dict(document["scheduler"])
        torch.set_rng_state(tensors["rng.torch"])
        if torch.cuda.is_available():
            keys = sorted((k for k in tensors if k.startswith("rng.cuda.")), key=lambda k: int(k.rsplit(".", 1)[1]))
            states = [tensors[k] for k in keys]
            if len(states) == torch.cuda.device_count():
                torch.cuda.set_rng_state_all(states)
        kind, keys, pos, has_gauss, gauss = document["rng"]["numpy"]
        np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))
        version, internal, gauss_next = document["rng"]["python"]
        random.setstate((version, tuple(internal), gauss_next))
        return check_int("step", document["step"], 0)
    except (KeyError, ValueError, TypeError, IndexError, RuntimeError) as e:
        raise CheckpointError(file_message(path, f"holds a trainer state this run cannot restore "
                                                 f"({type(e).__name__}: {e})", _CHECKPOINT_FIX), path) from e


def _check_run_folder(out: Path) -> None:
    """``out`` must be new, empty, or a pcflow training run (its config.json says so): train writes config.json,
    log.csv, checkpoints/ and model/ there and must not overwrite anyone else's files."""
    check_output_dir(out)
    if not out.is_dir() or not folder_entries(out):
        return
    config_path = out / RUN_CONFIG
    if config_path.is_file():
        try:
            document = read_json(config_path, "")
        except PcflowError:
            what = f"its {RUN_CONFIG} is not a readable JSON object"
        else:
            if _RUN_KEYS <= set(document):
                return
            what = f"its {RUN_CONFIG} is not a pcflow train config (no {sorted(_RUN_KEYS - set(document))})"
    else:
        what = f"it has no {RUN_CONFIG} of a pcflow run"
    entries = [p.name for p in folder_entries(out)]
    listing = ", ".join(entries[:8]) + (f" and {len(entries) - 8} more" if len(entries) > 8 else "")
    raise OutputFolderError(f"--out {out} is a folder that is not a pcflow training run ({what}; it holds {listing}): "
                            f"pcflow train would overwrite its {RUN_CONFIG} and {LOG_CSV}, so it refuses: pass a new or "
                            "empty --out folder", out)


def _check_resume_state(out: Path, config: TrainConfig) -> Path | None:
    """The checkpoint this run resumes from (None: a fresh run), after checking that resuming (or starting
    afresh) cannot mix or overwrite runs. Reads only JSON."""
    checkpoint = latest_checkpoint(out)
    has_steps = (out / CHECKPOINTS).is_dir() and any(p.is_dir() for p in (out / CHECKPOINTS).glob("step_*"))
    if not config.resume:
        if checkpoint is not None or has_steps or (out / MODEL_DIR).exists():
            raise ValueError(f"{out} already holds a run; pass a new --out (or resume it) instead of overwriting it")
        return None
    if checkpoint is None:
        if has_steps:
            raise CheckpointError(f"{out / CHECKPOINTS} holds no complete checkpoint (each needs "
                                  f"{list(CHECKPOINT_FILES)}), so the run cannot be resumed: re-copy the run, or move "
                                  f"{out / CHECKPOINTS} away to start it afresh", out / CHECKPOINTS)
        if (out / MODEL_DIR).exists():
            raise OutputFolderError(f"{out} holds a trained {MODEL_DIR}/ but no checkpoint to resume from, so training "
                                    f"would overwrite it: pass a new --out", out)
        return None
    state = read_json(checkpoint / STATE_JSON, _CHECKPOINT_FIX, keys=("step", "config"), error=CheckpointError)
    try:
        step = check_int("step", state["step"], 0)
    except ValueError as e:
        raise CheckpointError(file_message(checkpoint / STATE_JSON, f"is invalid ({e})", _CHECKPOINT_FIX)) from e
    if not isinstance(state["config"], dict):
        raise CheckpointError(file_message(checkpoint / STATE_JSON, "is invalid: its 'config' is not an object",
                                           _CHECKPOINT_FIX))
    _check_resumable(state["config"], config, checkpoint)
    if config.steps < step:
        raise PcflowError(f"cannot resume {checkpoint}: the checkpoint is at step {step}, past --steps {config.steps}; "
                          f"pass --steps >= {step} to continue this run, or a new --out for a shorter run", checkpoint)
    return checkpoint


# ------------------------------------------------------------------ logging
class _Logger:
    """CSV rows (and TensorBoard scalars when installed), rank 0 only; a resumed run drops rows past its step."""

    FIELDS = ("step", "loss", "diffusion", "flow", "flow_epe_moving_mm", "zero_flow_epe_moving_mm", "lr",
              "samples_per_s", "elapsed_s")

    def __init__(self, out: Path, start_step: int, tensorboard: bool, echo: bool = False) -> None:
        self.path = out / LOG_CSV
        rows = []
        if self.path.is_file() and start_step > 0:
            with self.path.open() as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= start_step]
        text = ",".join(self.FIELDS) + "\n" + "".join(",".join(r.get(k, "") for k in self.FIELDS) + "\n" for r in rows)
        atomic_write_bytes(self.path, text.encode())
        self.file = self.path.open("a")
        self.echo = echo
        self.writer = None
        if tensorboard:
            require("tensorboard")
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(out / "tensorboard"), purge_step=start_step + 1)

    def log(self, row: dict[str, float]) -> None:
        self.file.write(",".join("" if row.get(k) is None else f"{row[k]:.6g}" for k in self.FIELDS) + "\n")
        self.file.flush()
        if self.echo:  # a log file gets the metrics a terminal's bar shows
            print(f"train step {int(row['step'])}: " + ", ".join(f"{k} {row[k]:.4g}" for k in self.FIELDS[1:]
                                                                 if row.get(k) is not None), file=sys.stderr,
                  flush=True)
        if self.writer is not None:
            for key, value in row.items():
                if key != "step" and value is not None:
                    self.writer.add_scalar(f"train/{key}", value, int(row["step"]))

    def close(self) -> None:
        self.file.close()
        if self.writer is not None:
            self.writer.close()


# ------------------------------------------------------------------ the job
def _build_model(config: TrainConfig, source, action_dim: int):
    """The model ``config`` trains, freshly initialised from ``config.seed``: a ``WorldModel``,
    or with ``stage1_only`` its stage 1 alone (``Stage1Model``)."""
    from pcflow.models import Stage1Model, WorldModel, world_model_config

    config = config.for_data(source)
    low, high = action_bounds(source, "train", config.action_normalization)
    wm_config = world_model_config(config.preset, size=config.size, action_dim=action_dim,
                                   pretrained_path=None if config.pretrained_path is None else str(config.pretrained_path),
                                   alpha=config.alpha, action_low=low, action_high=high,
                                   action_history=config.action_history,
                                   generator={"context_noise_max": config.context_noise_max,
                                              "context_noise_sample": config.context_noise_sample,
                                              "warped_context": config.warped_context})
    if wm_config.backbone is not None:
        wm_config.backbone_options.update(loss=config.flow_loss, use_rgb=config.stage1_rgb,
                                          rgb_noise_max=config.stage1_rgb_noise,
                                          use_previous_flow=config.stage1_previous_flow)
        if wm_config.backbone == "unet2d":
            wm_config.backbone_options["use_xyz"] = config.stage1_xyz
        averaged = _mirrors(config, source)[1]
        if averaged is not None:
            wm_config.backbone_options.update(mirror_normal=averaged.world_normal,
                                              mirror_action_signs=averaged.action_signs)
        # the model rolls out the way its stage 1 was trained to
        wm_config.carry_stage1_colors = config.stage1_unroll > 1
    torch.manual_seed(config.seed)  # identical initial weights on every rank and every fresh run
    return Stage1Model(wm_config.build_backbone()) if config.stage1_only else WorldModel(wm_config)


def _model_class(config: TrainConfig):
    """The class of the model a run of ``config`` saves (its ``from_pretrained`` reads the run's folders)."""
    from pcflow.models import Stage1Model, WorldModel

    return Stage1Model if config.stage1_only else WorldModel


def _mirrors(config: TrainConfig, source) -> tuple[Mirror | None, Mirror | None]:
    """The reflections of ``(mirror, mirror_average)`` of a config ``for_data`` filled in:
    the symmetry the data's task records where an option is on, None where it is off. An option on for
    data without a symmetry is refused."""
    if not (config.mirror or config.mirror_average):
        return None, None
    metadata = source.metadata("train", source.episode_ids("train")[0])
    symmetry = Mirror.from_metadata(metadata)
    if symmetry is None:
        option = "mirror" if config.mirror else "mirror_average"
        raise PcflowError(f"--{option.replace('_', '-')}: {config.data} records no mirror symmetry (task "
                          f"{metadata.get('task')!r}; push has one, and stores collected before 2026-12-22 do "
                          "not record it: collect again, the episodes are the same): drop the option", config.data)
    return (symmetry if config.mirror else None), (symmetry if config.mirror_average else None)


def _sample_weights(config: TrainConfig, dataset, rank: int) -> torch.Tensor | None:
    """``(N,)`` the training items' draw weights for ``object_oversample`` (None: uniform, also where the
    data records no body poses or no object moves); rank 0 says which."""
    if config.object_oversample == 1.0:
        return None
    try:
        moving = torch.from_numpy(dataset.moves_objects())
    except ValueError as error:  # no recorded body poses (a paper-format set, a recording): nothing to tell by
        note, weights = f"object_oversample: {error}; drawing every item alike", None
    else:
        weights = torch.where(moving, config.object_oversample, 1.0).double() if bool(moving.any()) else None
        note = (f"an object moves in {int(moving.sum())} of {len(moving)} training items: drawn "
                f"{config.object_oversample:g}x as often" if weights is not None else
                "no object moves in the training items: drawing every item alike")
    if rank == 0 and config.progress:
        print(note, flush=True)
    return weights


#: offsets of the mirror and crop draws' seeds from the diffusion noise's (``micro_batch_seed``)
_MIRROR_STREAM, _CROP_STREAM = 1 << 20, 1 << 21


def _stage1(model, dataset, config: TrainConfig, device: torch.device, rank: int, world_size: int,
            mirror: Mirror | None) -> None:
    """SepTrain's first stage, before any checkpoint exists (a kill here repeats it on restart)."""
    steps = config.stage1_steps or config.steps
    # a different seed than stage 2's data order, so stage 1 is not the same sample sequence
    sampler = StepBatchSampler(len(dataset), config.batch_size, config.seed + 1, 0, steps, rank, world_size)
    loader = DataLoader(dataset, batch_sampler=sampler, collate_fn=dataset.collate, num_workers=config.num_workers)
    if mirror is not None:
        loader = mirror.randomly(loader, seed=micro_batch_seed(config.seed + 1, 0, _MIRROR_STREAM + rank))
    batches = (b.to(device) for b in loader)
    model.train_stage1(batches, steps, lr=config.lr, seed=config.seed)
    if world_size > 1:
        # Each rank trained the backbone on its own shard; averaging the weights keeps
        # the ranks identical. This is model averaging, not one run on the combined
        # batch: unlike stage 2, SepTrain's stage 1 is not step-exact under DDP.
        for p in model.backbone.parameters():
            dist.all_reduce(p.data)
            p.data /= world_size


#: ``callback(step, model, batch, losses)`` after each optimiser step (rank 0 only), e.g. ``viz.TrainingView``.
StepCallback = Callable[[int, nn.Module, TransitionBatch, dict[str, float]], None]


def train(config: TrainConfig, step_callback: StepCallback | None = None) -> TrainResult:
    """Train a world model (see the module docstring); resumable, single- or multi-process.

    ``step_callback`` is called on rank 0 after every optimiser step with the
    step number, the model, the step's batch and its losses; it must not touch
    the random state training uses (``viz.TrainingView`` seeds its own).
    """
    if config.threads:
        torch.set_num_threads(config.threads)
    rank, world_size, local_rank = _distributed()
    device = _device(config, local_rank)
    out = config.out
    # Start-up checks everything before anything is written: the output folder, the data, the resume state
    # (options, step), the model and the checkpoint it loads. A refused run leaves the folder as it was
    # (the writer lock takes back its file when the run fails).
    _check_run_folder(out)
    try:
        with writer_lock(out, "pcflow train") if rank == 0 else nullcontext():
            return _train(config, step_callback, rank, world_size, device)
    except OSError as e:
        if not is_disk_full(e):
            raise
        latest = latest_checkpoint(out)
        kept = ("no checkpoint was complete yet" if latest is None else
                f"{latest.name}, the last complete checkpoint, is kept")
        raise DiskFullError(disk_full_message(e, out, kept, "the run resumes from it"), out) from e


def _train(config: TrainConfig, step_callback: StepCallback | None, rank: int, world_size: int,
           device: torch.device) -> TrainResult:
    out = config.out
    if not config.data.exists():
        raise PcflowError(f"--data {config.data} does not exist: pass an episode store (pcflow collect --out) or a "
                          "paper-format folder", config.data)
    source = open_source(config.data)
    config = config.for_data(source)
    checkpoint = _check_resume_state(out, config)
    if config.tensorboard and rank == 0:
        require("tensorboard")  # asked for: refused now, not silently off
    train_ids = source.episode_ids("train")
    learns_from_flow = config.stage1_only or get_variant(config.preset).uses_flow
    if learns_from_flow and train_ids and all(source.metadata("train", e).get("flow_source") == "none"
                                              for e in train_ids):
        raise PcflowError(f"--data {config.data} holds no scene flow (converted without it: flow_source 'none'), "
                          f"and the {config.preset} model learns from flow: convert the recording with "
                          "pcflow convert --estimate-flow, or train --preset vanilla", config.data)
    loads = {"action_history": config.action_history, "previous_flow": config.stage1_previous_flow}
    dataset = TransitionDataset(source, "train", **loads)
    if config.stage1_unroll > 1:
        dataset = WindowDataset(source, "train", length=config.stage1_unroll, stride=1, **loads)
    if len(dataset) == 0 and config.stage1_unroll > 1 and train_ids:
        raise PcflowError(f"--data {config.data} has no train episode of {config.stage1_unroll} steps for "
                          "--stage1-unroll: lower it, or collect longer episodes", config.data)
    if len(dataset) == 0:
        raise PcflowError(f"--data {config.data} has no training transitions ({len(source.episode_ids('train'))} "
                          "train episodes): collect more episodes, or give the train split a share "
                          "(pcflow collect --split-fractions)", config.data)
    height, width = dataset[0].depth.shape[-2:]
    # what the model records it was trained on, so that planning and evaluation can name a mismatch
    first = source.metadata("train", train_ids[0])
    trained_on = {"task": first.get("task"), "config": first.get("config"), "image_size": [int(height), int(width)]}
    if config.crop_size > min(height, width):
        raise ValueError(f"--crop-size {config.crop_size} exceeds the {width}x{height} frames of {config.data}: "
                         "pass a smaller one, or 0 to train on whole frames")
    if config.cache_data or (config.cache_data is None and _fits_in_memory(dataset)):
        dataset.enable_cache()
    mirror = _mirrors(config, source)[0]
    action_dim = int(dataset[0].actions.shape[-1])
    model = _build_model(config, source, action_dim).to(device)
    parameters = model.trainable_parameters()
    optimizer = adamw(parameters, lr=config.lr, weight_decay=config.weight_decay)
    scheduler = lr_schedule(optimizer, config.warmup_steps, config.steps, config.lr_decay)
    start = _load_checkpoint(checkpoint, model, optimizer, scheduler) if checkpoint is not None else 0
    if world_size > 1:
        dist.barrier()  # every rank has checked the folder before rank 0 writes into it
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out / RUN_CONFIG, json.dumps(config.to_dict(), indent=2).encode())
    if checkpoint is None and not config.stage1_only and model.frozen_stage1:
        _stage1(model, dataset, config, device, rank, world_size, mirror)
    end = config.steps if not config.max_steps_this_run else min(config.steps, start + config.max_steps_this_run)

    step_module = _StepModule(model)
    if world_size > 1:
        step_module = nn.parallel.DistributedDataParallel(
            step_module, device_ids=[device.index] if device.type == "cuda" else None)
    sampler = StepBatchSampler(len(dataset), config.batch_size, config.seed, start, end, rank, world_size,
                               weights=_sample_weights(config, dataset, rank))
    crops = MovingCrops(config.crop_size) if config.crop_size else None
    loader = DataLoader(dataset, batch_sampler=sampler, collate_fn=dataset.collate, num_workers=config.num_workers,
                        pin_memory=device.type == "cuda")
    logger = (_Logger(out, start, config.tensorboard, echo=config.progress and not sys.stderr.isatty())
              if rank == 0 else None)
    micro = config.batch_size // config.grad_accum
    history: list[dict[str, float]] = []
    bar = progress_bar(total=config.steps, initial=start, unit="step",
                       desc=f"train {config.preset}{' stage 1' if config.stage1_only else ''}",
                       disable=rank != 0 or not config.progress)
    model.train()
    step, t0, timed_from, stop = start, time.perf_counter(), None, 0
    # a signal asks the loop to stop after its step, with a checkpoint (pcflow.signals); a second stops at once
    with stop_requests() as request:
        try:
            for batch in loader:
                if step == start + 1:
                    timed_from = time.perf_counter()  # the first step pays for allocation and worker start-up
                batch = batch.to(device)
                if mirror is not None:  # drawn from (seed, step, rank), so a resumed run mirrors the same items
                    draws = torch.Generator().manual_seed(micro_batch_seed(config.seed, step, _MIRROR_STREAM + rank))
                    batch = mirror.apply(batch, mirror.draw(batch.batch_size, draws))
                if crops is not None and step < config.steps - config.whole_frame_steps:
                    draws = torch.Generator().manual_seed(micro_batch_seed(config.seed, step, _CROP_STREAM + rank))
                    batch = crops.apply(batch, draws)
                optimizer.zero_grad(set_to_none=True)
                parts: list[dict[str, float]] = []
                for j in range(config.grad_accum):
                    part = batch if micro == batch.batch_size else batch[j * micro:(j + 1) * micro]
                    generator = torch.Generator(device=device).manual_seed(
                        micro_batch_seed(config.seed, step, rank * config.grad_accum + j))
                    sync = world_size == 1 or j == config.grad_accum - 1
                    with (nullcontext() if sync else step_module.no_sync()), _autocast(config.precision, device):
                        losses = step_module(part, generator)
                    (losses["loss"] / config.grad_accum).backward()
                    parts.append({key: float(value.detach()) for key, value in losses.items()})
                if config.grad_clip_norm > 0:
                    torch.nn.utils.clip_grad_norm_(parameters, config.grad_clip_norm)
                optimizer.step()
                scheduler.step()
                step += 1
                sums = _mean_over_micro_batches(parts, world_size, device)
                history.append(sums)
                bar.update(1)
                bar.set_postfix({k: f"{v:.4f}" for k, v in sums.items()}, refresh=False)
                if logger is not None and (step % config.log_every == 0 or step == end):
                    rate = _rate(timed_from, step - start - 1, config.batch_size * world_size)
                    logger.log({"step": step, **sums, "lr": scheduler.get_last_lr()[0], "samples_per_s": rate,
                                "elapsed_s": time.perf_counter() - t0})
                if step_callback is not None and rank == 0:
                    step_callback(step, model, batch.transition(0) if isinstance(batch, WindowBatch) else batch, sums)
                stop = _stop_reason(config.time_budget_s, t0, request, world_size, device)
                if step % config.checkpoint_every == 0 or step == end or stop:
                    if rank == 0:
                        _save_checkpoint(out, step, model, optimizer, scheduler, config, config.keep_checkpoints,
                                         trained_on)
                    if world_size > 1:
                        dist.barrier()
                if stop:
                    break
        finally:
            bar.close()
            if logger is not None:
                logger.close()
    model_dir = None
    if step == config.steps and rank == 0:
        model_dir = model.save_pretrained(out / MODEL_DIR, trained_on)
    if world_size > 1:
        dist.barrier()
    return TrainResult(out=out, model_dir=model_dir, step=step, history=history,
                       samples_per_second=_rate(timed_from, step - start - 1, config.batch_size * world_size),
                       finished=step == config.steps, interrupted=stop if stop > 0 else None)


#: the most memory ``cache_data=None`` lets the train split take
_CACHE_LIMIT_BYTES = 2 << 30


def _fits_in_memory(dataset) -> bool:
    """Whether ``dataset``'s items, held in memory, take under ``_CACHE_LIMIT_BYTES`` (from its first)."""
    item = dataset[0]
    size = sum(value.nbytes for value in vars(item).values() if isinstance(value, np.ndarray))
    return size * len(dataset) < _CACHE_LIMIT_BYTES


def _mean_over_micro_batches(parts: list[dict[str, float]], world_size: int, device: torch.device) -> dict[str, float]:
    """Each logged value's mean over this step's micro-batches of every rank, leaving NaNs out (a batch in
    which nothing moves has no moving-point error); NaN where every micro-batch had NaN."""
    keys = sorted(parts[0])
    values = torch.tensor([[p[k] for k in keys] for p in parts], dtype=torch.float64, device=device)
    finite = ~torch.isnan(values)
    totals = torch.stack([torch.where(finite, values, 0.0).sum(0), finite.sum(0).to(values)])
    if world_size > 1:
        dist.all_reduce(totals)
    return dict(zip(keys, (totals[0] / totals[1]).tolist()))  # 0 / 0 = NaN


def _stop_reason(budget_s: float, t0: float, request: StopRequest, world_size: int, device: torch.device) -> int:
    """Why the loop stops after this step: 0 it goes on, -1 the time budget is spent, else the number of the
    signal that asked it to stop; decided by rank 0 so that every rank stops at the same step."""
    reason = request.signum or (-1 if budget_s and time.perf_counter() - t0 > budget_s else 0)
    if world_size > 1:
        decided = torch.tensor(reason, device=device)
        dist.broadcast(decided, src=0)
        reason = int(decided)
    return reason


def _rate(timed_from: float | None, steps: int, global_batch: int) -> float:
    if timed_from is None or steps <= 0:
        return math.nan
    return steps * global_batch / (time.perf_counter() - timed_from)
