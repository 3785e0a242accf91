"""The viser inspection app: episodes, rollouts and live training views of 3D scene flow.

Two entry points:

* :class:`FlowViewer` / :func:`show_flow` — a server with one :class:`FlowScene`;
  call ``viewer.update(...)`` as often as you like (live mode: a training loop
  or a rollout pushes frames; the nodes are updated in place).
* :class:`EpisodeBrowser` — episodes with a frame slider, play/pause at a set
  fps, an episode dropdown, the camera frustum with the RGB image, and GT vs
  predicted next frames (when a predictor is given).

Servers bind to ``127.0.0.1`` unless told otherwise; a busy port moves on to
the next free one (``viewer.port`` says which).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from pcflow.data.episode import Episode
from pcflow.frames import RGBDFrame
from viz.scene import FlowFrame, FlowScene, flow_frame_from_rgbd

__all__ = ["EpisodeBrowser", "FlowViewer", "Prediction", "browse_data", "show_flow", "world_model_predictor"]


def _viser():
    try:
        import viser
    except ImportError as error:  # pragma: no cover - depends on the environment
        raise ImportError("the viewer needs viser: pip install 'pcflow[viz]'") from error
    return viser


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

        ``frame`` is a :class:`FlowFrame`, an :class:`RGBDFrame` (then flows are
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
        self.server.stop()

    def __enter__(self) -> FlowViewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def show_flow(points, flow=None, colors=None, pred_flow=None, host: str = "127.0.0.1", port: int = 8080) -> FlowViewer:
    """Show ``(N, 3)`` points with ``(N, 3)`` flow in a browser; returns the running viewer.

    Example::

        viewer = viz.show_flow(cloud.positions, cloud["flow"], colors=cloud["colors"])
        print(viewer.url)   # open it; viewer.update(...) to change what is shown
    """
    viewer = FlowViewer(host=host, port=port)
    viewer.update(points, gt_flow=flow, pred_flow=pred_flow, colors=colors)
    return viewer


@dataclass
class Prediction:
    """A model's view of transition t: ``(H, W, 3)`` flow (metres, camera frame of t)
    and the ``(H, W, 3)`` uint8 predicted next frame (or ``None``)."""

    flow: np.ndarray
    next_rgb: np.ndarray | None = None


#: ``predictor(episode, t) -> Prediction``: what a trained model says about step t.
Predictor = Callable[[Episode, int], Prediction]


class EpisodeBrowser(FlowViewer):
    """Browse episodes: frame slider, play/pause, fps, episode dropdown, images.

    Args:
        names: episode names for the dropdown.
        load: ``load(name) -> Episode``.
        predictor: optional model predictions per step (shown as predicted
            flow, flow error and the predicted next frame).
        fps: playback rate.
        Other arguments as :class:`FlowViewer`.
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
        with gui.add_folder("Images"):
            blank = np.zeros_like(self.episode.rgb[0])
            self.image_t = gui.add_image(blank, label="frame t")
            self.image_gt = gui.add_image(blank, label="GT frame t+1")
            self.image_pred = gui.add_image(blank, label="predicted frame t+1", visible=predictor is not None)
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
        with self.server.atomic():
            self.image_t.image = episode.rgb[t]
            self.image_gt.image = episode.rgb[t + 1]
            if prediction is not None and prediction.next_rgb is not None:
                self.image_pred.image = prediction.next_rgb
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

    def serve_forever(self) -> None:
        """Block until interrupted (Ctrl-C), then stop the server."""
        print(f"pcflow viewer at {self.url} (Ctrl-C to stop)")
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        finally:
            self.close()


def world_model_predictor(model, seed: int = 0, num_inference_steps: int | None = None) -> Predictor:
    """A :data:`Predictor` from a trained ``pcflow.models.WorldModel``: one-step
    predictions from the ground-truth frame t (teacher forcing), seeded per step."""
    cache: dict[tuple[int, int], Prediction] = {}

    def predict(episode: Episode, t: int) -> Prediction:
        key = (id(episode), t)
        if key not in cache:
            frame = RGBDFrame.from_numpy(episode.rgb[t], episode.depth[t], episode.intrinsics,
                                         T_world_camera=episode.T_world_camera[t])
            actions = torch.from_numpy(episode.actions[t : t + 1])
            next_rgb, flow, _ = model.predict(frame, actions, seed=seed + t, num_inference_steps=num_inference_steps)
            if len(cache) > 256:  # bound the memory of a long browsing session
                cache.clear()
            cache[key] = Prediction(
                flow=flow[0].permute(1, 2, 0).numpy(),
                next_rgb=(next_rgb[0].permute(1, 2, 0).clamp(0, 1) * 255).round().byte().numpy(),
            )
        return cache[key]

    return predict


def browse_data(path, predictor: Predictor | None = None, splits: Sequence[str] | None = None,
                **browser_kwargs) -> EpisodeBrowser:
    """An :class:`EpisodeBrowser` over a pcflow episode store or a paper-format folder.

    Episodes are named ``split/episode_id`` and read when selected.
    """
    from pcflow.data.datasets import open_source
    from pcflow.data.store import SPLITS

    source = open_source(path)
    names = [f"{split}/{eid}" for split in (splits or SPLITS) for eid in source.episode_ids(split)]
    if not names:
        raise ValueError(f"{path} holds no complete episodes")

    def load(name: str) -> Episode:
        split, episode_id = name.split("/", 1)
        return source.read_episode(split, episode_id)

    return EpisodeBrowser(names, load, predictor=predictor, **browser_kwargs)
