"""``pcflow dream``: drive a trained model in the browser from a stored frame, beside the real simulator.

Opens frame ``--t`` of one episode of a store (or a converted recording) with a world model or a
stage 1 trained alone (a run folder, a model folder or a shipped model's name) and serves
``viz.dream.DreamView``. Where the episode comes from a built-in simulated task and records
its simulator states (``pcflow collect`` episodes do), the same actions also drive the simulator
from the same state (``SimulatorTwin``), and every step is scored against it. Save writes the
imagined steps (and the real ones) as an episode store and a GIF under ``--out``, which
``pcflow view`` and ``pcflow eval`` read.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro

from backbones import FlowBackbone
from pcflow.data.datasets import open_source
from pcflow.data.episode import Episode
from pcflow.data.store import SPLITS, EpisodeStore
from pcflow.geometry.flow import flow_to_rgb
from pcflow.geometry.frames import RGBDFrame
from pcflow.io import check_output_dir, save_gif, to_uint8
from pcflow.locks import writer_lock
from pcflow.models.dream import Dreamer
from pcflow.sim import TASKS, make_env, scene_flow
from pcflow.training.checkpoints import load_model
from viz.dream import DreamView

__all__ = ["DreamConfig", "SimulatorTwin", "TrueStep", "dream", "dream_session"]

#: the collection record of the stores ``pcflow dream`` writes
DREAM_STORE_MARK = {"written_by": "pcflow dream"}


@dataclass
class DreamConfig:
    """Options of ``pcflow dream PATH``.

    Attributes:
        path: an episode store (``pcflow collect``) or a converted recording.
        ckpt: the model: a run folder of ``pcflow train``, a model folder, or a shipped model's name
            (``pcflow info`` lists them).
        episode: the episode to start from (default: the split's first).
        split: the split it is in.
        t: the step of the episode to start from.
        seed: a world model's sampling noise (step ``i`` uses ``seed + i``).
        num_inference_steps: a world model's sampler steps at the start (default: 2; a slider changes it).
        simulator: also drive the real simulator from the same state, where the episode records one.
        out: where Save writes the episode store and GIFs.
        host: interface to bind (0.0.0.0 exposes it to the network).
        port: first port to try.
        screenshot: write a headless-Chromium screenshot of the app after one step and exit.
    """

    path: tyro.conf.Positional[Path]
    ckpt: Path = Path("push64")
    episode: str | None = None
    split: Literal["train", "val", "test"] = "test"
    t: int = 0
    seed: int = 0
    num_inference_steps: int = 2
    simulator: bool = True
    out: Path = Path("outputs/dream")
    host: str = "127.0.0.1"
    port: int = 8080
    screenshot: Path | None = None


@dataclass
class TrueStep:
    """One step of the real simulator: the frames before and after (batch of 1), the true flow of frame t
    ``(1, 3, H, W)`` metres and where it is known ``(1, 1, H, W)``."""

    action: np.ndarray
    previous: RGBDFrame
    frame: RGBDFrame
    flow: torch.Tensor
    flow_valid: torch.Tensor
    state: np.ndarray
    sim_frame: object = field(repr=False, default=None)


def _rgbd(sim_frame) -> RGBDFrame:
    return RGBDFrame.from_numpy(sim_frame.rgb, sim_frame.depth, sim_frame.intrinsics,
                                T_world_camera=sim_frame.T_world_camera)


class SimulatorTwin:
    """The real simulator beside a dream: ``metadata``'s task (its recorded config) reset to ``state``.

    ``step(action)`` steps it and returns a ``TrueStep``; ``undo`` and ``reset`` restore the state
    before the last step and the start state.
    """

    def __init__(self, metadata: dict, state: np.ndarray, image_size: int) -> None:
        self.metadata = metadata
        self.env = make_env(metadata["task"], seed=int(metadata["seed"]), image_size=image_size,
                            **metadata.get("config", {}))
        self.start_state = np.asarray(state, np.float64)
        self.env.set_state(self.start_state)
        self.start_frame = self.env.render()
        self.steps: list[TrueStep] = []

    @property
    def frame(self) -> RGBDFrame:
        return self.steps[-1].frame if self.steps else _rgbd(self.start_frame)

    @property
    def targetable(self) -> bool:
        """Whether an effector target can become the action: the built-in tasks, whose actions move the
        effector along its first axes (robosuite's also open and close the gripper)."""
        return self.metadata["task"] in ("push", "drawer")

    def effector_xyz(self) -> np.ndarray:
        """``(3,)`` the effector's position in the world, metres."""
        return self.env.data.mocap_pos[self.env._mocap_id].copy()

    def action_toward(self, target_xyz) -> np.ndarray:
        """The action that moves the effector toward ``target_xyz`` (world, metres), within the action bounds."""
        position = self.env.effector_position()
        delta = np.asarray(target_xyz, np.float64)[: len(position)] - position
        low, high = (np.asarray(self.metadata[key], np.float64) for key in ("action_low", "action_high"))
        return np.clip(delta, low, high).astype(np.float32)

    def step(self, action) -> TrueStep:
        before = self.steps[-1].sim_frame if self.steps else self.start_frame
        self.env.step(np.asarray(action, np.float64))
        after = self.env.render()
        flow, valid = scene_flow(before, after)
        step = TrueStep(np.asarray(action, np.float32), _rgbd(before), _rgbd(after),
                        torch.from_numpy(flow).permute(2, 0, 1)[None], torch.from_numpy(valid)[None, None],
                        self.env.get_state(), after)
        self.steps.append(step)
        return step

    def undo(self) -> None:
        if self.steps:
            self.steps.pop()
            self.env.set_state(self.steps[-1].state if self.steps else self.start_state)

    def reset(self) -> None:
        self.steps.clear()
        self.env.set_state(self.start_state)

    def close(self) -> None:
        self.env.close()


def _episode_of(frames: list[RGBDFrame], flows: list[torch.Tensor], actions: list[np.ndarray],
                metadata: dict) -> Episode:
    """An episode of ``T + 1`` frames (batch of 1 each) and the ``T`` flows and actions between them."""
    rgb = to_uint8(torch.cat([f.rgb for f in frames]).clamp(0, 1).permute(0, 2, 3, 1))
    depth = torch.cat([f.depth for f in frames])[:, 0].numpy().astype(np.float32)
    return Episode(rgb=rgb, depth=depth, segmentation=np.full(depth.shape, -1, np.int32),
                   flow=torch.cat(flows).permute(0, 2, 3, 1).numpy().astype(np.float32),
                   flow_valid=depth[:-1] > 0, actions=np.stack(actions).astype(np.float32),
                   intrinsics=frames[0].intrinsics,
                   T_world_camera=np.stack([f.T_world_camera[0].numpy() for f in frames]).astype(np.float64),
                   metadata=metadata)


def save_dream(out: Path, dreamer: Dreamer, real: SimulatorTwin | None, source: dict) -> str:
    """Write the dream so far into the store ``out/episodes`` (``NNN_imagined``, and ``NNN_real`` beside it) and
    a GIF ``out/dream_NNN.gif`` (imagined | real | predicted flow); returns a line saying where."""
    if not dreamer.steps:
        return "nothing to save yet: take a step first"
    store = EpisodeStore(out / "episodes", mode="a", collection=DREAM_STORE_MARK)
    index = len(store.episode_ids("test"))
    name = f"{index:03d}"
    frames = [dreamer.start, *(s.frame for s in dreamer.steps)]
    actions = [s.action for s in dreamer.steps]
    store.write_episode("test", f"{name}_imagined", _episode_of(
        frames, [s.flow for s in dreamer.steps], actions, {**source, "predicted": True}))
    panels = [torch.cat([f.rgb for f in frames])]
    if real is not None and real.steps:
        real_frames = [_rgbd(real.start_frame), *(s.frame for s in real.steps)]
        store.write_episode("test", f"{name}_real", _episode_of(
            real_frames, [s.flow for s in real.steps], actions, {**source, "predicted": False}))
        panels.append(torch.cat([f.rgb for f in real_frames]))
    flows = torch.cat([torch.zeros_like(dreamer.steps[0].flow), *(s.flow for s in dreamer.steps)])
    panels.append(flow_to_rgb(flows)[0])
    gif = out / f"dream_{name}.gif"
    save_gif(gif, torch.cat(panels, dim=3).repeat_interleave(4, 2).repeat_interleave(4, 3), fps=2)
    return f"{out / 'episodes'} (test/{name}_imagined{', ' + name + '_real' if len(panels) > 2 else ''}) and {gif}"


def dream_session(config: DreamConfig) -> tuple[Dreamer, SimulatorTwin | None, dict]:
    """The dreamer at the configured frame, its real twin (None where there is no simulator to reset) and a
    record of where the dream started."""
    source = open_source(config.path)
    ids = source.episode_ids(config.split)
    if not ids:
        raise ValueError(f"{config.path} has no {config.split} episode: pass --split (one of {list(SPLITS)})")
    episode_id = config.episode or ids[0]
    if episode_id not in ids:
        raise ValueError(f"{config.path} has no {config.split} episode {episode_id!r}; it has {ids[:5]} ...")
    episode = source.read_episode(config.split, episode_id)
    if not 0 <= config.t < episode.num_steps:
        raise ValueError(f"--t {config.t} is not a step of episode {episode_id!r} (steps 0 .. {episode.num_steps - 1})")
    model = load_model(config.ckpt)
    if model.config.action_dim != episode.action_dim:
        raise ValueError(f"--ckpt {config.ckpt} takes {model.config.action_dim}-D actions; the episode's are "
                         f"{episode.action_dim}-D")
    frame = RGBDFrame.from_numpy(episode.rgb[config.t], episode.depth[config.t], episode.intrinsics,
                                 T_world_camera=episode.T_world_camera[config.t])
    recorded_bounds = (episode.metadata.get("action_low"), episode.metadata.get("action_high"))
    dreamer = Dreamer(model, frame, seed=config.seed,
                      num_inference_steps=None if isinstance(model, FlowBackbone) else config.num_inference_steps,
                      past_actions=episode.actions[:config.t],
                      action_bounds=None if None in recorded_bounds else recorded_bounds)
    real = None
    metadata = episode.metadata
    states = getattr(episode, "states", None)
    if config.simulator and metadata.get("task") in TASKS.names() and states is not None and len(states):
        real = SimulatorTwin(metadata, states[config.t], int(episode.rgb.shape[1]))
    record = {"dreamed_from": {"path": str(config.path), "split": config.split, "episode": episode_id,
                               "t": config.t}, "model": str(config.ckpt), "task": metadata.get("task"),
              "seed": config.seed}
    return dreamer, real, record


def dream(config: DreamConfig) -> None:
    """Serve the dream app until Ctrl-C (or write the screenshot after one step and return)."""
    check_output_dir(config.out)
    dreamer, real, record = dream_session(config)
    names, unit = (["x", "y", "z"][:dreamer.action_dim], "m") if record["task"] in ("push", "drawer") else (None, "")
    try:
        with writer_lock(config.out, "pcflow dream"):
            view = DreamView(dreamer, real, action_names=names, action_unit=unit, host=config.host, port=config.port,
                             on_save=lambda d, r: save_dream(config.out, d, r, record))
            print(f"dreaming with {config.ckpt} from {record['dreamed_from']}"
                  + (" beside the simulator" if real is not None else ""))
            if config.screenshot is not None:  # the screenshot shows a step taken
                view.set_direction(next(iter(view.direction_axes)))
                view.step()
            view.serve_or_screenshot(config.screenshot)
    finally:
        if real is not None:
            real.close()

