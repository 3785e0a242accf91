"""``pcflow dream``: the dreamer's rollout, the real simulator beside it, the viser app and what Save writes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from backbones import make_backbone
from pcflow.data.raycast import raycast_episode
from pcflow.data.store import EpisodeStore
from pcflow.geometry.frames import RGBDFrame
from pcflow.jobs.collect import CollectConfig, collect
from pcflow.jobs.dream import DreamConfig, dream_session, save_dream
from pcflow.models.dream import Dreamer
from pcflow.models.world_model import WorldModel, world_model_config
from viz.dream import NEXT_CLOUDS, DreamView


def first_frame(episode) -> RGBDFrame:
    return RGBDFrame.from_numpy(episode.rgb[0], episode.depth[0], episode.intrinsics,
                                T_world_camera=episode.T_world_camera[0])


@pytest.fixture(scope="module")
def episode():
    return raycast_episode(seed=2, num_steps=3, image_size=32)


def still_backbone(action_dim: int, **options):
    """A stage 1 whose flow is zero everywhere: its last layer's weights and bias are zero."""
    bound = [0.03] * action_dim
    backbone = make_backbone("unet2d", preset="tiny", action_dim=action_dim, action_low=[-b for b in bound],
                             action_high=bound, **options)
    last = [m for m in backbone.modules() if isinstance(m, torch.nn.Conv2d)][-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    return backbone


def test_a_still_stage1_dreams_the_frame_it_starts_from(episode):
    """Points moved by zero flow land where they were: the imagined depth and colours are the start frame's."""
    frame = first_frame(episode)
    dreamer = Dreamer(still_backbone(episode.action_dim, use_previous_flow=True, action_history=1), frame)
    for _ in range(2):
        step = dreamer.step(episode.actions[0])
    assert step.flow.abs().max() == 0
    valid = frame.depth > 0
    assert torch.equal(step.frame.depth[valid], frame.depth[valid])
    assert torch.allclose(step.frame.rgb.expand(-1, 3, -1, -1)[valid.expand(-1, 3, -1, -1)],
                          frame.rgb[valid.expand(-1, 3, -1, -1)], atol=1e-6)
    with pytest.raises(ValueError, match="action must be 3 finite numbers"):
        dreamer.step([0.0, float("nan"), 0.0])


def test_the_dream_is_seeded_undoable_and_rolls_from_what_it_imagined(episode):
    torch.manual_seed(0)
    model = WorldModel(world_model_config("flowdreamer", "tiny", action_dim=episode.action_dim, num_inference_steps=2))
    frame = first_frame(episode)
    bounds = (episode.metadata["action_low"], episode.metadata["action_high"])
    with pytest.raises(ValueError, match="records no action bounds"):
        Dreamer(model, frame)
    runs = []
    for _ in range(2):
        dreamer = Dreamer(model, frame, seed=5, action_bounds=bounds)
        runs.append([dreamer.step(a) for a in episode.actions[:2]])
    for a, b in zip(*runs, strict=True):
        assert torch.equal(a.frame.rgb, b.frame.rgb) and torch.equal(a.flow, b.flow)  # same seed, same dream
    second = runs[0][1]
    expected = model.predict(runs[0][0].frame, torch.from_numpy(episode.actions[1])[None], seed=6)
    assert torch.equal(second.frame.rgb, expected.next_rgb.clamp(0, 1))  # step 2 starts from imagined step 1
    assert dreamer.undo() is runs[1][1] and dreamer.frame is runs[1][0].frame
    dreamer.reset()
    assert dreamer.frame is frame and not dreamer.steps


@pytest.fixture(scope="module")
def push_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("dream") / "store"
    collect(CollectConfig(out=root, task="push", episodes=1, steps=4, image_size=32, split_fractions=(0, 0, 1),
                          task_options={"num_blocks": 1}, progress=False))
    return root


def test_the_simulator_twin_replays_the_recorded_episode(push_store, tmp_path):
    """Reset to the episode's state at t, the recorded action gives the recorded next frame and flow exactly."""
    still = still_backbone(2)
    still.save_pretrained(tmp_path / "model")
    dreamer, real, record = dream_session(DreamConfig(path=push_store, ckpt=tmp_path / "model", t=1))
    try:
        store = EpisodeStore(push_store)
        episode = store.read_episode("test", store.episode_ids("test")[0])
        assert real is not None and record["dreamed_from"]["t"] == 1
        assert np.array_equal(dreamer.start.rgb[0].permute(1, 2, 0).mul(255).round().byte().numpy(), episode.rgb[1])
        truth = real.step(episode.actions[1])
        assert np.array_equal(truth.frame.rgb[0].permute(1, 2, 0).mul(255).round().byte().numpy(), episode.rgb[2])
        assert np.allclose(truth.flow[0].permute(1, 2, 0).numpy(), episode.flow[1], atol=1e-6)
        real.undo()
        truth_again = real.step(episode.actions[1])
        assert torch.equal(truth_again.frame.rgb, truth.frame.rgb)  # undo restored the state
    finally:
        real.close()


def test_the_app_steps_both_worlds_scores_them_and_saves(push_store, tmp_path):
    """A real viser server: Step shows the predicted and the true flow, both next clouds and the step's
    numbers; Undo goes back; Save writes an imagined and a real episode that read back."""
    still = still_backbone(2)
    still.save_pretrained(tmp_path / "model")
    dreamer, real, record = dream_session(DreamConfig(path=push_store, ckpt=tmp_path / "model"))
    view = DreamView(dreamer, real, action_names=["x", "y"], action_unit="m", port=18700, verbose=False,
                     on_save=lambda d, r: save_dream(tmp_path / "out", d, r, record))
    try:
        view.set_direction("+x")
        assert view.action[0] == pytest.approx(0.7 * dreamer.action_high[0]) and view.action[1] == 0
        shown = view.step()
        assert shown["step"] == 1 and "against the simulator" in view.status.content
        scores = shown["scores"]
        assert scores["moving_ratio"] == pytest.approx(1.0)  # a still stage 1 errs exactly as zero flow does
        flows = view.scene.flows()
        truth = real.steps[-1]
        assert np.abs(flows["gt"]).max() > 1e-3 and np.abs(flows["pred"]).max() == 0  # the pusher moved
        assert view.next_clouds["real"].points.shape[0] > 1 and view.next_clouds["imagined"].points.shape[0] > 1
        assert set(NEXT_CLOUDS.values()) <= set(view.server.scene._handle_from_node_name)
        assert np.array_equal(view.image_real.image, truth.frame.rgb[0].permute(1, 2, 0).mul(255).round().byte().numpy())
        view.run(2)
        assert len(dreamer.steps) == len(real.steps) == 3
        view.undo()
        assert len(dreamer.steps) == len(real.steps) == 2
        where = view.save()
        assert "000_imagined" in where and "000_real" in where
        store = EpisodeStore(tmp_path / "out" / "episodes")
        imagined, actual = (store.read_episode("test", f"000_{kind}") for kind in ("imagined", "real"))
        assert imagined.num_steps == actual.num_steps == 2
        assert np.array_equal(imagined.actions, actual.actions)
        assert imagined.metadata["predicted"] and not actual.metadata["predicted"]
        assert (tmp_path / "out" / "dream_000.gif").stat().st_size > 1000
        view.reset()
        assert not dreamer.steps and not real.steps
        # the effector target: dragged 10 cm along +x, it becomes the largest step toward it
        assert view.target is not None
        start = real.effector_xyz()
        action = view.aim(start + np.array([0.1, 0.0, 0.0]))
        assert action == pytest.approx([dreamer.action_high[0], 0.0]) and view.action == pytest.approx(action)
        view.step()
        assert real.effector_xyz()[0] - start[0] == pytest.approx(dreamer.action_high[0], abs=2e-3)
    finally:
        view.close()
        real.close()


def test_pcflow_dream_serves_the_app_and_takes_a_step(push_store, tmp_path):
    """`pcflow dream STORE --ckpt MODEL`: the command line serves the app (checked through the screenshot path,
    after one step), holding the writer lock of --out."""
    import os
    import shutil
    import subprocess
    import sys

    if shutil.which("chromium") is None and not os.environ.get("CI"):
        pytest.skip("Debian chromium not installed (make setup installs it)")
    still_backbone(2).save_pretrained(tmp_path / "model")
    shot = tmp_path / "dream.png"
    result = subprocess.run([sys.executable, "-m", "pcflow", "dream", str(push_store), "--ckpt", str(tmp_path / "model"),
                             "--out", str(tmp_path / "out"), "--port", "18720", "--screenshot", str(shot)],
                            capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "beside the simulator" in result.stdout and shot.stat().st_size > 10_000
    assert (tmp_path / "out" / ".pcflow.lock").is_file()
