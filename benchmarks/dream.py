"""Benchmark: the wall time of one ``pcflow dream`` step, beside the bare model call it wraps.

A dream step (``pcflow.models.dream.Dreamer.step``) is the model's prediction from the imagined frame
plus what the dream adds: a world model's next ``RGBDFrame``; for a stage 1 alone, the next depth
z-buffered and the colours carried along by the flow. Timed for the default (``small``) FlowDreamer
with 2 DDIM steps, the ``small`` U-Net stage 1 alone, and MinkNet (MinkUNet34B's ``tiny`` preset, the
``minknet`` world model's stage 1) alone, at 64x64 and 128x128 (ray-cast tabletop frames; random
weights, as the cost does not depend on them). The reference is the bare call in the same process
(``WorldModel.predict`` / the backbone's forward); the median of ``repeats`` after one warm-up.

Run from the repository root::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/dream.py
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file, this folder would come first and shadow the `backbones` package
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import torch  # noqa: E402

__all__ = ["main"]


def _median_seconds(call, repeats: int) -> float:
    call()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(repeats: int = 5, threads: int = 1, sizes: tuple[int, ...] = (64, 128)) -> list[dict]:
    from backbones import make_backbone
    from pcflow.data.raycast import raycast_episode
    from pcflow.geometry.frames import RGBDFrame
    from pcflow.models.dream import Dreamer
    from pcflow.models.world_model import WorldModel, world_model_config

    torch.set_num_threads(threads)
    rows = []
    for size in sizes:
        episode = raycast_episode(seed=0, num_steps=1, image_size=size)
        frame = RGBDFrame.from_numpy(episode.rgb[0], episode.depth[0], episode.intrinsics,
                                     T_world_camera=episode.T_world_camera[0])
        action = episode.actions[0]
        bounds = (episode.metadata["action_low"], episode.metadata["action_high"])
        torch.manual_seed(0)
        world_model = WorldModel(world_model_config("flowdreamer", "small", action_dim=episode.action_dim)).eval()
        models = {"FlowDreamer small, 2 DDIM steps": world_model,
                  "stage 1 alone (U-Net small)": world_model.backbone}
        try:
            models["stage 1 alone (MinkUNet34B tiny)"] = make_backbone("minkunet34b", preset="tiny",
                                                                       action_dim=episode.action_dim).eval()
        except ImportError as e:
            print(f"MinkNet skipped: {e}")
        actions = torch.from_numpy(action)[None]
        for name, model in models.items():
            is_world_model = isinstance(model, WorldModel)
            dreamer = Dreamer(model, frame, num_inference_steps=2 if is_world_model else None, action_bounds=bounds)

            def dream_step(dreamer=dreamer, action=action):
                dreamer.step(action)
                dreamer.undo()  # every timed step starts from the same frame

            def bare(model=model, is_world_model=is_world_model, frame=frame, actions=actions):
                with torch.no_grad():
                    if is_world_model:
                        model.predict(frame, actions, seed=0, num_inference_steps=2)
                    else:
                        model(frame, actions)

            step_s, bare_s = _median_seconds(dream_step, repeats), _median_seconds(bare, repeats)
            rows.append({"model": name, "size": size, "dream_step_s": step_s, "bare_call_s": bare_s,
                         "ratio": step_s / bare_s})
    print(f"| model | frame | dream step (s) | bare model call (s) | ratio | ({threads} thread{'s' * (threads > 1)})")
    print("|---|---|---:|---:|---:|")
    for row in rows:
        print(f"| {row['model']} | {row['size']}x{row['size']} | {row['dream_step_s']:.3f} | {row['bare_call_s']:.3f} | "
              f"{row['ratio']:.2f} |")
    return rows


if __name__ == "__main__":
    main()
