"""Lazy, headless import of MuJoCo.

``pcflow`` must import without MuJoCo, so every sim module gets the module
from ``import_mujoco`` at call time. ``MUJOCO_GL`` must be set before
MuJoCo is first imported; OSMesa renders without a display or GPU. It is set
when ``pcflow.sim`` is imported, so ``import pcflow.sim; import mujoco`` works.
"""

from __future__ import annotations

import functools
import os
import sys
from types import ModuleType

from pcflow._optional import require

#: whether MuJoCo was imported before pcflow.sim could choose its GL backend
IMPORTED_BEFORE_BACKEND = "mujoco" in sys.modules and "MUJOCO_GL" not in os.environ
os.environ.setdefault("MUJOCO_GL", "osmesa")


def import_mujoco() -> ModuleType:
    """Import MuJoCo with ``MUJOCO_GL=osmesa`` unless the user chose a backend."""
    return require("mujoco")


@functools.cache
def _close_frees_gl_context_first() -> bool:
    """Whether ``mujoco.Renderer.close`` destroys its GL context before freeing its ``MjrContext`` (MuJoCo < 4)."""
    return int(import_mujoco().__version__.split(".")[0]) < 4


def close_renderer(renderer) -> None:
    """Close a ``mujoco.Renderer`` without damaging the other renderers alive in the process.

    Why: MuJoCo 3.x's ``Renderer.close`` destroys its GL context first and
    only then frees its ``MjrContext``, and ``mjr_freeContext`` deletes the
    offscreen framebuffer, renderbuffers and textures *by GL name* in whatever
    context is current at that moment. Each context numbers its objects from
    1, so closing renderer A while renderer B's context is current (B was
    created or rendered after A: ``camera = MujocoRGBDCamera(...)`` a second
    time, or A garbage-collected late) deletes B's framebuffer. B then renders
    into nothing and reads back garbage: RGB and depth noise, and segmentation
    ids in the millions, so ``Renderer.render`` fails with ``IndexError: index
    12166080 is out of bounds``. Measured on 3.3.7 (OSMesa): after ``A.close()``,
    ``glIsFramebuffer(B.offFBO)`` is false; on 4.0.1 it stays true, since 4.x
    frees the ``MjrContext`` inside its own context (``as_current()``).

    So on MuJoCo 3.x make the renderer's own context current and free its
    ``MjrContext`` there, as 4.x does, before ``close`` destroys the context
    (every backend unbinds a current context before destroying it). That
    leaves no context current; ``Renderer.render`` makes its own current
    first, so other renderers are unaffected. MuJoCo 4.x: plain ``close``.
    """
    if _close_frees_gl_context_first():
        gl_context = getattr(renderer, "_gl_context", None)
        mjr_context = getattr(renderer, "_mjr_context", None)
        if gl_context is not None and mjr_context is not None:
            gl_context.make_current()
            mjr_context.free()
            renderer._mjr_context = None  # close() would free it again, in no context
    renderer.close()
