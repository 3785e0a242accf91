"""The FlowDreamer / IRASim episode folders: read, write, and random access for datasets.

Layout (the released Language Table data and the official loader)::

    root/{train,val,test}/<episode>/
        rgb.mp4          T+1 frames, H.264
        depth.tiff       (T+1, H, W) uint16 millimetres, 65535 = invalid, one page per frame
        flow.tiff        (T, H, W, 3) float16 metres, one page per step (pcflow convert: optional)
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

**Depth files.** The format's ``depth.tiff`` is uint16 millimetres (65535 =
invalid). A *float* ``depth.tiff`` (float16/32/64) is read as metres, not
divided by 1000: 0, NaN and inf are invalid, negative values are refused, and
a file whose valid median exceeds ``MAX_MEDIAN_DEPTH_M``
(millimetres stored as floats) is refused with the fix. A ``UserWarning``
says so once per data set. Other dtypes are refused.

**Errors.** Every problem of an episode folder (a missing, truncated or
damaged file, bad JSON or a missing key in ``annotation.json``, an array of the
wrong size, invalid intrinsics or poses) raises
``EpisodeStoreError`` naming the file and the fix.

The format has no flow mask and no segmentation: the reader marks flow valid
where frame t has depth, and segmentation is ``-1`` unless pcflow wrote the
optional ``segmentation.tiff``.

**Without flow.** A data set recorded without ``flow.tiff`` is read by
``pcflow convert`` (``require_flow=False``): its episodes get ``flow_valid``
all False and ``metadata["flow_source"] = "none"``, unless the conversion
estimates the flow (``--estimate-flow``). Everywhere else (training straight
from the folder) the file is required. pcflow also writes its extras (body poses,
states, metadata) under ``annotation.json["pcflow"]``; the official loader
ignores both.

Random access: the official loader decodes the whole TIFF stacks for every
sample. ``PaperFormat`` memory-maps them (uncompressed TIFFs, which is
what ``tifffile.imwrite`` writes) and reads only the frames asked for; the
video is decoded once per episode and kept in a small per-process cache.
"""

from __future__ import annotations

import json
import shutil
import uuid
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Literal, NoReturn

import numpy as np

from pcflow._checks import MAX_MEDIAN_DEPTH_M, _median_valid
from pcflow.data.episode import Episode, field_layouts, layout_mismatch, trajectory_problem
from pcflow.data.store import SPLITS, EpisodeStoreError, episode_folders
from pcflow.data.window import Window, check_window_range
from pcflow.errors import file_message
from pcflow.geometry.camera import CameraIntrinsics
from pcflow.io import atomic_write_bytes, read_json

__all__ = ["PaperFormat", "read_paper_episode", "write_paper_episode", "is_paper_format",
           "depth_to_mm", "mm_to_depth"]

FlowFrame = Literal["world", "camera"]
_INVALID_MM = 65535
_FILES = ("rgb.mp4", "depth.tiff", "flow.tiff", "annotation.json")
_ANNOTATION_KEYS = ("actions", "camera_intrinsics", "camera_poses")
#: The fix for a damaged file of an episode folder.
_RECOPY = "the file is truncated, damaged or from another episode: re-copy the episode folder (or re-write it with " \
          "pcflow convert)"
#: data-set roots whose float depth files were noted (one warning per root and process)
_NOTED_FLOAT_DEPTH: set[Path] = set()


def _fail(path: Path, problem: str, fix: str = _RECOPY, cause: BaseException | None = None) -> NoReturn:
    """Raise the reader's error: ``"<path> <problem>: <fix>"``."""
    raise EpisodeStoreError(file_message(path, problem, fix), path) from cause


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
        _fail(path, "has no decodable video frames")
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
            source = self._memmap if self._tif is None else self._tif.series[0]
            self.shape, self.dtype = tuple(source.shape), np.dtype(source.dtype)
        except Exception as e:
            _fail(path, f"is not a readable TIFF stack ({type(e).__name__}: {e})", cause=e)

    def read(self, index: slice) -> np.ndarray:
        try:
            if self._memmap is not None:
                return np.array(self._memmap[index])
            pages = range(self.shape[0])[index]
            return np.stack([self._tif.pages[i].asarray() for i in pages])
        except Exception as e:
            _fail(self.path, f"is corrupt ({type(e).__name__}: {e})", cause=e)


def _check_layout(path: Path, name: str, stack: _TiffStack, expected, what: str) -> None:
    """A TIFF stack's shape must match its ``field_layouts`` entry (dtypes are checked by the caller)."""
    problem = layout_mismatch(name, stack.shape, stack.dtype, expected, check_dtype=False)
    if problem:
        _fail(path, f"does not fit the episode: {problem} ({what})")


def _annotation_array(path: Path, annotation: dict, key: str, dtype) -> np.ndarray:
    try:
        return np.asarray(annotation[key], dtype=dtype)
    except (ValueError, TypeError) as e:
        _fail(path, f"has an invalid {key!r}: it must be a (nested) list of numbers ({e})", cause=e)


class _PaperEpisode:
    """One opened episode folder: annotation parsed, stacks mapped, every array checked against T, H, W;
    the video decoded lazily."""

    def __init__(self, folder: Path, flow_frame: FlowFrame, require_flow: bool = True):
        missing = [name for name in _FILES if not (folder / name).is_file()
                   and (require_flow or name != "flow.tiff")]
        if missing:
            fix = " (data recorded without flow: pcflow convert it into a store, --estimate-flow estimates the flow)" \
                if missing == ["flow.tiff"] else ""
            raise EpisodeStoreError(f"episode {folder} is missing {missing}: re-copy the episode folder (a paper-"
                                    f"format episode has {list(_FILES)}){fix}", folder)
        path = folder / "annotation.json"
        annotation = read_json(path, _RECOPY, keys=_ANNOTATION_KEYS, error=EpisodeStoreError)
        self.actions = _annotation_array(path, annotation, "actions", np.float32)
        if self.actions.ndim != 2 or self.actions.shape[0] < 1:
            _fail(path, f"has invalid 'actions': they must be T >= 1 rows of A numbers, got shape {self.actions.shape}")
        K = _annotation_array(path, annotation, "camera_intrinsics", np.float64)
        poses = _annotation_array(path, annotation, "camera_poses", np.float64)
        self.folder = folder
        extras = annotation.get("pcflow") or {}
        self.extras = extras if isinstance(extras, dict) else {}
        self.flow_frame = flow_frame
        self.depth = _TiffStack(folder / "depth.tiff")
        self.flow = _TiffStack(folder / "flow.tiff") if (folder / "flow.tiff").is_file() else None
        T = self.actions.shape[0]
        if len(self.depth.shape) != 3:
            _fail(self.depth.path, f"must be a stack of T+1 = {T + 1} (H, W) depth images, got shape {self.depth.shape}")
        H, W = self.depth.shape[1:3]
        layouts = field_layouts(T, H, W)
        what = f"{T} actions in annotation.json, {H}x{W} depth images"
        _check_layout(self.depth.path, "depth", self.depth, layouts["depth"], what)
        if self.flow is not None:
            _check_layout(self.flow.path, "flow", self.flow, layouts["flow"], what)
        self.float_depth = self.depth.dtype.kind == "f"
        if self.depth.dtype != np.uint16 and not self.float_depth:
            _fail(self.depth.path, f"must hold uint16 millimetres (65535 = invalid) or float metres, got dtype "
                                   f"{self.depth.dtype}", "convert it with pcflow.data.paper.depth_to_mm(metres)")
        if self.flow is not None and self.flow.dtype.kind != "f":
            _fail(self.flow.path, f"must hold float scene flow in metres (the format: float16), got dtype "
                                  f"{self.flow.dtype}", "re-write it as float16 metres")
        self.segmentation = None
        if (folder / "segmentation.tiff").is_file():
            self.segmentation = _TiffStack(folder / "segmentation.tiff")
            _check_layout(self.segmentation.path, "segmentation", self.segmentation, layouts["segmentation"], what)
        try:
            self.intrinsics = CameraIntrinsics.from_matrix(K, width=W, height=H)
        except ValueError as e:
            _fail(path, f"has invalid 'camera_intrinsics' for the {W}x{H} images ({e})",
                  "fix the 3x3 matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (fx, fy > 0) or re-copy the file", e)
        if poses.shape == (4, 4):
            poses = np.repeat(poses[None], T + 1, axis=0)
        if poses.shape != (T + 1, 4, 4):
            _fail(path, f"has invalid 'camera_poses': they must be one 4x4 pose or T+1 = {T + 1} of them, got shape "
                        f"{poses.shape}")
        problem = trajectory_problem(self.actions, poses)
        if problem:
            _fail(path, f"is inconsistent: {problem}", "fix the values or re-copy the file")
        self.T_world_camera = poses
        if self.float_depth:
            self._note_float_depth()
        self._rgb: np.ndarray | None = None

    def _note_float_depth(self) -> None:
        """Float depth is metres: refuse it when it looks like millimetres; say once per data set how it is read."""
        import torch


        first = self.depth.read(slice(0, 1))[0].astype(np.float32)
        median = _median_valid(torch.from_numpy(np.where(np.isfinite(first), first, 0.0)))
        if median is not None and median > MAX_MEDIAN_DEPTH_M:
            _fail(self.depth.path, f"holds {self.depth.dtype} depth whose median valid value is {median:.4g}: float "
                                   f"depth is read as metres, and this looks like millimetres (more than "
                                   f"{MAX_MEDIAN_DEPTH_M:g} m)", "store uint16 millimetres (the format; "
                                   "pcflow.data.paper.depth_to_mm) or float metres")
        root = self.folder.parent.parent
        if root not in _NOTED_FLOAT_DEPTH:
            _NOTED_FLOAT_DEPTH.add(root)
            warnings.warn(f"{self.depth.path} (and any other float depth.tiff under {root}) holds {self.depth.dtype} "
                          "depth: pcflow reads float depth as metres (0, NaN and inf = invalid), not as the format's "
                          "uint16 millimetres", UserWarning, stacklevel=4)

    def _depth_metres(self, frames: slice) -> np.ndarray:
        raw = self.depth.read(frames)
        if not self.float_depth:
            return mm_to_depth(raw)
        finite = np.isfinite(raw)
        if (raw[finite] < 0).any():
            _fail(self.depth.path, f"has negative depth (minimum {raw[finite].min():.4g}) in frames "
                                   f"{frames.start}..{frames.stop - 1}: float depth is metres >= 0 (0, NaN = invalid)",
                  "mark invalid pixels with 0 or NaN")
        return np.where(finite, raw, 0.0).astype(np.float32)

    @property
    def rgb(self) -> np.ndarray:
        if self._rgb is None:
            rgb = _decode_video(self.folder / "rgb.mp4")
            expected = (self.actions.shape[0] + 1, *self.intrinsics.size)
            if rgb.shape[:3] != expected:
                _fail(self.folder / "rgb.mp4", f"has {rgb.shape[0]} frames of {rgb.shape[1]}x{rgb.shape[2]} (H x W), "
                                               f"expected T+1 = {expected[0]} frames of {expected[1]}x{expected[2]} "
                                               "(the actions and depth.tiff)")
            self._rgb = rgb
        return self._rgb

    def window(self, start: int, length: int) -> Window:
        check_window_range(self.folder.name, self.actions.shape[0], start, length)
        frames, steps = slice(start, start + length + 1), slice(start, start + length)
        depth = self._depth_metres(frames)
        T_wc = self.T_world_camera[frames]
        if self.flow is None:  # recorded without flow: none of it is known
            flow = np.zeros((*depth[:-1].shape, 3), np.float32)
            valid = np.zeros(depth[:-1].shape, bool)
        else:
            flow = self.flow.read(steps).astype(np.float32)
            if self.flow_frame == "world":
                flow = _rotate_flow(flow, T_wc[:-1], to="camera")
            valid = (depth[:-1] > 0) & np.isfinite(flow).all(axis=-1)
        return Window(rgb=self.rgb[frames], depth=depth, flow=np.where(valid[..., None], flow, 0.0).astype(np.float32),
                      flow_valid=valid, actions=self.actions[steps], T_world_camera=T_wc,
                      intrinsics=self.intrinsics, episode_id=self.folder.name, start=start)

    def episode(self) -> Episode:
        T = self.actions.shape[0]
        w = self.window(0, T)
        segmentation = (self.segmentation.read(slice(None)).astype(np.int32) if self.segmentation is not None
                        else np.full(w.depth.shape, -1, dtype=np.int32))
        path = self.folder / "annotation.json"
        metadata = dict(self.extras.get("metadata") or {})
        if self.flow is None:
            metadata["flow_source"] = "none"
        extra = {}
        for name in ("body_poses", "states"):
            value = self.extras.get(name)
            extra[name] = None if value is None else _annotation_array(path, self.extras, name, np.float64)
        try:
            return Episode(rgb=w.rgb, depth=w.depth, segmentation=segmentation, flow=w.flow, flow_valid=w.flow_valid,
                           actions=w.actions, intrinsics=self.intrinsics, T_world_camera=w.T_world_camera,
                           metadata=metadata, **extra)
        except (ValueError, TypeError) as e:
            _fail(path, f"has invalid pcflow extras ({e})", "delete its 'pcflow' entry or re-copy the file", e)


def read_paper_episode(folder: str | Path, flow_frame: FlowFrame = "world", require_flow: bool = True) -> Episode:
    """Read one paper-format episode folder as an ``Episode`` (flow in the camera frame of t).

    ``require_flow=False`` also reads a folder without ``flow.tiff`` (``flow_valid`` all False).
    """
    _check_flow_frame(flow_frame)
    return _PaperEpisode(Path(folder), flow_frame, require_flow).episode()


class PaperFormat:
    """A paper-format data set as an episode source for the datasets.

    Args:
        root: the folder holding ``train/``, ``val/``, ``test/``.
        flow_frame: the frame of the files' flow (see the module doc).
        cache_size: episodes kept open per process (each holds its decoded video).
        require_flow: refuse episodes without ``flow.tiff`` (False: read them with no valid flow).
    """

    def __init__(self, root: str | Path, flow_frame: FlowFrame = "world", cache_size: int = 8,
                 require_flow: bool = True):
        _check_flow_frame(flow_frame)
        if cache_size < 1:
            raise ValueError(f"cache_size must be >= 1, got {cache_size}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise EpisodeStoreError(f"{self.root} does not exist")
        self.flow_frame = flow_frame
        self.cache_size = cache_size
        self.require_flow = require_flow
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
        opened = _PaperEpisode(self.root / split / episode_id, self.flow_frame, self.require_flow)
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
