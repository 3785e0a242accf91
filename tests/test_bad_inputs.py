"""Bad input: a clear error, never a silently wrong answer.

Part one, the geometry core and the MuJoCo camera: one table row per case
(``CASES``): what is built, the exception, a fragment of its message (the
argument, what was wrong, the fix). Then the opt-outs (they let the input
through), and hypothesis properties of the checks.

Part two, files, checkpoints, output folders and the CLI (``FILE_CASES``):
each row corrupts a copy of a tiny store, paper-format episode, checkpoint or
training run in the test's ``tmp_path`` and expects an error naming the file
and the fix; then what the jobs must not overwrite or delete, resume, the CLI's
one-line errors, and hypothesis properties of random corruption.
See docs/reliability.md.
"""

import dataclasses
import inspect
import json
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import tifffile
import torch
from conftest import random_rigid
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pcflow import (
    CameraIntrinsics,
    PointCloud,
    RGBDFrame,
    flow_to_rgb,
    project_points,
    rgb_to_flow,
    rigid_body_flow,
    splat_pixels,
    splat_zbuffer,
    unproject_depth,
)
from pcflow._checks import MAX_MEDIAN_DEPTH_M, RIGID_ATOL, check_rigid, check_transforms
from pcflow.data.paper import PaperFormat, read_paper_episode, write_paper_episode
from pcflow.data.raycast import raycast_episode
from pcflow.data.store import EpisodeStore, EpisodeStoreError
from pcflow.data.synthetic import tabletop_scene
from pcflow.errors import CheckpointError, OutputFolderError, PcflowError
from pcflow.geometry import _kernels
from pcflow.geometry.camera import pixel_rays
from pcflow.geometry.splat import sample_depth
from pcflow.jobs.collect import CollectConfig, collect
from pcflow.jobs.evaluate import EvalConfig, evaluate
from pcflow.locks import LOCK_NAME
from pcflow.models import WorldModel, world_model_config
from pcflow.training.checkpoints import latest_checkpoint, load_checkpoint_model
from pcflow.training.trainer import TrainConfig, train

H, W = 6, 8
CAM = CameraIntrinsics.from_fov(60.0, W, H)
LONG = torch.long


def rgb8():
    return np.zeros((H, W, 3), np.uint8)


def metres(value=1.5):
    return np.full((H, W), value, np.float32)


def frame(rgb=None, depth=None, intrinsics=CAM, T=None, **kwargs):
    """A torch-built frame of 2 samples, with any argument replaced."""
    rgb = torch.full((2, 3, H, W), 0.5) if rgb is None else rgb
    depth = torch.full((2, 1, H, W), 1.5) if depth is None else depth
    return RGBDFrame(rgb, depth, intrinsics, T, **kwargs)


def pose(scale=(1.0, 1.0, 1.0), shear=0.0, dtype=torch.float32):
    """A rigid pose (a rotation about z and a translation) with scale and shear applied to R."""
    T = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(0.3), math.sin(0.3)
    T[:3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    T[:3, :3] = T[:3, :3] @ torch.diag(torch.tensor(scale, dtype=torch.float64))
    T[0, 1] += shear
    T[:3, 3] = torch.tensor([0.1, -0.2, 0.5])
    return T.to(dtype)


def singular():
    T = torch.eye(4)
    T[2, 2] = 0.0
    return T


def flow(poses_t=None, poses_t1=None, **kwargs):
    identity = torch.eye(4)[None]
    return rigid_body_flow(torch.zeros(2, 3), torch.zeros(2, dtype=LONG), identity if poses_t is None else poses_t,
                           identity if poses_t1 is None else poses_t1, **kwargs)


def cloud(**kwargs):
    fields = dict(positions=torch.zeros(3, 3), batch_idx=torch.zeros(3, dtype=LONG), batch_size=1)
    fields.update(kwargs)
    return PointCloud(**fields)


def pixel_cloud(**kwargs):
    return cloud(pixel_idx=torch.tensor([0, 1, 2]), image_size=(H, W), **kwargs)


def sim_camera(**kwargs):
    mujoco = pytest.importorskip("mujoco")  # the rows below skip without MuJoCo
    from pcflow.sim import MujocoRGBDCamera

    xml = '<mujoco><worldbody><geom type="plane" size="1 1 .1"/><camera name="c" pos="0 0 1"/></worldbody></mujoco>'
    return MujocoRGBDCamera(mujoco.MjModel.from_xml_string(xml), "c", width=16, **kwargs)


V = ValueError
CASES = [
    # --- depth: units and ranges (RGBDFrame.from_numpy and the RGBDFrame constructor share one check)
    ("uint16-mm-depth-without-scale", lambda: RGBDFrame.from_numpy(rgb8(), np.full((H, W), 1500, np.uint16), CAM), V,
     "depth is uint16 (max 1500): integer depth is usually millimetres: pass depth_scale=1000"),
    ("int32-depth-without-scale", lambda: RGBDFrame.from_numpy(rgb8(), np.full((H, W), 800, np.int32), CAM), V,
     "depth is int32 (max 800)"),
    ("uint16-depth-scale-1", lambda: RGBDFrame.from_numpy(rgb8(), np.full((H, W), 1500, np.uint16), CAM, depth_scale=1),
     V, "depth looks like millimetres, not metres: its median valid value is 1500 m"),
    ("float-mm-depth", lambda: RGBDFrame.from_numpy(rgb8(), metres(1500.0), CAM), V, "pass depth_scale=1000"),
    ("float-mm-depth-torch", lambda: frame(depth=torch.full((2, 1, H, W), 850.0)), V,
     "depth looks like millimetres"),
    ("float-mm-depth-sparse", lambda: frame(  # one column of valid pixels, which the strided subsample misses
        rgb=torch.zeros(2, 3, 400, 400), depth=torch.zeros(2, 1, 400, 400).index_fill_(-1, torch.tensor([7]), 900.0),
        intrinsics=CameraIntrinsics.from_fov(60.0, 400, 400)), V, "median valid value is 900 m"),
    ("integer-depth-tensor", lambda: frame(depth=torch.full((2, 1, H, W), 1500, dtype=torch.int32)), V,
     "depth is torch.int32 (max 1500): integer depth is usually millimetres: RGBDFrame takes float metres"),
    ("bool-depth-tensor", lambda: frame(depth=torch.ones(2, 1, H, W, dtype=torch.bool)), V,
     "depth must be a floating-point tensor"),
    ("negative-depth", lambda: frame(depth=torch.full((2, 1, H, W), -1.0)), V, "depth must be >= 0 metres"),
    ("nan-depth", lambda: RGBDFrame.from_numpy(rgb8(), np.full((H, W), np.nan, np.float32), CAM), V,
     "depth has 48 NaN/inf pixels; mark invalid pixels with 0 or pass nonfinite_depth='invalid'"),
    ("inf-depth-torch", lambda: frame(depth=torch.full((2, 1, H, W), math.inf)), V, "NaN/inf pixels"),
    ("nonfinite-policy", lambda: frame(nonfinite_depth="zero"), V, "nonfinite_depth must be 'raise' or 'invalid'"),
    ("depth-scale-zero", lambda: RGBDFrame.from_numpy(rgb8(), metres(), CAM, depth_scale=0), V,
     "depth_scale must be > 0"),
    ("depth-scale-nan", lambda: RGBDFrame.from_numpy(rgb8(), metres(), CAM, depth_scale=float("nan")), V,
     "depth_scale must be finite"),
    ("depth-scale-string", lambda: RGBDFrame.from_numpy(rgb8(), metres(), CAM, depth_scale="1000"), V,
     "depth_scale must be a real number"),
    ("depth-string-dtype", lambda: RGBDFrame.from_numpy(rgb8(), np.full((H, W), "1"), CAM), V,
     "depth must be a float or integer array"),
    ("depth-channel-axis", lambda: RGBDFrame.from_numpy(rgb8(), metres()[..., None], CAM), V,
     "drop the channel axis with depth[..., 0]"),
    ("depth-1d", lambda: RGBDFrame.from_numpy(rgb8(), np.ones(5), CAM), V, "depth must have shape (H, W) or (B, H, W)"),
    ("depth-numpy-to-torch-constructor", lambda: RGBDFrame(torch.zeros(1, 3, H, W), np.ones((1, 1, H, W)), CAM), V,
     "depth must be a torch.Tensor, got ndarray: convert it with torch.from_numpy"),
    ("depth-shape-torch", lambda: frame(depth=torch.ones(2, H, W)), V, "depth must have shape (B, 1, H, W)"),
    # --- colours
    ("rgb-0-255-floats", lambda: RGBDFrame.from_numpy(np.full((H, W, 3), 200.0), metres(), CAM), V,
     "rgb must be float colours in [0, 1], got values in [200, 200]: they look like 0..255 colours: divide them by 255, "
     "or pass uint8"),
    ("rgb-0-255-floats-torch", lambda: frame(rgb=torch.full((2, 3, H, W), 255.0)), V, "divide them by 255"),
    ("rgb-minus-1-1", lambda: frame(rgb=torch.full((2, 3, H, W), -0.5)), V, "map them with (rgb + 1) / 2"),
    ("rgb-16-bit-floats", lambda: frame(rgb=torch.full((2, 3, H, W), 4000.0)), V, "divide them by 65535"),
    ("rgb-normalised", lambda: frame(rgb=torch.full((2, 3, H, W), -2.1)), V, "undo any mean/std normalisation"),
    ("rgb-nan", lambda: frame(rgb=torch.full((2, 3, H, W), float("nan"))), V, "rgb has 288 NaN values"),
    ("rgb-uint16-numpy", lambda: RGBDFrame.from_numpy(np.full((H, W, 3), 4000, np.uint16), metres(), CAM), V,
     "rgb must be uint8 or float in [0, 1], got dtype uint16 (max 4000): 16-bit colours: pass rgb / 65535"),
    ("rgb-int32-numpy", lambda: RGBDFrame.from_numpy(np.zeros((H, W, 3), np.int32), metres(), CAM), V,
     "rgb must be uint8 or float"),
    ("rgb-bool-numpy", lambda: RGBDFrame.from_numpy(np.zeros((H, W, 3), bool), metres(), CAM), V,
     "rgb must be uint8 or float, got dtype bool"),
    ("rgb-rgba", lambda: RGBDFrame.from_numpy(np.zeros((H, W, 4), np.uint8), metres(), CAM), V,
     "drop the alpha channel with rgb[..., :3]"),
    ("rgb-channels-first", lambda: RGBDFrame.from_numpy(np.zeros((3, H, W), np.uint8), metres(), CAM), V,
     "channels-first images"),
    ("rgb-uint8-tensor", lambda: frame(rgb=torch.zeros(2, 3, H, W, dtype=torch.uint8)), V,
     "rgb must be a floating-point tensor in [0, 1], got dtype torch.uint8: convert uint8 colours with rgb.float() / 255"),
    ("rgb-batch-mismatch", lambda: frame(rgb=torch.zeros(1, 3, H, W)), V, "rgb must have shape (2, 3, 6, 8)"),
    ("rgb-depth-batch-mismatch-numpy", lambda: RGBDFrame.from_numpy(rgb8(), np.ones((2, H, W), np.float32), CAM), V,
     "depth must hold one (H, W) image per rgb image, of rgb's size: rgb has shape (1, 6, 8, 3) (B, H, W, 3), "
     "depth (2, 6, 8)"),
    ("rgb-depth-size-mismatch-numpy", lambda: RGBDFrame.from_numpy(rgb8(), np.ones((W, H), np.float32), CAM), V,
     "depth must hold one (H, W) image per rgb image"),
    # --- poses entering frames, clouds, flow and the ray-cast renderer
    ("pose-scaled", lambda: frame(T=pose(scale=(1.5, 1.5, 1.5))), V,
     "T_world_camera must be a rigid transform"),
    ("pose-scaled-says-scale", lambda: frame(T=pose(scale=(1.5, 1.5, 1.5))), V, "its R scales by 1.5"),
    ("pose-second-of-batch", lambda: frame(T=torch.stack([pose(), pose(scale=(1.0, 1.0, 0.5))])), V,
     "T_world_camera[1] must be a rigid transform"),
    ("pose-non-uniform-scale", lambda: frame(T=pose(scale=(1.0, 1.2, 1.0))), V, "shear or non-uniform scale"),
    ("pose-shear", lambda: frame(T=pose(shear=0.2)), V, "has shear or non-uniform scale (singular values"),
    ("pose-reflection", lambda: frame(T=pose(scale=(1.0, -1.0, 1.0))), V, "is a reflection (det(R) = -1)"),
    ("pose-singular", lambda: frame(T=singular()), V, "is singular (singular values 1, 1, 0)"),
    ("pose-numpy-opt-out-names-check_rigid", lambda: RGBDFrame.from_numpy(rgb8(), metres(), CAM, pose(shear=0.5).numpy()),
     V, "or pass check_rigid=False"),
    ("pose-nan", lambda: frame(T=torch.full((4, 4), float("nan"))), V, "T_world_camera must be finite, got 16 NaN/inf"),
    ("pose-last-row", lambda: frame(T=torch.ones(4, 4)), V, "T_world_camera must have last row [0, 0, 0, 1]"),
    ("pose-column-major", lambda: frame(T=pose().T.contiguous()), V, "transpose it if it is stored column-major"),
    ("pose-3x3", lambda: frame(T=torch.eye(3)), V, "T_world_camera must have shape (4, 4) or (B, 4, 4)"),
    ("pose-batch", lambda: frame(T=torch.eye(4).repeat(3, 1, 1)), V, "must have batch size 1 or 2"),
    ("pose-integer", lambda: frame(T=torch.eye(4, dtype=torch.int64)), V, "T_world_camera must be a floating-point"),
    ("pose-numpy-in-constructor", lambda: frame(T=np.eye(4)), V, "T_world_camera must be a torch.Tensor"),
    ("cloud-pose-scaled", lambda: cloud(T_world_camera=pose(scale=(2.0, 2.0, 2.0))), V,
     "T_world_camera must be a rigid transform"),
    ("cloud-transform-scaled", lambda: cloud().transform(pose(scale=(1.5, 1.5, 1.5))), V,
     "T must be a rigid transform"),
    ("cloud-transform-last-row", lambda: cloud().transform(torch.ones(4, 4)), V, "last row"),
    ("cloud-transform-per-cloud", lambda: cloud(batch_size=2).transform(torch.eye(4).repeat(3, 1, 1)), V,
     "T must have batch size 1 or 2"),
    ("flow-pose-scaled", lambda: flow(poses_t1=pose(scale=(1.5, 1.5, 1.5))[None]), V,
     "poses_t1[0] must be a rigid transform"),
    ("flow-pose-shear", lambda: flow(poses_t=pose(shear=0.3)[None]), V, "poses_t[0] must be a rigid transform"),
    ("flow-pose-singular", lambda: flow(poses_t=singular()[None]), V, "poses_t[0] must be a rigid transform"),
    ("flow-pose-singular-opt-out", lambda: flow(poses_t=singular()[None], check_rigid=False), V,
     "poses_t[0] must be invertible, but its rotation block is singular"),
    ("flow-camera-scaled", lambda: flow(T_world_camera=pose(scale=(1.1, 1.1, 1.1))), V,
     "T_world_camera must be a rigid transform"),
    ("flow-camera-batch", lambda: flow(T_world_camera=torch.eye(4).repeat(2, 1, 1)), V,
     "T_world_camera must be one (4, 4) pose"),
    ("flow-poses-mismatch", lambda: flow(poses_t1=torch.eye(4).repeat(2, 1, 1)), V,
     "poses_t and poses_t1 must both have shape (N, 4, 4)"),
    ("flow-body-out-of-range", lambda: rigid_body_flow(torch.zeros(2, 3), torch.tensor([0, 1]), torch.eye(4)[None],
                                                       torch.eye(4)[None]), V, "body_id must lie in [0, 1)"),
    ("flow-points-nan", lambda: rigid_body_flow(torch.full((2, 3), float("nan")), torch.zeros(2, dtype=LONG),
                                                torch.eye(4)[None], torch.eye(4)[None]), V, "points must be finite"),
    ("flow-points-integer", lambda: rigid_body_flow(torch.zeros(2, 3, dtype=LONG), torch.zeros(2, dtype=LONG),
                                                    torch.eye(4)[None], torch.eye(4)[None]), V,
     "points must be a floating-point tensor"),
    ("mesh-scene-pose-scaled", lambda: tabletop_scene(num_objects=1)[0].render(
        torch.stack([torch.eye(4), pose(scale=(2.0, 2.0, 2.0))]), CAM, torch.eye(4)), V, "poses[1] must be a rigid"),
    ("mesh-scene-camera-scaled", lambda: tabletop_scene(num_objects=1)[0].render(
        torch.eye(4).repeat(2, 1, 1), CAM, pose(scale=(0.5, 0.5, 0.5))), V, "T_world_camera must be a rigid"),
    # --- intrinsics
    ("from-fov-height-0", lambda: CameraIntrinsics.from_fov(60.0, 8, 0), V, "height must be an integer >= 1, got 0"),
    ("from-fov-width-0", lambda: CameraIntrinsics.from_fov(60.0, 0, 8), V, "width must be an integer >= 1, got 0"),
    ("from-fov-width-float", lambda: CameraIntrinsics.from_fov(60.0, 8.5, 8), V, "width must be an integer"),
    ("from-fov-nan", lambda: CameraIntrinsics.from_fov(float("nan"), 8, 8), V, "fovy_deg must be finite"),
    ("from-fov-string", lambda: CameraIntrinsics.from_fov("60", 8, 8), V, "fovy_deg must be a real number"),
    ("from-fov-radians", lambda: CameraIntrinsics.from_fov(0.0, 8, 8), V, "fovy_deg must lie in (0, 180) degrees"),
    ("from-fov-180", lambda: CameraIntrinsics.from_fov(180.0, 8, 8), V, "fovy_deg must lie in (0, 180)"),
    ("negative-focal", lambda: CameraIntrinsics(-50.0, 50.0, 3.5, 2.5, W, H), V,
     "CameraIntrinsics.fx must be > 0, got -50.0 (a negative focal length usually means another axis convention"),
    ("zero-focal-fy", lambda: CameraIntrinsics(50.0, 0.0, 3.5, 2.5, W, H), V, "CameraIntrinsics.fy must be > 0"),
    ("nan-principal-point", lambda: CameraIntrinsics(50.0, 50.0, 3.5, float("nan"), W, H), V,
     "CameraIntrinsics.cy must be finite"),
    ("inf-focal", lambda: CameraIntrinsics(math.inf, 50.0, 3.5, 2.5, W, H), V, "CameraIntrinsics.fx must be finite"),
    ("string-focal", lambda: CameraIntrinsics("50", 50.0, 3.5, 2.5, W, H), V, "CameraIntrinsics.fx must be a real number"),
    ("bool-focal", lambda: CameraIntrinsics(True, 50.0, 3.5, 2.5, W, H), V, "CameraIntrinsics.fx must be a real number"),
    ("zero-width", lambda: CameraIntrinsics(50.0, 50.0, 3.5, 2.5, 0, H), V, "CameraIntrinsics.width must be an integer >= 1"),
    ("from-matrix-principal-point-outside", lambda: CameraIntrinsics.from_matrix(
        [[500.0, 0, 320], [0, 500, 240], [0, 0, 1]], 320, 240), V,
     "K's principal point (cx, cy) = (320, 240) lies outside the 320x240 image"),
    ("from-matrix-nan", lambda: CameraIntrinsics.from_matrix([[math.nan, 0, 3], [0, 5, 2], [0, 0, 1]], W, H), V,
     "K must be finite"),
    ("from-matrix-skew", lambda: CameraIntrinsics.from_matrix([[5.0, 1, 3], [0, 5, 2], [0, 0, 1]], W, H), V,
     "K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]"),
    ("from-matrix-shape", lambda: CameraIntrinsics.from_matrix(np.eye(4), W, H), V, "K must have shape (3, 3)"),
    ("from-matrix-height-0", lambda: CameraIntrinsics.from_matrix([[5.0, 0, 3], [0, 5, 2], [0, 0, 1]], W, 0), V,
     "height must be an integer >= 1, got 0"),
    ("from-matrix-negative-focal", lambda: CameraIntrinsics.from_matrix([[-5.0, 0, 3], [0, 5, 2], [0, 0, 1]], W, H), V,
     "CameraIntrinsics.fx must be > 0"),
    ("resize-zero", lambda: CAM.resize(0, 4), V, "resize width must be an integer >= 1"),
    ("crop-outside", lambda: CAM.crop(left=4, top=0, width=8, height=6), V, "exceeds the 8x6 image"),
    ("crop-negative", lambda: CAM.crop(left=-1, top=0, width=4, height=4), V, "crop left must be an integer >= 0"),
    ("frame-intrinsics-size", lambda: frame(intrinsics=CameraIntrinsics.from_fov(60.0, 16, 12)), V,
     "intrinsics are for 16x12 images (width x height) but the frame is 8x6"),
    ("frame-intrinsics-count", lambda: frame(intrinsics=(CAM,) * 3), V, "intrinsics must be one CameraIntrinsics or 2"),
    ("frame-intrinsics-K-tensor", lambda: frame(intrinsics=CAM.K), V,
     "intrinsics must be a CameraIntrinsics or a non-empty sequence of them, got a tensor of shape (3, 3) "
     "(build one from a K matrix with CameraIntrinsics.from_matrix"),
    ("frame-intrinsics-empty", lambda: frame(intrinsics=()), V, "a non-empty sequence"),
    ("unproject-integer-depth", lambda: unproject_depth(torch.ones(H, W, dtype=LONG), CAM), V,
     "depth must be a floating-point tensor of metres, got dtype torch.int64"),
    ("unproject-size", lambda: unproject_depth(torch.ones(W, H), CAM), V, "depth must end in (6, 8)"),
    ("unproject-numpy", lambda: unproject_depth(np.ones((H, W)), CAM), V, "depth must be a torch.Tensor"),
    ("unproject-not-a-camera", lambda: unproject_depth(torch.ones(H, W), CAM.K), V, "intrinsics must be a CameraIntrinsics"),
    ("rays-integer-dtype", lambda: pixel_rays(CAM, dtype=torch.int64), V, "dtype must be a floating-point torch dtype"),
    ("project-integer-points", lambda: project_points(torch.ones(2, 3, dtype=LONG), CAM.K), V,
     "points must be a floating-point tensor"),
    ("project-K-shape", lambda: project_points(torch.ones(2, 3), torch.eye(4)), V, "K must have shape (3, 3)"),
    ("project-points-shape", lambda: project_points(torch.ones(2, 2), CAM.K), V, "points must have shape (..., 3)"),
    # --- point clouds
    ("cloud-positions-shape", lambda: cloud(positions=torch.zeros(3, 2)), V, "positions must have shape (P, 3)"),
    ("cloud-positions-nan", lambda: cloud(positions=torch.full((3, 3), float("nan"))), V, "positions must be finite"),
    ("cloud-positions-integer", lambda: cloud(positions=torch.zeros(3, 3, dtype=LONG)), V,
     "positions must be a floating-point tensor"),
    ("cloud-batch-unsorted", lambda: cloud(batch_idx=torch.tensor([0, 1, 0]), batch_size=2), V,
     "batch_idx must be non-decreasing"),
    ("cloud-batch-out-of-range", lambda: cloud(batch_idx=torch.tensor([0, 0, 1])), V, "batch_idx must lie in [0, 1)"),
    ("cloud-batch-negative", lambda: cloud(batch_idx=torch.tensor([-1, 0, 0])), V, "batch_idx must lie in [0, 1)"),
    ("cloud-batch-int32", lambda: cloud(batch_idx=torch.zeros(3, dtype=torch.int32)), V, "batch_idx must have dtype"),
    ("cloud-batch-size-0", lambda: cloud(batch_size=0), V, "batch_size must be an integer >= 1"),
    ("cloud-pixel-out-of-range", lambda: cloud(pixel_idx=torch.tensor([0, 1, H * W]), image_size=(H, W)), V,
     "pixel_idx must lie in [0, 48) (row-major v * W + u of a 6x8 image), got range [0, 48]"),
    ("cloud-pixel-without-size", lambda: cloud(pixel_idx=torch.tensor([0, 1, 2])), V, "image_size (H, W) is required"),
    ("cloud-image-size-zero", lambda: cloud(image_size=(0, W)), V, "image_size height must be an integer >= 1"),
    ("cloud-image-size-scalar", lambda: cloud(image_size=48), V, "image_size must be a (height, width) pair"),
    ("cloud-attribute-rows", lambda: cloud(attributes={"flow": torch.zeros(2, 3)}), V,
     "attribute 'flow' must be a tensor with 3 rows"),
    ("cloud-intrinsics-size", lambda: pixel_cloud(intrinsics=CameraIntrinsics.from_fov(60.0, H, W)), V,
     "intrinsics are for 6x8 images (width x height) but image_size is 8x6"),
    ("cloud-intrinsics-type", lambda: cloud(intrinsics="camera"), V, "intrinsics must be a CameraIntrinsics"),
    ("cloud-empty-voxelize", lambda: cloud(positions=torch.zeros(0, 3), batch_idx=torch.zeros(0, dtype=LONG)).voxelize(
        0.1), V, "cannot voxelize an empty point cloud"),
    ("cloud-voxel-size-zero", lambda: cloud().voxelize(0.0), V, "voxel_size must be a positive finite number"),
    ("cloud-from-list-empty", lambda: PointCloud.from_list([]), V, "positions must hold at least one cloud"),
    ("cloud-from-list-tensor", lambda: PointCloud.from_list(torch.zeros(2, 5, 3)), V, "PointCloud.from_padded takes"),
    ("cloud-from-list-numpy", lambda: PointCloud.from_list([np.zeros((2, 3))]), V, "positions[0] must be a torch.Tensor"),
    ("cloud-from-list-lengths", lambda: PointCloud.from_list([torch.zeros(2, 3)], flow=[torch.zeros(3, 3)]), V,
     "attribute 'flow' must have the same per-cloud lengths"),
    ("cloud-from-padded-mask", lambda: PointCloud.from_padded(torch.zeros(2, 4, 3), torch.ones(2, 4)), V,
     "mask must have dtype"),
    ("cloud-index", lambda: cloud()[1], IndexError, "cloud index 1 out of range for batch size 1"),
    ("cloud-splat-without-pixels", lambda: cloud().splat("positions"), V, "splat needs pixel_idx"),
    ("cloud-missing-attribute", lambda: cloud().attribute("flow"), KeyError, "no attribute 'flow'"),
    ("cloud-offset-nan", lambda: cloud().offset(torch.full((3, 3), float("nan"))), V, "positions must be finite"),
    ("cloud-offset-rows", lambda: cloud().offset(torch.zeros(2, 3)), V, "values must have 3 rows"),
    ("cloud-to-world-without-pose", lambda: cloud().to_world(), V, "this cloud has no T_world_camera"),
    ("cloud-render-without-camera", lambda: cloud().render_depth(), V, "render_depth needs intrinsics"),
    ("cloud-devices", lambda: cloud(batch_idx=torch.zeros(3, dtype=LONG, device="meta")), V, "batch_idx is on meta"),
    # --- splatting and the numba kernels
    ("kernel-float16-values", lambda: _kernels.splat_pixels(torch.zeros(3, 2, dtype=torch.float16),
                                                            torch.zeros(3, dtype=LONG), torch.arange(3), 1, H, W, 0.0), V,
     "values must have dtype in (torch.float32, torch.float64"),
    ("kernel-float16-depth", lambda: _kernels.unproject_valid(torch.ones(1, 1, H, W, dtype=torch.float16),
                                                              pixel_rays(CAM, dtype=torch.float16), None), V,
     "depth must have dtype in (torch.float32, torch.float64) for the numba kernels, got torch.float16"),
    ("kernel-bfloat16-rgb", lambda: _kernels.unproject_valid(torch.ones(1, 1, H, W), pixel_rays(CAM),
                                                             torch.ones(1, 3, H, W, dtype=torch.bfloat16)), V,
     "rgb must have dtype in (torch.float32, torch.float64)"),
    ("kernel-rays-dtype", lambda: _kernels.unproject_valid(torch.ones(1, 1, H, W), pixel_rays(CAM, dtype=torch.float64),
                                                           None), V, "rays must have dtype in (torch.float32)"),
    ("kernel-autograd", lambda: _kernels.splat_pixels(torch.zeros(3, 2, requires_grad=True), torch.zeros(3, dtype=LONG),
                                                      torch.arange(3), 1, H, W, 0.0), V, "without autograd"),
    ("splat-pixels-out-of-range", lambda: splat_pixels(torch.zeros(3, 2), torch.zeros(3, dtype=LONG),
                                                       torch.tensor([0, 1, 99]), 1, H, W), V, "out of range"),
    ("splat-pixels-batch-out-of-range", lambda: splat_pixels(torch.zeros(3, 2), torch.tensor([0, 0, 2]),
                                                             torch.arange(3), 2, H, W), V, "out of range"),
    ("splat-pixels-height-0", lambda: splat_pixels(torch.zeros(3, 2), torch.zeros(3, dtype=LONG), torch.arange(3), 1,
                                                   0, W), V, "height and width must be > 0"),
    ("splat-pixels-width-float", lambda: splat_pixels(torch.zeros(3, 2), torch.zeros(3, dtype=LONG), torch.arange(3), 1,
                                                      H, 8.0), V, "height and width must be > 0 integers, got 6x8.0"),
    ("splat-pixels-batch-size-0", lambda: splat_pixels(torch.zeros(3, 2), torch.zeros(3, dtype=LONG), torch.arange(3), 0,
                                                       H, W), V, "batch_size must be an integer >= 1, got 0"),
    ("splat-pixels-values-1d", lambda: splat_pixels(torch.zeros(3), torch.zeros(3, dtype=LONG), torch.arange(3), 1,
                                                    H, W), V, "values must have shape (P, C)"),
    ("splat-zbuffer-batch", lambda: splat_zbuffer(torch.ones(2, 3), torch.ones(2, 1), torch.tensor([0, -1]), 1, CAM), V,
     "batch_idx must lie in [0, 1)"),
    ("splat-zbuffer-no-camera", lambda: splat_zbuffer(torch.ones(2, 3), torch.ones(2, 1), torch.zeros(2, dtype=LONG), 1,
                                                      ()), V, "non-empty"),
    ("splat-zbuffer-K-instead", lambda: splat_zbuffer(torch.ones(2, 3), torch.ones(2, 1), torch.zeros(2, dtype=LONG), 1,
                                                      CAM.K), V, "CameraIntrinsics.from_matrix"),
    ("splat-zbuffer-camera-count", lambda: splat_zbuffer(torch.ones(2, 3), torch.ones(2, 1), torch.zeros(2, dtype=LONG),
                                                         1, (CAM, CAM)), V, "intrinsics must be one CameraIntrinsics or 1"),
    ("splat-zbuffer-mixed-sizes", lambda: splat_zbuffer(torch.ones(2, 3), torch.ones(2, 1), torch.tensor([0, 1]), 2,
                                                        (CAM, CAM.resize(4, 3))), V, "intrinsics are for 4x3 images"),
    ("splat-zbuffer-rows", lambda: splat_zbuffer(torch.ones(2, 3), torch.ones(3, 1), torch.zeros(3, dtype=LONG), 1, CAM),
     V, "values must have 2 rows"),
    ("splat-zbuffer-devices", lambda: splat_zbuffer(torch.ones(2, 3, device="meta"), torch.ones(2, 1),
                                                    torch.zeros(2, dtype=LONG), 1, CAM), V, "points are on meta"),
    ("sample-depth-batch", lambda: sample_depth(torch.ones(1, 1, 4, 4), torch.ones(2, 2), torch.tensor([0, 1])), V,
     "batch_idx must lie in [0, 1)"),
    ("sample-depth-max-gap", lambda: sample_depth(torch.ones(1, 1, 4, 4), torch.ones(2, 2), torch.zeros(2, dtype=LONG),
                                                  max_gap=-0.01), V, "max_gap must be >= 0 metres"),
    ("sample-depth-max-gap-nan", lambda: sample_depth(torch.ones(1, 1, 4, 4), torch.ones(2, 2), torch.zeros(2, dtype=LONG),
                                                      max_gap=float("nan")), V, "max_gap must be finite"),
    # --- flow colours
    ("flow-rgb-magnitude-nan", lambda: flow_to_rgb(torch.zeros(1, 3), max_magnitude=float("nan"), channel_dim=-1), V,
     "max_magnitude must be finite"),
    ("flow-rgb-magnitude-negative", lambda: flow_to_rgb(torch.zeros(1, 3), max_magnitude=-1.0, channel_dim=-1), V,
     "max_magnitude must be >= 0"),
    ("flow-rgb-channel-dim", lambda: flow_to_rgb(torch.zeros(2, 3), channel_dim=2), V, "3 components on dim 2"),
    ("flow-rgb-numpy", lambda: flow_to_rgb(np.zeros((1, 3)), channel_dim=-1), V, "flow must be a torch.Tensor"),
    ("rgb-flow-magnitude-nan", lambda: rgb_to_flow(torch.zeros(1, 3), float("nan")), V, "max_magnitude must be finite"),
    # --- the MuJoCo camera's geom filter (skipped without MuJoCo)
    ("sim-geom-group-7", lambda: sim_camera(geom_groups=(0, 7)), V, "geom_groups must hold group numbers in [0, 6)"),
    ("sim-geom-groups-empty", lambda: sim_camera(geom_groups=()), V, "geom_groups must name at least one group"),
    ("sim-geom-groups-string", lambda: sim_camera(geom_groups="01"), V, "geom_groups must be a collection"),
    ("sim-geom-group-negative", lambda: sim_camera(geom_groups=(-1,)), V, "geom_groups entry must be an integer >= 0"),
    ("sim-alpha-above-1", lambda: sim_camera(hide_alpha_below=1.5), V, "hide_alpha_below must lie in (0, 1]"),
    ("sim-alpha-zero", lambda: sim_camera(hide_alpha_below=0.0), V, "hide_alpha_below must lie in (0, 1]"),
    ("sim-alpha-string", lambda: sim_camera(hide_alpha_below="0.5"), V, "hide_alpha_below must be a real number"),
    ("sim-width-0", lambda: sim_camera(height=0), V, "height must be an integer >= 1"),
]


@pytest.mark.parametrize("build, error, fragment", [case[1:] for case in CASES], ids=[case[0] for case in CASES])
def test_bad_input_raises_a_clear_error(build, error, fragment):
    with pytest.raises(error) as raised:
        build()
    assert fragment in str(raised.value), f"{fragment!r} not in {str(raised.value)!r}"


def test_case_ids_are_unique():
    ids = [case[0] for case in CASES]
    assert len(ids) == len(set(ids))


# ---------------------------------------------------------------- opt-outs
def test_opt_outs_let_intended_input_through():
    far = RGBDFrame.from_numpy(rgb8(), metres(150.0), CAM, check_depth_range=False)  # a far outdoor scene
    assert not far.check_depth_range and far[0].check_depth_range is False and far.to("cpu").check_depth_range is False
    assert torch.allclose(far.to_points().positions[:, 2], torch.tensor(150.0))
    mm = RGBDFrame.from_numpy(rgb8(), np.full((H, W), 1500, np.uint16), CAM, depth_scale=1000)
    assert torch.allclose(mm.depth, torch.tensor(1.5))
    whole_metres = RGBDFrame.from_numpy(rgb8(), np.full((H, W), 3, np.uint8), CAM, depth_scale=1)
    assert torch.equal(whole_metres.depth, torch.full((1, 1, H, W), 3.0))
    # a similarity transform, on purpose: kept through indexing, to_points, replace and to_world
    similarity = pose(scale=(2.0, 2.0, 2.0))
    scaled = frame(T=similarity, check_rigid=False)
    points = scaled[1:].to_points()
    assert points.check_rigid is False
    world = points.offset(torch.zeros(points.num_points, 3)).to_world()
    expected = points.positions @ similarity[:3, :3].T + similarity[:3, 3]
    assert torch.allclose(world.positions, expected)
    assert torch.allclose(cloud().transform(similarity, check_rigid=False).positions, similarity[:3, 3].expand(3, 3))
    f = flow(poses_t1=similarity[None], check_rigid=False)
    assert torch.allclose(f, similarity[:3, 3].expand(2, 3))


def test_float16_frames_take_the_torch_path():
    """numba has no float16: frames of half (and bfloat16) precision unproject and splat through the torch twins."""
    rng = np.random.default_rng(0)
    depth = torch.from_numpy(rng.uniform(0.5, 2.0, (2, 1, H, W)).astype(np.float32))
    depth[depth < 0.8] = 0
    rgb = torch.from_numpy(rng.uniform(0, 1, (2, 3, H, W)).astype(np.float32))
    reference = frame(rgb=rgb, depth=depth).to_points()
    for dtype in (torch.float16, torch.bfloat16):
        half = frame(rgb=rgb.to(dtype), depth=depth.to(dtype)).to_points()
        assert half.positions.dtype == dtype and torch.equal(half.pixel_idx, reference.pixel_idx)
        assert torch.allclose(half.positions.float(), reference.positions, rtol=3e-2, atol=3e-2)
        image, mask = half.splat("colors")
        assert image.dtype == dtype and torch.equal(mask, frame(rgb=rgb, depth=depth).valid_mask)


def test_existing_pose_sources_pass_the_rigidity_check(rng):
    from pcflow.data.synthetic import look_at

    check_rigid("look_at", look_at((0.3, -0.6, 0.7), (0.0, 0.0, 0.0)))
    check_rigid("float64 -> float32", torch.stack([random_rigid(rng) for _ in range(50)]).float())
    scene, poses = tabletop_scene(seed=1, num_objects=4)
    check_rigid("tabletop poses", poses)


# ---------------------------------------------------------------- properties
unit = st.floats(-1.0, 1.0, allow_nan=False)
quaternions = st.tuples(unit, unit, unit, unit).filter(lambda q: sum(x * x for x in q) > 1e-2)


def rotation(q) -> torch.Tensor:
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return torch.tensor([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ], dtype=torch.float64)


def homogeneous(R: torch.Tensor, t) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = R, torch.tensor(t, dtype=torch.float64)
    return T


translations = st.tuples(*[st.floats(-100.0, 100.0, allow_nan=False)] * 3)


@settings(max_examples=60, deadline=None)
@given(q=quaternions, t=translations, dtype=st.sampled_from([torch.float32, torch.float64]))
def test_random_rigid_transforms_pass(q, t, dtype):
    T = homogeneous(rotation(q), t).to(dtype)
    check_transforms("T", T)
    check_transforms("T", torch.stack([T, T.inverse()]), batch_size=2)


@settings(max_examples=60, deadline=None)
@given(q=quaternions, t=translations, axis=st.integers(0, 2),
       scale=st.one_of(st.floats(0.01, 1.0 - RIGID_ATOL * 1.0001), st.floats(1.0 + RIGID_ATOL * 1.0001, 100.0)))
def test_random_scaled_transforms_fail(q, t, axis, scale):
    """|scale - 1| > tolerance on any axis (uniform or not) is refused, whatever the rotation."""
    S = torch.ones(3, dtype=torch.float64)
    S[axis] = scale
    for R in (rotation(q) @ torch.diag(S), rotation(q) * scale):
        with pytest.raises(ValueError, match="must be a rigid transform"):
            check_transforms("T", homogeneous(R, t))


@settings(max_examples=60, deadline=None)
@given(q=quaternions, t=translations, ij=st.sampled_from([(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]),
       shear=st.one_of(st.floats(-10.0, -RIGID_ATOL * 1.0001), st.floats(RIGID_ATOL * 1.0001, 10.0)))
def test_random_sheared_transforms_fail(q, t, ij, shear):
    K = torch.eye(3, dtype=torch.float64)
    K[ij] = shear
    with pytest.raises(ValueError, match="shear or non-uniform scale"):
        check_transforms("T", homogeneous(rotation(q) @ K, t))
    check_transforms("T", homogeneous(rotation(q) @ K, t), rigid=False)  # the opt-out takes it


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), batch=st.integers(1, 3), height=st.integers(1, 12), width=st.integers(1, 12),
       invalid=st.floats(0.0, 1.0), max_depth=st.floats(0.05, MAX_MEDIAN_DEPTH_M), uint8=st.booleans())
def test_random_valid_frames_round_trip(seed, batch, height, width, invalid, max_depth, uint8):
    """Valid depth/rgb in the accepted ranges is accepted, and gives one point per valid pixel, at its depth."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.0, max_depth, (batch, height, width)).astype(np.float32)
    depth[rng.random(depth.shape) < invalid] = 0.0
    rgb = (rng.integers(0, 256, (batch, height, width, 3), dtype=np.uint8) if uint8
           else rng.uniform(0.0, 1.0, (batch, height, width, 3)))
    poses = np.stack([homogeneous(rotation(rng.normal(size=4)), rng.normal(size=3)).numpy() for _ in range(batch)])
    frame = RGBDFrame.from_numpy(rgb, depth, CameraIntrinsics.from_fov(55.0, width, height), poses)
    cloud = frame.to_points()
    assert cloud.num_points == int((depth > 0).sum())
    assert cloud.num_points_per_cloud().tolist() == (depth > 0).reshape(batch, -1).sum(1).tolist()
    assert torch.equal(cloud.positions[:, 2], torch.from_numpy(depth[depth > 0]))
    assert torch.isfinite(cloud.to_world().positions).all()


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), low=st.integers(21, 400), spread=st.integers(1, 5000))
def test_random_millimetre_depth_is_refused(seed, low, spread):
    """uint16 depth is refused without depth_scale; with depth_scale=1 (metres) it is refused as millimetres
    once its median exceeds the limit; depth_scale=1000 takes it."""
    rng = np.random.default_rng(seed)
    depth = rng.integers(low, low + spread, (4, 5)).astype(np.uint16)
    with pytest.raises(ValueError, match="integer depth is usually millimetres: pass depth_scale=1000"):
        RGBDFrame.from_numpy(np.zeros((4, 5, 3), np.uint8), depth, CameraIntrinsics.from_fov(50.0, 5, 4))
    with pytest.raises(ValueError, match="looks like millimetres"):
        RGBDFrame.from_numpy(np.zeros((4, 5, 3), np.uint8), depth, CameraIntrinsics.from_fov(50.0, 5, 4), depth_scale=1)
    metric = RGBDFrame.from_numpy(np.zeros((4, 5, 3), np.uint8), depth, CameraIntrinsics.from_fov(50.0, 5, 4),
                                  depth_scale=1000)
    assert torch.allclose(metric.depth[0, 0], torch.from_numpy(depth.astype(np.float32) / 1000))


# ======================================================================================================
# Part two: files, checkpoints, output folders and the CLI (docs/reliability.md, "Files and checkpoints")
# ======================================================================================================
TASK = "raycast-tabletop"
FRACTIONS = (0.5, 0.25, 0.25)  # 4 episodes: train 000000 and 000003, val 000001, test 000002
EP = ("train", "000000")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """What the rows corrupt, made once (each row works on a copy in its own tmp_path): a ray-cast store of
    4 episodes x 3 steps at 16x16, one episode for paper-format folders, a tiny world model, a 2-step run."""
    root = tmp_path_factory.mktemp("files")
    store = root / "store"
    collect(CollectConfig(out=store, task=TASK, episodes=4, steps=3, seed=0, workers=1, image_size=16,
                          split_fractions=FRACTIONS, progress=False))
    model = WorldModel(world_model_config("flowdreamer", size="tiny", action_dim=2))
    model.save_pretrained(root / "model")
    WorldModel(world_model_config("vanilla", size="tiny", action_dim=2)).save_pretrained(root / "vanilla")
    run = root / "run"
    train(run_config(store, run))
    return SimpleNamespace(store=store, episode=raycast_episode(seed=1, num_steps=3, image_size=16),
                           model=root / "model", vanilla=root / "vanilla", run=run)


def run_config(data, out, **overrides) -> TrainConfig:
    options = dict(data=data, out=out, size="tiny", steps=2, batch_size=2, checkpoint_every=1, progress=False,
                   tensorboard=False, threads=1)
    options.update(overrides)
    return TrainConfig(**options)


def copy(source: Path, tmp: Path, name: str) -> Path:
    shutil.copytree(source, tmp / name)
    return tmp / name


def edit_json(path: Path, edit) -> Path:
    document = json.loads(path.read_text())
    edit(document)
    path.write_text(json.dumps(document))
    return path


def truncate(path: Path, fraction: float = 0.5) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * fraction)])
    return path


def flip_last_byte(path: Path) -> Path:
    """Change one byte of a safetensors file's tensor data (its end), leaving the header whole."""
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x5A
    path.write_bytes(bytes(data))
    return path


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` with its bytes: what a refused job must leave as it was (all but the writer
    lock's record of its last holder, which a job refused after locking rewrites)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != LOCK_NAME}


# --- paper format
def paper(f, tmp, **changes) -> Path:
    """A paper-format episode folder ``tmp/paper/train/ep`` (lossless video) of the fixture's episode."""
    episode = dataclasses.replace(f.episode, **changes) if changes else f.episode
    return write_paper_episode(tmp / "paper" / "train" / "ep", episode, video="lossless")


def paper_with_tiff(f, tmp, name: str, array: np.ndarray) -> Path:
    folder = paper(f, tmp)
    tifffile.imwrite(folder / name, array, photometric="minisblack")
    return folder


def paper_with_annotation(f, tmp, edit) -> Path:
    folder = paper(f, tmp)
    edit_json(folder / "annotation.json", edit)
    return folder


def scaled_poses(document):
    document["camera_poses"] = (2 * np.asarray(document["camera_poses"])).tolist()
    document["camera_poses"][3][3] = 1.0  # one (static) pose: R scaled by 2, last row kept


def depth_with_a_negative(f):
    depth = f.episode.depth.copy()
    depth[1, 0, 0] = -0.5
    return depth


def read_window(folder: Path):
    """Read through PaperFormat, as the datasets do."""
    return PaperFormat(folder.parent.parent).read_window("train", folder.name, 0, 1)


# --- the episode store
def episode_dir(root: Path) -> Path:
    return root / EP[0] / EP[1]


def store_with(f, tmp, change) -> Path:
    """A copy of the fixture's store with ``change(episode folder)`` applied to episode train/000000."""
    root = copy(f.store, tmp, "store")
    change(episode_dir(root))
    return root


def read_store_episode(root: Path):
    return EpisodeStore(root).read_episode(*EP)


def write_array(folder: Path, name: str, change) -> None:
    import zarr

    array = zarr.open_array(str(folder / name), mode="r+")
    array[...] = change(array[...])


def nan_actions(actions):
    actions[1] = np.nan
    return actions


def scaled_first_pose(poses):
    poses[0, :3, :3] *= 2
    return poses


def attrs(edit):
    return lambda folder: edit_json(folder / "zarr.json", lambda doc: edit(doc["attributes"]))


def collect_again(root, **overrides):
    options = dict(steps=3, seed=0, workers=1, image_size=16, split_fractions=FRACTIONS, progress=False)
    options.update(overrides)
    return collect(CollectConfig(out=root, task=TASK, episodes=4, **options))


# --- checkpoints and runs
def model_with_config(f, tmp, edit):
    folder = copy(f.model, tmp, "model")
    edit_json(folder / "config.json", edit)
    return WorldModel.from_pretrained(folder)


def model_with_weights(f, tmp, change):
    folder = copy(f.model, tmp, "model")
    change(folder / "model.safetensors")
    return WorldModel.from_pretrained(folder)


def resume_with(f, tmp, change, **overrides):
    """Resume a copy of the fixture's 2-step run to 3 steps after ``change(run folder)``."""
    run = copy(f.run, tmp, "run")
    change(run)
    return train(run_config(f.store, run, **{"steps": 3, **overrides}))


def in_latest(name: str, change):
    return lambda run: change(latest_checkpoint(run) / name)


def every_checkpoint(change):
    def apply(run):
        for step in (run / "checkpoints").glob("step_*"):
            change(step)
    return apply


def train_into(f, tmp, prepare, **overrides):
    """Train into ``tmp/out`` after ``prepare(tmp/out)``."""
    out = tmp / "out"
    prepare(out)
    return train(run_config(f.store, out, **overrides))


def a_file(path: Path) -> None:
    path.write_text("mine")


def a_folder_with(name: str, text: str = "mine"):
    def make(out: Path) -> None:
        out.mkdir(parents=True, exist_ok=True)
        (out / name).write_text(text)
    return make


def evaluate_into(f, tmp, prepare):
    out = tmp / "report"
    prepare(out)
    return evaluate(EvalConfig(ckpt=f.run, data=f.store, out=out, window=1, max_windows=1, batch_size=1,
                               num_inference_steps=1, gifs=0))


def pickle_that_writes(marker: Path) -> bytes:
    """A pickle whose loading would create ``marker``: what must never happen to a file pcflow reads."""
    import io
    import pickle

    class Payload:
        def __reduce__(self):
            return (Path.write_text, (marker, "unpickled"))

    buffer = io.BytesIO()
    pickle.dump(Payload(), buffer)
    return buffer.getvalue()


S, C, O = EpisodeStoreError, CheckpointError, OutputFolderError
FILE_CASES = [
    # --- paper format: depth.tiff units (float depth is metres; the note is tested below)
    ("paper-float-mm-depth", lambda f, t: read_paper_episode(paper_with_tiff(f, t, "depth.tiff", f.episode.depth * 1000)),
     S, "train/ep/depth.tiff holds float32 depth whose median valid value is"),
    ("paper-float-mm-depth-fix", lambda f, t: read_paper_episode(paper_with_tiff(f, t, "depth.tiff", f.episode.depth * 1000)),
     S, "this looks like millimetres (more than 20 m): store uint16 millimetres (the format; pcflow.data.paper.depth_to_mm)"),
    ("paper-float-negative-depth", lambda f, t: read_paper_episode(paper_with_tiff(f, t, "depth.tiff", depth_with_a_negative(f))),
     S, "depth.tiff has negative depth (minimum -0.5) in frames 0..3: float depth is metres >= 0"),
    ("paper-int32-depth", lambda f, t: read_paper_episode(paper_with_tiff(
        f, t, "depth.tiff", np.full((4, 16, 16), 1000, np.int32))), S,
     "depth.tiff must hold uint16 millimetres (65535 = invalid) or float metres, got dtype int32"),
    # --- paper format: every array against T, H, W
    ("paper-flow-wrong-width", lambda f, t: read_paper_episode(paper_with_tiff(
        f, t, "flow.tiff", np.zeros((3, 16, 8, 3), np.float16))), S,
     "train/ep/flow.tiff does not fit the episode: flow must have shape (3, 16, 16, 3), got (3, 16, 8, 3) "
     "(3 actions in annotation.json, 16x16 depth images)"),
    ("paper-flow-too-few-steps", lambda f, t: read_paper_episode(paper_with_tiff(
        f, t, "flow.tiff", np.zeros((2, 16, 16, 3), np.float16))), S, "flow must have shape (3, 16, 16, 3), got (2, 16, 16, 3)"),
    ("paper-flow-two-components", lambda f, t: read_paper_episode(paper_with_tiff(
        f, t, "flow.tiff", np.zeros((3, 16, 16, 2), np.float16))), S, "got (3, 16, 16, 2)"),
    ("paper-flow-integer", lambda f, t: read_paper_episode(paper_with_tiff(
        f, t, "flow.tiff", np.zeros((3, 16, 16, 3), np.int16))), S, "flow.tiff must hold float scene flow in metres"),
    ("paper-depth-too-few-frames", lambda f, t: read_paper_episode(paper_with_tiff(
        f, t, "depth.tiff", np.zeros((3, 16, 16), np.uint16))), S,
     "depth.tiff does not fit the episode: depth must have shape (4, 16, 16), got (3, 16, 16)"),
    ("paper-segmentation-wrong-size", lambda f, t: read_paper_episode(paper_with_tiff(
        f, t, "segmentation.tiff", np.zeros((4, 8, 16), np.int32))), S,
     "segmentation.tiff does not fit the episode: segmentation must have shape (4, 16, 16)"),
    ("paper-video-other-episode", lambda f, t: _swap_video(f, t), S,
     "rgb.mp4 has 3 frames of 16x16 (H x W), expected T+1 = 4 frames of 16x16 (the actions and depth.tiff)"),
    # --- paper format: annotation.json
    ("paper-negative-focal", lambda f, t: read_paper_episode(paper_with_annotation(
        f, t, lambda d: d["camera_intrinsics"][0].__setitem__(0, -20.0))), S,
     "train/ep/annotation.json has invalid 'camera_intrinsics' for the 16x16 images (CameraIntrinsics.fx must be > 0"),
    ("paper-negative-focal-via-dataset", lambda f, t: read_window(paper_with_annotation(
        f, t, lambda d: d["camera_intrinsics"][0].__setitem__(0, -20.0))), S, "train/ep/annotation.json has invalid"),
    ("paper-K-shape", lambda f, t: read_paper_episode(paper_with_annotation(
        f, t, lambda d: d.__setitem__("camera_intrinsics", [[20.0, 0.0, 8.0], [0.0, 20.0, 8.0]]))), S,
     "K must have shape (3, 3)"),
    ("paper-poses-scaled", lambda f, t: read_paper_episode(paper_with_annotation(f, t, scaled_poses)), S,
     "annotation.json is inconsistent: T_world_camera[0] must be a rigid transform"),
    ("paper-poses-count", lambda f, t: read_paper_episode(paper_with_annotation(
        f, t, lambda d: d.__setitem__("camera_poses", [np.eye(4).tolist()] * 2))), S,
     "'camera_poses': they must be one 4x4 pose or T+1 = 4 of them, got shape (2, 4, 4)"),
    ("paper-actions-nan", lambda f, t: read_paper_episode(paper_with_annotation(
        f, t, lambda d: d["actions"][1].__setitem__(0, float("nan")))), S, "annotation.json is inconsistent: actions have 1 NaN"),
    ("paper-actions-strings", lambda f, t: read_paper_episode(paper_with_annotation(
        f, t, lambda d: d.__setitem__("actions", [["left", "up"]] * 3))), S, "annotation.json has an invalid 'actions'"),
    ("paper-actions-empty", lambda f, t: read_paper_episode(paper_with_annotation(
        f, t, lambda d: d.__setitem__("actions", []))), S, "'actions': they must be T >= 1 rows of A numbers, got shape (0,)"),
    ("paper-annotation-bad-json", lambda f, t: read_paper_episode(
        _write(paper(f, t) / "annotation.json", '{"actions": [').parent), S,
     "train/ep/annotation.json is invalid JSON (Expecting value at line 1 column 14"),
    ("paper-annotation-empty", lambda f, t: read_paper_episode(_write(paper(f, t) / "annotation.json", "").parent), S,
     "annotation.json is invalid JSON (it is empty"),
    ("paper-annotation-truncated", lambda f, t: read_paper_episode(truncate(paper(f, t) / "annotation.json").parent), S,
     "annotation.json is invalid JSON"),
    ("paper-annotation-missing-key", lambda f, t: read_paper_episode(paper_with_annotation(
        f, t, lambda d: d.pop("camera_poses"))), S,
     "annotation.json is invalid: it has no 'camera_poses' entry (it has ['actions', 'camera_intrinsics', 'pcflow'])"),
    ("paper-annotation-a-list", lambda f, t: read_paper_episode(_write(paper(f, t) / "annotation.json", "[1, 2]").parent), S,
     "annotation.json is invalid: it must hold a JSON object, got a list"),
    ("paper-annotation-binary", lambda f, t: read_paper_episode(_write(paper(f, t) / "annotation.json", b"\xff\xfe{").parent), S,
     "annotation.json is invalid: not JSON text (byte 0 is not UTF-8"),
    ("paper-bad-extras", lambda f, t: read_paper_episode(paper_with_annotation(
        f, t, lambda d: d["pcflow"].__setitem__("body_poses", [[1.0]]))), S, "annotation.json has invalid pcflow extras"),
    # --- paper format: truncated files
    ("paper-truncated-depth", lambda f, t: read_paper_episode(truncate(paper(f, t) / "depth.tiff").parent), S,
     "train/ep/depth.tiff is not a readable TIFF stack"),
    ("paper-truncated-depth-fix", lambda f, t: read_paper_episode(truncate(paper(f, t) / "depth.tiff").parent), S,
     "the file is truncated, damaged or from another episode: re-copy the episode folder"),
    ("paper-truncated-flow", lambda f, t: read_paper_episode(truncate(paper(f, t) / "flow.tiff", 0.3).parent), S,
     "train/ep/flow.tiff is not a readable TIFF stack"),
    ("paper-truncated-video", lambda f, t: read_paper_episode(truncate(paper(f, t) / "rgb.mp4").parent), S,
     "train/ep/rgb.mp4 has no decodable video frames"),
    ("paper-empty-depth", lambda f, t: read_paper_episode(_write(paper(f, t) / "depth.tiff", b"").parent), S,
     "depth.tiff is not a readable TIFF stack"),
    # --- the episode store: an episode is complete only with its metadata and every array, consistent
    ("store-array-missing", lambda f, t: read_store_episode(store_with(f, t, lambda e: shutil.rmtree(e / "flow"))), S,
     "train/000000 is incomplete: arrays ['flow'] are missing: re-run the pcflow collect command"),
    ("store-metadata-missing", lambda f, t: read_store_episode(store_with(f, t, lambda e: (e / "zarr.json").unlink())), S,
     "train/000000 is incomplete (no "),
    ("store-metadata-bad-json", lambda f, t: read_store_episode(store_with(f, t, lambda e: _write(e / "zarr.json", "{"))),
     S, "train/000000/zarr.json is invalid JSON"),
    ("store-metadata-no-intrinsics", lambda f, t: read_store_episode(store_with(
        f, t, attrs(lambda a: a.pop("intrinsics")))), S, "zarr.json has no ['intrinsics'] attributes"),
    ("store-negative-focal", lambda f, t: read_store_episode(store_with(
        f, t, attrs(lambda a: a["intrinsics"].__setitem__("fx", -5.0)))), S,
     "train/000000 has invalid intrinsics in"),
    ("store-negative-focal-names-the-field", lambda f, t: EpisodeStore(store_with(
        f, t, attrs(lambda a: a["intrinsics"].__setitem__("fx", -5.0)))).num_steps(*EP), S, "CameraIntrinsics.fx must be > 0"),
    ("store-steps-disagree", lambda f, t: read_store_episode(store_with(f, t, attrs(lambda a: a.__setitem__("num_steps", 4)))),
     S, "is inconsistent: array 'rgb' must have shape (5, 16, 16, 3), got (4, 16, 16, 3) (T=4 steps of 16x16 images)"),
    ("store-array-shape", lambda f, t: read_store_episode(store_with(f, t, lambda e: edit_json(
        e / "flow" / "zarr.json", lambda d: d.__setitem__("shape", [3, 16, 8, 3])))), S,
     "array 'flow' must have shape (3, 16, 16, 3), got (3, 16, 8, 3)"),
    ("store-array-dtype", lambda f, t: read_store_episode(store_with(f, t, lambda e: edit_json(
        e / "depth" / "zarr.json", lambda d: d.__setitem__("data_type", "float64")))), S,
     "array 'depth' must have dtype float32, got float64"),
    ("store-nan-actions", lambda f, t: read_store_episode(store_with(f, t, lambda e: write_array(e, "actions", nan_actions))),
     S, "train/000000 is inconsistent: actions have 3 NaN/inf values"),
    ("store-scaled-pose", lambda f, t: read_store_episode(store_with(
        f, t, lambda e: write_array(e, "T_world_camera", scaled_first_pose))), S,
     "is inconsistent: T_world_camera[0] must be a rigid transform"),
    ("store-truncated-chunk", lambda f, t: read_store_episode(store_with(
        f, t, lambda e: truncate(e / "rgb" / "c" / "1" / "0" / "0" / "0"))), S, "train/000000 is corrupt: reading 'rgb' failed"),
    ("store-root-bad-json", lambda f, t: EpisodeStore(_write(copy(f.store, t, "s") / "zarr.json", "{").parent), S,
     "s/zarr.json is invalid JSON"),
    ("store-missing", lambda f, t: EpisodeStore(t / "nowhere"), S, "nowhere does not exist: pass the folder pcflow collect"),
    ("store-out-is-a-file", lambda f, t: EpisodeStore(_write(t / "data.txt", "mine"), mode="a"), O,
     "data.txt is a file, not a folder: pass a folder path"),
    # --- pcflow collect: --out and resume conflicts
    ("collect-out-is-a-file", lambda f, t: collect_again(_write(t / "data.txt", "mine")), O,
     "data.txt is a file, not a folder"),
    ("collect-out-inside-a-file", lambda f, t: collect_again(_write(t / "data.txt", "mine") / "store"), O,
     "data.txt/store is inside"),
    ("collect-resume-other-seed", lambda f, t: collect_again(copy(f.store, t, "s"), seed=1), S,
     "differs in ['seed']: store has {'seed': 0}, asked for {'seed': 1}); resuming must repeat the original --seed"),
    ("collect-resume-other-steps", lambda f, t: collect_again(copy(f.store, t, "s"), steps=5), S,
     "differs in ['num_steps']"),
    ("collect-resume-other-steps-flag", lambda f, t: collect_again(copy(f.store, t, "s"), steps=5), S,
     "resuming must repeat the original --steps: use another --out folder or the same options"),
    ("collect-into-a-store-without-options", lambda f, t: collect_again(EpisodeStore(t / "r", mode="a").root), S,
     "records no collection options (pcflow convert or pcflow eval wrote it)"),
    ("collect-foreign-episode", lambda f, t: collect_again(store_with(
        f, t, attrs(lambda a: a["metadata"].__setitem__("seed", 7)))), S,
     "train/000000 is complete but is not the episode this collection writes there (seed: 7 there,"),
    # --- world-model checkpoints: config.json
    ("ckpt-config-bad-json", lambda f, t: WorldModel.from_pretrained(
        _write(copy(f.model, t, "m") / "config.json", '{"format": ').parent), C,
     "m/config.json is invalid JSON (Expecting value at line 1 column 12"),
    ("ckpt-config-bad-json-fix", lambda f, t: WorldModel.from_pretrained(
        _write(copy(f.model, t, "m") / "config.json", '{"format": ').parent), C,
     "undo the hand edit, or re-save the checkpoint (WorldModel.save_pretrained)"),
    ("ckpt-config-truncated", lambda f, t: WorldModel.from_pretrained(truncate(copy(f.model, t, "m") / "config.json").parent),
     C, "config.json is invalid JSON"),
    ("ckpt-config-no-config", lambda f, t: model_with_config(f, t, lambda d: d.pop("config")), C,
     "config.json is invalid: it has no 'config' entry"),
    ("ckpt-config-format", lambda f, t: model_with_config(f, t, lambda d: d.__setitem__("format", "diffusers")), C,
     "is not a pcflow world-model config (format 'diffusers', expected 'pcflow.world_model')"),
    ("ckpt-config-unknown-field", lambda f, t: model_with_config(f, t, lambda d: d["config"].__setitem__("alpah", 1.0)), C,
     "config.json is invalid: world-model config has unknown field(s) ['alpah']"),
    ("ckpt-config-unknown-generator-field", lambda f, t: model_with_config(
        f, t, lambda d: d["config"]["generator"].__setitem__("flow_scael", 1.0)), C, "unknown field(s) ['generator.flow_scael']"),
    ("ckpt-config-mistyped", lambda f, t: model_with_config(f, t, lambda d: d["config"].__setitem__("alpha", "1.0")), C,
     "world-model config field 'alpha' must be float, got str '1.0'"),
    ("ckpt-config-mistyped-int", lambda f, t: model_with_config(f, t, lambda d: d["config"].__setitem__("action_dim", 2.5)),
     C, "field 'action_dim' must be int, got float 2.5"),
    ("ckpt-config-mistyped-variant", lambda f, t: model_with_config(
        f, t, lambda d: d["config"].__setitem__("variant", "flowdremer")), C,
     "field 'variant' must be one of ['vanilla', 'minknet', 'septrain', 'flowdreamer', 'gtflow'], got str 'flowdremer'"),
    ("ckpt-config-mistyped-generator", lambda f, t: model_with_config(
        f, t, lambda d: d["config"]["generator"].__setitem__("condition_channels", "16")), C,
     "field 'generator.condition_channels' must be a list of ints, got str '16'"),
    ("ckpt-config-generator-not-an-object", lambda f, t: model_with_config(
        f, t, lambda d: d["config"].__setitem__("generator", [1])), C, "field 'generator' must be GeneratorConfig, got list"),
    ("ckpt-config-bad-value", lambda f, t: model_with_config(
        f, t, lambda d: d["config"]["generator"].__setitem__("condition_channels", [])), C,
     "config.json is invalid: condition_channels must be non-empty"),
    ("ckpt-config-unbuildable", lambda f, t: model_with_config(
        f, t, lambda d: d["config"]["generator"]["unet"].__setitem__("block_out_channels", [])), C,
     "config.json describes a world model that cannot be built"),
    # --- world-model checkpoints: model.safetensors
    ("ckpt-weights-truncated", lambda f, t: model_with_weights(f, t, truncate), C,
     "model/model.safetensors is not a readable safetensors file (Error while deserializing header"),
    ("ckpt-weights-truncated-fix", lambda f, t: model_with_weights(f, t, truncate), C,
     "it is truncated, damaged or not a safetensors file: re-copy it, or re-save the checkpoint"),
    ("ckpt-weights-empty", lambda f, t: model_with_weights(f, t, lambda p: p.write_bytes(b"")), C, "header too small"),
    ("ckpt-weights-a-pickle", lambda f, t: model_with_weights(f, t, lambda p: p.write_bytes(pickle_that_writes(t / "x"))),
     C, "model.safetensors is not a readable safetensors file"),
    ("ckpt-weights-other-variant", lambda f, t: model_with_weights(
        f, t, lambda p: shutil.copy(f.vanilla / "model.safetensors", p)), C,
     "model.safetensors does not match this flowdreamer world model; missing: backbone"),
    ("ckpt-weights-changed-bytes", lambda f, t: model_with_weights(f, t, flip_last_byte), C,
     "model/model.safetensors is damaged: its sha256 is"),
    ("ckpt-pickled-weights-only", lambda f, t: WorldModel.from_pretrained(_pickled_folder(t)), C,
     "holds pickled weights ['pytorch_model.bin'], which pcflow refuses to load"),
    ("ckpt-a-file", lambda f, t: load_checkpoint_model(_write(t / "model.safetensors", b"x")), C,
     "model.safetensors is a file: pass the run folder of pcflow train"),
    # --- trainer checkpoints: resume trusts only complete, readable state
    ("resume-state-bad-json", lambda f, t: resume_with(f, t, in_latest("trainer_state.json", lambda p: _write(p, "{"))), C,
     "step_00000002/trainer_state.json is invalid JSON"),
    ("resume-state-bad-json-fix", lambda f, t: resume_with(f, t, in_latest("trainer_state.json", lambda p: _write(p, "{"))),
     C, "the checkpoint is damaged: delete this step_* folder to resume from the one before it"),
    ("resume-state-no-rng", lambda f, t: resume_with(f, t, in_latest("trainer_state.json", lambda p: edit_json(
        p, lambda d: d.pop("rng")))), C, "trainer_state.json is invalid: it has no 'rng' entry"),
    ("resume-state-bad-step", lambda f, t: resume_with(f, t, in_latest("trainer_state.json", lambda p: edit_json(
        p, lambda d: d.__setitem__("step", "2")))), C, "trainer_state.json is invalid (step must be an integer >= 0, got '2')"),
    ("resume-state-bad-optimizer", lambda f, t: resume_with(f, t, in_latest("trainer_state.json", lambda p: edit_json(
        p, lambda d: d["optimizer"].__setitem__("param_groups", [])))), C,
     "step_00000002 holds a trainer state this run cannot restore (ValueError"),
    ("resume-state-tensors-truncated", lambda f, t: resume_with(f, t, in_latest("trainer_state.safetensors", truncate)), C,
     "step_00000002/trainer_state.safetensors is not a readable safetensors file"),
    ("resume-state-tensors-changed-bytes", lambda f, t: resume_with(f, t, in_latest("trainer_state.safetensors",
                                                                                  flip_last_byte)), C,
     "step_00000002/trainer_state.safetensors is damaged: its sha256 is"),
    ("resume-state-tensors-a-pickle", lambda f, t: resume_with(f, t, in_latest(
        "trainer_state.safetensors", lambda p: p.write_bytes(pickle_that_writes(t / "x")))), C,
     "trainer_state.safetensors is not a readable safetensors file"),
    ("resume-model-truncated", lambda f, t: resume_with(f, t, in_latest("model/model.safetensors", truncate)), C,
     "step_00000002/model/model.safetensors is not a readable safetensors file"),
    ("resume-model-config-edited", lambda f, t: resume_with(f, t, in_latest("model/config.json", lambda p: edit_json(
        p, lambda d: d["config"].__setitem__("alpha", None)))), C, "field 'alpha' must be float, got NoneType None"),
    ("resume-no-complete-checkpoint", lambda f, t: resume_with(f, t, every_checkpoint(
        lambda step: (step / "trainer_state.safetensors").unlink())), C,
     "run/checkpoints holds no complete checkpoint (each needs ['trainer_state.json', 'trainer_state.safetensors', "
     "'model/config.json', 'model/model.safetensors']), so the run cannot be resumed"),
    ("resume-model-without-checkpoints", lambda f, t: resume_with(f, t, lambda run: shutil.rmtree(run / "checkpoints")), O,
     "holds a trained model/ but no checkpoint to resume from, so training would overwrite it: pass a new --out"),
    ("resume-steps-below-the-checkpoint", lambda f, t: resume_with(f, t, lambda run: None, steps=1), PcflowError,
     "the checkpoint is at step 2, past --steps 1; pass --steps >= 2 to continue this run, or a new --out"),
    ("resume-changed-options", lambda f, t: resume_with(f, t, lambda run: None, lr=5e-4), V,
     "(lr: 0.001 -> 0.0005); use the original options or a new --out"),
    # --- pcflow train: --out and --data, before anything is written
    ("train-out-is-a-file", lambda f, t: train_into(f, t, a_file), O, "out is a file, not a folder: pass a folder path"),
    ("train-out-inside-a-file", lambda f, t: train(run_config(f.store, _write(t / "notes", "mine") / "run")), O,
     "notes/run is inside"),
    ("train-out-foreign-folder", lambda f, t: train_into(f, t, a_folder_with("notes.txt")), O,
     "out is a folder that is not a pcflow training run (it has no config.json of a pcflow run; it holds notes.txt): "
     "pcflow train would overwrite its config.json and log.csv, so it refuses: pass a new or empty --out folder"),
    ("train-out-foreign-config", lambda f, t: train_into(f, t, a_folder_with("config.json", '{"lr": 1}')), O,
     "its config.json is not a pcflow train config (no ['batch_size', 'data', 'out', 'preset', 'seed', 'size', 'steps'])"),
    ("train-out-broken-config", lambda f, t: train_into(f, t, a_folder_with("config.json", "{")), O,
     "its config.json is not a readable JSON object; it holds config.json"),
    ("train-out-foreign-log", lambda f, t: train_into(f, t, a_folder_with("log.csv", "step,loss\n")), O,
     "it holds log.csv"),
    ("train-data-missing", lambda f, t: train(run_config(t / "nowhere", t / "out")), PcflowError,
     "nowhere does not exist: pass an episode store"),
    ("train-data-not-a-store", lambda f, t: train(run_config(_folder_with(t / "d", "x.txt"), t / "out")), S,
     "is neither a pcflow episode store (zarr.json) nor a paper-format data set"),
    ("train-data-no-train-split", lambda f, t: train(run_config(_no_train_split(t), t / "out")), PcflowError,
     "has no training transitions (0 train episodes): collect more episodes, or give the train split a share"),
    # --- pcflow eval: --out, and rollouts/ is deleted only when eval wrote it
    ("eval-out-is-a-file", lambda f, t: evaluate_into(f, t, a_file), O, "report is a file, not a folder"),
    ("eval-rollouts-foreign", lambda f, t: evaluate_into(f, t, lambda out: a_folder_with("holiday.jpg")(out / "rollouts")),
     O, "report/rollouts exists and is not a rollout store written by pcflow eval"),
    ("eval-rollouts-a-file", lambda f, t: evaluate_into(f, t, lambda out: a_folder_with("rollouts")(out)), O,
     "report/rollouts exists and is not a rollout store written by pcflow eval"),
    ("eval-rollouts-a-data-store", lambda f, t: evaluate_into(f, t, lambda out: shutil.copytree(f.store, out / "rollouts")),
     O, "move it away or pass another --out"),
    ("eval-foreign-metrics", lambda f, t: evaluate_into(f, t, a_folder_with("metrics.json", '{"mine": 1}')), O,
     "report holds ['metrics.json'] that are not an earlier pcflow eval report's"),
]


def _write(path: Path, content: str | bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


def _folder_with(folder: Path, name: str) -> Path:
    _write(folder / name, "mine")
    return folder


def _pickled_folder(tmp: Path) -> Path:
    _write(tmp / "p" / "pytorch_model.bin", pickle_that_writes(tmp / "unpickled"))
    return tmp / "p"


def _swap_video(f, tmp) -> Path:
    """An episode folder whose rgb.mp4 is another (shorter) episode's."""
    short = write_paper_episode(tmp / "paper" / "train" / "short", raycast_episode(seed=2, num_steps=2, image_size=16),
                                video="lossless")
    folder = paper(f, tmp)
    shutil.copy(short / "rgb.mp4", folder / "rgb.mp4")
    return read_paper_episode(folder)


def _no_train_split(tmp: Path) -> Path:
    collect(CollectConfig(out=tmp / "d", task=TASK, episodes=2, steps=1, image_size=16,
                          split_fractions=(0.0, 0.5, 0.5), progress=False))
    return tmp / "d"


@pytest.mark.filterwarnings("ignore:.*reads float depth as metres")  # the note: test_float_depth_tiff_is_read_as_metres
@pytest.mark.parametrize("build, error, fragment", [case[1:] for case in FILE_CASES], ids=[case[0] for case in FILE_CASES])
def test_bad_file_raises_a_clear_error(files, tmp_path, build, error, fragment):
    with pytest.raises(error) as raised:
        build(files, tmp_path)
    message = str(raised.value)
    assert fragment in message, f"{fragment!r} not in {message!r}"
    if isinstance(raised.value, PcflowError) and raised.value.path is not None:
        assert str(raised.value.path) in message  # the error names the file or folder at fault
    assert not (tmp_path / "x").exists() and not (tmp_path / "unpickled").exists()  # nothing was unpickled


def test_file_case_ids_are_unique():
    ids = [case[0] for case in FILE_CASES]
    assert len(ids) == len(set(ids))


def test_file_errors_are_one_family():
    """Every file/checkpoint/output error is a PcflowError, itself a ValueError (callers catching ValueError)."""
    for cls in (EpisodeStoreError, CheckpointError, OutputFolderError):
        assert issubclass(cls, PcflowError) and issubclass(cls, ValueError)


# ---------------------------------------------------------------- float depth TIFFs are metres, with a note
def test_float_depth_tiff_is_read_as_metres_with_a_note(files, tmp_path):
    metres = files.episode.depth.copy()
    metres[0, 0, :3] = (np.nan, np.inf, 0.0)  # all three mark invalid pixels
    folder = paper_with_tiff(files, tmp_path, "depth.tiff", metres)
    with pytest.warns(UserWarning, match="pcflow reads float depth as metres .0, NaN and inf = invalid., not as the "
                                         "format's uint16 millimetres"):
        episode = read_paper_episode(folder)
    expected = np.where(np.isfinite(metres), metres, 0.0)
    assert episode.depth.dtype == np.float32 and np.array_equal(episode.depth, expected)  # not divided by 1000
    assert not episode.flow_valid[0, 0, :3].any()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said once per data set, not per episode or read
        read_window(folder)


# ---------------------------------------------------------------- what jobs never overwrite or delete
def test_refused_runs_leave_the_run_folder_as_it_was(files, tmp_path):
    run = copy(files.run, tmp_path, "run")
    before = snapshot(run)
    for overrides in ({"steps": 1}, {"steps": 3, "lr": 5e-4}, {"steps": 3, "resume": False}, {"steps": 3, "data": tmp_path}):
        with pytest.raises(ValueError):
            train(run_config(**{"data": files.store, "out": run, **overrides}))
        assert snapshot(run) == before, overrides  # config.json still describes what the run ran with
    (latest_checkpoint(run) / "trainer_state.json").write_text("{")
    damaged = snapshot(run)
    with pytest.raises(CheckpointError):
        train(run_config(files.store, run, steps=3))
    assert snapshot(run) == damaged


def test_refused_output_folders_are_left_untouched(files, tmp_path):
    mine = tmp_path / "mine"
    a_folder_with("notes.txt")(mine)
    a_folder_with("log.csv", "my,own\n")(mine)
    before = snapshot(mine)
    with pytest.raises(OutputFolderError):
        train(run_config(files.store, mine))
    assert snapshot(mine) == before and sorted(p.name for p in mine.iterdir()) == ["log.csv", "notes.txt"]
    with pytest.raises(PcflowError, match="does not exist"):
        train(run_config(tmp_path / "nowhere", tmp_path / "fresh"))
    assert not (tmp_path / "fresh").exists()  # nothing written before the checks pass
    # eval: a rollouts/ folder that eval did not write stays, file for file
    report = tmp_path / "report"
    a_folder_with("holiday.jpg", "pixels")(report / "rollouts")
    with pytest.raises(OutputFolderError):
        evaluate_into(files, tmp_path, lambda out: None)
    assert (report / "rollouts" / "holiday.jpg").read_text() == "pixels"
    assert not (report / "metrics.json").exists()


def test_train_accepts_new_empty_and_own_folders(files, tmp_path):
    (tmp_path / "empty").mkdir()
    for out in (tmp_path / "new" / "run", tmp_path / "empty"):
        assert train(run_config(files.store, out, steps=1)).finished
    run = copy(files.run, tmp_path, "run")
    (run / "NOTES.md").write_text("a user's note beside a run")  # a run keeps being a run; the note stays
    assert train(run_config(files.store, run, steps=3)).step == 3
    assert (run / "NOTES.md").read_text() == "a user's note beside a run"


def test_eval_replaces_only_its_own_rollouts(files, tmp_path):
    from pcflow.jobs.evaluate import ROLLOUT_STORE_MARK

    out = tmp_path / "report"
    evaluate_into(files, tmp_path, lambda out: None)
    rollouts = EpisodeStore(out / "rollouts")
    assert rollouts.attrs["collection"] == ROLLOUT_STORE_MARK and len(rollouts) == 1
    (out / "NOTES.md").write_text("mine")
    # a rollout store of an earlier pcflow (no mark, every episode "predicted") is eval's own too
    edit_json(out / "rollouts" / "zarr.json", lambda d: d["attributes"].__setitem__("collection", None))
    metrics = evaluate_into(files, tmp_path, lambda out: None)
    assert metrics["windows"] == 1 and len(EpisodeStore(out / "rollouts")) == 1
    assert (out / "NOTES.md").read_text() == "mine"


# ---------------------------------------------------------------- resume
def test_collect_rewrites_incomplete_episodes_and_skips_complete_ones(files, tmp_path):
    root = copy(files.store, tmp_path, "store")
    (root / "train" / "000000" / "zarr.json").unlink()  # metadata missing: once counted as finished
    shutil.rmtree(root / "train" / "000003" / "flow")  # an array missing
    edit_json(root / "val" / "000001" / "zarr.json", lambda d: d["attributes"].__setitem__("num_steps", 2))
    (root / "NOTES.md").write_text("mine")
    report = collect_again(root)
    assert (report.collected, report.skipped) == (3, 1)
    store, reference = EpisodeStore(root), EpisodeStore(files.store)
    assert store.episodes() == reference.episodes()
    for key in reference.episodes():
        a, b = store.read_episode(*key), reference.read_episode(*key)
        for name in ("rgb", "depth", "flow", "flow_valid", "actions", "T_world_camera"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), (key, name)
    assert (root / "NOTES.md").read_text() == "mine"
    assert collect_again(root).collected == 0  # now everything is finished


def test_convert_resumes_over_incomplete_episodes(files, tmp_path):
    from pcflow.jobs.collect import ConvertConfig, convert

    assert convert(ConvertConfig(src=files.store, dst=tmp_path / "paper", video="lossless", progress=False)) == 4
    assert convert(ConvertConfig(src=tmp_path / "paper", dst=tmp_path / "back", progress=False)) == 4
    shutil.rmtree(tmp_path / "back" / "train" / "000000" / "flow")  # incomplete: redone, not skipped or refused
    assert convert(ConvertConfig(src=tmp_path / "paper", dst=tmp_path / "back", progress=False)) == 1
    again, reference = EpisodeStore(tmp_path / "back").read_episode(*EP), EpisodeStore(files.store).read_episode(*EP)
    assert np.array_equal(again.rgb, reference.rgb) and np.array_equal(again.actions, reference.actions)


def test_resume_trusts_only_complete_checkpoints(files, tmp_path):
    run = copy(files.run, tmp_path, "run")
    checkpoints = run / "checkpoints"
    (checkpoints / "latest").write_bytes(b"\xff\x00garbage")  # an unreadable pointer
    assert latest_checkpoint(run) == checkpoints / "step_00000002"
    (checkpoints / "latest").write_text("step_00000002")
    (checkpoints / "step_00000002" / "model" / "model.safetensors").unlink()  # the newest is incomplete
    assert latest_checkpoint(run) == checkpoints / "step_00000001"
    resumed = train(run_config(files.store, run, steps=3))
    assert resumed.finished and len(resumed.history) == 2  # steps 2 and 3, from the complete step 1
    reference = train(run_config(files.store, tmp_path / "reference", steps=3))
    for a, b in zip(resumed.history, reference.history[1:]):
        assert a == pytest.approx(b, rel=1e-5, abs=1e-7)


# ---------------------------------------------------------------- the CLI
def test_cli_prints_one_line_for_user_errors(files, tmp_path, capsys, monkeypatch):
    from pcflow.jobs.cli import main

    monkeypatch.delenv("PCFLOW_TRACEBACK", raising=False)
    commands = [
        (["train", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "out"), "--size", "tiny"],
         f"pcflow: error: --data {tmp_path / 'nowhere'} does not exist"),
        (["eval", "--ckpt", str(_write(tmp_path / "model.safetensors", b"x")), "--data", str(files.store)],
         "is a file: pass the run folder of pcflow train"),
        (["collect", "--task", TASK, "--episodes", "1", "--out", str(_write(tmp_path / "file", "mine"))],
         "is a file, not a folder"),
    ]
    for argv, fragment in commands:
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and fragment in err and err.count("\n") == 1 and "Traceback" not in err, err
    # a check of the config itself (in its __post_init__) fails while tyro builds it: tyro's own short report
    with pytest.raises(SystemExit) as exit_:
        main(["collect", "--task", TASK, "--episodes", "0", "--out", str(tmp_path / "s")])
    err = capsys.readouterr()
    report = err.out + err.err
    assert exit_.value.code == 2 and "episodes must be an integer >= 1" in report and "Traceback" not in report
    assert not (tmp_path / "s").exists()  # nothing written


def test_cli_keeps_the_traceback_of_everything_else(monkeypatch, capsys):
    import pcflow.jobs.cli as cli

    def raising(error):
        def boom() -> None:
            """Raise."""
            raise error
        return {"boom": boom}

    monkeypatch.delenv("PCFLOW_TRACEBACK", raising=False)
    for error in (KeyError("step"), TypeError("bug"), ValueError("from a library, not pcflow's checks"),
                  ImportError("cannot import name 'x' from 'pcflow.y'"), RuntimeError("CUDA error")):
        monkeypatch.setattr(cli, "SUBCOMMANDS", raising(error))
        with pytest.raises(type(error)):
            cli.main(["boom"])
    for error in (PcflowError("bad file"), ModuleNotFoundError("No module named 'open3d'", name="open3d"),
                  FileNotFoundError("no such file"), ImportError("the episode store needs zarr: pip install zarr")):
        monkeypatch.setattr(cli, "SUBCOMMANDS", raising(error))
        with pytest.raises(SystemExit):
            cli.main(["boom"])
        assert capsys.readouterr().err.startswith("pcflow: error: ")
    monkeypatch.setenv("PCFLOW_TRACEBACK", "1")
    monkeypatch.setattr(cli, "SUBCOMMANDS", raising(PcflowError("bad file")))
    with pytest.raises(PcflowError):
        cli.main(["boom"])


# ---------------------------------------------------------------- what the viewer binds to
def test_servers_bind_to_localhost_by_default():
    from pcflow.jobs.cli import LiveView
    from pcflow.jobs.view import ViewConfig
    from viz.app import FlowViewer, show_flow

    for function, name in ((FlowViewer.__init__, "host"), (show_flow, "host"), (ViewConfig, "host"),
                           (LiveView, "view_host")):
        assert inspect.signature(function).parameters[name].default == "127.0.0.1", function


# ---------------------------------------------------------------- properties: random corruption
NAMES = ("rgb", "depth", "segmentation", "flow", "flow_valid", "actions", "T_world_camera", "body_poses", "states")


def truncated_or_flipped(data, files_to_truncate, files_to_flip) -> tuple[Path, bytes]:
    """Cut one of ``files_to_truncate`` short (any length), or change 1-4 random bytes of one of ``files_to_flip``;
    returns ``(path, original bytes)`` to restore."""
    flip = data.draw(st.booleans(), label="flip")
    path = data.draw(st.sampled_from(sorted(files_to_flip if flip else files_to_truncate)), label="file")
    original = path.read_bytes()
    if flip:
        damaged = bytearray(original)
        for i in data.draw(st.lists(st.integers(0, len(original) - 1), min_size=1, max_size=4, unique=True), label="at"):
            damaged[i] ^= data.draw(st.integers(1, 255), label="xor")
        path.write_bytes(bytes(damaged))
    else:
        path.write_bytes(original[:data.draw(st.integers(0, len(original) - 1), label="length")])
    return path, original


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_corrupt_store_episode_gives_a_clear_error_or_the_exact_arrays(files, tmp_path, data):
    """Any file of an episode cut short, or random bytes changed in a chunk (zstd checksums them): an
    EpisodeStoreError naming the episode, or exactly what was written (a cut that only drops a trailing
    newline). The JSON metadata has no checksum: a changed digit in it is not covered (docs/reliability.md)."""
    root = tmp_path / "store"
    if not root.exists():
        shutil.copytree(files.store, root)
    folder = episode_dir(root)
    every_file = [p for p in folder.rglob("*") if p.is_file()]
    path, original = truncated_or_flipped(data, every_file, [p for p in every_file if p.name != "zarr.json"])
    try:
        try:
            got = read_store_episode(root)
        except EpisodeStoreError as e:
            assert str(folder) in str(e) and e.path is not None
            return
        reference = read_store_episode(files.store)
        for name in NAMES:
            x, y = getattr(got, name), getattr(reference, name)
            assert (x is None) == (y is None) and (x is None or (x.dtype == y.dtype and np.array_equal(x, y))), name
        assert got.intrinsics == reference.intrinsics and got.metadata == reference.metadata
    finally:
        path.write_bytes(original)


def _read_truncated(path, data, read, error):
    """Cut ``path`` at a drawn length, ``read()`` it, restore it; returns what was read, or None when ``read``
    raised ``error`` naming ``path`` (any other outcome fails the test)."""
    original = path.read_bytes()
    path.write_bytes(original[:data.draw(st.integers(0, len(original) - 1), label="length")])
    try:
        return read()
    except error as e:
        assert str(path) in str(e)
        return None
    finally:
        path.write_bytes(original)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_truncated_checkpoint_gives_a_clear_error_or_the_exact_weights(files, tmp_path, data):
    """A world-model checkpoint cut short anywhere: a CheckpointError naming the file, or the saved weights."""
    folder = tmp_path / "model"
    if not folder.exists():
        shutil.copytree(files.model, folder)
    path = data.draw(st.sampled_from([folder / "config.json", folder / "model.safetensors"]), label="file")
    model = _read_truncated(path, data, lambda: load_checkpoint_model(folder), CheckpointError)
    if model is not None:
        expected = WorldModel.from_pretrained(files.model).state_dict()
        assert all(torch.equal(v, expected[k]) for k, v in model.state_dict().items())


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_changed_bytes_in_weights_are_always_detected(files, tmp_path, data):
    """1-4 changed bytes anywhere in a model.safetensors pcflow wrote: always a CheckpointError naming it (its
    header no longer parses, or the bytes no longer match the sha256 its config.json records)."""
    folder = tmp_path / "model"
    if not folder.exists():
        shutil.copytree(files.model, folder)
    path = folder / "model.safetensors"
    original = path.read_bytes()
    changed = bytearray(original)
    for at in data.draw(st.sets(st.integers(0, len(changed) - 1), min_size=1, max_size=4), label="offsets"):
        changed[at] = (changed[at] + data.draw(st.integers(1, 255), label="delta")) % 256
    path.write_bytes(bytes(changed))
    try:
        with pytest.raises(CheckpointError) as error:
            load_checkpoint_model(folder)
        assert str(path) in str(error.value)
    finally:
        path.write_bytes(original)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_truncated_paper_tiff_gives_a_clear_error_or_the_exact_arrays(files, tmp_path, data):
    folder = tmp_path / "paper" / "train" / "ep"
    if not folder.exists():
        paper(files, tmp_path)
    reference = read_paper_episode(folder)
    path = data.draw(st.sampled_from([folder / "depth.tiff", folder / "flow.tiff"]), label="file")
    got = _read_truncated(path, data, lambda: read_paper_episode(folder), EpisodeStoreError)
    if got is not None:
        assert np.array_equal(got.depth, reference.depth) and np.array_equal(got.flow, reference.flow)
