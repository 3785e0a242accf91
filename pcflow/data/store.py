"""The episode store: a zarr (v3) folder, one group per episode, chunked per frame.

Layout::

    root/zarr.json                 root attrs: format, store version, pcflow version, collection config
    root/{train,val,test}/zarr.json
    root/<split>/<episode_id>/     one complete episode (a zarr group)
        rgb            (T+1, H, W, 3) uint8     chunk (1, H, W, 3)
        depth          (T+1, H, W)    float32   chunk (1, H, W)
        segmentation   (T+1, H, W)    int32     chunk (1, H, W)
        flow           (T, H, W, 3)   float32   chunk (1, H, W, 3)
        flow_valid     (T, H, W)      bool      chunk (1, H, W)
        actions        (T, A)         float32   one chunk
        T_world_camera (T+1, 4, 4)    float64   one chunk
        body_poses     (T+1, N, 4, 4) float64   one chunk (optional)
        states         (T+1, S)       float64   one chunk (optional)
        attrs: intrinsics, metadata (task, seed, ...), chunk counts
    root/.partial/                 episodes being written (ignored by readers)

Per-frame chunks let a data-loader worker read one transition without
decompressing the episode. Chunks are zstd with its content checksum, so a
corrupted chunk fails loudly instead of decoding to garbage, and every chunk is
written (also all-zero ones), so a missing chunk file is detected by count
instead of silently reading as zeros.

**Complete and consistent**: every read opens an episode through
``EpisodeStore.check_episode`` (metadata and every array present, each of
the shape and dtype its ``T``, ``H``, ``W`` imply, every chunk file there,
finite actions, rigid poses); anything less raises ``EpisodeStoreError``
naming the episode and the fix, and ``pcflow collect`` rewrites such an episode
on resume.

**Atomic per episode**: an episode is written into ``root/.partial/`` and
renamed into ``root/<split>/<episode_id>`` only when complete (one
``rename(2)``, atomic on a local POSIX filesystem). A process killed mid-write
leaves a stale folder under ``.partial`` and nothing else; readers never see
it and ``EpisodeStore.clean_partial`` removes it. (The rename protects
against a killed process, not against power loss: files are not fsynced.)
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

import pcflow
from pcflow._optional import require
from pcflow.data.episode import FIELDS, Episode, field_layouts, layout_mismatch, trajectory_problem
from pcflow.data.window import Window, check_window_range
from pcflow.errors import OutputFolderError, PcflowError
from pcflow.geometry.camera import CameraIntrinsics
from pcflow.io import check_output_dir, read_json
from pcflow.locks import folder_entries

__all__ = [
    "EpisodeStore", "EpisodeStoreError", "STORE_FORMAT", "STORE_VERSION", "SPLITS",
    "assign_splits", "episode_seed", "is_store", "replace_job_store",
]

STORE_FORMAT = "pcflow-episodes"
#: Bump when the layout changes incompatibly; readers refuse newer stores.
STORE_VERSION = 1
SPLITS = ("train", "val", "test")
_PARTIAL = ".partial"
_FRAME_ARRAYS = ("rgb", "depth", "segmentation", "flow", "flow_valid")
_WHOLE_ARRAYS = ("actions", "T_world_camera", "body_poses", "states")
_REQUIRED_ARRAYS = _FRAME_ARRAYS + ("actions", "T_world_camera")
_EPISODE_ATTRS = ("num_steps", "intrinsics", "chunks", "metadata")
#: The fix for a damaged or incomplete episode of a store.
_REPAIR = ("re-run the pcflow collect command that made the store (it rewrites incomplete episodes), "
           "or delete this episode folder")
#: collection options as ``pcflow collect`` spells them
_COLLECT_FLAGS = {"num_steps": "--steps", "image_size": "--image-size", "split_fractions": "--split-fractions",
                  "task_kwargs": "task_kwargs"}


class EpisodeStoreError(PcflowError):
    """A store or episode on disk that cannot be read: missing, corrupt, partial, inconsistent or too new.

    Also raised for paper-format folders. A ``PcflowError``
    (so a ``ValueError``): the message names the episode or file and the fix.
    """


def episode_seed(seed: int, index: int) -> int:
    """The seed of episode ``index`` of a collection run with ``seed``.

    Derived with ``numpy.random.SeedSequence([seed, index])`` (a 32-bit word),
    so it depends only on ``(seed, index)``, never on the worker that collects
    the episode, and runs with different ``seed`` share no episodes.
    """
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be >= 0, got seed={seed}, index={index}")
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def assign_splits(count: int, fractions: Sequence[float]) -> list[str]:
    """The splits of episodes ``0 .. count-1`` for split ``fractions`` (train, val, test).

    Deterministic and prefix-stable: episode ``i`` goes to the split whose
    count lags its share ``fraction * (i + 1)`` the most (ties to the earlier
    split), so any first ``n`` episodes are split as evenly as possible
    (e.g. ``(0.8, 0.1, 0.1)`` puts episodes 3 and 6 of every 10 into val and
    test) and collecting more episodes never moves old ones.
    Each index gets exactly one split, so splits never overlap.
    """
    fractions = _check_fractions(fractions)
    counts = np.zeros(len(SPLITS))
    splits = []
    for i in range(count):
        k = int(np.argmax(fractions * (i + 1) - counts))  # argmax: ties go to the earlier split
        counts[k] += 1
        splits.append(SPLITS[k])
    return splits


def _check_fractions(fractions: Sequence[float]) -> np.ndarray:
    f = np.asarray(fractions, dtype=np.float64)
    if f.shape != (len(SPLITS),) or (f < 0).any() or not np.isclose(f.sum(), 1.0):
        raise ValueError(f"split_fractions must be {len(SPLITS)} numbers >= 0 summing to 1 "
                         f"(train, val, test), got {list(fractions)}")
    return f


def episode_folders(root: Path, split: str) -> list[str]:
    """Sorted names of the episode folders ``root/split/*`` (hidden ``.partial`` ones excluded)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    folder = Path(root) / split
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))


def is_store(path: str | Path) -> bool:
    """Whether ``path`` is the root of an episode store."""
    meta = Path(path) / "zarr.json"
    if not meta.is_file():
        return False
    try:
        return json.loads(meta.read_text()).get("attributes", {}).get("format") == STORE_FORMAT
    except (OSError, json.JSONDecodeError):
        return False


def replace_job_store(path: str | Path, mark: dict, job: str, what: str = "store", is_own=None) -> EpisodeStore:
    """A new, empty store at ``path`` for a job's output, replacing only a store that job wrote.

    A job that writes its results as an episode store (``pcflow eval``'s
    rollouts, ``pcflow plan``'s executed episodes) starts it afresh on every
    run. Whatever else is at ``path`` (data, a foreign store, a file) is
    refused, untouched.

    Args:
        path: the store's folder.
        mark: the ``collection`` record that marks the job's stores.
        job: the job's name, and ``what`` it calls the store, for the message.
        is_own: optional ``(EpisodeStore) -> bool`` that also recognises the job's older, unmarked stores.
    """
    path = Path(path)
    if path.exists() or path.is_symlink():
        empty = path.is_dir() and not path.is_symlink() and not folder_entries(path)
        if not empty:
            own = False
            if not path.is_symlink() and is_store(path):
                try:
                    store = EpisodeStore(path)
                    own = store.attrs.get("collection") == mark or bool(is_own and is_own(store))
                except EpisodeStoreError:
                    own = False
            if not own:
                raise OutputFolderError(f"{path} exists and is not a {what} written by {job} ({job} replaces its "
                                        f"own {what} on every run and deletes nothing else): move it away or pass "
                                        "another --out", path)
        shutil.rmtree(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return EpisodeStore(path, mode="a", collection=mark)


def _zarr():
    return require("zarr")


@functools.cache
def _chunk_strict_store():
    """A zarr ``LocalStore`` class on which a missing chunk file is an error. zarr reads a missing chunk
    as the fill value (zeros), but every chunk of an episode is written (``write_empty_chunks``) and
    counted when it is opened, so a missing one means the files changed under a reader."""
    from zarr.storage import LocalStore

    class ChunkStrictLocalStore(LocalStore):
        async def get(self, key, prototype=None, byte_range=None):
            buffer = await super().get(key, prototype, byte_range)
            if buffer is None and key.split("/")[1:2] == ["c"]:
                raise FileNotFoundError(f"chunk file {self.root / key} is missing")
            return buffer

    return ChunkStrictLocalStore


@dataclass
class _OpenEpisode:
    """An episode opened for windowed reads: frame arrays stay on disk, small ones in memory."""

    arrays: dict
    attrs: dict
    actions: np.ndarray
    T_world_camera: np.ndarray
    intrinsics: CameraIntrinsics


class EpisodeStore:
    """Read and write episodes in a zarr folder.

    Args:
        root: the store folder.
        mode: ``"r"`` to read an existing store; ``"a"`` to create it if
            missing and write to it.
        collection: with ``mode="a"``, the collection config (task, seed,
            ...). A new store records it; an existing store must have been
            made with the same config (so a resumed collection cannot mix two
            configs), else ``EpisodeStoreError``.

    Example::

        store = EpisodeStore("data/push", mode="a")
        store.write_episode("train", "000000", episode)
        ep = EpisodeStore("data/push").read_episode("train", "000000")

    Handles are opened lazily and dropped on pickling, so a store can be
    handed to DataLoader workers; each worker opens the episodes it reads.
    """

    def __init__(self, root: str | Path, mode: Literal["r", "a"] = "r", collection: dict | None = None):
        if mode not in ("r", "a"):
            raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
        self.root = Path(root)
        self.mode = mode
        self._open: dict[tuple[str, str], _OpenEpisode] = {}
        if mode == "a":
            check_output_dir(self.root)
        if mode == "a" and not (self.root / "zarr.json").exists():
            self._create(collection)
        self.attrs = self._check_root()
        if mode == "a" and collection is not None:
            self._check_collection(collection)

    # --------------------------------------------------------------- root
    def _create(self, collection: dict | None) -> None:

        zarr = _zarr()
        if self.root.exists() and folder_entries(self.root):
            raise EpisodeStoreError(f"{self.root} exists and is not an episode store (no zarr.json); "
                                    "choose an empty or new folder", self.root)
        # Built beside its final place and renamed in, so a kill during creation never leaves a
        # zarr folder without the attributes that mark it as a store (and readers never see one).
        self.root.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.root.parent / f".{self.root.name}.creating-{uuid.uuid4().hex}"
        try:
            group = zarr.open_group(str(tmp), mode="w", zarr_format=3)
            for split in SPLITS:
                group.create_group(split)
            group.attrs.update({"format": STORE_FORMAT, "version": STORE_VERSION,
                                "pcflow_version": pcflow.__version__,
                                "collection": json.loads(json.dumps(collection))})
            try:
                os.rename(tmp, self.root)  # POSIX: replaces an empty folder, fails on a non-empty one
            except OSError:
                if not (self.root / "zarr.json").is_file():
                    raise
                # another process created the store first; _check_root/_check_collection judge it
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def _check_root(self) -> dict:
        meta = self.root / "zarr.json"
        if not meta.is_file():
            what = "does not exist" if not self.root.exists() else "is not an episode store (no zarr.json)"
            raise EpisodeStoreError(f"{self.root} {what}: pass the folder pcflow collect (or convert) wrote", self.root)
        attrs = read_json(meta, "the store's root file is damaged: restore it from a copy, or re-collect into a new "
                                "folder", error=EpisodeStoreError).get("attributes", {})
        if not isinstance(attrs, dict):
            attrs = {}
        if attrs.get("format") != STORE_FORMAT:
            raise EpisodeStoreError(f"{self.root} is a zarr folder but not a pcflow episode store "
                                    f"(format={attrs.get('format')!r})")
        version = attrs.get("version")
        if not isinstance(version, int) or version > STORE_VERSION:
            raise EpisodeStoreError(
                f"{self.root} was written with store format version {version!r} (pcflow "
                f"{attrs.get('pcflow_version')}); this pcflow reads versions <= {STORE_VERSION}: upgrade pcflow")
        return attrs

    def _check_collection(self, collection: dict) -> None:
        recorded = self.attrs.get("collection")
        wanted = json.loads(json.dumps(collection))
        if recorded is None:
            raise EpisodeStoreError(
                f"{self.root} is an episode store that records no collection options (pcflow convert or pcflow eval "
                "wrote it), so collecting into it could mix data sets: collect into another --out folder", self.root)
        if recorded != wanted:
            diff = sorted(k for k in set(recorded) | set(wanted) if recorded.get(k) != wanted.get(k))
            flags = ", ".join(_COLLECT_FLAGS.get(k, "--" + k.replace("_", "-")) for k in diff)
            raise EpisodeStoreError(
                f"{self.root} was collected with a different config (differs in {diff}: store has "
                f"{ {k: recorded.get(k) for k in diff} }, asked for { {k: wanted.get(k) for k in diff} }); "
                f"resuming must repeat the original {flags}: use another --out folder or the same options", self.root)

    # ---------------------------------------------------------- listing
    def _episode_dir(self, split: str, episode_id: str) -> Path:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if not episode_id or "/" in episode_id or episode_id.startswith("."):
            raise ValueError(f"episode_id must be a non-empty name without '/' or a leading '.', got {episode_id!r}")
        return self.root / split / episode_id

    def episode_ids(self, split: str) -> list[str]:
        """Sorted ids of the complete episodes of ``split``."""
        return episode_folders(self.root, split)

    def episodes(self) -> list[tuple[str, str]]:
        """``(split, episode_id)`` of every complete episode."""
        return [(split, eid) for split in SPLITS for eid in self.episode_ids(split)]

    def has_episode(self, split: str, episode_id: str) -> bool:
        """Whether ``split/episode_id`` is there and complete (see ``check_episode``)."""
        try:
            self.check_episode(split, episode_id)
        except EpisodeStoreError:
            return False
        return True

    def check_episode(self, split: str, episode_id: str) -> None:
        """Raise ``EpisodeStoreError`` unless the episode is complete and consistent.

        Complete: its metadata (``zarr.json`` with the intrinsics, step count,
        chunk counts and metadata) and every array are present, each array has
        the shape and dtype of ``field_layouts`` for
        its ``T``, ``H``, ``W``, every chunk file is there, its actions are
        finite and its camera poses rigid. Reads the metadata and the two small
        arrays, not the frames (zstd checksums guard those when they are read).
        """
        self._open_episode(split, episode_id)

    def __len__(self) -> int:
        return len(self.episodes())

    def clean_partial(self) -> int:
        """Delete episodes left half-written by killed writers; returns how many.

        Only call it while no other process writes to this store.
        """
        folder = self.root / _PARTIAL
        if not folder.is_dir():
            return 0
        stale = list(folder.iterdir())
        for path in stale:
            shutil.rmtree(path, ignore_errors=True)
        return len(stale)

    # ------------------------------------------------------------ writing
    def write_episode(self, split: str, episode_id: str, episode: Episode, overwrite: bool = False) -> Path:
        """Write ``episode`` atomically as ``split/episode_id``; returns its folder.

        Raises ``EpisodeStoreError`` if it exists, unless ``overwrite``.
        """
        if self.mode != "a":
            raise ValueError("the store is open read-only; open it with mode='a' to write")
        if not isinstance(episode, Episode):
            raise ValueError(f"episode must be an Episode, got {type(episode).__name__}")
        final = self._episode_dir(split, episode_id)
        if final.exists() and not overwrite:
            raise EpisodeStoreError(f"episode {split}/{episode_id} already exists in {self.root}")
        zarr = _zarr()
        tmp = self.root / _PARTIAL / f"{split}-{episode_id}-{uuid.uuid4().hex}"
        tmp.parent.mkdir(exist_ok=True)
        try:
            group = zarr.open_group(str(tmp), mode="w", zarr_format=3)
            codec = zarr.codecs.ZstdCodec(level=3, checksum=True)
            chunks = {}
            for name in _FRAME_ARRAYS + _WHOLE_ARRAYS:
                data = getattr(episode, name)
                if data is None:
                    continue
                chunk = (1, *data.shape[1:]) if name in _FRAME_ARRAYS else data.shape
                array = group.create_array(name, shape=data.shape, chunks=chunk, dtype=data.dtype,
                                           compressors=codec, config={"write_empty_chunks": True})
                array[...] = data
                chunks[name] = int(array.nchunks)
            K = episode.intrinsics
            group.attrs.update({
                "num_steps": episode.num_steps,
                "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width, "height": K.height},
                "chunks": chunks,
                "metadata": json.loads(json.dumps(episode.metadata)),
            })
            final.parent.mkdir(exist_ok=True)
            if final.exists():  # overwrite: move the old one aside first, then swap in
                old = self.root / _PARTIAL / f"old-{uuid.uuid4().hex}"
                os.rename(final, old)
                shutil.rmtree(old)
            os.rename(tmp, final)
        except OSError as e:
            shutil.rmtree(tmp, ignore_errors=True)
            if final.is_dir() and not overwrite:  # another writer finished the same episode first
                raise EpisodeStoreError(f"episode {split}/{episode_id} already exists in {self.root}") from e
            raise
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self._open.pop((split, episode_id), None)
        return final

    # ------------------------------------------------------------ reading
    def _name(self, split: str, episode_id: str) -> str:
        return f"episode {self.root / split / episode_id}"

    def _open_episode(self, split: str, episode_id: str) -> _OpenEpisode:
        key = (split, episode_id)
        opened = self._open.get(key)
        if opened is not None:
            return opened
        opened = self._verify(split, episode_id)
        if len(self._open) >= 64:  # bound the open handles of a long-running worker
            self._open.pop(next(iter(self._open)))
        self._open[key] = opened
        return opened

    def _verify(self, split: str, episode_id: str) -> _OpenEpisode:
        """Open one episode, checking it is complete and consistent (``check_episode``)."""
        zarr = _zarr()
        folder = self._episode_dir(split, episode_id)
        name = self._name(split, episode_id)

        def fail(problem: str, cause: BaseException | None = None):
            raise EpisodeStoreError(f"{name} {problem}: {_REPAIR}", folder) from cause

        meta = folder / "zarr.json"
        if not folder.is_dir():
            raise EpisodeStoreError(f"{name} does not exist: check the split and episode id "
                                    f"(EpisodeStore.episodes() lists them)", folder)
        if not meta.is_file():
            fail(f"is incomplete (no {meta})")
        attrs = read_json(meta, _REPAIR, keys=("attributes",), error=EpisodeStoreError)["attributes"]
        missing = [k for k in _EPISODE_ATTRS if not isinstance(attrs, dict) or k not in attrs]
        if missing:
            fail(f"is incomplete: {meta} has no {missing} attributes")
        try:
            intrinsics = CameraIntrinsics(**attrs["intrinsics"])
        except (TypeError, ValueError) as e:
            fail(f"has invalid intrinsics in {meta} ({e})", e)
        T, chunks = attrs["num_steps"], attrs["chunks"]
        if isinstance(T, bool) or not isinstance(T, int) or T < 1 or not isinstance(chunks, dict):
            fail(f"has invalid attributes in {meta} (num_steps={T!r}, chunks={chunks!r})")
        layouts = field_layouts(T, intrinsics.height, intrinsics.width)
        absent = [n for n in _REQUIRED_ARRAYS if n not in chunks or not (folder / n / "zarr.json").is_file()]
        if absent:
            fail(f"is incomplete: arrays {absent} are missing")
        unknown = sorted(set(chunks) - set(FIELDS))
        if unknown:
            fail(f"lists unknown arrays {unknown} in {meta}")
        try:
            group = zarr.open_group(store=_chunk_strict_store()(folder, read_only=True), mode="r", zarr_format=3)
            arrays = {n: group[n] for n in chunks}
        except Exception as e:
            fail(f"is corrupt: {type(e).__name__}: {e}", e)
        for n, array in arrays.items():
            problem = layout_mismatch(f"array {n!r}", array.shape, array.dtype, layouts[n])
            if problem:
                fail(f"is inconsistent: {problem} (T={T} steps of {intrinsics.height}x{intrinsics.width} images)")
            expected = chunks[n]
            found = sum(len(files) for _, _, files in os.walk(folder / n / "c"))
            if found != expected or expected != array.nchunks:
                fail(f"is corrupt: array {n!r} has {found} of {array.nchunks} chunk files")
        actions = self._read(split, episode_id, arrays, "actions")
        poses = self._read(split, episode_id, arrays, "T_world_camera")
        problem = trajectory_problem(actions, poses)
        if problem:
            fail(f"is inconsistent: {problem}")
        return _OpenEpisode(arrays=arrays, attrs=attrs, actions=actions, T_world_camera=poses, intrinsics=intrinsics)

    def _read(self, split: str, episode_id: str, arrays: dict, name: str, index=slice(None)) -> np.ndarray:
        try:
            return np.asarray(arrays[name][index])
        except Exception as e:
            raise EpisodeStoreError(f"{self._name(split, episode_id)} is corrupt: reading {name!r} failed "
                                    f"({type(e).__name__}: {e}): {_REPAIR}", self._episode_dir(split, episode_id)) from e

    def num_steps(self, split: str, episode_id: str) -> int:
        """``T`` of one episode (reads only its metadata)."""
        return int(self._open_episode(split, episode_id).actions.shape[0])

    def metadata(self, split: str, episode_id: str) -> dict:
        return dict(self._open_episode(split, episode_id).attrs["metadata"])

    def actions(self, split: str, episode_id: str) -> np.ndarray:
        """``(T, A)`` float32 (no frames are read)."""
        return np.asarray(self._open_episode(split, episode_id).actions, dtype=np.float32)

    def body_poses(self, split: str, episode_id: str) -> np.ndarray | None:
        """``(T+1, N, 4, 4)`` float64 body-to-world poses, or None where the episode has none (no frames are read)."""
        opened = self._open_episode(split, episode_id)
        if "body_poses" not in opened.arrays:
            return None
        return self._read(split, episode_id, opened.arrays, "body_poses")

    def segmentation(self, split: str, episode_id: str, frames: slice = slice(None)) -> np.ndarray:
        """``(F, H, W)`` int32 body index per pixel of the ``frames`` (-1: no body), reading only those chunks."""
        opened = self._open_episode(split, episode_id)
        return self._read(split, episode_id, opened.arrays, "segmentation", frames)

    def read_episode(self, split: str, episode_id: str) -> Episode:
        """The whole episode (every field exactly as written)."""
        opened = self._open_episode(split, episode_id)
        fields = {name: self._read(split, episode_id, opened.arrays, name)
                  for name in _FRAME_ARRAYS + _WHOLE_ARRAYS if name in opened.arrays}
        try:
            return Episode(intrinsics=opened.intrinsics, metadata=opened.attrs["metadata"], **fields)
        except ValueError as e:
            raise EpisodeStoreError(f"{self._name(split, episode_id)} is inconsistent: {e}: {_REPAIR}",
                                    self._episode_dir(split, episode_id)) from e

    def read_window(self, split: str, episode_id: str, start: int, length: int) -> Window:
        """Frames ``start .. start+length`` and their transitions, reading only those chunks."""
        opened = self._open_episode(split, episode_id)
        check_window_range(episode_id, opened.actions.shape[0], start, length)
        frames, steps = slice(start, start + length + 1), slice(start, start + length)

        def read(name: str, index: slice) -> np.ndarray:
            return self._read(split, episode_id, opened.arrays, name, index)

        return Window(rgb=read("rgb", frames), depth=read("depth", frames), flow=read("flow", steps),
                      flow_valid=read("flow_valid", steps), actions=opened.actions[steps],
                      T_world_camera=opened.T_world_camera[frames], intrinsics=opened.intrinsics,
                      episode_id=episode_id, start=start)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_open"] = {}  # zarr handles stay in the process that opened them
        return state
