"""How much of a body's motion one action explains: is a task Markov in (frame, action)?

Fits the effector's (or, with ``--body``, any recorded body's) step ``d_t = p_{t+1} - p_t`` (world frame, from the
recorded body poses) by least squares on three inputs, over every step but an
episode's first of the store's ``split``:

* ``a_t`` -- what a world model that sees one action has;
* ``a_t, a_{t-1}`` -- with an action history of 1 (``action_history=1``);
* ``a_t, d_{t-1}`` -- with the previous step's motion (what a second frame would show).

and prints ``R^2`` and the RMS residual of each side by side. A pushed sphere
that moves by its action scores ~1 on the first; an arm whose controller
carries velocity over steps does not, and the gap says how much an action
history can recover. A body the effector only pushes, like the drawer, can
keep moving after the contact ends; ``--body drawer`` measures how much of
its step the previous one explains. Run from the repository root::

    python benchmarks/action_predictability.py --data data/rs_push64
    python benchmarks/action_predictability.py --data data/drawer64 --body drawer
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a file, this folder would come first and shadow the `backbones` package
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np  # noqa: E402

from pcflow.data.store import EpisodeStore  # noqa: E402

#: effector bodies of the built-in tasks, tried in order
EFFECTORS = ("gripper0_right_eef", "effector")


def _fit(inputs: np.ndarray, targets: np.ndarray) -> tuple[float, float]:
    """``(R^2, rms residual)`` of the least-squares affine fit of ``targets`` ``(N, 3)`` on ``inputs`` ``(N, F)``."""
    design = np.c_[inputs, np.ones(len(inputs))]
    weights, *_ = np.linalg.lstsq(design, targets, rcond=None)
    residual = targets - design @ weights
    total = ((targets - targets.mean(0)) ** 2).sum()
    return float(1 - (residual ** 2).sum() / total), float(np.sqrt((residual ** 2).sum(1).mean()))


def main(data: Path = Path("data/rs_push64"), split: str = "train", body: str | None = None) -> dict:
    """Fit and print (see the module docstring); returns ``{input: (R^2, rms metres)}``.

    Args:
        data: an episode store written by ``pcflow collect`` (it records body poses).
        split: the episodes to fit.
        body: the body whose step is fitted (None: the effector, the first of :data:`EFFECTORS` the
            episodes have).
    """
    store = EpisodeStore(data)
    episodes = store.episode_ids(split)
    if not episodes:
        raise SystemExit(f"{data} has no {split} episodes")
    names = store.metadata(split, episodes[0])["body_names"]
    body = body or next((name for name in EFFECTORS if name in names), None)
    if body not in names:
        raise SystemExit(f"no effector body {body!r} in {data}; bodies: {names}")
    index = names.index(body)
    rows: dict[str, list] = {"a_t": [], "a_t, a_t-1": [], "a_t, d_t-1": []}
    targets = []
    for episode_id in episodes:
        episode = store.read_episode(split, episode_id)
        steps = np.diff(episode.body_poses[:, index, :3, 3], axis=0)
        actions = episode.actions[:, :3]
        for t in range(1, len(actions)):
            rows["a_t"].append(actions[t])
            rows["a_t, a_t-1"].append(np.r_[actions[t], actions[t - 1]])
            rows["a_t, d_t-1"].append(np.r_[actions[t], steps[t - 1]])
            targets.append(steps[t])
    targets = np.array(targets)
    results = {name: _fit(np.array(inputs), targets) for name, inputs in rows.items()}
    print(f"{data} ({split}, {len(episodes)} episodes, {len(targets)} steps): {body!r} moves "
          f"{1e3 * np.linalg.norm(targets, axis=1).mean():.1f} mm per step on average")
    print("| fit from | R^2 | rms residual (mm) |")
    print("|---|---:|---:|")
    for name, (r2, rms) in results.items():
        print(f"| {name} | {r2:.3f} | {1e3 * rms:.2f} |")
    return results


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
