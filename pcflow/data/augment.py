"""Training-data augmentation: a task's reflection symmetry as more data, crops around what moves.

A scene whose layout, objects and physics are symmetric in a plane (push: the board is symmetric in
``x = 0``, friction is isotropic) has a second valid transition for every recorded one: the world
reflected in the plane, the action reflected with it. ``Mirror`` builds it exactly from what a
transition holds, without rendering: the frames through ``mirror``
(images flipped left to right, the cameras reflected), the camera-frame flow through
``mirror_vector_image``, and each action component multiplied by its sign
under the reflection. What a transition does not hold is not reflected: lights placed off the plane
cast their shadows on the same side in a mirrored frame, so a mirrored frame is a reflected world
lit from the reflected side.

Example::

    mirror = Mirror(world_normal=(1.0, 0.0, 0.0), action_signs=(-1.0, 1.0))   # push: x -> -x, (dx, dy) -> (-dx, dy)
    # or what the task recorded in its episodes: Mirror.from_metadata(source.metadata("train", episode_id))
    loader = DataLoader(train, batch_size=16, shuffle=True, collate_fn=train.collate)
    batches = mirror.randomly(loader, seed=0)       # re-iterable: each batch with a random half mirrored
    train_backbone(backbone, batches, steps=2500)

``MovingCrops`` spends a step's compute where the flow is. In push 0.35 % of a frame's pixels
move; a ``32 x 32`` crop centred near one of them costs a quarter of the ``64 x 64`` frame and keeps
the pusher and the blocks it touches. A convolutional stage 1 trains on crops as on frames (each
crop comes with its cropped camera, so its point map is the frame's), but GroupNorm normalises over
the whole image it is given, so a network that saw only crops is miscalibrated on whole frames:
train the last steps on whole frames (``randomly(..., crop_batches=N)``)::

    crops = MovingCrops(size=32)
    batches = crops.randomly(mirror.randomly(loader, seed=0), seed=0, crop_batches=3500)
    train_backbone(backbone, batches, steps=4500)   # 3500 steps on crops, the last 1000 on whole frames
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import torch

from pcflow._checks import check_int
from pcflow.data.batch import TransitionBatch
from pcflow.data.datasets import WindowBatch
from pcflow.geometry.camera import CameraIntrinsics, flip_horizontal, mirror_poses, world_reflection
from pcflow.geometry.frames import RGBDFrame, mirror_vector_image

__all__ = ["CroppedBatches", "Mirror", "MirroredBatches", "MovingCrops"]


@dataclass(frozen=True)
class Mirror:
    """A reflection symmetry of a task's world and actions.

    Attributes:
        world_normal: the normal of the mirror plane ``n . x = 0``, world frame.
        action_signs: ``(A,)`` each action component's sign under the reflection (an action whose
            components are displacements along world axes: -1 for the axis along the normal, 1 for
            the others).
    """

    world_normal: tuple[float, float, float]
    action_signs: tuple[float, ...]

    def __post_init__(self) -> None:
        world_reflection(self.world_normal)  # refuses a zero or non-finite normal
        if not self.action_signs or any(s not in (-1.0, 1.0) for s in self.action_signs):
            raise ValueError(f"Mirror.action_signs must be a non-empty tuple of -1 and 1, got {self.action_signs}")

    def to_dict(self) -> dict:
        """JSON-able fields (what collection records in each episode's metadata as ``"mirror"``)."""
        return {"world_normal": list(self.world_normal), "action_signs": list(self.action_signs)}

    @classmethod
    def from_metadata(cls, metadata: dict) -> Mirror | None:
        """The symmetry an episode's task declared (its metadata's ``"mirror"``, which ``pcflow.sim``
        records from ``mirror``), or None: a task without one, a recording,
        or a store collected before the record existed (re-collecting gives the same episodes with it)."""
        record = metadata.get("mirror")
        if record is None:
            return None
        return cls(tuple(float(x) for x in record["world_normal"]), tuple(float(x) for x in record["action_signs"]))

    def actions(self, actions: torch.Tensor | None) -> torch.Tensor | None:
        """``(..., A)`` actions reflected (each component times its sign); None stays None."""
        if actions is None:
            return None
        if actions.shape[-1] != len(self.action_signs):
            raise ValueError(f"this Mirror reflects {len(self.action_signs)}-dimensional actions, "
                             f"got actions of shape {tuple(actions.shape)}")
        return actions * torch.tensor(self.action_signs, dtype=actions.dtype, device=actions.device)

    def transitions(self, batch: TransitionBatch, which: torch.Tensor | None = None) -> TransitionBatch:
        """``batch`` with the transitions where ``which`` ``(B,)`` bool is set mirrored (all when None)."""
        mirrored = TransitionBatch(batch.frame.mirror(self.world_normal), self.actions(batch.actions),
                                   mirror_vector_image(batch.flow), batch.flow_valid.flip(-1),
                                   batch.next_frame.mirror(self.world_normal), self.actions(batch.past_actions),
                                   None if batch.previous_flow is None else mirror_vector_image(batch.previous_flow))
        if which is None:
            return mirrored
        which = _check_which(which, batch.batch_size)
        return TransitionBatch(
            _select_frame(which, mirrored.frame, batch.frame), _select(which, mirrored.actions, batch.actions),
            _select(which, mirrored.flow, batch.flow), _select(which, mirrored.flow_valid, batch.flow_valid),
            _select_frame(which, mirrored.next_frame, batch.next_frame),
            *(None if new is None else _select(which, new, old) for new, old in
              ((mirrored.past_actions, batch.past_actions), (mirrored.previous_flow, batch.previous_flow))))

    def windows(self, batch: WindowBatch, which: torch.Tensor | None = None) -> WindowBatch:
        """``batch`` with the windows where ``which`` ``(B,)`` bool is set mirrored (all when None)."""
        mirrored = {
            "rgb": batch.rgb.flip(-1), "depth": batch.depth.flip(-1), "flow": mirror_vector_image(batch.flow),
            "flow_valid": batch.flow_valid.flip(-1), "actions": self.actions(batch.actions),
            "T_world_camera": mirror_poses(batch.T_world_camera, self.world_normal),
            "past_actions": self.actions(batch.past_actions),
            "previous_flow": None if batch.previous_flow is None else mirror_vector_image(batch.previous_flow)}
        flipped = flip_horizontal(batch.intrinsics)
        if which is None:
            return dataclasses.replace(batch, **mirrored, intrinsics=flipped)
        which = _check_which(which, batch.batch_size)
        picked = {name: None if new is None else _select(which, new, getattr(batch, name))
                  for name, new in mirrored.items()}
        return dataclasses.replace(batch, **picked, intrinsics=_select_intrinsics(which, flipped, batch.intrinsics))

    def apply(self, batch: TransitionBatch | WindowBatch, which: torch.Tensor | None = None):
        """``transitions`` or ``windows``, by the type of ``batch``."""
        _check_batch(batch)
        return (self.transitions if isinstance(batch, TransitionBatch) else self.windows)(batch, which)

    def draw(self, batch_size: int, generator: torch.Generator, probability: float = 0.5) -> torch.Tensor:
        """``(batch_size,)`` bool: which items to mirror, each with ``probability``."""
        return torch.rand(batch_size, generator=generator) < probability

    def randomly(self, batches: Iterable, seed: int = 0, probability: float = 0.5) -> MirroredBatches:
        """``batches`` (of transitions or windows) with each item mirrored with ``probability``,
        re-iterable (a training loop can cycle it); the same ``seed`` mirrors the same items."""
        return MirroredBatches(self, batches, seed, probability)


class MirroredBatches:
    """An iterable over ``batches`` with each item mirrored by ``mirror`` with ``probability``.

    One generator, seeded once, draws the items over every pass, so a second pass over a cycled
    loader mirrors other items than the first.
    """

    def __init__(self, mirror: Mirror, batches: Iterable, seed: int = 0, probability: float = 0.5) -> None:
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"probability must lie in [0, 1], got {probability}")
        self.mirror, self.batches, self.probability = mirror, batches, probability
        self.generator = torch.Generator().manual_seed(seed)

    def __iter__(self) -> Iterator:
        for batch in self.batches:
            _check_batch(batch)
            yield self.mirror.apply(batch, self.mirror.draw(batch.batch_size, self.generator, self.probability))


def _check_batch(batch) -> None:
    if not isinstance(batch, (TransitionBatch, WindowBatch)):
        raise TypeError(f"Mirror augments TransitionBatch and WindowBatch, got {type(batch).__name__}")


def _check_which(which: torch.Tensor, batch_size: int) -> torch.Tensor:
    if which.dtype != torch.bool or which.shape != (batch_size,):
        raise ValueError(f"which must be a ({batch_size},) bool tensor, got {which.dtype} {tuple(which.shape)}")
    return which


def _select(which: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """``new`` where ``which`` (over the first dimension), else ``old``."""
    return torch.where(which.to(new.device).view(-1, *[1] * (new.ndim - 1)), new, old)


def _select_intrinsics(which: torch.Tensor, new, old):
    if isinstance(new, CameraIntrinsics) and new == old:  # a centred camera: flipping keeps it
        return old
    count = len(which)
    per_item = [(n if isinstance(n, tuple) else (n,) * count) for n in (new, old)]
    return tuple(per_item[0][i] if bool(which[i]) else per_item[1][i] for i in range(count))


def _select_frame(which: torch.Tensor, new: RGBDFrame, old: RGBDFrame) -> RGBDFrame:
    return RGBDFrame(_select(which, new.rgb, old.rgb), _select(which, new.depth, old.depth),
                     _select_intrinsics(which, new.intrinsics, old.intrinsics),
                     _select(which, new.T_world_camera, old.T_world_camera), **old._options())


@dataclass(frozen=True)
class MovingCrops:
    """Square crops of training transitions, each around a pixel that moves.

    Attributes:
        size: the crop's side in pixels (a multiple of 16 suits the U-Net's four poolings; at most the
            frame's smaller side).
        jitter: the crop's centre lies up to this many pixels (each axis) from a moving pixel drawn at
            random, so a body is not always at the centre; None: ``size // 4``.
        uniform_probability: the probability of a crop anywhere in the frame instead (the static scene,
            the walls far from the pusher); a transition in which nothing moves always gets one.
        moving_threshold_m: a pixel moves when its ground-truth flow is valid and longer than this.
    """

    size: int = 32
    jitter: int | None = None
    uniform_probability: float = 0.1
    moving_threshold_m: float = 1e-3

    def __post_init__(self) -> None:
        check_int("MovingCrops.size", self.size)
        if self.jitter is not None:
            check_int("MovingCrops.jitter", self.jitter, 0)
        if not 0.0 <= self.uniform_probability <= 1.0:
            raise ValueError(f"MovingCrops.uniform_probability must lie in [0, 1], got {self.uniform_probability}")
        if not self.moving_threshold_m >= 0:
            raise ValueError(f"MovingCrops.moving_threshold_m must be >= 0, got {self.moving_threshold_m}")

    def boxes(self, batch: TransitionBatch, generator: torch.Generator) -> tuple[list[int], list[int]]:
        """The crops' top-left pixels, ``(left, top)``: ``B`` columns and ``B`` rows, drawn with ``generator``."""
        H, W, S = batch.frame.height, batch.frame.width, self.size
        if S > min(H, W):
            raise ValueError(f"MovingCrops.size ({S}) exceeds the {W}x{H} frames")
        jitter = S // 4 if self.jitter is None else self.jitter
        moving = ((batch.flow.norm(dim=1) > self.moving_threshold_m) & batch.flow_valid[:, 0]).flatten(1).cpu()
        left, top = [], []
        for row in moving:
            pixels = row.nonzero()[:, 0]
            anywhere = float(torch.rand((), generator=generator)) < self.uniform_probability
            if anywhere or not len(pixels):
                y, x = (int(torch.randint(n, (), generator=generator)) for n in (H, W))
            else:
                pixel = int(pixels[torch.randint(len(pixels), (), generator=generator)])
                y, x = (c + int(torch.randint(-jitter, jitter + 1, (), generator=generator))
                        for c in divmod(pixel, W))
            left.append(min(max(x - S // 2, 0), W - S))
            top.append(min(max(y - S // 2, 0), H - S))
        return left, top

    def apply(self, batch: TransitionBatch, generator: torch.Generator) -> TransitionBatch:
        """``batch`` with each transition cut to a crop of ``boxes`` (``TransitionBatch.crop``)."""
        if not isinstance(batch, TransitionBatch):
            raise TypeError(f"MovingCrops crops TransitionBatch, got {type(batch).__name__}")
        return batch.crop(*self.boxes(batch, generator), self.size, self.size)

    def randomly(self, batches: Iterable[TransitionBatch], seed: int = 0,
                 crop_batches: int | None = None) -> CroppedBatches:
        """``batches`` cropped (re-iterable), the first ``crop_batches`` yielded over all passes (None:
        every one), whole ones after; the same ``seed`` gives the same crops."""
        return CroppedBatches(self, batches, seed, crop_batches)


class CroppedBatches:
    """An iterable over ``batches`` that crops (``MovingCrops.apply``) the first ``crop_batches``
    it yields, counted over every pass of a cycled loader, and passes the rest whole."""

    def __init__(self, crops: MovingCrops, batches: Iterable[TransitionBatch], seed: int = 0,
                 crop_batches: int | None = None) -> None:
        if crop_batches is not None:
            check_int("crop_batches", crop_batches, 0)
        self.crops, self.batches, self.crop_batches = crops, batches, crop_batches
        self.generator = torch.Generator().manual_seed(seed)
        self.yielded = 0

    def __iter__(self) -> Iterator[TransitionBatch]:
        for batch in self.batches:
            cropped = self.crop_batches is None or self.yielded < self.crop_batches
            self.yielded += 1
            yield self.crops.apply(batch, self.generator) if cropped else batch
