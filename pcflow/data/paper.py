"""The FlowDreamer / IRASim episode folders: read, write, and random access for datasets.

Layout (the released Language Table data and the official loader)::

    root/{train,val,test}/<episode>/
        rgb.mp4          T+1 frames, H.264
        depth.tiff       (T+1, H, W) uint16 millimetres, 65535 = invalid, one page per frame
        flow.tiff        (T, H, W, 3) float16 metres, one page per step
        annotation.json  {"actions": T rows, "camera_intrinsics": 3x3,
                          "camera_poses": camera-to-world 4x4 (static camera) or T+1 of them}

**Flow frame.** The official ground truth is computed in the *world* frame
(unproject, apply ``T_world_camera``, move by ``P_{t+1} P_t^-1``, take
``new - old``) and the official reconstruction code adds the stored flow to
world-frame points (``points_world + flow`` in ``utils/reconstruction.py``),
so the files hold world-frame flow. pcflow keeps camera-frame flow; reading
and writing rotate it with the camera pose of frame t (``flow_frame="world"``,
the default). ``flow_frame="camera"`` reads/writes it untouched, for data made
in the camera frame.

The format has no flow mask and no segmentation: the reader marks flow valid
where frame t has depth, and segmentation is ``-1`` unless pcflow wrote the
optional ``segmentation.tiff``. pcflow also writes its extras (body poses,
states, metadata) under ``annotation.json["pcflow"]``; the official loader
ignores both.

Random access: the official loader decodes the whole TIFF stacks for every
sample. :class:`PaperFormat` memory-maps them (uncompressed TIFFs, which is
what ``tifffile.imwrite`` writes) and reads only the frames asked for; the
video is decoded once per episode and kept in a small per-process cache.
"""

from __future__ import annotations

import json
import shutil
import uuid
from collections import OrderedDict
from pathlib import Path
from typing import Literal

import numpy as np

from pcflow.camera import CameraIntrinsics
from pcflow.data.episode import Episode
from pcflow.data.store import SPLITS, EpisodeStoreError, episode_folders
from pcflow.data.window import Window, check_window_range
from pcflow.io import atomic_write_bytes

__all__ = ["PaperFormat", "read_paper_episode", "write_paper_episode", "is_paper_format",
           "depth_to_mm", "mm_to_depth"]

FlowFrame = Literal["world", "camera"]
_INVALID_MM = 65535
_FILES = ("rgb.mp4", "depth.tiff", "flow.tiff", "annotation.json")


def _check_flow_frame(flow_frame: str) -> None:
    if flow_frame not in ("world", "camera"):
        raise ValueError(f"flow_frame must be 'world' or 'camera', got {flow_frame!r}")


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """Metres to uint16 millimetres (rounded); 0 and depths beyond 65.534 m become 65535."""
    mm = np.round(depth.astype(np.float64) * 1000.0)
    invalid = (depth <= 0) | (mm >= _INVALID_MM)
    return np.where(invalid, _INVALID_MM, mm).astype(np.uint16)


def mm_to_depth(mm: np.ndarray) -> np.ndarray:
    """uint16 millimetres to float32 metres, 65535 -> 0 (invalid)."""
    return np.where(mm == _INVALID_MM, 0.0, mm.astype(np.float32) / 1000.0).astype(np.float32)


def _rotate_flow(flow: np.ndarray, T_world_camera: np.ndarray, to: FlowFrame) -> np.ndarray:
    """``(L, H, W, 3)`` flow between frames: camera of t <-> world, with ``(L, 4, 4)`` poses of t."""
    R = T_world_camera[:, :3, :3]
    # row vectors: f_world = f_cam R^T, f_cam = f_world R
    R = R.transpose(0, 2, 1) if to == "world" else R
    return np.einsum("lhwi,lij->lhwj", flow.astype(np.float64), R).astype(np.float32)


def is_paper_format(path: str | Path) -> bool:
    """Whether ``path`` has ``{train,val,test}/<episode>/annotation.json`` folders."""
    path = Path(path)
    return any(next((path / s).glob("*/annotation.json"), None) is not None for s in SPLITS if (path / s).is_dir())


# ---------------------------------------------------------------- writing
def _encode_video(path: Path, rgb: np.ndarray, video: str, fps: int) -> None:
    import imageio_ffmpeg

    T1, H, W, _ = rgb.shape
    if video == "lossless":
        codec, pix_fmt, params = "libx264rgb", "rgb24", ["-crf", "0", "-preset", "veryfast"]
    elif video == "h264":
        if H % 2 or W % 2:
            raise ValueError(f"video='h264' (yuv420p) needs an even image size, got {W}x{H}; use video='lossless'")
        codec, pix_fmt, params = "libx264", "yuv420p", ["-crf", "17"]
    else:
        raise ValueError(f"video must be 'h264' or 'lossless', got {video!r}")
    writer = imageio_ffmpeg.write_frames(str(path), (W, H), fps=fps, codec=codec, pix_fmt_in="rgb24",
                                         pix_fmt_out=pix_fmt, output_params=params, macro_block_size=1,
                                         ffmpeg_log_level="error")
    writer.send(None)
    for frame in rgb:
        writer.send(np.ascontiguousarray(frame))
    writer.close()


def write_paper_episode(folder: str | Path, episode: Episode, flow_frame: FlowFrame = "world",
                        video: Literal["h264", "lossless"] = "h264", fps: int = 10) -> Path:
    """Write ``episode`` as one paper-format folder, atomically (temp folder, then rename).

    Args:
        folder: the episode folder, e.g. ``root/train/000000`` (must not exist).
        flow_frame: the frame the written ``flow.tiff`` is in (see the module doc).
        video: ``"h264"`` (yuv420p, CRF 17, lossy; what the official data uses)
            or ``"lossless"`` (libx264rgb CRF 0, bit-exact RGB).
    """
    import tifffile

    _check_flow_frame(flow_frame)
    folder = Path(folder)
    if folder.exists():
        raise EpisodeStoreError(f"{folder} already exists")
    tmp = folder.parent / f".partial-{folder.name}-{uuid.uuid4().hex}"
    tmp.mkdir(parents=True)
    try:
        _encode_video(tmp / "rgb.mp4", episode.rgb, video, fps)
        tifffile.imwrite(tmp / "depth.tiff", depth_to_mm(episode.depth), photometric="minisblack")
        flow = np.where(episode.flow_valid[..., None], episode.flow, 0.0).astype(np.float32)
        if flow_frame == "world":
            flow = _rotate_flow(flow, episode.T_world_camera[:-1], to="world")
        tifffile.imwrite(tmp / "flow.tiff", flow.astype(np.float16), photometric="minisblack")
        if (episode.segmentation >= 0).any():
            tifffile.imwrite(tmp / "segmentation.tiff", episode.segmentation, photometric="minisblack")
        poses = episode.T_world_camera
        static = bool((poses == poses[0]).all())
        K = episode.intrinsics
        extras = {"flow_frame": flow_frame, "metadata": episode.metadata,
                  "body_poses": None if episode.body_poses is None else episode.body_poses.tolist(),
                  "states": None if episode.states is None else episode.states.tolist()}
        annotation = {
            "actions": episode.actions.astype(np.float64).tolist(),
            "camera_intrinsics": K.K.tolist(),
            # one pose for a static camera, as the official loader expects; else one per frame
            "camera_poses": poses[0].tolist() if static else poses.tolist(),
            "pcflow": extras,
        }
        atomic_write_bytes(tmp / "annotation.json", json.dumps(annotation).encode())
        tmp.rename(folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


# ---------------------------------------------------------------- reading
def _decode_video(path: Path) -> np.ndarray:
    """``(T+1, H, W, 3)`` uint8 RGB of an mp4 (OpenCV's FFmpeg, in-process)."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    frames = []
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    finally:
        capture.release()
    if not frames:
        raise EpisodeStoreError(f"{path} has no decodable video frames")
    return np.stack(frames)


class _TiffStack:
    """Frame access to a TIFF stack: a memory map if uncompressed, else page by page (compressed files)."""

    def __init__(self, path: Path):
        import tifffile

        self.path = path
        self._memmap, self._tif = None, None
        try:
            self._tif = tifffile.TiffFile(path)
            if self._tif.series[0].dataoffset is not None:  # uncompressed and contiguous: map it
                self._memmap = tifffile.memmap(path, mode="r")
                self._tif.close()
                self._tif = None
            self.shape = tuple((self._memmap if self._tif is None else self._tif.series[0]).shape)
        except Exception as e:
            raise EpisodeStoreError(f"{path} is not a readable TIFF stack: {type(e).__name__}: {e}") from e

    def read(self, index: slice) -> np.ndarray:
        try:
            if self._memmap is not None:
                return np.array(self._memmap[index])
            pages = range(self.shape[0])[index]
            return np.stack([self._tif.pages[i].asarray() for i in pages])
        except Exception as e:
            raise EpisodeStoreError(f"{self.path} is corrupt: {type(e).__name__}: {e}") from e


class _PaperEpisode:
    """One opened episode folder: annotation parsed, stacks mapped, video decoded lazily."""

    def __init__(self, folder: Path, flow_frame: FlowFrame):
        missing = [name for name in _FILES if not (folder / name).is_file()]
        if missing:
            raise EpisodeStoreError(f"episode {folder} is missing {missing}")
        try:
            annotation = json.loads((folder / "annotation.json").read_text())
            self.actions = np.asarray(annotation["actions"], dtype=np.float32)
            K = np.asarray(annotation["camera_intrinsics"], dtype=np.float64)
            poses = np.asarray(annotation["camera_poses"], dtype=np.float64)
        except (json.JSONDecodeError, KeyError, ValueError, TypeError) as e:
            raise EpisodeStoreError(f"{folder / 'annotation.json'} is invalid: {type(e).__name__}: {e}") from e
        self.folder = folder
        self.extras = annotation.get("pcflow") or {}
        self.flow_frame = flow_frame
        self.depth = _TiffStack(folder / "depth.tiff")
        self.flow = _TiffStack(folder / "flow.tiff")
        T = self.actions.shape[0]
        if self.actions.ndim != 2 or self.depth.shape[0] != T + 1 or self.flow.shape[:1] != (T,):
            raise EpisodeStoreError(f"episode {folder}: {T} actions need {T + 1} depth frames and {T} flows, got "
                                    f"depth {self.depth.shape} and flow {self.flow.shape}")
        H, W = self.depth.shape[1:3]
        self.intrinsics = CameraIntrinsics.from_matrix(K, width=W, height=H)
        if poses.shape == (4, 4):
            poses = np.repeat(poses[None], T + 1, axis=0)
        if poses.shape != (T + 1, 4, 4):
            raise EpisodeStoreError(f"{folder / 'annotation.json'}: camera_poses must be 4x4 or {T + 1} of them, "
                                    f"got shape {poses.shape}")
        self.T_world_camera = poses
        self._rgb: np.ndarray | None = None

    @property
    def rgb(self) -> np.ndarray:
        if self._rgb is None:
            rgb = _decode_video(self.folder / "rgb.mp4")
            if rgb.shape[:3] != (self.actions.shape[0] + 1, *self.intrinsics.size):
                raise EpisodeStoreError(f"{self.folder / 'rgb.mp4'} has frames {rgb.shape[:3]}, expected "
                                        f"{(self.actions.shape[0] + 1, *self.intrinsics.size)}")
            self._rgb = rgb
        return self._rgb

    def window(self, start: int, length: int) -> Window:
        check_window_range(self.folder.name, self.actions.shape[0], start, length)
        frames, steps = slice(start, start + length + 1), slice(start, start + length)
        depth = mm_to_depth(self.depth.read(frames))
        flow = self.flow.read(steps).astype(np.float32)
        T_wc = self.T_world_camera[frames]
        if self.flow_frame == "world":
            flow = _rotate_flow(flow, T_wc[:-1], to="camera")
        valid = (depth[:-1] > 0) & np.isfinite(flow).all(axis=-1)
        return Window(rgb=self.rgb[frames], depth=depth, flow=np.where(valid[..., None], flow, 0.0).astype(np.float32),
                      flow_valid=valid, actions=self.actions[steps], T_world_camera=T_wc,
                      intrinsics=self.intrinsics, episode_id=self.folder.name, start=start)

    def episode(self) -> Episode:
        import tifffile

        T = self.actions.shape[0]
        w = self.window(0, T)
        seg_path = self.folder / "segmentation.tiff"
        segmentation = (tifffile.imread(seg_path).astype(np.int32) if seg_path.is_file()
                        else np.full(w.depth.shape, -1, dtype=np.int32))
        extra = {name: None if self.extras.get(name) is None else np.asarray(self.extras[name], dtype=np.float64)
                 for name in ("body_poses", "states")}
        return Episode(rgb=w.rgb, depth=w.depth, segmentation=segmentation, flow=w.flow, flow_valid=w.flow_valid,
                       actions=w.actions, intrinsics=self.intrinsics, T_world_camera=w.T_world_camera,
                       metadata=dict(self.extras.get("metadata") or {}), **extra)


def read_paper_episode(folder: str | Path, flow_frame: FlowFrame = "world") -> Episode:
    """Read one paper-format episode folder as an :class:`Episode` (flow in the camera frame of t)."""
    _check_flow_frame(flow_frame)
    return _PaperEpisode(Path(folder), flow_frame).episode()


class PaperFormat:
    """A paper-format data set as an episode source for the datasets.

    Args:
        root: the folder holding ``train/``, ``val/``, ``test/``.
        flow_frame: the frame of the files' flow (see the module doc).
        cache_size: episodes kept open per process (each holds its decoded video).
    """

    def __init__(self, root: str | Path, flow_frame: FlowFrame = "world", cache_size: int = 8):
        _check_flow_frame(flow_frame)
        if cache_size < 1:
            raise ValueError(f"cache_size must be >= 1, got {cache_size}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise EpisodeStoreError(f"{self.root} does not exist")
        self.flow_frame = flow_frame
        self.cache_size = cache_size
        self._open: OrderedDict[tuple[str, str], _PaperEpisode] = OrderedDict()

    def episode_ids(self, split: str) -> list[str]:
        return episode_folders(self.root, split)

    def _episode(self, split: str, episode_id: str) -> _PaperEpisode:
        key = (split, episode_id)
        if key in self._open:
            self._open.move_to_end(key)
            return self._open[key]
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        opened = _PaperEpisode(self.root / split / episode_id, self.flow_frame)
        self._open[key] = opened
        if len(self._open) > self.cache_size:
            self._open.popitem(last=False)
        return opened

    def num_steps(self, split: str, episode_id: str) -> int:
        return int(self._episode(split, episode_id).actions.shape[0])

    def actions(self, split: str, episode_id: str) -> np.ndarray:
        """``(T, A)`` float32 (no frames are read)."""
        return self._episode(split, episode_id).actions

    def metadata(self, split: str, episode_id: str) -> dict:
        """The paper format records no task metadata (action bounds come from the data)."""
        return {}

    def read_window(self, split: str, episode_id: str, start: int, length: int) -> Window:
        return self._episode(split, episode_id).window(start, length)

    def read_episode(self, split: str, episode_id: str) -> Episode:
        return self._episode(split, episode_id).episode()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_open"] = OrderedDict()  # file maps stay in the process that opened them
        return state
