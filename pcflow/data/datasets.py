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
from pcflow.data.bodies import object_bodies
from pcflow.data.paper import PaperFormat, is_paper_format
from pcflow.data.store import SPLITS, EpisodeStore, EpisodeStoreError, is_store
from pcflow.data.window import EpisodeSource, Window
from pcflow.geometry.camera import CameraIntrinsics
from pcflow.geometry.depth import carry_flow
from pcflow.geometry.frames import RGBDFrame

__all__ = ["WindowDataset", "TransitionDataset", "WindowBatch", "carried_flows", "collate_windows",
           "collate_transitions", "open_source"]


def open_source(path: str | Path, **paper_kwargs) -> EpisodeSource:
    """The episode store or paper-format data set at ``path`` (detected from its files).

    ``paper_kwargs`` (e.g. ``flow_frame``) go to ``PaperFormat``.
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
        previous_flow: ``(B, L, 3, H, W)`` metres, each step's previous ground-truth flow on its first
            frame's pixels (``carried_flows``), or None.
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
    previous_flow: torch.Tensor | None = None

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
        """Step ``step`` (0 .. L-1) of every window as a ``TransitionBatch``."""
        if not 0 <= step < self.length:
            raise ValueError(f"step must lie in [0, {self.length}), got {step}")
        past = None
        if self.past_actions is not None:  # the window's own earlier steps move into the history
            k = self.past_actions.shape[1]
            past = torch.cat([self.past_actions, self.actions[:, :step]], dim=1)[:, -k:] if k else self.past_actions
        return TransitionBatch(self.frame(step), self.actions[:, step], self.flow[:, step],
                               self.flow_valid[:, step], self.frame(step + 1), past,
                               None if self.previous_flow is None else self.previous_flow[:, step])


def collate_windows(windows: list[Window]) -> WindowBatch:
    """Stack ``Window`` samples (one image size) into a ``WindowBatch``."""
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
                       past_actions=None if any(w.past_actions is None for w in windows) else stack("past_actions"),
                       previous_flow=None if any(w.previous_flow is None for w in windows)
                       else stack("previous_flow").permute(0, 1, 4, 2, 3))


def collate_transitions(windows: list[Window]) -> TransitionBatch:
    """Stack length-1 windows into a ``TransitionBatch``."""
    if any(w.length != 1 for w in windows):
        raise ValueError("collate_transitions needs windows of length 1; use collate_windows")
    return collate_windows(windows).transition(0)


def carried_flows(depth: np.ndarray, flow: np.ndarray, flow_valid: np.ndarray, intrinsics: CameraIntrinsics,
                  T_world_camera: np.ndarray) -> np.ndarray:
    """Each transition's ground-truth flow carried onto the pixels of the frame it leads to
    (``carry_flow``; zero where it is not known): entry ``j`` is the previous
    step's motion as frame ``j + 1`` sees it.

    Args:
        depth: ``(L+1, H, W)`` metres; flow: ``(L, H, W, 3)`` metres, camera frame of each step's first
            frame; flow_valid: ``(L, H, W)`` bool; T_world_camera: ``(L+1, 4, 4)`` (as a ``Window``'s).

    Returns:
        ``(L, H, W, 3)`` float32 metres.

    Raises ``ValueError`` for a camera that moves between the frames (the carried vectors would need a
    rotation into the next camera, which no rollout does).
    """
    moved = ~np.isclose(T_world_camera[1:], T_world_camera[:-1], atol=1e-6).all(axis=(1, 2))
    if moved.any():
        raise ValueError(f"the camera moves between frames {int(moved.argmax())} and {int(moved.argmax()) + 1}: "
                         "the previous step's flow is only carried for a static camera")
    frames = torch.from_numpy(np.ascontiguousarray(depth[:-1], dtype=np.float32))[:, None]
    frame = RGBDFrame(frames.new_zeros(frames.shape[0], 3, *frames.shape[2:]), frames, intrinsics,
                      check_depth_range=False)
    points = frame.to_points(with_colors=False)
    known = torch.from_numpy(np.asarray(flow * flow_valid[..., None], dtype=np.float32)).permute(0, 3, 1, 2)
    return carry_flow(points, points.sample_image(known)).permute(0, 2, 3, 1).numpy()


def _carried_flows(window: Window) -> np.ndarray:
    try:
        return carried_flows(window.depth, window.flow, window.flow_valid, window.intrinsics, window.T_world_camera)
    except ValueError as e:
        raise ValueError(f"episode {window.episode_id} from step {window.start}: {e}") from e


def _owning(window: Window) -> Window:
    """``window`` with every array that views a larger one copied, so a cache holds only what it keeps
    (a window read one step longer for its previous flow would otherwise keep 2-3x its size alive)."""
    views = {f.name: np.array(value) for f in dataclasses.fields(window)
             if isinstance(value := getattr(window, f.name), np.ndarray) and value.base is not None}
    return dataclasses.replace(window, **views) if views else window


class WindowDataset(Dataset):
    """Windows of ``length`` transitions of every episode of ``split``.

    Args:
        source: an ``EpisodeStore``, a
            ``PaperFormat``, or a path to either.
        split: ``"train"``, ``"val"`` or ``"test"``.
        length: transitions per window (``L``; ``L + 1`` frames).
        stride: steps between window starts (``length`` for non-overlapping
            windows, as the paper's rollouts; 1 for every start).
        action_history: ``k`` > 0 also loads the ``k`` actions before each window
            (``Window.past_actions``; see ``pcflow.data.actions``).
        previous_flow: also load each step's previous ground-truth flow on its frame's pixels
            (``Window.previous_flow``, ``carried_flows``), for a stage 1 with ``use_previous_flow``;
            a window then reads one frame more, the one before it.
        cache: keep every item in memory once read, so a training run's later epochs read no files
            (about 220 KB per 64x64 transition with ``previous_flow``, 16x that at 256x256). Items
            are then shared between reads: do not modify them in place. Each DataLoader worker
            process fills a cache of its own.

    Episodes shorter than ``length`` contribute no windows. Items are
    ``Window`` (numpy); batch them with
    ``collate``.
    """

    def __init__(self, source: EpisodeSource | str | Path, split: str, length: int, stride: int = 1,
                 action_history: int = 0, previous_flow: bool = False, cache: bool = False):
        action_history = check_int("action_history", action_history, minimum=0)
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if length < 1:
            raise ValueError(f"length must be >= 1, got {length}")
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        self.source = open_source(source) if isinstance(source, (str, Path)) else source
        self.split, self.length, self.stride, self.action_history = split, length, stride, action_history
        self.previous_flow = bool(previous_flow)
        index = []
        for episode_id in self.source.episode_ids(split):
            steps = self.source.num_steps(split, episode_id)
            index.extend((episode_id, start) for start in range(0, steps - length + 1, stride))
        self.index = index
        self._cache: dict[tuple[str, int], Window] | None = {} if cache else None

    def __len__(self) -> int:
        return len(self.index)

    def enable_cache(self) -> None:
        """Keep every item in memory once read (``cache=True``), from now on."""
        if self._cache is None:
            self._cache = {}

    def __getitem__(self, i: int) -> Window:
        if self._cache is None:
            return self._read(*self.index[i])
        # keyed by (episode, start) rather than i, so that callers may re-slice ``index``
        key = self.index[i]
        if key not in self._cache:
            self._cache[key] = _owning(self._read(*key))
        return self._cache[key]

    def _read(self, episode_id: str, start: int) -> Window:
        extras = {}
        if self.previous_flow and start > 0:
            longer = self.source.read_window(self.split, episode_id, start - 1, self.length + 1)
            window, extras["previous_flow"] = longer.without_first_step(), _carried_flows(longer)[:-1]
        else:
            window = self.source.read_window(self.split, episode_id, start, self.length)
            if self.previous_flow:  # the episode's first frame: nothing moved before it
                extras["previous_flow"] = np.concatenate([np.zeros_like(window.flow[:1]),
                                                          _carried_flows(window)[:-1]])
        if self.action_history:
            extras["past_actions"] = previous_actions(self.source.actions(self.split, episode_id), start,
                                                      self.action_history)
        return dataclasses.replace(window, **extras) if extras else window

    def moves_objects(self, threshold_m: float = 1e-3) -> np.ndarray:
        """``(N,)`` bool per item: an object (a body other than the effector's, ``pcflow.data.bodies``)
        moves more than ``threshold_m`` (its origin, metres) in one of the window's steps, from the
        recorded body poses (no frames are read). For drawing what rarely moves more often, e.g. the
        blocks of ``push`` (``pcflow train --object-oversample``)."""
        body_poses = getattr(self.source, "body_poses", None)
        moving, cache = [], {}
        for episode_id, start in self.index:
            if episode_id not in cache:
                poses = None if body_poses is None else body_poses(self.split, episode_id)
                if poses is None:
                    raise ValueError(f"{self.split}/{episode_id} has no recorded body poses (an episode store "
                                     f"written by pcflow collect has them)")
                bodies = object_bodies(self.source.metadata(self.split, episode_id))
                steps = np.linalg.norm(np.diff(poses[:, bodies][..., :3, 3], axis=0), axis=-1)  # (T, bodies)
                cache = {episode_id: (steps > threshold_m).any(axis=1)}
            moving.append(bool(cache[episode_id][start:start + self.length].any()))
        return np.asarray(moving, dtype=bool)

    @staticmethod
    def collate(windows: list[Window]) -> WindowBatch:
        return collate_windows(windows)


class TransitionDataset(WindowDataset):
    """Every transition ``(t, t+1)`` of every episode of ``split``; ``collate`` gives a
    ``TransitionBatch`` (with ``past_actions`` when ``action_history`` > 0, and
    ``previous_flow`` when ``previous_flow``)."""

    def __init__(self, source: EpisodeSource | str | Path, split: str, action_history: int = 0,
                 previous_flow: bool = False, cache: bool = False):
        super().__init__(source, split, length=1, stride=1, action_history=action_history,
                         previous_flow=previous_flow, cache=cache)

    @staticmethod
    def collate(windows: list[Window]) -> TransitionBatch:
        return collate_transitions(windows)
