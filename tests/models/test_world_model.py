"""The FlowDreamer world model (pcflow.models): conditioning, gradients, variants, checkpoints, rollouts.

Tiny configs throughout; the training data are ray-cast push transitions with exact flow.
"""

import dataclasses
import json
import subprocess
import sys

import pytest
import torch

pytest.importorskip("diffusers")

from conftest import save_tiny_depth_anything  # noqa: E402

from backbones.pushes import push_batches  # noqa: E402
from pcflow.data.datasets import WindowBatch  # noqa: E402
from pcflow.geometry.camera import CameraIntrinsics  # noqa: E402
from pcflow.geometry.depth import carry_colors, carry_flow, fill_depth_holes, geometric_next_depth, motion_footprint  # noqa: E402
from pcflow.geometry.frames import RGBDFrame  # noqa: E402
from pcflow.models import GeneratorConfig, WorldModel, train_world_model, world_model_config  # noqa: E402
from pcflow.models.variants import VARIANTS  # noqa: E402

SIZE = 16


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny models gain nothing from intra-op threads, and on shared busy cores threads cost ~10x."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def batches():
    return push_batches(3, batch_size=4, image_size=SIZE, seed=0)


def tiny(variant="flowdreamer", seed=0, **overrides) -> WorldModel:
    torch.manual_seed(seed)
    return WorldModel(world_model_config(variant, "tiny", **overrides))


def test_import_pcflow_stays_light():
    code = "import sys, pcflow; assert 'diffusers' not in sys.modules and 'pcflow.models' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


# ------------------------------------------------------------------ conditioning (the official code's defect)
def test_denoiser_output_depends_on_flow_depth_and_action():
    torch.manual_seed(0)
    gen = GeneratorConfig(**GeneratorConfig.PRESETS["tiny"]).build(action_dim=2, use_flow=True).eval()
    B, C, h = 2, gen.latent.channels, SIZE // gen.latent.factor
    noisy, z_t = torch.randn(B, C, h, h), torch.randn(B, C, h, h)
    depth = torch.rand(B, 1, SIZE, SIZE) + 0.5
    flow = torch.randn(B, 3, SIZE, SIZE) * 0.01
    actions = torch.randn(B, 2)
    t = torch.tensor([10, 500])
    with torch.no_grad():
        base = gen.denoise(noisy, t, z_t, depth, flow, actions)
        assert torch.equal(base, gen.denoise(noisy, t, z_t, depth, flow, actions))
        for name, changed in [
            ("flow", gen.denoise(noisy, t, z_t, depth, flow + 0.01, actions)),
            ("zero depth", gen.denoise(noisy, t, z_t, torch.zeros_like(depth), flow, actions)),
            ("action", gen.denoise(noisy, t, z_t, depth, flow, actions + 1.0)),
            ("current latent", gen.denoise(noisy, t, z_t + 1.0, depth, flow, actions)),
        ]:
            assert (changed - base).abs().max() > 1e-4, f"the denoiser ignores the {name}"


@pytest.mark.parametrize("scheduler", ["ddim", "pndm"])
def test_clean_target_prediction_samples_what_the_unet_predicts(scheduler):
    """A ``"sample"``-predicting UNet whose output is a constant x0 = c: the sampler's result is z_t + c.

    This pins the x0 -> noise conversion the samplers are fed (a wrong sign or
    alpha lands elsewhere). The last step keeps sqrt(1 - alpha_bar_0) = 1 % of
    the initial noise (``set_alpha_to_one=False``), hence the per-pixel tolerance.
    """
    torch.manual_seed(0)
    gen = GeneratorConfig(**GeneratorConfig.PRESETS["tiny"]).build(action_dim=2, use_flow=True).eval()
    assert gen.prediction_type == "sample"  # the pixel presets' default
    change = torch.tensor([0.3, -0.2, 0.1, 0.05] * (gen.latent.channels // 4))
    with torch.no_grad():
        gen.unet.conv_out.weight.zero_()
        gen.unet.conv_out.bias.copy_(change)
    B, C, h = 2, gen.latent.channels, SIZE // gen.latent.factor
    z_t = torch.rand(B, C, h, h) * 0.5 - 0.25
    depth, flow, actions = torch.rand(B, 1, SIZE, SIZE) + 0.5, torch.zeros(B, 3, SIZE, SIZE), torch.randn(B, 2)
    z_next = gen.sample(z_t, depth, flow, actions, num_inference_steps=10, scheduler=scheduler,
                        generator=torch.Generator().manual_seed(0))
    error = z_next - z_t - change[None, :, None, None]
    assert error.mean((0, 2, 3)).abs().max() < 5e-3 and error.abs().max() < 0.06


@pytest.mark.parametrize("size, head_channels", [("small", 32), ("tiny", 16)])
def test_denoiser_attention_heads_have_the_intended_width(size, head_channels):
    """diffusers reads ``attention_head_dim`` as a head count: every attention layer of the presets must
    split its width into heads of ``head_channels`` (the former ``small`` value gave heads of 1 channel)."""
    from diffusers.models.attention_processor import Attention

    unet = WorldModel(world_model_config("flowdreamer", size)).generator.unet
    layers = [m for m in unet.modules() if isinstance(m, Attention)]
    assert len(layers) >= 4
    assert {m.inner_dim // m.heads for m in layers} == {head_channels}


def test_vanilla_generator_takes_depth_only(batches):
    model = tiny("vanilla")
    assert model.backbone is None and model.generator.condition_in_channels == 1
    with pytest.raises(ValueError, match="no flow input"):
        model.predict(batches[0].frame, batches[0].actions, flow=batches[0].flow)


# ------------------------------------------------------------------ the variant table, one contract per row
@pytest.mark.parametrize("name", list(VARIANTS))
def test_each_variant_behaves_as_its_table_row_says(name, batches):
    variant = VARIANTS[name]
    if variant.backbone == "minkunet34b":
        pytest.importorskip("MinkowskiEngine")
    model = tiny(name, alpha=0.5)
    batch = batches[0]
    assert model.spec is variant and (model.backbone is not None) == variant.has_backbone
    if variant.has_backbone:
        assert model.config.backbone == variant.backbone
        assert all(p.requires_grad != variant.frozen_stage1 for p in model.backbone.parameters())
    assert (model.generator.condition_in_channels > 1) == variant.uses_flow  # depth only without flow
    losses = model.training_step(batch)
    expected = losses["diffusion"] + 0.5 * losses["flow"] if variant.joint else losses["diffusion"]
    assert torch.allclose(losses["loss"], expected)
    if variant.gt_flow:
        with pytest.raises(ValueError, match="ground-truth flow"):
            model.predict(batch.frame, batch.actions)
    elif not variant.uses_flow:
        with pytest.raises(ValueError, match="no flow input"):
            model.predict(batch.frame, batch.actions, flow=batch.flow)


# ------------------------------------------------------------------ gradients: joint vs separate training
def test_joint_loss_trains_stage1_through_the_diffusion_loss(batches):
    model = tiny("flowdreamer", alpha=0.0)
    losses = model.training_step(batches[0])
    assert torch.equal(losses["loss"], losses["diffusion"])  # alpha = 0: L_flow plays no part
    losses["loss"].backward()
    grads = [p.grad for p in model.backbone.parameters()]
    assert all(g is not None for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0, "L_diff sends no gradient into stage 1"
    assert float(model.backbone.head.weight.grad.abs().sum()) > 0


def test_septrain_stage1_gets_no_gradient(batches):
    model = tiny("septrain")
    history = model.train_stage1(batches, steps=2, lr=1e-3)
    assert len(history) == 2
    assert not any(p.requires_grad for p in model.backbone.parameters())
    before = {k: v.clone() for k, v in model.backbone.state_dict().items()}
    train_world_model(model, batches, steps=2, lr=1e-2)
    assert all(p.grad is None for p in model.backbone.parameters())
    assert all(torch.equal(before[k], v) for k, v in model.backbone.state_dict().items())
    losses = model.training_step(batches[0])
    assert torch.equal(losses["loss"], losses["diffusion"]) and "flow" in losses  # reported, not optimised
    assert not model.backbone.training


def test_training_reduces_the_diffusion_loss(batches):
    model = tiny("flowdreamer")

    def evaluate() -> float:
        rng = torch.Generator().manual_seed(123)  # the same noise and timesteps before and after
        with torch.no_grad():
            return sum(float(model.training_step(b, generator=rng)["diffusion"]) for b in batches) / len(batches)

    before = evaluate()
    history = train_world_model(model, batches, steps=60, lr=3e-3)
    after = evaluate()
    assert after < 0.7 * before, f"diffusion loss {before:.3f} -> {after:.3f}"
    assert history[-1]["flow"] < history[0]["flow"]


# ------------------------------------------------------------------ prediction, rollouts, seeds
def test_predict_is_seeded_and_reverse_flow_hook(batches):
    model = tiny("flowdreamer")
    frame, actions = batches[0].frame, batches[0].actions
    a = model.predict(frame, actions, seed=3, num_inference_steps=3)
    b = model.predict(frame, actions, seed=3, num_inference_steps=3)
    c = model.predict(frame, actions, seed=4, num_inference_steps=3)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert not torch.equal(a.next_rgb, c.next_rgb)
    assert a.next_rgb.shape == (4, 3, SIZE, SIZE) and a.flow.shape == (4, 3, SIZE, SIZE)
    assert a.next_depth.shape == (4, 1, SIZE, SIZE) and bool((a.next_depth >= 0).all())
    reversed_ = model.predict(frame, actions, seed=3, num_inference_steps=3, reverse_flow=True)
    fed = model.predict(frame, actions, seed=3, num_inference_steps=3, flow=-a.flow)
    assert torch.equal(reversed_.next_rgb, fed.next_rgb)
    assert torch.equal(reversed_.next_depth, a.next_depth)  # depth follows the forward flow
    assert model.config.scheduler == "ddim"  # the pixel presets' default (docs/notes/2026-12-15-learned-dynamics.md)
    pndm = model.predict(frame, actions, seed=3, num_inference_steps=3, scheduler="pndm")
    assert not torch.equal(pndm.next_rgb, a.next_rgb)


def test_rollout_shapes_and_determinism(batches):
    model = tiny("flowdreamer")
    frame = batches[0].frame[:2]
    actions = torch.rand(2, 3, 2) * 2 - 1
    one = model.rollout(frame, actions, seed=0, num_inference_steps=2)
    two = model.rollout(frame, actions, seed=0, num_inference_steps=2)
    assert one.rgb.shape == (2, 3, 3, SIZE, SIZE) and one.flows.shape == (2, 3, 3, SIZE, SIZE)
    assert one.depths.shape == (2, 3, 1, SIZE, SIZE)
    assert all(torch.equal(x, y) for x, y in zip(one, two))
    assert not torch.equal(model.rollout(frame, actions, seed=1, num_inference_steps=2).rgb, one.rgb)


def test_gtflow_is_fed_ground_truth_flow(batches):
    model = tiny("gtflow")
    batch = batches[0]
    with pytest.raises(ValueError, match="ground-truth flow"):
        model.predict(batch.frame, batch.actions)
    out = model.predict(batch.frame, batch.actions, seed=0, flow=batch.flow, num_inference_steps=2)
    assert torch.allclose(out.flow, batch.flow * batch.frame.valid_mask)
    flows = batch.flow[:, None].expand(-1, 2, -1, -1, -1)
    roll = model.rollout(batch.frame, batch.actions[:, None].expand(-1, 2, -1), seed=0, flows=flows,
                         num_inference_steps=1)
    assert roll.rgb.shape == (4, 2, 3, SIZE, SIZE)


def test_bad_inputs_give_clear_errors(batches, tmp_path):
    model = tiny("flowdreamer")
    frame = batches[0].frame
    with pytest.raises(ValueError, match="actions"):
        model.predict(frame, torch.zeros(4, 3))
    with pytest.raises(ValueError, match="actions"):
        model.rollout(frame, torch.zeros(4, 2))
    with pytest.raises(ValueError, match="seed or generator"):
        model.predict(frame, batches[0].actions, seed=0, generator=torch.Generator())
    with pytest.raises(ValueError, match="unknown world-model variant"):
        world_model_config("flowdreamr")
    with pytest.raises(FileNotFoundError, match="Stable Diffusion"):
        WorldModel(world_model_config("flowdreamer", "sd21", pretrained_path=tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match="checkpoint"):
        WorldModel.from_pretrained(tmp_path / "nowhere")


# ------------------------------------------------------------------ next depth
def test_geometric_next_depth(batches):
    frame = batches[0].frame
    points = frame.to_points(with_colors=False)
    still = geometric_next_depth(frame, points, torch.zeros_like(points.positions))
    assert torch.allclose(still, frame.depth)
    away = torch.zeros_like(points.positions)
    away[:, 2] = 0.05  # everything 5 cm farther along the optical axis (and it shrinks in the image)
    depth = geometric_next_depth(frame, points, away, fill_iterations=0)
    valid = frame.depth > 0
    assert bool((depth[valid] >= frame.depth[valid] - 1e-6).all())
    assert float((depth - frame.depth)[valid].median()) == pytest.approx(0.05, abs=1e-3)


def test_hole_fill_takes_the_farther_neighbour():
    depth = torch.tensor([[[[1.0, 1.0, 0.0, 2.0, 2.0]]]]).expand(1, 1, 3, 5).clone()
    filled = fill_depth_holes(depth, previous=torch.full_like(depth, 9.0), iterations=1)
    assert torch.equal(filled[..., 2], torch.full((1, 1, 3), 2.0))  # the background side of a disocclusion
    untouched = fill_depth_holes(torch.zeros(1, 1, 3, 3), previous=torch.full((1, 1, 3, 3), 4.0))
    assert torch.equal(untouched, torch.full((1, 1, 3, 3), 4.0))  # nothing landed: keep frame t


def naive_footprint(points, flow, threshold_m, dilation, batch_size, H, W):
    """Point by point: the pixel each moving point leaves and the one its moved position rounds to."""
    K = points.intrinsics.K
    marked = torch.zeros(batch_size, 1, H, W, dtype=torch.bool)
    for i in torch.nonzero(flow.norm(dim=1) > threshold_m).squeeze(1).tolist():
        b, pixel = int(points.batch_idx[i]), int(points.pixel_idx[i])
        marked[b, 0, pixel // W, pixel % W] = True
        x, y, z = (points.positions[i] + flow[i]).tolist()
        if z > 1e-6:
            u, v = round(float(K[0, 0]) * x / z + float(K[0, 2])), round(float(K[1, 1]) * y / z + float(K[1, 2]))
            if 0 <= u < W and 0 <= v < H:
                marked[b, 0, v, u] = True
    grown = marked.clone()
    for b, _, r, c in torch.nonzero(marked).tolist():
        grown[b, 0, max(0, r - dilation):r + dilation + 1, max(0, c - dilation):c + dilation + 1] = True
    return grown


@pytest.mark.parametrize("dilation", [0, 1])
def test_motion_footprint_matches_a_point_by_point_reference(batches, dilation):
    batch = batches[0]
    frame = batch.frame
    points = frame.to_points(with_colors=False)
    flow = batch.flow.reshape(frame.batch_size, 3, -1)[points.batch_idx, :, points.pixel_idx]
    assert int((flow.norm(dim=1) > 1e-3).sum()) > 0, "the fixture must move something"
    footprint = motion_footprint(points, flow, 1e-3, dilation)
    expected = naive_footprint(points, flow, 1e-3, dilation, frame.batch_size, frame.height, frame.width)
    assert torch.equal(footprint, expected)
    assert not bool(motion_footprint(points, torch.zeros_like(flow), 1e-3).any())  # nothing moves: no pixel
    with pytest.raises(ValueError, match="threshold_m"):
        motion_footprint(points, flow, 0.0)


def naive_carried_colors(points, flow, fallback):
    """Point by point: each moved point's colour lands on the pixel its projection rounds to, the nearest
    point winning (the first one on a tie); the rest is ``fallback``."""
    K, (B, _, H, W) = points.intrinsics.K, fallback.shape
    out, nearest = fallback.clone(), torch.full((B, H, W), float("inf"))
    for i in range(points.num_points):
        x, y, z = (points.positions[i] + flow[i]).tolist()
        if z <= 1e-6:
            continue
        u, v = round(float(K[0, 0]) * x / z + float(K[0, 2])), round(float(K[1, 1]) * y / z + float(K[1, 2]))
        b = int(points.batch_idx[i])
        if 0 <= u < W and 0 <= v < H and z < nearest[b, v, u]:
            nearest[b, v, u] = z
            out[b, :, v, u] = points.attributes["colors"][i]
    return out


def test_carried_colors_match_a_point_by_point_reference(batches):
    batch = batches[0]
    frame = batch.frame
    points = frame.to_points()
    flow = batch.flow.reshape(frame.batch_size, 3, -1)[points.batch_idx, :, points.pixel_idx]
    flow = flow + 0.004 * torch.randn(flow.shape, generator=torch.Generator().manual_seed(0))  # crowds and holes
    fallback = torch.full_like(frame.rgb, 0.5)
    carried = carry_colors(points, flow, fallback)
    expected = naive_carried_colors(points, flow, fallback)
    torch.testing.assert_close(carried, expected, rtol=0, atol=0)
    assert bool((carried == 0.5).all(1).any()) and not torch.equal(carried, frame.rgb)  # holes, and motion
    assert torch.equal(carry_colors(points, torch.zeros_like(flow), fallback), frame.rgb)  # nothing moves
    with pytest.raises(ValueError, match="colors"):
        carry_colors(frame.to_points(with_colors=False), flow, fallback)
    with pytest.raises(ValueError, match="fallback"):
        carry_colors(points, flow, fallback[:, :, :-1])


def test_carried_flow_matches_the_point_by_point_reference(batches):
    """Each point's own flow, z-buffered where that flow moves it; zeros where nothing lands."""
    frame = batches[0].frame
    points = frame.to_points(with_colors=False)
    flow = batches[0].flow.reshape(frame.batch_size, 3, -1)[points.batch_idx, :, points.pixel_idx]
    flow = flow + 0.004 * torch.randn(flow.shape, generator=torch.Generator().manual_seed(0))
    carried = carry_flow(points, flow)
    expected = naive_carried_colors(points.with_attributes(colors=flow), flow, torch.zeros_like(frame.rgb))
    torch.testing.assert_close(carried, expected, rtol=0, atol=0)
    assert bool((carried == 0).all(1).any()) and bool((carried != 0).any())
    assert not carry_flow(points, torch.zeros_like(flow)).any()
    with pytest.raises(ValueError, match="flow"):
        carry_flow(points, flow[:-1])


def test_a_stage1_reading_the_previous_flow_carries_its_own_along_a_rollout(batches, tmp_path):
    model = tiny("flowdreamer", backbone_options={"use_previous_flow": True})
    generator = torch.Generator().manual_seed(0)
    loaded = [dataclasses.replace(b, previous_flow=0.02 * torch.randn(b.flow.shape, generator=generator))
              for b in batches]
    with pytest.raises(ValueError, match="previous_flow=True"):
        model.training_step(batches[0])  # not loaded: refused, not silently zero
    train_world_model(model, loaded, steps=2, lr=1e-3)
    assert model.reads_previous_flow and not tiny("flowdreamer").reads_previous_flow
    frame, actions = batches[0].frame[:2], torch.rand(2, 3, 2, generator=generator) * 2 - 1
    start = loaded[0].previous_flow[:2]
    for copy_static in (None, 0.002):
        rollout = model.rollout(frame, actions, seed=0, num_inference_steps=1, previous_flow=start,
                                copy_static_threshold_m=copy_static)
        # step by step: each step's predicted flow, carried onto the frame it predicts, is the next one's
        rng, current, previous = torch.Generator().manual_seed(0), frame, start
        for t in range(3):
            step = model.predict(current, actions[:, t], generator=rng, num_inference_steps=1, previous_flow=previous,
                                 copy_static_threshold_m=copy_static)
            assert torch.equal(step.next_rgb, rollout.rgb[:, t]) and torch.equal(step.flow, rollout.flows[:, t])
            points = current.to_points(with_colors=False)
            point_flow = points.sample_image(step.flow)
            if copy_static is not None:
                point_flow = torch.where(point_flow.norm(dim=1, keepdim=True) > copy_static, point_flow, 0.0)
            previous = carry_flow(points, point_flow)
            current = RGBDFrame(step.next_rgb, step.next_depth, frame.intrinsics, frame.T_world_camera)
    still = model.rollout(frame, actions, seed=0, num_inference_steps=1)
    assert not torch.equal(still.flows[:, 0], rollout.flows[:, 0])  # None is zeros, not the given flow
    model.save_pretrained(tmp_path / "ckpt")
    reloaded = WorldModel.from_pretrained(tmp_path / "ckpt")
    assert reloaded.reads_previous_flow
    assert torch.equal(reloaded.rollout(frame, actions, seed=0, num_inference_steps=1, previous_flow=start,
                                        copy_static_threshold_m=0.002).flows, rollout.flows)


def test_carried_colours_fill_what_a_body_uncovers_with_the_background_beside_it():
    # a blue table 1 m away and a red box 0.8 m away over pixels 6..9, moved 2 pixels to the right
    H = W = 16
    depth, rgb = torch.ones(1, 1, H, W), torch.zeros(1, 3, H, W)
    rgb[:, 2] = 1.0
    depth[..., 6:10, 6:10], rgb[..., 6:10, 6:10] = 0.8, torch.tensor([1.0, 0.0, 0.0])[:, None, None]
    frame = RGBDFrame(rgb, depth, CameraIntrinsics(fx=20.0, fy=20.0, cx=8.0, cy=8.0, width=W, height=H))
    points = frame.to_points()
    box = points.positions[:, 2] < 0.9
    flow = torch.zeros_like(points.positions)
    flow[box, 0] = 2 * 0.8 / 20.0  # 2 pixels at 0.8 m
    grey = torch.full_like(rgb, 0.5)
    plain, filled = carry_colors(points, flow, grey), carry_colors(points, flow, grey, fill_radius=2)
    red, blue = torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 1.0])
    assert bool((filled[0, :, 6:10, 8:12] == red[:, None, None]).all())  # the box where it arrived
    uncovered = filled[0, :, 6:10, 6:8]
    assert bool((uncovered == blue[:, None, None]).all())  # the table it uncovered, not the box it was
    assert bool((plain[0, :, 6:10, 6:8] == 0.5).all())  # without the fill: the fallback
    assert torch.equal(filled[..., :, 12:], rgb[..., :, 12:]) and torch.equal(filled[..., :5, :], rgb[..., :5, :])
    with pytest.raises(ValueError, match="fill_radius"):
        carry_colors(points, flow, grey, fill_radius=-1)


def test_stage1_reads_the_carried_colours_and_stage2_its_own_sample(batches):
    model = tiny("flowdreamer")
    frame = batches[0].frame
    actions = torch.rand(4, 3, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    carried = model.rollout(frame, actions, seed=0, num_inference_steps=1, carry_stage1_colors=True)
    # the reference, step by step with one random stream: stage 1 reads the colours its own flow carried
    rng, current, stage1_rgb = torch.Generator().manual_seed(0), frame, frame.rgb
    for t in range(3):
        step = model.predict(current, actions[:, t], generator=rng, num_inference_steps=1, stage1_rgb=stage1_rgb)
        assert torch.equal(carried.rgb[:, t], step.next_rgb) and torch.equal(carried.flows[:, t], step.flow)
        points = RGBDFrame(stage1_rgb, current.depth, frame.intrinsics).to_points()
        point_flow = step.flow.reshape(4, 3, -1)[points.batch_idx, :, points.pixel_idx]
        stage1_rgb = carry_colors(points, point_flow, step.next_rgb)
        current = RGBDFrame(step.next_rgb, step.next_depth, frame.intrinsics)
    assert not torch.equal(stage1_rgb, current.rgb)  # stage 1 and stage 2 read different colours
    plain = model.rollout(frame, actions, seed=0, num_inference_steps=1)
    assert torch.equal(plain.flows[:, 0], carried.flows[:, 0]) and not torch.equal(plain.flows[:, 1], carried.flows[:, 1])
    on = tiny("flowdreamer", carry_stage1_colors=True)
    assert torch.equal(on.rollout(frame, actions, seed=0, num_inference_steps=1).flows, carried.flows)
    assert torch.equal(on.rollout(frame, actions, seed=0, num_inference_steps=1, carry_stage1_colors=False).flows,
                       plain.flows)
    with pytest.raises(ValueError, match="no stage 1"):
        world_model_config("gtflow", "tiny", carry_stage1_colors=True)
    with pytest.raises(ValueError, match="no stage 1"):
        tiny("vanilla").rollout(frame, actions, carry_stage1_colors=True)
    flows = batches[0].flow[:, None].expand(-1, 3, -1, -1, -1)
    with pytest.raises(ValueError, match="was given flows"):
        model.rollout(frame, actions, flows=flows, carry_stage1_colors=True)
    with pytest.raises(ValueError, match="stage1_rgb"):
        model.predict(frame, actions[:, 0], stage1_rgb=frame.rgb[:, :, :-1])


def test_warped_context_is_frame_t_carried_along_stage2s_flow_and_the_residual_base(batches):
    model = tiny("gtflow", generator={"warped_context": True})
    generator, latent = model.generator, model.generator.latent
    assert generator.config.warped_fill_radius == 2
    C = latent.channels
    assert generator.unet.config.in_channels == 3 * C + generator.config.condition_out_channels
    frame, batch = batches[0].frame, batches[0]
    flow = batch.flow * frame.valid_mask
    actions = model.normalize_actions(batch.actions)

    def reference(stage2_flow, seed):  # predict's stage 2, spelt out
        points = frame.to_points()
        warped = latent.encode(carry_colors(points, points.sample_image(stage2_flow), frame.rgb,
                                            generator.config.warped_fill_radius))
        z_next = generator.sample(latent.encode(frame.rgb), frame.depth, stage2_flow, actions, 2, "ddim",
                                  torch.Generator().manual_seed(seed), warped)
        return latent.decode(z_next)

    for reverse in (False, True):
        got = model.predict(frame, batch.actions, seed=3, flow=batch.flow, num_inference_steps=2, reverse_flow=reverse)
        torch.testing.assert_close(got.next_rgb, reference(-flow if reverse else flow, 3), rtol=0, atol=0)
    assert not torch.equal(latent.encode(carry_colors(frame.to_points(), frame.to_points().sample_image(flow),
                                                      frame.rgb)), latent.encode(frame.rgb)), "the fixture must move"
    B, h = frame.batch_size, SIZE // latent.factor
    z_t, warped = latent.encode(frame.rgb), torch.rand(B, C, h, h) - 0.5
    args = (frame.depth, flow, actions)
    with torch.no_grad():
        assert not torch.equal(generator.denoise(z_t, torch.full((B,), 500), z_t, *args, z_warped=warped),
                               generator.denoise(z_t, torch.full((B,), 500), z_t, *args, z_warped=warped + 0.1))
        generator.unet.conv_in.weight[:, 2 * C: 3 * C] = 0  # the denoiser blind to the warp: only the base moves
        shift = 0.01 * torch.randn(B, C, h, h, generator=torch.Generator().manual_seed(0))
        a = generator.sample(z_t, *args, num_inference_steps=2, scheduler="ddim",
                             generator=torch.Generator().manual_seed(1), z_warped=warped)
        b = generator.sample(z_t, *args, num_inference_steps=2, scheduler="ddim",
                             generator=torch.Generator().manual_seed(1), z_warped=warped + shift)
    inside = (a.abs() < 0.95) & (b.abs() < 0.95)  # pixel latents are clamped to [-1, 1]
    torch.testing.assert_close((b - a)[inside], shift[inside], rtol=0, atol=1e-5)
    losses = train_world_model(model, batches[:2], steps=2, lr=1e-3)
    assert all(torch.isfinite(torch.tensor(row["loss"])) for row in losses)
    joint = tiny("flowdreamer", generator={"warped_context": True})
    assert torch.isfinite(joint.training_step(batches[0])["loss"])
    with pytest.raises(ValueError, match="z_warped"):
        generator.sample(z_t, *args, num_inference_steps=1)
    with pytest.raises(ValueError, match="z_warped=None"):
        tiny("gtflow").generator.sample(z_t, *args, num_inference_steps=1, z_warped=warped)
    with pytest.raises(ValueError, match="shaped like z_t"):
        generator.sample(z_t, *args, num_inference_steps=1, z_warped=warped[:, :1])
    with pytest.raises(ValueError, match="Vanilla"):
        tiny("vanilla", generator={"warped_context": True})


def windows_of(batches, length: int) -> WindowBatch:
    """Push batches stacked as the steps of windows (not one motion: the training step needs only the shapes)."""
    frames = [b.frame for b in batches[:length]] + [batches[length - 1].next_frame]
    return WindowBatch(rgb=torch.stack([f.rgb for f in frames], 1), depth=torch.stack([f.depth for f in frames], 1),
                       flow=torch.stack([b.flow for b in batches[:length]], 1),
                       flow_valid=torch.stack([b.flow_valid for b in batches[:length]], 1),
                       actions=torch.stack([b.actions for b in batches[:length]], 1),
                       T_world_camera=torch.eye(4).expand(4, length + 1, 4, 4), intrinsics=frames[0].intrinsics,
                       episode_ids=[str(i) for i in range(4)], starts=[0] * 4)


def test_an_unrolled_training_step_also_trains_stage1_on_its_own_rollout(batches):
    from backbones import own_rollout

    model = tiny("flowdreamer").train()
    windows = windows_of(batches, 3)
    seed = next(s for s in range(20) if int(torch.randint(3, (1,), generator=torch.Generator().manual_seed(s))) == 2)
    losses = model.training_step(windows, generator=torch.Generator().manual_seed(seed))
    # the reference: the true transition 2 after the same draw, and stage 1 on its own 2-step rollout
    generator = torch.Generator().manual_seed(seed)
    torch.randint(3, (1,), generator=generator)
    true = model.training_step(windows.transition(2), generator=generator)
    unrolled = own_rollout(model.backbone, windows, 2)[0][2]
    assert not torch.equal(unrolled.frame.depth, windows.depth[:, 2])  # its own frame, not the true one
    rollout_loss = model.backbone.loss(model.backbone.predict_transitions(unrolled), unrolled)
    torch.testing.assert_close(losses["diffusion"], true["diffusion"])
    torch.testing.assert_close(losses["flow"], 0.5 * (true["flow"] + rollout_loss))
    torch.testing.assert_close(losses["loss"], true["diffusion"] + model.config.alpha * losses["flow"])
    losses["loss"].backward()
    assert all(p.grad is not None for p in model.backbone.parameters() if p.requires_grad)
    with pytest.raises(ValueError, match="jointly trained stage 1"):
        tiny("vanilla").training_step(windows)


def test_copy_static_keeps_frame_t_outside_the_footprint(batches):
    model = tiny("flowdreamer")
    batch = batches[0]
    frame, actions = batch.frame, batch.actions
    plain = model.predict(frame, actions, seed=3, flow=batch.flow)
    copied = model.predict(frame, actions, seed=3, flow=batch.flow, copy_static_threshold_m=1e-3)
    def footprint(frame_t):
        points = frame_t.to_points(with_colors=False)
        point_flow = (batch.flow * frame_t.valid_mask).reshape(4, 3, -1)[points.batch_idx, :, points.pixel_idx]
        return motion_footprint(points, point_flow, 1e-3, model.config.copy_static_dilation).expand(-1, 3, -1, -1)

    inside = footprint(frame)
    assert 0 < float(inside.float().mean()) < 0.9
    assert torch.equal(copied.next_rgb[~inside], frame.rgb[~inside])
    assert torch.equal(copied.next_rgb[inside], plain.next_rgb[inside])
    assert not torch.equal(plain.next_rgb[~inside], frame.rgb[~inside])  # stage 2 alone does repaint them
    assert torch.equal(copied.next_depth[~inside[:, :1]], frame.depth[~inside[:, :1]])
    # a point below the threshold keeps its depth: 0.5 mm of flow on every static point moves none of them
    static = batch.flow.norm(dim=1, keepdim=True) < 1e-9
    jittered = batch.flow + 5e-4 * static
    assert not torch.equal(model.predict(frame, actions, seed=3, flow=jittered).next_depth, plain.next_depth)
    jittered_copied = model.predict(frame, actions, seed=3, flow=jittered, copy_static_threshold_m=1e-3)
    assert torch.equal(jittered_copied.next_depth, copied.next_depth)
    # a rollout keeps the context frame's static pixels to the end; the config switches it on as well
    on = tiny("flowdreamer", copy_static_threshold_m=1e-3)
    flows = batch.flow[:, None].expand(-1, 3, -1, -1, -1)
    roll = on.rollout(frame, actions[:, None].expand(-1, 3, -1), seed=0, flows=flows)
    ever = inside.clone()
    for t in range(3):
        if t:  # step t starts from the frame step t - 1 predicted, whose depth moved with the flow
            ever |= footprint(RGBDFrame(roll.rgb[:, t - 1], roll.depths[:, t - 1], frame.intrinsics))
        assert torch.equal(roll.rgb[:, t][~ever], frame.rgb[~ever])
        assert torch.equal(roll.depths[:, t][~ever[:, :1]], frame.depth[~ever[:, :1]])
    assert not bool(ever.all())
    with pytest.raises(ValueError, match="no flow"):
        tiny("vanilla").predict(frame, actions, copy_static_threshold_m=1e-3)
    with pytest.raises(ValueError, match="no flow"):
        world_model_config("vanilla", "tiny", copy_static_threshold_m=1e-3)
    with pytest.raises(ValueError, match="copy_static_threshold_m"):
        model.predict(frame, actions, copy_static_threshold_m=-1.0)


# ------------------------------------------------------------------ checkpoints
def test_checkpoint_round_trip_gives_identical_samples(batches, tmp_path):
    model = tiny("flowdreamer")
    train_world_model(model, batches[:1], steps=1, lr=1e-3)  # not the init: every weight must come back
    frame, actions = batches[0].frame, batches[0].actions
    expected = model.predict(frame, actions, seed=7, num_inference_steps=2)
    model.save_pretrained(tmp_path / "ckpt")
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["config.json", "model.safetensors"]
    loaded = WorldModel.from_pretrained(tmp_path / "ckpt")
    assert loaded.generator.export_config() == model.generator.export_config()
    got = loaded.predict(frame, actions, seed=7, num_inference_steps=2)
    assert all(torch.equal(x, y) for x, y in zip(expected, got))


def test_mismatched_or_pickled_checkpoints_are_refused(tmp_path):
    tiny("flowdreamer").save_pretrained(tmp_path / "a")
    config = json.loads((tmp_path / "a" / "config.json").read_text())
    config["config"]["generator"]["condition_out_channels"] = 5
    (tmp_path / "a" / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="shape mismatch.*conv_in"):
        WorldModel.from_pretrained(tmp_path / "a")
    with pytest.raises(ValueError, match="missing: backbone"):
        tiny("vanilla").save_pretrained(tmp_path / "v")
        tiny("flowdreamer").load_weights(
            __import__("safetensors.torch", fromlist=["load_file"]).load_file(str(tmp_path / "v" / "model.safetensors")))
    (tmp_path / "p").mkdir()
    torch.save({"x": torch.zeros(1)}, tmp_path / "p" / "pytorch_model.bin")
    with pytest.raises(ValueError, match="refuses"):
        WorldModel.from_pretrained(tmp_path / "p")


# ------------------------------------------------------------------ pretrained SD layout
def _write_tiny_sd(path):
    """A Stable-Diffusion-layout folder (unet, vae, scheduler, model_index.json), tiny and random, v-prediction."""
    from diffusers import AutoencoderKL, PNDMScheduler, UNet2DConditionModel

    torch.manual_seed(1)
    unet = UNet2DConditionModel(
        sample_size=8, in_channels=4, out_channels=4, block_out_channels=(16, 32), layers_per_block=1,
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"), up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
        norm_num_groups=8, cross_attention_dim=24, attention_head_dim=8, use_linear_projection=True)
    vae = AutoencoderKL(in_channels=3, out_channels=3, latent_channels=4, block_out_channels=(8, 16),
                        down_block_types=("DownEncoderBlock2D",) * 2, up_block_types=("UpDecoderBlock2D",) * 2,
                        norm_num_groups=8, layers_per_block=1, scaling_factor=0.18215)
    scheduler = PNDMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012,
                              prediction_type="v_prediction", skip_prk_steps=True, steps_offset=1)
    unet.save_pretrained(path / "unet")
    vae.save_pretrained(path / "vae")
    scheduler.save_pretrained(path / "scheduler")
    (path / "model_index.json").write_text(json.dumps({
        "_class_name": "StableDiffusionPipeline", "unet": ["diffusers", "UNet2DConditionModel"],
        "vae": ["diffusers", "AutoencoderKL"], "scheduler": ["diffusers", "PNDMScheduler"]}))
    return unet


def test_stable_diffusion_folder_loads_and_widens_conv_in(batches, tmp_path):
    original = _write_tiny_sd(tmp_path / "sd").eval()
    config = world_model_config("flowdreamer", "sd21", pretrained_path=tmp_path / "sd", backbone_preset="tiny",
                                generator={"condition_channels": (8, 16)})
    torch.manual_seed(0)
    model = WorldModel(config)
    gen = model.generator
    conv = gen.unet.conv_in
    assert conv.in_channels == 4 + 4 + 4  # z_{t+1}^k, z_t, c_t
    assert torch.equal(conv.weight[:, :4], original.conv_in.weight)
    assert torch.equal(conv.bias, original.conv_in.bias)
    assert not bool(conv.weight[:, 4:].any())
    assert gen.prediction_type == "v_prediction" and gen.unet.config.cross_attention_dim == 24
    assert not any(p.requires_grad for p in gen.latent.vae.parameters())
    # at init the widened UNet computes exactly what the pretrained one does
    gen.eval()
    noisy, extra = torch.randn(2, 4, 8, 8), torch.randn(2, 8, 8, 8)
    tokens, t = torch.randn(2, 4, 24), torch.tensor([3, 700])
    with torch.no_grad():
        want = original(noisy, t, encoder_hidden_states=tokens).sample
        got = gen.unet(torch.cat([noisy, extra], 1), t, encoder_hidden_states=tokens,
                       class_labels=torch.randn(2, 2)).sample
    assert torch.allclose(want, got, atol=1e-5)
    # it trains (v-prediction loss), never touches the VAE, and reloads without the SD folder
    model.train()
    losses = model.training_step(batches[0])
    losses["loss"].backward()
    assert all(p.grad is None for p in gen.latent.vae.parameters())
    assert conv.weight.grad[:, 4:].abs().sum() > 0
    expected = model.predict(batches[0].frame, batches[0].actions, seed=0, num_inference_steps=2)
    model.save_pretrained(tmp_path / "ckpt")
    import shutil

    shutil.rmtree(tmp_path / "sd")
    loaded = WorldModel.from_pretrained(tmp_path / "ckpt")
    got = loaded.predict(batches[0].frame, batches[0].actions, seed=0, num_inference_steps=2)
    assert all(torch.equal(x, y) for x, y in zip(expected, got))


# ------------------------------------------------------------------ optional pieces
def test_depth_anything_hook_from_local_folder(batches, tmp_path):
    from pcflow.data.depth_model import DepthAnythingEstimator

    save_tiny_depth_anything(tmp_path / "da")
    with pytest.raises(FileNotFoundError, match="depth model"):
        DepthAnythingEstimator(tmp_path / "missing")
    estimator = DepthAnythingEstimator(tmp_path / "da", max_depth=6.0)
    model = tiny("flowdreamer")
    model.set_depth_estimator(estimator)
    out = model.predict(batches[0].frame, batches[0].actions, seed=0, num_inference_steps=1)
    assert torch.allclose(out.next_depth, estimator(out.next_rgb))
    assert "depth_estimator" not in "".join(model.state_dict())  # external weights stay out of checkpoints


def test_minknet_variant_trains_jointly(batches):
    pytest.importorskip("MinkowskiEngine")
    model = tiny("minknet", alpha=0.0)
    assert model.config.backbone == "minkunet34b"
    model.training_step(batches[0])["loss"].backward()
    assert sum(float(p.grad.abs().sum()) for p in model.backbone.parameters() if p.grad is not None) > 0


# ------------------------------------------------------------------ action normalisation, context noise
def test_action_bounds_reach_both_stages_and_round_trip(batches, tmp_path):
    low, high = (-0.05, -0.05), (0.05, 0.05)
    model = tiny("flowdreamer", action_low=low, action_high=high)
    assert model.backbone.config.action_low == low  # the backbone normalises by the same bounds itself
    train_world_model(model, batches[:1], steps=1, lr=1e-3)
    frame, actions = batches[0].frame, batches[0].actions * 0.05
    expected = model.predict(frame, actions, seed=3, num_inference_steps=2)
    model.save_pretrained(tmp_path / "ckpt")
    loaded = WorldModel.from_pretrained(tmp_path / "ckpt")
    assert (loaded.config.action_low, loaded.config.action_high) == (low, high)
    assert all(torch.equal(x, y) for x, y in zip(expected, loaded.predict(frame, actions, seed=3, num_inference_steps=2)))
    # the same weights without bounds, fed the normalised actions, predict the same
    raw = tiny("flowdreamer")
    raw.load_weights(model.state_dict())
    got = raw.predict(frame, model.normalize_actions(actions), seed=3, num_inference_steps=2)
    torch.testing.assert_close(got.next_rgb, expected.next_rgb)
    with pytest.raises(ValueError, match="not in backbone_options"):
        tiny("flowdreamer", backbone_options={"action_low": low, "action_high": high})


def test_action_history_reaches_both_stages_moves_along_a_rollout_and_round_trips(batches, tmp_path):
    model = tiny("flowdreamer", action_history=1)
    assert model.backbone.config.action_history == 1
    generator = torch.Generator().manual_seed(0)
    with_history = [dataclasses.replace(b, past_actions=torch.randn(b.batch_size, 1, 2, generator=generator))
                    for b in batches]
    with pytest.raises(ValueError, match="action_history=1"):
        model.training_step(batches[0])  # no past actions loaded: refused, not silently zero
    train_world_model(model, with_history, steps=2, lr=1e-3)
    frame, actions = batches[0].frame[:2], torch.rand(2, 3, 2, generator=generator) * 2 - 1
    past = torch.rand(2, 1, 2, generator=generator) * 2 - 1
    rollout = model.rollout(frame, actions, seed=0, num_inference_steps=2, past_actions=past)
    # step by step, each step's action moved into the history by hand: the same rollout
    rng, history = torch.Generator().manual_seed(0), past
    for t in range(3):
        step = model.predict(frame, actions[:, t], generator=rng, num_inference_steps=2, past_actions=history)
        assert torch.equal(step.next_rgb, rollout.rgb[:, t]) and torch.equal(step.flow, rollout.flows[:, t])
        frame = RGBDFrame(step.next_rgb, step.next_depth, frame.intrinsics, frame.T_world_camera)
        history = actions[:, t : t + 1]
    frame = batches[0].frame[:2]
    other = model.rollout(frame, actions, seed=0, num_inference_steps=2, past_actions=-past)
    assert not torch.equal(other.flows[:, 0], rollout.flows[:, 0])  # stage 1 sees the history
    assert not torch.equal(model.normalize_actions(actions[:, 0], past), model.normalize_actions(actions[:, 0], -past))
    model.save_pretrained(tmp_path / "ckpt")
    loaded = WorldModel.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.action_history == 1
    assert torch.equal(loaded.rollout(frame, actions, seed=0, num_inference_steps=2, past_actions=past).rgb, rollout.rgb)
    with pytest.raises(ValueError, match="past_actions"):
        model.predict(frame, actions[:, 0], past_actions=past[:, :, :1])
    with pytest.raises(ValueError, match="not in backbone_options"):
        tiny("flowdreamer", backbone_options={"action_history": 1})


def test_checkpoints_without_action_bounds_load_with_raw_actions(batches, tmp_path):
    model = tiny("vanilla")
    model.save_pretrained(tmp_path / "old")
    document = json.loads((tmp_path / "old" / "config.json").read_text())
    del document["config"]["action_low"], document["config"]["action_high"]  # written before the option existed
    (tmp_path / "old" / "config.json").write_text(json.dumps(document))
    loaded = WorldModel.from_pretrained(tmp_path / "old")
    assert loaded.config.action_low is None
    actions = batches[0].actions
    assert loaded.normalize_actions(actions) is actions


def test_context_noise_augmentation_feeds_the_level_and_is_seeded(batches):
    model = tiny("gtflow", generator={"context_noise_max": 0.3, "context_noise_sample": 0.05})
    generator = model.generator
    assert generator.condition_in_channels == 5  # depth, flow and the noise level
    losses = train_world_model(model, batches[:2], steps=2, lr=1e-3)
    assert all(torch.isfinite(torch.tensor(row["loss"])) for row in losses)
    frame, batch = batches[0].frame, batches[0]
    B, C, h = frame.batch_size, generator.latent.channels, SIZE // generator.latent.factor
    noisy, z_t = torch.randn(B, C, h, h), torch.randn(B, C, h, h)
    args = (noisy, torch.full((B,), 500), z_t, frame.depth, batch.flow, batch.actions)
    with torch.no_grad():
        for p in generator.condition.parameters():  # make sure c_t reaches the output at this init
            p.add_(0.1 * torch.randn_like(p))
        clean = generator.denoise(*args, context_level=torch.zeros(B))
        noised = generator.denoise(*args, context_level=torch.full((B,), 0.3))
    assert not torch.allclose(clean, noised)  # the denoiser sees the level
    with pytest.raises(ValueError, match="context_level"):
        generator.denoise(*args)
    first = model.predict(frame, batch.actions, seed=5, flow=batch.flow, num_inference_steps=2)
    again = model.predict(frame, batch.actions, seed=5, flow=batch.flow, num_inference_steps=2)
    assert torch.equal(first.next_rgb, again.next_rgb)
    with pytest.raises(ValueError, match="context_noise_sample"):
        GeneratorConfig(context_noise_max=0.1, context_noise_sample=0.2)


def test_training_step_logs_moving_point_errors(batches):
    losses = tiny("flowdreamer").training_step(batches[0])
    assert losses["zero_flow_epe_moving_mm"] > 1.0  # the box moves centimetres
    assert torch.isfinite(losses["flow_epe_moving_mm"])


@pytest.mark.parametrize("scheduler", ["ddim", "pndm"])
def test_few_step_samplers_start_from_pure_noise(scheduler):
    gen = GeneratorConfig(**GeneratorConfig.PRESETS["tiny"]).build(action_dim=2, use_flow=True)
    for steps in (1, 2, 4):
        sampler = gen.make_scheduler(scheduler)
        sampler.set_timesteps(steps)
        # "leading" spacing would start a 1-step sampler at t = 1: a clean frame asked of pure noise
        assert int(sampler.timesteps[0]) == 999, (steps, sampler.timesteps)
