"""pcflow.metrics against independent references (scikit-image, closed forms) and the learned-metric code paths."""

import math

import numpy as np
import pytest
import torch

from pcflow.metrics import FeatureMetricPaths, FeatureMetrics, flow_epe, frechet_distance, pearson_r, psnr, ssim


def fixed_images():
    """A smooth pattern and a noisy, shifted, darkened copy: (2, 3, 40, 48) in [0, 1]."""
    rng = np.random.default_rng(7)
    y, x = np.mgrid[0:40, 0:48] / 48.0
    base = np.stack([np.sin(6 * x) * 0.5 + 0.5, np.cos(4 * y) * 0.5 + 0.5, x * y], 0)
    a = np.stack([base, np.roll(base, 3, axis=2)])
    b = np.clip(0.8 * np.roll(a, 1, axis=3) + rng.normal(0, 0.05, a.shape), 0, 1)
    return torch.from_numpy(a).float(), torch.from_numpy(b).float()


def test_psnr_and_ssim_match_scikit_image():
    skimage = pytest.importorskip("skimage.metrics")
    a, b = fixed_images()
    ours_p, ours_s = psnr(b, a), ssim(b, a)
    for i in range(2):
        x, y = a[i].permute(1, 2, 0).double().numpy(), b[i].permute(1, 2, 0).double().numpy()
        ref_p = skimage.peak_signal_noise_ratio(x, y, data_range=1.0)
        ref_s = skimage.structural_similarity(x, y, data_range=1.0, channel_axis=2, gaussian_weights=True, sigma=1.5,
                                              use_sample_covariance=False)
        assert float(ours_p[i]) == pytest.approx(ref_p, abs=1e-4)
        assert float(ours_s[i]) == pytest.approx(ref_s, abs=1e-5)
    assert 0.2 < float(ours_s.min()) < 0.95  # the pair is neither identical nor unrelated
    assert float(ssim(a, a).min()) == pytest.approx(1.0, abs=1e-6)
    assert math.isinf(float(psnr(a, a)[0]))


def test_psnr_hand_value_and_ssim_errors():
    a = torch.zeros(1, 3, 16, 16)
    assert float(psnr(a + 0.1, a)[0]) == pytest.approx(20.0, abs=1e-4)  # 10 log10(1 / 0.01)
    with pytest.raises(ValueError, match="at least 11x11"):
        ssim(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 8))
    with pytest.raises(ValueError, match="one shape"):
        psnr(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 9))


def test_flow_epe_hand_value():
    pred = torch.zeros(2, 3, 2, 2)
    target = torch.zeros(2, 3, 2, 2)
    target[0, 0] = 3.0
    target[0, 1] = 4.0  # |error| = 5 everywhere in image 0
    valid = torch.ones(2, 1, 2, 2, dtype=torch.bool)
    valid[0, 0, 0, 0] = False
    valid[1] = False
    epe = flow_epe(pred, target, valid)
    assert float(epe[0]) == pytest.approx(5.0)
    assert math.isnan(float(epe[1]))


def test_frechet_distance_and_pearson_closed_forms():
    rng = np.random.default_rng(0)
    a = torch.from_numpy(rng.normal(1.0, 2.0, (20000, 1)))
    b = torch.from_numpy(rng.normal(-1.0, 0.5, (20000, 1)))
    # 1-D Gaussians: (mu_a - mu_b)^2 + (sigma_a - sigma_b)^2 = 4 + 2.25
    assert frechet_distance(a, b) == pytest.approx(6.25, rel=0.02)
    c = torch.from_numpy(rng.normal(size=(500, 8)))
    assert frechet_distance(c, c) == pytest.approx(0.0, abs=1e-6)
    x, y = rng.normal(size=50), rng.normal(size=50)
    y = 0.6 * x + y
    assert pearson_r(torch.from_numpy(x), torch.from_numpy(y)) == pytest.approx(np.corrcoef(x, y)[0, 1], abs=1e-12)


class _TinyLPIPS(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 4, 3)

    def forward(self, x, y):
        return (self.conv(x) - self.conv(y)).square().mean(dim=(1, 2, 3))


class _TinyFeatures(torch.nn.Module):
    def __init__(self, dims: int):
        super().__init__()
        conv = torch.nn.Conv2d if dims == 2 else torch.nn.Conv3d
        self.conv = conv(3, 6, 3, stride=2)

    def forward(self, x):
        return self.conv(x).flatten(2).mean(-1)


@pytest.fixture(scope="module")
def tiny_metric_weights(tmp_path_factory):
    """Tiny random LPIPS/FID/FVD TorchScript files and DINOv2/CLIP transformers folders, saved locally."""
    transformers = pytest.importorskip("transformers")
    root = tmp_path_factory.mktemp("metric_weights")
    torch.manual_seed(0)
    torch.jit.script(_TinyLPIPS()).save(str(root / "lpips.pt"))
    torch.jit.trace(_TinyFeatures(2), torch.rand(2, 3, 32, 32)).save(str(root / "fid.pt"))
    torch.jit.trace(_TinyFeatures(3), torch.rand(2, 3, 4, 32, 32)).save(str(root / "fvd.pt"))
    dino = transformers.Dinov2Config(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32,
                                     patch_size=14, image_size=224)
    transformers.Dinov2Model(dino).save_pretrained(root / "dinov2")
    clip = transformers.CLIPConfig(
        text_config={"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2,
                     "vocab_size": 100, "max_position_embeddings": 16},
        vision_config={"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2,
                       "image_size": 32, "patch_size": 8},
        projection_dim=8)
    transformers.CLIPModel(clip).save_pretrained(root / "clip")
    return FeatureMetricPaths(lpips=root / "lpips.pt", fid=root / "fid.pt", fvd=root / "fvd.pt",
                              dinov2=root / "dinov2", clip=root / "clip", resize_to=32)


def test_feature_metrics_from_local_weights(tiny_metric_weights):
    metrics = FeatureMetrics(tiny_metric_weights)
    torch.manual_seed(1)
    gt = torch.rand(3, 4, 3, 24, 24)
    metrics.update(gt, gt)
    same = metrics.compute()
    assert set(same) == {"lpips", "fid", "fvd", "dinov2", "clip"}
    assert same["lpips"] == pytest.approx(0.0, abs=1e-7) and same["dinov2"] == pytest.approx(0.0, abs=1e-4)
    assert same["clip"] == pytest.approx(1.0, abs=1e-5)
    assert abs(same["fid"]) < 1e-4 and abs(same["fvd"]) < 1e-4
    other = FeatureMetrics(tiny_metric_weights)
    other.update(0.3 * gt.flip(-1), gt)  # darker and mirrored: a different distribution
    different = other.compute()
    assert different["lpips"] > 1e-6 and different["dinov2"] > 1e-3 and different["clip"] < 1.0 - 1e-4
    assert different["fid"] > 1e-4


def test_missing_weights_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="TorchScript"):
        FeatureMetrics(FeatureMetricPaths(lpips=tmp_path / "nope.pt"))
    with pytest.raises(FileNotFoundError, match="never downloads"):
        FeatureMetrics(FeatureMetricPaths(clip=tmp_path / "nope"))
