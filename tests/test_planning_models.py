"""Planning through a tiny trained world model: both costs end to end, seeding, model errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import pcflow.sim  # noqa: F401  (before mujoco: it picks the headless GL backend)
from pcflow.data.batch import TransitionBatch
from pcflow.frames import RGBDFrame
from pcflow.planning import FlowAdvection, Observation, PlanConfig, load_planning_model, render_goal, run_planning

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
    with pytest.raises(ValueError, match="actions must have shape"):
        model.predict_batch(observation, actions[..., :1], goal.body_ids, frozenset({"bodies"}))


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
