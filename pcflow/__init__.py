"""pcflow: point-cloud-centric RGB-D world models (FlowDreamer) for robot manipulation.

Importing ``pcflow`` loads torch and numpy only; Open3D, trimesh and the heavy
optional parts (diffusers, MinkowskiEngine, mujoco, viser) load when used.
"""

from pcflow.camera import CameraIntrinsics, pixel_rays, project_points, unproject_depth
from pcflow.flow import flow_to_rgb, rgb_to_flow, rigid_body_flow
from pcflow.frames import RGBDFrame
from pcflow.points import PointCloud, Voxelization
from pcflow.splat import splat_pixels, splat_zbuffer

__version__ = "0.1.0"

__all__ = [
    "CameraIntrinsics",
    "PointCloud",
    "RGBDFrame",
    "Voxelization",
    "flow_to_rgb",
    "pixel_rays",
    "project_points",
    "rgb_to_flow",
    "rigid_body_flow",
    "splat_pixels",
    "splat_zbuffer",
    "unproject_depth",
]
