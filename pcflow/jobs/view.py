"""``pcflow view``: the viser 3D viewer on a data set, optionally with a trained model's predictions."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from backbones import FlowBackbone
from pcflow.training.checkpoints import load_model
from viz.app import browse_data, stage1_predictor, world_model_predictor

__all__ = ["ViewConfig", "view"]


@dataclass
class ViewConfig:
    """Options of ``pcflow view PATH``.

    Attributes:
        path: a pcflow episode store or a paper-format folder.
        host: interface to bind (0.0.0.0 exposes it to the network).
        port: first port to try; a busy port moves on to the next free one.
        fps: playback rate of the Play checkbox.
        max_arrows: flow segments drawn per overlay.
        ckpt: a trained model: a run folder of ``pcflow train``, a model folder or a shipped model's name
            (``pcflow info`` lists them). Shows its predicted flow and flow error (all moving points, the
            effector and the objects) for every step, and a world model's predicted next frame.
        num_inference_steps: sampler steps for those predictions (default: the model's).
        screenshot: write a headless-Chromium screenshot of the viewer to this PNG and exit.
    """

    path: tyro.conf.Positional[Path]
    host: str = "127.0.0.1"
    port: int = 8080
    fps: float = 4.0
    max_arrows: int = 1500
    ckpt: Path | None = None
    num_inference_steps: int | None = None
    screenshot: Path | None = None


def view(config: ViewConfig) -> None:
    """Serve the viewer until Ctrl-C (or write the screenshot and return)."""
    predictor = None
    if config.ckpt is not None:
        model = load_model(config.ckpt)
        predictor = (stage1_predictor(model) if isinstance(model, FlowBackbone) else
                     world_model_predictor(model, num_inference_steps=config.num_inference_steps))
    browser = browse_data(config.path, predictor=predictor, host=config.host, port=config.port, fps=config.fps,
                          max_arrows=config.max_arrows)
    browser.serve_or_screenshot(config.screenshot)
