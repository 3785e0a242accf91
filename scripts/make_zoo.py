"""Make the shipped models (pcflow/zoo/): collect, train, score and plan with pcflow's own CLI.

Every model is made by the commands listed in ``MODELS``, run as subprocesses of ``python -m
pcflow`` so that what the model cards quote is exactly what ran. Each stage resumes: collection
and training pick up where they stopped, an evaluation or a planning run whose report exists is
not redone. ``ship`` writes the model folder into the package (fp16 weights where the card's
scores show it loses nothing, a README model card with the scores and commands) and scores the
shipped copy again.

    python scripts/make_zoo.py push64-stage1 drawer64-stage1          # one background stream
    python scripts/make_zoo.py robosuite-push64-stage1 push64 push64-vanilla
    python scripts/make_zoo.py --ship push64 push64-stage1 ...          # after every model is made

Data go to ``data/zoo/<name>``, runs to ``outputs/zoo/<name>``. robosuite needs MuJoCo 3.x:
its collection and planning run in ``.venv-mujoco3`` (``make test-mujoco3`` sets it up;
``PCFLOW_MUJOCO3_PYTHON`` names another). The rest runs in the python that runs this script.
Budget on 2 CPU cores, one thread per run, two runs at a time: about 15 min per stage 1
(4500 steps), 20 min per world model (4000 steps), 8 min per planning seed.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAIN_PYTHON = Path(sys.executable)
MUJOCO3_PYTHON = Path(os.environ.get("PCFLOW_MUJOCO3_PYTHON", ROOT / ".venv-mujoco3" / "bin" / "python"))
#: the zoo's episodes are seeded apart from the demo's and the planning layouts (1000-1007)
COLLECT_SEED = 10_000


@dataclass(frozen=True)
class ZooModel:
    """How one shipped model is made: its CLI arguments, stage by stage."""

    task: str
    collect: list[str]
    train: list[str]
    plan: list[str] = field(default_factory=list)
    #: the python whose MuJoCo can collect and plan this task
    sim_python: Path = MAIN_PYTHON
    #: the data set of another entry (``None``: its own)
    data_of: str | None = None
    ship: bool = True


MODELS: dict[str, ZooModel] = {
    "push64-stage1": ZooModel(
        task="push",
        collect=["--task", "push", "--episodes", "160", "--steps", "30", "--image-size", "64",
                 "--task-options", "num_blocks", "1"],
        # explicit: the recipe left the previous-step flow in until this model planned 0.88 without it, 0.42 with
        train=["--stage1-only", "--stage1-previous-flow", "False"],
        plan=["--task", "push", "--cost", "flow", "--episodes", "8", "--steps", "30"]),
    # drawer and robosuite-push: the set-up that planned best (docs/results.md, "Visual planning"): no
    # previous-step flow (with it the drawer planned 0.00 and 0.25 against 0.50), 2000 steps
    "drawer64-stage1": ZooModel(
        task="drawer",
        collect=["--task", "drawer", "--episodes", "100", "--steps", "30", "--image-size", "64"],
        train=["--stage1-only", "--stage1-previous-flow", "False", "--steps", "2000"],
        plan=["--task", "drawer", "--cost", "flow", "--episodes", "8", "--steps", "30"]),
    "robosuite-push64-stage1": ZooModel(
        task="robosuite-push",
        collect=["--task", "robosuite-push", "--episodes", "80", "--steps", "15", "--image-size", "64"],
        train=["--stage1-only", "--stage1-previous-flow", "False", "--steps", "2000"],
        plan=["--task", "robosuite-push", "--cost", "flow", "--episodes", "8", "--steps", "15"],
        sim_python=MUJOCO3_PYTHON),
    "push64": ZooModel(
        task="push",
        collect=["--task", "push", "--episodes", "120", "--steps", "20", "--image-size", "64",
                 "--split-fractions", "0.7", "0.1", "0.2"],
        train=["--preset", "flowdreamer", "--steps", "4000", "--batch-size", "8"]),
    # not shipped: the card's Vanilla row, trained on the same data with the same budget
    "push64-vanilla": ZooModel(
        task="push", collect=[], data_of="push64", ship=False,
        train=["--preset", "vanilla", "--steps", "4000", "--batch-size", "8"]),
}


def data_dir(name: str) -> Path:
    return ROOT / "data" / "zoo" / (MODELS[name].data_of or name)


def run_dir(name: str) -> Path:
    return ROOT / "outputs" / "zoo" / name


def run(python: Path, args: list[str], log: Path) -> None:
    """``python -m pcflow ARGS`` with one thread, its output appended to ``log``; a failure stops the script."""
    command = [str(python), "-m", "pcflow", *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GOMP_SPINCOUNT": "0", "PYTHONPATH": str(ROOT)}
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as out:
        out.write(f"\n$ pcflow {' '.join(args)}\n")
        out.flush()
        start = time.time()
        print(f"[zoo] pcflow {' '.join(args)}", flush=True)
        subprocess.run(command, env=env, stdout=out, stderr=subprocess.STDOUT, check=True, cwd=ROOT)
        out.write(f"# {time.time() - start:.0f} s\n")


def commands(name: str, plan_seeds: list[int]) -> dict[str, list[str]]:
    """The CLI arguments of each stage of ``name``, with paths relative to the repository root."""
    model = MODELS[name]
    data = data_dir(name).relative_to(ROOT)
    out = run_dir(name).relative_to(ROOT)
    stages = {}
    if model.collect:
        stages["collect"] = ["collect", *model.collect, "--seed", str(COLLECT_SEED), "--workers", "1",
                             "--no-progress", "--out", str(data)]
    stages["train"] = ["train", "--data", str(data), "--out", str(out), *model.train, "--threads", "1",
                       "--no-progress"]
    stages["eval"] = ["eval", "--ckpt", str(out), "--data", str(data), "--out", str(out / "eval"), "--gifs", "2"]
    if model.plan:
        stages["plan"] = ["plan", "--model", str(out), *model.plan, "--seeds", *map(str, plan_seeds),
                          "--out", str(out / "plan")]
    return stages


def make(name: str, plan_seeds: list[int]) -> None:
    model = MODELS[name]
    log = ROOT / "outputs" / "zoo" / "logs" / f"{name}.log"  # beside the run: train refuses foreign files in it
    for stage, args in commands(name, plan_seeds).items():
        done = {"eval": run_dir(name) / "eval" / "metrics.json", "plan": run_dir(name) / "plan" / "results.json"}
        if stage in done and done[stage].is_file():
            continue
        python = model.sim_python if stage in ("collect", "plan") else MAIN_PYTHON
        run(python, args, log)


#: the metrics each kind's card check compares (keys of pcflow eval's metrics.json)
CHECK_METRICS = {"stage1": ("flow_moving_ratio_true_frames", "flow_moving_ratio_true_frames_objects",
                            "flow_moving_ratio"),
                 "world_model": ("psnr", "psnr_moving", "flow_moving_ratio_first_step")}
#: the card check's episodes: seeded apart from training, test split only, a few seconds to collect
CHECK_SEED = 20_000
#: fp16 weights are shipped when no headline score moves more than this against fp32
FP16_TOLERANCE = {"ratio": 0.01, "psnr_db": 0.05}


def _metrics(path: Path) -> dict:
    return json.loads(path.read_text())


def _collect_options(name: str) -> dict:
    """The CollectConfig options of ``name``'s collection command (``--task-options`` as a dict)."""
    args, options = MODELS[MODELS[name].data_of or name].collect, {}
    i = 0
    while i < len(args):
        key = args[i][2:].replace("-", "_")
        values = []
        i += 1
        while i < len(args) and not args[i].startswith("--"):
            values.append(args[i])
            i += 1
        options[key] = values
    parsed = {"task": options["task"][0], "steps": int(options["steps"][0]), "image_size": int(options["image_size"][0])}
    pairs = options.get("task_options", [])
    parsed["task_options"] = {pairs[j]: int(pairs[j + 1]) for j in range(0, len(pairs), 2)}
    return parsed


def _close(a: dict, b: dict, keys: tuple[str, ...], tolerance: dict) -> bool:
    return all(abs(a[k] - b[k]) <= (tolerance["psnr_db"] if k.startswith("psnr") else tolerance["ratio"] * abs(a[k]))
               for k in keys)


def _write_model(model, folder: Path, half: bool, trained_on: dict) -> None:
    """``model`` (in fp16 when ``half``) as ``save_pretrained`` into ``folder``, replacing it whole."""
    staging = folder.with_name(f".{folder.name}.staging")
    shutil.rmtree(staging, ignore_errors=True)
    (model.half() if half else model).save_pretrained(staging, trained_on)
    for kept in ("README.md", "card.json"):
        if (folder / kept).is_file():
            shutil.copy2(folder / kept, staging / kept)
    shutil.rmtree(folder, ignore_errors=True)
    staging.rename(folder)


def ship(name: str, plan_seeds: list[int], commit: str) -> None:
    """Write ``pcflow/zoo/<name>``: the weights (fp16 where that loses nothing measured), ``card.json``
    and ``README.md``, after scoring the shipped copy on the test split and on fresh check episodes."""
    from pcflow.data.store import EpisodeStore
    from pcflow.jobs.zoo import CHECK_TOLERANCE, score_fresh_episodes
    from pcflow.training.checkpoints import load_model
    from pcflow.zoo import CARD_JSON, ZOO_DIR

    spec, run_folder, folder = MODELS[name], run_dir(name), ZOO_DIR / name
    kind = "stage1" if "--stage1-only" in spec.train else "world_model"
    plan_report = run_folder / "plan" / "results.json"
    if plan_report.is_file():  # the seeds the planning ran with, whatever this invocation was given
        plan_seeds = list(_metrics(plan_report)["config"]["seeds"])
    stages = commands(name, plan_seeds)
    trained = _metrics(run_folder / "eval" / "metrics.json")
    log = ROOT / "outputs" / "zoo" / "logs" / f"{name}.log"
    shipped_eval = run_folder / "eval_shipped"
    eval_args = ["eval", "--ckpt", str(folder.relative_to(ROOT)), *stages["eval"][3:-4], "--out",
                 str(shipped_eval.relative_to(ROOT)), "--gifs", "0"]
    half = True
    store = EpisodeStore(data_dir(name))
    first = store.metadata("train", store.episode_ids("train")[0])
    trained_on = {"task": first["task"], "config": first.get("config"), "image_size": [first["image_size"]] * 2}
    splits = {split: len(store.episode_ids(split)) for split in ("train", "val", "test")}
    for half in (True, False):
        model = load_model(run_folder)
        _write_model(model, folder, half, trained_on)
        shutil.rmtree(shipped_eval, ignore_errors=True)
        run(MAIN_PYTHON, eval_args, log)
        shipped = _metrics(shipped_eval / "metrics.json")
        if _close(trained, shipped, CHECK_METRICS[kind], FP16_TOLERANCE):
            break
    check = {"collect": {**_collect_options(name), "episodes": 4, "seed": CHECK_SEED, "split_fractions": [0, 0, 1]},
             "eval": {"window": 15}, "tolerance": CHECK_TOLERANCE}
    check["metrics"] = score_fresh_episodes(folder, {**check, "metrics": CHECK_METRICS[kind]}, run_folder / "check")
    card = {
        "name": name, "kind": kind, "task": spec.task, "precision": "fp16" if half else "fp32",
        "commit": commit, "commands": {stage: f"pcflow {' '.join(args)}" for stage, args in stages.items()},
        "train_seconds": _train_seconds(run_folder), "parameters": sum(p.numel() for p in model.parameters()),
        "data": {"episodes": splits, "steps": first.get("num_steps") or int(store.read_episode(
            "train", store.episode_ids("train")[0]).num_steps), "seed": COLLECT_SEED, "trained_on": trained_on},
        "scores": {"trained_fp32": trained, "shipped": shipped},
        "check": check,
    }
    if "plan" in stages:
        planning = _metrics(run_folder / "plan" / "results.json")
        card["planning"] = {key: planning[key] for key in ("success_per_seed", "success_mean", "success_min",
                                                            "success_max", "final_goal_distance_m", "seconds_per_step")}
        card["planning"]["episodes_per_seed"] = planning["config"]["episodes"]
    if name == "push64":
        card["vanilla"] = _metrics(run_dir("push64-vanilla") / "eval" / "metrics.json")
        card["commands"]["vanilla"] = " && ".join(f"pcflow {' '.join(args)}"
                                                  for args in commands("push64-vanilla", plan_seeds).values())
    card["summary"] = _summary(card)
    (folder / CARD_JSON).write_text(json.dumps(card, indent=2) + "\n")
    (folder / "README.md").write_text(model_card(card))
    print(f"[zoo] shipped {name}: {card['summary']} ({card['precision']}, "
          f"{(folder / 'model.safetensors').stat().st_size / 1e6:.1f} MB)", flush=True)


def _train_seconds(run_folder: Path) -> float:
    """The training wall time: the last ``elapsed_s`` of the run's log.csv (it adds up across resumes)."""
    rows = (run_folder / "log.csv").read_text().splitlines()
    header = rows[0].split(",")
    return float(rows[-1].split(",")[header.index("elapsed_s")])


def _ratio(metrics: dict, key: str) -> str:
    value = metrics.get(key)
    return "-" if value is None else f"{value:.3f}"


def _summary(card: dict) -> str:
    scores = card["scores"]["shipped"]
    if card["kind"] == "stage1":
        line = (f"moving-point EPE / zero flow {scores['flow_moving_ratio_true_frames']:.2f} on true frames "
                f"(objects {scores['flow_moving_ratio_true_frames_objects']:.2f}), {scores['flow_moving_ratio']:.2f} "
                "over 15-step rollouts")
        if "planning" in card:
            line += f"; plans {card['planning']['success_mean']:.2f}"
        return line
    return (f"moving region {scores['psnr_moving']:.2f} dB over 15-step rollouts (copying the frame "
            f"{scores['copy_frame']['psnr_moving']:.2f}, Vanilla {card['vanilla']['psnr_moving']:.2f}); stage 1 "
            f"{scores['flow_moving_ratio_first_step']:.2f}x zero flow on the first step")


def _flow_rows(metrics: dict, rows: tuple[tuple[str, str], ...]) -> list[str]:
    return [f"| {label} | {_ratio(metrics, f'flow_moving_ratio{suffix}')} | "
            f"{_ratio(metrics, f'flow_moving_ratio{suffix}_effector')} | "
            f"{_ratio(metrics, f'flow_moving_ratio{suffix}_objects')} |" for suffix, label in rows]


def model_card(card: dict) -> str:
    """The README.md of a shipped model, from its ``card.json``."""
    name, kind, shipped, fp32 = card["name"], card["kind"], card["scores"]["shipped"], card["scores"]["trained_fp32"]
    what = ("Stage 1 of FlowDreamer alone (the flow backbone), trained with `pcflow train --stage1-only`, "
            "for planning with the 3-D flow cost and for inspecting predicted flow"
            if kind == "stage1" else
            "The FlowDreamer world model (stage 1 flow backbone + stage 2 flow-conditioned generator, trained end "
            "to end)")
    episodes = card["data"]["episodes"]
    data = (f"{sum(episodes.values())} episodes of {card['data']['steps']} steps ({episodes['train']} train, "
            f"{episodes['val']} val, {episodes['test']} test), collected with seed {card['data']['seed']}"
            + (f"; the task's options: {card['data']['trained_on']['config']}" if card["data"]["trained_on"]["config"]
               else ""))
    lines = [
        f"# {name}", "",
        f"{what}, on the `{card['task']}` task at 64x64. {card['summary'][0].upper()}{card['summary'][1:]}.", "",
        "| | |", "|---|---|",
        f"| kind | {'stage 1 (`backbones.FlowBackbone`)' if kind == 'stage1' else '`pcflow.models.WorldModel`'}, "
        f"{card['parameters'] / 1e6:.2f} M parameters |",
        f"| weights | {card['precision']} safetensors (scores below: the shipped copy against fp32) |",
        f"| training | the `pcflow` recipe, {card['train_seconds'] / 60:.0f} min on one CPU thread |",
        f"| made at commit | `{card['commit']}`, by `python scripts/make_zoo.py {name}` |", "",
        "## Use", "",
        "```python",
        (f'from backbones import load_backbone\n\nstage1 = load_backbone("{name}")' if kind == "stage1" else
         f'from pcflow.models import WorldModel\n\nmodel = WorldModel.from_pretrained("{name}")'),
        "```", "",
        "```bash",
        f"pcflow eval --ckpt {name} --data YOUR_STORE --out outputs/eval_{name}",
        *([f"pcflow plan --model {name} --task {card['task']} --cost flow"] if "planning" in card else []),
        *([f"pcflow view YOUR_STORE --ckpt {name}"] if kind == "world_model" else []),
        "```", "",
        "## Scores", "",
        f"On the {shipped['windows']} test windows of its data (15 steps each, rolled out from one context frame; "
        f"`{card['commands']['eval']}`). Moving-point EPE / zero flow (lower is better; zero flow is 1):", "",
        "| stage 1 | all moving points | effector | objects |", "|---|---:|---:|---:|",
    ]
    if kind == "stage1":
        lines += _flow_rows(shipped, (("_true_frames", "on every true test frame"),
                                      ("", "over its own 15-step rollouts")))
        lines += _flow_rows(fp32, (("_true_frames", "the same, fp32 weights"),))
    else:
        lines += _flow_rows(shipped, (("_first_step", "first step (true context frame)"),
                                      ("", "over the 15-step rollout")))
        vanilla, copy = card["vanilla"], shipped["copy_frame"]
        lines += ["", "Predicted frames over the rollout, PSNR (dB):", "",
                  "| | full frame | moving region |", "|---|---:|---:|",
                  f"| {name} | {shipped['psnr']:.2f} | {shipped['psnr_moving']:.2f} |",
                  f"| {name}, fp32 weights | {fp32['psnr']:.2f} | {fp32['psnr_moving']:.2f} |",
                  f"| Vanilla (no flow), same data and budget | {vanilla['psnr']:.2f} | {vanilla['psnr_moving']:.2f} |",
                  f"| copying the context frame | {copy['psnr']:.2f} | {copy['psnr_moving']:.2f} |"]
    if "planning" in card:
        plan = card["planning"]
        seeds = len(plan["success_per_seed"])
        lines += ["", f"Planning (`{card['commands']['plan']}`): MPPI with the 3-D flow cost, "
                      f"{plan['episodes_per_seed']} layouts x {seeds} planner seed{'s' * (seeds > 1)}; success "
                      f"**{plan['success_mean']:.2f}** [{plan['success_min']:.2f}, {plan['success_max']:.2f}], final goal "
                      f"distance {plan['final_goal_distance_m']:.3f} m, {plan['seconds_per_step']:.1f} s per step."]
    check = card["check"]
    lines += ["", "## How it was made", "", "```bash", *card["commands"].values(), "```", "",
              f"Data: {data}.", "",
              "## Its check", "",
              f"`tests/test_zoo.py` collects {check['collect']['episodes']} fresh episodes (seed "
              f"{check['collect']['seed']}, none of them trained on) and scores this model on them; it must score "
              f"within {check['tolerance']['ratio']:.0%} (ratios) and {check['tolerance']['psnr_db']} dB (PSNR) of:",
              "", "| metric | value |", "|---|---:|",
              *[f"| `{key}` | {value:.4f} |" for key, value in check["metrics"].items()], ""]
    return "\n".join(lines)


ZOO_PAGE_HEAD = """# Shipped models

pcflow ships trained models with the package (`pcflow/zoo/`, about {total_mb:.0f} MB of weights): no
download, no training before `pcflow eval`, `plan`, `view` or `dream` show something real. Each is
loaded by name wherever a model is taken, and each has a model card (`pcflow/zoo/NAME/README.md`:
what it is, its data, the commands and commit that made it, its scores with the command that scores
them). `pcflow info` lists them with one line each.

```python
from pcflow.models import WorldModel
from backbones import load_backbone

world_model = WorldModel.from_pretrained("push64")      # the FlowDreamer world model, both stages
stage1 = load_backbone("push64-stage1")                 # stage 1 alone, for planning
```

```bash
pcflow eval --ckpt push64 --data data/push64 --out outputs/eval_push64
pcflow plan --model push64-stage1 --task push --cost flow --episodes 8 --seeds 0 1 2
pcflow view data/push64 --ckpt push64
pcflow dream data/push64 --ckpt push64
```

A folder that exists wins over a shipped name (a local `push64/` is loaded from disk); a name
that is neither fails listing the shipped ones. Loading checks each file's sha256.

## The models

Scores on the held-out test windows of each model's own data (15 steps each, rolled out from one
context frame); moving-point EPE / zero flow (1 = nothing learnt, lower is better) for all moving
points, the effector and the objects; PSNR in dB. Planning: MPPI (the `cpu` preset) with the 3-D
flow cost on layouts 1000-1007.

"""

ZOO_PAGE_TAIL = """
## How they are made

`scripts/make_zoo.py NAME ...` collects each model's data (seed 10000, apart from the demo's and
the planning layouts), trains it with `pcflow train` and the `pcflow` recipe, scores it with
`pcflow eval` and plans with `pcflow plan`, every stage resumable; `--ship` then writes the package
folder (fp16 weights where the scores show fp16 loses nothing: every headline ratio within 1 %
and every PSNR within 0.05 dB of fp32; the card gives both), the card, and this page. On 2 CPU
cores, one thread per run, two runs at a time: about 25 minutes per stage 1 and 55 minutes for the
world model. The robosuite data is collected (and planned on) in the MuJoCo 3 environment of
`make test-mujoco3`.

**Their promise is tested.** Each card records a check: 4 fresh episodes collected from seed
20000 (none trained on) and the scores the shipped model got on them; `tests/test_zoo.py` collects
the same episodes (collection is deterministic by seed) and requires the same scores within 5 %
(ratios) and 0.2 dB (PSNR), the slack for another CPU's rounding. The robosuite model's check
runs in `make test-mujoco3`. Loading and one prediction of each: `benchmarks/zoo.py`
(docs/benchmarks.md, "Shipped models").
"""


def _page_row(card: dict) -> str:
    scores, kind = card["scores"]["shipped"], card["kind"]
    if kind == "stage1":
        flow = (f"true frames {_ratio(scores, 'flow_moving_ratio_true_frames')} (effector "
                f"{_ratio(scores, 'flow_moving_ratio_true_frames_effector')}, objects "
                f"{_ratio(scores, 'flow_moving_ratio_true_frames_objects')}); own 15-step rollouts "
                f"{_ratio(scores, 'flow_moving_ratio')}")
        frames = "-"
    else:
        flow = (f"first step {_ratio(scores, 'flow_moving_ratio_first_step')}; over the rollout "
                f"{_ratio(scores, 'flow_moving_ratio')} (effector {_ratio(scores, 'flow_moving_ratio_effector')}, "
                f"objects {_ratio(scores, 'flow_moving_ratio_objects')})")
        frames = (f"moving region {scores['psnr_moving']:.2f} (Vanilla {card['vanilla']['psnr_moving']:.2f}, copy "
                  f"{scores['copy_frame']['psnr_moving']:.2f}); full frame {scores['psnr']:.2f} (Vanilla "
                  f"{card['vanilla']['psnr']:.2f}, copy {scores['copy_frame']['psnr']:.2f})")
    plan = card.get("planning")
    planning = "-" if plan is None else (f"{plan['success_mean']:.2f} [{plan['success_min']:.2f}, "
                                         f"{plan['success_max']:.2f}] ({len(plan['success_per_seed'])} seed"
                                         f"{'s' * (len(plan['success_per_seed']) > 1)})")
    data = card["commands"].get("collect", card["commands"].get("vanilla", "")).split(" && ")[0]
    return (f"| `{card['name']}` | {'stage 1 alone' if kind == 'stage1' else 'world model'}, "
            f"{card['parameters'] / 1e6:.1f} M, {card['precision']} | `{data}` | {flow} | {frames} | {planning} |")


def write_zoo_page() -> Path:
    """docs/zoo.md from every shipped card, so the page cannot drift from the cards."""
    from pcflow.zoo import shipped_card, shipped_models

    cards = [shipped_card(name) for name in shipped_models()]
    total = sum((folder / "model.safetensors").stat().st_size for folder in shipped_models().values()) / 1e6
    lines = [ZOO_PAGE_HEAD.format(total_mb=total),
             "| model | kind | data | stage 1: EPE / zero flow | frames: PSNR | planning success |",
             "|---|---|---|---|---|---|", *map(_page_row, cards), ZOO_PAGE_TAIL]
    page = ROOT / "docs" / "zoo.md"
    page.write_text("\n".join(lines))
    return page


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="+", choices=sorted(MODELS))
    parser.add_argument("--plan-seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--ship", action="store_true", help="write the package's model folders of made models")
    parser.add_argument("--commit", default=None, help="the commit the models were made at (default: HEAD)")
    args = parser.parse_args(argv)
    commit = args.commit or subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                           text=True, check=True).stdout.strip()
    for name in args.models:
        if args.ship:
            ship(name, args.plan_seeds, commit)
        else:
            make(name, args.plan_seeds)
    if args.ship:
        print(f"[zoo] wrote {write_zoo_page()}")


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
