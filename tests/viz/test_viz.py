"""The viser app: scene contents, in-place updates, and a real browser rendering it."""

import os
import shutil

import numpy as np
import pytest
import torch

from pcflow.data.raycast import raycast_episode
from viz.app import EpisodeBrowser, FlowViewer, StepPrediction, show_flow
from viz.scene import NODE_NAMES, nice_scale


@pytest.fixture(scope="module")
def episode():
    return raycast_episode(seed=3, num_steps=3, image_size=48)


def half_flow_predictor(episode, t):
    return StepPrediction(flow=0.5 * episode.flow[t], next_rgb=episode.rgb[t])


@pytest.fixture
def browser(episode):
    app = EpisodeBrowser(["ep0", "ep1"], lambda name: episode if name == "ep0" else raycast_episode(4, 2, 48),
                         predictor=half_flow_predictor, port=18080, verbose=False)
    yield app
    app.close()


def expected_world_flow(episode, t):
    """GT flow of the valid pixels of frame t, rotated into the world frame (naive reference)."""
    valid = episode.flow_valid[t] & (episode.depth[t] > 0)
    R = episode.T_world_camera[t][:3, :3]
    return episode.flow[t][valid] @ R.T, valid


def test_scene_holds_the_episode(browser, episode):
    names = set(browser.server.scene._handle_from_node_name)
    assert set(NODE_NAMES.values()) <= names
    flow, valid = expected_world_flow(episode, 0)
    assert browser.scene.cloud.points.shape == (valid.sum(), 3)
    shown = browser.scene.flows()
    assert np.allclose(shown["gt"], flow, atol=1e-6)  # the flow shown is the data's flow
    assert np.allclose(shown["pred"], 0.5 * flow, atol=1e-6) and np.allclose(shown["error"], -0.5 * flow, atol=1e-6)
    segments = browser.scene.segments["gt"].points
    idx = browser.scene.arrow_idx
    assert segments.shape == (len(idx), 2, 3) and len(idx) > 10
    assert np.allclose((segments[:, 1] - segments[:, 0]) / browser.scene.scale, flow[idx], atol=1e-5)
    assert np.allclose(segments[:, 0], browser.scene.cloud.points[idx])
    assert browser.server.get_host() == "127.0.0.1"


def expected_flow_error_text(episode, t, predicted_fraction):
    """The numbers the browser must show for a prediction ``predicted_fraction * GT flow``, by hand."""
    flow, _ = expected_world_flow(episode, t)
    magnitude = np.linalg.norm(flow, axis=1)
    moving = magnitude > 1e-3
    error = (1 - predicted_fraction) * magnitude
    return (f"{100 * error.mean():.2f} cm ({len(flow)} points)",
            f"({moving.sum()} points, > 1 mm) {100 * error[moving].mean():.2f} cm vs zero flow "
            f"{100 * magnitude[moving].mean():.2f} cm (ratio {1 - predicted_fraction:.2f})")


def test_flow_error_numbers_on_moving_points(browser, episode):
    for t in (0, 2):
        browser.frame_slider.value = t
        text = browser.flow_error.content
        assert np.linalg.norm(episode.flow[t], axis=-1).max() > 1e-3  # something moves in this step
        for part in expected_flow_error_text(episode, t, 0.5):
            assert part in text, (part, text)
    plain = EpisodeBrowser(["ep0"], lambda name: episode, port=18090, verbose=False)
    try:
        assert plain.flow_error is None  # no model, no error to show
    finally:
        plain.close()


def test_flow_error_numbers_per_body(episode):
    """The effector's and the objects' moving-point numbers, each by hand from the segmentation."""
    import dataclasses

    from viz.app import body_error_text

    named = dataclasses.replace(episode, metadata={**episode.metadata, "effector_bodies": ["object1"]})
    t = 0
    pred = 0.5 * named.flow[t]
    text = body_error_text(named, t, pred)
    ids = named.segmentation[t]
    for name, bodies in (("effector", [1]), ("objects", [0, 2, 3])):
        keep = named.flow_valid[t] & np.isin(ids, bodies)
        magnitude = np.linalg.norm(named.flow[t][keep], axis=-1)
        moving = magnitude > 1e-3
        if moving.any():
            assert (f"**{name}** ({moving.sum()} moving points) {100 * 0.5 * magnitude[moving].mean():.2f} cm vs "
                    f"zero flow {100 * magnitude[moving].mean():.2f} cm (ratio 0.50)") in text, text
        else:
            assert f"**{name}**: still" in text, text
    assert "ratio 0.50" in text
    unnamed = dataclasses.replace(episode, metadata={"task": "recording"})
    assert body_error_text(unnamed, t, pred) == ""  # no body names, no per-body numbers


def test_stage1_predictions_are_shown():
    """A stage 1 trained alone (`pcflow view DATA --ckpt STAGE1`): its splatted flow reaches the scene, no frame."""
    from backbones import make_backbone
    from pcflow.geometry.frames import RGBDFrame
    from viz.app import stage1_predictor

    episode = raycast_episode(seed=5, num_steps=2, image_size=32)
    torch.manual_seed(0)
    backbone = make_backbone("unet2d", preset="tiny", action_dim=episode.action_dim).eval()
    app = EpisodeBrowser(["ep"], lambda name: episode, predictor=stage1_predictor(backbone), port=18620,
                         verbose=False)
    try:
        app.frame_slider.value = 1
        frame = RGBDFrame.from_numpy(episode.rgb[1], episode.depth[1], episode.intrinsics,
                                     T_world_camera=episode.T_world_camera[1])
        with torch.no_grad():
            flow = backbone(frame, torch.from_numpy(episode.actions[1:2])).image
        valid = episode.flow_valid[1] & (episode.depth[1] > 0)
        expected = flow[0].permute(1, 2, 0).numpy()[valid] @ episode.T_world_camera[1][:3, :3].T
        assert np.abs(expected).max() > 0
        assert np.allclose(app.scene.flows()["pred"], expected, atol=1e-5)
        assert "**Flow EPE**" in app.flow_error.content
        assert not app.images.predicted_next.visible
    finally:
        app.close()


def test_slider_moves_points_and_arrows(browser, episode):
    before = browser.scene.cloud.points.copy()
    node_count = len(browser.server.scene._handle_from_node_name)
    browser.frame_slider.value = 2  # runs the callback, as a click in the browser would
    flow, valid = expected_world_flow(episode, 2)
    assert browser.scene.cloud.points.shape == (valid.sum(), 3)
    assert not np.array_equal(browser.scene.cloud.points[: len(before)], before[: len(browser.scene.cloud.points)])
    assert np.allclose(browser.scene.flows()["gt"], flow, atol=1e-6)
    assert np.array_equal(browser.images.gt_next.image, episode.rgb[3])
    assert len(browser.server.scene._handle_from_node_name) == node_count  # updated in place, nothing added
    browser.episode_dropdown.value = "ep1"
    assert browser.episode.num_steps == 2 and browser.frame_slider.value == 0


def test_colour_modes_and_toggles(browser):
    browser.scene.color_by.value = "gt flow"
    gt_colors = browser.scene.cloud.colors.copy()
    moving = np.linalg.norm(browser.scene.flows()["gt"], axis=1) > 1e-4
    assert (gt_colors[~moving] == 128).all() and not (gt_colors[moving] == 128).all()  # zero flow is mid-grey
    browser.scene.show["gt"].value = False
    assert not browser.scene.segments["gt"].visible
    browser.scene.auto_scale.value = False
    browser.scene.arrow_scale.value = 3.0
    seg = browser.scene.segments["pred"].points
    idx = browser.scene.arrow_idx
    assert np.allclose(seg[:, 1] - seg[:, 0], 3.0 * browser.scene.flows()["pred"][idx], atol=1e-6)


def test_live_updates_in_place_and_busy_port():
    rng = np.random.default_rng(0)
    with FlowViewer(port=18100, verbose=False) as viewer, FlowViewer(port=18100, verbose=False) as other:
        assert viewer.port != other.port  # a busy port moves on to a free one
        nodes = len(viewer.server.scene._handle_from_node_name)
        for n in (100, 250, 50):  # a training loop pushing frames of varying size
            points = torch.from_numpy(rng.normal(size=(n, 3))).float()
            viewer.update(points, gt_flow=0.01 * torch.ones(n, 3))
            assert viewer.scene.cloud.points.shape == (n, 3)
        assert len(viewer.server.scene._handle_from_node_name) == nodes
    with pytest.raises(ValueError, match=r"gt_flow must have shape \(4, 3\)"):
        with FlowViewer(port=18110, verbose=False) as viewer:
            viewer.update(np.zeros((4, 3)), gt_flow=np.zeros((5, 3)))


def test_show_flow_two_lines():
    viewer = show_flow(np.random.default_rng(1).normal(size=(30, 3)), flow=np.full((30, 3), 0.02), port=18120)
    try:
        assert viewer.scene.cloud.points.shape == (30, 3) and viewer.scene.segments["gt"].visible
    finally:
        viewer.close()


def test_nice_scale():
    assert [nice_scale(v) for v in (0.7, 1.0, 3.3, 7.0, 12.0, 0.0)] == [0.5, 1.0, 2.0, 5.0, 10.0, 1.0]


def test_real_browser_renders_the_scene(browser, tmp_path):
    """Headless Chromium opens the page; the WebGL canvas draws the tabletop."""
    if shutil.which("chromium") is None and not os.environ.get("CI"):
        pytest.skip("Debian chromium not installed (make setup installs it)")
    from viz.screenshot import screenshot

    path = tmp_path / "viewer.png"
    image = screenshot(browser.url, path).astype(int)
    assert path.stat().st_size > 10_000
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    table = (r - b > 40) & (r > g) & (g > b)  # the brown tabletop points, not the white page or the GUI
    green_arrows = (g - r > 60) & (g - b > 60)
    assert table.sum() > 2000, table.sum()
    assert green_arrows.sum() > 50, green_arrows.sum()


def test_pcflow_view_on_a_collected_store(tmp_path):
    """`pcflow view STORE` serves the store's episodes (checked through the screenshot path)."""
    import subprocess
    import sys

    from pcflow.jobs.collect import CollectConfig, collect
    from viz.app import browse_data

    collect(CollectConfig(out=tmp_path / "store", task="push", episodes=2, steps=3, image_size=48, progress=False))
    app = browse_data(tmp_path / "store", port=18300, verbose=False)
    try:
        names = app.episode_dropdown.options
        assert len(names) == 2 and all("/" in n for n in names)
        assert app.scene.cloud.points.shape[0] > 1000
    finally:
        app.close()
    if shutil.which("chromium") is None and not os.environ.get("CI"):
        pytest.skip("Debian chromium not installed (make setup installs it)")
    shot = tmp_path / "view.png"
    result = subprocess.run([sys.executable, "-m", "pcflow", "view", str(tmp_path / "store"), "--port", "18310",
                             "--screenshot", str(shot)], capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr[-2000:]
    assert shot.stat().st_size > 10_000


def test_checkpoint_predictions_are_shown(tmp_path):
    """`pcflow view DATA --ckpt RUN`: a saved world model's flow and next frame reach the scene."""
    from pcflow.geometry.frames import RGBDFrame
    from pcflow.models.world_model import WorldModel, world_model_config
    from viz.app import world_model_predictor

    episode = raycast_episode(seed=5, num_steps=2, image_size=32)
    torch.manual_seed(0)
    model = WorldModel(world_model_config("flowdreamer", "tiny", action_dim=episode.action_dim, num_inference_steps=2))
    model.save_pretrained(tmp_path / "model")
    loaded = WorldModel.from_pretrained(tmp_path / "model")
    app = EpisodeBrowser(["ep"], lambda name: episode, predictor=world_model_predictor(loaded), port=18600,
                         verbose=False)
    try:
        frame = RGBDFrame.from_numpy(episode.rgb[1], episode.depth[1], episode.intrinsics,
                                     T_world_camera=episode.T_world_camera[1])
        next_rgb, flow, _ = model.predict(frame, torch.from_numpy(episode.actions[1:2]), seed=1)
        app.frame_slider.value = 1
        valid = episode.flow_valid[1] & (episode.depth[1] > 0)
        expected = flow[0].permute(1, 2, 0).numpy()[valid] @ episode.T_world_camera[1][:3, :3].T
        assert np.allclose(app.scene.flows()["pred"], expected, atol=1e-5)
        assert np.array_equal(app.images.predicted_next.image, (next_rgb[0].permute(1, 2, 0) * 255).round().byte().numpy())
    finally:
        app.close()
