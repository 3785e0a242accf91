"""RGB-D + segmentation rendering of any MuJoCo scene, and ground-truth scene flow.

Conventions (docs/geometry.md):

* MuJoCo cameras are OpenGL cameras (look along -z, y up, x right). pcflow
  cameras are OpenCV (x right, y down, z forward), so ``T_world_camera`` is
  MuJoCo's camera frame with its y and z axes negated.
* ``model.cam_fovy`` is the vertical field of view and pixels are square, so
  ``K = CameraIntrinsics.from_fov(fovy, W, H)`` with principal point
  ``((W-1)/2, (H-1)/2)``.
* MuJoCo's depth buffer, linearised by ``mujoco.Renderer``, is the
  distance along the optical axis in metres, i.e. pcflow's depth. Pixels at the
  far clipping plane (nothing hit) become 0 (invalid).
* Scene flow of a pixel of frame t is the motion of the body it shows,
  ``T_{t+1} T_t^-1 x - x``, expressed in the camera frame of t. A moving camera
  adds no flow: flow is the points' own motion.
"""

from __future__ import annotations

import os
import weakref
from dataclasses import dataclass

import numpy as np
import torch

from pcflow._checks import check_finite, check_int
from pcflow.geometry.camera import CameraIntrinsics, unproject_depth
from pcflow.geometry.flow import rigid_body_flow
from pcflow.sim._mujoco import IMPORTED_BEFORE_BACKEND, close_renderer, import_mujoco

__all__ = ["SimFrame", "MujocoRGBDCamera", "body_poses", "scene_flow", "OPENGL_TO_OPENCV"]

# Right-multiplying a camera-to-world rotation by this flips the camera's y and z axes.
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class SimFrame:
    """One rendered view of a MuJoCo scene.

    Attributes:
        rgb: ``(H, W, 3)`` uint8 colours.
        depth: ``(H, W)`` float32 metres along the optical axis, 0 = nothing hit.
        segmentation: ``(H, W)`` int32 body id of each pixel, -1 = no body
            (background, or a non-geom object such as a flex or skin).
        intrinsics: the camera.
        T_world_camera: ``(4, 4)`` float64 camera-to-world pose, OpenCV axes.
        body_poses: ``(N, 4, 4)`` float64 body-to-world pose of every body
            (``N = model.nbody``, body 0 is the world).
    """

    rgb: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray
    intrinsics: CameraIntrinsics
    T_world_camera: np.ndarray
    body_poses: np.ndarray


def body_poses(data) -> np.ndarray:
    """``(nbody, 4, 4)`` float64 body-to-world poses from ``data.xpos`` and ``data.xmat``.

    These are the poses of the last ``mj_forward``/``mj_kinematics`` (what the
    renderer draws), not of ``qpos`` changed since.
    """
    poses = np.tile(np.eye(4), (data.xpos.shape[0], 1, 1))
    poses[:, :3, :3] = np.asarray(data.xmat).reshape(-1, 3, 3)
    poses[:, :3, 3] = data.xpos
    return poses


class MujocoRGBDCamera:
    """Renders RGB, metric depth and body segmentation from one named MuJoCo camera.

    Example::

        camera = MujocoRGBDCamera(model, "front", width=128, height=128)
        mujoco.mj_forward(model, data)
        frame_t = camera.render(data)
        mujoco.mj_step(model, data); mujoco.mj_forward(model, data)
        flow, valid = scene_flow(frame_t, camera.render(data))

    Leaving helper geoms out: third-party scenes carry geoms meant as faint
    visual aids, which MuJoCo nevertheless draws solid into depth and
    segmentation, so they pollute the point cloud and the ground-truth flow.
    gymnasium-robotics' Fetch tasks, for one, have a mocap target drawn as
    three 2 m long crosshair bars of alpha 0.1 (and a 1 cm cube of alpha 0.7)
    in geom group 0; robosuite puts collision geoms in group 0 and visual
    meshes in group 1. Both filters apply to the one scene that RGB, depth and
    segmentation are rendered from, so the three always agree::

        fetch = gymnasium.make("FetchPush-v4").unwrapped
        camera = MujocoRGBDCamera(fetch.model, "head_camera_rgb", hide_alpha_below=1.0)  # all transparent geoms
        camera = MujocoRGBDCamera(robosuite_model, "agentview", geom_groups=(1,))  # visual geoms only

    Args:
        model: a ``mujoco.MjModel``.
        camera: the camera's name in the model.
        width, height: image size in pixels (``height`` defaults to ``width``);
            at most the model's offscreen buffer (``<visual><global offwidth/offheight>``).
        geom_groups: the geom groups (0-5) to draw, through
            ``mujoco.MjvOption().geomgroup``; ``None`` keeps MuJoCo's default
            (groups 0, 1 and 2).
        site_groups: likewise for sites (``MjvOption().sitegroup``); sites show
            in depth but are background (-1) in the segmentation.
        hide_alpha_below: leave out every element of the scene (geom or site)
            whose colour alpha (``rgba``, or its material's) is below this
            value in (0, 1]; ``1.0`` hides all transparent ones. ``None`` (the
            default) hides none. Checked on each render, so colours changed
            after construction count.

    With the defaults (no filter) the images are exactly MuJoCo's default render.
    """

    def __init__(
        self,
        model,
        camera: str,
        width: int = 128,
        height: int | None = None,
        *,
        geom_groups=None,
        site_groups=None,
        hide_alpha_below: float | None = None,
    ) -> None:
        mujoco = import_mujoco()
        height = width if height is None else height
        width, height = check_int("width", width), check_int("height", height)
        if not isinstance(camera, str):
            raise ValueError(f"camera must be a camera name (str), got {type(camera).__name__}")
        camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if camera_id < 0:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
            raise ValueError(f"camera {camera!r} is not in the model; its cameras are {names}")
        # Newer MuJoCo can define a camera by sensor size and focal length, or as
        # orthographic; the fovy pinhole model below would be wrong for those.
        sensorsize = getattr(model, "cam_sensorsize", None)
        if sensorsize is not None and np.any(np.asarray(sensorsize[camera_id]) != 0):
            raise ValueError(f"camera {camera!r} is defined by sensorsize/focal; only fovy cameras are supported")
        projection = getattr(model, "cam_projection", getattr(model, "cam_orthographic", None))
        if projection is not None and int(np.asarray(projection)[camera_id]) != 0:
            raise ValueError(f"camera {camera!r} is orthographic; only perspective cameras are supported")
        buffer_w, buffer_h = model.vis.global_.offwidth, model.vis.global_.offheight
        if width > buffer_w or height > buffer_h:
            raise ValueError(
                f"image {width}x{height} exceeds the model's offscreen buffer {buffer_w}x{buffer_h}; "
                "raise <visual><global offwidth=... offheight=...> in the XML"
            )
        self._scene_option = None
        if geom_groups is not None or site_groups is not None:
            self._scene_option = mujoco.MjvOption()
            if geom_groups is not None:
                self._scene_option.geomgroup[:] = _group_mask("geom_groups", geom_groups, allow_empty=False)
            if site_groups is not None:
                self._scene_option.sitegroup[:] = _group_mask("site_groups", site_groups, allow_empty=True)
        if hide_alpha_below is not None:
            hide_alpha_below = check_finite("hide_alpha_below", hide_alpha_below)
            if not 0.0 < hide_alpha_below <= 1.0:
                raise ValueError(f"hide_alpha_below must lie in (0, 1] (an rgba alpha), got {hide_alpha_below}")
        self.hide_alpha_below = hide_alpha_below
        self._mujoco = mujoco
        self.model = model
        self.camera = camera
        self.camera_id = int(camera_id)
        self.intrinsics = CameraIntrinsics.from_fov(float(model.cam_fovy[camera_id]), width, height)
        try:
            self._renderer = mujoco.Renderer(model, height=height, width=width)
        except mujoco.FatalError as error:
            cause = ("mujoco was imported before MUJOCO_GL was set: import pcflow.sim first or set "
                     "MUJOCO_GL=osmesa (or egl)" if IMPORTED_BEFORE_BACKEND
                     else f"check the backend MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} is installed")
            raise RuntimeError(f"MuJoCo could not create an OpenGL context; {cause}") from error
        # Close the GL context before interpreter shutdown tears down OpenGL's modules,
        # in an order that leaves other renderers' GL objects alone (close_renderer: MuJoCo 3.x).
        self._finalizer = weakref.finalize(self, close_renderer, self._renderer)
        # The cleared depth buffer (nothing hit) linearises to the far plane only up
        # to the buffer's quantisation, which is coarse there: treat everything
        # within 2^-20 of the far end of the [0, 1] buffer range as background.
        near = float(model.vis.map.znear * model.stat.extent)
        far = float(model.vis.map.zfar * model.stat.extent)
        self._max_depth = near * far / (near + 2.0**-20 * (far - near))

    def T_world_camera(self, data) -> np.ndarray:
        """``(4, 4)`` float64 camera-to-world pose in OpenCV axes (after ``mj_forward``)."""
        pose = np.eye(4)
        pose[:3, :3] = np.asarray(data.cam_xmat[self.camera_id]).reshape(3, 3) @ OPENGL_TO_OPENCV
        pose[:3, 3] = data.cam_xpos[self.camera_id]
        return pose

    def render(self, data) -> SimFrame:
        """Render ``data`` as it stands (call ``mj_forward`` after changing ``qpos``)."""
        mujoco, renderer = self._mujoco, self._renderer
        renderer.update_scene(data, camera=self.camera_id, scene_option=self._scene_option)
        if self.hide_alpha_below is not None:
            _drop_scene_geoms(renderer.scene, lambda geom: geom.rgba[3] < self.hide_alpha_below)
        rgb = renderer.render().copy()
        renderer.enable_depth_rendering()
        depth = renderer.render().astype(np.float32)
        renderer.disable_depth_rendering()
        renderer.enable_segmentation_rendering()
        object_id_type = renderer.render()
        renderer.disable_segmentation_rendering()
        depth[~np.isfinite(depth) | (depth >= self._max_depth)] = 0.0
        object_id, object_type = object_id_type[..., 0], object_id_type[..., 1]
        is_geom = (object_type == int(mujoco.mjtObj.mjOBJ_GEOM)) & (object_id >= 0)
        segmentation = np.full(depth.shape, -1, dtype=np.int32)
        segmentation[is_geom] = np.asarray(self.model.geom_bodyid)[object_id[is_geom]]
        return SimFrame(
            rgb=rgb,
            depth=depth,
            segmentation=segmentation,
            intrinsics=self.intrinsics,
            T_world_camera=self.T_world_camera(data),
            body_poses=body_poses(data),
        )

    def close(self) -> None:
        """Free the OpenGL context (also done when the camera is garbage collected)."""
        self._finalizer()


def _group_mask(name: str, groups, allow_empty: bool) -> list[int]:
    """``[0/1] * mjNGROUP`` visibility flags from a collection of group numbers."""
    mujoco = import_mujoco()
    count = int(mujoco.mjNGROUP)
    if isinstance(groups, (str, bytes)) or not hasattr(groups, "__iter__"):
        raise ValueError(f"{name} must be a collection of group numbers in [0, {count}), got {groups!r}")
    groups = [check_int(f"{name} entry", g, 0) for g in groups]
    if any(g >= count for g in groups):
        raise ValueError(f"{name} must hold group numbers in [0, {count}), got {groups}")
    if not groups and not allow_empty:
        raise ValueError(f"{name} must name at least one group (an empty set draws nothing), got {groups}")
    return [int(g in groups) for g in range(count)]


def _drop_scene_geoms(scene, hide) -> None:
    """Remove the first ``scene.ngeom`` geoms of a ``mujoco.MjvScene`` for which ``hide(geom)`` is true.

    The last kept geoms move into the freed slots (drawing order does not
    matter to a z-buffer; MuJoCo sorts transparent geoms itself), each with
    its ``segid`` set to its new slot, as ``mjv_updateScene`` numbers them,
    so that ``mujoco.Renderer``'s segmentation maps ids back correctly.
    """
    n, geoms = scene.ngeom, scene.geoms
    hidden = [i for i in range(n) if hide(geoms[i])]
    if not hidden:
        return
    kept = n - len(hidden)
    hidden_set = set(hidden)
    holes = [i for i in hidden if i < kept]
    movers = [i for i in range(kept, n) if i not in hidden_set]
    fields = _geom_fields(type(geoms[0]))
    for hole, mover in zip(holes, movers, strict=True):
        source, target = geoms[mover], geoms[hole]
        for name in fields:
            value = getattr(source, name)
            if isinstance(value, np.ndarray):
                getattr(target, name)[...] = value
            else:
                setattr(target, name, value)
        if target.segid >= 0:
            target.segid = hole
    scene.ngeom = kept


_GEOM_FIELDS: dict[type, list[str]] = {}


def _geom_fields(geom_type: type) -> list[str]:
    """Every settable field of ``mujoco.MjvGeom`` (read from the binding, so new MuJoCo fields come along)."""
    if geom_type not in _GEOM_FIELDS:
        _GEOM_FIELDS[geom_type] = [name for name, value in vars(geom_type).items()
                                   if isinstance(value, property) and value.fset is not None]
    return _GEOM_FIELDS[geom_type]


def scene_flow(frame_t: SimFrame, frame_t1: SimFrame) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth scene flow of frame t's pixels from the bodies' pose change.

    Args:
        frame_t, frame_t1: two renders of the same model (any camera motion).

    Returns:
        ``flow`` ``(H, W, 3)`` float32 metres in the camera frame of t (0 where
        invalid), and ``valid`` ``(H, W)`` bool: depth > 0 and a known body.
    """
    if frame_t.body_poses.shape != frame_t1.body_poses.shape:
        raise ValueError(
            f"frames must come from the same model, got body_poses {frame_t.body_poses.shape} "
            f"and {frame_t1.body_poses.shape}"
        )
    H, W = frame_t.depth.shape
    valid = (frame_t.depth > 0) & (frame_t.segmentation >= 0)
    flow = np.zeros((H, W, 3), dtype=np.float32)
    if valid.any():
        # float64 so sub-micrometre flows of distant points are not rounded away
        points = unproject_depth(torch.from_numpy(frame_t.depth.astype(np.float64)), frame_t.intrinsics)
        mask = torch.from_numpy(valid)
        flow[valid] = rigid_body_flow(
            points[mask],
            torch.from_numpy(frame_t.segmentation[valid].astype(np.int64)),
            torch.from_numpy(frame_t.body_poses),
            torch.from_numpy(frame_t1.body_poses),
            T_world_camera=torch.from_numpy(frame_t.T_world_camera),
        ).numpy().astype(np.float32)
    return flow, valid
