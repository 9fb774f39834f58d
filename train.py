#!/usr/bin/env python
"""Train a controller from a YAML config and write it, its metrics and TensorBoard logs to a folder.

    python train.py --config configs/default.yaml --out runs/default
    python train.py --config configs/scalar_kpi.yaml --out runs/kpi --method.init_args.design.n_states 300
    python train.py --config configs/duffing_pf.yaml --print_config
    python train.py --config configs/vdp3_pf.yaml --out runs/vdp3 --trainer.accelerator gpu --trainer.devices 4

From a log of transitions (an ``.npz`` file, :mod:`sdeoc_torch.transitions`) instead of the simulator:

    python train.py --config configs/duffing_pf_logged.yaml --data log.npz --out runs/logged

``--data FILE`` is short for ``--data.path FILE``; a top-level ``data:`` block sets the held-out share of the
episodes (``held_out``), the split's ``split_seed`` and what to do with non-finite rows (``nonfinite: error|drop``).
The method then reads only the cost of the task: a top-level ``task: {n, m, box, q_matrix or q: "module:function",
r, discount}`` (:class:`sdeoc_torch.task.Task`, no dynamics), or the named ``system``'s cost. With both, the system
judges only and must have the task's n, m and box. Without a system there is no Monte Carlo judging: the
``validation`` stage's held-out one-step prediction error (``metrics.json["validation"]``) is the report.

Several processes (``--trainer.devices N`` / ``--trainer.num_nodes M``, strategy "ddp"): each reduces a disjoint
shard of the initial states, the Gram sums are all-reduced (float64 sums, int64 counts), the later stages run on
every rank and rank 0 writes the outputs. Lightning starts the N local processes itself; under ``torchrun
--nproc_per_node N`` or SLURM ``srun --ntasks-per-node N --nodes M`` it joins the processes already started.

The system, the method and the bases are chosen in YAML by ``class_path`` / ``init_args``, so a class of your
own (a subclass of :class:`sdeoc_torch.systems.ControlAffineSDE`, of :class:`sdeoc_torch.pipelines.Pipeline` or
of :class:`sdeoc_torch.pipelines.BasisFactory`) in your own importable module works without touching the library.

Writes into ``--out``: ``controller.safetensors`` (load with ``sdeoc_torch.load_controller``),
``value.safetensors`` (methods with a value function; ``sdeoc_torch.load_value``), ``controller.pt2`` (the
controller as a ``torch.export`` program: ``torch.export.load(path).module()`` runs it without sdeoc_torch),
``metrics.json``, ``config.yaml`` (the resolved config), ``figures/*.png`` and TensorBoard event files under
``tensorboard/``. A folder that holds a finished run (its ``metrics.json`` or a controller file) is refused unless
``--overwrite`` is given, which removes the old run's artifacts first.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import yaml
from jsonargparse import ActionConfigFile, ArgumentParser

from sdeoc_torch.artifacts import save_controller, save_value
from sdeoc_torch.distributed import env_is_rank_zero
from sdeoc_torch.errors import ArtifactError, SDEOCError, ValidationError
from sdeoc_torch.export import export_controller
from sdeoc_torch.interrupt import Interrupted
from sdeoc_torch.learning import LEARNED_RBF_MOVED_KEYS, LearnedRBF
from sdeoc_torch.lightning import TensorBoardReporter, run_with_trainer
from sdeoc_torch.lightning.runner import TrainerOptions
from sdeoc_torch.pipelines import (
    KPI_MOVED_KEYS,
    PF_MOVED_KEYS,
    EvaluationConfig,
    KPIControl,
    LoggedData,
    LogSource,
    PFControl,
    Pipeline,
    Reporter,
    check_moved_keys,
    jsonable,
    run_pipeline,
)
from sdeoc_torch.progress import ProgressOptions
from sdeoc_torch.systems import ControlAffineSDE
from sdeoc_torch.task import Task, check_task_agrees

__all__ = ["build_parser", "main"]


def build_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="train.py",
        description="Data-driven stochastic optimal control: estimate operators, synthesise a controller, judge it.",
        exit_on_error=True,
    )
    p.add_argument("--config", action=ActionConfigFile, help="YAML config (see configs/)")
    p.add_argument("--out", type=str, default="runs/default", help="output folder")
    p.add_argument("--overwrite", type=bool, nargs="?", const=True, default=False,
                   help="replace a finished run in --out (otherwise refused)")
    p.add_argument("--runner", type=str, default="lightning", choices=["lightning", "plain"],
                   help="lightning: Trainer per stage (checkpoints, TensorBoard); plain: a simple loop (PNG only)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: leave torch's default)")
    p.add_argument("--float64", type=bool, default=True, help="set torch's default dtype to float64")
    p.add_subclass_arguments(ControlAffineSDE, "system", required=False,
                             help="the SDE (class_path/init_args); with --data: the judge (and the cost, without "
                                  "a task)")
    p.add_argument("--task", type=dict[str, Any] | None, default=None,
                   help="a task without dynamics (with --data): {n, m, box, q_matrix or q: 'module:function', r, "
                        "discount}")
    p.add_class_arguments(LoggedData, "data", help="a log of transitions to estimate from (--data FILE: data.path)")
    p.add_subclass_arguments(Pipeline, "method", required=True, help="the method (class_path/init_args)")
    p.add_class_arguments(EvaluationConfig, "evaluation", help="closed-loop judging (docs/JUDGING.md)")
    p.add_class_arguments(TrainerOptions, "trainer", help="Lightning Trainer options")
    p.add_argument("--evaluate", type=bool, default=True, help="run the closed-loop evaluation stage")
    return p


def _summary_metrics(pipeline: Pipeline) -> dict[str, float]:
    """Flat final metrics for hparams / the console (J, J/J*, stabilised share per controller)."""
    out: dict[str, float] = {}
    res = getattr(pipeline, "evaluation_result", None)
    if res is not None:
        for label, sc in res.scores.items():
            out[f"final/{label}/J"] = float(sc.J)
            out[f"final/{label}/stabilised_share"] = float(sc.stabilised)
            if sc.ratio is not None and math.isfinite(sc.ratio):
                out[f"final/{label}/J_ratio"] = float(sc.ratio)
    return out


#: class -> (old flat key -> new place), for configs written for version 0.1
_MOVED_KEYS = {PFControl: PF_MOVED_KEYS, KPIControl: KPI_MOVED_KEYS, LearnedRBF: LEARNED_RBF_MOVED_KEYS}


def _check_moved(node: Any, where: str) -> None:
    """Walk a raw config and name the new place of every 0.1 flat key of a known class (before jsonargparse,
    whose message would only say "not accepted")."""
    if isinstance(node, dict):
        init = node.get("init_args")
        cls = str(node.get("class_path", "")).rsplit(".", 1)[-1]
        for klass, moved in _MOVED_KEYS.items():
            if cls == klass.__name__ and isinstance(init, dict):
                check_moved_keys(init, moved, f"{where} ({cls})")
        for k, v in node.items():
            _check_moved(v, f"{where}.{k}" if where else str(k))
    elif isinstance(node, list):
        for v in node:
            _check_moved(v, where)


def _check_old_keys(argv: Sequence[str]) -> None:
    """Old flat keys in the config files and on the command line (``--method.init_args.n_states``)."""
    args = list(argv)
    for i, a in enumerate(args):
        if a == "--config" and i + 1 < len(args) and Path(args[i + 1]).is_file():
            _check_moved(yaml.safe_load(Path(args[i + 1]).read_text()), "")
        elif a.startswith("--") and ".init_args." in a:
            parts = a[2:].split("=")[0].split(".")
            moved = {**PF_MOVED_KEYS, **KPI_MOVED_KEYS} if parts[0] == "method" and len(parts) == 3 else {}
            check_moved_keys({parts[-1]: None}, moved, a.split("=")[0])


def _show_progress() -> None:
    """The library's progress lines (stage start/end, counters) on stderr, unless logging is configured already."""
    log = logging.getLogger("sdeoc_torch")
    if not log.hasHandlers():
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s %(message)s", datefmt="%H:%M:%S"))
        log.addHandler(handler)
    if log.level == logging.NOTSET:
        log.setLevel(logging.INFO)


def _interrupted(err: Interrupted, argv: Sequence[str]) -> str:
    """What an interrupted run prints: where it stopped, what is kept, and the command that resumes it."""
    again = shlex.join(["python", "train.py", *argv])
    if not err.resumable:
        how = f"run again from the beginning:\n  {again}"
    else:
        how = f"resume with:\n  {again} --trainer.resume true"
    return f"{err}\n{how}"


#: files whose presence marks a finished run in --out (and that --overwrite removes), 0.1 names included
RUN_ARTIFACTS = ("metrics.json", "controller.safetensors", "value.safetensors", "controller.pt2", "controller.pt",
                 "value.pt")


def _claim_out(out: Path, overwrite: bool, parser: ArgumentParser) -> None:
    """Refuse a folder that holds a finished run unless ``overwrite``; then remove its artifacts, so that no file
    of the old run (e.g. a value function the new method does not write) is left beside the new one."""
    found = [name for name in RUN_ARTIFACTS if (out / name).is_file()]
    if not found:
        return
    if not overwrite:
        parser.error(f"--out {out} holds a finished run ({', '.join(found)}); pass --overwrite to replace it, or "
                     f"choose another --out")
    if env_is_rank_zero():
        for name in found:
            (out / name).unlink(missing_ok=True)


def _export_program(controller: Any, path: Path, meta: dict[str, Any], probe: torch.Tensor) -> Path | None:
    """``controller.pt2``; a controller torch.export cannot trace (a user's class) is reported, not fatal: the
    safetensors artifact is written already."""
    try:
        return export_controller(controller, path, metadata=meta, example_input=probe)
    except (ArtifactError, ValidationError) as e:
        print(f"warning: {path.name} not written: {e}", file=sys.stderr)
        return None


def _data_shorthand(argv: Sequence[str]) -> list[str]:
    """``--data FILE`` (and ``--data=FILE``) as ``--data.path FILE``."""
    out: list[str] = []
    for a in argv:
        if a == "--data":
            out.append("--data.path")
        elif a.startswith("--data="):
            out.append("--data.path=" + a.split("=", 1)[1])
        else:
            out.append(a)
    return out


def _sources(init: Any, pipeline: Pipeline, parser: ArgumentParser) -> tuple[Any, Any]:
    """``(system or None, the task the artifacts describe)``; with a log the pipeline gets its
    :class:`LogSource` (a task of its own, or the cost view of the system, which then judges only)."""
    system, spec, data = init.system, init.task, init.data
    if not isinstance(data, LoggedData):
        data = LoggedData(**dict(data or {}))
    if data.path is None:
        if spec is not None:
            parser.error("a task without dynamics needs a log to estimate from: give --data FILE (or data.path)")
        if system is None:
            parser.error("give a system (system.class_path), or a log (--data FILE) with a task or a system")
        return system, system
    task = None
    if spec is not None:
        try:
            task = Task(**dict(spec))
        except TypeError as e:
            parser.error(f"invalid task: {e} (keys: n, m, box, q_matrix or q, r, discount, name)")
        except ValidationError as e:
            parser.error(f"invalid task: {e}")
    if task is None and system is None:
        parser.error("a log needs a task (task: {n, m, box, q_matrix or q, r}) or a system whose cost to use")
    if task is not None and system is not None:
        try:
            check_task_agrees(task, system)
        except ValidationError as e:
            parser.error(str(e))
    source = LogSource(data, task)
    pipeline.use_log(source)
    return system, system if system is not None else task


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Parse ``argv``, run, write the artifacts; returns ``{"out": path, "metrics": ..., "pipeline": ...}``.

    SIGINT and SIGTERM stop the run within seconds (``Interrupted`` is raised; run as a script, the resume
    command is printed and the exit status is 128 + the signal number)."""
    _show_progress()
    parser = build_parser()
    argv = _data_shorthand(list(argv) if argv is not None else sys.argv[1:])
    try:
        _check_old_keys(argv)
    except ValidationError as e:
        parser.error(f"invalid configuration: {e}")
    cfg = parser.parse_args(argv)
    if cfg.threads and cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    if cfg.float64:
        torch.set_default_dtype(torch.float64)
    out = Path(cfg.out)
    _claim_out(out, bool(cfg.overwrite), parser)
    out.mkdir(parents=True, exist_ok=True)
    try:
        init = parser.instantiate(cfg) if hasattr(parser, "instantiate") else parser.instantiate_classes(cfg)
    except (ValidationError, ValueError, TypeError) as e:
        parser.error(f"invalid configuration: {e}")
    pipeline = init.method
    try:
        system, subject = _sources(init, pipeline, parser)
    except ValidationError as e:
        parser.error(f"invalid configuration: {e}")
    evaluation: EvaluationConfig | None = init.evaluation if cfg.evaluate else None
    # several processes (--trainer.strategy ddp / devices > 1, torchrun, srun): only global rank 0 writes
    rank_zero = env_is_rank_zero()
    if rank_zero:
        saved = cfg.clone()
        saved.overwrite = False  # a rerun of the saved config into this folder must not replace the run silently
        (out / "config.yaml").write_text(parser.dump(saved))
    if cfg.runner != "lightning" and init.trainer.multi_process():
        parser.error("--trainer.strategy ddp / devices > 1 needs --runner lightning")

    t_start = time.perf_counter()
    if cfg.runner == "lightning":
        reporter: Reporter = TensorBoardReporter(out) if rank_zero else Reporter(None)
        try:
            run_with_trainer(pipeline, system, out, reporter, evaluation=evaluation, options=init.trainer)
        except (SDEOCError, Interrupted) as e:
            reporter.text("error", f"{type(e).__name__}: {e}")
            reporter.flush()
            raise
    else:
        reporter = Reporter(out)
        run_pipeline(pipeline, system, evaluation=evaluation, reporter=reporter, progress=ProgressOptions(
            every_s=init.trainer.progress_every_s, bar=None if init.trainer.enable_progress_bar else False))
    total = time.perf_counter() - t_start
    if not env_is_rank_zero():  # the process group exists now; the other ranks hold the same results
        return {"out": out, "metrics": None, "pipeline": pipeline, "paths": {}}

    # artifacts
    probe = subject.sample_box(16, generator=torch.Generator().manual_seed(0))
    meta = {"system": subject.name, "system_class": f"{type(subject).__module__}.{type(subject).__qualname__}",
            "n": subject.n, "m": subject.m, "method": type(pipeline).__name__}
    paths = {"controller": save_controller(pipeline.controller, out / "controller.safetensors", metadata=meta,
                                           example_input=probe)}
    if pipeline.value is not None:
        paths["value"] = save_value(pipeline.value, out / "value.safetensors", metadata=meta, example_input=probe)
    program = _export_program(pipeline.controller, out / "controller.pt2", meta, probe)
    if program is not None:
        paths["program"] = program
    final = _summary_metrics(pipeline)
    metrics = {"system": subject.name, "method": type(pipeline).__name__, **jsonable(pipeline.metrics),
               "summary": final, "wall_time_s": {**pipeline.timings, "total": total}}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    reporter.hparams({"system": subject.name, **pipeline.hparams()}, final)
    reporter.flush()
    if hasattr(reporter, "close"):
        reporter.close()

    if pipeline.evaluation_result is not None:
        print(pipeline.evaluation_result.table())
    print(f"\nfinished in {total:.1f} s")
    for k, v in final.items():
        if k.startswith("final/method/"):
            print(f"  {k.removeprefix('final/method/')}: {v:.4g}")
    print(f"controller: {paths['controller']}   (sdeoc_torch.load_controller(path))")
    if "program" in paths:
        print(f"program:    {paths['program']}   (torch.export.load(path).module(), no sdeoc_torch needed)")
    if "value" in paths:
        print(f"value:      {paths['value']}   (sdeoc_torch.load_value(path))")
    print(f"metrics:    {out / 'metrics.json'}")
    print(f"config:     {out / 'config.yaml'}")
    print(f"figures:    {out / 'figures'}")
    if cfg.runner == "lightning":
        print(f"TensorBoard: tensorboard --logdir {out}")
    return {"out": out, "metrics": metrics, "pipeline": pipeline, "paths": paths}


if __name__ == "__main__":
    try:
        main()
    except SDEOCError as err:
        print(f"error: {type(err).__name__}: {err}", file=sys.stderr)
        sys.exit(1)
    except Interrupted as err:
        print(_interrupted(err, sys.argv[1:]), file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        # not sys.exit: the interpreter's final clean-up of a large program's objects took 5 to 8 s after the
        # stop (benchmarks/INTERRUPT.md), and what is worth keeping (checkpoints, events) is on disk already
        os._exit(err.exit_code)
