"""Point clouds with 3D scene flow in a viser scene, updated in place.

``FlowScene`` owns a fixed set of scene nodes (the cloud, GT / predicted /
error flow segments, the camera frustum) and a display panel; every
``FlowScene.update`` rewrites those nodes' arrays inside one
``server.atomic()`` block instead of adding nodes, so a live view of a
training run or a rollout stays cheap and never flickers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from pcflow.geometry.camera import CameraIntrinsics
from pcflow.geometry.flow import flow_to_rgb
from pcflow.geometry.frames import RGBDFrame
from pcflow.io import to_uint8

__all__ = ["FlowFrame", "FlowScene", "flow_frame_from_rgbd", "nice_scale"]

COLOR_MODES = ("rgb", "gt flow", "predicted flow", "flow error")
NODE_NAMES = {"cloud": "/flow_scene/cloud", "gt": "/flow_scene/flow_gt", "pred": "/flow_scene/flow_pred",
              "error": "/flow_scene/flow_error", "camera": "/flow_scene/camera"}


@dataclass
class FlowFrame:
    """What one view shows, in the world frame.

    Attributes:
        positions: ``(N, 3)`` float32 points.
        colors: ``(N, 3)`` uint8 RGB.
        gt_flow: ``(N, 3)`` float32 ground-truth flow (metres) or ``None``.
        pred_flow: ``(N, 3)`` float32 predicted flow or ``None``.
        image: ``(H, W, 3)`` uint8 camera image shown in the frustum, or ``None``.
        intrinsics: the camera of ``image``.
        T_world_camera: ``(4, 4)`` camera pose for the frustum, or ``None``.
    """

    positions: np.ndarray
    colors: np.ndarray
    gt_flow: np.ndarray | None = None
    pred_flow: np.ndarray | None = None
    image: np.ndarray | None = None
    intrinsics: CameraIntrinsics | None = None
    T_world_camera: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.positions = np.ascontiguousarray(self.positions, dtype=np.float32)
        if self.positions.ndim != 2 or self.positions.shape[1] != 3:
            raise ValueError(f"positions must have shape (N, 3), got {self.positions.shape}")
        n = self.positions.shape[0]
        colors = np.asarray(self.colors)
        if colors.dtype != np.uint8:
            colors = to_uint8(colors)
        if colors.shape != (n, 3):
            raise ValueError(f"colors must have shape ({n}, 3), got {colors.shape}")
        self.colors = np.ascontiguousarray(colors)
        for name in ("gt_flow", "pred_flow"):
            value = getattr(self, name)
            if value is not None:
                value = np.ascontiguousarray(value, dtype=np.float32)
                if value.shape != (n, 3):
                    raise ValueError(f"{name} must have shape ({n}, 3), got {value.shape}")
                if not np.isfinite(value).all():
                    raise ValueError(f"{name} must be finite")
                setattr(self, name, value)


def flow_frame_from_rgbd(
    frame: RGBDFrame,
    gt_flow: torch.Tensor | None = None,
    pred_flow: torch.Tensor | None = None,
    flow_valid: torch.Tensor | None = None,
    index: int = 0,
) -> FlowFrame:
    """A ``FlowFrame`` from sample ``index`` of an RGB-D frame and flow images.

    Args:
        frame: the RGB-D frame t.
        gt_flow, pred_flow: ``(B, 3, H, W)`` flow images, metres, camera frame of t.
        flow_valid: ``(B, 1, H, W)`` bool; points where it is False are hidden.
    """
    one = frame[index]
    cloud = one.to_points()
    if flow_valid is not None:
        keep = flow_valid[index].reshape(-1)[cloud.pixel_idx]
        cloud = cloud.replace(positions=cloud.positions[keep], batch_idx=cloud.batch_idx[keep],
                              pixel_idx=cloud.pixel_idx[keep],
                              attributes={k: v[keep] for k, v in cloud.attributes.items()})
    flows = {}
    for name, image in (("gt_flow", gt_flow), ("pred_flow", pred_flow)):
        if image is not None:
            flows[name] = image[index].reshape(3, -1).T[cloud.pixel_idx]
    # Flows rotate into the world frame with the points; "flow" is the vector
    # attribute name transform() knows, so move each through it in turn.
    world = cloud.to_world()
    out = {}
    for name, value in flows.items():
        out[name] = cloud.with_attributes(flow=value).to_world().attribute("flow").numpy()
    rgb = to_uint8(one.rgb[0].permute(1, 2, 0))
    return FlowFrame(
        positions=world.positions.numpy(), colors=world.attribute("colors").numpy(), image=rgb,
        intrinsics=one.camera(0), T_world_camera=one.T_world_camera[0].double().numpy(), **out,
    )


def nice_scale(value: float) -> float:
    """The largest of 1, 2, 5 x 10^k not above ``value`` (for readable arrow scales)."""
    if not value > 0 or not math.isfinite(value):
        return 1.0
    exponent = math.floor(math.log10(value))
    for mantissa in (5.0, 2.0, 1.0):
        if mantissa * 10**exponent <= value:
            return mantissa * 10**exponent
    return 10**exponent


def _wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


class FlowScene:
    """The 3D part of the app: one cloud, three flow overlays, a camera frustum.

    Args:
        server: a running ``viser.ViserServer``.
        max_arrows: flow segments drawn per overlay (a seeded subsample of the
            moving points).
        point_size: in metres.
        seed: the arrow subsample.
    """

    def __init__(self, server, max_arrows: int = 1500, point_size: float = 0.004, seed: int = 0) -> None:
        if max_arrows < 1:
            raise ValueError(f"max_arrows must be >= 1, got {max_arrows}")
        self.server = server
        self.max_arrows = max_arrows
        self.seed = seed
        self.frame: FlowFrame | None = None
        self.arrow_idx = np.zeros(0, dtype=np.int64)
        self.scale = 1.0
        empty = np.zeros((1, 3), np.float32)
        scene = server.scene
        self.cloud = scene.add_point_cloud(NODE_NAMES["cloud"], empty, np.zeros((1, 3), np.uint8),
                                           point_size=point_size, precision="float32", point_shape="circle")
        no_segments = np.zeros((1, 2, 3), np.float32)
        self.segments = {
            key: scene.add_line_segments(NODE_NAMES[key], no_segments, color, thickness=1.5, thickness_units="screen")
            for key, color in (("gt", (30, 200, 60)), ("pred", (40, 90, 230)), ("error", (230, 40, 40)))
        }
        self.camera = scene.add_camera_frustum(NODE_NAMES["camera"], fov=1.0, aspect=1.0, scale=0.08, thickness=1.5,
                                              thickness_units="screen", visible=False)

        gui = server.gui
        with gui.add_folder("Display"):
            self.color_by = gui.add_dropdown("Colour by", COLOR_MODES, initial_value="rgb")
            self.show = {
                "gt": gui.add_checkbox("GT flow", True),
                "pred": gui.add_checkbox("Predicted flow", True),
                "error": gui.add_checkbox("Flow error", False),
            }
            self.auto_scale = gui.add_checkbox("Auto arrow scale", True)
            self.arrow_scale = gui.add_number("Arrow scale (x)", 10.0, min=0.1, max=1000.0, step=0.1)
            self.point_size = gui.add_slider("Point size (mm)", 0.5, 20.0, 0.5, point_size * 1000)
            self.legend = gui.add_markdown("")
        for handle in (self.color_by, self.auto_scale, self.arrow_scale, *self.show.values()):
            handle.on_update(lambda _: self._redraw())
        self.point_size.on_update(lambda _: setattr(self.cloud, "point_size", self.point_size.value / 1000))

    # ------------------------------------------------------------------ data
    def update(self, frame: FlowFrame) -> None:
        """Show ``frame``: rewrite the existing nodes in place."""
        if not isinstance(frame, FlowFrame):
            raise ValueError(f"frame must be a FlowFrame, got {type(frame).__name__}")
        first = self.frame is None
        self.frame = frame
        if first and len(frame.positions):
            self._frame_view(frame)
        flows = [f for f in (frame.gt_flow, frame.pred_flow) if f is not None]
        n = frame.positions.shape[0]
        moving = np.zeros(n, dtype=bool)
        for f in flows:
            moving |= np.linalg.norm(f, axis=1) > 1e-4
        candidates = np.flatnonzero(moving) if moving.any() else np.arange(n)
        rng = np.random.default_rng(self.seed)
        take = min(self.max_arrows, candidates.size)
        self.arrow_idx = np.sort(rng.choice(candidates, size=take, replace=False)) if take else candidates
        self._redraw()

    def _frame_view(self, frame: FlowFrame) -> None:
        """Point the browser's initial camera like the data's camera, a little behind it."""
        T = frame.T_world_camera if frame.T_world_camera is not None else np.eye(4)
        up = -T[:3, 1]  # OpenCV cameras: image up is -y
        centre = frame.positions.mean(0).astype(np.float64)
        distance = float(np.linalg.norm(centre - T[:3, 3])) or 1.0
        self.server.scene.set_up_direction(tuple(float(x) for x in up))
        # behind, above and to the side of the data's camera, so its frustum and the flow are both in view
        self.server.initial_camera.position = T[:3, 3] + distance * (-0.4 * T[:3, 2] + 0.3 * up + 0.4 * T[:3, 0])
        self.server.initial_camera.look_at = centre
        self.server.initial_camera.up = up

    def flows(self) -> dict[str, np.ndarray | None]:
        """Per-point GT, predicted and error flow of the current frame (world frame)."""
        frame = self.frame
        error = None
        if frame is not None and frame.gt_flow is not None and frame.pred_flow is not None:
            error = frame.pred_flow - frame.gt_flow
        return {"gt": None if frame is None else frame.gt_flow, "pred": None if frame is None else frame.pred_flow,
                "error": error}

    def _redraw(self) -> None:
        frame = self.frame
        if frame is None:
            return
        flows = self.flows()
        largest = max((float(np.linalg.norm(f, axis=1).max()) for f in flows.values() if f is not None and len(f)),
                      default=0.0)
        if self.auto_scale.value and largest > 0:
            extent = float(np.linalg.norm(frame.positions.max(0) - frame.positions.min(0))) if len(frame.positions) else 1.0
            # the longest arrow about a tenth of the scene, on a 1-2-5 scale
            self.arrow_scale.value = nice_scale(0.1 * extent / largest)
        self.scale = float(self.arrow_scale.value)
        mode = self.color_by.value
        colors = frame.colors
        key = {"gt flow": "gt", "predicted flow": "pred", "flow error": "error"}.get(mode)
        if key is not None and flows[key] is not None:
            colors = to_uint8(flow_to_rgb(torch.from_numpy(flows[key]), channel_dim=-1)[0])
        with self.server.atomic():
            self.cloud.points = frame.positions
            self.cloud.colors = colors
            for key, handle in self.segments.items():
                flow = flows[key]
                visible = bool(self.show[key].value) and flow is not None and self.arrow_idx.size > 0
                if visible:
                    start = frame.positions[self.arrow_idx]
                    handle.points = np.stack([start, start + self.scale * flow[self.arrow_idx]], axis=1)
                handle.visible = visible
            if frame.image is not None and frame.T_world_camera is not None and frame.intrinsics is not None:
                K = frame.intrinsics
                self.camera.fov = 2 * math.atan(0.5 * K.height / K.fy)
                self.camera.aspect = K.width / K.height
                self.camera.image = frame.image
                self.camera.wxyz = _wxyz_from_matrix(frame.T_world_camera[:3, :3])
                self.camera.position = frame.T_world_camera[:3, 3]
                self.camera.visible = True
        self.legend.content = (f"**Arrows x{self.scale:g}**: 1 cm of flow is drawn {self.scale:g} cm long. "
                               f"Largest flow {largest * 100:.2f} cm. Green GT, blue predicted, red error.")
