"""Planning through a tiny trained world model: both costs end to end, seeding, model errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import pcflow.sim  # noqa: F401  (before mujoco: it picks the headless GL backend)
from pcflow.data.batch import TransitionBatch
from pcflow.geometry.frames import RGBDFrame
from pcflow.planning import (
    COSTS,
    PLANNERS,
    FlowAdvection,
    Observation,
    PlanConfig,
    PlanningController,
    load_planning_model,
    render_goal,
    run_planning,
)
from pcflow.planning.runner import _run_episode
from pcflow.progress import progress_bar

pytest.importorskip("diffusers")
pytest.importorskip("mujoco")

SIZE = 32


def transitions(seed: int) -> TransitionBatch:
    """One push episode's transitions (1 block, 32x32) as a batch."""
    from pcflow.sim import collect_episode

    ep = collect_episode("push", seed=seed, num_steps=4, image_size=SIZE, policy="expert", num_blocks=1)

    def frames(s: slice) -> RGBDFrame:
        return RGBDFrame.from_numpy(ep.rgb[s], ep.depth[s], ep.intrinsics, ep.T_world_camera[s])

    return TransitionBatch(frames(slice(0, -1)), torch.from_numpy(ep.actions),
                           torch.from_numpy(ep.flow).permute(0, 3, 1, 2).contiguous(),
                           torch.from_numpy(ep.flow_valid)[:, None], frames(slice(1, None)))


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """A tiny FlowDreamer trained for a few steps, and an untrained tiny Vanilla, saved as checkpoints."""
    from pcflow.models import WorldModel, train_world_model, world_model_config

    root = tmp_path_factory.mktemp("planning_models")
    torch.manual_seed(0)
    flowdreamer = WorldModel(world_model_config("flowdreamer", size="tiny", action_dim=2))
    history = train_world_model(flowdreamer, [transitions(0)], steps=3, lr=1e-3)
    assert all(np.isfinite(h["loss"]) for h in history)
    vanilla = WorldModel(world_model_config("vanilla", size="tiny", action_dim=2))
    return {"flowdreamer": flowdreamer.save_pretrained(root / "flowdreamer"),
            "vanilla": vanilla.save_pretrained(root / "vanilla")}


def small(model, cost, out, **options) -> PlanConfig:
    return PlanConfig(model=str(model), cost=cost, episodes=1, seeds=(0,), steps=2, image_size=SIZE, samples=4,
                      horizon=2, num_inference_steps=1, out=out, **options)


def test_flow_cost_plans_end_to_end_and_is_seeded(checkpoints, tmp_path):
    first = run_planning(small(checkpoints["flowdreamer"], "flow", tmp_path / "a"))
    again = run_planning(small(checkpoints["flowdreamer"], "flow", tmp_path / "b"))
    assert first["episodes"][0]["actions"] == again["episodes"][0]["actions"]
    assert 0.0 <= first["success_mean"] <= 1.0 and first["seconds_per_step"] > 0
    assert (tmp_path / "a" / "gifs" / "seed0_episode0.gif").is_file()
    assert "flowdreamer (flow cost)" in (tmp_path / "a" / "results.md").read_text()
    # executed | imagined next frame | imagined end of the plan | goal, at 2x, over a caption strip
    import imageio.v3 as iio

    gif = iio.imread(tmp_path / "a" / "gifs" / "seed0_episode0.gif", index=None)
    assert gif.shape[:3] == (2, 2 * SIZE + 14, 4 * 2 * SIZE)
    # the executed episode, with its ground-truth flow, as a store `pcflow view` opens
    from pcflow.data.store import EpisodeStore
    from viz.app import browse_data

    store = EpisodeStore(first["episode_store"])
    episode = store.read_episode("test", "seed0_episode000")
    assert np.allclose(episode.actions, first["episodes"][0]["actions"], atol=1e-6)
    assert episode.metadata["success"] == first["episodes"][0]["success"] and episode.flow.shape[0] == 2
    assert np.abs(episode.flow[0][episode.segmentation[0] == episode.metadata["body_names"].index("effector")]).max() > 1e-3
    app = browse_data(first["episode_store"], port=18320, verbose=False)
    try:
        assert app.episode_dropdown.options == ("test/seed0_episode000",)
    finally:
        app.close()
    # a second run replaces its own store, and refuses to delete anything else there
    run_planning(small(checkpoints["flowdreamer"], "flow", tmp_path / "a"))
    from pcflow.errors import OutputFolderError
    from pcflow.jobs.collect import CollectConfig, collect

    collect(CollectConfig(out=tmp_path / "c" / "episodes", task="push", episodes=1, steps=1, image_size=SIZE,
                          progress=False))
    with pytest.raises(OutputFolderError, match="not a store of executed episodes written by pcflow plan"):
        run_planning(small(checkpoints["flowdreamer"], "flow", tmp_path / "c"))
    assert len(EpisodeStore(tmp_path / "c" / "episodes")) == 1


def test_a_saved_stage_1_plans_like_its_world_model(checkpoints, tmp_path):
    """`pcflow plan --model BACKBONE_FOLDER --cost flow` (stage 1 trained alone) plans as the world model's stage 1."""
    from pcflow.models import WorldModel
    from pcflow.sim import make_env

    folder = WorldModel.from_pretrained(checkpoints["flowdreamer"]).backbone.save_pretrained(tmp_path / "stage1")
    through_backbone = run_planning(small(folder, "flow", tmp_path / "b"))
    through_world_model = run_planning(small(checkpoints["flowdreamer"], "flow", tmp_path / "w"))
    assert through_backbone["episodes"][0]["actions"] == through_world_model["episodes"][0]["actions"]
    assert through_backbone["label"] == "stage1 (flow cost)"
    env = make_env("push", seed=0, image_size=SIZE)
    try:
        with pytest.raises(ValueError, match="plans with --cost flow only"):
            load_planning_model(str(folder), "pixel", env, PlanConfig())
        plain = load_planning_model(str(folder), "flow", env, PlanConfig(rigid_bodies=False, fill_uncovered=False))
        assert not plain.rigid_bodies and not plain.fill_uncovered
    finally:
        env.close()


def test_pixel_cost_plans_through_diffusion_rollouts(checkpoints, tmp_path):
    report = run_planning(small(checkpoints["vanilla"], "pixel", tmp_path, planner="cem"))
    assert report["num_inference_steps"] == 1
    assert len(report["episodes"][0]["actions"]) == 2
    assert all(abs(a) <= 0.03 for step in report["episodes"][0]["actions"] for a in step)


def test_flow_advection_moves_the_tracked_bodies(checkpoints):
    from pcflow.models import WorldModel
    from pcflow.sim import make_env

    env = make_env("push", seed=1000, image_size=SIZE, num_blocks=1)
    try:
        goal = render_goal(env)
        model = FlowAdvection(WorldModel.from_pretrained(checkpoints["flowdreamer"]).backbone)
        observation = Observation(env.render(), env.get_state())
        actions = np.random.default_rng(0).uniform(-0.03, 0.03, (3, 2, 2))
        out = model.predict_batch(observation, actions, goal.body_ids, frozenset({"rgb", "bodies"}))
    finally:
        env.close()
    assert out.rgb.shape == (3, 2, 3, SIZE, SIZE) and out.bodies.shape == (3, 2, len(goal.body_ids), 3)
    assert out.body_reference == "points" and out.body_visible.all()
    assert torch.isfinite(out.bodies).all()
    # every segmented body (the static scene too) moves rigidly: its points keep their distances
    tracks = model.predict_batch(observation, actions, goal.body_ids, frozenset({"points"}))
    start = to_world_points(observation)
    for label in tracks.point_labels.unique():
        member = tracks.point_labels == label
        before = torch.cdist(start[member], start[member], compute_mode="donot_use_mm_for_euclid_dist")
        after = torch.cdist(tracks.points[2, 1, member].double(), tracks.points[2, 1, member].double(),
                            compute_mode="donot_use_mm_for_euclid_dist")
        assert torch.allclose(before, after, atol=2e-5), int(label)
    loose = FlowAdvection(model.backbone, rigid_bodies=False).predict_batch(observation, actions, goal.body_ids,
                                                                           frozenset({"points"}))
    pusher = tracks.point_labels == int(goal.body_ids[-1])
    spread = torch.cdist(loose.points[2, 1, pusher].double(), loose.points[2, 1, pusher].double())
    assert not torch.allclose(spread, torch.cdist(start[pusher], start[pusher]), atol=2e-5)
    with pytest.raises(ValueError, match="actions must have shape"):
        model.predict_batch(observation, actions[..., :1], goal.body_ids, frozenset({"bodies"}))


def test_models_with_an_action_history_start_from_the_executed_actions_and_move_it_along():
    import dataclasses

    from backbones import make_backbone, train_backbone
    from pcflow.sim import make_env

    torch.manual_seed(0)
    backbone = make_backbone("unet2d", "tiny", action_dim=2, action_history=1)
    batch = transitions(0)
    past = torch.randn(batch.batch_size, 1, 2, generator=torch.Generator().manual_seed(0))
    train_backbone(backbone, [dataclasses.replace(batch, past_actions=past)], steps=3, lr=1e-3)
    seen = []
    backbone.register_forward_pre_hook(lambda _m, _args, kwargs: seen.append(kwargs["past_actions"].clone()),
                                       with_kwargs=True)
    env = make_env("push", seed=1000, image_size=SIZE, num_blocks=1)
    try:
        goal, frame, state = render_goal(env), env.render(), env.get_state()
        model = FlowAdvection(backbone)
        actions = np.random.default_rng(0).uniform(-0.03, 0.03, (3, 2, 2)).astype(np.float32)
        executed = np.array([[0.01, -0.02], [0.03, 0.02]])
        out = model.predict_batch(Observation(frame, state, executed), actions, goal.body_ids, frozenset({"bodies"}))
        # step 1 sees the last executed action, step 2 the sequence's own first action
        np.testing.assert_allclose(seen[0].numpy(), np.broadcast_to(executed[-1], (3, 1, 2)), rtol=1e-6)
        np.testing.assert_array_equal(seen[1].numpy(), actions[:, :1])
        seen.clear()
        at_start = model.predict_batch(Observation(frame, state), actions, goal.body_ids, frozenset({"bodies"}))
        assert torch.equal(seen[0], torch.zeros(3, 1, 2))  # nothing executed yet: at rest
        assert not torch.equal(out.bodies, at_start.bodies)
        # the runner hands every step's observation the actions executed before it
        seen.clear()
        config = PlanConfig(steps=2, image_size=SIZE)
        controller = PlanningController(model, COSTS.build("flow", goal),
                                        PLANNERS.config("mppi", "cpu", num_samples=4, horizon=2).build(
                                            env.action_low, env.action_high), goal.body_ids)
        controller.reset(0)
        entry, _ = _run_episode(env, controller, config, 0, 0, False, goal, progress_bar(total=2, disable=True))
    finally:
        env.close()
    first = torch.tensor(entry["actions"][0], dtype=torch.float32)
    assert torch.equal(seen[0], torch.zeros_like(seen[0]))  # the first plan starts at rest
    assert any(torch.allclose(p, first.expand_as(p)) for p in seen)  # later plans start after the executed action


def test_a_stage1_reading_the_previous_flow_starts_from_the_observed_motion_and_carries_its_own():
    import dataclasses

    from backbones import make_backbone, train_backbone
    from pcflow.planning.goals import observed_previous_flow
    from pcflow.sim import make_env

    torch.manual_seed(0)
    backbone = make_backbone("unet2d", "tiny", action_dim=2, use_previous_flow=True)
    batch = transitions(0)
    noise = 0.02 * torch.randn(batch.flow.shape, generator=torch.Generator().manual_seed(0))
    train_backbone(backbone, [dataclasses.replace(batch, previous_flow=noise)], steps=3, lr=1e-3)
    seen = []
    backbone.register_forward_pre_hook(lambda _m, _args, kwargs: seen.append(kwargs["previous_flow"].clone()),
                                       with_kwargs=True)
    for size in (64, SIZE):  # the effector covers a few pixels at 64 x 64; the backbone was trained at 32
        env = make_env("push", seed=1000, image_size=size, num_blocks=1)
        goal, before = render_goal(env), env.render()
        env.step(np.array([0.03, 0.0]))
        frame, state = env.render(), env.get_state()
        observed = observed_previous_flow(before, frame)
        if size == SIZE:
            break
        env.close()
        # on the effector's pixels: its own step (a mocap body moves by the action), in the camera frame
        effector = int(goal.body_ids[-1])
        step_world = frame.body_poses[effector, :3, 3] - before.body_poses[effector, :3, 3]
        pixels = (frame.segmentation == effector) & (np.linalg.norm(observed, axis=-1) > 0)
        error = np.linalg.norm(observed[pixels] - step_world @ frame.T_world_camera[:3, :3], axis=-1)
        assert pixels.sum() > 10 and np.linalg.norm(step_world) > 0.02 and np.median(error) < 1e-3
    try:
        model = FlowAdvection(backbone, rigid_bodies=False)
        actions = np.random.default_rng(0).uniform(-0.03, 0.03, (3, 2, 2)).astype(np.float32)
        out = model.predict_batch(Observation(frame, state, previous_flow=observed), actions, goal.body_ids,
                                  frozenset({"bodies"}))
        expected = torch.from_numpy(observed).permute(2, 0, 1).expand(3, -1, -1, -1)
        assert torch.equal(seen[0], expected)  # the first imagined step starts from the observed motion
        assert seen[1].abs().max() > 0 and not torch.equal(seen[1], seen[0])  # then its own, carried
        seen.clear()
        still = model.predict_batch(Observation(frame, state), actions, goal.body_ids, frozenset({"bodies"}))
        assert not seen[0].any() and not torch.equal(out.bodies, still.bodies)  # None: nothing moved
        with pytest.raises(ValueError, match="previous_flow must have shape"):  # e.g. (3, H, W) by mistake
            model.predict_batch(Observation(frame, state, previous_flow=observed.transpose(2, 0, 1)), actions,
                                goal.body_ids, frozenset({"bodies"}))
        with pytest.raises(ValueError, match="non-finite"):
            model.predict_batch(Observation(frame, state, previous_flow=np.full_like(observed, np.nan)), actions,
                                goal.body_ids, frozenset({"bodies"}))
        # the runner hands every observation after the first the motion of the step before it
        seen.clear()
        controller = PlanningController(model, COSTS.build("flow", goal),
                                        PLANNERS.config("mppi", "cpu", num_samples=4, horizon=2).build(
                                            env.action_low, env.action_high), goal.body_ids)
        controller.reset(0)
        observations, act = [], controller.act
        controller.act = lambda observation, **kwargs: act(observations.append(observation) or observation, **kwargs)
        _run_episode(env, controller, PlanConfig(steps=2, image_size=SIZE), 0, 0, False, goal,
                     progress_bar(total=2, disable=True))
    finally:
        env.close()
    assert observations[0].previous_flow is None  # the first plan: nothing has moved yet
    assert np.abs(observations[1].previous_flow).max() > 0  # the second: the executed step's motion


def to_world_points(observation) -> torch.Tensor:
    """``(P, 3)`` float64 world points of an observation's valid pixels, in FlowAdvection's order."""
    from pcflow.planning.goals import to_rgbd

    return to_rgbd(observation.frame).to_points(with_colors=False).to_world().positions.double()


def test_model_errors(checkpoints, tmp_path):
    from pcflow.sim import make_env

    push, drawer = make_env("push", seed=0, image_size=SIZE), make_env("drawer", seed=0, image_size=SIZE)
    try:
        with pytest.raises(ValueError, match="no stage 1"):
            load_planning_model(str(checkpoints["vanilla"]), "flow", push, PlanConfig())
        with pytest.raises(ValueError, match="2-D actions"):
            load_planning_model(str(checkpoints["flowdreamer"]), "pixel", drawer, PlanConfig(task="drawer"))
    finally:
        push.close()
        drawer.close()
