"""MuJoCo RGB-D camera, ground-truth scene flow, built-in tasks and scripted policies."""

import gc
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from pcflow.geometry.camera import CameraIntrinsics, project_points, unproject_depth
from pcflow.geometry.splat import sample_depth
from pcflow.sim import (
    TASKS,
    MujocoRGBDCamera,
    collect_episode,
    make_env,
    make_policy,
    scene_flow,
)

mujoco = pytest.importorskip("mujoco")  # after pcflow.sim, which picks the headless GL backend

# Not one of ours: a ball and a tumbling box fall onto a plane, watched by a
# camera that follows the box (mode="trackcom": it moves with the box's centre).
FALLING_XML = """
<mujoco>
  <option timestep="0.002"/>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom type="plane" size="3 3 0.1" rgba=".8 .8 .8 1"/>
    <body name="ball" pos="0.25 0.1 0.08">
      <geom type="sphere" size="0.08" rgba="1 0 0 1"/>
    </body>
    <body name="box" pos="-0.1 0 0.6">
      <freejoint/>
      <geom type="box" size="0.08 0.06 0.04" rgba="0 0.4 1 1"/>
      <camera name="follow" mode="trackcom" pos="0.3 -0.3 0.5" xyaxes="0.707 0.707 0 -0.539 0.539 0.647" fovy="55"/>
    </body>
    <camera name="fixed" pos="0.9 -0.9 0.9" xyaxes="1 1 0 -0.5 0.5 1" fovy="50"/>
  </worldbody>
</mujoco>"""


def falling_scene():
    model = mujoco.MjModel.from_xml_string(FALLING_XML)
    data = mujoco.MjData(model)
    data.qvel[3:6] = [4.0, -3.0, 6.0]  # tumble while falling
    mujoco.mj_forward(model, data)
    return model, data


def depth_errors(depth_t, flow, valid, depth_t1, intrinsics, T_world_camera_t, T_world_camera_t1, flow_scale=1.0):
    """``|z - D_{t+1}(u, v)|`` of frame t's ``valid`` points moved by ``flow_scale * flow``, in camera t+1.

    ``D_{t+1}`` is looked up bilinearly away from depth edges (``sample_depth``);
    points that leave the image or land on an edge are dropped.
    """
    points = unproject_depth(torch.from_numpy(depth_t.astype(np.float64)), intrinsics)[torch.from_numpy(valid)]
    moved = points + flow_scale * torch.from_numpy(flow[valid]).double()
    camera_t1_from_t = torch.from_numpy(np.linalg.inv(T_world_camera_t1) @ T_world_camera_t)
    moved = moved @ camera_t1_from_t[:3, :3].T + camera_t1_from_t[:3, 3]
    uv, z = project_points(moved, intrinsics.K)
    observed, ok = sample_depth(torch.from_numpy(depth_t1.astype(np.float64))[None, None], uv,
                                torch.zeros(len(uv), dtype=torch.int64))
    return (z[ok] - observed[ok]).abs().numpy()


def episode_errors(episode, flow_scale: float, min_flow: float = 0.003) -> np.ndarray:
    """Pooled depth errors over an episode's points that move more than ``min_flow`` metres."""
    errors = []
    for t in range(episode.num_steps):
        moving = episode.flow_valid[t] & (np.linalg.norm(episode.flow[t], axis=-1) > min_flow)
        errors.append(depth_errors(episode.depth[t], episode.flow[t], moving, episode.depth[t + 1],
                                   episode.intrinsics, episode.T_world_camera[t], episode.T_world_camera[t + 1],
                                   flow_scale))
    return np.concatenate(errors)


# ------------------------------------------------------------------ camera
def test_import_pcflow_sim_does_not_import_mujoco():
    code = "import sys, pcflow.sim; print('mujoco' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


def test_intrinsics_pose_depth_and_segmentation_match_the_simulator():
    model, data = falling_scene()
    camera = MujocoRGBDCamera(model, "fixed", width=96, height=80)
    frame = camera.render(data)
    assert camera.intrinsics == CameraIntrinsics.from_fov(50.0, 96, 80)
    R = frame.T_world_camera[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # OpenCV: +z looks at the scene (toward the origin), +y points down in the world
    assert R[:, 2] @ (-frame.T_world_camera[:3, 3]) > 0 and R[2, 1] < 0
    ball = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "ball")
    centre_camera = np.linalg.inv(frame.T_world_camera) @ np.r_[data.xpos[ball], 1.0]
    uv, _ = project_points(torch.from_numpy(centre_camera[None, :3]), camera.intrinsics.K)
    rows, cols = np.nonzero(frame.segmentation == ball)
    assert len(rows) > 30
    # a sphere's image is symmetric about its projected centre to within perspective skew
    np.testing.assert_allclose([cols.mean(), rows.mean()], uv[0].numpy(), atol=0.5)
    assert set(np.unique(frame.segmentation)) <= {-1, 0, ball, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "box")}
    # depth is z along the optical axis: ray-cast distance / |K^-1 [u v 1]|
    assert not frame.depth[frame.segmentation == -1].any()  # sky: nothing hit, invalid depth
    floor_rows, floor_cols = np.nonzero(frame.segmentation == 0)
    pixels = [(floor_rows[i], floor_cols[i]) for i in np.linspace(0, len(floor_rows) - 1, 4).astype(int)]
    origin, checked = frame.T_world_camera[:3, 3], 0
    for v, u in pixels + [(rows[len(rows) // 2], cols[len(cols) // 2])]:
        ray = np.array([(u - camera.intrinsics.cx) / camera.intrinsics.fx,
                        (v - camera.intrinsics.cy) / camera.intrinsics.fy, 1.0])
        direction = R @ ray
        geom = np.zeros(1, np.int32)
        distance = mujoco.mj_ray(model, data, origin, direction / np.linalg.norm(direction), None, 1, -1, geom)
        assert distance > 0 and model.geom_bodyid[geom[0]] == frame.segmentation[v, u]
        tolerance = 1e-3 if frame.segmentation[v, u] == 0 else 2e-3  # the ball is drawn tessellated
        assert frame.depth[v, u] == pytest.approx(distance / np.linalg.norm(ray), abs=tolerance)
        checked += 1
    assert checked == 5
    camera.close()


def test_flow_is_physically_consistent_with_a_moving_camera():
    model, data = falling_scene()
    camera = MujocoRGBDCamera(model, "follow", width=96, height=96)
    frames = [camera.render(data)]
    for _ in range(3):
        for _ in range(20):
            mujoco.mj_step(model, data)
        mujoco.mj_forward(model, data)
        frames.append(camera.render(data))
    box = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "box")
    for a, b in zip(frames[:-1], frames[1:]):
        assert not np.allclose(a.T_world_camera, b.T_world_camera)  # the camera moved
        flow, valid = scene_flow(a, b)
        assert valid.sum() == ((a.depth > 0) & (a.segmentation >= 0)).sum()
        static = valid & (a.segmentation == 0)
        assert np.abs(flow[static]).max() < 1e-6  # camera motion is not flow
        on_box = valid & (a.segmentation == box)
        assert on_box.sum() > 100 and np.linalg.norm(flow[on_box], axis=-1).min() > 0.003
        exact = depth_errors(a.depth, flow, on_box, b.depth, a.intrinsics, a.T_world_camera, b.T_world_camera)
        zero = depth_errors(a.depth, flow, on_box, b.depth, a.intrinsics, a.T_world_camera, b.T_world_camera, 0.0)
        assert np.median(exact) < 1e-3 and np.median(zero) > 5 * max(np.median(exact), 1e-3)
        # the static floor, seen from the moved camera, still lines up
        floor = depth_errors(a.depth, flow, static, b.depth, a.intrinsics, a.T_world_camera, b.T_world_camera)
        assert np.median(floor) < 1e-3
    camera.close()


def test_bad_camera_name_and_size():
    model, _ = falling_scene()
    with pytest.raises(ValueError, match="'nope' is not in the model.*fixed"):
        MujocoRGBDCamera(model, "nope")
    with pytest.raises(ValueError, match="width"):
        MujocoRGBDCamera(model, "fixed", width=0)
    with pytest.raises(ValueError, match="offscreen buffer"):
        MujocoRGBDCamera(model, "fixed", width=4096)


def assert_same_frame(frame, expected):
    for name in ("rgb", "depth", "segmentation"):
        np.testing.assert_array_equal(getattr(frame, name), getattr(expected, name), err_msg=name)


def test_cameras_made_one_after_another_or_together_render_like_a_fresh_one():
    # MuJoCo 3.x's Renderer.close deleted, by GL name, the framebuffer of whichever renderer's
    # context was current: a camera dropped after another was made broke that one (on 3.3.7:
    # IndexError in Renderer.render's segmentation). See pcflow.sim._mujoco.close_renderer.
    model, data = falling_scene()
    expected = {}
    for name in ("fixed", "follow"):
        camera = MujocoRGBDCamera(model, name, width=48)
        expected[name] = camera.render(data)
        camera.close()
        camera.close()  # closing twice is harmless
        assert expected[name].segmentation.max() > 0  # the scene's bodies are in view
    # create, render, drop (the old camera goes once the new one exists), create, render
    camera = MujocoRGBDCamera(model, "fixed", width=48)
    camera.render(data)
    for name in ("fixed", "follow", "fixed"):
        camera = MujocoRGBDCamera(model, name, width=48)
        assert_same_frame(camera.render(data), expected[name])
    # a dropped camera garbage-collected late (a reference cycle) while another renders
    camera._cycle = camera
    del camera
    camera = MujocoRGBDCamera(model, "follow", width=48)
    gc.collect()
    assert_same_frame(camera.render(data), expected["follow"])
    # two alive at once, rendering in turn, then one closed
    other = MujocoRGBDCamera(model, "fixed", width=48)
    for _ in range(2):
        assert_same_frame(other.render(data), expected["fixed"])
        assert_same_frame(camera.render(data), expected["follow"])
    other.close()
    assert_same_frame(camera.render(data), expected["follow"])
    camera.close()


# Helper geoms as third-party scenes carry them (gymnasium-robotics Fetch's mocap target: 2 m long
# crosshair bars of alpha 0.1 in group 0; robosuite's collision geoms in another group than the
# visual ones), in front of a sliding box. <statistic> pins the near/far planes, which otherwise
# follow the model's extent, so that a scene without the helpers renders the same depth buffer.
HELPER_XML = """
<mujoco>
  <option timestep="0.002" gravity="0 0 0"/>
  <statistic extent="2" center="0 0 0.2"/>
  <worldbody>
    <light pos="0 -0.5 3" dir="0 0 -1"/>
    <geom type="plane" size="3 3 0.1" rgba=".8 .8 .8 1"/>
    <body name="box" pos="0 0 0.12">
      <joint name="slide" type="slide" axis="0.6 0.8 0"/>
      <geom type="box" size="0.1 0.08 0.1" rgba="0 0.4 1 1"/>
    </body>
    <body name="target" mocap="true" pos="0 -0.35 0.14">{crosshair}</body>
    <body name="collision" mocap="true" pos="0.05 -0.3 0.14">{collision}</body>
    <camera name="front" pos="0 -1.2 0.45" xyaxes="1 0 0 0 0.35 1" fovy="50"/>
  </worldbody>
</mujoco>"""
CROSSHAIR = """<geom type="box" size="1 0.02 0.02" rgba="0 0.5 0 0.1" contype="0" conaffinity="0"/>
      <site type="sphere" size="0.03" rgba="1 0 0 1"/>"""
COLLISION_BAR = '<geom type="box" size="0.02 0.02 1" rgba="1 0 0 1" group="2" contype="0" conaffinity="0"/>'
HELPER_FILTER = dict(geom_groups=(0, 1), site_groups=(), hide_alpha_below=0.5)


def helper_scene(helpers: bool = True):
    xml = HELPER_XML.format(crosshair=CROSSHAIR if helpers else "", collision=COLLISION_BAR if helpers else "")
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    data.qvel[0] = 0.5  # the box slides away from the camera, to the right
    mujoco.mj_forward(model, data)
    return model, data


def test_default_render_is_mujocos_default_render():
    model, data = helper_scene()
    camera = MujocoRGBDCamera(model, "front", width=64)
    renderer = mujoco.Renderer(model, height=64, width=64)
    renderer.update_scene(data, camera=camera.camera_id)
    np.testing.assert_array_equal(camera.render(data).rgb, renderer.render())
    renderer.close()
    camera.close()


def test_geom_filter_leaves_helpers_out_of_rgb_depth_and_segmentation():
    model, data = helper_scene()
    clean_model, clean_data = helper_scene(helpers=False)
    target, collision, box = (mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in ("target", "collision", "box"))
    reference = MujocoRGBDCamera(clean_model, "front", width=96).render(clean_data)
    plain = MujocoRGBDCamera(model, "front", width=96).render(data)
    # without a filter the helpers are drawn solid: they occlude the box in depth and segmentation
    for body in (target, collision):
        shown = plain.segmentation == body
        in_front = (plain.depth[shown] < reference.depth[shown] - 0.01) | (reference.depth[shown] == 0)  # or sky
        assert shown.sum() > 50 and in_front.all()
    assert (plain.segmentation == box).sum() < 0.8 * (reference.segmentation == box).sum()
    # each filter takes out its own helper
    by_alpha = MujocoRGBDCamera(model, "front", width=96, hide_alpha_below=0.5).render(data)
    by_group = MujocoRGBDCamera(model, "front", width=96, geom_groups=(0, 1)).render(data)
    assert not (by_alpha.segmentation == target).any() and (by_alpha.segmentation == collision).sum() > 50
    assert not (by_group.segmentation == collision).any() and (by_group.segmentation == target).sum() > 50
    # together (and with the sites off) the render is that of the scene without any helper, in all three images
    camera = MujocoRGBDCamera(model, "front", width=96, **HELPER_FILTER)
    filtered = camera.render(data)
    np.testing.assert_array_equal(filtered.rgb, reference.rgb)
    np.testing.assert_array_equal(filtered.depth, reference.depth)
    np.testing.assert_array_equal(filtered.segmentation, reference.segmentation)
    # colours changed after construction count (the filter reads the scene on each render)
    model.geom_rgba[model.body_geomadr[collision], 3] = 0.2
    only_alpha = MujocoRGBDCamera(model, "front", width=96, hide_alpha_below=0.5).render(data)
    assert not np.isin(only_alpha.segmentation, (target, collision)).any()
    camera.close()


def test_flow_with_the_geom_filter_is_physically_consistent():
    model, data = helper_scene()
    camera = MujocoRGBDCamera(model, "front", width=96, **HELPER_FILTER)
    plain_camera = MujocoRGBDCamera(model, "front", width=96)
    box = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "box")
    frames, plain = [camera.render(data)], [plain_camera.render(data)]
    for _ in range(3):
        for _ in range(25):
            mujoco.mj_step(model, data)
        mujoco.mj_forward(model, data)
        frames.append(camera.render(data))
        plain.append(plain_camera.render(data))
    for a, b in zip(frames[:-1], frames[1:]):
        flow, valid = scene_flow(a, b)
        on_box = valid & (a.segmentation == box)
        assert on_box.sum() > 200 and np.linalg.norm(flow[on_box], axis=-1).min() > 0.02
        exact = depth_errors(a.depth, flow, on_box, b.depth, a.intrinsics, a.T_world_camera, b.T_world_camera)
        zero = depth_errors(a.depth, flow, on_box, b.depth, a.intrinsics, a.T_world_camera, b.T_world_camera, 0.0)
        assert np.median(exact) < 1e-3 and np.median(zero) > 5 * max(np.median(exact), 1e-3)
    # unfiltered, the static helpers hide part of the moving box: zero flow where the box moves
    flow, valid = scene_flow(plain[0], plain[1])
    hidden_box = (frames[0].segmentation == box) & (plain[0].segmentation != box)
    assert hidden_box.sum() > 50 and np.abs(flow[hidden_box]).max() < 1e-6
    camera.close()
    plain_camera.close()


def test_bad_geom_filters():
    model, _ = helper_scene()
    with pytest.raises(ValueError, match=r"geom_groups must hold group numbers in \[0, 6\), got \[0, 7\]"):
        MujocoRGBDCamera(model, "front", geom_groups=(0, 7))
    with pytest.raises(ValueError, match="geom_groups must name at least one group"):
        MujocoRGBDCamera(model, "front", geom_groups=())
    with pytest.raises(ValueError, match="site_groups must be a collection of group numbers"):
        MujocoRGBDCamera(model, "front", site_groups=3)
    with pytest.raises(ValueError, match=r"hide_alpha_below must lie in \(0, 1\]"):
        MujocoRGBDCamera(model, "front", hide_alpha_below=1.5)
    with pytest.raises(ValueError, match="hide_alpha_below must be finite"):
        MujocoRGBDCamera(model, "front", hide_alpha_below=float("nan"))


# ------------------------------------------------------------------- tasks
@pytest.mark.parametrize("task, options", [("push", {"num_blocks": 1}), ("drawer", {})])
def test_task_flow_is_physically_consistent(task, options):
    episode = collect_episode(task, seed=2, num_steps=16, image_size=96, policy="expert", **options)
    exact, zero = episode_errors(episode, 1.0), episode_errors(episode, 0.0)
    assert len(exact) > 50  # moving bodies are in view
    assert np.median(exact) < 1e-3
    assert np.median(zero) > 2e-3 and np.median(zero) > 5 * np.median(exact)


def test_episode_layout_and_determinism():
    a = collect_episode("push", seed=7, num_steps=4, image_size=32, num_blocks=3)
    b = collect_episode("push", seed=7, num_steps=4, image_size=32, num_blocks=3)
    c = collect_episode("push", seed=8, num_steps=4, image_size=32, num_blocks=3)
    fields = ["rgb", "depth", "segmentation", "flow", "flow_valid", "actions", "T_world_camera",
              "body_poses", "states"]
    for name in fields:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.metadata == b.metadata
    assert not np.array_equal(a.rgb, c.rgb) and not np.array_equal(a.actions, c.actions)
    assert a.num_steps == 4 and a.action_dim == 2 and a.rgb.shape == (5, 32, 32, 3)
    assert a.body_poses.shape[1] == len(a.metadata["body_names"])
    assert a.metadata["task"] == "push" and a.metadata["seed"] == 7 and a.metadata["config"]["num_blocks"] == 3
    assert np.abs(a.actions).max() <= a.metadata["config"]["max_delta"]
    json.dumps(a.metadata)
    assert a.flow_valid.any() and not a.flow[~a.flow_valid].any()


@pytest.mark.parametrize("task", sorted(t for t in TASKS if not t.startswith("robosuite-")))  # tests/sim/test_robosuite.py
def test_set_state_reproduces_the_next_step_exactly(task):
    env = make_env(task, seed=3, image_size=16)
    policy = make_policy("expert", seed=0)
    for _ in range(12):  # until the expert is pushing or pulling
        env.step(policy(env))
    state, action = env.get_state(), policy(env)
    env.step(action)
    after, frame = env.get_state(), env.render()
    # the rendered poses are those of the state after the step, not before it
    kinematics = mujoco.MjData(env.model)
    kinematics.qpos[:], kinematics.mocap_pos[:], kinematics.mocap_quat[:] = (
        env.data.qpos, env.data.mocap_pos, env.data.mocap_quat)
    mujoco.mj_kinematics(env.model, kinematics)
    np.testing.assert_allclose(frame.body_poses[:, :3, 3], kinematics.xpos, atol=1e-12)
    for _ in range(3):  # wander off, then come back
        env.step(policy(env))
    env.set_state(state)
    np.testing.assert_array_equal(env.get_state(), state)
    env.step(action)
    np.testing.assert_array_equal(env.get_state(), after)
    np.testing.assert_array_equal(env.render().body_poses, frame.body_poses)
    env.close()


@pytest.mark.parametrize("task, options", [("push", {"num_blocks": 2}), ("drawer", {})])
def test_goal_state_puts_the_objects_at_their_goals_and_leaves_the_state_alone(task, options):
    env = make_env(task, image_size=16, **options)
    policy = make_policy("expert", seed=0)
    pulls = set()
    for seed in range(4):  # drawer: seeds 0-3 hold goals both to open and to close
        env.reset(seed)
        for _ in range(5):  # moving: the goal state has its velocities zeroed
            env.step(policy(env))
        before, qpos, mocap = env.get_state(), env.data.qpos.copy(), env.data.mocap_pos.copy()
        opening = env.opening() if task == "drawer" else None
        goal = env.goal_state()
        np.testing.assert_array_equal(env.get_state(), before)
        np.testing.assert_array_equal(env.data.qpos, qpos)
        np.testing.assert_array_equal(env.data.mocap_pos, mocap)
        assert goal.shape == before.shape and not env.success()
        env.set_state(goal)
        assert env.success()
        np.testing.assert_allclose(env.goal_distance(), 0.0, atol=1e-9)
        assert not env.data.qvel.any()
        assert len(env.goal_body_names) == len(env.goal_distance())
        effector = env.effector_position()
        assert np.all(effector >= env.effector_low) and np.all(effector <= env.effector_high)
        if task == "push":  # behind the last block, on its push line, touching it
            offset = env.goal()[-1] - effector
            assert np.linalg.norm(offset) == pytest.approx(env.push_contact_distance)
            np.testing.assert_allclose(env.block_positions(), env.goal(), atol=1e-9)
        else:  # at the handle, at drawer height
            assert effector[0] == 0.0 and effector[2] == pytest.approx(0.09)
            pulls.add(bool(env.goal()[0] >= opening))
        env.set_state(before)
        np.testing.assert_array_equal(env.get_state(), before)
    assert task == "push" or pulls == {True, False}
    env.close()


def success_rate(task: str, policy: str, steps: int, seeds: range, **options) -> float:
    env = make_env(task, image_size=16, **options)
    successes = 0
    for seed in seeds:
        env.reset(seed)
        actor = make_policy(policy, seed)
        for _ in range(steps):
            env.step(actor(env))
            if env.success():
                successes += 1
                break
    env.close()
    return successes / len(seeds)


@pytest.mark.parametrize("task, steps, options", [
    ("push", 60, {"num_blocks": 1}), ("push", 150, {"num_blocks": 2}), ("drawer", 40, {})])
def test_expert_succeeds_and_random_rarely_does(task, steps, options):
    expert = success_rate(task, "expert", steps, range(10), **options)
    random = success_rate(task, "random", steps, range(10), **options)
    # measured: push-1 1.0, push-2 0.8, drawer 1.0 (expert); random 0.0-0.1
    assert expert >= (0.6 if options.get("num_blocks", 1) > 1 else 0.8)
    assert random <= 0.2


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="unknown task 'pull'.*drawer.*push"):
        make_env("pull")
    with pytest.raises(ValueError, match="unknown task"):
        collect_episode("pull", seed=0, num_steps=2)
    with pytest.raises(ValueError, match="unknown option.*num_cubes.*num_blocks"):
        make_env("push", num_cubes=2)
    with pytest.raises(ValueError, match="num_blocks"):
        make_env("push", num_blocks=5)
    with pytest.raises(ValueError, match="camera 'side' is not in the model"):
        make_env("push", camera="side")
    with pytest.raises(ValueError, match="unknown policy"):
        collect_episode("push", seed=0, num_steps=2, policy="greedy")
    with pytest.raises(ValueError, match="num_steps"):
        collect_episode("push", seed=0, num_steps=0)
    env = make_env("drawer", image_size=16)
    with pytest.raises(ValueError, match=r"action must have shape \(3,\)"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="state must have shape"):
        env.set_state(np.zeros(3))
    env.close()


def _mirrored_push_state(env, state: np.ndarray) -> np.ndarray:
    """``state`` reflected in ``x = 0``: positions and linear velocities negate x, each block's rotation
    ``R -> M R M`` (quaternion ``(w, x, y, z) -> (w, x, -y, -z)``), its angular velocity (a pseudo-vector)
    ``(wx, wy, wz) -> (wx, -wy, -wz)``."""
    state, where = state.copy(), env._state_slices()
    for field in ("qpos", "qvel", "qacc_warmstart"):
        block = state[where[field]].reshape(env.config.num_blocks, -1)  # one free joint per block
        block *= (np.array([-1, 1, 1, 1, 1, -1, -1]) if field == "qpos" else np.array([-1, 1, 1, 1, -1, -1]))
        state[where[field]] = block.ravel()
    mocap = state[where["mocap_pos"]].reshape(-1, 3)
    mocap[:, 0] *= -1
    state[where["mocap_pos"]] = mocap.ravel()
    return state


def test_push_is_symmetric_in_its_mirror_plane():
    """A push step from the reflected state with the reflected action is the reflected step, and the
    reflected state renders the flipped depth and segmentation: what ``PushConfig.mirror`` claims."""
    from pcflow.geometry.camera import world_reflection

    mirror = TASKS.config("push").mirror
    env = make_env("push", seed=5, image_size=32, num_blocks=2)
    policy = make_policy("expert", seed=0)
    blocks = [env.model.body(f"block{i}").id for i in range(2)]
    for _ in range(60):  # until the expert is pushing a block
        before = env.render().body_poses[blocks, :3, 3]
        env.step(policy(env))
        if np.linalg.norm(env.render().body_poses[blocks, :3, 3] - before, axis=1).max() > 0.005:
            break
    state, frame = env.get_state(), env.render()
    actions, forward = [], []
    for _ in range(3):
        actions.append(policy(env))
        env.step(actions[-1])
        forward.append(env.render().body_poses)
    moved = np.linalg.norm(forward[-1][blocks, :3, 3] - frame.body_poses[blocks, :3, 3], axis=1)
    assert moved.max() > 0.01 and np.abs(np.stack(actions)[:, 0]).max() > 0.005  # pushed, not along the plane
    env.set_state(_mirrored_push_state(env, state))
    mirrored = env.render()
    # the camera lies on the plane: the reflected scene is the flipped image, up to the lights' shading
    np.testing.assert_allclose(mirrored.T_world_camera, frame.T_world_camera, atol=1e-12)
    assert (np.abs(mirrored.depth - frame.depth[:, ::-1]) < 1e-4).mean() > 0.99
    assert (mirrored.segmentation == frame.segmentation[:, ::-1]).mean() > 0.99
    M = np.eye(4)
    M[:3, :3] = world_reflection(mirror.world_normal).numpy()
    # MuJoCo 4's contacts are symmetric to round-off (1e-16 here); 3.3's are not quite: a pushed block
    # lands up to a few mm and 0.07 (rotation entries) off its reflection after 3 steps. Leaving the
    # action unreflected puts it 0.045 m off.
    exact = int(mujoco.__version__.split(".")[0]) >= 4
    for action, poses in zip(actions, forward):
        env.step(np.asarray(mirror.action_signs) * action)
        reflected = M @ poses @ M  # a pose T -> M T M: position reflected, rotation M R M
        np.testing.assert_allclose(env.render().body_poses[:, :3, 3], reflected[:, :3, 3], atol=1e-6 if exact else 0.015)
        np.testing.assert_allclose(env.render().body_poses[:, :3, :3], reflected[:, :3, :3], atol=1e-6 if exact else 0.2)
    env.close()


def test_collection_records_the_tasks_mirror_symmetry():
    from pcflow.data.augment import Mirror

    push = collect_episode("push", seed=0, num_steps=1, image_size=16, policy="random", num_blocks=1)
    assert Mirror.from_metadata(json.loads(json.dumps(push.metadata))) == TASKS.config("push").mirror
    drawer = collect_episode("drawer", seed=0, num_steps=1, image_size=16, policy="random")
    assert drawer.metadata["mirror"] is None and Mirror.from_metadata(drawer.metadata) is None  # declares none
    assert Mirror.from_metadata({"task": "push"}) is None  # collected before the record existed
