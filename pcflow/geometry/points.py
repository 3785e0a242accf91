"""A batch of point clouds in packed form, after PyTorch3D's ``Pointclouds``.

Layout (``P`` points in all, ``B`` clouds):

* ``positions`` ``(P, 3)`` float, metres;
* ``batch_idx`` ``(P,)`` int64, the cloud of each point, **non-decreasing**
  (the points of cloud ``b`` are one contiguous block);
* ``pixel_idx`` ``(P,)`` int64 or ``None``: the row-major pixel ``v * W + u`` of
  the source image (``image_size = (H, W)``) each point was unprojected from;
* ``attributes``: named per-point tensors with ``P`` rows, e.g. ``colors``
  ``(P, 3)`` in ``[0, 1]``, ``flow`` ``(P, 3)`` metres, ``features`` ``(P, F)``.

The padded form ``(B, N_max, C)`` with a ``(B, N_max)`` mask is available from
``PointCloud.padded``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import InitVar, dataclass, field

import numpy as np
import torch

from pcflow._checks import check_int, check_tensor, check_transforms
from pcflow.geometry.camera import CameraIntrinsics, check_intrinsics, flip_horizontal, mirror_poses, world_reflection
from pcflow.geometry.splat import splat_pixels, splat_zbuffer
from pcflow.io import to_uint8

__all__ = ["PointCloud", "Voxelization"]

#: Attributes that are directions/displacements: a rigid transform rotates them
#: (and does not translate them).
VECTOR_ATTRIBUTES = ("flow", "normals")


@dataclass
class Voxelization:
    """Points grouped into voxels of one batch.

    Attributes:
        coords: ``(V, 4)`` int32 ``[batch, i, j, k]`` integer voxel coordinates,
            ``floor(position / voxel_size)`` (the layout MinkowskiEngine takes).
        point_to_voxel: ``(P,)`` int64 voxel of each point.
        counts: ``(V,)`` int64 points per voxel.
        voxel_size: edge length in metres.
    """

    coords: torch.Tensor
    point_to_voxel: torch.Tensor
    counts: torch.Tensor
    voxel_size: float

    @property
    def num_voxels(self) -> int:
        return self.coords.shape[0]

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """``(P, C)`` per-point values to ``(V, C)`` per-voxel means."""
        check_tensor("values", values, (self.point_to_voxel.shape[0], None), floating=True)
        out = torch.zeros(self.num_voxels, values.shape[1], dtype=values.dtype, device=values.device)
        out.index_add_(0, self.point_to_voxel, values)
        return out / self.counts.to(values)[:, None]

    def gather(self, voxel_values: torch.Tensor) -> torch.Tensor:
        """``(V, C)`` per-voxel values to ``(P, C)`` per-point values."""
        check_tensor("voxel_values", voxel_values, (self.num_voxels, None))
        return voxel_values[self.point_to_voxel]


@dataclass
class PointCloud:
    """A batch of ``B`` point clouds, packed. See the module docstring for layouts.

    ``intrinsics`` and ``T_world_camera`` are carried along when the cloud came
    from an ``RGBDFrame``: positions are then in that camera's frame.

    ``check_invariants=False`` skips the checks that read the data (finite
    positions, ``batch_idx`` sorted and in range, ``pixel_idx`` in range,
    ``T_world_camera`` finite and rigid), as ``torch.sparse_coo_tensor`` does;
    pcflow passes it only for tensors it derived from checked ones (they cost
    more than unprojection itself). Shapes, dtypes and the camera metadata's
    types and sizes are always checked.

    ``T_world_camera`` must be rigid (see ``pcflow._checks.check_rigid``)
    unless the keyword-only ``check_rigid=False``, which the cloud keeps (in
    ``replace``, indexing, ``to_world``).
    """

    positions: torch.Tensor
    batch_idx: torch.Tensor
    batch_size: int
    pixel_idx: torch.Tensor | None = None
    image_size: tuple[int, int] | None = None
    attributes: dict[str, torch.Tensor] = field(default_factory=dict)
    intrinsics: CameraIntrinsics | tuple[CameraIntrinsics, ...] | None = None
    T_world_camera: torch.Tensor | None = None
    check_invariants: InitVar[bool] = True
    check_rigid: bool = field(default=True, kw_only=True)

    def __post_init__(self, check_invariants: bool) -> None:
        check_tensor("positions", self.positions, ("P", 3), floating=True)
        P = self.positions.shape[0]
        check_tensor("batch_idx", self.batch_idx, (P,), dtypes=(torch.int64,))
        if self.batch_idx.device != self.positions.device:
            raise ValueError(f"batch_idx is on {self.batch_idx.device} but positions on {self.positions.device}")
        self.batch_size = check_int("batch_size", self.batch_size)
        if check_invariants:
            if not bool(torch.isfinite(self.positions).all()):
                raise ValueError("positions must be finite (drop NaN/inf points first)")
            if P and (int(self.batch_idx[0]) < 0 or int(self.batch_idx[-1]) >= self.batch_size):
                raise ValueError(f"batch_idx must lie in [0, {self.batch_size}), got range "
                                 f"[{int(self.batch_idx.min())}, {int(self.batch_idx.max())}]")
            if P > 1 and bool((self.batch_idx[1:] < self.batch_idx[:-1]).any()):
                raise ValueError("batch_idx must be non-decreasing (points grouped by cloud)")
        if self.image_size is not None:
            if not (isinstance(self.image_size, (tuple, list, torch.Size)) and len(self.image_size) == 2):
                raise ValueError(f"image_size must be a (height, width) pair, got {self.image_size!r}")
            self.image_size = (check_int("image_size height", self.image_size[0]),
                               check_int("image_size width", self.image_size[1]))
        if self.pixel_idx is not None:
            check_tensor("pixel_idx", self.pixel_idx, (P,), dtypes=(torch.int64,))
            if self.image_size is None:
                raise ValueError("image_size (H, W) is required with pixel_idx")
            if check_invariants and P:
                H, W = self.image_size
                lo, hi = (int(x) for x in torch.aminmax(self.pixel_idx))
                if lo < 0 or hi >= H * W:
                    raise ValueError(f"pixel_idx must lie in [0, {H * W}) (row-major v * W + u of a {H}x{W} image), "
                                     f"got range [{lo}, {hi}]: is image_size (height, width) right?")
        for name, value in self.attributes.items():
            if not isinstance(value, torch.Tensor) or value.ndim == 0 or value.shape[0] != P:
                shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
                raise ValueError(f"attribute {name!r} must be a tensor with {P} rows (one per point), got {shape}")
        if self.intrinsics is not None:
            self.intrinsics = check_intrinsics("intrinsics", self.intrinsics, self.batch_size, self.image_size,
                                               "image_size")
        if self.T_world_camera is not None:
            check_transforms("T_world_camera", self.T_world_camera, self.batch_size, rigid=self.check_rigid,
                             values=check_invariants)

    # ------------------------------------------------------------- builders
    @classmethod
    def from_list(cls, positions: Sequence[torch.Tensor], **attributes: Sequence[torch.Tensor]) -> PointCloud:
        """From per-cloud ``(N_i, 3)`` tensors (and per-cloud attribute tensors)."""
        if isinstance(positions, torch.Tensor) or len(positions) == 0:
            raise ValueError("positions must hold at least one cloud (a sequence of (N_i, 3) tensors; "
                             "PointCloud.from_padded takes one (B, N, 3) tensor)")
        for i, p in enumerate(positions):
            check_tensor(f"positions[{i}]", p, ("N", 3), floating=True)
        lengths = torch.tensor([len(p) for p in positions])
        device = positions[0].device
        batch_idx = torch.repeat_interleave(torch.arange(len(positions), device=device), lengths.to(device))
        packed = {name: torch.cat(list(vals)) for name, vals in attributes.items()}
        for name, vals in attributes.items():
            if [len(v) for v in vals] != lengths.tolist():
                raise ValueError(f"attribute {name!r} must have the same per-cloud lengths as positions")
        return cls(torch.cat(list(positions)), batch_idx, len(positions), attributes=packed)

    @classmethod
    def from_padded(
        cls, positions: torch.Tensor, mask: torch.Tensor | None = None, **attributes: torch.Tensor
    ) -> PointCloud:
        """From ``(B, N, 3)`` padded positions, a ``(B, N)`` bool mask of real points
        (all real if omitted) and ``(B, N, C)`` padded attributes."""
        check_tensor("positions", positions, ("B", "N", 3), floating=True)
        B, N = positions.shape[:2]
        if mask is None:
            mask = torch.ones(B, N, dtype=torch.bool, device=positions.device)
        check_tensor("mask", mask, (B, N), dtypes=(torch.bool,))
        batch_idx = torch.arange(B, device=positions.device)[:, None].expand(B, N)[mask]
        packed = {}
        for name, value in attributes.items():
            if value.shape[:2] != (B, N):
                raise ValueError(f"attribute {name!r} must have shape ({B}, {N}, ...), got {tuple(value.shape)}")
            packed[name] = value[mask]
        return cls(positions[mask], batch_idx, B, attributes=packed)

    @classmethod
    def from_open3d(cls, clouds) -> PointCloud:
        """From one or several Open3D clouds (legacy ``geometry.PointCloud`` or
        tensor ``t.geometry.PointCloud``). Colours and normals come along."""
        import open3d as o3d

        if isinstance(clouds, (o3d.geometry.PointCloud, o3d.t.geometry.PointCloud)):
            clouds = [clouds]
        positions, colors, normals = [], [], []
        for i, pcd in enumerate(clouds):
            if isinstance(pcd, o3d.t.geometry.PointCloud):
                pcd = pcd.to_legacy()
            if not isinstance(pcd, o3d.geometry.PointCloud):
                raise ValueError(f"clouds[{i}] must be an Open3D PointCloud, got {type(pcd).__name__}")
            positions.append(torch.from_numpy(np.asarray(pcd.points, dtype=np.float32).copy()))
            colors.append(torch.from_numpy(np.asarray(pcd.colors, dtype=np.float32).copy()) if pcd.has_colors() else None)
            normals.append(torch.from_numpy(np.asarray(pcd.normals, dtype=np.float32).copy()) if pcd.has_normals() else None)
        attributes = {}
        for name, vals in (("colors", colors), ("normals", normals)):
            if all(v is not None for v in vals):
                attributes[name] = vals
        return cls.from_list(positions, **attributes)

    # ---------------------------------------------------------------- sizes
    @property
    def num_points(self) -> int:
        return self.positions.shape[0]

    @property
    def device(self) -> torch.device:
        return self.positions.device

    def num_points_per_cloud(self) -> torch.Tensor:
        """``(B,)`` int64 point counts."""
        return torch.bincount(self.batch_idx, minlength=self.batch_size)

    def cloud_offsets(self) -> torch.Tensor:
        """``(B + 1,)`` int64: cloud ``b`` is ``packed[offsets[b]:offsets[b+1]]``."""
        counts = self.num_points_per_cloud()
        return torch.cat([counts.new_zeros(1), counts.cumsum(0)])

    def __len__(self) -> int:
        return self.batch_size

    # ------------------------------------------------------------ accessors
    def attribute(self, name: str) -> torch.Tensor:
        """The ``(P, C)`` per-point attribute ``name`` (``"positions"`` too)."""
        if name == "positions":
            return self.positions
        if name not in self.attributes:
            raise KeyError(f"no attribute {name!r}; this cloud has {sorted(self.attributes)}")
        return self.attributes[name]

    def __getitem__(self, index) -> PointCloud:
        """Clouds by int, slice, index sequence/tensor or bool mask, as a batch (an int gives a batch of one).

        The selected clouds keep their order of selection; every per-point
        tensor, ``intrinsics`` and ``T_world_camera`` follow.
        """
        if isinstance(index, (int, np.integer)) and not isinstance(index, bool):
            if not -self.batch_size <= index < self.batch_size:
                raise IndexError(f"cloud index {index} out of range for batch size {self.batch_size}")
            chosen = [int(index) % self.batch_size]
        else:
            chosen = torch.arange(self.batch_size)[index].reshape(-1).tolist()
        new_id = torch.full((self.batch_size,), -1, dtype=torch.int64)
        new_id[torch.tensor(chosen, dtype=torch.int64)] = torch.arange(len(chosen))
        if len(set(chosen)) != len(chosen):
            raise IndexError(f"each cloud can be selected once, got {chosen}")
        point_id = new_id.to(self.device)[self.batch_idx]
        order = torch.nonzero(point_id >= 0).squeeze(1)
        order = order[torch.argsort(point_id[order], stable=True)]
        intrinsics = self.intrinsics
        if isinstance(intrinsics, tuple):
            intrinsics = intrinsics[chosen[0]] if len(chosen) == 1 else tuple(intrinsics[i] for i in chosen)
        T = self.T_world_camera
        if T is not None and T.ndim == 3:
            T = T[[i % T.shape[0] for i in chosen]]
            T = T[0] if len(chosen) == 1 else T
        return PointCloud(
            positions=self.positions[order], batch_idx=point_id[order], batch_size=len(chosen),
            pixel_idx=None if self.pixel_idx is None else self.pixel_idx[order], image_size=self.image_size,
            attributes={k: v[order] for k, v in self.attributes.items()}, intrinsics=intrinsics, T_world_camera=T,
            check_invariants=False, check_rigid=self.check_rigid,
        )

    def _values(self, values: torch.Tensor | str) -> torch.Tensor:
        values = self.attribute(values) if isinstance(values, str) else values
        if values.shape[0] != self.num_points:
            raise ValueError(f"values must have {self.num_points} rows (one per point), got {values.shape[0]}")
        return values

    def replace(self, **changes) -> PointCloud:
        """A copy with some fields replaced (tensors are shared, not copied)."""
        fields = dict(
            positions=self.positions, batch_idx=self.batch_idx, batch_size=self.batch_size,
            pixel_idx=self.pixel_idx, image_size=self.image_size, attributes=dict(self.attributes),
            intrinsics=self.intrinsics, T_world_camera=self.T_world_camera, check_rigid=self.check_rigid,
        )
        fields.update(changes)
        geometry_changed = bool({"positions", "batch_idx", "batch_size"} & changes.keys())
        return PointCloud(**fields, check_invariants=geometry_changed)

    def mirror(self, world_normal) -> PointCloud:
        """This cloud as the reflected cameras of ``mirror`` see it: the
        world reflected in the plane ``n . x = 0``. Camera-frame ``x`` is negated, ``pixel_idx`` moves to
        the mirrored column ``W - 1 - u``, the intrinsics flip (``CameraIntrinsics.flip_horizontal``) and
        ``T_world_camera`` becomes ``mirror_poses``'s (kept None when None). The
        point order and the attributes are kept as they are: reflect a vector attribute (flow) yourself."""
        world_reflection(world_normal)  # refuses a bad plane even for a cloud without poses
        positions = self.positions * self.positions.new_tensor([-1.0, 1.0, 1.0])
        pixel_idx = None
        if self.pixel_idx is not None:
            W = self.image_size[1]
            pixel_idx = self.pixel_idx - self.pixel_idx % W + (W - 1 - self.pixel_idx % W)
        intrinsics = None if self.intrinsics is None else flip_horizontal(self.intrinsics)
        T = None if self.T_world_camera is None else mirror_poses(self.T_world_camera, world_normal)
        return PointCloud(positions, self.batch_idx, self.batch_size, pixel_idx, self.image_size, dict(self.attributes),
                          intrinsics, T, check_invariants=False, check_rigid=self.check_rigid)

    def with_attributes(self, **attributes: torch.Tensor) -> PointCloud:
        """A copy with attributes added or replaced."""
        return self.replace(attributes={**self.attributes, **attributes})

    def to(self, device=None, dtype: torch.dtype | None = None) -> PointCloud:
        """Move to ``device``; ``dtype`` casts the floating-point tensors."""
        def move(t):
            if t is None:
                return None
            return t.to(device=device, dtype=dtype if t.is_floating_point() else None)

        return self.replace(
            positions=move(self.positions), batch_idx=move(self.batch_idx), pixel_idx=move(self.pixel_idx),
            attributes={k: move(v) for k, v in self.attributes.items()}, T_world_camera=move(self.T_world_camera),
        )

    def split(self, values: torch.Tensor | str = "positions") -> list[torch.Tensor]:
        """Per-cloud tensors of ``values`` (an attribute name or ``(P, ...)`` tensor)."""
        return list(torch.split(self._values(values), self.num_points_per_cloud().tolist()))

    def padded(self, values: torch.Tensor | str = "positions", fill: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Padded ``(B, N_max, ...)`` values and the ``(B, N_max)`` bool mask of real points."""
        values = self._values(values)
        counts = self.num_points_per_cloud()
        n_max = int(counts.max())
        offsets = torch.cat([counts.new_zeros(1), counts.cumsum(0)[:-1]])
        slot = torch.arange(self.num_points, device=self.device) - offsets[self.batch_idx]
        out = values.new_full((self.batch_size, n_max, *values.shape[1:]), fill)
        out[self.batch_idx, slot] = values
        mask = torch.zeros(self.batch_size, n_max, dtype=torch.bool, device=self.device)
        mask[self.batch_idx, slot] = True
        return out, mask

    # ------------------------------------------------------------- geometry
    def _per_point_transform(self, T: torch.Tensor, name: str, check_rigid: bool) -> torch.Tensor:
        T = check_transforms(name, T, self.batch_size, rigid=check_rigid).to(self.positions)
        if T.ndim == 3 and T.shape[0] == self.batch_size and self.batch_size > 1:
            return T[self.batch_idx]
        return T.reshape(4, 4) if T.ndim == 3 else T

    def transform(
        self, T: torch.Tensor, vector_attributes: Iterable[str] = VECTOR_ATTRIBUTES, check_rigid: bool = True,
        name: str = "T",
    ) -> PointCloud:
        """Apply ``(4, 4)`` (all clouds) or ``(B, 4, 4)`` (per cloud) rigid transforms.

        Positions are rotated and translated; attributes named in
        ``vector_attributes`` (flow, normals) are rotated only. Camera metadata
        (``pixel_idx``, ``intrinsics``) is dropped, since positions no longer
        live in that camera's frame. ``T`` must be rigid unless
        ``check_rigid=False`` (then vector attributes get the same linear map);
        ``name`` names it in error messages.
        """
        T = self._per_point_transform(T, name, check_rigid)
        R, t = T[..., :3, :3], T[..., :3, 3]

        def rotate(x):
            return torch.einsum("...ij,...j->...i", R, x) if R.ndim == 3 else x @ R.T

        attributes = dict(self.attributes)
        for name in vector_attributes:
            if name in attributes:
                attributes[name] = rotate(attributes[name].to(self.positions)).to(attributes[name].dtype)
        return self.replace(positions=rotate(self.positions) + t, attributes=attributes,
                            pixel_idx=None, image_size=None, intrinsics=None, T_world_camera=None)

    def to_world(self) -> PointCloud:
        """Positions (and vector attributes) in the world frame via ``T_world_camera``."""
        if self.T_world_camera is None:
            raise ValueError("this cloud has no T_world_camera")
        return self.transform(self.T_world_camera, check_rigid=self.check_rigid, name="T_world_camera")

    def offset(self, flow: torch.Tensor | str = "flow") -> PointCloud:
        """The cloud with every point moved by ``flow`` ``(P, 3)`` (or an attribute name).

        Camera metadata is kept: the moved points are still in the same frame.
        """
        flow = self._values(flow)
        check_tensor("flow", flow, (self.num_points, 3), floating=True)
        return self.replace(positions=self.positions + flow.to(self.positions))

    def voxelize(self, voxel_size: float) -> Voxelization:
        """Group points into cubic voxels of edge ``voxel_size`` (metres), per cloud."""
        if not (isinstance(voxel_size, (int, float)) and voxel_size > 0 and np.isfinite(voxel_size)):
            raise ValueError(f"voxel_size must be a positive finite number, got {voxel_size!r}")
        if self.num_points == 0:
            raise ValueError("cannot voxelize an empty point cloud")
        grid = torch.floor(self.positions / voxel_size).to(torch.int64)
        lo = grid.min(0).values
        span = grid.max(0).values - lo + 1
        g = grid - lo
        # One int64 key per (batch, i, j, k): unique on a 1-D key is much faster
        # than unique over rows.
        if self.batch_size * math.prod(span.tolist()) >= 2**62:  # Python ints: no int64 overflow
            raise ValueError(f"voxel grid too large ({span.tolist()} voxels per cloud); use a larger voxel_size")
        key = ((self.batch_idx * span[0] + g[:, 0]) * span[1] + g[:, 1]) * span[2] + g[:, 2]
        unique_key, point_to_voxel, counts = torch.unique(key, return_inverse=True, return_counts=True)
        k = unique_key % span[2]
        rest = unique_key // span[2]
        j = rest % span[1]
        rest = rest // span[1]
        i = rest % span[0]
        b = rest // span[0]
        coords = torch.stack([b, i + lo[0], j + lo[1], k + lo[2]], dim=1).to(torch.int32)
        return Voxelization(coords=coords, point_to_voxel=point_to_voxel, counts=counts, voxel_size=float(voxel_size))

    # -------------------------------------------------------------- splatting
    def sample_image(self, image: torch.Tensor) -> torch.Tensor:
        """An image's values at each point's source pixel, ``(P, C)``: the inverse of ``splat``.

        ``image``: ``(B, C, H, W)`` on this cloud's image grid (a flow image, colours).
        """
        if self.pixel_idx is None or self.image_size is None:
            raise ValueError("sample_image needs pixel_idx and image_size (a cloud made by RGBDFrame.to_points)")
        check_tensor("image", image, (self.batch_size, "C", *self.image_size))
        return image.reshape(self.batch_size, image.shape[1], -1)[self.batch_idx, :, self.pixel_idx]

    def splat(self, values: torch.Tensor | str, fill: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-point ``values`` back onto the source image grid, exactly.

        Returns ``(B, C, H, W)`` values and a ``(B, 1, H, W)`` bool mask.
        """
        if self.pixel_idx is None or self.image_size is None:
            raise ValueError("splat needs pixel_idx and image_size (a cloud made by RGBDFrame.to_points)")
        values = self._values(values)
        values = values[:, None] if values.ndim == 1 else values
        return splat_pixels(values, self.batch_idx, self.pixel_idx, self.batch_size, *self.image_size, fill=fill)

    def render_depth(
        self, intrinsics: CameraIntrinsics | tuple[CameraIntrinsics, ...] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Z-buffer the points into ``intrinsics`` (default: the source camera).

        Positions must be in that camera's frame. Returns ``(B, 1, H, W)`` depth
        (0 where empty) and the ``(B, 1, H, W)`` hit mask.
        """
        intrinsics = intrinsics if intrinsics is not None else self.intrinsics
        if intrinsics is None:
            raise ValueError("render_depth needs intrinsics (none given and the cloud carries none)")
        _, hit, depth = splat_zbuffer(self.positions, self.positions[:, 2:], self.batch_idx, self.batch_size, intrinsics)
        return depth, hit

    # ---------------------------------------------------------------- interop
    def to_open3d(self, index: int = 0, tensor: bool = False):
        """Cloud ``index`` as an Open3D cloud: legacy ``geometry.PointCloud``, or
        ``t.geometry.PointCloud`` with ``tensor=True`` (which also carries every
        other attribute, e.g. ``flow``)."""
        import open3d as o3d

        one = self[index]
        xyz = one.positions.detach().cpu().numpy()
        if tensor:
            pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz.astype(np.float32)))
            for name, value in one.attributes.items():
                pcd.point[name] = o3d.core.Tensor(value.detach().cpu().numpy().astype(np.float32))
            return pcd
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
        if "colors" in one.attributes:
            pcd.colors = o3d.utility.Vector3dVector(one.attributes["colors"].detach().cpu().double().numpy())
        if "normals" in one.attributes:
            pcd.normals = o3d.utility.Vector3dVector(one.attributes["normals"].detach().cpu().double().numpy())
        return pcd

    def to_trimesh(self, index: int = 0):
        """Cloud ``index`` as a ``trimesh.PointCloud`` (colours as uint8 RGBA)."""
        import trimesh

        one = self[index]
        colors = None
        if "colors" in one.attributes:
            rgb = to_uint8(one.attributes["colors"])
            colors = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
        return trimesh.PointCloud(one.positions.detach().cpu().numpy(), colors=colors)

    def __repr__(self) -> str:
        attrs = ", ".join(f"{k}{tuple(v.shape[1:])}" for k, v in self.attributes.items())
        return (f"PointCloud(batch_size={self.batch_size}, num_points={self.num_points}, "
                f"image_size={self.image_size}, attributes=[{attrs}])")
