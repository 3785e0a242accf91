"""Which bodies of an episode are the effector and which are the objects it acts on.

Flow metrics on a tabletop pool two very different motions: the effector, which follows the action
almost exactly, and the objects it pushes or pulls, whose motion depends on contact. Scoring them
apart (``pcflow eval``'s ``effector`` and ``objects`` columns) and drawing the transitions in which
an object moves more often (``pcflow train --object-oversample``) both need to know which is which.

Collection records the effector's bodies in each episode's metadata (``"effector_bodies"``: the
mocap sphere of the built-in tasks, every link of the robosuite arm and gripper); the **objects are
every other body** (static ones such as the table never move, so they add no moving point). An
episode's metadata may name them itself (``body_names``, ``effector_bodies``); stores collected
before the record existed fall back to the built-in tasks' names (``EFFECTOR_PREFIXES``)::

    groups = body_groups(source.metadata("test", episode_id))   # (N + 1,) int8, index -1 = no body
    codes = groups[segmentation]                                  # (H, W): 0 none, 1 effector, 2 object
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["BODY_GROUPS", "EFFECTOR", "EFFECTOR_PREFIXES", "OBJECT", "body_groups", "effector_body_names",
           "group_maps", "object_bodies"]

#: the body groups scored apart, by code: ``codes == k + 1`` is group ``BODY_GROUPS[k]``
BODY_GROUPS = ("effector", "objects")
EFFECTOR, OBJECT = 1, 2
#: the effector's body-name prefixes of stores that do not record ``effector_bodies``: the built-in
#: tasks' mocap ``effector``, robosuite's arm (``robot0_``) and gripper (``gripper0_``)
EFFECTOR_PREFIXES = ("effector", "robot0_", "gripper0_")


def effector_body_names(metadata: dict) -> list[str]:
    """The names of the effector's bodies in an episode (its ``body_names``); ``ValueError`` when the
    episode names no bodies."""
    names = metadata.get("body_names")
    if not names:
        raise ValueError("the episode names no bodies (its metadata has no 'body_names'), so the effector and "
                         "the objects cannot be told apart: a store written by pcflow collect has them")
    recorded = metadata.get("effector_bodies")
    if recorded is not None:
        unknown = sorted(set(recorded) - set(names))
        if unknown:
            raise ValueError(f"the episode's effector_bodies {unknown} are not among its body_names")
        return list(recorded)
    return [name for name in names if name.startswith(EFFECTOR_PREFIXES)]


def body_groups(metadata: dict) -> np.ndarray:
    """``(N + 1,)`` int8 lookup from a body index of the episode's segmentation to its group code
    (``EFFECTOR``, ``OBJECT``); the last entry, which index ``-1`` (no body) reads, is 0."""
    names = metadata.get("body_names") or []
    effector = set(effector_body_names(metadata))
    lookup = np.zeros(len(names) + 1, dtype=np.int8)
    for body, name in enumerate(names):
        lookup[body] = EFFECTOR if name in effector else OBJECT
    return lookup


def object_bodies(metadata: dict) -> list[int]:
    """The indices (into ``body_names``) of the bodies that are not the effector's."""
    return [int(i) for i in np.flatnonzero(body_groups(metadata)[:-1] == OBJECT)]


def group_maps(source, split: str, episode_ids: list[str], starts: list[int], length: int) -> torch.Tensor | None:
    """``(B, L, H, W)`` int8 group codes of the first frame of each of ``length`` steps of each window
    (episode ``episode_ids[b]`` from step ``starts[b]``), or None where the source records no
    segmentation or no body names (a paper-format set, a recording without them)."""
    if not hasattr(source, "segmentation"):
        return None
    maps = []
    for episode_id, start in zip(episode_ids, starts, strict=True):
        metadata = source.metadata(split, episode_id)
        if not metadata.get("body_names"):
            return None
        segmentation = source.segmentation(split, episode_id, slice(start, start + length))
        maps.append(torch.from_numpy(body_groups(metadata)[segmentation]))
    return torch.stack(maps)
