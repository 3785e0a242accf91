"""Closed-loop visual planning episodes: ``pcflow plan``.

For every seed, the same ``episodes`` task layouts are run (layout seed
``task_seed + e``, as VP2 evaluates one fixed task set per seed); each step the
controller plans from the rendered observation, executes the first action and
replans. Success (every object within the task's tolerance) is read at the end
of the episode. Reports the success rate per seed and its mean, min and max
over seeds (VP2's summary), the final goal distance and the planning seconds
per environment step; writes ``results.json``, ``results.md``, and for the
first ``gif_episodes`` episodes of the first seed a GIF (executed frame |
the imagined next frame and end of the executed plan | goal, with the plan's
cost) and the executed episode with its ground-truth flow in an episode store
(``OUT/episodes``: ``pcflow view OUT/episodes --ckpt MODEL`` shows the model's
predicted flow beside the real one).
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from backbones import FlowBackbone
from pcflow._checks import check_int
from pcflow.data.store import replace_job_store
from pcflow.io import (
    atomic_write_bytes,
    check_output_dir,
    markdown_table,
    save_gif,
    to_uint8_image,
    trained_on,
    training_differences,
)
from pcflow.locks import writer_lock
from pcflow.planning.costs import COSTS, Cost, CostName
from pcflow.planning.goals import Observation, goal_bodies, observed_previous_flow, render_goal
from pcflow.planning.models import FlowAdvection, PlanningModel, SimulatorModel, WorldModelPixels
from pcflow.planning.planners import PLANNERS, Planner, PlannerName
from pcflow.progress import progress_bar
from pcflow.signals import raise_if_interrupted
from pcflow.sim import TASKS, TaskName, make_env, record_episode
from pcflow.training.checkpoints import load_model, model_folder

__all__ = [
    "EPISODE_STORE_MARK", "Imagined", "PlanConfig", "PlanningController", "RandomController", "load_planning_model",
    "planning_table", "run_planning",
]

#: DDIM steps per predicted frame by preset (VP2 plans with each model's own sampler; 20 is the paper's)
INFERENCE_STEPS = {"cpu": 4, "vp2": 20}


@dataclass
class PlanConfig:
    """Options of ``pcflow plan``.

    Attributes:
        model: ``simulator`` (oracle), ``random`` (floor) or a world-model checkpoint folder.
        task: a built-in task (``push``, ``drawer``).
        cost: ``pixel`` (VP2: MSE of predicted frames to the goal image) or ``flow`` (3-D:
            per-body distance of the predicted points, or the simulator's true bodies, to the goal).
        planner: ``mppi`` (VP2's default) or ``cem``.
        preset: ``cpu`` (32 samples, horizon 5, 4 DDIM steps) or ``vp2`` (200 samples, horizon 10, 20 steps).
        episodes: episodes per seed.
        seeds: planner/model seeds; the success rate is reported per seed.
        steps: actions per episode. VP2 runs 15; here the pusher starts anywhere on the board
            and the scripted expert needs 10-57 steps on 1-block layouts (26 at most on 1000-1003), so 30.
        image_size: square render size (VP2: 64).
        num_blocks: blocks of the push task.
        task_seed: episode ``e`` uses layout seed ``task_seed + e`` for every seed.
        samples, horizon: override the preset's ``num_samples`` / ``horizon``.
        num_inference_steps: override the preset's sampler steps (diffusion models).
        batch_size: sequences per model call.
        rigid_bodies: the 3-D flow cost's model fits each body's predicted flow with one rigid motion per step.
        fill_uncovered: ... and fills the pixels a moved body uncovers from the background
            (see ``FlowAdvection``).
        gif_episodes: GIFs for this many episodes of the first seed.
        label: the row name in the table (default: from the model and cost).
        out: output folder.
        device: torch device of a learned model.
    """

    model: str = "simulator"
    task: TaskName = "push"
    cost: CostName = "flow"
    planner: PlannerName = "mppi"
    preset: Literal["cpu", "vp2"] = "cpu"
    episodes: int = 5
    seeds: tuple[int, ...] = (0, 1, 2)
    steps: int = 30
    image_size: int = 64
    num_blocks: int = 1
    task_seed: int = 1000
    samples: int | None = None
    horizon: int | None = None
    num_inference_steps: int | None = None
    batch_size: int = 64
    rigid_bodies: bool = True
    fill_uncovered: bool = True
    gif_episodes: int = 1
    label: str | None = None
    out: Path = Path("outputs/plan")
    device: str = "cpu"

    def __post_init__(self) -> None:

        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; tasks: {sorted(TASKS)}")
        for name in ("episodes", "steps", "image_size", "batch_size"):
            setattr(self, name, check_int(name, getattr(self, name)))
        for name in ("samples", "horizon", "num_inference_steps"):
            if getattr(self, name) is not None:
                setattr(self, name, check_int(name, getattr(self, name)))
        if not self.seeds:
            raise ValueError(f"seeds must be a non-empty sequence of non-negative integers, got {self.seeds!r}")
        self.seeds = tuple(check_int(f"seeds[{i}]", s, 0) for i, s in enumerate(self.seeds))
        if self.gif_episodes < 0:
            raise ValueError(f"gif_episodes must be >= 0, got {self.gif_episodes}")
        if self.task != "push" and self.num_blocks != 1:
            raise ValueError(f"num_blocks is a push option; task {self.task!r} has none")

    def task_options(self) -> dict:
        return {"num_blocks": self.num_blocks} if self.task == "push" else {}

    def planner_options(self) -> dict:
        return {k: v for k, v in (("num_samples", self.samples), ("horizon", self.horizon)) if v is not None}

    def row_label(self) -> str:
        if self.label:
            return self.label
        if self.model == "random":
            return "random"
        path = Path(self.model)
        name = path.parent.name if path.name == "model" and path.parent.name else path.name  # a run's model/
        return f"{name} ({self.cost} cost)"


@dataclass(frozen=True)
class Imagined:
    """What a controller's model imagines for the plan it executes the first action of.

    Attributes:
        rgb: ``(H, 3, h, w)`` imagined frames over the plan's horizon in ``[0, 1]``, or None.
        cost: the plan's cost under the controller's cost.
    """

    rgb: torch.Tensor | None
    cost: float


class RandomController:
    """The floor: uniform random actions inside the bounds, seeded."""

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low, self.high = low, high
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, observation: Observation, imagine: bool = False) -> tuple[np.ndarray, Imagined | None]:
        """A uniform action; nothing is imagined."""
        return self.rng.uniform(self.low, self.high), None


class PlanningController:
    """Plan with ``planner`` through ``model`` under ``cost``; execute the first action."""

    def __init__(self, model: PlanningModel, cost: Cost, planner: Planner, body_ids: np.ndarray) -> None:
        missing = sorted(cost.requires - model.outputs)
        if missing:
            raise ValueError(f"the {type(cost).__name__} needs {missing}, which {model.name} does not predict "
                             f"(it predicts {sorted(model.outputs)})")
        self.model, self.cost, self.planner, self.body_ids = model, cost, planner, body_ids
        self.imagines = "rgb" in model.outputs

    def reset(self, seed: int) -> None:
        self.planner.reset(seed)
        self.model.reset(seed)

    def cost_fn(self, observation: Observation):
        def evaluate(actions: np.ndarray) -> np.ndarray:
            return self.cost(self.model.predict_batch(observation, actions, self.body_ids, self.cost.requires))
        return evaluate

    def act(self, observation: Observation, imagine: bool = False) -> tuple[np.ndarray, Imagined | None]:
        """The first planned action and (if ``imagine``) what the model imagines for the whole plan."""
        plan = self.planner.plan(self.cost_fn(observation))
        imagined = None
        if imagine:
            outputs = self.cost.requires | (self.model.outputs & {"rgb"})
            imagination = self.model.predict_batch(observation, plan[None], self.body_ids, outputs)
            rgb = None if imagination.rgb is None else imagination.rgb[0]
            imagined = Imagined(rgb=rgb, cost=float(self.cost(imagination)[0]))
        return plan[0], imagined


def load_planning_model(name: str, cost: str, env, config: PlanConfig) -> PlanningModel | None:
    """``simulator`` / ``random`` (None) / a world-model checkpoint folder adapted to ``cost``."""
    if name == "random":
        return None
    if name == "simulator":
        return SimulatorModel(env)
    try:
        model = load_model(name, map_location=config.device)  # a world model, or stage 1 trained alone
    except FileNotFoundError as e:
        raise ValueError(f"--model must be 'simulator', 'random', a run folder of pcflow train, a model folder or "
                         f"a shipped model: {e}") from e
    if model.config.action_dim != env.action_dim:
        raise ValueError(f"{name!r} takes {model.config.action_dim}-D actions but task {config.task!r} "
                         f"has {env.action_dim}-D actions")
    differences = training_differences(trained_on(model_folder(name)), config.task, dataclasses.asdict(env.config),
                                       (config.image_size, config.image_size))
    if differences and differences[0].startswith("task:"):
        raise ValueError(f"--model {name} was trained on another task than --task {config.task} "
                         f"({'; '.join(differences)}): plan with a model trained on {config.task} episodes")
    if differences:
        warnings.warn(f"--model {name} was trained on other {config.task} episodes than it plans on "
                      f"({'; '.join(differences)}): it may plan poorly", stacklevel=2)
    if isinstance(model, FlowBackbone):
        if cost != "flow":
            raise ValueError(f"{name!r} is a flow backbone (stage 1 alone): it plans with --cost flow only")
        return FlowAdvection(model, batch_size=config.batch_size, name=f"{model.config.name} stage 1",
                             rigid_bodies=config.rigid_bodies, fill_uncovered=config.fill_uncovered)
    if cost == "flow":
        if model.backbone is None:
            raise ValueError(f"the flow cost advects points by stage 1's flow; the {model.variant} world model "
                             "has no stage 1 (use --cost pixel)")
        return FlowAdvection(model.backbone, batch_size=config.batch_size, name=f"{model.variant} stage 1",
                             rigid_bodies=config.rigid_bodies, fill_uncovered=config.fill_uncovered)
    steps = config.num_inference_steps or INFERENCE_STEPS[config.preset]
    return WorldModelPixels(model, num_inference_steps=steps, scheduler="ddim", batch_size=config.batch_size)


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def _caption(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` with a strip of ``text`` under it."""
    from PIL import Image, ImageDraw

    strip = Image.new("RGB", (image.shape[1], 14), (255, 255, 255))
    ImageDraw.Draw(strip).text((2, 1), text, fill=(0, 0, 0))
    return np.concatenate([image, np.asarray(strip)], axis=0)


def _gif_frame(executed: np.ndarray, imagined: Imagined | None, goal: np.ndarray, step: int, distance: float) -> np.ndarray:
    """One GIF frame: executed frame | imagined next frame | imagined end of the plan | goal, 2x, with a caption."""
    panels = [executed]
    if imagined is not None and imagined.rgb is not None:
        panels += [to_uint8_image(imagined.rgb[0]), to_uint8_image(imagined.rgb[-1])]
    panels.append(goal)
    image = np.concatenate(panels, axis=1).repeat(2, axis=0).repeat(2, axis=1)
    text = f"step {step + 1}  goal distance {distance:.3f} m"
    if imagined is not None:
        text += f"  plan cost {imagined.cost:.3f}"
    return _caption(image, text)


#: the collection record of the executed-episode store ``pcflow plan`` writes (only such a store is replaced)
EPISODE_STORE_MARK = {"written_by": "pcflow plan"}


def _run_episode(env, controller, config: PlanConfig, seed: int, e: int, record: bool, goal, bar) -> tuple[dict, dict]:
    """One closed-loop episode; returns its report entry and (if ``record``) its frames, states, actions and GIF."""
    executed, frames, states, actions, seconds = [], [], [], [], []
    frame = env.render()
    frames.append(frame)
    states.append(env.get_state())
    goal_image = to_uint8_image(goal.rgb)
    for step in range(config.steps):
        observation = Observation(frame, states[-1], np.array(actions).reshape(len(actions), env.action_dim),
                                  observed_previous_flow(frames[-2], frame) if len(frames) > 1 else None)
        start = time.perf_counter()
        action, imagined = controller.act(observation, imagine=record)
        seconds.append(time.perf_counter() - start)
        env.step(action)
        actions.append(np.asarray(action, dtype=np.float64))
        frame = env.render()
        frames.append(frame)
        states.append(env.get_state())
        if record:
            executed.append(_gif_frame(frame.rgb, imagined, goal_image, step, float(np.max(env.goal_distance()))))
        bar.update(1)
    entry = {"seed": seed, "episode": e, "layout_seed": config.task_seed + e, "success": env.success(),
             "final_goal_distance": env.goal_distance().tolist(), "seconds_per_step": float(np.mean(seconds)),
             "actions": [a.tolist() for a in actions]}
    return entry, {"frames": frames, "states": states, "actions": actions, "gif": executed} if record else {}


def run_planning(config: PlanConfig) -> dict:
    """Run ``config.episodes`` x ``len(config.seeds)`` planning episodes; write the report to ``config.out``.

    Returns the report dict (also ``results.json``): per-seed success rates,
    their mean/min/max, mean final goal distance (m) and planning s/step.
    """
    out = check_output_dir(config.out)
    with writer_lock(out, "pcflow plan"):
        return _plan(config, out)


def _plan(config: PlanConfig, out: Path) -> dict:
    env = make_env(config.task, seed=config.task_seed, image_size=config.image_size, **config.task_options())
    store = None
    try:
        model = load_planning_model(config.model, config.cost, env, config)
        planner_cfg = PLANNERS.config(config.planner, config.preset, **config.planner_options())
        body_ids, _ = goal_bodies(env)
        per_seed, episodes = [], []
        bar = progress_bar(total=len(config.seeds) * config.episodes * config.steps,
                           desc=f"plan {config.row_label()}", unit="step")
        for seed in config.seeds:
            successes = []
            for e in range(config.episodes):
                raise_if_interrupted()
                env.reset(config.task_seed + e)
                goal = render_goal(env)
                if model is None:
                    controller = RandomController(env.action_low, env.action_high)
                else:
                    controller = PlanningController(model, COSTS.build(config.cost, goal),
                                                    planner_cfg.build(env.action_low, env.action_high), body_ids)
                controller.reset(_seed(seed, e))
                record = seed == config.seeds[0] and e < config.gif_episodes
                entry, recording = _run_episode(env, controller, config, seed, e, record, goal, bar)
                successes.append(entry["success"])
                episodes.append(entry)
                bar.set_postfix(success=f"{np.mean([x['success'] for x in episodes]):.2f}", refresh=False)
                if record:
                    save_gif(out / "gifs" / f"seed{seed}_episode{e}.gif", recording["gif"], fps=1000 / 300)
                    if store is None:
                        store = replace_job_store(out / "episodes", EPISODE_STORE_MARK, "pcflow plan",
                                                  "store of executed episodes")
                    metadata = {"task": config.task, "seed": config.task_seed + e, "policy": config.row_label(),
                                "planner_seed": seed}
                    store.write_episode("test", f"seed{seed}_episode{e:03d}",
                                        record_episode(env, recording["frames"], recording["states"],
                                                       recording["actions"], metadata))
            per_seed.append(float(np.mean(successes)))
        bar.close()
    finally:
        env.close()
    report = {
        "label": config.row_label(),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(config).items()},
        "planner": dataclasses.asdict(planner_cfg),
        "num_inference_steps": (config.num_inference_steps or INFERENCE_STEPS[config.preset])
        if isinstance(model, WorldModelPixels) else None,
        "success_per_seed": per_seed,
        "success_mean": float(np.mean(per_seed)),
        "success_min": float(np.min(per_seed)),
        "success_max": float(np.max(per_seed)),
        "final_goal_distance_m": float(np.mean([np.mean(e["final_goal_distance"]) for e in episodes])),
        "seconds_per_step": float(np.mean([e["seconds_per_step"] for e in episodes])),
        "episode_store": None if store is None else str(out / "episodes"),
        "episodes": episodes,
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "results.json", json.dumps(report, indent=2).encode())
    atomic_write_bytes(out / "results.md", planning_table([report]).encode())
    return report


def planning_table(reports: list[dict]) -> str:
    """A VP2-style table: success mean [min, max] over seeds, final distance, planning s/step."""
    rows = []
    for r in reports:
        c, p = r["config"], r["planner"]
        planner = f"{c['planner']} {c['preset']} ({p['num_samples']} x H{p['horizon']}"
        planner += f", {r['num_inference_steps']} DDIM)" if r.get("num_inference_steps") else ")"
        if c["model"] == "random":
            planner = "-"
        rows.append([r["label"], planner, f"{r['success_mean']:.2f} [{r['success_min']:.2f}, {r['success_max']:.2f}]",
                     f"{r['final_goal_distance_m']:.3f}", f"{r['seconds_per_step']:.3f}",
                     f"{c['episodes']} ep x {len(c['seeds'])} seeds"])
    return markdown_table(["model", "planner", "success mean [min, max]", "final goal distance (m)", "planning s/step",
                           "runs"], rows)
