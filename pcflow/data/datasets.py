"""Torch datasets of transitions and windows over an episode source (zarr store or paper format).

Example::

    source = open_source("data/push")               # EpisodeStore or PaperFormat
    train = TransitionDataset(source, "train")
    loader = DataLoader(train, batch_size=16, shuffle=True, num_workers=4, collate_fn=train.collate)
    batch: TransitionBatch = next(iter(loader))

    windows = WindowDataset(source, "val", length=15, stride=15)   # rollouts
    wb: WindowBatch = windows.collate([windows[0], windows[1]])
    wb.transition(0)                                 # step 0 as a TransitionBatch

Sources open files lazily and drop their handles when pickled, so each
DataLoader worker opens the episodes it reads and reads only the frames of
the sample (one chunk per frame in the store, one page per frame in TIFFs).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from pcflow._checks import check_int
from pcflow.data.actions import previous_actions
from pcflow.data.batch import TransitionBatch
from pcflow.data.paper import PaperFormat, is_paper_format
from pcflow.data.store import SPLITS, EpisodeStore, EpisodeStoreError, is_store
from pcflow.data.window import EpisodeSource, Window
from pcflow.geometry.camera import CameraIntrinsics
from pcflow.geometry.frames import RGBDFrame

__all__ = ["WindowDataset", "TransitionDataset", "WindowBatch", "collate_windows", "collate_transitions",
           "open_source"]


def open_source(path: str | Path, **paper_kwargs) -> EpisodeSource:
    """The episode store or paper-format data set at ``path`` (detected from its files).

    ``paper_kwargs`` (e.g. ``flow_frame``) go to :class:`~pcflow.data.paper.PaperFormat`.
    """
    path = Path(path)
    if is_store(path):
        return EpisodeStore(path)
    if is_paper_format(path):
        return PaperFormat(path, **paper_kwargs)
    raise EpisodeStoreError(f"{path} is neither a pcflow episode store (zarr.json) nor a paper-format data set "
                            f"({'/'.join(SPLITS)}/<episode>/annotation.json)")


@dataclass
class WindowBatch:
    """``B`` windows of ``L`` transitions, channels first.

    Attributes:
        rgb: ``(B, L+1, 3, H, W)`` float in [0, 1].
        depth: ``(B, L+1, 1, H, W)`` metres, 0 = invalid.
        flow: ``(B, L, 3, H, W)`` metres, camera frame of each step's first frame.
        flow_valid: ``(B, L, 1, H, W)`` bool.
        actions: ``(B, L, A)``.
        T_world_camera: ``(B, L+1, 4, 4)`` float32.
        intrinsics: one camera, or a tuple of ``B``.
        episode_ids, starts: where each window comes from.
        past_actions: ``(B, k, A)`` the ``k`` actions before each window, oldest first, or None.
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    flow: torch.Tensor
    flow_valid: torch.Tensor
    actions: torch.Tensor
    T_world_camera: torch.Tensor
    intrinsics: CameraIntrinsics | tuple[CameraIntrinsics, ...]
    episode_ids: list[str]
    starts: list[int]
    past_actions: torch.Tensor | None = None

    @property
    def length(self) -> int:
        return self.actions.shape[1]

    @property
    def batch_size(self) -> int:
        return self.actions.shape[0]

    def __getitem__(self, index: slice) -> WindowBatch:
        """The windows of a slice (stays batched)."""
        if not isinstance(index, slice):
            raise ValueError(f"windows are indexed by a slice, got {type(index).__name__}")
        picked = range(self.batch_size)[index]
        return dataclasses.replace(
            self, **{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(self)
                     if torch.is_tensor(getattr(self, f.name))},
            intrinsics=self.intrinsics if isinstance(self.intrinsics, CameraIntrinsics)
            else tuple(self.intrinsics[i] for i in picked),
            episode_ids=[self.episode_ids[i] for i in picked], starts=[self.starts[i] for i in picked])

    def to(self, device) -> WindowBatch:
        """The windows with every tensor on ``device``."""
        return dataclasses.replace(self, **{f.name: getattr(self, f.name).to(device) for f in dataclasses.fields(self)
                                            if torch.is_tensor(getattr(self, f.name))})

    def frame(self, index: int) -> RGBDFrame:
        """Frame ``index`` (0 .. L) of every window."""
        return RGBDFrame(self.rgb[:, index], self.depth[:, index], self.intrinsics, self.T_world_camera[:, index])

    def transition(self, step: int) -> TransitionBatch:
        """Step ``step`` (0 .. L-1) of every window as a :class:`TransitionBatch`."""
        if not 0 <= step < self.length:
            raise ValueError(f"step must lie in [0, {self.length}), got {step}")
        past = None
        if self.past_actions is not None:  # the window's own earlier steps move into the history
            k = self.past_actions.shape[1]
            past = torch.cat([self.past_actions, self.actions[:, :step]], dim=1)[:, -k:] if k else self.past_actions
        return TransitionBatch(self.frame(step), self.actions[:, step], self.flow[:, step],
                               self.flow_valid[:, step], self.frame(step + 1), past)


def collate_windows(windows: list[Window]) -> WindowBatch:
    """Stack :class:`Window` samples (one image size) into a :class:`WindowBatch`."""
    if not windows:
        raise ValueError("collate_windows needs at least one window")
    sizes = {w.intrinsics.size for w in windows}
    if len(sizes) != 1:
        raise ValueError(f"windows of one batch must share an image size, got {sorted(sizes)}")
    cameras = [w.intrinsics for w in windows]
    intrinsics = cameras[0] if all(c == cameras[0] for c in cameras) else tuple(cameras)

    def stack(name: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([getattr(w, name) for w in windows]))

    rgb = stack("rgb").permute(0, 1, 4, 2, 3).float().div_(255.0)
    return WindowBatch(rgb=rgb, depth=stack("depth")[:, :, None], flow=stack("flow").permute(0, 1, 4, 2, 3),
                       flow_valid=stack("flow_valid")[:, :, None], actions=stack("actions"),
                       T_world_camera=stack("T_world_camera").float(), intrinsics=intrinsics,
                       episode_ids=[w.episode_id for w in windows], starts=[w.start for w in windows],
                       past_actions=None if any(w.past_actions is None for w in windows) else stack("past_actions"))


def collate_transitions(windows: list[Window]) -> TransitionBatch:
    """Stack length-1 windows into a :class:`TransitionBatch`."""
    if any(w.length != 1 for w in windows):
        raise ValueError("collate_transitions needs windows of length 1; use collate_windows")
    return collate_windows(windows).transition(0)


class WindowDataset(Dataset):
    """Windows of ``length`` transitions of every episode of ``split``.

    Args:
        source: an :class:`~pcflow.data.store.EpisodeStore`, a
            :class:`~pcflow.data.paper.PaperFormat`, or a path to either.
        split: ``"train"``, ``"val"`` or ``"test"``.
        length: transitions per window (``L``; ``L + 1`` frames).
        stride: steps between window starts (``length`` for non-overlapping
            windows, as the paper's rollouts; 1 for every start).
        action_history: ``k`` > 0 also loads the ``k`` actions before each window
            (``Window.past_actions``; see :mod:`pcflow.data.actions`).

    Episodes shorter than ``length`` contribute no windows. Items are
    :class:`~pcflow.data.window.Window` (numpy); batch them with
    :meth:`collate`.
    """

    def __init__(self, source: EpisodeSource | str | Path, split: str, length: int, stride: int = 1,
                 action_history: int = 0):
        action_history = check_int("action_history", action_history, minimum=0)
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if length < 1:
            raise ValueError(f"length must be >= 1, got {length}")
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        self.source = open_source(source) if isinstance(source, (str, Path)) else source
        self.split, self.length, self.stride, self.action_history = split, length, stride, action_history
        index = []
        for episode_id in self.source.episode_ids(split):
            steps = self.source.num_steps(split, episode_id)
            index.extend((episode_id, start) for start in range(0, steps - length + 1, stride))
        self.index = index

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> Window:
        episode_id, start = self.index[i]
        window = self.source.read_window(self.split, episode_id, start, self.length)
        if not self.action_history:
            return window
        past = previous_actions(self.source.actions(self.split, episode_id), start, self.action_history)
        return dataclasses.replace(window, past_actions=past)

    @staticmethod
    def collate(windows: list[Window]) -> WindowBatch:
        return collate_windows(windows)


class TransitionDataset(WindowDataset):
    """Every transition ``(t, t+1)`` of every episode of ``split``; :meth:`collate` gives a
    :class:`~pcflow.data.batch.TransitionBatch` (with ``past_actions`` when ``action_history`` > 0)."""

    def __init__(self, source: EpisodeSource | str | Path, split: str, action_history: int = 0):
        super().__init__(source, split, length=1, stride=1, action_history=action_history)

    @staticmethod
    def collate(windows: list[Window]) -> TransitionBatch:
        return collate_transitions(windows)
