"""pcflow.training.trainer: exact resume after a kill, DDP (2 gloo processes) == one process with the combined batch."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import raycast_store
from safetensors.torch import load_file, save_file

from pcflow.data.datasets import TransitionDataset, open_source
from pcflow.errors import CheckpointError, PcflowError
from pcflow.training.checkpoints import latest_checkpoint
from pcflow.training.trainer import StepBatchSampler, TrainConfig, _build_model, config_changes, train

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A tiny ray-cast store: 3 train episodes of 6 transitions at 32x32 (no MuJoCo needed)."""
    root = tmp_path_factory.mktemp("train_data") / "store"
    return raycast_store(root, episodes=6, steps=6)


def tiny(data, out, **overrides) -> TrainConfig:
    options = dict(data=data, out=out, preset="flowdreamer", size="tiny", steps=4, batch_size=2, log_every=1,
                   checkpoint_every=1, progress=False, tensorboard=False, seed=3, threads=1, warmup_steps=0)
    options.update(overrides)
    return TrainConfig(**options)


def weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(str(run / "model" / "model.safetensors"))


#: options left to the recipe when unset: ``--mirror True`` on the command line, not a flag
TRI_STATE = {f.name for f in dataclasses.fields(TrainConfig) if f.type == "bool | None"}


def cli_args(config: TrainConfig) -> list[str]:
    args = []
    for key, value in config.to_dict().items():
        flag = "--" + key.replace("_", "-")
        if isinstance(value, bool) and key not in TRI_STATE:
            args.append(flag if value else "--no-" + key.replace("_", "-"))
        elif value is not None:
            args += [flag, str(value)]
    return args


def test_sampler_order_is_a_function_of_the_step():
    full = list(StepBatchSampler(10, 3, seed=1, start_step=0, end_step=7))
    resumed = list(StepBatchSampler(10, 3, seed=1, start_step=4, end_step=7))
    assert resumed == full[4:]
    assert sorted(sum(full[:3], [])) == sorted(set(sum(full[:3], [])))  # one epoch draws no sample twice
    ranks = [list(StepBatchSampler(10, 2, seed=1, start_step=0, end_step=3, rank=r, world_size=2)) for r in (0, 1)]
    combined = list(StepBatchSampler(10, 4, seed=1, start_step=0, end_step=3))
    assert [a + b for a, b in zip(*ranks)] == combined


def test_resume_after_kill_equals_uninterrupted_run(data, tmp_path):
    reference = train(tiny(data, tmp_path / "reference"))
    assert reference.finished and len(reference.history) == 4
    from pcflow.io import trained_on

    record = trained_on(reference.model_dir)  # what planning and eval compare their task and data with
    assert record["task"] == "raycast-tabletop" and record["image_size"] == [32, 32]

    killed = tiny(data, tmp_path / "killed")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    process = subprocess.Popen([sys.executable, "-m", "pcflow", "train", *cli_args(killed)], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 150
    try:
        while time.time() < deadline and process.poll() is None:
            latest = latest_checkpoint(killed.out)
            if latest is not None and latest.name >= "step_00000002":
                break
            time.sleep(0.05)
        assert process.poll() is None, "the run ended before it could be killed: " + process.stderr.read().decode()
        process.send_signal(signal.SIGKILL)
    finally:
        process.wait()
    interrupted_at = latest_checkpoint(killed.out)
    assert interrupted_at is not None and not (killed.out / "model").exists()

    resumed = train(killed)
    assert resumed.finished and len(resumed.history) == 4 - int(interrupted_at.name.split("_")[1])
    # the resumed steps see the same losses and end with the same weights as the uninterrupted run
    for a, b in zip(resumed.history, reference.history[-len(resumed.history):]):
        assert a == pytest.approx(b, rel=1e-5, abs=1e-7)
    expected, got = weights(reference.out), weights(killed.out)
    assert expected.keys() == got.keys()
    for key in expected:
        torch.testing.assert_close(got[key], expected[key], rtol=0, atol=1e-6, msg=key)
    rows = (killed.out / "log.csv").read_text().strip().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == [1, 2, 3, 4]


def test_stage1_unroll_trains_on_windows_in_micro_batches_and_resumes_exactly(data, tmp_path):
    reference = train(tiny(data, tmp_path / "reference", batch_size=4, grad_accum=2, stage1_unroll=3))
    assert reference.finished and all(torch.isfinite(torch.tensor(list(h.values()))).all() for h in reference.history)
    from pcflow.models import WorldModel

    assert WorldModel.from_pretrained(reference.model_dir).config.carry_stage1_colors  # the rollout it trained for
    teacher_forced = train(tiny(data, tmp_path / "teacher_forced", batch_size=4, grad_accum=2))
    assert [h["flow"] for h in reference.history] != [h["flow"] for h in teacher_forced.history]
    resumed = tiny(data, tmp_path / "resumed", batch_size=4, grad_accum=2, stage1_unroll=3)
    train(dataclasses.replace(resumed, max_steps_this_run=2))
    train(resumed)
    expected, got = weights(reference.out), weights(resumed.out)
    for key in expected:
        torch.testing.assert_close(got[key], expected[key], rtol=0, atol=1e-6, msg=key)
    with pytest.raises(ValueError, match="jointly trained stage 1"):
        tiny(data, tmp_path / "vanilla", preset="vanilla", stage1_unroll=2)
    with pytest.raises(PcflowError, match="no train episode of 7 steps for --stage1-unroll"):
        train(tiny(data, tmp_path / "too_long", stage1_unroll=7))  # the episodes have 6
    assert not (tmp_path / "too_long").exists()


def test_warped_context_reaches_the_saved_model_and_needs_flow(data, tmp_path):
    from pcflow.models import WorldModel

    result = train(tiny(data, tmp_path / "warped", preset="gtflow", warped_context=True, steps=2))
    generator = WorldModel.from_pretrained(result.model_dir).generator
    assert generator.config.warped_context
    assert generator.unet.config.in_channels == 3 * generator.latent.channels + generator.config.condition_out_channels
    with pytest.raises(ValueError, match="has no flow"):
        tiny(data, tmp_path / "vanilla", preset="vanilla", warped_context=True)


def test_resume_restores_the_optimiser(data, tmp_path):
    """Dropping the optimiser state on resume (a fresh AdamW) must change the result: the test above can fail."""
    reference = train(tiny(data, tmp_path / "reference", steps=2))
    first = train(tiny(data, tmp_path / "restart", steps=2, max_steps_this_run=1))
    assert not first.finished and first.step == 1
    checkpoint = latest_checkpoint(tmp_path / "restart")
    state = checkpoint / "trainer_state.safetensors"
    tensors = {k: v for k, v in load_file(str(state)).items() if not k.startswith("optimizer.")}
    # forge a checkpoint whose optimiser lost its moments
    document = json.loads((checkpoint / "trainer_state.json").read_text())
    document["optimizer"]["state"] = {}
    del document["tensors_sha256"]  # a forger would drop the record of the tensors it replaces
    (checkpoint / "trainer_state.json").write_text(json.dumps(document))
    save_file(tensors, str(state))
    train(tiny(data, tmp_path / "restart", steps=2))
    differs = any(not torch.allclose(a, b, atol=1e-6) for a, b in
                  zip(weights(reference.out).values(), weights(tmp_path / "restart").values()))
    assert differs


def test_two_process_ddp_step_equals_one_process_with_the_combined_batch(data, tmp_path):
    single = train(tiny(data, tmp_path / "single", steps=2, batch_size=4, grad_accum=2))
    ddp = tiny(data, tmp_path / "ddp", steps=2, batch_size=2)
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    torchrun = Path(sys.executable).with_name("torchrun")
    result = subprocess.run([str(torchrun), "--nproc-per-node", "2", "--master-port", "29517", "-m", "pcflow",
                             "train", *cli_args(ddp)], env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    source = open_source(data)
    action_dim = int(TransitionDataset(source, "train")[0].actions.shape[-1])
    start = {k: v.detach() for k, v in _build_model(ddp, source, action_dim).state_dict().items()}
    expected, got = weights(single.out), weights(ddp.out)
    # Adam divides by sqrt(v): a gradient within round-off of 0 (the two runs sum in different orders) can
    # flip an element's update, at most lr per step; a different batch or noise moves nearly every element
    atol = 0.05 * ddp.lr * ddp.steps
    moved = 0
    for key in expected:
        torch.testing.assert_close(got[key], expected[key], rtol=0, atol=atol, msg=key)
        moved += int(((expected[key] - start[key]).abs() > atol).sum())
    assert moved > 0.5 * sum(v.numel() for v in expected.values()), moved
    rows = (ddp.out / "log.csv").read_text().strip().splitlines()[1:]
    assert float(rows[-1].split(",")[1]) == pytest.approx(single.history[-1]["loss"], rel=1e-5)


def test_resume_refuses_changed_options_and_fresh_runs_refuse_an_old_folder(data, tmp_path):
    out = tmp_path / "run"
    train(tiny(data, out, steps=2))
    with pytest.raises(ValueError, match=r"cannot resume .* \(lr: "):
        train(tiny(data, out, steps=3, lr=5e-4))
    with pytest.raises(ValueError, match="already holds a run"):
        train(tiny(data, out, steps=2, resume=False))
    train(tiny(data, out, steps=3))  # the same options resume fine
    assert json.loads((latest_checkpoint(out) / "trainer_state.json").read_text())["step"] == 3


def test_resume_refuses_a_checkpoint_of_a_model_this_version_builds_otherwise(data, tmp_path, monkeypatch):
    """A changed default (here the tiny denoiser's attention heads, which leave every weight's shape as it
    is) would otherwise load the old weights into another function without a word."""
    from pcflow.models.generator import GeneratorConfig

    out = tmp_path / "run"
    train(tiny(data, out, steps=3, max_steps_this_run=1))
    unet = GeneratorConfig.PRESETS["tiny"]["unet"]
    monkeypatch.setitem(GeneratorConfig.PRESETS["tiny"], "unet", {**unet, "attention_head_dim": [2, 4]})
    with pytest.raises(CheckpointError, match=r"another model .*generator\.unet\.attention_head_dim: "
                                              r"\[1, 2\] -> \[2, 4\]"):
        train(tiny(data, out, steps=3))
    monkeypatch.undo()
    assert train(tiny(data, out, steps=3)).step == 3  # the version that started it finishes it


def test_config_changes_flattens_nested_entries_and_compares_as_json():
    recorded = {"lr": 1e-3, "generator": {"unet": {"heads": 32, "widths": [32, 64]}, "flow_scale": 100.0}, "seed": 0}
    current = {"lr": 2e-3, "generator": {"unet": {"heads": [1, 2], "widths": (32, 64)}, "flow_scale": 100.0},
               "seed": 1, "new": True}
    assert config_changes(recorded, current, ignore={"seed"}) == \
        "generator.unet.heads: 32 -> [1, 2], lr: 0.001 -> 0.002, new: None -> True"
    assert config_changes(recorded, recorded) == ""


def test_resume_accepts_another_spelling_of_the_data_path(data, tmp_path, monkeypatch):
    """Started with a relative data path, resumed from elsewhere with the absolute one: the same run."""
    monkeypatch.chdir(data.parent)
    out = tmp_path / "run"
    train(tiny(Path(data.name), out, steps=2))
    assert json.loads((out / "config.json").read_text())["data"] == str(data.resolve())
    monkeypatch.chdir(tmp_path)
    train(tiny(data.resolve(), out, steps=3))
    assert json.loads((latest_checkpoint(out) / "trainer_state.json").read_text())["step"] == 3


def test_live_training_view_shows_the_model_and_leaves_training_unchanged(data, tmp_path):
    """`pcflow train --view`: the viewer shows the trained model's flow; the run's weights are the same without it."""
    import numpy as np

    from pcflow.models.world_model import WorldModel
    from viz.app import TrainingView

    train(tiny(data, tmp_path / "plain"))
    view = TrainingView(every=2, num_inference_steps=2, port=18720, verbose=False)
    batches = []

    def watch(step, model, batch, losses):
        batches.append(batch)
        view(step, model, batch, losses)

    try:
        train(tiny(data, tmp_path / "watched"), step_callback=watch)
        assert view.updates == 2 and "step 4" in view.status.content
        for name, tensor in weights(tmp_path / "plain").items():
            assert torch.equal(tensor, weights(tmp_path / "watched")[name]), name
        model = WorldModel.from_pretrained(tmp_path / "watched" / "model")
        batch = batches[-1]
        next_rgb, flow, _ = model.predict(batch.frame[0], batch.actions[:1], seed=0, num_inference_steps=2)
        frame = batch.frame[0]
        valid = (batch.flow_valid[0, 0] & (frame.depth[0, 0] > 0)).numpy()
        expected = flow[0].permute(1, 2, 0).numpy()[valid] @ frame.T_world_camera[0, :3, :3].numpy().T
        assert np.allclose(view.scene.flows()["pred"], expected, atol=1e-5)
        gt = batch.flow[0].permute(1, 2, 0).numpy()[valid] @ frame.T_world_camera[0, :3, :3].numpy().T
        assert np.allclose(view.scene.flows()["gt"], gt, atol=1e-5)
        assert np.array_equal(view.images.predicted_next.image,
                              (next_rgb[0].permute(1, 2, 0) * 255).round().byte().numpy())
    finally:
        view.close()


def test_the_model_keeps_the_data_action_bounds_and_logs_moving_point_errors(data, tmp_path):
    from pcflow.data.raycast import ACTION_HIGH, ACTION_LOW
    from pcflow.models import WorldModel

    result = train(tiny(data, tmp_path / "run", steps=2))
    model = WorldModel.from_pretrained(result.model_dir)
    assert (model.config.action_low, model.config.action_high) == (ACTION_LOW, ACTION_HIGH)
    assert model.backbone.config.loss == "balanced"
    header = (tmp_path / "run" / "log.csv").read_text().splitlines()[0].split(",")
    assert "flow_epe_moving_mm" in header and "zero_flow_epe_moving_mm" in header
    raw = train(tiny(data, tmp_path / "raw", steps=1, action_normalization="none", flow_loss="mse"))
    model = WorldModel.from_pretrained(raw.model_dir)
    assert model.config.action_low is None and model.backbone.config.loss == "mse"
    assert model.backbone.config.use_rgb and not model.backbone.config.use_xyz
    epe = train(tiny(data, tmp_path / "epe", steps=1, flow_loss="balanced_epe"))
    assert WorldModel.from_pretrained(epe.model_dir).backbone.config.loss == "balanced_epe"
    geometry = train(tiny(data, tmp_path / "geometry", steps=1, stage1_rgb=False, stage1_xyz=True))
    model = WorldModel.from_pretrained(geometry.model_dir)
    assert not model.backbone.config.use_rgb and model.backbone.config.use_xyz
    noised = train(tiny(data, tmp_path / "noised", steps=1, stage1_rgb_noise=0.1))
    assert WorldModel.from_pretrained(noised.model_dir).backbone.config.rgb_noise_max == 0.1


def test_a_run_recorded_before_the_new_options_resumes_with_their_old_behaviour(data, tmp_path):
    run = tmp_path / "old"
    config = tiny(data, run, steps=4, max_steps_this_run=2, flow_loss="mse", action_normalization="none")
    train(config)
    state = run / "checkpoints" / "step_00000002" / "trainer_state.json"
    document = json.loads(state.read_text())
    for key in ("flow_loss", "action_normalization", "context_noise_max", "context_noise_sample", "stage1_rgb",
                "stage1_xyz", "stage1_rgb_noise"):
        del document["config"][key]  # as a run written before these options existed
    state.write_text(json.dumps(document))
    model_config = state.parent / "model" / "config.json"
    saved = json.loads(model_config.read_text())
    for key in ("use_rgb", "rgb_noise_max"):  # and a model saved before the backbone had these fields
        del saved["config"]["backbone_options"][key]
    model_config.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match="flow_loss"):
        train(tiny(data, run, steps=4))  # today's defaults are not what that run trained with
    assert train(tiny(data, run, steps=4, flow_loss="mse", action_normalization="none")).step == 4


def test_a_cosine_run_refuses_another_step_count_on_resume(tmp_path):
    from pcflow.training.trainer import _check_resumable

    def options(**changes) -> dict:
        return TrainConfig(data=tmp_path / "data", out=tmp_path / "run", **changes).to_dict()

    checkpoint = tmp_path / "run" / "checkpoints" / "step_5"
    _check_resumable(options(steps=10), TrainConfig(data=tmp_path / "data", out=tmp_path / "run", steps=20), checkpoint)
    saved = options(steps=10, lr_decay="cosine")
    with pytest.raises(ValueError, match=r"cannot resume .* \(steps: 10 -> 20"):
        _check_resumable(saved, TrainConfig(data=tmp_path / "data", out=tmp_path / "run", steps=20, lr_decay="cosine"),
                         checkpoint)
    # runs recorded before the option existed resume as constant-rate runs
    old = {k: v for k, v in options(steps=10).items() if k != "lr_decay"}
    _check_resumable(old, TrainConfig(data=tmp_path / "data", out=tmp_path / "run", steps=20), checkpoint)


def test_mirror_trains_on_reflected_push_items_resumes_exactly_and_refuses_asymmetric_data(data, tmp_path):
    from pcflow.jobs.collect import CollectConfig, collect

    push = tmp_path / "push"
    collect(CollectConfig(out=push, task="push", episodes=2, steps=5, seed=0, workers=1, image_size=32,
                          split_fractions=(1.0, 0.0, 0.0), progress=False))
    options = dict(batch_size=4, stage1_previous_flow=True, action_history=1)
    reference = train(tiny(push, tmp_path / "mirrored", mirror=True, **options))
    plain = train(tiny(push, tmp_path / "plain", **options))
    assert reference.finished and [h["flow"] for h in reference.history] != [h["flow"] for h in plain.history]
    resumed = tiny(push, tmp_path / "resumed", mirror=True, **options)
    train(dataclasses.replace(resumed, max_steps_this_run=2))
    train(resumed)  # the same items mirrored at steps 3 and 4 as in the uninterrupted run
    expected, got = weights(reference.out), weights(resumed.out)
    for key in expected:
        torch.testing.assert_close(got[key], expected[key], rtol=0, atol=1e-6, msg=key)
    assert train(tiny(push, tmp_path / "septrain", preset="septrain", stage1_steps=2, mirror=True, **options)).finished
    with pytest.raises(PcflowError, match="no mirror symmetry"):
        train(tiny(data, tmp_path / "raycast", mirror=True))
    assert not (tmp_path / "raycast").exists()


def test_a_log_gets_metric_lines_and_a_tracker_asked_for_is_never_silently_off(data, tmp_path, capsys):
    import importlib.util

    train(tiny(data, tmp_path / "run", steps=2, progress=True))
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("train step")]
    assert [line.split(":")[0] for line in lines] == ["train step 1", "train step 2"]  # not a terminal: a line a row
    assert "flow_epe_moving_mm" in lines[0] and "samples_per_s" in lines[-1]
    if importlib.util.find_spec("tensorboard") is not None:
        pytest.skip("tensorboard is installed here: nothing is missing")
    with pytest.raises(ImportError, match=r"pcflow train --tensorboard needs tensorboard: pip install 'pcflow\[tensorboard\]'"):
        train(tiny(data, tmp_path / "tracked", tensorboard=True))
    assert not (tmp_path / "tracked").exists()  # refused before anything was written
