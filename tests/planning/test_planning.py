"""Planning: MPPI / CEM on analytic costs, goals, costs, the simulator oracle on push, errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pcflow.planning import (
    CEM,
    COSTS,
    MPPI,
    PLANNERS,
    BodyCost,
    Imagination,
    PixelCost,
    PlanConfig,
    load_planning_model,
    render_goal,
    run_planning,
)

LOW, HIGH = np.array([-1.0, -1.0]), np.array([1.0, 1.0])


def quadratic(target: np.ndarray, seen: list | None = None):
    """``sum_h |a_h - target_h|^2``: minimised exactly at ``target`` (clipped into the bounds)."""

    def cost(actions: np.ndarray) -> np.ndarray:
        if seen is not None:
            seen.append(actions)
        return ((actions - target) ** 2).sum(axis=(1, 2))

    return cost


@pytest.mark.parametrize("name", ["mppi", "cem"])
def test_planners_find_the_minimiser_of_a_quadratic(name):
    # a different optimum per step, refined within one plan call (VP2 samples, more iterations)
    target = np.random.default_rng(1).uniform(-0.6, 0.6, (10, 2))
    planner = PLANNERS.config(name, "vp2", iterations=12).build(LOW, HIGH, seed=0)
    plan = planner.plan(quadratic(target))
    # the start (the box centre) is off by up to 0.6; MPPI's fixed std limits its precision, not CEM's
    error = np.abs(plan - target)
    assert error.max() < 0.15 and error.mean() < 0.06, error


@pytest.mark.parametrize("name", ["mppi", "cem"])
def test_planners_respect_bounds_and_clip_to_a_boundary_optimum(name):
    target = np.tile([2.0, -0.3], (5, 1))  # x lies outside the box: the optimum is x = 1
    seen: list[np.ndarray] = []
    planner = PLANNERS.config(name, "cpu").build(LOW, HIGH, seed=3)
    for _ in range(10):
        plan = planner.plan(quadratic(target, seen))
    samples = np.concatenate(seen)
    assert samples.min() >= -1.0 and samples.max() <= 1.0
    assert plan.min() >= -1.0 and plan.max() <= 1.0
    # the CPU preset's 32 samples: the bound is reached, the free axis found to within sampling noise
    assert np.abs(plan[:, 0] - 1.0).max() < 0.1 and np.abs(plan[:, 1] + 0.3).mean() < 0.1


@pytest.mark.parametrize("planner_class", [MPPI, CEM])
def test_same_seed_same_plan_other_seed_other_plan(planner_class):
    name = "mppi" if planner_class is MPPI else "cem"
    target = np.full((5, 2), 0.2)

    def run(seed):
        planner = PLANNERS.config(name, "cpu").build(LOW, HIGH, seed=seed)
        return np.stack([planner.plan(quadratic(target)) for _ in range(3)])

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))


def test_mppi_noise_is_correlated_in_time():
    planner = PLANNERS.config("mppi", "vp2", num_samples=4000).build(LOW, HIGH, seed=0)
    noise = planner._noise()
    lag1 = np.corrcoef(noise[:, 4, 0], noise[:, 5, 0])[0, 1]
    # u_h = beta n_h + (1 - beta) u_{h-1} with beta = 0.5: the lag-1 correlation tends to 1 - beta = 0.5
    assert 0.4 < lag1 < 0.6


def test_planner_config_errors():
    with pytest.raises(ValueError, match="horizon"):
        PLANNERS.config("mppi", "cpu", horizon=0)
    with pytest.raises(ValueError, match="unknown planner"):
        PLANNERS.config("ilqr")
    with pytest.raises(ValueError, match="no preset"):
        PLANNERS.config("cem", "gpu")
    with pytest.raises(ValueError, match="unknown option"):
        PLANNERS.config("mppi", "cpu", elites=3)
    with pytest.raises(ValueError, match="action_high must exceed"):
        PLANNERS.config("mppi").build(HIGH, LOW)
    planner = PLANNERS.config("mppi", "cpu").build(LOW, HIGH)
    with pytest.raises(ValueError, match="costs"):
        planner.plan(lambda a: np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        planner.plan(lambda a: np.full(len(a), np.nan))


@pytest.fixture(scope="module")
def push_env():
    from pcflow.sim import make_env

    env = make_env("push", seed=1000, image_size=32, num_blocks=1)
    yield env
    env.close()


def test_goal_render_puts_blocks_at_goals_and_restores_the_state(push_env):
    before = push_env.get_state()
    goal = render_goal(push_env)
    np.testing.assert_array_equal(push_env.get_state(), before)
    np.testing.assert_allclose(goal.body_positions[0, :2], push_env.goal()[0], atol=1e-9)
    # the visible-point centroid of the block sits near its centre (top and front faces seen)
    assert np.linalg.norm(goal.body_centroids[0, :2] - push_env.goal()[0]) < 0.03
    assert goal.rgb.shape == (3, 32, 32) and not torch.equal(goal.rgb, torch.from_numpy(push_env.render().rgb))


def test_goal_functions_read_the_task_and_name_a_task_without_goals(push_env):
    from pcflow.planning import goal_bodies, goal_state
    from pcflow.sim import MujocoTaskEnv

    np.testing.assert_array_equal(goal_state(push_env), push_env.goal_state())
    ids, weights = goal_bodies(push_env)
    assert [push_env.body_names[i] for i in ids] == ["block0", "effector"] and weights.tolist() == [1.0, 0.5]

    class NoGoal(MujocoTaskEnv):
        def __init__(self):  # no scene needed: the goal hooks are the base class's
            pass

    with pytest.raises(ValueError, match="no goal configuration known for NoGoal"):
        goal_state(NoGoal())
    with pytest.raises(ValueError, match="no goal bodies known for NoGoal"):
        goal_bodies(NoGoal())
    with pytest.raises(NotImplementedError, match="NoGoal defines no goal configuration"):
        NoGoal().goal_state()


def test_costs_are_zero_at_the_goal_and_rank_closer_futures_lower(push_env):
    goal = render_goal(push_env)
    far = torch.rand(1, 2, 3, 32, 32)
    rgb = torch.cat([goal.rgb.expand(1, 2, 3, 32, 32), far])
    assert PixelCost(goal)(Imagination(rgb=rgb)).tolist()[0] == 0.0
    assert PixelCost(goal)(Imagination(rgb=rgb))[1] > 0
    at_goal = torch.from_numpy(goal.body_positions).float()
    bodies = torch.stack([at_goal, at_goal + torch.tensor([0.1, 0.0, 0.0])])[:, None]  # (2, 1, K, 3)
    costs = BodyCost(goal)(Imagination(bodies=bodies, body_reference="pose"))
    assert costs[0] < costs[1]
    with pytest.raises(ValueError, match="body positions"):
        BodyCost(goal)(Imagination(bodies=bodies[:, :, :1]))


def test_simulator_oracle_pushes_the_block_to_its_goal(tmp_path):
    # Layouts 1000-1003 need the scripted expert 14, 26, 10 and 21 steps (docs/sim.md's expert);
    # with 30 steps the exact-physics planner has slack, so only sampling can fail it: demand 3 of 4.
    config = PlanConfig(model="simulator", task="push", cost="flow", episodes=4, seeds=(0,), steps=30,
                        image_size=32, samples=16, horizon=5, out=tmp_path, gif_episodes=1)
    report = run_planning(config)
    assert report["success_mean"] >= 0.75, report["episodes"]
    assert (tmp_path / "results.md").read_text().count("|") > 10
    assert (tmp_path / "gifs" / "seed0_episode0.gif").is_file()
    assert report["seconds_per_step"] > 0


def test_random_floor_and_seeding(tmp_path):
    config = PlanConfig(model="random", episodes=2, seeds=(0, 1), steps=3, image_size=32, out=tmp_path,
                        gif_episodes=0)
    first, second = run_planning(config), run_planning(config)
    assert [e["actions"] for e in first["episodes"]] == [e["actions"] for e in second["episodes"]]
    assert first["episodes"][0]["actions"] != first["episodes"][2]["actions"]  # seeds 0 and 1 differ
    assert all(abs(a) <= 0.03 for e in first["episodes"] for step in e["actions"] for a in step)


def test_bad_inputs_give_clear_errors(tmp_path, push_env):
    with pytest.raises(ValueError, match="unknown task"):
        PlanConfig(task="stack")
    with pytest.raises(ValueError, match="steps"):
        PlanConfig(steps=0)
    with pytest.raises(ValueError, match="horizon"):
        PlanConfig(horizon=0)
    with pytest.raises(ValueError, match="seeds"):
        PlanConfig(seeds=())
    with pytest.raises(ValueError, match="num_blocks is a push option"):
        PlanConfig(task="drawer", num_blocks=2)
    with pytest.raises(ValueError, match="a shipped model: no model folder at"):
        load_planning_model(str(tmp_path / "missing"), "pixel", push_env, PlanConfig())
    with pytest.raises(ValueError, match="unknown cost"):
        COSTS.build("lpips", render_goal(push_env))
    config = dataclasses.replace(PlanConfig(), samples=2)
    assert config.planner_options() == {"num_samples": 2}


# ------------------------------------------------------------------- drawer
@pytest.fixture(scope="module")
def drawer_env():
    from pcflow.sim import make_env

    env = make_env("drawer", seed=1000, image_size=32)
    yield env
    env.close()


def drawer_origin(env) -> np.ndarray:
    return env.data.xpos[env.body_names.index("drawer")].copy()


@pytest.mark.parametrize("layout", [1000, 1001])  # 1000 opens the drawer, 1001 closes it
def test_drawer_goal_puts_the_effector_in_the_handle_gap_either_way(drawer_env, layout):
    from pcflow.sim.drawer import DRAWER_HALF, HANDLE_OFFSET

    drawer_env.reset(layout)
    goal = render_goal(drawer_env)
    # from the gap the effector pulls the bar (open) and pushes the face (close), and can stop a coasting drawer
    np.testing.assert_allclose(goal.body_positions[1] - goal.body_positions[0],
                               [0.0, -DRAWER_HALF[1] - HANDLE_OFFSET / 2, 0.0], atol=1e-9)
    assert goal.push_offset is None


def test_drawer_cost_draws_the_effector_to_the_handle_gap_of_the_drawer_as_it_is(drawer_env):
    drawer_env.reset(1000)  # to be opened 5 cm
    goal = render_goal(drawer_env)
    cost = BodyCost(goal)
    drawer = torch.from_numpy(drawer_origin(drawer_env))
    gap = drawer + torch.from_numpy(goal.body_positions[1] - goal.body_positions[0])  # the gap centre, now
    goal_place = torch.from_numpy(goal.body_positions[1])  # the effector's place at the goal: in front of the handle now
    opening = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)  # the drawer opens toward -y
    to_go = float(np.linalg.norm(goal.body_positions[0] - drawer.numpy()))

    def costs(*futures):  # (drawer, effector) positions per step -> (N,) costs
        bodies = torch.stack([torch.stack([torch.stack(step) for step in future]) for future in futures])
        return cost(Imagination(bodies=bodies, body_reference="pose"))

    # hooked in the gap beats waiting on the wrong side of the handle, where the goal image shows the effector
    hooked, in_front = costs([(drawer, gap)], [(drawer, goal_place)])
    assert hooked < in_front
    assert hooked == pytest.approx(to_go)  # only the drawer term: the effector is where it engages the drawer
    # from the wrong side, the goal's place in front of the handle: a way over the bar into the gap beats staying
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    over_the_bar = gap + 0.0275 * opening + 0.03 * up  # above the bar's axis, clear of it
    via_gap, stay = costs([(drawer, over_the_bar), (drawer, gap + 0.01 * up), (drawer, gap)], [(drawer, goal_place)] * 3)
    assert via_gap < stay
    # pulling the drawer open from the gap: the effector term stays zero, the cost falls with the drawer
    pull = [[(drawer + d * opening, gap + d * opening)] for d in (0.0, 0.02, 0.04, to_go)]
    along = costs(*pull)
    assert (np.diff(along) < 0).all() and along[-1] == pytest.approx(0.0, abs=1e-12), along


def test_simulator_oracle_opens_and_closes_the_drawer(tmp_path):
    # layouts 1000, 1002, 1003 open the drawer by 5-7 cm, 1001 closes it; with the effector drawn to its
    # place at the goal (in front of the handle) the oracle failed every opening layout (and closed 1001)
    config = PlanConfig(model="simulator", task="drawer", cost="flow", episodes=4, seeds=(0,), steps=30,
                        image_size=32, samples=16, horizon=3, out=tmp_path, gif_episodes=0)
    episodes = run_planning(config)["episodes"]
    opening = [e["success"] for e in episodes if e["layout_seed"] != 1001]
    closing = [e["success"] for e in episodes if e["layout_seed"] == 1001]
    assert sum(opening) >= 2 and all(closing), episodes


def test_a_model_trained_on_other_episodes_is_refused_or_warned_about(push_env, tmp_path):
    """Another task is refused naming both; other task options (3 blocks for the 1-block task) and another image
    size are warned about, each with both values."""
    from backbones import make_backbone

    backbone = make_backbone("unet2d", preset="tiny", action_dim=push_env.action_dim)
    config = PlanConfig(image_size=32)
    backbone.save_pretrained(tmp_path / "drawer", trained_on={"task": "drawer", "config": {}, "image_size": [32, 32]})
    with pytest.raises(ValueError, match=r"trained on another task than --task push \(task: drawer \(trained\) vs "
                                         r"push \(here\)\)"):
        load_planning_model(str(tmp_path / "drawer"), "flow", push_env, config)
    backbone.save_pretrained(tmp_path / "three", trained_on={"task": "push", "config": {"num_blocks": 3},
                                                             "image_size": [64, 64]})
    with pytest.warns(UserWarning, match=r"num_blocks: 3 \(trained\) vs 1 \(here\); image size: 64x64 \(trained\) "
                                         r"vs 32x32 \(here\)"):
        load_planning_model(str(tmp_path / "three"), "flow", push_env, config)
    backbone.save_pretrained(tmp_path / "same", trained_on={"task": "push", "config": {"num_blocks": 1},
                                                            "image_size": [32, 32]})
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_planning_model(str(tmp_path / "same"), "flow", push_env, config)
