"""The viser inspection app: episodes, rollouts and live training views of 3D scene flow.

Two entry points:

* ``FlowViewer`` / ``show_flow`` — a server with one ``FlowScene``;
  call ``viewer.update(...)`` as often as you like (live mode: a training loop
  or a rollout pushes frames; the nodes are updated in place).
* ``EpisodeBrowser`` — episodes with a frame slider, play/pause at a set
  fps, an episode dropdown, the camera frustum with the RGB image, and GT vs
  predicted next frames (when a predictor is given).
* ``TrainingView`` — a training run seen live: every few steps the
  model's flow and next frame for a training sample (``pcflow train --view``).

Where a model's flow is shown, so is its end-point error (``flow_error_text``):
on all points, and on the moving ones beside the error of predicting no motion
there (most of a tabletop is static, where zero flow is right).

Servers bind to ``127.0.0.1`` unless told otherwise; a busy port moves on to
the next free one (``viewer.port`` says which).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pcflow._checks import check_int
from pcflow._optional import require
from pcflow.data.actions import previous_actions
from pcflow.data.bodies import BODY_GROUPS, body_groups
from pcflow.data.datasets import carried_flows, open_source
from pcflow.data.episode import Episode
from pcflow.data.store import SPLITS
from pcflow.geometry.frames import RGBDFrame
from pcflow.io import to_uint8, to_uint8_image
from pcflow.metrics import MOVING_THRESHOLD_M, FlowErrors
from pcflow.signals import Interrupted
from viz.scene import FlowFrame, FlowScene, flow_frame_from_rgbd
from viz.screenshot import screenshot as take_screenshot

__all__ = ["EpisodeBrowser", "FlowViewer", "StepPrediction", "TrainingView", "body_error_text", "browse_data",
           "flow_error_text",
           "show_flow", "stage1_predictor", "world_model_predictor"]


def _viser():
    return require("viser")


class FlowViewer:
    """A viser server showing one point cloud with its flows.

    Args:
        host: interface to bind (``127.0.0.1``: this machine only).
        port: first port to try; the next free one is taken if it is busy.
        max_arrows: flow segments per overlay.
        point_size: metres.
        seed: arrow subsample.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, max_arrows: int = 1500,
                 point_size: float = 0.004, seed: int = 0, verbose: bool = True) -> None:
        self.server = _viser().ViserServer(host=host, port=port, verbose=verbose)
        self._closed = False
        self.scene = FlowScene(self.server, max_arrows=max_arrows, point_size=point_size, seed=seed)

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.port}"

    def update(self, frame: FlowFrame | RGBDFrame | np.ndarray | torch.Tensor, gt_flow=None, pred_flow=None,
               colors=None, flow_valid=None) -> None:
        """Show new data in place.

        ``frame`` is a ``FlowFrame``, an ``RGBDFrame`` (then flows are
        ``(B, 3, H, W)`` images, camera frame) or ``(N, 3)`` points (then flows
        and colours are ``(N, 3)``).
        """
        if isinstance(frame, RGBDFrame):
            frame = flow_frame_from_rgbd(frame, gt_flow, pred_flow, flow_valid)
        elif not isinstance(frame, FlowFrame):
            points = np.asarray(frame.detach().cpu() if isinstance(frame, torch.Tensor) else frame, np.float32)
            if colors is None:
                colors = np.full((len(points), 3), 180, np.uint8)

            def as_numpy(x):
                return None if x is None else np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x)

            frame = FlowFrame(points, as_numpy(colors), as_numpy(gt_flow), as_numpy(pred_flow))
        self.scene.update(frame)

    def close(self) -> None:
        """Stop the server (idempotent)."""
        if not self._closed:
            self._closed = True
            self.server.stop()

    def serve_forever(self) -> None:
        """Block until interrupted (Ctrl-C, or SIGTERM), then stop the server."""
        print(f"pcflow viewer at {self.url} (Ctrl-C to stop)")
        try:
            while True:
                time.sleep(1.0)
        except (KeyboardInterrupt, Interrupted):
            pass
        finally:
            self.close()

    def serve_or_screenshot(self, screenshot: str | Path | None = None) -> None:
        """Serve until Ctrl-C, or, given a PNG path, write a headless-Chromium screenshot of the app, close it and
        return (the ``--screenshot`` of ``pcflow view`` and ``pcflow dream``)."""
        if screenshot is None:
            self.serve_forever()
            return
        try:
            take_screenshot(self.url, screenshot)
        finally:
            self.close()
        print(f"screenshot written to {screenshot}")

    def __enter__(self) -> FlowViewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def show_flow(points, flow=None, colors=None, pred_flow=None, host: str = "127.0.0.1", port: int = 8080) -> FlowViewer:
    """Show ``(N, 3)`` points with ``(N, 3)`` flow in a browser; returns the running viewer.

    Example::

        viewer = viz.show_flow(cloud.positions, cloud.attribute("flow"), colors=cloud.attribute("colors"))
        print(viewer.url)   # open it; viewer.update(...) to change what is shown
    """
    viewer = FlowViewer(host=host, port=port)
    viewer.update(points, gt_flow=flow, pred_flow=pred_flow, colors=colors)
    return viewer


def _moving_text(errors: dict) -> str:
    return (f"{100 * errors['epe_moving_m']:.2f} cm vs zero flow {100 * errors['zero_flow_epe_moving_m']:.2f} cm "
            f"(ratio {errors['moving_ratio']:.2f})")


def flow_error_text(frame: FlowFrame) -> str:
    """Markdown line: the end-point error of ``frame``'s predicted flow on its ``(N, 3)`` points, on all of
    them and on the moving ones (ground truth above ``MOVING_THRESHOLD_M``) beside the
    zero-flow EPE on those same points."""
    if frame.gt_flow is None or frame.pred_flow is None:
        raise ValueError("flow_error_text needs a frame with both gt_flow and pred_flow")
    errors = FlowErrors().update(torch.from_numpy(frame.pred_flow), torch.from_numpy(frame.gt_flow)).summary()
    if not errors["points"]:
        return "**Flow EPE**: no point shown"
    text = f"**Flow EPE** {100 * errors['epe_m']:.2f} cm ({errors['points']} points)"
    if not errors["points_moving"]:
        return text + f"; no point moves more than {MOVING_THRESHOLD_M * 1e3:g} mm"
    return text + (f"; **moving** ({errors['points_moving']} points, > {MOVING_THRESHOLD_M * 1e3:g} mm) "
                   + _moving_text(errors))


def body_error_text(episode: Episode, t: int, pred_flow: np.ndarray) -> str:
    """Markdown lines: the moving-point error of ``(H, W, 3)`` ``pred_flow`` on step t, for the effector and
    for the objects apart (``pcflow.data.bodies``); empty when the episode names no bodies."""
    if not episode.metadata.get("body_names"):
        return ""
    groups = body_groups(episode.metadata)[episode.segmentation[t]]
    lines = []
    for code, name in enumerate(BODY_GROUPS, start=1):
        keep = episode.flow_valid[t] & (groups == code)
        errors = FlowErrors().update(torch.from_numpy(pred_flow[keep]), torch.from_numpy(episode.flow[t][keep]))
        summary = errors.summary()
        if summary["points_moving"]:
            lines.append(f"- **{name}** ({summary['points_moving']} moving points) {_moving_text(summary)}")
        else:
            lines.append(f"- **{name}**: still")
    return "\n\n" + "\n".join(lines)


@dataclass
class StepPrediction:
    """A model's view of transition t: ``(H, W, 3)`` flow (metres, camera frame of t)
    and the ``(H, W, 3)`` uint8 predicted next frame (or ``None``)."""

    flow: np.ndarray
    next_rgb: np.ndarray | None = None


#: ``predictor(episode, t) -> StepPrediction``: what a trained model says about step t.
Predictor = Callable[[Episode, int], StepPrediction]


class _ImagePanel:
    """The "Images" folder: frame t, GT frame t+1 and (optionally) the predicted frame t+1."""

    def __init__(self, server, shape: tuple[int, int, int], predicted: bool) -> None:
        self.server = server
        blank = np.zeros(shape, np.uint8)
        with server.gui.add_folder("Images"):
            self.frame_t = server.gui.add_image(blank, label="frame t")
            self.gt_next = server.gui.add_image(blank, label="GT frame t+1")
            self.predicted_next = server.gui.add_image(blank, label="predicted frame t+1", visible=predicted)

    def show(self, frame_t, gt_next, predicted_next=None) -> None:
        """``(H, W, 3)`` uint8 or ``(3, H, W)`` float images in ``[0, 1]``."""
        with self.server.atomic():
            self.frame_t.image = to_uint8_image(frame_t)
            self.gt_next.image = to_uint8_image(gt_next)
            self.predicted_next.visible = predicted_next is not None  # stage 1 alone predicts no frame
            if predicted_next is not None:
                self.predicted_next.image = to_uint8_image(predicted_next)


class EpisodeBrowser(FlowViewer):
    """Browse episodes: frame slider, play/pause, fps, episode dropdown, images.

    Args:
        names: episode names for the dropdown.
        load: ``load(name) -> Episode``.
        predictor: optional model predictions per step (shown as predicted
            flow, flow error with its numbers, ``flow_error_text``, and the
            predicted next frame).
        fps: playback rate.
        Other arguments as ``FlowViewer``.
    """

    def __init__(self, names: Sequence[str], load: Callable[[str], Episode], predictor: Predictor | None = None,
                 fps: float = 4.0, **viewer_kwargs) -> None:
        if len(names) == 0:
            raise ValueError("EpisodeBrowser needs at least one episode")
        super().__init__(**viewer_kwargs)
        self.load = load
        self.predictor = predictor
        self.episode: Episode = load(names[0])
        self._stop = threading.Event()
        gui = self.server.gui
        with gui.add_folder("Episode"):
            self.episode_dropdown = gui.add_dropdown("Episode", list(names), initial_value=names[0])
            self.frame_slider = gui.add_slider("Step t", 0, max(self.episode.num_steps - 1, 1), 1, 0,
                                               disabled=self.episode.num_steps == 1)
            self.playing = gui.add_checkbox("Play", False)
            self.fps = gui.add_slider("FPS", 0.5, 30.0, 0.5, fps)
        self.images = _ImagePanel(self.server, self.episode.rgb[0].shape, predicted=predictor is not None)
        self.flow_error = None
        if predictor is not None:
            with gui.add_folder("Flow error"):
                self.flow_error = gui.add_markdown("")
        self.episode_dropdown.on_update(lambda _: self._select_episode())
        self.frame_slider.on_update(lambda _: self.show_step(int(self.frame_slider.value)))
        self._player = threading.Thread(target=self._play, daemon=True, name="pcflow-viewer-play")
        self._player.start()
        self.show_step(0)

    def _select_episode(self) -> None:
        self.episode = self.load(self.episode_dropdown.value)
        last = max(self.episode.num_steps - 1, 1)
        self.frame_slider.max = last
        self.frame_slider.disabled = self.episode.num_steps == 1
        if self.frame_slider.value != 0:
            self.frame_slider.value = 0  # runs show_step through the callback
        else:
            self.show_step(0)

    def show_step(self, t: int) -> FlowFrame:
        """Show transition ``t`` of the current episode and return what is shown."""
        episode = self.episode
        if not 0 <= t < episode.num_steps:
            raise ValueError(f"step must lie in [0, {episode.num_steps}), got {t}")
        frame = RGBDFrame.from_numpy(episode.rgb[t], episode.depth[t], episode.intrinsics,
                                     T_world_camera=episode.T_world_camera[t])

        def image(x):
            return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).permute(2, 0, 1)[None]

        prediction = self.predictor(episode, t) if self.predictor is not None else None
        shown = flow_frame_from_rgbd(
            frame, gt_flow=image(episode.flow[t]), pred_flow=None if prediction is None else image(prediction.flow),
            flow_valid=torch.from_numpy(episode.flow_valid[t])[None, None],
        )
        self.update(shown)
        if self.flow_error is not None:
            self.flow_error.content = flow_error_text(shown) + body_error_text(episode, t, prediction.flow)
        self.images.show(episode.rgb[t], episode.rgb[t + 1], None if prediction is None else prediction.next_rgb)
        return shown

    def _play(self) -> None:
        while not self._stop.is_set():
            if self.playing.value and self.episode.num_steps > 1:
                self.frame_slider.value = (int(self.frame_slider.value) + 1) % self.episode.num_steps
            self._stop.wait(1.0 / max(float(self.fps.value), 0.1))

    def close(self) -> None:
        self._stop.set()
        self._player.join(timeout=2.0)
        super().close()


class TrainingView(FlowViewer):
    """A training run, live: the callback ``pcflow.training.trainer.train`` calls after each step.

    Every ``every`` steps it predicts sample 0 of the step's batch with the
    model being trained (seeded, so the noise is the same each time) and shows
    its predicted flow against the ground truth in 3D (with its end-point
    errors, ``flow_error_text``), the predicted next frame against the
    true one, and the step and losses. Training's own random
    streams are untouched, so a run with the view trains exactly as one without.

    Example::

        view = viz.TrainingView(every=25)
        print(view.url)
        train(TrainConfig(data=..., out=...), step_callback=view)

    Args:
        every: steps between updates.
        num_inference_steps: sampler steps of the predictions (default: the model's).
        seed: sampling noise of the predictions.
        Other arguments as ``FlowViewer``.
    """

    def __init__(self, every: int = 50, num_inference_steps: int | None = None, seed: int = 0,
                 **viewer_kwargs) -> None:
        every = check_int("every", every)
        super().__init__(**viewer_kwargs)
        self.every, self.num_inference_steps, self.seed = every, num_inference_steps, seed
        self.status = self.server.gui.add_markdown("waiting for the first update ...")
        self.images: _ImagePanel | None = None
        self.updates = 0

    def __call__(self, step: int, model, batch, losses: dict[str, float]) -> None:
        if step % self.every == 0:
            self.show(step, model, batch, losses)

    def show(self, step: int, model, batch, losses: dict[str, float]) -> FlowFrame:
        """Predict and show sample 0 of ``batch`` (a ``TransitionBatch``); returns what is shown."""
        sample = batch.frame[0].to("cpu")
        prediction = model.predict(batch.frame[0], batch.actions[:1], seed=self.seed,
                                   num_inference_steps=self.num_inference_steps,
                                   past_actions=None if batch.past_actions is None else batch.past_actions[:1],
                                   previous_flow=None if batch.previous_flow is None else batch.previous_flow[:1])
        shown = flow_frame_from_rgbd(sample, gt_flow=batch.flow[:1].cpu(), pred_flow=prediction.flow.cpu(),
                                     flow_valid=batch.flow_valid[:1].cpu())
        self.update(shown)
        if self.images is None:
            self.images = _ImagePanel(self.server, (sample.height, sample.width, 3), predicted=True)
        self.images.show(sample.rgb[0], batch.next_frame.rgb[0], prediction.next_rgb[0])
        self.status.content = (f"**step {step}** — " + ", ".join(f"{k} {v:.4f}" for k, v in sorted(losses.items()))
                               + "\n\n" + flow_error_text(shown))
        self.updates += 1
        return shown


def _model_inputs(episode: Episode, t: int, action_history: int, reads_previous_flow: bool):
    """Frame t of ``episode`` as a model reads it: ``(frame, actions (1, A), past_actions (1, k, A),
    previous_flow (1, 3, H, W) or None)``, the previous flow carried from the true flow of step t-1."""
    frame = RGBDFrame.from_numpy(episode.rgb[t], episode.depth[t], episode.intrinsics,
                                 T_world_camera=episode.T_world_camera[t])
    actions = torch.from_numpy(episode.actions[t : t + 1])
    past = torch.from_numpy(previous_actions(episode.actions, t, action_history))[None]
    previous_flow = None
    if reads_previous_flow and t > 0:
        previous_flow = torch.from_numpy(carried_flows(
            episode.depth[t - 1:t + 1], episode.flow[t - 1:t], episode.flow_valid[t - 1:t], episode.intrinsics,
            episode.T_world_camera[t - 1:t + 1])).permute(0, 3, 1, 2)
    return frame, actions, past, previous_flow


def _cached(predict_step: Callable[[Episode, int], StepPrediction]) -> Predictor:
    """``predict_step`` remembered per (episode, t), so that browsing back and forth predicts once."""
    cache: dict[tuple[int, int], StepPrediction] = {}

    def predict(episode: Episode, t: int) -> StepPrediction:
        key = (id(episode), t)
        if key not in cache:
            if len(cache) > 256:  # bound the memory of a long browsing session
                cache.clear()
            cache[key] = predict_step(episode, t)
        return cache[key]

    return predict


def world_model_predictor(model, seed: int = 0, num_inference_steps: int | None = None) -> Predictor:
    """A ``Predictor`` from a trained ``pcflow.models.WorldModel``: one-step
    predictions from the ground-truth frame t (teacher forcing), seeded per step."""

    def predict_step(episode: Episode, t: int) -> StepPrediction:
        frame, actions, past, previous_flow = _model_inputs(episode, t, model.config.action_history,
                                                            model.reads_previous_flow)
        with torch.no_grad():
            next_rgb, flow, _ = model.predict(frame, actions, seed=seed + t, num_inference_steps=num_inference_steps,
                                              past_actions=past, previous_flow=previous_flow)
        return StepPrediction(flow=flow[0].permute(1, 2, 0).numpy(), next_rgb=to_uint8(next_rgb[0].permute(1, 2, 0)))

    return _cached(predict_step)


def stage1_predictor(backbone) -> Predictor:
    """A ``Predictor`` from stage 1 trained alone (a ``backbones.FlowBackbone``): its flow from the
    ground-truth frame t, no next frame."""

    def predict_step(episode: Episode, t: int) -> StepPrediction:
        frame, actions, past, previous_flow = _model_inputs(episode, t, backbone.config.action_history,
                                                            backbone.config.use_previous_flow)
        with torch.no_grad():
            prediction = backbone.eval()(frame, actions, past_actions=past, previous_flow=previous_flow)
        return StepPrediction(flow=prediction.image[0].permute(1, 2, 0).numpy())

    return _cached(predict_step)


def browse_data(path, predictor: Predictor | None = None, splits: Sequence[str] | None = None,
                **browser_kwargs) -> EpisodeBrowser:
    """An ``EpisodeBrowser`` over a pcflow episode store or a paper-format folder.

    Episodes are named ``split/episode_id`` and read when selected.
    """
    source = open_source(path)
    names = [f"{split}/{eid}" for split in (splits or SPLITS) for eid in source.episode_ids(split)]
    if not names:
        raise ValueError(f"{path} holds no complete episodes")

    def load(name: str) -> Episode:
        split, episode_id = name.split("/", 1)
        return source.read_episode(split, episode_id)

    return EpisodeBrowser(names, load, predictor=predictor, **browser_kwargs)
