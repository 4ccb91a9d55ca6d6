"""Command line: ``python -m mjx_recover.run [--experiment ...]``. Host-side, impure.

It parses, sets the run up and dispatches to :mod:`mjx_recover.experiments`; it holds no
science. Bad input ends in one ``error: ...`` line on stderr and exit status 2, before
any file is touched (``--debug`` shows the traceback instead).
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import shutil
import signal
import sys
import time

from mjx_recover import experiments
from mjx_recover.cli import args as cli_args
from mjx_recover.cli.progress import ProgressBar, Work
from mjx_recover.cli.runtime import (Processes, StopRequest, agreed, backend_line, device_info, device_line,
                                     primary, processes_from, setup_compilation_cache, start_processes, versions)
from mjx_recover.config.spec import RunSpec
from mjx_recover.evolution.evolve import Interrupted
from mjx_recover.experiments import intact as intact_gait
from mjx_recover.experiments import upper_bound, videos
from mjx_recover.experiments.context import RunContext
from mjx_recover.sim import damage as dmg
from mjx_recover.sim import mujoco_backend
from mjx_recover.sim.backends import phase_backend, resolve_backend
from mjx_recover.sim.robot import RobotError, load_robot
from mjx_recover.sim.rollout import EpisodeError
from mjx_recover.storage import checkpoint as ck
from mjx_recover.storage import results as rs

USER_ERRORS = (RobotError, dmg.DamageError, EpisodeError, rs.ResultsError, ck.CheckpointError, ValueError,
               OSError)  # OSError: a missing file, a read-only or full disk
build_parser = cli_args.build_parser  # the parser, for tests and docs


def main(argv=None) -> int:
  """Runs the command line ``argv``; returns the exit status."""
  args = build_parser().parse_args(argv)
  stop = StopRequest()
  stop.install()
  procs = None
  where = {"out": args.out}  # the results folder, once chosen (for the resume line)
  try:
    procs = processes_from(args)
    if procs.primary:
      return _main(args, stop, procs, where)
    with open(os.devnull, "w") as quiet, contextlib.redirect_stdout(quiet):
      return _main(args, stop, procs, where)  # process 0 reports; errors still reach stderr
  except USER_ERRORS as e:
    if args.debug:
      raise
    print(f"error: {e}", file=sys.stderr)
    return 2
  except Interrupted as e:
    every = (" on every process, each with its --coordinator, --num-processes, --process-id"
             if procs is not None and procs.count > 1 else "")
    print(f"interrupted: {e}; checkpoint in {where['out']}/{ck.FOLDER}. Resume with{every}:\n"
          f"  python -m mjx_recover.run --resume {where['out']}", file=sys.stderr)
    return 128 + (stop.signum or signal.SIGTERM)  # no signal here: another process of the run had one
  except KeyboardInterrupt:
    print("interrupted (no checkpoint of the current chunk)", file=sys.stderr)
    return 130
  finally:
    stop.uninstall()


def finished(folder: pathlib.Path) -> bool:
  """Whether the run in ``folder`` ran to its end (its summary has the whole run's wall time)."""
  try:
    return "wall_s" in rs.read_json(folder / rs.SUMMARY).get("timing", {})
  except (OSError, ValueError):
    return False


def _main(args, stop: StopRequest, procs: Processes, where: dict) -> int:
  t0 = time.perf_counter()
  spec = cli_args.resume_spec(args) if args.resume else cli_args.spec_from_args(args)
  cfg = spec.config
  if args.resume and finished(pathlib.Path(args.resume)):
    print(f"{args.resume}: this run is already complete; nothing to resume (its results are unchanged)")
    return 0
  if procs.count > 1:  # before anything starts JAX: jax.distributed must come first
    if cfg.backend == "mujoco":
      raise ValueError("--backend mujoco runs in one process; several processes need --backend mjx")
    if args.out is None and not args.resume:
      raise ValueError("several processes need --out, a folder every process sees")
    if not args.resume:
      rs.choose_folder(args.out, spec.experiment, args.overwrite, create=False)  # before anyone writes
    start_processes(procs)
    stop = agreed(stop)
  robot = load_robot(cfg.xml)
  cfg.episode.control_steps(robot.timestep)
  plan = experiments.plan(spec, robot)
  if spec.repertoire:
    from mjx_recover.evolution import repertoire as rp
    rp.load(pathlib.Path(spec.repertoire) / "repertoire.npz")  # a missing or bad one fails before any work
  loaded = intact_gait.load(spec.intact, cfg, robot) if spec.intact else None  # a bad one fails before any folder
  if spec.seed_runs:
    upper_bound.seed_controllers(spec.seed_runs, list(plan.damages), cfg, robot)  # likewise
  summary = {"experiment": spec.experiment, "device": device_info(), "versions": versions(),
             "backend": resolve_backend(cfg.backend), "config": cfg.to_dict()}
  out = _results_folder(args, spec)
  where["out"] = str(out)
  cache = setup_compilation_cache(not args.no_compile_cache)
  mujoco_backend.keep_pools()  # one pool for every phase of the run
  print(device_line())
  print(backend_line(cfg))
  print(f"results: {out}" + (f"  (compilation cache: {cache})" if cache else ""))
  work = _work(spec, robot, plan)
  if work.phases:  # none for detect: its plant trials have a bar of their own
    print(work.text())
    summary["plan"] = work.plan()
  ctx = RunContext(out=out, primary=primary(), bar=lambda label, total: ProgressBar(label, total, work),
                   stop=stop, checkpoint_every=spec.checkpoint_every)
  earlier = _earlier_parts(out) if args.resume else []
  try:
    if loaded:
      gait, part = loaded
      print(f"intact gait from {spec.intact}: {gait.distance_x:.3f} m along +X")
    else:
      gait, part = intact_gait.run(ctx, robot, cfg)
    summary.update(part)
    ctx.write_json(rs.SUMMARY, summary)
    if spec.experiment == "intact" and spec.video and ctx.primary:
      videos.write(ctx, robot, cfg, gait)
    summary.update(experiments.run(ctx, robot, spec, gait, plan))
  except Interrupted:
    if ctx.primary:
      (out / ck.FOLDER).mkdir(exist_ok=True)
      rs.write_json(out / ck.FOLDER / PARTS, {"wall_s": [*earlier, time.perf_counter() - t0]})
    raise
  parts = [*earlier, time.perf_counter() - t0]
  timing = summary.setdefault("timing", {})
  timing["wall_s"] = sum(parts)  # the whole run's, over every part of an interrupted one
  if earlier:
    timing["parts_wall_s"] = parts
  ctx.write_json(rs.SUMMARY, summary)
  if procs.count > 1:
    from jax.experimental import multihost_utils
    multihost_utils.sync_global_devices("mjx_recover: results written")  # none exits while others work
  print(f"wrote {out / rs.SUMMARY}")
  return 0


PARTS = "parts.json"  # in checkpoints/: the wall time of each interrupted part of the run


def _earlier_parts(out: pathlib.Path) -> list[float]:
  """Wall seconds of the run's interrupted parts before this one (none if unrecorded)."""
  try:
    return [float(x) for x in rs.read_json(out / ck.FOLDER / PARTS)["wall_s"]]
  except (OSError, ValueError, KeyError, TypeError):
    return []


def _results_folder(args, spec: RunSpec) -> pathlib.Path:
  """The run's folder: the resumed one, or a new one holding run.json (process 0 makes it)."""
  if args.resume:
    return pathlib.Path(args.resume)
  if not primary():
    return pathlib.Path(args.out)
  out = rs.choose_folder(args.out, spec.experiment, args.overwrite)
  rs.write_json(out / rs.RUN, spec.to_json())
  if args.overwrite:  # the earlier run's checkpoints go with it: this run starts afresh
    shutil.rmtree(out / ck.FOLDER, ignore_errors=True)
  return out


def _work(spec: RunSpec, robot, plan: experiments.Plan) -> Work:
  """The run's work per phase, for the start-up line and the time left."""
  import jax  # started by now (jax.distributed, where used, came first)
  cfg = spec.config
  processes = cfg.processes or os.cpu_count() or 1
  return Work.of(cfg, cfg.episode.physics_steps(robot.timestep), not spec.intact, plan.label,
                 len(plan.faults) if spec.experiment in experiments.CLOSED_LOOPS else len(plan.damages),
                 plan.calibration, engine=lambda batch: phase_backend(cfg.backend, batch, processes),
                 accelerator=jax.default_backend() != "cpu", processes=processes)
