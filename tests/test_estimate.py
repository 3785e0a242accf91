"""Estimated scene flow (optical flow + depth) against ground truth, and depth alignment."""

import dataclasses

import numpy as np
import pytest

from pcflow.data.estimate import align_depth, estimate_scene_flow, evaluate_estimated_flow, flow_epe
from pcflow.data.raycast import raycast_episode


@pytest.fixture(scope="module")
def episode():
    return raycast_episode(seed=3, num_steps=3, image_size=64)


@pytest.mark.parametrize("method", ["farneback", "dis"])
def test_estimated_flow_beats_zero_flow_on_moving_pixels(episode, method):
    report = evaluate_estimated_flow(episode, method=method)
    assert report["moving_pixels"] > 100
    assert report["coverage"] > 0.3
    # a clear margin: farneback (the default) at most half the zero-flow end-point error, DIS at most 3/4
    # (measured at 64 px: ~0.3x and ~0.55x)
    limit = 0.5 if method == "farneback" else 0.75
    assert report["epe_estimated_m"] < limit * report["epe_zero_flow_m"], report


def test_static_scene_has_near_zero_flow_and_moving_camera_is_compensated(episode):
    T0 = episode.T_world_camera[0]
    flow, valid = estimate_scene_flow(episode.rgb[0], episode.rgb[0], episode.depth[0], episode.depth[0],
                                      episode.intrinsics)
    assert valid.mean() > 0.5 and np.abs(flow[valid]).max() < 1e-3
    # same images, but the camera moved 5 cm along its x: the points moved with it, +5 cm in camera t's x
    T1 = T0.copy()
    T1[:3, 3] += T0[:3, :3] @ np.array([0.05, 0.0, 0.0])
    flow, valid = estimate_scene_flow(episode.rgb[0], episode.rgb[0], episode.depth[0], episode.depth[0],
                                      episode.intrinsics, T0, T1)
    assert np.allclose(np.median(flow[valid], axis=0), [0.05, 0.0, 0.0], atol=1e-3)


def test_occlusions_are_masked(episode):
    """Pixels the forward-backward check rejects are not counted as valid."""
    flow, valid = estimate_scene_flow(episode.rgb[0], episode.rgb[1], episode.depth[0], episode.depth[1],
                                      episode.intrinsics, fb_max_px=1e-3)
    _, loose = estimate_scene_flow(episode.rgb[0], episode.rgb[1], episode.depth[0], episode.depth[1],
                                   episode.intrinsics, fb_max_px=5.0)
    assert valid.sum() < loose.sum() and not (valid & (episode.depth[0] == 0)).any()
    assert (flow[~valid] == 0).all()


def test_align_depth_recovers_scale_and_shift(rng):
    metric = rng.uniform(0.5, 3.0, (20, 30)).astype(np.float32)
    metric[rng.random(metric.shape) < 0.2] = 0.0  # sensor holes are ignored
    relative = np.where(metric > 0, (metric - 0.7) / 2.5, rng.uniform(-5, 5, metric.shape)).astype(np.float32)
    aligned, scale, shift = align_depth(relative, metric)
    assert scale == pytest.approx(2.5, rel=1e-5) and shift == pytest.approx(0.7, abs=1e-5)
    assert np.allclose(aligned[metric > 0], metric[metric > 0], atol=1e-5)
    disparity = np.where(metric > 0, 3.0 / np.maximum(metric, 1e-6) + 0.2, 1.0).astype(np.float32)
    aligned, scale, shift = align_depth(disparity, metric, inverse=True)
    assert np.allclose(aligned[metric > 0], metric[metric > 0], rtol=1e-4)
    with pytest.raises(ValueError, match="needs >= 2 valid pixels"):
        align_depth(relative, np.zeros_like(metric))
    with pytest.raises(ValueError, match="one shape"):
        align_depth(relative, metric[:5])


def test_bad_arguments(episode):
    with pytest.raises(ValueError, match="method"):
        estimate_scene_flow(episode.rgb[0], episode.rgb[1], episode.depth[0], episode.depth[1],
                            episode.intrinsics, method="raft")
    with pytest.raises(ValueError, match="depth_t must have shape"):
        estimate_scene_flow(episode.rgb[0], episode.rgb[1], episode.depth[0][:5], episode.depth[1],
                            episode.intrinsics)
    with pytest.raises(ValueError, match="both"):
        estimate_scene_flow(episode.rgb[0], episode.rgb[1], episode.depth[0], episode.depth[1],
                            episode.intrinsics, T_world_camera_t=np.eye(4))
    with pytest.raises(ValueError, match="must match"):
        flow_epe(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(3, bool))
    # the estimate is usable as an Episode (real data without ground truth)
    from pcflow.data.estimate import estimate_episode_flow

    est = estimate_episode_flow(dataclasses.replace(episode, metadata={}))
    assert est.flow.shape == episode.flow.shape and est.metadata["flow_source"] == "estimated"


def test_estimated_flow_on_the_push_simulator():
    import pcflow.sim  # first: it sets MUJOCO_GL before mujoco loads

    pytest.importorskip("mujoco")

    episode = pcflow.sim.collect_episode("push", seed=1, num_steps=4, image_size=64)
    report = evaluate_estimated_flow(episode)
    assert report["moving_pixels"] > 20
    assert report["epe_estimated_m"] < 0.5 * report["epe_zero_flow_m"], report  # ~0.1x measured at 128 px
