"""The training recipes and stage 1 trained alone: ``pcflow train --recipe``, ``--stage1-only``, their
run folders read by ``pcflow eval`` and ``pcflow plan``."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from conftest import raycast_store
from safetensors.torch import load_file

from backbones import FlowBackbone
from pcflow.data.bodies import EFFECTOR, OBJECT, body_groups, effector_body_names
from pcflow.data.datasets import open_source
from pcflow.data.raycast import raycast_episode
from pcflow.data.store import EpisodeStore
from pcflow.training.checkpoints import load_model
from pcflow.training.recipe import RECIPES
from pcflow.training.trainer import StepBatchSampler, TrainConfig, _build_model, train


@pytest.fixture(scope="module")
def push(tmp_path_factory):
    """A tiny MuJoCo push store: 4 episodes of 6 steps at 32x32, half of them for the test split."""
    from pcflow.jobs.collect import CollectConfig, collect

    root = tmp_path_factory.mktemp("recipe") / "push"
    collect(CollectConfig(out=root, task="push", episodes=4, steps=6, seed=0, workers=1, image_size=32,
                          split_fractions=(0.5, 0.0, 0.5), progress=False))
    return root


def test_the_paper_recipe_is_the_papers_set_up(tmp_path):
    data = raycast_store(tmp_path / "data", episodes=4, steps=3)
    for stage1_only in (False, True):
        config = TrainConfig(data=data, out=tmp_path / "run", recipe="paper", stage1_only=stage1_only)
        assert (config.lr, config.warmup_steps, config.lr_decay) == (1e-4, 0, "constant")
        assert (config.flow_loss, config.action_normalization) == ("mse", "none")
        assert not (config.stage1_xyz or config.stage1_previous_flow or config.mirror or config.mirror_average)
        assert (config.object_oversample, config.crop_size) == (1.0, 0)
        filled = config.for_data(open_source(data))
        assert (filled.mirror, filled.mirror_average, filled.stage1_unroll, filled.action_history) == (False, False, 1, 0)
    model = _build_model(TrainConfig(data=data, out=tmp_path / "run", recipe="paper", size="tiny"), open_source(data), 3)
    backbone = model.backbone.config
    assert backbone.loss == "mse" and backbone.action_low is None and not backbone.use_xyz
    assert backbone.mirror is None and not model.config.carry_stage1_colors


def test_the_pcflow_recipe_fills_what_is_unset_and_keeps_what_is_given(tmp_path):
    stage1 = TrainConfig(stage1_only=True)
    assert dataclasses.asdict(RECIPES["pcflow", True]) == {
        **{name: getattr(stage1, name) for name in dataclasses.asdict(RECIPES["pcflow", True])},
        "mirror": True, "mirror_average": True, "stage1_unroll": 1, "action_history": 0}
    # left to the data: the mirror where it records a symmetry, the task's changes, the episodes' length
    assert stage1.mirror is None and stage1.mirror_average is None and stage1.action_history is None
    given = TrainConfig(stage1_only=True, lr=5e-4, crop_size=0, mirror=False)
    assert (given.lr, given.crop_size, given.mirror, given.steps) == (5e-4, 0, False, 4500)
    short = TrainConfig(stage1_only=True, steps=40)  # too short for the recipe's warm-up and whole-frame steps
    assert (short.warmup_steps, short.whole_frame_steps) == (8, 10)
    world = TrainConfig(data=tmp_path / "data", out=tmp_path / "run")
    assert (world.stage1_unroll, world.lr, world.crop_size) == (None, 1e-3, 0)  # the unroll depends on the data
    long, short = (raycast_store(tmp_path / name, episodes=2, steps=steps, split_fractions=(1.0, 0.0, 0.0))
                   for name, steps in (("long", 6), ("short", 3)))
    for data, unroll in ((long, 4), (short, 3)):  # the recipe's 4 steps, or as many as the episodes have
        filled = world.for_data(open_source(data))
        assert (filled.stage1_unroll, filled.mirror, filled.mirror_average) == (unroll, False, False)
    assert TrainConfig(stage1_unroll=2).for_data(open_source(short)).stage1_unroll == 2  # a given value stays
    assert TrainConfig(preset="vanilla").stage1_unroll == 1  # no stage 1 to unroll: the recipe leaves it off
    with pytest.raises(ValueError, match="stage 1 alone on crops"):
        TrainConfig(crop_size=16)
    with pytest.raises(ValueError, match="has none"):
        TrainConfig(preset="vanilla", stage1_only=True)


def test_a_task_changes_the_pcflow_recipe_by_what_its_episodes_record(tmp_path):
    store = EpisodeStore(tmp_path / "store", mode="a")
    for i, task in enumerate(("robosuite-push", "robosuite-push")):
        episode = raycast_episode(seed=i, num_steps=3, image_size=16)
        store.write_episode("train", f"{i:06d}", dataclasses.replace(episode, metadata={**episode.metadata,
                                                                                          "task": task}))
    source = open_source(tmp_path / "store")
    for stage1_only in (False, True):
        assert TrainConfig(stage1_only=stage1_only).for_data(source).action_history == 1  # the arm's velocity
        assert TrainConfig(stage1_only=stage1_only, recipe="paper").for_data(source).action_history == 0
        assert TrainConfig(stage1_only=stage1_only, action_history=2).for_data(source).action_history == 2
    assert TrainConfig().for_data(open_source(raycast_store(tmp_path / "raycast", episodes=2, steps=3))).action_history == 0


def test_weighted_sampler_draws_in_proportion_and_resumes_where_it_was():
    weights = torch.ones(40)
    weights[:4] = 9.0  # 4 heavy items: half of the draws
    full = list(StepBatchSampler(40, 8, seed=2, start_step=0, end_step=200, weights=weights))
    assert list(StepBatchSampler(40, 8, seed=2, start_step=120, end_step=200, weights=weights)) == full[120:]
    drawn = np.bincount(np.concatenate(full), minlength=40)
    assert 0.45 < drawn[:4].sum() / drawn.sum() < 0.55
    with pytest.raises(ValueError, match="weights"):
        StepBatchSampler(40, 8, seed=2, start_step=0, end_step=1, weights=torch.zeros(40))


def test_body_groups_tell_the_effector_from_the_objects():
    metadata = {"body_names": ["world", "table", "effector", "block0"], "effector_bodies": ["effector"]}
    assert body_groups(metadata).tolist() == [OBJECT, OBJECT, EFFECTOR, OBJECT, 0]
    older = {"body_names": ["world", "robot0_link1", "gripper0_finger", "cube"]}  # no record: the known names
    assert effector_body_names(older) == ["robot0_link1", "gripper0_finger"]
    with pytest.raises(ValueError, match="not among"):
        body_groups({**metadata, "effector_bodies": ["arm"]})


def test_a_stage1_run_trains_with_the_recipe_resumes_exactly_and_is_read_by_eval_and_plan(push, tmp_path):
    from pcflow.jobs.evaluate import EvalConfig, evaluate
    from pcflow.planning.models import FlowAdvection
    from pcflow.planning.runner import PlanConfig, load_planning_model
    from pcflow.sim import make_env

    options = dict(data=push, stage1_only=True, size="tiny", steps=6, batch_size=4, crop_size=16, whole_frame_steps=2,
                   checkpoint_every=1, progress=False, tensorboard=False, threads=1, seed=1)
    reference = train(TrainConfig(out=tmp_path / "reference", **options))
    assert reference.finished and all(np.isfinite(h["flow"]) for h in reference.history)
    resumed = TrainConfig(out=tmp_path / "resumed", **options)
    train(dataclasses.replace(resumed, max_steps_this_run=3))  # crops, mirrors and draws of steps 4-6 as before
    train(resumed)
    expected, got = (load_file(str(run / "model" / "model.safetensors")) for run in (reference.out, resumed.out))
    for key in expected:
        torch.testing.assert_close(got[key], expected[key], rtol=0, atol=1e-6, msg=key)
    with pytest.raises(ValueError, match="exceeds the 32x32 frames"):
        train(TrainConfig(out=tmp_path / "big_crops", **{**options, "crop_size": 48}))
    assert not (tmp_path / "big_crops").exists()  # refused before anything was written
    plain = train(TrainConfig(out=tmp_path / "plain", **{**options, "crop_size": 0, "mirror": False}))
    assert [h["flow"] for h in plain.history] != [h["flow"] for h in reference.history]

    backbone = load_model(reference.out)
    assert isinstance(backbone, FlowBackbone) and backbone.config.mirror is not None  # push's symmetry, averaged
    assert backbone.config.use_xyz and not backbone.config.use_previous_flow and backbone.config.loss == "balanced"
    recorded = json.loads((reference.out / "config.json").read_text())  # what the data decided, recorded
    assert recorded["stage1_only"] and recorded["object_oversample"] == 4.0
    assert recorded["mirror"] is True and recorded["mirror_average"] is True and recorded["stage1_unroll"] == 1

    metrics = evaluate(EvalConfig(ckpt=reference.out, data=push, out=tmp_path / "eval", window=3))
    assert metrics["variant"] == "stage1" and len(metrics["flow_moving_ratio_per_step"]) == 3
    for key in ("flow_moving_ratio", "flow_moving_ratio_true_frames", "flow_moving_ratio_true_frames_effector",
                "flow_moving_ratio_effector", "flow_moving_ratio_first_step_effector"):
        assert metrics[key] is not None and metrics[key] > 0, key
    assert "flow_moving_ratio_true_frames_objects" in metrics
    with pytest.raises(ValueError, match="has no val episodes"):  # the store's val split is empty
        evaluate(EvalConfig(ckpt=reference.out, data=push, out=tmp_path / "eval_val", split="val", window=3))
    assert "effector" in (tmp_path / "eval" / "metrics.md").read_text()

    env = make_env("push", seed=0, image_size=32)
    model = load_planning_model(str(reference.out), "flow", env, PlanConfig())
    assert isinstance(model, FlowAdvection)
    with pytest.raises(ValueError, match="--cost flow only"):
        load_planning_model(str(reference.out), "pixel", env, PlanConfig())
