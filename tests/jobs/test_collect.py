"""`pcflow collect` / `pcflow convert`: killed mid-way, resumed, equal to an uninterrupted run."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from pcflow.data.store import EpisodeStore, EpisodeStoreError
from pcflow.jobs.cli import main
from pcflow.jobs.collect import CollectConfig, collect

TASK = "raycast-tabletop"
ARGS = ["--task", TASK, "--steps", "2", "--image-size", "32", "--seed", "7"]
FIELDS = ("rgb", "depth", "segmentation", "flow", "flow_valid", "actions", "T_world_camera", "body_poses")


def assert_same_data(a: EpisodeStore, b: EpisodeStore):
    assert a.episodes() == b.episodes()
    for key in a.episodes():
        x, y = a.read_episode(*key), b.read_episode(*key)
        for name in FIELDS:
            assert np.array_equal(getattr(x, name), getattr(y, name)), (key, name)
        assert x.metadata == y.metadata


def test_killed_collection_resumes_to_the_uninterrupted_result(tmp_path):
    episodes = 40  # enough that the kill lands mid-way even on a fast machine
    out = tmp_path / "killed"
    command = [sys.executable, "-m", "pcflow", "collect", *ARGS, "--episodes", str(episodes),
               "--out", str(out), "--workers", "2"]
    process = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and process.poll() is None:
        if (out / "zarr.json").exists() and len(EpisodeStore(out).episodes()) >= 2:
            break
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)  # the main process and its workers, mid-collection
    process.wait()
    store = EpisodeStore(out)
    finished = store.episodes()
    assert 2 <= len(finished) < episodes, "the kill must land mid-way for this test to mean anything"
    for key in finished:  # every finished episode is complete and readable
        assert store.read_episode(*key).num_steps == 2

    main(["collect", *ARGS, "--episodes", str(episodes), "--out", str(out), "--workers", "2"])
    resumed = EpisodeStore(out)
    assert len(resumed) == episodes
    assert not any((out / ".partial").iterdir())
    reference = collect(CollectConfig(out=tmp_path / "reference", task=TASK, episodes=episodes, steps=2, seed=7,
                                      workers=1, image_size=32, progress=False))
    assert reference.collected == episodes
    assert_same_data(resumed, EpisodeStore(tmp_path / "reference"))
    splits = [split for split, _ in resumed.episodes()]
    assert splits.count("val") >= 1 and splits.count("test") >= 1
    ids = [eid for _, eid in resumed.episodes()]
    assert len(set(ids)) == episodes  # no episode in two splits
    seeds = {resumed.metadata(*key)["seed"] for key in resumed.episodes()}
    assert len(seeds) == episodes


def _collection_workers(pid: int) -> list[int]:
    """Pids of the pool workers of process ``pid`` (its spawned children, not the resource tracker)."""
    workers = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                parent = int(f.read().rsplit(")", 1)[1].split()[1])  # the field after the state
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmdline = f.read()
        except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
            continue  # the process ended while we looked
        if parent == pid and b"spawn_main" in cmdline and b"resource_tracker" not in cmdline:
            workers.append(int(entry))
    return workers


def test_killed_worker_fails_clearly_and_resume_completes(tmp_path):
    """One worker killed mid-collection: a clear error, finished episodes intact, the same command completes."""
    episodes = 16
    out = tmp_path / "store"
    command = [sys.executable, "-m", "pcflow", "collect", *ARGS, "--episodes", str(episodes),
               "--out", str(out), "--workers", "2"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline, killed = time.monotonic() + 90, False
    while time.monotonic() < deadline and process.poll() is None and not killed:
        workers = _collection_workers(process.pid)
        if workers and (out / "zarr.json").exists() and len(EpisodeStore(out).episodes()) >= 1:
            os.kill(workers[0], signal.SIGKILL)
            killed = True
        time.sleep(0.02)
    _, stderr = process.communicate(timeout=120)
    assert killed, "the kill must land mid-way for this test to mean anything"
    assert process.returncode != 0 and "a collection worker died" in stderr, stderr[-2000:]
    store = EpisodeStore(out)
    assert 1 <= len(store.episodes()) < episodes
    for key in store.episodes():
        assert store.read_episode(*key).num_steps == 2
    main(["collect", *ARGS, "--episodes", str(episodes), "--out", str(out), "--workers", "2"])
    resumed = EpisodeStore(out)
    reference = collect(CollectConfig(out=tmp_path / "reference", task=TASK, episodes=episodes, steps=2, seed=7,
                                      workers=1, image_size=32, progress=False))
    assert reference.collected == episodes
    assert_same_data(resumed, EpisodeStore(tmp_path / "reference"))


def test_resume_skips_and_extends(tmp_path):
    first = collect(CollectConfig(out=tmp_path / "s", task=TASK, episodes=3, steps=1, image_size=16, progress=False))
    assert (first.collected, first.skipped) == (3, 0)
    again = collect(CollectConfig(out=tmp_path / "s", task=TASK, episodes=5, steps=1, image_size=16, progress=False))
    assert (again.collected, again.skipped) == (2, 3)
    with pytest.raises(EpisodeStoreError, match="differs in"):
        collect(CollectConfig(out=tmp_path / "s", task=TASK, episodes=5, steps=2, image_size=16, progress=False))


def test_unknown_task_and_bad_options(tmp_path):
    with pytest.raises(ValueError, match="unknown task 'pushh'.*raycast-tabletop"):
        collect(CollectConfig(out=tmp_path / "s", task="pushh", episodes=1))
    with pytest.raises(ValueError, match="episodes must be an integer >= 1"):
        collect(CollectConfig(out=tmp_path / "s", task=TASK, episodes=0))
    with pytest.raises(ValueError, match="split_fractions"):
        collect(CollectConfig(out=tmp_path / "s", task=TASK, episodes=1, split_fractions=(1.0, 0.5, 0.0)))
    assert not (tmp_path / "s").exists()  # nothing written on bad input


def test_an_empty_split_is_warned_about_at_collection(tmp_path):
    with pytest.warns(UserWarning, match=r"4 episodes at --split-fractions 0.8 0.1 0.1 leave the test split empty"):
        collect(CollectConfig(out=tmp_path / "s", task=TASK, episodes=4, steps=1, image_size=16, progress=False))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every split with a share gets an episode: no warning
        collect(CollectConfig(out=tmp_path / "t", task=TASK, episodes=4, steps=1, image_size=16, progress=False,
                              split_fractions=(0.5, 0.25, 0.25)))


def test_convert_both_ways(tmp_path):
    collect(CollectConfig(out=tmp_path / "store", task=TASK, episodes=2, steps=2, image_size=32, progress=False))
    main(["convert", str(tmp_path / "store"), str(tmp_path / "paper"), "--video", "lossless"])
    main(["convert", str(tmp_path / "paper"), str(tmp_path / "back")])
    a, b = EpisodeStore(tmp_path / "store"), EpisodeStore(tmp_path / "back")
    assert a.episodes() == b.episodes()
    x, y = a.read_episode(*a.episodes()[0]), b.read_episode(*b.episodes()[0])
    assert np.array_equal(x.rgb, y.rgb) and np.array_equal(x.actions, y.actions)
    assert np.abs(x.depth - y.depth).max() <= 5e-4 + 1e-7


def test_push_task_end_to_end(tmp_path):
    import pcflow.sim  # noqa: F401  (first: it sets MUJOCO_GL before mujoco loads)

    pytest.importorskip("mujoco")
    main(["collect", "--task", "push", "--episodes", "2", "--out", str(tmp_path / "push"), "--steps", "2",
          "--image-size", "32", "--workers", "1"])
    store = EpisodeStore(tmp_path / "push")
    assert len(store) == 2
    episode = store.read_episode(*store.episodes()[0])
    assert episode.rgb.shape == (3, 32, 32, 3) and episode.metadata["task"] == "push"
    assert episode.metadata["config"]["num_blocks"] == 2  # the task's default
    main(["collect", "--task", "push", "--episodes", "1", "--out", str(tmp_path / "one"), "--steps", "1",
          "--image-size", "32", "--task-options", "num_blocks", "1"])
    one = EpisodeStore(tmp_path / "one")
    episode = one.read_episode(*one.episodes()[0])
    assert episode.metadata["config"]["num_blocks"] == 1
    assert sum(name.startswith("block") for name in episode.metadata["body_names"]) == 1
