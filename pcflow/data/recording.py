"""Your own robot's RGB-D recordings: a folder layout a few lines of your code can write, read into episodes.

Layout (one folder per episode; ``T`` actions, ``T + 1`` frames of ``H x W``)::

    root/<episode>/                    or  root/{train,val,test}/<episode>/
        episode.json     {"intrinsics": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]   (or {"fx", "fy", "cx", "cy"}),
                          "metadata": {...}}                                     (optional, any JSON)
        actions.npy      (T, A) float: the action taken between frame t and t+1
        rgb/000000.png   T+1 8-bit RGB PNGs named by frame index   (or rgb.mp4 holding T+1 frames)
        depth/000000.png T+1 16-bit PNGs, millimetres, 0 = invalid (or depth/000000.npy, float metres,
                                                                    0 / NaN = invalid)
        poses.npy        optional: (T+1, 4, 4) camera-to-world poses, OpenCV axes (x right, y down,
                         z forward); one (4, 4) or no file: a static camera
        segmentation.npy optional: (T+1, H, W) integer object id per pixel, -1 = none

* Frames are numbered from 0 without gaps (``000000.png``, ``000001.png``,
  ...; any zero padding). ``depth/`` holds PNGs or NPYs, not both.
* Without split folders the episodes (sorted by name) are split by
  ``assign_splits`` (``split_fractions``, default
  80/10/10): add later episodes under names that sort after the earlier ones
  and no episode changes split.
* ``metadata`` is copied into the episode; ``action_low`` / ``action_high``
  there (lists of ``A`` numbers) are the bounds ``pcflow train`` normalises
  actions by (else the training actions' min/max).
* A recording has no scene flow: its episodes have ``flow_valid`` all False
  (``metadata["flow_source"] = "none"``) until flow is estimated
  (``pcflow.data.estimate.estimate_episode_flow``, ``pcflow convert
  --estimate-flow``).
* **No depth sensor**: leave out ``depth/`` and pass a local Depth Anything
  (V2, *metric*) model folder as ``depth_model`` (``pcflow convert
  --depth-model DIR``): depth is predicted per frame
  (``DepthAnythingEstimator``,
  ``metadata["depth_source"] = "model"``). Nothing is ever downloaded.

Every problem of an episode folder (a missing or unreadable file, the wrong
number of frames, a wrong dtype or size, depth that looks like the wrong unit)
raises ``EpisodeStoreError`` naming the file and the fix.
"""

from __future__ import annotations

import json
import shutil
import uuid
from pathlib import Path
from typing import Literal

import numpy as np

from pcflow._checks import MAX_MEDIAN_DEPTH_M
from pcflow.data.depth_model import DepthAnythingEstimator
from pcflow.data.episode import Episode, field_layouts, layout_mismatch, trajectory_problem
from pcflow.data.paper import _decode_video, _encode_video, depth_to_mm
from pcflow.data.store import SPLITS, EpisodeStoreError, assign_splits, episode_folders
from pcflow.errors import file_message
from pcflow.geometry.camera import CameraIntrinsics
from pcflow.io import read_json

__all__ = ["RecordingFormat", "read_recording_episode", "write_recording_episode", "is_recording",
           "check_depth_model", "RECORDING_FILE"]

#: The file that marks a recording's episode folder.
RECORDING_FILE = "episode.json"
_FIX_JSON = 'write it as {"intrinsics": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]} (see docs/data.md, "Your own data")'
#: frames converted per depth-model call
_DEPTH_BATCH = 8


def _fail(path: Path, problem: str, fix: str, cause: BaseException | None = None):
    raise EpisodeStoreError(file_message(path, problem, fix), path) from cause


def _flat_episodes(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")
                  and (p / RECORDING_FILE).is_file()) if root.is_dir() else []


def _split_episodes(root: Path) -> dict[str, list[str]]:
    return {s: [e for e in episode_folders(root, s) if (root / s / e / RECORDING_FILE).is_file()] for s in SPLITS}


def is_recording(path: str | Path) -> bool:
    """Whether ``path`` holds ``<episode>/episode.json`` or ``{train,val,test}/<episode>/episode.json`` folders."""
    path = Path(path)
    return bool(_flat_episodes(path)) or any(_split_episodes(path).values())


# ---------------------------------------------------------------- depth from a model
def check_depth_model(path: str | Path) -> Path:
    """Check ``path`` is a local transformers model folder (``config.json`` + safetensors weights); returns it.

    Raises ``FileNotFoundError`` for a missing folder or file and
    ``EpisodeStoreError`` for pickled-only weights or a
    relative-depth Depth Anything model (its output is not metres).
    pcflow never downloads a model: the fix says how to get one yourself.
    """
    path = Path(path)
    get = ("download a Depth Anything V2 *metric* model yourself (e.g. huggingface-cli download "
           "depth-anything/Depth-Anything-V2-Metric-Indoor-Small-hf --local-dir DIR) and pass that folder; "
           "pcflow never downloads models")
    if not path.is_dir():
        raise FileNotFoundError(f"no depth model folder at {str(path)!r}: {get}")
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"{path} has no config.json, so it is not a transformers model folder: {get}")
    if not any(path.glob("*.safetensors")) and not (path / "model.safetensors.index.json").is_file():
        pickles = sorted(p.name for p in path.iterdir() if p.suffix in (".bin", ".pt", ".pth", ".ckpt"))
        if pickles:
            raise EpisodeStoreError(f"{path} holds only pickled weights {pickles}, which pcflow does not load "
                                    "(unpickling runs code): get the safetensors version of the model", path)
        raise FileNotFoundError(f"{path} has no weights (*.safetensors): {get}")
    config = read_json(path / "config.json", "re-download the model folder", error=EpisodeStoreError)
    if config.get("model_type") == "depth_anything" and config.get("depth_estimation_type", "relative") != "metric":
        raise EpisodeStoreError(file_message(path / "config.json", "is a relative-depth Depth Anything model (its "
                                             "output is affine-invariant inverse depth, not metres)",
                                             f"use a metric one: {get}"), path)
    return path


class _DepthModel:
    """A ``DepthAnythingEstimator`` loaded on first use, run in batches."""

    def __init__(self, path: str | Path):
        self.path = check_depth_model(path)
        self._estimator = None

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """``(N, H, W, 3)`` uint8 -> ``(N, H, W)`` float32 metres."""
        import torch

        if self._estimator is None:

            self._estimator = DepthAnythingEstimator(self.path)
        out = []
        with torch.no_grad():
            for i in range(0, len(rgb), _DEPTH_BATCH):
                x = torch.from_numpy(np.ascontiguousarray(rgb[i:i + _DEPTH_BATCH])).permute(0, 3, 1, 2).float() / 255
                out.append(self._estimator(x)[:, 0].numpy())
        depth = np.concatenate(out).astype(np.float32)
        return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


# ---------------------------------------------------------------- reading
def _frame_files(folder: Path, suffixes: tuple[str, ...], what: str) -> list[Path]:
    """The frame files of ``folder``, in frame order; their names must be the indices 0..N-1."""
    files = [p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")]
    kinds = sorted({p.suffix.lower() for p in files})
    if not files:
        _fail(folder, f"holds no {what} frames", f"write one {'/'.join(suffixes)} file per frame, named 000000, 000001, ...")
    if len(kinds) > 1 or kinds[0] not in suffixes:
        _fail(folder, f"holds {kinds} files", f"{what} frames are {' or '.join(suffixes)} files, one kind per folder")
    try:
        numbered = sorted((int(p.stem), p) for p in files)
    except ValueError:
        bad = next(p.name for p in files if not p.stem.isdigit())
        _fail(folder / bad, "is not named by its frame index", "name the frames 000000, 000001, ... (the index)")
    indices = [i for i, _ in numbered]
    if indices != list(range(len(files))):
        missing = sorted(set(range(max(indices) + 1)) - set(indices))[:5]
        _fail(folder, f"has frames numbered {indices[0]}..{indices[-1]} with gaps or repeats (missing {missing})",
              "number the frames 0, 1, 2, ... without gaps")
    return [p for _, p in numbered]


def _read_png(path: Path, modes: tuple[str, ...], fix: str) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as image:
            image.load()
            mode, array = image.mode, np.asarray(image)
    except Exception as e:  # PIL raises several types for damaged files
        _fail(path, f"is not a readable image ({type(e).__name__}: {e})", "re-write the file", e)
    if mode not in modes:
        _fail(path, f"is a {mode!r} image", fix)
    return array


def _read_npy(path: Path, fix: str = "re-write it with numpy.save") -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except Exception as e:
        _fail(path, f"is not a readable .npy array ({type(e).__name__}: {e})", fix, e)


def _stack(path: Path, frames: list[np.ndarray]) -> np.ndarray:
    shapes = sorted({f.shape for f in frames})
    if len(shapes) > 1:
        _fail(path, f"holds frames of different sizes {shapes}", "write every frame at one size")
    return np.stack(frames)


def _read_rgb(folder: Path) -> np.ndarray:
    video, frames = folder / "rgb.mp4", folder / "rgb"
    if video.is_file() and frames.is_dir():
        _fail(folder, "has both rgb/ and rgb.mp4", "keep one of them")
    if video.is_file():

        return _decode_video(video)
    if not frames.is_dir():
        _fail(folder, "has no colour frames (rgb/ or rgb.mp4)", "write rgb/000000.png, ... (8-bit RGB) or rgb.mp4")
    files = _frame_files(frames, (".png",), "colour")
    fix = "save the frames as 8-bit RGB PNGs ((H, W, 3) uint8, RGB order: cv2.imwrite expects BGR)"
    return _stack(frames, [_read_png(p, ("RGB",), fix) for p in files])


def _read_depth(folder: Path) -> np.ndarray | None:
    """``(N, H, W)`` float32 metres (0 = invalid), or None when the episode has no ``depth/``."""
    frames = folder / "depth"
    if not frames.is_dir():
        return None
    files = _frame_files(frames, (".png", ".npy"), "depth")
    if files[0].suffix.lower() == ".png":
        fix = "save depth as 16-bit PNGs of millimetres (uint16, 0 = invalid), or as float32 metres in .npy files"
        mm = _stack(frames, [_read_png(p, ("I;16", "I;16B", "I;16L"), fix).astype(np.uint16) for p in files])
        depth = mm.astype(np.float32) / 1000.0
        valid = depth[0][depth[0] > 0]
        if valid.size and np.median(valid) < 0.01:
            _fail(files[0], f"holds depth whose median is {np.median(valid) * 1000:.3g} (1 = 1 mm): that looks like "
                            "metres (or another unit) stored as integers", "store millimetres in 16-bit PNGs "
                            "(np.round(metres * 1000).astype(np.uint16)), or float metres in .npy files")
        return depth
    arrays = []
    for p in files:
        array = _read_npy(p)
        if array.dtype.kind != "f" or array.ndim != 2:
            _fail(p, f"holds a {array.dtype} array of shape {array.shape}",
                  "save each depth frame as an (H, W) float array of metres (np.save(path, depth.astype(np.float32)))")
        finite = np.isfinite(array)
        if (array[finite] < 0).any():
            _fail(p, f"has negative depth (minimum {array[finite].min():.4g})", "mark invalid pixels with 0 or NaN")
        arrays.append(np.where(finite, array, 0.0).astype(np.float32))
    depth = _stack(frames, arrays)
    valid = depth[0][depth[0] > 0]
    if valid.size and np.median(valid) > MAX_MEDIAN_DEPTH_M:
        _fail(files[0], f"holds depth whose median is {np.median(valid):.4g}: .npy depth is metres, and this looks "
                        f"like millimetres (more than {MAX_MEDIAN_DEPTH_M:g} m)",
              "divide it by 1000, or save millimetres as 16-bit PNGs")
    return depth


def _intrinsics(path: Path, value, width: int, height: int) -> CameraIntrinsics:
    try:
        if isinstance(value, dict):
            missing = [k for k in ("fx", "fy", "cx", "cy") if k not in value]
            if missing:
                raise ValueError(f"it has no {missing}")
            value = [[value["fx"], 0.0, value["cx"]], [0.0, value["fy"], value["cy"]], [0.0, 0.0, 1.0]]
        return CameraIntrinsics.from_matrix(np.asarray(value, dtype=np.float64), width=width, height=height)
    except (ValueError, TypeError) as e:
        _fail(path, f"has invalid 'intrinsics' for the {width}x{height} frames ({e})", _FIX_JSON, e)


def read_recording_episode(folder: str | Path, depth_model: str | Path | _DepthModel | None = None) -> Episode:
    """One episode folder of the layout in the module docstring, as an ``Episode`` without flow.

    Args:
        folder: the episode folder.
        depth_model: a local Depth Anything folder, used when the episode has no ``depth/``.

    Returns:
        the episode: flow 0 and ``flow_valid`` all False, segmentation -1
        without ``segmentation.npy``, ``T_world_camera`` identity for a static
        camera; metadata: the recording's, ``flow_source`` ``"none"`` and
        ``depth_source`` ``"sensor"`` or ``"model"``.
    """
    folder = Path(folder)
    path = folder / RECORDING_FILE
    if not path.is_file():
        raise EpisodeStoreError(f"{folder} is not a recording's episode folder: it has no {RECORDING_FILE} "
                                "(see docs/data.md, \"Your own data\")", folder)
    info = read_json(path, _FIX_JSON, keys=("intrinsics",), error=EpisodeStoreError)
    metadata = info.get("metadata", {})
    if not isinstance(metadata, dict):
        _fail(path, f"has a 'metadata' that is a {type(metadata).__name__}", "make it a JSON object (or leave it out)")
    if not (folder / "actions.npy").is_file():
        _fail(folder, "has no actions.npy", "save the (T, A) actions with numpy.save(folder / 'actions.npy', actions)")
    actions = _read_npy(folder / "actions.npy")
    if actions.ndim != 2 or actions.shape[0] < 1 or actions.dtype.kind not in "fiu":
        _fail(folder / "actions.npy", f"holds a {actions.dtype} array of shape {actions.shape}",
              "save the actions as a (T, A) float array, T >= 1 (the action between frame t and t+1)")
    T = actions.shape[0]
    rgb = _read_rgb(folder)
    rgb_path = folder / ("rgb.mp4" if (folder / "rgb.mp4").is_file() else "rgb")
    if rgb.shape[0] != T + 1:
        _fail(rgb_path, f"has {rgb.shape[0]} frames, but actions.npy holds T = {T} actions",
              f"record T+1 = {T + 1} frames: one before the first action and one after each")
    H, W = rgb.shape[1:3]
    depth = _read_depth(folder)
    depth_source = "sensor"
    if depth is None:
        if depth_model is None:
            _fail(folder, "has no depth/ folder", "record depth (depth/000000.png, 16-bit millimetres), or pass a "
                                                  "local Depth Anything V2 metric model folder as depth_model "
                                                  "(pcflow convert --depth-model DIR)")
        model = depth_model if isinstance(depth_model, _DepthModel) else _DepthModel(depth_model)
        depth, depth_source = model(rgb), "model"
        metadata = {**metadata, "depth_model": str(model.path)}
    layouts = field_layouts(T, H, W)
    problem = layout_mismatch("depth", depth.shape, depth.dtype, layouts["depth"], check_dtype=False)
    if problem:
        _fail(folder / "depth", f"does not fit the colour frames: {problem} (T+1 frames of {H}x{W})",
              "write one depth frame per colour frame, at the colour frames' size (register depth to colour)")
    K = _intrinsics(path, info["intrinsics"], W, H)
    poses = np.repeat(np.eye(4)[None], T + 1, axis=0)
    if (folder / "poses.npy").is_file():
        poses = _read_npy(folder / "poses.npy").astype(np.float64)
        if poses.shape == (4, 4):
            poses = np.repeat(poses[None], T + 1, axis=0)
        if poses.shape != (T + 1, 4, 4):
            _fail(folder / "poses.npy", f"has shape {poses.shape}",
                  f"save T+1 = {T + 1} camera-to-world poses (T+1, 4, 4), one (4, 4) for a static camera, or no file")
    problem = trajectory_problem(actions.astype(np.float32), poses)
    if problem:
        where = folder / ("actions.npy" if problem.startswith("actions") else "poses.npy")
        _fail(where, f"is inconsistent: {problem}", "fix the values (poses are rigid camera-to-world 4x4 matrices)")
    segmentation = np.full((T + 1, H, W), -1, dtype=np.int32)
    if (folder / "segmentation.npy").is_file():
        seg = _read_npy(folder / "segmentation.npy")
        if seg.dtype.kind not in "iu" or seg.shape != (T + 1, H, W):
            _fail(folder / "segmentation.npy", f"holds a {seg.dtype} array of shape {seg.shape}",
                  f"save (T+1, H, W) = {(T + 1, H, W)} integer object ids (-1 = none), or leave the file out")
        segmentation = seg.astype(np.int32)
    try:
        return Episode(rgb=rgb, depth=depth.astype(np.float32), segmentation=segmentation,
                       flow=np.zeros((T, H, W, 3), np.float32), flow_valid=np.zeros((T, H, W), bool),
                       actions=actions.astype(np.float32), intrinsics=K, T_world_camera=poses,
                       metadata={**json.loads(json.dumps(metadata)), "flow_source": "none",
                                 "depth_source": depth_source})
    except ValueError as e:
        _fail(folder, f"does not make a valid episode ({e})", "fix the file the message names")


class RecordingFormat:
    """A recording (the module docstring's layout) as an episode source for ``pcflow convert``.

    Args:
        root: the folder holding the episode folders (or ``train/``, ``val/``, ``test/`` with them).
        depth_model: a local Depth Anything folder for episodes without ``depth/`` (checked here).
        split_fractions: train, val, test shares of a recording without split folders.
    """

    def __init__(self, root: str | Path, depth_model: str | Path | None = None,
                 split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)):
        self.root = Path(root)
        flat, split = _flat_episodes(self.root), _split_episodes(self.root)
        if not flat and not any(split.values()):
            raise EpisodeStoreError(f"{self.root} holds no recording episodes (<episode>/{RECORDING_FILE} or "
                                    f"{{train,val,test}}/<episode>/{RECORDING_FILE})", self.root)
        if flat and any(split.values()):
            raise EpisodeStoreError(f"{self.root} has episodes both directly inside it ({flat[:3]}...) and in split "
                                    "folders: put all of them in train/, val/, test/, or none", self.root)
        self.split_fractions = tuple(float(f) for f in split_fractions)
        if flat:
            splits = assign_splits(len(flat), self.split_fractions)
            self._ids = {s: [e for e, k in zip(flat, splits) if k == s] for s in SPLITS}
            self._folders = {(s, e): self.root / e for s in SPLITS for e in self._ids[s]}
        else:
            self._ids = split
            self._folders = {(s, e): self.root / s / e for s in SPLITS for e in split[s]}
        self.depth_model = None if depth_model is None else _DepthModel(depth_model)

    def episode_ids(self, split: str) -> list[str]:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        return list(self._ids[split])

    def read_episode(self, split: str, episode_id: str) -> Episode:
        if (split, episode_id) not in self._folders:
            raise EpisodeStoreError(f"{self.root} has no episode {episode_id!r} in split {split!r}", self.root)
        return read_recording_episode(self._folders[(split, episode_id)], self.depth_model)


# ---------------------------------------------------------------- writing
def write_recording_episode(folder: str | Path, episode: Episode, rgb: Literal["png", "mp4"] = "png",
                            depth: Literal["png", "npy"] = "png", segmentation: bool = False) -> Path:
    """Write ``episode``'s recorded parts in the recording layout, atomically (temp folder, then rename).

    What a robot records, and nothing else: frames, depth, intrinsics, camera
    poses (none for a static camera), actions, metadata; optionally the
    segmentation. No flow, body poses or simulator states: a simulated
    episode written this way is a recording without its ground truth.

    Args:
        folder: the episode folder (must not exist).
        rgb: ``"png"`` (lossless) or ``"mp4"`` (H.264, lossy; even sizes).
        depth: ``"png"`` (16-bit millimetres) or ``"npy"`` (float32 metres).
        segmentation: also write ``segmentation.npy``.
    """
    from PIL import Image


    folder = Path(folder)
    if folder.exists():
        raise EpisodeStoreError(f"{folder} already exists", folder)
    if rgb not in ("png", "mp4") or depth not in ("png", "npy"):
        raise ValueError(f"rgb must be 'png' or 'mp4' and depth 'png' or 'npy', got {rgb!r} and {depth!r}")
    tmp = folder.parent / f".partial-{folder.name}-{uuid.uuid4().hex}"
    (tmp / "depth").mkdir(parents=True)
    try:
        if rgb == "mp4":
            _encode_video(tmp / "rgb.mp4", episode.rgb, "h264", fps=10)
        else:
            (tmp / "rgb").mkdir()
            for t, frame in enumerate(episode.rgb):
                Image.fromarray(frame).save(tmp / "rgb" / f"{t:06d}.png")
        for t, frame in enumerate(episode.depth):
            if depth == "png":  # depth_to_mm marks invalid as 65535 (the paper format); here 0 is invalid
                mm = depth_to_mm(frame)
                Image.fromarray(np.where(mm == 65535, 0, mm).astype(np.uint16)).save(tmp / "depth" / f"{t:06d}.png")
            else:
                np.save(tmp / "depth" / f"{t:06d}.npy", frame.astype(np.float32))
        np.save(tmp / "actions.npy", episode.actions)
        poses = episode.T_world_camera
        if not (poses == np.eye(4)).all():
            np.save(tmp / "poses.npy", poses[0] if (poses == poses[0]).all() else poses)
        if segmentation:
            np.save(tmp / "segmentation.npy", episode.segmentation)
        metadata = {k: v for k, v in episode.metadata.items()
                    if k not in ("flow_source", "flow_estimation", "depth_source", "depth_model")}
        info = {"intrinsics": episode.intrinsics.K.tolist(), "metadata": metadata}
        (tmp / RECORDING_FILE).write_text(json.dumps(info, indent=1))
        tmp.rename(folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder
