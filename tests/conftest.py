import os

# MinkowskiEngine's many short OpenMP regions spin-wait between calls: with two
# test workers on two cores that costs 10x. Must be set before torch loads libgomp.
os.environ.setdefault("GOMP_SPINCOUNT", "0")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from pcflow import CameraIntrinsics, RGBDFrame  # noqa: E402
from pcflow.jobs.collect import CollectConfig, collect  # noqa: E402

# make test runs two xdist workers on two cores: one intra-op thread each, or
# every torch call oversubscribes the machine
torch.set_num_threads(1)


def raycast_store(root, episodes: int, steps: int, split_fractions=(0.5, 0.25, 0.25), image_size: int = 32):
    """``root`` with a ray-cast tabletop store (no MuJoCo needed) collected by one worker, seed 0."""
    collect(CollectConfig(out=root, task="raycast-tabletop", episodes=episodes, steps=steps, seed=0, workers=1,
                          image_size=image_size, split_fractions=split_fractions, progress=False))
    return root


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_frame(rng, batch=2, height=24, width=32, invalid=0.15, intrinsics=None) -> RGBDFrame:
    """Random depth in [0.3, 3] m with a fraction of invalid (0) pixels and random colours."""
    intrinsics = intrinsics or CameraIntrinsics(fx=30.0, fy=28.0, cx=15.2, cy=11.7, width=width, height=height)
    depth = rng.uniform(0.3, 3.0, (batch, height, width)).astype(np.float32)
    depth[rng.random(depth.shape) < invalid] = 0.0
    rgb = rng.integers(0, 256, (batch, height, width, 3), dtype=np.uint8)
    return RGBDFrame.from_numpy(rgb, depth, intrinsics)


def random_rigid(rng, scale=1.0) -> torch.Tensor:
    """A random (4, 4) float64 rigid transform."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.normal(size=3) * scale
    return torch.from_numpy(T)


def save_tiny_depth_anything(folder):
    """Write a tiny metric Depth Anything (a 4-layer DINOv2 backbone, random weights) to ``folder``; returns it.

    Skips the test when transformers is missing.
    """
    import pytest

    transformers = pytest.importorskip("transformers")
    backbone = transformers.Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2,
                                         intermediate_size=64, image_size=28, patch_size=14,
                                         out_features=["stage1", "stage2", "stage3", "stage4"],
                                         reshape_hidden_states=False)
    config = transformers.DepthAnythingConfig(backbone_config=backbone, neck_hidden_sizes=[8, 16, 32, 32],
                                              fusion_hidden_size=16, head_hidden_size=8, reassemble_hidden_size=32,
                                              depth_estimation_type="metric", max_depth=6)
    transformers.DepthAnythingForDepthEstimation(config).save_pretrained(folder)
    return folder
