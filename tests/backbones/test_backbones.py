"""Contract tests that every registered flow backbone must pass (tiny widths).

``CASES`` covers every registered name (the test below checks that) plus the
U-Net's optional cross-attention. MinkowskiEngine cases skip only if it is not
installed; ``make setup`` builds it, so in CI they run.
"""

import dataclasses
import math

import pytest
import torch

from backbones import (
    FlowBackbone,
    available_backbones,
    backbone_config,
    evaluate_backbone,
    load_backbone,
    make_backbone,
    train_backbone,
)
from backbones.pushes import push_batches
from pcflow import PointCloud
from pcflow.errors import CheckpointError

pytestmark = pytest.mark.filterwarnings("ignore:.*should not be instantiated:DeprecationWarning",
                                        "ignore:torch.sparse.SparseTensor:UserWarning")

CASES = [
    pytest.param("unet2d", {}, id="unet2d"),
    pytest.param("unet2d", {"attention_tokens": 4, "use_xyz": True}, id="unet2d-attention-xyz"),
    pytest.param("unet2d", {"use_rgb": False, "use_xyz": True}, id="unet2d-geometry-only"),
    pytest.param("minkunet34b", {}, id="minkunet34b", marks=pytest.mark.minkowski),
]


def assert_same_flow(a: torch.Tensor, b: torch.Tensor) -> None:
    """Equal flows, up to the round-off (~1e-7 m) of MinkowskiEngine's threaded reductions, which are
    bit-reproducible only with one OpenMP thread."""
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def build(name: str, seed: int = 0, **options) -> FlowBackbone:
    if name == "minkunet34b":
        pytest.importorskip("MinkowskiEngine")
    torch.manual_seed(seed)
    return make_backbone(name, preset="tiny", **options)


@pytest.fixture(scope="module")
def pushes():
    """4 fixed batches of 4 rendered 32x32 push transitions."""
    return push_batches(num_batches=4, batch_size=4, image_size=32, seed=0)


def test_cases_cover_every_registered_backbone():
    assert set(available_backbones()) == {"unet2d", "minkunet34b"}
    assert {p.values[0] for p in CASES} == set(available_backbones())


def test_registry_errors_name_the_problem():
    with pytest.raises(ValueError, match="unknown backbone 'nope'"):
        backbone_config("nope")
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['width'\] for backbone 'unet2d'.*base_channels"):
        backbone_config("unet2d", width=3)
    with pytest.raises(ValueError, match="no preset"):
        backbone_config("unet2d", preset="huge")
    with pytest.raises(ValueError, match="single token|one token"):
        backbone_config("unet2d", attention_tokens=1)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="rgb_noise_max must be a finite number >= 0"):
            backbone_config("unet2d", rgb_noise_max=bad)
    config = backbone_config("unet2d", preset="tiny", action_dim=5)
    assert config.to_dict()["name"] == "unet2d" and config.action_dim == 5 and config.flow_scale == 100.0


@pytest.mark.parametrize("name,options", CASES)
def test_output_shapes_and_splat(name, options, pushes):
    batch = pushes[0]
    prediction = build(name, **options)(batch.frame, batch.actions)
    cloud = batch.frame.to_points()
    B, _, H, W = batch.flow.shape
    assert prediction.flow.shape == (cloud.num_points, 3) and prediction.flow.dtype == torch.float32
    assert torch.isfinite(prediction.flow).all()
    assert torch.equal(prediction.points.pixel_idx, cloud.pixel_idx)
    assert torch.equal(prediction.points.positions, cloud.positions)
    assert prediction.image.shape == (B, 3, H, W)
    assert torch.equal(prediction.mask, batch.frame.valid_mask)
    flat = prediction.image.reshape(B, 3, H * W)[cloud.batch_idx, :, cloud.pixel_idx]
    assert torch.equal(flat, prediction.flow)


def _permute_within_clouds(cloud: PointCloud, seed: int) -> tuple[PointCloud, torch.Tensor]:
    """The cloud with its points shuffled inside each sample (batch_idx stays sorted)."""
    g = torch.Generator().manual_seed(seed)
    order = torch.cat([
        start + torch.randperm(n, generator=g)
        for start, n in zip(cloud.cloud_offsets().tolist(), cloud.num_points_per_cloud().tolist())
    ])
    return cloud.replace(positions=cloud.positions[order], batch_idx=cloud.batch_idx[order],
                         pixel_idx=cloud.pixel_idx[order]), order


@pytest.mark.parametrize("name,options", CASES)
def test_per_point_order_follows_the_input(name, options, pushes):
    batch = pushes[1]
    backbone = build(name, **options)
    # A trained-ish net: at init FiLM is zero and the flow is near-uniform, which would hide mix-ups.
    train_backbone(backbone, pushes, steps=2, lr=1e-2)
    cloud = batch.frame.to_points(with_colors=False)
    shuffled, order = _permute_within_clouds(cloud, seed=1)
    reference = backbone(batch.frame, batch.actions, cloud)
    permuted = backbone(batch.frame, batch.actions, shuffled)
    assert reference.flow.std(0).min() > 1e-4  # points really get different flows
    torch.testing.assert_close(permuted.flow, reference.flow[order], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(permuted.image, reference.image, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("name,options", CASES)
def test_batch_size_one_and_samples_are_independent(name, options, pushes):
    """No batch statistics: a sample's flow is the same alone (B=1) as in a batch."""
    batch = pushes[0]
    backbone = build(name, **options)
    train_backbone(backbone, pushes, steps=2, lr=1e-2)
    together = backbone(batch.frame, batch.actions)
    alone = backbone(batch.frame[2], batch.actions[2:3])
    assert alone.image.shape == (1, 3, 32, 32)
    torch.testing.assert_close(alone.flow, together.points[2].attribute("flow"), atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("name,options", CASES)
def test_mixed_point_counts_per_sample(name, options, pushes):
    batch = pushes[0]
    cloud = batch.frame.to_points(with_colors=False)
    # sample 0 keeps every point, sample 1 every 5th, sample 2 the first 40, sample 3 one point
    rank = torch.cat([torch.arange(n) for n in cloud.num_points_per_cloud().tolist()])
    b = cloud.batch_idx
    keep = (b == 0) | ((b == 1) & (rank % 5 == 0)) | ((b == 2) & (rank < 40)) | ((b == 3) & (rank == 0))
    subset = cloud.replace(positions=cloud.positions[keep], batch_idx=cloud.batch_idx[keep],
                           pixel_idx=cloud.pixel_idx[keep])
    assert len(set(subset.num_points_per_cloud().tolist())) == 4
    prediction = build(name, **options)(batch.frame, batch.actions, subset)
    assert prediction.flow.shape == (subset.num_points, 3) and torch.isfinite(prediction.flow).all()
    assert int(prediction.mask.sum()) == subset.num_points


@pytest.mark.parametrize("name,options", CASES)
def test_gradients_reach_every_parameter(name, options, pushes):
    """At init the zero-initialised FiLM/attention projections block the gradient of
    the action path (the action MLP gets exactly zero); after one optimiser step
    every parameter gets a non-zero gradient."""
    batch = pushes[0]
    backbone = build(name, **options)
    optimizer = torch.optim.AdamW(backbone.parameters(), lr=1e-3)
    for step in range(2):
        optimizer.zero_grad(set_to_none=True)
        backbone.loss(backbone(batch.frame, batch.actions), batch).backward()
        missing = [n for n, p in backbone.named_parameters() if p.grad is None]
        assert not missing, f"no gradient for {missing}"
        zero = [n for n, p in backbone.named_parameters() if not bool(p.grad.abs().sum() > 0)]
        if step == 0:
            # only the action path behind the zero-initialised projections
            blocked = [n for n in zero if not (n.startswith("action_mlp.")
                                               or (n.startswith("attention.") and ".out_proj." not in n))]
            assert any(n.startswith("action_mlp.") for n in zero) and not blocked, zero
            optimizer.step()
        else:
            assert not zero, f"zero gradient after one step for {zero}"


@pytest.mark.parametrize("name,options", CASES)
def test_changing_the_action_changes_the_flow(name, options, pushes):
    """Identical at init (zero-initialised FiLM), different after a few steps."""
    batch = pushes[0]
    backbone = build(name, **options)
    other = -batch.actions
    with torch.no_grad():
        assert_same_flow(backbone(batch.frame, batch.actions).flow, backbone(batch.frame, other).flow)
    train_backbone(backbone, pushes, steps=3, lr=1e-3)
    with torch.no_grad():
        difference = (backbone(batch.frame, batch.actions).flow - backbone(batch.frame, other).flow).abs().max()
    assert difference > 1e-4  # metres


@pytest.mark.parametrize("name,options", CASES)
def test_the_action_history_reaches_the_network(name, options, pushes):
    """``past_actions`` widen the action input; None means zeros; a batch without them is refused in training."""
    backbone = build(name, action_history=2, **options)
    assert backbone.config.action_input_dim == 3 * backbone.config.action_dim
    generator = torch.Generator().manual_seed(0)
    with_history = [dataclasses.replace(b, past_actions=torch.randn(b.batch_size, 2, 2, generator=generator))
                    for b in pushes]
    with pytest.raises(ValueError, match="action_history=2"):
        backbone.predict_transitions(pushes[0])
    train_backbone(backbone, with_history, steps=3, lr=1e-3)
    batch = with_history[0]
    zeros = torch.zeros_like(batch.past_actions)
    with torch.no_grad():
        at_rest = backbone(batch.frame, batch.actions, past_actions=zeros).flow
        assert_same_flow(backbone(batch.frame, batch.actions).flow, at_rest)
        difference = (backbone.predict_transitions(batch).flow - at_rest).abs().max()
    assert difference > 1e-5  # metres (exactly 0 were the history not wired): it changes the prediction
    with pytest.raises(ValueError, match="past_actions"):
        backbone(batch.frame, batch.actions, past_actions=zeros[:, :1])


@pytest.mark.parametrize("name,options", CASES)
def test_the_previous_flow_reaches_the_network(name, options, pushes):
    """``use_previous_flow`` adds an input that changes the flow; None means zeros; a training batch
    without it is refused; without the option the argument is ignored."""
    generator = torch.Generator().manual_seed(0)
    loaded = [dataclasses.replace(b, previous_flow=0.02 * torch.randn(b.flow.shape, generator=generator))
              for b in pushes]
    backbone = build(name, use_previous_flow=True, **options)
    with pytest.raises(ValueError, match="previous_flow=True"):
        backbone.predict_transitions(pushes[0])
    train_backbone(backbone, loaded, steps=2, lr=1e-3)
    batch = loaded[0]
    with torch.no_grad():
        still = backbone(batch.frame, batch.actions, previous_flow=torch.zeros_like(batch.previous_flow)).flow
        assert_same_flow(backbone(batch.frame, batch.actions).flow, still)
        assert (backbone.predict_transitions(batch).flow - still).abs().max() > 1e-5  # metres
        with pytest.raises(ValueError, match="previous_flow"):
            backbone(batch.frame, batch.actions, previous_flow=batch.previous_flow[:, :2])
        plain = build(name, **options)
        assert_same_flow(plain(batch.frame, batch.actions).flow, plain.predict_transitions(batch).flow)


@pytest.mark.parametrize("name", ["unet2d", pytest.param("minkunet34b", marks=pytest.mark.minkowski)])
def test_use_rgb_false_makes_the_flow_blind_to_colour(name, pushes):
    """The colours reach the flow by default; with ``use_rgb=False`` any RGB gives the same flow."""
    batch = pushes[0]
    recoloured = dataclasses.replace(batch.frame, rgb=torch.rand(batch.frame.rgb.shape,
                                                                 generator=torch.Generator().manual_seed(1)))
    for use_rgb in (True, False):
        backbone = build(name, use_rgb=use_rgb)
        train_backbone(backbone, pushes[:1], steps=1, lr=1e-2)
        with torch.no_grad():
            difference = (backbone(batch.frame, batch.actions).flow - backbone(recoloured, batch.actions).flow).abs()
        assert (difference.max() > 1e-6) == use_rgb, (use_rgb, difference.max())


@pytest.mark.parametrize("name", ["unet2d", pytest.param("minkunet34b", marks=pytest.mark.minkowski)])
def test_colour_noise_reaches_the_network_in_training_only_and_is_seeded(name, pushes):
    batch = pushes[0]
    clean = build(name)
    train_backbone(clean, pushes[:1], steps=1, lr=1e-2)  # FiLM starts at zero: make the flow depend on the input
    noisy = build(name, rgb_noise_max=0.2)
    noisy.load_state_dict(clean.state_dict())

    def flow(backbone, seed):
        torch.manual_seed(seed)
        with torch.no_grad():
            return backbone(batch.frame, batch.actions).flow

    clean.eval(), noisy.eval()
    assert_same_flow(flow(noisy, 0), flow(clean, 0))  # sampling and evaluation read the colours as they are
    clean.train(), noisy.train()
    assert_same_flow(flow(noisy, 5), flow(noisy, 5))
    assert not torch.allclose(flow(noisy, 5), flow(noisy, 6))
    assert not torch.allclose(flow(noisy, 5), flow(clean, 5))


def test_colour_noise_levels_stay_within_the_bound_and_the_colour_range(pushes):
    """What the 2-D U-Net's first convolution reads: RGB + per-sample noise of std <= rgb_noise_max, in [0, 1]."""
    batch = push_batches(num_batches=1, batch_size=64, image_size=32, seed=3)[0]
    backbone = build("unet2d", rgb_noise_max=0.1).train()
    first = next(m for m in backbone.modules() if isinstance(m, torch.nn.Conv2d))
    assert first.in_channels == 4  # RGB + depth
    seen = []
    first.register_forward_pre_hook(lambda module, args: seen.append(args[0].detach()))
    torch.manual_seed(0)
    with torch.no_grad():
        backbone(batch.frame, batch.actions)
    rgb = (seen[0][:, :3] + 1) / 2
    assert float(rgb.min()) >= 0.0 and float(rgb.max()) <= 1.0
    inside = (batch.frame.rgb > 0.05) & (batch.frame.rgb < 0.95)  # away from the clamp
    stds = torch.stack([(rgb[i] - batch.frame.rgb[i])[inside[i]].std() for i in range(rgb.shape[0])])
    assert float(stds.max()) <= 0.1 * 1.05 and float(stds.min()) < 0.02  # levels drawn from [0, 0.1]
    assert 0.035 < float(stds.mean()) < 0.065  # uniform levels: mean 0.05


@pytest.mark.parametrize("name,options", CASES)
def test_state_dict_round_trips(name, options, pushes):
    batch = pushes[0]
    a, b = build(name, seed=0, **options), build(name, seed=1, **options)
    train_backbone(a, pushes[:1], steps=1, lr=1e-2)  # non-zero FiLM weights too
    b.load_state_dict(a.state_dict())
    with torch.no_grad():
        assert_same_flow(a(batch.frame, batch.actions).flow, b(batch.frame, batch.actions).flow)


@pytest.mark.parametrize("name,options", CASES)
def test_save_pretrained_round_trips(name, options, pushes, tmp_path):
    """A saved backbone reloads with its config (bounds included) and gives the same flow; bad folders are named."""
    batch = pushes[0]
    a = build(name, seed=0, action_low=(-0.03, -0.03), action_high=(0.03, 0.03), loss="balanced", **options)
    train_backbone(a, pushes[:1], steps=1, lr=1e-2)
    b = load_backbone(a.save_pretrained(tmp_path / "stage1"))
    assert b.config == a.config and type(b) is type(a)
    with torch.no_grad():
        assert_same_flow(a(batch.frame, batch.actions).flow, b(batch.frame, batch.actions).flow)
    with pytest.raises(FileNotFoundError, match="no backbone checkpoint folder"):
        load_backbone(tmp_path / "missing")
    (tmp_path / "stage1" / "config.json").write_text('{"format": "pcflow.world_model", "version": 1, "config": {}}')
    with pytest.raises(CheckpointError, match="is not a pcflow backbone config"):
        load_backbone(tmp_path / "stage1")


@pytest.mark.parametrize("name,steps", [("unet2d", 200), pytest.param("minkunet34b", 120, marks=pytest.mark.minkowski)])
def test_training_drives_flow_loss_well_below_zero_flow(name, steps, pushes):
    backbone = build(name)
    history = train_backbone(backbone, pushes, steps=steps, lr=3e-3, seed=0)
    assert len(history) == steps and all(math.isfinite(v) for v in history)
    metrics = evaluate_backbone(backbone, pushes)
    assert metrics["mse_scaled"] < 0.25 * metrics["zero_flow_mse_scaled"], metrics
    assert metrics["epe_m"] < 0.75 * metrics["zero_flow_epe_m"], metrics


@pytest.mark.parametrize("name,options", CASES)
def test_bad_inputs_raise_clear_errors(name, options, pushes):
    batch = pushes[0]
    backbone = build(name, **options)
    with pytest.raises(ValueError, match="actions must have shape"):
        backbone(batch.frame, torch.zeros(4, 3))
    with pytest.raises(ValueError, match="actions must have shape"):
        backbone(batch.frame, batch.actions[:2])
    with pytest.raises(ValueError, match="batch_size"):
        backbone(batch.frame, batch.actions, batch.frame[:2].to_points())
    with pytest.raises(ValueError, match="must come from this frame"):
        backbone(batch.frame, batch.actions, PointCloud.from_list([torch.rand(5, 3)] * 4))
    small = push_batches(1, 4, image_size=16, seed=3)[0]
    with pytest.raises(ValueError, match="must come from this frame"):
        backbone(batch.frame, batch.actions, small.frame.to_points())
    with pytest.raises(ValueError, match="prediction is for"):
        backbone.loss(backbone(batch.frame, batch.actions), small)


def test_train_backbone_is_seeded_and_checks_arguments(pushes):
    histories = [train_backbone(build("unet2d"), pushes, steps=3, lr=1e-3, seed=5) for _ in range(2)]
    assert histories[0] == histories[1]
    backbone = build("unet2d")
    assert len(train_backbone(backbone, iter(pushes[:2]), steps=10)) == 2  # a one-shot iterator ends early
    with pytest.raises(ValueError, match="steps"):
        train_backbone(backbone, pushes, steps=0)


def test_warmup_scales_the_first_updates(pushes):
    from pcflow.optim import optimise

    def first_update(warmup_steps: int) -> float:
        backbone = build("unet2d")
        before = [p.detach().clone() for p in backbone.parameters()]
        optimise(list(backbone.parameters()), lambda b: {"loss": backbone.loss(backbone(b.frame, b.actions), b)},
                 pushes[:1], 1, torch.device("cpu"), lr=1e-3, warmup_steps=warmup_steps)
        return max(float((p.detach() - q).abs().max()) for p, q in zip(backbone.parameters(), before))

    # Adam's first step moves each weight by ~lr whatever the gradient: warm-up over 10 steps starts at lr / 10
    assert first_update(10) == pytest.approx(first_update(0) / 10, rel=0.05)


def test_lr_schedule_warms_up_then_follows_the_cosine_to_zero():
    from pcflow.optim import lr_schedule

    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=2.0)
    schedule = lr_schedule(optimizer, warmup_steps=4, steps=20, decay="cosine")
    rates = []
    for _ in range(20):
        rates.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        schedule.step()
    assert rates[:4] == pytest.approx([0.5, 1.0, 1.5, 2.0])
    expected = [1.0 + math.cos(math.pi * (step - 4) / 16) for step in range(4, 20)]  # lr/2 (1 + cos)
    assert rates[4:] == pytest.approx(expected)
    assert optimizer.param_groups[0]["lr"] == pytest.approx(0.0, abs=1e-12)  # 0 after the last step
    constant = lr_schedule(torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=2.0), 0)
    assert constant.get_last_lr() == [2.0]
    with pytest.raises(ValueError, match="decay"):
        lr_schedule(optimizer, 0, 10, "linear")
    with pytest.raises(ValueError, match="warmup_steps"):
        lr_schedule(optimizer, 10, 10, "cosine")


@pytest.mark.parametrize("name,options", CASES)
def test_mirror_averaging_is_exactly_equivariant_in_eval_and_one_pass_in_training(name, options, pushes, tmp_path):
    """With mirror averaging the flow of the mirrored input is the mirrored flow of the input (every
    input reflected: frame, action, action history, previous flow); training runs the plain network."""
    from pcflow.data.augment import Mirror
    from pcflow.geometry.frames import mirror_vector_image

    mirror = Mirror(world_normal=(1.0, 0.0, 0.0), action_signs=(-1.0, 1.0))
    backbone = build(name, action_history=1, use_previous_flow=True, **options)
    generator = torch.Generator().manual_seed(0)
    batch = dataclasses.replace(pushes[0], previous_flow=0.02 * torch.randn(pushes[0].flow.shape, generator=generator),
                                past_actions=torch.rand(4, 1, 2, generator=generator) - 0.5)
    train_backbone(backbone, [batch], steps=2, lr=1e-2)  # non-zero FiLM weights
    reflected = mirror.transitions(batch)
    backbone.eval()
    with torch.no_grad():
        plain = backbone.predict_transitions(batch).image
        assert not torch.allclose(backbone.predict_transitions(reflected).image, mirror_vector_image(plain), atol=1e-4)
        backbone.set_mirror_average(mirror)
        direct, mirrored = backbone.predict_transitions(batch), backbone.predict_transitions(reflected)
        torch.testing.assert_close(mirrored.image, mirror_vector_image(direct.image), atol=1e-6, rtol=0)
        assert not torch.allclose(direct.image, plain, atol=1e-5)  # the average is not one pass
        backbone.train()
        one_pass = backbone.predict_transitions(batch).flow
        backbone.set_mirror_average(None)
        assert_same_flow(one_pass, backbone.predict_transitions(batch).flow)
    backbone.set_mirror_average(mirror)
    loaded = load_backbone(backbone.save_pretrained(tmp_path / "mirrored"))
    assert loaded.config == backbone.config and loaded.config.mirror == mirror
    with pytest.raises(ValueError, match="set together"):
        backbone_config(name, preset="tiny", mirror_normal=(1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="action_dim = 2 entries"):
        backbone.set_mirror_average(Mirror((1.0, 0.0, 0.0), (-1.0, 1.0, 1.0)))
