"""The optional dependencies: one table, and ``require`` to import one with an error that says how to get it.

Heavy or platform-bound packages are imported only where they are used (as
LeRobot does), so ``import pcflow`` stays light; every such import goes
through ``require``, and ``pcflow info`` lists the same table.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["OPTIONAL_PACKAGES", "require"]

#: import name -> (what it enables, how to install it)
OPTIONAL_PACKAGES: dict[str, tuple[str, str]] = {
    "open3d": ("3D interop and the reference geometry", "pip install open3d"),
    "trimesh": ("mesh / point-cloud interop", "pip install trimesh"),
    "MinkowskiEngine": ("the minkunet34b sparse-conv backbone",
                        "make setup (MinkowskiEngine 0.5.4 has no usable wheel on PyPI: scripts/build_minkowski.sh "
                        "builds and caches one; see docs/install.md)"),
    "diffusers": ("the diffusion stage (pcflow.models)", "pip install 'pcflow[diffusion]'"),
    "transformers": ("DINOv2 / CLIP metrics, depth from a Depth Anything model", "pip install 'pcflow[diffusion]'"),
    "mujoco": ("simulated tasks (pcflow.sim)",
               "pip install 'pcflow[sim]' (and, for headless rendering, an OSMesa library such as Debian's "
               "libosmesa6)"),
    "robosuite": ("the robosuite tasks (robosuite-lift, robosuite-push)",
                  "pip install 'pcflow[robosuite]' (robosuite 1.5 needs MuJoCo 3.x, not 4.x)"),
    "zarr": ("the episode store", "pip install 'pcflow[data]'"),
    "cv2": ("estimated scene flow, paper-format videos", "pip install 'pcflow[data]'"),
    "viser": ("the 3D inspection app", "pip install 'pcflow[viz]'"),
    "matplotlib": ("plots and the flow legend", "pip install 'pcflow[viz]'"),
    "tensorboard": ("pcflow train --tensorboard", "pip install 'pcflow[tensorboard]'"),
}


def require(name: str) -> ModuleType:
    """``import name`` (a key of ``OPTIONAL_PACKAGES``); if it is missing, an ``ImportError`` saying what
    needs it and how to install it, with the original failure."""
    purpose, install = OPTIONAL_PACKAGES[name]
    try:
        return importlib.import_module(name)
    except ImportError as error:
        raise ImportError(f"{purpose} needs {name}: {install}. The import failed with: {error}") from error
