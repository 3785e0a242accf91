"""How well the true simulator state predicts a pushed body's step: what a stage 1 reading pixels could reach.

A stage 1 sees the state only through the frame (and the previous step's flow).
This fits the same target from the state itself: a small MLP maps the recorded
body poses (every body's position relative to the effector, and its yaw as
``sin, cos(k yaw)`` with ``k`` its symmetry: 4 for the square blocks, whose raw
rotation an MLP of this size does not learn to see as symmetric),
the effector's position, the action and the previous steps of the body and the
effector to the body's step ``d_t = p_{t+1} - p_t`` (its origin's translation,
world frame). It trains on the store's ``train`` episodes and scores the
``test`` episodes' steps in which the body moves (> 1 mm), as the stage-1
benchmarks do: mean ``|d_hat - d|`` over mean ``|d|`` (predicting zero), split by
whether the body moved the step before (``benchmarks/coasting_error.py``'s
groups). Where stage 1 errs far above this, it is not reading the state its
input shows; where it errs about as much, the task's dynamics are the limit.
Run from the repository root::

    python benchmarks/state_predictability.py --data data/stage1_push64 --body block0
    python benchmarks/state_predictability.py --data data/drawer64 --body drawer
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a file, this folder would come first and shadow the `backbones` package
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np  # noqa: E402
import torch  # noqa: E402

from pcflow.data.store import EpisodeStore  # noqa: E402

#: a step counts as moving above this many metres (the stage-1 metrics' threshold)
MOVING_M = 1e-3


def state_rows(store: EpisodeStore, split: str, body: str, effector: str,
               yaw_symmetry: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """``(N, F)`` state features and ``(N, 3)`` the body's next step, for every step but an episode's first."""
    features, targets = [], []
    for episode_id in store.episode_ids(split):
        episode = store.read_episode(split, episode_id)
        names = list(episode.metadata["body_names"])
        for name in (body, effector):
            if name not in names:
                raise SystemExit(f"no body {name!r} in {store.root}; bodies: {names}")
        moving = [i for i, name in enumerate(names) if name != "world"]
        b, e = names.index(body), names.index(effector)
        position = episode.body_poses[:, :, :3, 3]
        yaw = yaw_symmetry * np.arctan2(episode.body_poses[:, :, 1, 0], episode.body_poses[:, :, 0, 0])
        rotation = np.stack([np.sin(yaw), np.cos(yaw)], -1)
        step = np.diff(position, axis=0)
        for t in range(1, len(episode.actions)):
            features.append(np.concatenate([
                (position[t, moving] - position[t, e]).ravel(), rotation[t, moving].ravel(), position[t, e],
                episode.actions[t], step[t - 1, b], step[t - 1, e]]))
            targets.append(step[t, b])
    return np.asarray(features, np.float32), np.asarray(targets, np.float32)


def main(data: Path = Path("data/stage1_push64"), body: str = "block0", effector: str = "effector",
         yaw_symmetry: int = 4, steps: int = 6000, hidden: int = 256, seed: int = 0,
         threads: int = 1) -> dict[str, float]:
    """Fit and print (see the module docstring); returns ``{group: EPE / zero flow}`` on the test steps.

    Args:
        data: an episode store written by ``pcflow collect`` (it records body poses).
        body: the body whose step is predicted.
        effector: the effector's body name.
        yaw_symmetry: ``k``: a body looks the same after a turn by ``2 pi / k``.
        steps: optimiser steps (AdamW, batch 256, cosine decay from 1e-3).
        hidden: the MLP's width (three hidden layers).
        seed: initialisation and batch order.
        threads: torch CPU threads.
    """
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    store = EpisodeStore(data)
    train_x, train_y = state_rows(store, "train", body, effector, yaw_symmetry)
    test_x, test_y = state_rows(store, "test", body, effector, yaw_symmetry)
    for split, rows in (("train", train_x), ("test", test_x)):
        if len(rows) == 0:
            raise SystemExit(f"{data} has no {split} steps to fit or score (episodes of 2+ steps in its {split} split)")
    # a coordinate that varies by less than a millimetre (a body's height on the table) carries only
    # solver noise, which standardising would blow up to the size of the real inputs
    mean, scale = train_x.mean(0), np.maximum(train_x.std(0), MOVING_M)
    target_scale = float(np.abs(train_y).max()) or 1.0

    def inputs(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy((x - mean) / scale)

    net = torch.nn.Sequential(torch.nn.Linear(train_x.shape[1], hidden), torch.nn.SiLU(),
                              torch.nn.Linear(hidden, hidden), torch.nn.SiLU(),
                              torch.nn.Linear(hidden, hidden), torch.nn.SiLU(), torch.nn.Linear(hidden, 3))
    optimiser = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, steps)
    x, y = inputs(train_x), torch.from_numpy(train_y / target_scale)
    # the still steps are most of the data: weighed down, as the balanced flow loss does
    weight = torch.where(y.norm(dim=1) * target_scale > MOVING_M, 1.0, 0.2)
    for _ in range(steps):
        index = torch.randint(0, len(x), (256,))
        loss = (((net(x[index]) - y[index]) ** 2).sum(1) * weight[index]).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
    with torch.no_grad():
        predicted = net(inputs(test_x)).numpy() * target_scale
    size = np.linalg.norm(test_y, axis=1)
    error = np.linalg.norm(predicted - test_y, axis=1)
    moved_before = np.linalg.norm(test_x[:, -6:-3], axis=1) > MOVING_M
    groups = {"all": size > MOVING_M, f"{body} still before": (size > MOVING_M) & ~moved_before,
              f"{body} moving before": (size > MOVING_M) & moved_before}
    print(f"{data}: {body!r}'s step from the true state, MLP trained on {len(train_x)} train steps, "
          f"scored on the {int(groups['all'].sum())} test steps in which it moves")
    print("| test steps | count | EPE / zero | zero's EPE (mm) |")
    print("|---|---:|---:|---:|")
    ratios = {}
    for name, group in groups.items():
        ratios[name] = float(error[group].mean() / size[group].mean()) if group.any() else float("nan")
        print(f"| {name} | {int(group.sum())} | {ratios[name]:.3f} | {1e3 * size[group].mean():.1f} |")
    return ratios


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
