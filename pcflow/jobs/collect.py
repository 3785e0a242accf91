"""Collecting episodes into a store with worker processes, resumably; converting layouts (your own data too).

Episode ``i`` of a run with ``seed`` is generated from
``episode_seed`` ``(seed, i)``, goes to split
``assign_splits`` ``(N, split_fractions)[i]`` and is named
``f"{i:06d}"``: the data depend only on the options, never on the number of
workers or on interruptions. Re-running the same command skips the finished
episodes, deletes half-written ones (killed writers) and writes the rest.

An episode counts as finished only when it is complete and consistent
(``check_episode``: its metadata and
every array present, of the shapes its ``T``, ``H``, ``W`` imply) and holds
what this collection writes there (task, seed, steps, image size); an
incomplete one is the job's own and is rewritten, a complete one that holds
something else is refused, never overwritten.
"""

from __future__ import annotations

import multiprocessing
import signal
import warnings
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

import pcflow
import pcflow.sim as sim
from pcflow._checks import check_int
from pcflow.data.episode import Episode
from pcflow.data.estimate import estimate_episode_flow, flow_estimation_options
from pcflow.data.paper import PaperFormat, is_paper_format, write_paper_episode
from pcflow.data.raycast import RAYCAST_TASK, raycast_episode
from pcflow.data.recording import RecordingFormat, check_depth_model, is_recording
from pcflow.data.store import SPLITS, EpisodeStore, EpisodeStoreError, assign_splits, episode_seed, is_store
from pcflow.errors import DiskFullError
from pcflow.io import disk_full_message, is_disk_full
from pcflow.locks import writer_lock
from pcflow.progress import progress_bar
from pcflow.signals import raise_if_interrupted

__all__ = ["CollectConfig", "CollectReport", "ConvertConfig", "collect", "convert", "known_tasks", "make_episode"]


#: what ``pcflow collect --task`` takes: the simulator's tasks and the ray-cast tabletop
CollectTask = Literal[(*sim.TASKS.names(), RAYCAST_TASK)]


def known_tasks() -> list[str]:
    """The simulator's tasks (they need MuJoCo to run) and ``raycast-tabletop``."""
    return [*sim.TASKS, RAYCAST_TASK]


def _check_task(task: str) -> None:
    if task not in known_tasks():
        raise ValueError(f"unknown task {task!r}; known tasks: {known_tasks()}")


def make_episode(task: str, seed: int, num_steps: int, image_size: int, policy: str, task_kwargs: dict) -> Episode:
    """One episode of ``task`` (``pcflow.sim.collect_episode``, or the ray-cast tabletop)."""
    if task == RAYCAST_TASK:
        return raycast_episode(seed, num_steps, image_size, **task_kwargs)
    return sim.collect_episode(task, seed=seed, num_steps=num_steps, image_size=image_size, policy=policy,
                               **task_kwargs)


@dataclass(frozen=True)
class _Job:
    index: int
    split: str
    seed: int


def _collect_one(root: str, config: dict, job: _Job) -> int:
    """Worker: make and store one episode; returns its number of transitions."""
    episode = make_episode(config["task"], job.seed, config["num_steps"], config["image_size"], config["policy"],
                           config["task_kwargs"])

    episode.metadata = {**episode.metadata, "task": config["task"], "seed": job.seed, "index": job.index,
                        "split": job.split, "collect_seed": config["seed"], "policy": config["policy"],
                        "pcflow_version": pcflow.__version__}
    store = EpisodeStore(root, mode="a")
    store.write_episode(job.split, f"{job.index:06d}", episode, overwrite=True)
    return episode.num_steps


def _finished(store: EpisodeStore, job: _Job, config: dict) -> bool:
    """Whether ``job``'s episode is in ``store``, complete and consistent; False for an incomplete one (the job's
    own: it is rewritten). A complete episode holding something else raises: it is not overwritten."""
    episode_id = f"{job.index:06d}"
    try:
        store.check_episode(job.split, episode_id)
    except EpisodeStoreError:
        return False
    metadata = store.metadata(job.split, episode_id)
    camera = store._open_episode(job.split, episode_id).intrinsics
    found = {"task": metadata.get("task"), "seed": metadata.get("seed"), "index": metadata.get("index"),
             "num_steps": store.num_steps(job.split, episode_id), "image_size": [camera.height, camera.width]}
    wanted = {"task": config["task"], "seed": job.seed, "index": job.index, "num_steps": config["num_steps"],
              "image_size": [config["image_size"]] * 2}
    differs = {k: (found[k], wanted[k]) for k in wanted if found[k] != wanted[k]}
    if differs:
        details = ", ".join(f"{k}: {a!r} there, {b!r} here" for k, (a, b) in differs.items())
        raise EpisodeStoreError(f"episode {store.root / job.split / episode_id} is complete but is not the episode "
                                f"this collection writes there ({details}); pcflow does not overwrite it: move it "
                                "away, or collect into another --out", store.root / job.split / episode_id)
    return True


@dataclass
class CollectReport:
    """What ``collect`` did."""

    root: Path
    requested: int
    skipped: int  # already complete before this run
    collected: int
    transitions: int  # collected by this run
    seconds: float
    cleaned_partial: int

    @property
    def transitions_per_second(self) -> float:
        return self.transitions / self.seconds if self.seconds > 0 else float("nan")


@dataclass
class CollectConfig:
    """Options of ``collect`` (``pcflow collect``).

    Attributes:
        out: the store folder (created; an existing store must have been collected
            with the same task, steps, seed, image size, policy, fractions).
        task: a simulator task (``pcflow.sim.TASKS``, e.g. push) or raycast-tabletop (no MuJoCo).
        episodes: total episodes the store should hold.
        steps: transitions per episode.
        seed: base seed (see the module doc).
        workers: worker processes; 1 collects in this process.
        image_size: square image side in pixels.
        policy: the simulator's scripted policy.
        split_fractions: train, val, test shares.
        task_options: fields of the task's config, e.g. ``--task-options num_blocks 1`` for push
            (recorded in the store).
        start_method: how worker processes start.
        progress: show a progress bar.
    """

    out: Path = Path("data/push")
    task: CollectTask = "push"
    episodes: int = 10
    steps: int = 50
    seed: int = 0
    workers: int = 1
    image_size: int = 128
    policy: sim.PolicyName = "mixed"
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
    task_options: dict[str, int | float | str] = field(default_factory=dict)
    start_method: Literal["spawn", "fork", "forkserver"] = "spawn"
    progress: bool = True

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.episodes = check_int("episodes", self.episodes)
        self.steps = check_int("steps", self.steps)
        self.workers = check_int("workers", self.workers)
        self.image_size = check_int("image_size", self.image_size, 8)
        self.seed = check_int("seed", self.seed, 0)
        _check_task(self.task)
        self.split_fractions = tuple(float(f) for f in self.split_fractions)
        self.task_options = dict(self.task_options or {})


def _ignore_interrupts() -> None:
    """Collection workers leave SIGINT to the parent, which stops the pool (Ctrl-C reaches the whole group)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_jobs(store: EpisodeStore, recorded: dict, jobs: list[_Job], workers: int, config: CollectConfig,
              episodes: int, skipped: int, task: str) -> int:
    """Collect ``jobs`` into ``store`` (in this process, or a pool of ``workers``); the transitions written.

    Interrupted (a signal, an error), the pool cancels what has not started and lets the episodes being
    written finish, so only whole episodes are left behind."""
    transitions = 0
    bar = progress_bar(total=episodes, initial=skipped, desc=f"collect {task}", unit="episode",
                       disable=not config.progress)
    try:
        if workers == 1 or len(jobs) <= 1:
            for job in jobs:
                raise_if_interrupted()
                transitions += _collect_one(str(store.root), recorded, job)
                bar.update(1)
            return transitions
        context = multiprocessing.get_context(config.start_method)
        pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context,
                                   initializer=_ignore_interrupts)
        try:
            pending = {pool.submit(_collect_one, str(store.root), recorded, job) for job in jobs}
            while pending:
                raise_if_interrupted()
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    transitions += future.result()
                    bar.update(1)
        except BrokenProcessPool as e:
            raise RuntimeError(f"a collection worker died; the finished episodes in {store.root} are kept "
                               "and re-running the same command resumes") from e
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        return transitions
    finally:
        bar.close()


def collect(config: CollectConfig) -> CollectReport:
    """Collect ``config.episodes`` episodes of ``config.task`` into the store at ``config.out`` (resumable)."""
    import time

    episodes, task, seed, workers = config.episodes, config.task, config.seed, config.workers
    fractions = list(config.split_fractions)
    splits = assign_splits(episodes, fractions)  # also validates the fractions before anything is written
    empty = [split for split, share in zip(SPLITS, fractions, strict=True) if share > 0 and split not in splits]
    if empty:
        warnings.warn(f"{episodes} episodes at --split-fractions {' '.join(map(str, fractions))} leave the "
                      f"{' and '.join(empty)} split{'s' * (len(empty) > 1)} empty (pcflow eval scores the test split, "
                      "model selection the val split): collect more episodes, or change the fractions", stacklevel=2)
    # the store records these (under their original names, so stores collected before keep resuming)
    recorded = {"task": task, "num_steps": config.steps, "seed": seed, "image_size": config.image_size,
                "policy": config.policy, "split_fractions": fractions, "task_kwargs": config.task_options}
    store = EpisodeStore(config.out, mode="a", collection=recorded)
    with writer_lock(store.root, "pcflow collect"):
        cleaned = store.clean_partial()
        present = set(store.episodes())
        jobs = [job for job in (_Job(i, split, episode_seed(seed, i)) for i, split in enumerate(splits))
                if (job.split, f"{job.index:06d}") not in present or not _finished(store, job, recorded)]
        skipped = episodes - len(jobs)
        start = time.perf_counter()
        try:
            transitions = _run_jobs(store, recorded, jobs, workers, config, episodes, skipped, task)
        except OSError as e:
            if not is_disk_full(e):
                raise
            kept = len(store.episodes())
            raise DiskFullError(disk_full_message(
                e, store.root, f"its {kept} finished episodes are kept, and the one being written is removed when "
                f"collection resumes", f"{episodes - kept} episodes remain"), store.root) from e
    return CollectReport(root=store.root, requested=episodes, skipped=skipped, collected=len(jobs),
                         transitions=transitions, seconds=time.perf_counter() - start, cleaned_partial=cleaned)


@dataclass
class ConvertConfig:
    """Options of ``convert`` (``pcflow convert SRC DST``).

    Attributes:
        src: an episode store, a paper-format root (``train/val/test/<episode>/``) or a recording
            (``<episode>/episode.json``, optionally under ``train/val/test/``).
        dst: the folder to write (a store, or the paper format for a store ``src``); finished episodes
            are skipped.
        flow_frame: the frame of the paper-format flow, read or written (the official data is world-frame).
        video: rgb.mp4 encoding when writing the paper format (lossless is bit-exact).
        estimate_flow: replace every episode's flow by one estimated from its RGB-D frames
            (``estimate_episode_flow``; ``metadata["flow_source"] =
            "estimated"``). Only when writing a store: the paper format has no flow mask to keep the
            invalid pixels out.
        flow_method: the estimate's optical flow (``dis``: more accurate; ``farneback``: a little faster).
        depth_model: a local Depth Anything V2 *metric* model folder (transformers format, safetensors)
            predicting depth for recording episodes without ``depth/``. Never downloaded.
        split_fractions: train, val, test shares of a recording without split folders.
        progress: show a progress bar.
    """

    src: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SRC")]
    dst: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="DST")]
    flow_frame: Literal["world", "camera"] = "world"
    video: Literal["h264", "lossless"] = "h264"
    estimate_flow: bool = False
    flow_method: Literal["dis", "farneback"] = "dis"
    depth_model: Path | None = None
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
    progress: bool = True

    def __post_init__(self) -> None:
        self.src, self.dst = Path(self.src), Path(self.dst)
        self.depth_model = None if self.depth_model is None else Path(self.depth_model)
        flow_estimation_options(method=self.flow_method)  # refuses an unknown method before anything is read


def convert(config: ConvertConfig) -> int:
    """Convert between data layouts: a store to the paper format; the paper format or a recording to a store.

    The direction follows ``config.src``, detected from its files: an episode
    store (written as the paper format), the paper format (``flow.tiff``
    optional) or a recording of your own robot (``pcflow.data.recording``),
    both written as a store. Episodes without flow get ``flow_valid`` all False
    unless ``estimate_flow``. Episodes already in ``dst`` are skipped, so an
    interrupted conversion resumes; a store records the conversion's options
    and resuming with other ones is refused. Nothing is written on bad options.
    Returns the number converted.
    """
    src, dst, flow_frame, video = config.src, config.dst, config.flow_frame, config.video
    estimate_flow, flow_method, depth_model = config.estimate_flow, config.flow_method, config.depth_model
    split_fractions, progress = config.split_fractions, config.progress
    options = flow_estimation_options(method=flow_method) if estimate_flow else None
    layout = ("store" if is_store(src) else "paper" if is_paper_format(src) else "recording" if is_recording(src)
              else None)
    if layout is None:
        what = "does not exist" if not src.exists() else "holds none of them"
        raise EpisodeStoreError(f"{src} {what}: pcflow convert reads a pcflow episode store (zarr.json), a paper-"
                                "format data set ({train,val,test}/<episode>/annotation.json) or a recording "
                                "(<episode>/episode.json, see docs/data.md, \"Your own data\")", src)
    if depth_model is not None:
        if layout != "recording":
            raise ValueError(f"--depth-model predicts depth for recordings without depth/; {src} is a {layout} "
                             "format data set, which has depth")
        depth_model = check_depth_model(depth_model).resolve()
    if layout == "store":
        if estimate_flow:
            raise ValueError(f"--estimate-flow writes an episode store, but {src} is a store (converted to the paper "
                             "format, which has no flow mask for the pixels the estimate leaves out); estimate "
                             "flow when converting a recording or paper-format data into a store")
        reader = EpisodeStore(src)

        def write(split: str, episode_id: str, episode: Episode) -> None:
            write_paper_episode(dst / split / episode_id, episode, flow_frame=flow_frame, video=video)

        def exists(split: str, episode_id: str) -> bool:
            return (dst / split / episode_id).is_dir()
    else:
        if layout == "paper":
            reader = PaperFormat(src, flow_frame=flow_frame, cache_size=1, require_flow=False)
        else:
            reader = RecordingFormat(src, depth_model=depth_model, split_fractions=tuple(split_fractions))
        # what resuming must repeat (each estimated episode's metadata records every estimation option)
        record = {"converted_from": layout, "estimate_flow": estimate_flow,
                  "flow_method": options["method"] if estimate_flow else None,
                  "flow_frame": flow_frame if layout == "paper" else None,
                  "depth_model": None if depth_model is None else str(depth_model),
                  "split_fractions": list(reader.split_fractions) if layout == "recording" else None}
        writer = EpisodeStore(dst, mode="a", collection=record)

        def write(split: str, episode_id: str, episode: Episode) -> None:
            if estimate_flow:
                episode = estimate_episode_flow(episode, **options)
            # an incomplete episode folder left there (has_episode is False for it) is replaced
            writer.write_episode(split, episode_id, episode, overwrite=(writer.root / split / episode_id).exists())

        def exists(split: str, episode_id: str) -> bool:
            elsewhere = [s for s in SPLITS if s != split and writer.has_episode(s, episode_id)]
            if elsewhere:
                raise EpisodeStoreError(f"{writer.root} holds episode {episode_id!r} in {elsewhere[0]}/, but this "
                                        f"conversion puts it in {split}/ (episodes were added to {src} under names "
                                        "that sort before earlier ones, which moves splits): convert into a new "
                                        "folder, or put the episodes in train/, val/, test/ folders", writer.root)
            return writer.has_episode(split, episode_id)
    with writer_lock(dst, "pcflow convert"):
        if layout != "store":
            writer.clean_partial()  # under the lock: a half-written episode is no other writer's
        todo = [(s, e) for s in SPLITS for e in reader.episode_ids(s) if not exists(s, e)]
        for split, episode_id in progress_bar(todo, desc=f"convert {src.name} -> {dst.name}", unit="episode",
                                              disable=not progress):
            raise_if_interrupted()
            write(split, episode_id, reader.read_episode(split, episode_id))
    return len(todo)
