"""The dream view: drive a trained model from the browser, beside the real simulator when there is one.

``DreamView`` serves a viser app around a dreamer (``pcflow.models.dream.Dreamer``: ``step``,
``undo``, ``reset``, ``frame``, ``steps``, the action bounds) and, optionally, a real twin with the
same three verbs (``pcflow.jobs.dream.SimulatorTwin``: the simulator reset to the same state). The
panel holds one slider per action dimension within the model's bounds, a few canned directions,
Step / Run N / Undo / Reset, the sampler steps and Save. After each step the scene shows frame t
with the predicted flow as arrows (and the simulator's true flow beside it, and their error), the
imagined next cloud coloured by the predicted RGB, the real next cloud, the images, the step's wall
time and, with a real twin, the step's moving-point EPE / zero flow and moving-region PSNR.

Nothing here imports a model or a simulator: the job wires them (``pcflow dream``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

import numpy as np
import torch

from pcflow.geometry.flow import flow_to_rgb
from pcflow.geometry.frames import RGBDFrame
from pcflow.io import to_uint8_image
from pcflow.metrics import FlowErrors, masked_psnr, moving_region
from viz.app import FlowViewer

__all__ = ["DreamView", "step_scores"]

#: the point clouds beside the flow scene's: the imagined frame t+1 and the real one
NEXT_CLOUDS = {"imagined": "/dream/imagined_next", "real": "/dream/real_next"}


def step_scores(prediction_flow: torch.Tensor, imagined_next: torch.Tensor, real_previous: torch.Tensor,
                real_next: torch.Tensor, true_flow: torch.Tensor, true_valid: torch.Tensor) -> dict[str, float]:
    """One step's numbers against the real simulator: moving-point EPE (m), zero flow's and their ratio, on the
    pixels where the true flow is known; PSNR (dB) of the imagined frame on the real step's moving region.

    Args:
        prediction_flow, true_flow: ``(1, 3, H, W)`` metres; ``true_valid`` ``(1, 1, H, W)`` bool.
        imagined_next, real_previous, real_next: ``(1, 3, H, W)`` colours in ``[0, 1]``.
    """
    errors = FlowErrors().update(prediction_flow, true_flow, true_valid).summary()
    region = moving_region(real_previous, real_next, true_flow, true_valid)
    moving_psnr = float(masked_psnr(imagined_next, real_next, region)[0]) if region.any() else float("nan")
    return {"epe_moving_m": errors["epe_moving_m"], "zero_flow_epe_moving_m": errors["zero_flow_epe_moving_m"],
            "moving_ratio": errors["moving_ratio"], "psnr_moving": moving_psnr}


def _world_points(frame: RGBDFrame) -> tuple[np.ndarray, np.ndarray]:
    cloud = frame.to_points()
    colours = cloud.attributes["colors"].clamp(0, 1).mul(255).round().byte().numpy()
    return cloud.to_world().positions.numpy().astype(np.float32), colours


class DreamView(FlowViewer):
    """The dream app (see the module docstring).

    Args:
        dreamer: what imagines the steps.
        real: the real twin, or None (the dream runs alone).
        action_names: a label per action dimension (default ``a0, a1, ...``).
        action_unit: the actions' unit, shown with the sliders (e.g. ``m``).
        on_save: ``on_save(dreamer, real) -> str`` writes what was done and returns a line saying where
            (None: no Save button).
        Other arguments as ``FlowViewer``.
    """

    def __init__(self, dreamer, real=None, action_names: Sequence[str] | None = None, action_unit: str = "",
                 on_save: Callable[[object, object], str] | None = None, **viewer_kwargs) -> None:
        super().__init__(**viewer_kwargs)
        self.dreamer, self.real, self.on_save = dreamer, real, on_save
        self._lock = threading.Lock()  # one step at a time, whichever button asked
        low, high = dreamer.action_low, dreamer.action_high
        names = list(action_names or [f"a{i}" for i in range(len(low))])
        unit = f" ({action_unit})" if action_unit else ""
        gui, scene = self.server.gui, self.server.scene
        with gui.add_folder("Action"):
            self.sliders = [gui.add_slider(f"{name}{unit}", float(lo), float(hi), float(hi - lo) / 100, 0.0)
                            for name, lo, hi in zip(names, low, high, strict=True)]
            #: canned direction label -> (action dimension, sign), along the first two dimensions
            self.direction_axes = {f"{'+' if sign > 0 else '-'}{name}": (dim, sign)
                                   for dim, name in enumerate(names[:2]) for sign in (1.0, -1.0)}
            self.directions = gui.add_button_group("Direction", list(self.direction_axes))
            self.directions.on_click(lambda event: self.set_direction(event.target.value))
        with gui.add_folder("Dream"):
            self.step_button = gui.add_button("Step")
            self.run_count = gui.add_slider("Run N", 1, 30, 1, 5)
            self.run_button = gui.add_button("Run N steps")
            self.undo_button = gui.add_button("Undo")
            self.reset_button = gui.add_button("Reset")
            inference = getattr(dreamer, "num_inference_steps", None)
            self.sampler_steps = gui.add_slider("Sampler steps", 1, 20, 1, int(inference or 2),
                                                disabled=dreamer.stage1_only)
            self.save_button = gui.add_button("Save") if on_save is not None else None
            self.status = gui.add_markdown("")
        with gui.add_folder("Images"):
            blank = np.zeros((*dreamer.start.depth.shape[-2:], 3), np.uint8)
            self.image_now = gui.add_image(blank, label="frame t (imagined)")
            self.image_next = gui.add_image(blank, label="imagined t+1")
            self.image_flow = gui.add_image(blank, label="predicted flow")
            self.image_real = gui.add_image(blank, label="real t+1", visible=real is not None)
        with gui.add_folder("Clouds t+1"):
            self.show_next = {"imagined": gui.add_checkbox("imagined", True),
                              "real": gui.add_checkbox("real", real is not None, disabled=real is None)}
        empty = np.zeros((1, 3), np.float32)
        self.next_clouds = {key: scene.add_point_cloud(name, empty, np.zeros((1, 3), np.uint8), point_size=0.004,
                                                       precision="float32", point_shape="circle")
                            for key, name in NEXT_CLOUDS.items()}
        for key, checkbox in self.show_next.items():
            checkbox.on_update(lambda _, key=key: self._show_cloud(key))
        self.step_button.on_click(lambda _: self.step())
        self.run_button.on_click(lambda _: self.run(int(self.run_count.value)))
        self.undo_button.on_click(lambda _: self.undo())
        self.reset_button.on_click(lambda _: self.reset())
        if self.save_button is not None:
            self.save_button.on_click(lambda _: self.save())
        self.target = None
        if real is not None and getattr(real, "targetable", False):
            # a gizmo on the effector: where it is dragged becomes the action (toward it, within the bounds)
            self.target = scene.add_transform_controls("/dream/effector_target", scale=0.08, active_axes=(True, True, False),
                                                       disable_rotations=True, position=tuple(real.effector_xyz()))
            self.target.on_update(lambda _: self.aim(self.target.position))
        self.last_scores: dict[str, float] | None = None
        self._show()

    # ------------------------------------------------------------ actions
    @property
    def action(self) -> np.ndarray:
        return np.array([float(s.value) for s in self.sliders], np.float32)

    def set_direction(self, direction: str) -> None:
        """Set the sliders to a canned direction (a label of ``direction_axes``): 70 % of that dimension's
        bound, the others 0."""
        dim, sign = self.direction_axes[direction]
        for i, slider in enumerate(self.sliders):
            bound = float(self.dreamer.action_high[i] if sign > 0 else -self.dreamer.action_low[i])
            slider.value = sign * 0.7 * bound if i == dim else 0.0

    def aim(self, target_xyz) -> np.ndarray:
        """Set the sliders to the action toward ``target_xyz`` (world, metres) that the real twin computes."""
        action = self.real.action_toward(target_xyz)
        for slider, value in zip(self.sliders, action, strict=True):
            slider.value = float(value)
        return action

    def step(self, action=None) -> dict:
        """Imagine one step (the sliders' action unless given), step the real twin too; returns what it shows."""
        with self._lock:
            action = self.action if action is None else np.asarray(action, np.float32)
            if not self.dreamer.stage1_only:
                self.dreamer.num_inference_steps = int(self.sampler_steps.value)
            before = self.dreamer.frame
            dreamed = self.dreamer.step(action)
            truth = self.real.step(action) if self.real is not None else None
            self.last_scores = None
            if truth is not None:
                self.last_scores = step_scores(dreamed.flow, dreamed.frame.rgb, truth.previous.rgb, truth.frame.rgb,
                                               truth.flow, truth.flow_valid)
            return self._show(before, dreamed, truth)

    def run(self, count: int) -> None:
        for _ in range(count):
            self.step()

    def undo(self) -> None:
        with self._lock:
            if self.dreamer.undo() is not None and self.real is not None:
                self.real.undo()
            self.last_scores = None
            self._show()

    def reset(self) -> None:
        with self._lock:
            self.dreamer.reset()
            if self.real is not None:
                self.real.reset()
            self.last_scores = None
            self._show()

    def save(self) -> str:
        with self._lock:
            where = self.on_save(self.dreamer, self.real)
        self.status.content = f"{self.status.content}\n\nSaved: {where}"
        return where

    # ------------------------------------------------------------ display
    def _show_cloud(self, key: str) -> None:
        self.next_clouds[key].visible = bool(self.show_next[key].value)

    def _show(self, before: RGBDFrame | None = None, dreamed=None, truth=None) -> dict:
        """Show frame t with the last step's flows, the clouds and images of t+1, the status line."""
        steps = self.dreamer.steps
        if dreamed is None and steps:  # after undo: the last remaining step, as it was shown
            dreamed = steps[-1]
            before = steps[-2].frame if len(steps) > 1 else self.dreamer.start
            truth = self.real.steps[-1] if self.real is not None and self.real.steps else None
        if dreamed is None:
            frame_t = self.dreamer.frame
            self.update(frame_t)
            for cloud in self.next_clouds.values():
                cloud.points, cloud.colors = np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8)
            self.image_now.image = to_uint8_image(frame_t.rgb[0])
            self.status.content = "Set an action and press **Step**."
            return {"step": 0}
        true_flow = truth.flow if truth is not None else None
        self.update(before, gt_flow=true_flow, pred_flow=dreamed.flow)
        points, colours = _world_points(dreamed.frame)
        self.next_clouds["imagined"].points, self.next_clouds["imagined"].colors = points, colours
        if truth is not None:
            points, colours = _world_points(truth.frame)
            self.next_clouds["real"].points, self.next_clouds["real"].colors = points, colours
            self.image_real.image = to_uint8_image(truth.frame.rgb[0])
        self.image_now.image = to_uint8_image(before.rgb[0])
        self.image_next.image = to_uint8_image(dreamed.frame.rgb[0])
        self.image_flow.image = to_uint8_image(flow_to_rgb(dreamed.flow)[0][0])
        action = ", ".join(f"{a:+.4f}" for a in dreamed.action)
        text = f"**step {len(steps)}**: action ({action}), {1e3 * dreamed.seconds:.0f} ms"
        if self.last_scores is not None:
            scores = self.last_scores
            text += (f"\n\nagainst the simulator: moving-point EPE {1e3 * scores['epe_moving_m']:.1f} mm vs zero flow "
                     f"{1e3 * scores['zero_flow_epe_moving_m']:.1f} mm (ratio {scores['moving_ratio']:.2f}); "
                     f"moving-region PSNR {scores['psnr_moving']:.2f} dB")
        self.status.content = text
        return {"step": len(steps), "seconds": dreamed.seconds, "scores": self.last_scores}
