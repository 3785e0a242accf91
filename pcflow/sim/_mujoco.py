"""Lazy, headless import of MuJoCo.

``pcflow`` must import without MuJoCo, so every sim module gets the module
from :func:`import_mujoco` at call time. ``MUJOCO_GL`` must be set before
MuJoCo is first imported; OSMesa renders without a display or GPU. It is set
when ``pcflow.sim`` is imported, so ``import pcflow.sim; import mujoco`` works.
"""

from __future__ import annotations

import os
import sys
from types import ModuleType

#: whether MuJoCo was imported before pcflow.sim could choose its GL backend
IMPORTED_BEFORE_BACKEND = "mujoco" in sys.modules and "MUJOCO_GL" not in os.environ
os.environ.setdefault("MUJOCO_GL", "osmesa")


def import_mujoco() -> ModuleType:
    """Import MuJoCo with ``MUJOCO_GL=osmesa`` unless the user chose a backend."""
    try:
        import mujoco
    except ImportError as error:  # pragma: no cover - depends on the install
        raise ImportError(
            "pcflow.sim needs MuJoCo: pip install 'pcflow[sim]' (and, for headless rendering, "
            "an OSMesa library such as Debian's libosmesa6)"
        ) from error
    return mujoco
