"""The zarr episode store: exact round trip, splits, atomic writes, clear errors on bad data."""

import json
import os
import shutil

import numpy as np
import pytest

from pcflow.data.raycast import raycast_episode
from pcflow.data.store import STORE_VERSION, EpisodeStore, EpisodeStoreError, assign_splits, episode_seed, is_store

FIELDS = ("rgb", "depth", "segmentation", "flow", "flow_valid", "actions", "T_world_camera", "body_poses", "states")


@pytest.fixture(scope="module")
def episode():
    return raycast_episode(seed=5, num_steps=3, image_size=32)


def assert_episodes_equal(a, b):
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert a.intrinsics == b.intrinsics
    assert a.metadata == b.metadata


def test_round_trip_is_exact(tmp_path, episode):
    store = EpisodeStore(tmp_path / "s", mode="a", collection={"task": "t"})
    store.write_episode("val", "000007", episode)
    reopened = EpisodeStore(tmp_path / "s")
    assert reopened.episodes() == [("val", "000007")]
    assert is_store(tmp_path / "s") and reopened.attrs["version"] == STORE_VERSION
    assert_episodes_equal(reopened.read_episode("val", "000007"), episode)
    window = reopened.read_window("val", "000007", 1, 2)
    assert np.array_equal(window.rgb, episode.rgb[1:4]) and np.array_equal(window.flow, episode.flow[1:3])
    assert np.array_equal(window.actions, episode.actions[1:3])
    assert episode.body_poses is not None and np.array_equal(reopened.body_poses("val", "000007"), episode.body_poses)
    assert not (tmp_path / "s" / ".partial").exists() or not any((tmp_path / "s" / ".partial").iterdir())


def test_optional_fields_absent(tmp_path, episode):
    import dataclasses

    bare = dataclasses.replace(episode, body_poses=None, states=None, metadata={})
    store = EpisodeStore(tmp_path / "s", mode="a")
    store.write_episode("train", "a", bare)
    assert_episodes_equal(store.read_episode("train", "a"), bare)
    assert store.body_poses("train", "a") is None


def test_splits_are_disjoint_proportional_and_prefix_stable():
    splits = assign_splits(100, (0.8, 0.1, 0.1))
    assert [splits.count(s) for s in ("train", "val", "test")] == [80, 10, 10]
    assert assign_splits(37, (0.8, 0.1, 0.1)) == splits[:37]  # collecting more never moves old episodes
    assert assign_splits(10, (0.0, 0.5, 0.5)).count("train") == 0
    with pytest.raises(ValueError, match="split_fractions"):
        assign_splits(3, (0.5, 0.5, 0.5))
    seeds = {episode_seed(0, i) for i in range(1000)} | {episode_seed(1, i) for i in range(1000)}
    assert len(seeds) == 2000  # no episode shared between indices or base seeds


def test_existing_episode_is_not_overwritten_silently(tmp_path, episode):
    store = EpisodeStore(tmp_path / "s", mode="a")
    store.write_episode("train", "x", episode)
    with pytest.raises(EpisodeStoreError, match="already exists"):
        store.write_episode("train", "x", episode)
    store.write_episode("train", "x", episode, overwrite=True)
    assert store.episodes() == [("train", "x")]
    with pytest.raises(ValueError, match="read-only"):
        EpisodeStore(tmp_path / "s").write_episode("train", "y", episode)


def test_partial_episode_is_invisible_and_cleaned(tmp_path, episode):
    store = EpisodeStore(tmp_path / "s", mode="a")
    store.write_episode("train", "done", episode)
    # what a writer killed mid-episode leaves behind
    shutil.copytree(tmp_path / "s" / "train" / "done", tmp_path / "s" / ".partial" / "train-half-abc")
    assert store.episodes() == [("train", "done")]
    assert store.clean_partial() == 1
    assert store.episodes() == [("train", "done")]


def test_newer_store_version_is_refused(tmp_path, episode):
    EpisodeStore(tmp_path / "s", mode="a")
    meta = tmp_path / "s" / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["version"] = STORE_VERSION + 1
    meta.write_text(json.dumps(doc))
    with pytest.raises(EpisodeStoreError, match="format version 2.*upgrade pcflow"):
        EpisodeStore(tmp_path / "s")


def test_missing_and_corrupt_episodes_name_the_episode(tmp_path, episode):
    store = EpisodeStore(tmp_path / "s", mode="a")
    for eid in ("a", "b"):
        store.write_episode("train", eid, episode)
    with pytest.raises(EpisodeStoreError, match="train/zzz.*does not exist"):
        store.read_episode("train", "zzz")
    root = tmp_path / "s" / "train"
    os.remove(root / "a" / "flow" / "c" / "1" / "0" / "0" / "0")  # a lost chunk would silently read as zeros
    with pytest.raises(EpisodeStoreError, match=r"train/a .*corrupt.*'flow' has 2 of 3 chunk files"):
        EpisodeStore(tmp_path / "s").read_episode("train", "a")
    chunk = root / "b" / "depth" / "c" / "2" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF  # flipped bits: zstd's checksum catches them
    chunk.write_bytes(bytes(data))
    with pytest.raises(EpisodeStoreError, match=r"train/b .*corrupt.*'depth'"):
        EpisodeStore(tmp_path / "s").read_episode("train", "b")


def test_a_chunk_lost_after_the_episode_was_opened_is_an_error(tmp_path, episode):
    store = EpisodeStore(tmp_path / "s", mode="a")
    store.write_episode("train", "a", episode)
    reader = EpisodeStore(tmp_path / "s")
    np.testing.assert_array_equal(reader.read_window("train", "a", 0, 1).rgb, episode.rgb[:2])  # opens "a"
    os.remove(tmp_path / "s" / "train" / "a" / "rgb" / "c" / "2" / "0" / "0" / "0")
    np.testing.assert_array_equal(reader.read_window("train", "a", 0, 1).rgb, episode.rgb[:2])
    with pytest.raises(EpisodeStoreError, match=r"train/a .*corrupt.*'rgb'.*rgb/c/2/0/0/0 is missing"):
        reader.read_window("train", "a", 1, 1)  # zarr alone would read the lost frame as zeros


def test_not_a_store_and_bad_arguments(tmp_path):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "file.txt").write_text("x")
    with pytest.raises(EpisodeStoreError, match="not an episode store"):
        EpisodeStore(tmp_path / "junk")
    with pytest.raises(EpisodeStoreError, match="not an episode store"):
        EpisodeStore(tmp_path / "junk", mode="a")
    with pytest.raises(ValueError, match="mode"):
        EpisodeStore(tmp_path / "x", mode="w")
    store = EpisodeStore(tmp_path / "s", mode="a")
    with pytest.raises(ValueError, match="split"):
        store.episode_ids("training")
    with pytest.raises(ValueError, match="episode_id"):
        store.has_episode("train", "../evil")


def test_collection_config_must_match(tmp_path):
    EpisodeStore(tmp_path / "s", mode="a", collection={"task": "push", "seed": 0})
    with pytest.raises(EpisodeStoreError, match=r"differs in \['seed'\]"):
        EpisodeStore(tmp_path / "s", mode="a", collection={"task": "push", "seed": 1})


def test_interrupted_creation_leaves_nothing_behind(tmp_path, monkeypatch):
    """A kill just before the new store is published leaves no half-made zarr folder."""
    import pcflow.data.store as store_module

    real_rename = os.rename

    def interrupted(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(store_module.os, "rename", interrupted)
    with pytest.raises(KeyboardInterrupt):
        EpisodeStore(tmp_path / "s", mode="a", collection={"task": "push"})
    monkeypatch.setattr(store_module.os, "rename", real_rename)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    (tmp_path / "s").mkdir()  # an empty folder is a fine place for a new store
    EpisodeStore(tmp_path / "s", mode="a", collection={"task": "push"})
    assert EpisodeStore(tmp_path / "s").attrs["collection"] == {"task": "push"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]
