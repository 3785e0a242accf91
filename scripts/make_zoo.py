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
import os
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
        train=["--stage1-only"],
        plan=["--task", "push", "--cost", "flow", "--episodes", "8", "--steps", "30"]),
    "drawer64-stage1": ZooModel(
        task="drawer",
        collect=["--task", "drawer", "--episodes", "100", "--steps", "30", "--image-size", "64"],
        train=["--stage1-only"],
        plan=["--task", "drawer", "--cost", "flow", "--episodes", "8", "--steps", "30"]),
    "robosuite-push64-stage1": ZooModel(
        task="robosuite-push",
        collect=["--task", "robosuite-push", "--episodes", "80", "--steps", "15", "--image-size", "64"],
        train=["--stage1-only"],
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


def ship(name: str, plan_seeds: list[int]) -> None:
    raise SystemExit("shipping is not written yet")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="+", choices=sorted(MODELS))
    parser.add_argument("--plan-seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--ship", action="store_true", help="write the package's model folders of made models")
    args = parser.parse_args(argv)
    for name in args.models:
        if args.ship:
            ship(name, args.plan_seeds)
        else:
            make(name, args.plan_seeds)


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
