"""One writer per folder, interruptions that keep the work, a full disk that says so (docs/reliability.md).

Real processes, real signals and, where the machine allows mounting one (root), a real small tmpfs.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import raycast_store

from pcflow.data.store import EpisodeStore
from pcflow.errors import DiskFullError, FolderLockedError
from pcflow.jobs.collect import CollectConfig, collect
from pcflow.jobs.evaluate import EvalConfig, evaluate
from pcflow.locks import LOCK_NAME, writer_lock
from pcflow.training.checkpoints import latest_checkpoint
from pcflow.training.trainer import TrainConfig, train

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
PCFLOW = [sys.executable, "-m", "pcflow"]
#: a ray-cast collection (no MuJoCo), a few tenths of a second per episode
COLLECT = ["collect", "--task", "raycast-tabletop", "--steps", "3", "--image-size", "32", "--seed", "0",
           "--workers", "1", "--no-progress"]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return raycast_store(tmp_path_factory.mktemp("interruptions") / "store", episodes=6, steps=6)


def tiny_train(data: Path, out: Path, **overrides) -> TrainConfig:
    options = dict(data=data, out=out, preset="flowdreamer", size="tiny", steps=4, batch_size=2, log_every=1,
                   checkpoint_every=1000, progress=False, tensorboard=False, seed=3, threads=1, warmup_steps=0)
    return TrainConfig(**{**options, **overrides})


def train_args(config: TrainConfig) -> list[str]:
    return ["train", "--data", str(config.data), "--out", str(config.out), "--size", "tiny", "--steps",
            str(config.steps), "--batch-size", "2", "--log-every", "1", "--checkpoint-every",
            str(config.checkpoint_every), "--no-progress", "--no-tensorboard", "--seed", "3", "--threads", "1",
            "--warmup-steps", "0"]


def hold_lock(folder: Path) -> subprocess.Popen:
    """Another process holding ``folder``'s writer lock until it is killed."""
    code = textwrap.dedent(f"""
        import time
        from pcflow.locks import writer_lock
        with writer_lock({str(folder)!r}, "pcflow train"):
            print("locked", flush=True)
            time.sleep(120)
    """)
    holder = subprocess.Popen([sys.executable, "-c", code], env=ENV, stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    return holder


def wait_for(condition, process: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while not condition():
        assert process.poll() is None, f"the process ended first: {process.communicate()}"
        assert time.time() < deadline, "timed out"
        time.sleep(0.05)


# ------------------------------------------------------------------ one writer per folder
def test_a_second_writer_is_refused_and_a_killed_holder_leaves_no_stale_lock(store, tmp_path):
    holder = hold_lock(tmp_path / "run")
    try:
        with pytest.raises(FolderLockedError, match=rf"{tmp_path / 'run'} is being written by pcflow train "
                                                    rf"\(pid {holder.pid} on "):
            train(tiny_train(store, tmp_path / "run"))
        assert os.listdir(tmp_path / "run") == [LOCK_NAME]  # the refused run wrote nothing
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with writer_lock(tmp_path / "run"):  # the kernel dropped the killed holder's lock
        pass


def test_every_writing_job_takes_the_lock(store, tmp_path):
    """collect (the same options into the same store), eval and plan refuse a folder another job writes."""
    from pcflow.planning.runner import PlanConfig, run_planning

    holder = hold_lock(store)
    try:
        with pytest.raises(FolderLockedError, match="is being written by"):
            collect(CollectConfig(out=store, task="raycast-tabletop", episodes=6, steps=6, seed=0, workers=1,
                                  image_size=32, split_fractions=(0.5, 0.25, 0.25), progress=False))
    finally:
        holder.kill()
        holder.wait()
    run = tmp_path / "run"
    train(tiny_train(store, run, steps=1))
    for folder, job in ((tmp_path / "eval", lambda: evaluate(EvalConfig(ckpt=run, data=store, out=tmp_path / "eval",
                                                                        window=2, gifs=0, device="cpu"))),
                        (tmp_path / "plan", lambda: run_planning(PlanConfig(model="random", out=tmp_path / "plan",
                                                                            episodes=1, steps=1, seeds=[0])))):
        holder = hold_lock(folder)
        try:
            with pytest.raises(FolderLockedError, match=f"{folder} is being written by"):
                job()
            assert os.listdir(folder) == [LOCK_NAME]
        finally:
            holder.kill()
            holder.wait()


def test_a_refused_job_takes_back_the_lock_file(tmp_path):
    """A job refused after it locked (here: no data) leaves no lock file, and no folder it created."""
    with pytest.raises(ValueError):
        train(tiny_train(tmp_path / "store", tmp_path / "new"))
    assert not (tmp_path / "new").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(RuntimeError), writer_lock(tmp_path / "mine"):
        raise RuntimeError("refused")
    assert os.listdir(tmp_path / "mine") == ["notes.txt"]


# ------------------------------------------------------------------ signals
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_train_writes_a_checkpoint_on_a_signal_and_resumes(store, tmp_path, signum):
    config = tiny_train(store, tmp_path / "run", steps=100_000)
    process = subprocess.Popen([*PCFLOW, *train_args(config)], env=ENV, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    log = config.out / "log.csv"
    wait_for(lambda: log.is_file() and len(log.read_text().splitlines()) >= 3, process)
    process.send_signal(signum)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 128 + signum, stderr
    assert "Traceback" not in stderr
    line = [s for s in stderr.splitlines() if "interrupted" in s]
    assert len(line) == 1 and f"interrupted by {signal.Signals(signum).name} at step" in line[0], stderr
    step = int(line[0].split(" at step ")[1].split(";")[0])
    checkpoint = latest_checkpoint(config.out)
    assert checkpoint is not None and checkpoint.name == f"step_{step:08d}"
    rows = log.read_text().splitlines()
    assert int(rows[-1].split(",")[0]) == step  # the log holds every finished step, no more
    resumed = train(tiny_train(store, config.out, steps=step + 1))
    assert resumed.finished and len(resumed.history) == 1  # it went on from the checkpoint, one step


def test_a_second_signal_stops_train_at_once_and_damages_nothing(store, tmp_path):
    config = tiny_train(store, tmp_path / "run", steps=100_000, checkpoint_every=2)
    process = subprocess.Popen([*PCFLOW, *train_args(config)], env=ENV, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
    wait_for(lambda: latest_checkpoint(config.out) is not None, process)
    process.send_signal(signal.SIGTERM)
    process.send_signal(signal.SIGTERM)
    process.communicate(timeout=120)
    assert process.returncode in (-signal.SIGTERM, 128 + signal.SIGTERM)  # at once, or had it saved already
    resumed = train(tiny_train(store, config.out, steps=int(latest_checkpoint(config.out).name[5:]) + 1))
    assert resumed.finished  # the checkpoint it resumed from is whole


def test_collect_stops_cleanly_on_sigterm_and_resumes_to_the_same_store(tmp_path):
    args = [*COLLECT, "--episodes", "12", "--out"]
    process = subprocess.Popen([*PCFLOW, *args, str(tmp_path / "store")], env=ENV, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (tmp_path / "store").is_dir() and len(EpisodeStore(tmp_path / "store").episodes()) >= 2,
             process)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 143, stderr
    assert "interrupted by SIGTERM" in stderr and "Traceback" not in stderr
    assert len(EpisodeStore(tmp_path / "store").episodes()) < 12
    for out in ("store", "reference"):
        subprocess.run([*PCFLOW, *args, str(tmp_path / out)], env=ENV, check=True, capture_output=True)
    resumed, reference = EpisodeStore(tmp_path / "store"), EpisodeStore(tmp_path / "reference")
    assert resumed.episodes() == reference.episodes()
    for split, episode_id in reference.episodes():
        a, b = resumed.read_episode(split, episode_id), reference.read_episode(split, episode_id)
        for field in ("rgb", "depth", "flow", "actions"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), (episode_id, field)


def test_convert_stops_cleanly_on_sigterm_and_resumes_to_the_same_episodes(tmp_path):
    from pcflow.data.paper import PaperFormat

    store = raycast_store(tmp_path / "store", episodes=16, steps=4)
    paper = tmp_path / "paper"
    process = subprocess.Popen([*PCFLOW, "convert", str(store), str(paper), "--no-progress"], env=ENV,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: len(list(paper.glob("*/*/annotation.json"))) >= 1, process)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 143 and "interrupted by SIGTERM" in stderr and "Traceback" not in stderr, stderr
    for out in (paper, tmp_path / "reference"):
        subprocess.run([*PCFLOW, "convert", str(store), str(out), "--no-progress"], env=ENV, check=True,
                       capture_output=True)
    resumed, reference = PaperFormat(paper), PaperFormat(tmp_path / "reference")
    for split in ("train", "val", "test"):
        assert resumed.episode_ids(split) == reference.episode_ids(split) == EpisodeStore(store).episode_ids(split)
        for episode_id in resumed.episode_ids(split):
            a, b = resumed.read_episode(split, episode_id), reference.read_episode(split, episode_id)
            assert np.array_equal(a.depth, b.depth) and np.array_equal(a.rgb, b.rgb), episode_id


def test_plan_stops_cleanly_on_sigterm_and_reruns_to_the_same_report(tmp_path):
    import json

    args = ["plan", "--model", "random", "--episodes", "3", "--steps", "20", "--seeds", "0", "--gif-episodes", "0"]
    process = subprocess.Popen([*PCFLOW, *args, "--out", str(tmp_path / "plan")], env=ENV, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (tmp_path / "plan" / LOCK_NAME).is_file(), process)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 143 and "interrupted by SIGTERM" in stderr and "Traceback" not in stderr, stderr
    assert not (tmp_path / "plan" / "results.json").exists()  # no half report
    reports = []
    for out in ("plan", "reference"):
        subprocess.run([*PCFLOW, *args, "--out", str(tmp_path / out)], env=ENV, check=True, capture_output=True)
        report = json.loads((tmp_path / out / "results.json").read_text())
        reports.append([(e["success"], e["final_goal_distance"]) for e in report["episodes"]])
    assert reports[0] == reports[1]


# ------------------------------------------------------------------ a full disk
@pytest.fixture
def small_disk(tmp_path):
    """An 8 MiB tmpfs (needs root, as CI runs); skipped where mounting is not allowed."""
    mount = tmp_path / "disk"
    mount.mkdir()
    if shutil.which("mount") is None or os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(mount)], capture_output=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {result.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", str(mount)], check=True)


def test_collect_on_a_full_disk_says_what_is_kept_and_resumes(small_disk, tmp_path):
    ballast = small_disk / "ballast"
    ballast.write_bytes(b"\0" * (13 << 19))  # 6.5 MiB: room for a few of the 30 episodes (about 0.1 MiB each)
    args = [*COLLECT, "--episodes", "30", "--out", str(small_disk / "store")]
    result = subprocess.run([*PCFLOW, *args], env=ENV, capture_output=True, text=True)
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("pcflow: error: "), result.stderr
    assert "No space left on device" in result.stderr and "finished episodes are kept" in result.stderr
    kept = EpisodeStore(small_disk / "store").episodes()
    assert 0 < len(kept) < 30
    for split, episode_id in kept:  # whole and readable
        EpisodeStore(small_disk / "store").read_episode(split, episode_id)
    ballast.unlink()
    subprocess.run([*PCFLOW, *args[:-1], str(small_disk / "store")], env=ENV, check=True, capture_output=True)
    assert len(EpisodeStore(small_disk / "store").episodes()) == 30


def test_train_on_a_full_disk_names_the_last_checkpoint(store, small_disk):
    out = small_disk / "run"
    with pytest.raises(DiskFullError, match=rf"{out}: No space left on device.*no checkpoint was complete yet"):
        train(tiny_train(store, out, steps=2, checkpoint_every=1, keep_checkpoints=50))
    assert latest_checkpoint(out) is None or latest_checkpoint(out).is_dir()
