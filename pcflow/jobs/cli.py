"""The ``pcflow`` command line: one subcommand per job, ``pcflow SUBCOMMAND --help`` for each."""

from __future__ import annotations

import importlib
import json
import os
import signal
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch
import tyro

import pcflow
from pcflow._optional import OPTIONAL_PACKAGES
from pcflow.errors import PcflowError
from pcflow.io import disk_full_message, is_disk_full
from pcflow.jobs.ablate import AblationConfig
from pcflow.jobs.ablate import ablate as run_ablate
from pcflow.jobs.collect import CollectConfig, ConvertConfig
from pcflow.jobs.collect import collect as run_collect
from pcflow.jobs.collect import convert as run_convert
from pcflow.jobs.demo import DemoConfig, run_demo, run_world_model_demo
from pcflow.jobs.dream import DreamConfig
from pcflow.jobs.dream import dream as run_dream
from pcflow.jobs.evaluate import EvalConfig
from pcflow.jobs.evaluate import evaluate as run_evaluate
from pcflow.jobs.view import ViewConfig
from pcflow.jobs.view import view as run_view
from pcflow.jobs.zoo import shipped_lines
from pcflow.planning import planning_table, run_planning
from pcflow.planning.runner import PlanConfig
from pcflow.signals import Interrupted, exit_code, raise_on_signals, received_signal, signal_name
from pcflow.training.checkpoints import CHECKPOINTS
from pcflow.training.trainer import TrainConfig
from pcflow.training.trainer import train as run_train
from viz import save_flow_legend
from viz.app import TrainingView

__all__ = ["main"]

def info() -> None:
    """Print versions, the compute device, which optional parts are installed and the shipped models."""
    rows = {"pcflow": pcflow.__version__, "python": sys.version.split()[0], "torch": torch.__version__,
            "cuda": torch.cuda.is_available()}
    for name, (purpose, install) in OPTIONAL_PACKAGES.items():
        try:
            module = importlib.import_module(name)
            rows[name] = getattr(module, "__version__", "installed")
        except ImportError:
            rows[name] = f"missing ({purpose}: {install})"
    width = max(map(len, rows))
    for key, value in rows.items():
        print(f"{key:<{width}}  {value}")
    print("\nshipped models (--ckpt NAME, --model NAME; model cards in pcflow/zoo/NAME/README.md):")
    for line in shipped_lines() or ["none"]:
        print(f"  {line}")


def demo(config: tyro.conf.OmitArgPrefixes[DemoConfig]) -> None:
    """The end-to-end demo: collect a push data set, train FlowDreamer (and Vanilla beside it), evaluate,
    write a report folder.

    About 4 minutes on 2 CPU cores. With --geometry-only: the geometry demo alone
    (ray-cast RGB-D -> point clouds -> ground-truth scene flow -> splatting,
    checked physically against the next frame's depth).
    """
    out = config.out
    if config.geometry_only:
        report = run_demo(out=out, seed=config.seed, size=config.size, steps=6)
        save_flow_legend(out / "flow_legend.png", report["flow_max_m"])
        summary = {k: report[k] for k in ("median_depth_error_m", "median_depth_error_zero_flow_m")}
        print(json.dumps(summary, indent=2))
        print(f"report written to {out.resolve()}: frames.png (RGB | depth | flow), "
              "flow_legend.png, cloud_t0.ply, report.json")
        return
    report = run_world_model_demo(config)
    print((out / "README.md").read_text())
    print(f"demo finished in {report['wall_seconds'] / 60:.1f} min; report: {out.resolve()} (README.md, "
          f"eval/rollout_00.gif)")
    print(f"inspect the predicted point clouds and flow: pcflow view {out / 'eval' / 'rollouts'}")
    print(f"inspect the data with ground-truth flow:     pcflow view {out / 'data'}")


@dataclass
class LiveView:
    """The live viewer of ``pcflow train --view``.

    Attributes:
        view: watch the run live in the viser viewer (predicted vs GT flow in 3D, next frames, losses);
            after training the viewer stays up until Ctrl-C.
        view_every: steps between viewer updates.
        view_host: interface the viewer binds (0.0.0.0 exposes it to the network).
        view_port: first port the viewer tries.
    """

    view: bool = False
    view_every: int = 50
    view_host: str = "127.0.0.1"
    view_port: int = 8080


@dataclass
class TrainCommand:
    """``pcflow train``: the training run's options and, apart from them (they never affect the run), the
    live viewer's."""

    config: tyro.conf.OmitArgPrefixes[TrainConfig]
    live: tyro.conf.OmitArgPrefixes[LiveView] = field(default_factory=LiveView)


def train(command: tyro.conf.OmitArgPrefixes[TrainCommand]) -> None:
    """Train a world model variant, or with --stage1-only its stage 1 alone, on an episode store (resumable;
    multi-process under torchrun).

    Options left unset come from --recipe: pcflow (what measured best; the default) or paper (the
    FlowDreamer paper's set-up). Re-running the same command resumes from OUT/checkpoints/latest. For
    several processes or machines: torchrun --nproc-per-node N -m pcflow train ...
    (see docs/training.md).
    """
    config, options = command.config, command.live
    if options.view and config.stage1_only:
        raise ValueError("--view shows the world model's predicted frames; stage 1 alone has none: drop --view "
                         "(pcflow eval --ckpt OUT scores it afterwards)")
    live = None
    if options.view and int(os.environ.get("RANK", "0")) == 0:  # under torchrun, one viewer: rank 0's

        live = TrainingView(every=options.view_every, host=options.view_host, port=options.view_port)
        print(f"watch the training run live at {live.url}")
    try:
        result = run_train(config, step_callback=live)
        if result.interrupted is not None:
            print(f"pcflow train: interrupted by {signal_name(result.interrupted)} at step {result.step}; checkpoint "
                  f"written ({config.out / CHECKPOINTS}); the same command resumes", file=sys.stderr)
            raise SystemExit(exit_code(result.interrupted))
        if result.model_dir is not None:
            what = f"{config.preset}'s stage 1 alone" if config.stage1_only else config.preset
            print(f"trained {what} for {result.step} steps ({result.samples_per_second:.2f} samples/s): "
                  f"{result.model_dir.resolve()}; evaluate with: pcflow eval --ckpt {config.out} --data {config.data}"
                  + (f"; plan with: pcflow plan --model {config.out} --cost flow" if config.stage1_only else ""))
        if live is not None:
            live.serve_forever()
    finally:
        if live is not None:
            live.close()


def evaluate(config: tyro.conf.OmitArgPrefixes[EvalConfig]) -> None:
    """Evaluate a trained world model by the paper's protocol (one context frame, 15-step rollouts, test split),
    or a stage 1 trained alone on its flow (true frames and its own rollouts).

    Writes OUT/metrics.json, OUT/metrics.md (the paper's table), rollout GIFs
    (GT | prediction | GT flow | predicted flow) and OUT/rollouts (pcflow view it).
    """
    metrics = run_evaluate(config)
    print((config.out / "metrics.md").read_text())
    print(f"report: {config.out.resolve()}" + ("" if metrics["variant"] == "stage1" else
                                               f"; predicted clouds and flow: pcflow view {config.out / 'rollouts'}"))


def ablate(config: tyro.conf.OmitArgPrefixes[AblationConfig]) -> None:
    """Train and evaluate every variant on the same data, budget and seeds: the paper's table, the flow-error
    correlation and the reversed-flow experiment (resumable: re-run the same command)."""

    run_ablate(config)
    print(f"results: {(config.out / 'results.md').resolve()}")


def collect(config: tyro.conf.OmitArgPrefixes[CollectConfig]) -> None:
    """Collect episodes into a zarr episode store (resumable: re-run the same command).

    Episode i uses a seed derived from (seed, i) and a split from its index, so
    the data do not depend on --workers or on interruptions.
    """
    report = run_collect(config)
    print(f"{report.root}: {report.requested} episodes ({report.skipped} already there, {report.collected} "
          f"collected, {report.cleaned_partial} partial removed), {report.transitions_per_second:.1f} transitions/s")


def convert(config: tyro.conf.OmitArgPrefixes[ConvertConfig]) -> None:
    """Convert between data layouts; the direction follows SRC: an episode store becomes the paper's (IRASim)
    folder format, the paper format or your own robot's recording (docs/data.md, "Your own data") an episode store.

    Episodes without flow (a recording, a paper-format set without flow.tiff) get no valid flow unless
    --estimate-flow estimates it from the RGB-D frames (optical flow lifted by depth, with an occlusion mask;
    marked "flow_source": "estimated" in the metadata). Finished episodes are skipped (re-run to resume).
    """
    count = run_convert(config)
    print(f"converted {count} episodes: {config.src} -> {config.dst}"
          + (" (flow estimated)" if config.estimate_flow else ""))


def view(config: tyro.conf.OmitArgPrefixes[ViewConfig]) -> None:
    """Open the viser 3D viewer on a data set: point clouds with their 3D scene flow.

    Serves on localhost unless --host says otherwise; a busy port moves on to
    the next free one. Open the printed URL in a browser.
    """
    run_view(config)


def dream(config: tyro.conf.OmitArgPrefixes[DreamConfig]) -> None:
    """Drive a trained model in the browser: choose an action, see what it imagines, beside what the simulator does.

    Starts from frame --t of an episode of PATH with --ckpt (a run, a model folder or a shipped model: the
    default, push64). Where the episode records its simulator state, the same actions drive the simulator
    too and each step is scored against it. Save writes the imagined (and real) steps to --out as an episode
    store (pcflow view / eval read it) and a GIF. Serves on localhost unless --host says otherwise.
    """
    run_dream(config)


def plan(config: tyro.conf.OmitArgPrefixes[PlanConfig]) -> None:
    """Visual planning (VP2-style MPC): success rate over seeds, final goal distance, planning s/step.

    --model is simulator (oracle), random (floor) or a world-model checkpoint
    folder; --cost pixel (VP2) or flow (3-D, stage 1 only). Writes results.json,
    results.md and GIFs (executed | imagined | goal) to --out. See docs/planning.md.
    """
    report = run_planning(config)
    print(planning_table([report]), end="")
    print(f"written to {Path(config.out).resolve()}")


SUBCOMMANDS = {"info": info, "demo": demo, "collect": collect, "train": train, "eval": evaluate, "ablate": ablate,
               "convert": convert, "view": view, "dream": dream, "plan": plan}


#: Source folders whose ``ValueError`` is a check of pcflow's (a user error), not a library's failure.
_OWN_CODE = tuple(str(Path(__file__).resolve().parents[2] / name) + os.sep for name in ("pcflow", "viz", "backbones"))


def _raised_by_pcflow(error: BaseException) -> bool:
    """Whether ``error`` was raised by pcflow's own code (the innermost frame of its traceback is in pcflow,
    viz or backbones), as its argument checks are, rather than inside torch, numpy or another library."""
    tb = error.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    return os.path.abspath(tb.tb_frame.f_code.co_filename).startswith(_OWN_CODE)


def _missing_dependency(error: ImportError) -> bool:
    """An optional package that is not installed (not a broken import inside pcflow)."""
    name = (getattr(error, "name", None) or "").split(".")[0]
    if isinstance(error, ModuleNotFoundError) and name and name not in ("pcflow", "viz", "backbones"):
        return True
    return "pip install" in str(error) or "make setup" in str(error)


def _user_error(error: BaseException) -> bool:
    """Errors the CLI reports as one line: see ``main``."""
    if isinstance(error, (PcflowError, FileNotFoundError, NotADirectoryError, IsADirectoryError)):
        return True
    if isinstance(error, ImportError):
        return _missing_dependency(error)
    return isinstance(error, ValueError) and _raised_by_pcflow(error)


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    """pcflow's own warnings as ``pcflow: warning: ...`` lines; other libraries' keep where they come from."""
    if os.path.abspath(filename).startswith(_OWN_CODE):
        return f"pcflow: warning: {message}\n"
    return f"{filename}:{lineno}: {category.__name__}: {message}\n"


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``pcflow`` console script.

    User errors end with a one-line message (``pcflow: error: ...``) and exit
    status 2 instead of a traceback: every ``PcflowError``
    (bad files, checkpoints, output folders, a folder another job writes; the
    base class of pcflow's user errors), a ``ValueError`` raised by pcflow's own
    argument checks, a missing file, an ``ImportError`` for a missing optional
    dependency, and a full disk (``ENOSPC``, ``EDQUOT``, ``EROFS``). Anything
    else (a bug, or an error from inside torch or numpy) keeps its traceback.
    ``PCFLOW_TRACEBACK=1`` shows the traceback of user errors too.

    SIGINT (Ctrl-C) and SIGTERM stop a job with one line and the shell's exit
    status (130, 143); ``pcflow train`` first finishes its step and writes a
    checkpoint (``pcflow.signals``).
    """
    job = (argv if argv is not None else sys.argv[1:])[:1]
    warnings.formatwarning = _one_line_warning
    try:
        with raise_on_signals():
            tyro.extras.subcommand_cli_from_dict(SUBCOMMANDS, args=argv, prog="pcflow",
                                                 description="pcflow: point-cloud RGB-D world models with 3D scene "
                                                             "flow.")
    except (Interrupted, KeyboardInterrupt) as interruption:
        signum = getattr(interruption, "signum", signal.SIGINT)
        if job in (["view"], ["dream"]):  # Ctrl-C is how a viewer is closed
            raise SystemExit(0) from None
        print(f"pcflow {' '.join(job)}: interrupted by {signal_name(signum)}; what it finished is kept (whole "
              "episodes, checkpoints and reports); the same command resumes", file=sys.stderr)
        raise SystemExit(exit_code(signum)) from None
    except Exception as error:
        if received_signal() is not None:  # the interruption surfaced as another error where it landed
            print(f"pcflow {' '.join(job)}: interrupted by {signal_name(received_signal())}; what it finished is kept "
                  "(whole episodes, checkpoints and reports); the same command resumes", file=sys.stderr)
            raise SystemExit(exit_code(received_signal())) from None
        if os.environ.get("PCFLOW_TRACEBACK") or not (_user_error(error) or is_disk_full(error)):
            raise
        message = str(error) if _user_error(error) else disk_full_message(
            error, "pcflow " + " ".join(job), "what the job finished is kept", "it redoes only what was not finished")
        print(f"pcflow: error: {message}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
