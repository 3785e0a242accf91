"""Ray-cast RGB-D renders of rigid triangle-mesh scenes, with segmentation.

A small, exact renderer (Open3D's ``RaycastingScene``) for scenes of rigid
bodies given as trimesh meshes. Depth is exact along each pixel's ray, so it is
the reference that the geometry core and the demo are checked against. Physics
simulation lives in ``pcflow.sim`` (MuJoCo); this module needs none.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from pcflow._checks import check_transforms
from pcflow.geometry.camera import CameraIntrinsics, check_intrinsics, pixel_rays
from pcflow.geometry.frames import RGBDFrame

__all__ = ["MeshScene", "look_at", "move_about_origins", "planar_pose", "tabletop_scene"]


def planar_pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """``(4, 4)`` float64: a rotation by ``yaw`` radians about the z axis, then the translation ``(x, y, z)``."""
    c, s = math.cos(yaw), math.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    pose[:3, 3] = x, y, z
    return pose


def move_about_origins(poses: torch.Tensor, motions: torch.Tensor) -> torch.Tensor:
    """Body poses ``(N, 4, 4)`` after per-body ``motions`` ``(N, 4, 4)``, each rotating its body about the
    body's own origin and translating it: ``R' = M_R R``, ``p' = p + M_t`` (an identity motion keeps a body)."""
    moved = poses.clone()
    moved[:, :3, :3] = motions[:, :3, :3] @ poses[:, :3, :3]
    moved[:, :3, 3] = poses[:, :3, 3] + motions[:, :3, 3]
    return moved


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> torch.Tensor:
    """``(4, 4)`` float32 ``T_world_camera`` of an OpenCV camera at ``eye`` looking at ``target``.

    ``up`` is the world direction that appears up in the image (image y points down).
    """
    eye, target, up = (np.asarray(x, dtype=np.float64) for x in (eye, target, up))
    z = target - eye
    if np.linalg.norm(z) == 0:
        raise ValueError("eye and target must differ")
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("up must not be parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return torch.from_numpy(T).float()


@dataclass
class MeshScene:
    """Rigid bodies: mesh ``i`` (in its body frame) placed by ``poses[i]`` (body-to-world).

    Attributes:
        meshes: trimesh meshes, one per body.
        colors: ``(N, 3)`` float RGB in ``[0, 1]`` per body.
    """

    meshes: list
    colors: np.ndarray

    def __post_init__(self) -> None:
        self.colors = np.asarray(self.colors, dtype=np.float32)
        if self.colors.shape != (len(self.meshes), 3):
            raise ValueError(f"colors must have shape ({len(self.meshes)}, 3), got {self.colors.shape}")

    @property
    def num_bodies(self) -> int:
        return len(self.meshes)

    def render(
        self,
        poses: torch.Tensor,
        intrinsics: CameraIntrinsics,
        T_world_camera: torch.Tensor,
        light_dir=(0.3, -0.2, 1.0),
    ) -> tuple[RGBDFrame, torch.Tensor]:
        """Render one frame.

        Args:
            poses: ``(N, 4, 4)`` body-to-world poses.
            intrinsics: the camera.
            T_world_camera: ``(4, 4)`` camera-to-world pose (OpenCV frame).

        Returns:
            a one-sample ``RGBDFrame`` (Lambertian-shaded colours, exact z
            depth, 0 where a ray hits nothing) and ``(1, 1, H, W)`` int64 body id
            per pixel (``-1`` for background).
        """
        import open3d as o3d

        poses = torch.as_tensor(poses, dtype=torch.float64)
        if poses.shape != (self.num_bodies, 4, 4):
            raise ValueError(f"poses must have shape ({self.num_bodies}, 4, 4), got {tuple(poses.shape)}")
        check_transforms("poses", poses)  # rigid bodies: a scaled pose would render a scaled mesh
        check_intrinsics("intrinsics", intrinsics, single=True)
        T = torch.as_tensor(T_world_camera, dtype=torch.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_world_camera must have shape (4, 4) (one camera), got {tuple(T.shape)}")
        check_transforms("T_world_camera", T)
        scene = o3d.t.geometry.RaycastingScene()
        for mesh, pose in zip(self.meshes, poses.numpy()):
            vertices = np.asarray(mesh.vertices) @ pose[:3, :3].T + pose[:3, 3]
            scene.add_triangles(
                o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32))
            )
        H, W = intrinsics.height, intrinsics.width
        # Unnormalised directions R K^-1 [u v 1]: the hit distance is then the z depth.
        directions = pixel_rays(intrinsics, dtype=torch.float64) @ T[:3, :3].T
        origins = T[:3, 3].expand_as(directions)
        rays = torch.cat([origins, directions], dim=1).float().numpy()
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        depth = hit["t_hit"].numpy()
        ids = hit["geometry_ids"].numpy().astype(np.int64)
        valid = np.isfinite(depth)
        ids[~valid] = -1
        depth = np.where(valid, depth, 0.0).astype(np.float32)
        normals = hit["primitive_normals"].numpy()
        light = np.asarray(light_dir, dtype=np.float64)
        light /= np.linalg.norm(light)
        shade = 0.35 + 0.65 * np.abs(normals @ light)
        rgb = np.zeros((H * W, 3), dtype=np.float32)
        rgb[valid] = self.colors[ids[valid]] * shade[valid, None]
        frame = RGBDFrame(
            torch.from_numpy(rgb.reshape(H, W, 3)).permute(2, 0, 1)[None].contiguous(),
            torch.from_numpy(depth.reshape(1, 1, H, W)),
            intrinsics,
            T.float()[None],
        )
        return frame, torch.from_numpy(ids.reshape(1, 1, H, W))


def tabletop_scene(seed: int = 0, num_objects: int = 3) -> tuple[MeshScene, torch.Tensor]:
    """A table (body 0, static) with ``num_objects`` boxes, spheres and cylinders on it.

    Returns the scene and ``(N, 4, 4)`` initial poses; deterministic per ``seed``.
    """
    import trimesh

    if not 1 <= num_objects <= 8:
        raise ValueError(f"num_objects must lie in [1, 8], got {num_objects}")
    rng = np.random.default_rng(seed)
    table = trimesh.creation.box(extents=(1.2, 0.9, 0.05))
    meshes, colors = [table], [(0.55, 0.45, 0.35)]
    poses = [np.eye(4)]
    poses[0][2, 3] = -0.025
    palette = [(0.85, 0.2, 0.2), (0.2, 0.7, 0.3), (0.2, 0.35, 0.85), (0.9, 0.8, 0.2),
               (0.7, 0.3, 0.8), (0.2, 0.8, 0.8), (0.95, 0.55, 0.15), (0.9, 0.9, 0.9)]
    for i in range(num_objects):
        kind = ("box", "sphere", "cylinder")[i % 3]
        size = rng.uniform(0.06, 0.12)
        if kind == "box":
            mesh = trimesh.creation.box(extents=(size, size * rng.uniform(0.7, 1.3), size))
        elif kind == "sphere":
            mesh = trimesh.creation.icosphere(subdivisions=3, radius=size / 2)
        else:
            mesh = trimesh.creation.cylinder(radius=size / 2, height=size, sections=32)
        pose = np.eye(4)
        yaw = rng.uniform(-np.pi, np.pi)
        pose[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
        pose[:3, 3] = [rng.uniform(-0.35, 0.35), rng.uniform(-0.25, 0.25), size / 2]
        meshes.append(mesh)
        colors.append(palette[i])
        poses.append(pose)
    return MeshScene(meshes, np.array(colors)), torch.from_numpy(np.stack(poses)).float()
