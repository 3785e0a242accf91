"""Bad input to the geometry core and the MuJoCo camera: a clear error, never a silently wrong answer.

One table row per case: what is built, the exception, a fragment of its message
(the argument, what was wrong, the fix). Then the opt-outs (they let the input
through), and hypothesis properties of the checks. See docs/reliability.md.
"""

import math

import numpy as np
import pytest
import torch
from conftest import random_rigid
from hypothesis import given, settings
from hypothesis import strategies as st

from pcflow import (
    CameraIntrinsics,
    PointCloud,
    RGBDFrame,
    _kernels,
    flow_to_rgb,
    project_points,
    rgb_to_flow,
    rigid_body_flow,
    splat_pixels,
    splat_zbuffer,
    unproject_depth,
)
from pcflow._checks import MAX_MEDIAN_DEPTH_M, RIGID_ATOL, check_rigid, check_transforms
from pcflow.camera import pixel_rays
from pcflow.splat import sample_depth
from pcflow.synthetic import tabletop_scene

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
    ("cloud-index", lambda: cloud().cloud(1), IndexError, "cloud index 1 out of range for batch size 1"),
    ("cloud-splat-without-pixels", lambda: cloud().splat("positions"), V, "splat needs pixel_idx"),
    ("cloud-missing-attribute", lambda: cloud()["flow"], KeyError, "no attribute 'flow'"),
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
    from pcflow.synthetic import look_at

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
