"""Command line: ``python -m mjx_recover.run [--experiment ...]``. Host-side, impure.

Bad input ends in one ``error: ...`` line on stderr and exit status 2, before any
file is touched (``--debug`` shows the traceback instead).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

import numpy as np

from mjx_recover import damage as dmg
from mjx_recover import experiment as ex
from mjx_recover import results as rs
from mjx_recover.robot import RobotError, load_robot
from mjx_recover.rollout import EpisodeError

EXPERIMENTS = ("pipeline", "intact", "table2", "recover")
USER_ERRORS = (RobotError, dmg.DamageError, EpisodeError, rs.ResultsError, ValueError, FileNotFoundError)


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
      prog="python -m mjx_recover.run",
      description="Evolve a quadruped gait, damage the robot, and evolve its recovery (MJX).")
  p.add_argument("--experiment", choices=EXPERIMENTS, default="pipeline",
                 help="pipeline (default): the intact gait, then Table 2; intact: the gait only; "
                      "table2: the 8 amputations x --recovery-runs; recover: one --damage scenario")
  p.add_argument("--intact", metavar="DIR",
                 help="load the intact gait from an earlier results folder instead of evolving it")
  p.add_argument("--damage", help="for --experiment recover: e.g. 5, knee_front_left, limp:3,weak:2:0.5")
  p.add_argument("--recovery-runs", type=int, help="independent recovery runs per scenario (paper: 5)")
  p.add_argument("--recovery-init", choices=ex.RECOVERY_INITS,
                 help="recovery starts from a random population (paper) or one seeded with the intact genome")
  p.add_argument("--out", help="results folder (default: a fresh folder under results/)")
  p.add_argument("--overwrite", action="store_true", help="allow --out to hold earlier results")
  p.add_argument("--quick", action="store_true",
                 help="small population, few generations, short episodes: minutes on a 2-core CPU")
  p.add_argument("--xml", help="robot MJCF, with its description beside it (default: xml/quadruped.xml)")
  p.add_argument("--seed", type=int)
  p.add_argument("--population", type=int)
  p.add_argument("--generations", type=int)
  p.add_argument("--runs", type=int, help="independent intact-gait runs (the best is kept)")
  p.add_argument("--episode-seconds", type=float)
  p.add_argument("--chunk", type=int, help="generations per compiled chunk (progress granularity)")
  p.add_argument("--no-compile-cache", action="store_true",
                 help="do not use JAX's persistent compilation cache (also MJX_RECOVER_NO_CACHE=1)")
  p.add_argument("--debug", action="store_true", help="show tracebacks")
  return p


def config_from_args(args: argparse.Namespace) -> ex.Config:
  overrides = {
      "xml": args.xml, "seed": args.seed, "population": args.population,
      "generations": args.generations, "runs": args.runs, "episode_seconds": args.episode_seconds,
      "chunk": args.chunk, "recovery_runs": args.recovery_runs, "recovery_init": args.recovery_init,
  }
  overrides = {k: v for k, v in overrides.items() if v is not None}
  return ex.Config.quick(**overrides) if args.quick else ex.Config(**overrides)


def device_line() -> str:
  import jax
  devices = jax.devices()
  return f"device: {devices[0].platform} ({devices[0].device_kind}) x{len(devices)}"


def device_info() -> dict:
  import jax
  devices = jax.devices()
  return {"platform": devices[0].platform, "kind": devices[0].device_kind, "count": len(devices)}


def versions() -> dict:
  import jax
  import mujoco

  import mjx_recover
  from importlib import metadata
  return {"jax": jax.__version__, "mujoco": mujoco.__version__,
          "mujoco_mjx": metadata.version("mujoco-mjx"), "mjx_recover": mjx_recover.__version__,
          "python": sys.version.split()[0]}


class ProgressBar:
  """A tqdm bar on stderr showing generation, best and mean fitness and env-steps/s."""

  def __init__(self, label: str, generations: int):
    from tqdm import tqdm
    self.bar = tqdm(total=generations, desc=label, unit="gen", file=sys.stderr, dynamic_ncols=True)

  def __call__(self, p: ex.Progress):
    self.bar.n = p.generation
    self.bar.set_postfix_str(f"best {p.best:.3f} mean {p.mean:.3f} steps/s {p.steps_per_s:,.0f}"
                             + (f" diverged {p.diverged}" if p.diverged else ""))
    self.bar.refresh()

  def close(self):
    self.bar.close()


def run_intact(robot, cfg: ex.Config, out: pathlib.Path) -> tuple[ex.Intact, dict]:
  """Evolves the intact gait and writes its files; returns it and its summary part."""
  from mjx_recover import plots
  bar = ProgressBar("intact gait", cfg.generations)
  try:
    res = ex.evolve_intact(robot, cfg, progress=bar)
  finally:
    bar.close()
  ev = res.evolve
  rs.write_npz(out / rs.INTACT, genome=res.genome, baseline_xy=res.baseline_xy, xy=res.trajectory.xy,
               start_xy=res.trajectory.start_xy, touch=res.trajectory.touch,
               best_fitness=ev.history.best[:, 0], mean_fitness=ev.history.mean[:, 0])
  plots.baseline_trajectory(res.baseline_xy, res.distance_x, path=out / "baseline_trajectory.png")
  plots.fitness_curves({f"run {r}": ev.history.best[:, 0, r] for r in range(cfg.runs)},
                       "distance along +X (m)", "Intact gait: best per generation",
                       path=out / "intact_fitness.png")
  print(f"intact gait: {res.distance_x:.3f} m along +X (initial best {res.initial_best_distance_x:.3f} m)")
  part = {
      "intact": {
          "distance_x": res.distance_x,
          "initial_best_distance_x": res.initial_best_distance_x,
          "run_distances_x": res.run_distances.tolist(),
          "final_xy": res.baseline_xy[-1].tolist(),
          "min_height": float(res.trajectory.min_height),
          "file": rs.INTACT,
      },
      "timing": {"compile_s": res.compile_s, "run_s": ev.run_s, "env_steps": ev.env_steps,
                 "env_steps_per_s": ev.env_steps / ev.run_s},
      "diverged_rollouts": int(ev.history.diverged.sum()),
  }
  return ex.Intact(res.genome, res.baseline_xy, res.distance_x, res.trajectory.touch), part


# Settings an intact gait must share with the recovery that compares against it.
INTACT_SETTINGS = ("episode_seconds", "control_substeps", "hidden", "bias", "oscillator_hz",
                   "touch_encoding")


def load_intact(folder: str, cfg: ex.Config) -> tuple[ex.Intact, dict]:
  """Loads the intact gait of an earlier results folder, checking it fits ``cfg``."""
  path = pathlib.Path(folder)
  try:
    summary = rs.read_json(path / rs.SUMMARY)
    saved = np.load(path / summary["intact"]["file"])
    intact = ex.Intact(saved["genome"], saved["baseline_xy"], float(summary["intact"]["distance_x"]),
                       saved["touch"])
  except (OSError, KeyError, ValueError) as e:
    raise rs.ResultsError(f"--intact {path}: no readable intact gait there ({e})") from None
  for key in INTACT_SETTINGS:
    if summary["config"].get(key) != getattr(cfg, key):
      raise rs.ResultsError(
          f"--intact {path} was evolved with {key}={summary['config'].get(key)!r}, but this run "
          f"uses {getattr(cfg, key)!r}; pass the same setting or evolve a new intact gait")
  if pathlib.Path(summary["config"]["xml"]).resolve() != pathlib.Path(cfg.xml).resolve():
    raise rs.ResultsError(f"--intact {path} was evolved for {summary['config']['xml']}, not {cfg.xml}")
  if intact.genome.shape != (cfg.controller.genome_size,):
    raise rs.ResultsError(f"--intact {path}: genome of {intact.genome.size} weights, expected "
                          f"{cfg.controller.genome_size}")
  print(f"intact gait from {path}: {intact.distance_x:.3f} m along +X")
  return intact, {"intact": {**summary["intact"], "loaded_from": str(path)}}


def run_recovery(robot, cfg: ex.Config, intact: ex.Intact, damages: list, out: pathlib.Path,
                 label: str) -> dict:
  """Detects, recovers and reports the damages; writes table, arrays and plots."""
  from mjx_recover import report
  ev = ex.Evaluator(robot, cfg, "recovery")
  before = ex.detect(robot, cfg, intact, damages, evaluator=ev)
  detection = {"scenarios": before.scenarios, "threshold": before.calibration.threshold,
               "false_alarm_rate": before.calibration.false_alarm_rate,
               "detection_rate": float(np.mean([v["detected"] for v in before.scenarios])),
               "calibration_scores": before.calibration.calibration_scores.tolist(),
               "holdout_scores": before.calibration.holdout_scores.tolist()}
  print(report.detection_text(detection))
  bar = ProgressBar(label, cfg.generations)
  try:
    rec = ex.recover(robot, cfg, intact, damages, progress=bar, evaluator=ev,
                     unadapted=before.trajectories)
  finally:
    bar.close()
  after = ex.detect(robot, cfg, intact, damages, evaluator=ev, genomes=rec.genomes[:, 0])
  detection["after_recovery"] = after.scenarios
  rows = ex.table2_rows(robot, rec, intact)
  table = report.table2_markdown(rows, intact.distance_x, cfg.recovery_runs)
  print(table)
  rs.write_text(out / "table2.md", table)
  rs.write_text(out / "table2.csv", report.table2_csv(rows))
  rs.write_npz(out / "recovery.npz", genomes=rec.genomes, error=rec.error, distance_x=rec.distance_x,
               xy=rec.recovered.xy, start_xy=rec.recovered.start_xy, touch=rec.recovered.touch,
               unadapted_xy=rec.unadapted.xy, unadapted_start_xy=rec.unadapted.start_xy,
               unadapted_touch=rec.unadapted.touch, best_error=-rec.evolve.history.best,
               damages=np.array([d.name for d in damages]))
  _recovery_plots(robot, cfg, intact, rec, rows, out)
  ev_res = rec.evolve
  return {
      "table2": rows,
      "detection": detection,
      "recovery": {"runs": cfg.recovery_runs, "init": cfg.recovery_init, "file": "recovery.npz",
                   "compile_s": ev.compile_s, "run_s": ev_res.run_s, "env_steps": ev_res.env_steps,
                   "env_steps_per_s": ev_res.env_steps / ev_res.run_s},
      "diverged_rollouts_recovery": int(ev_res.history.diverged.sum()),
  }


def _recovery_plots(robot, cfg, intact, rec, rows, out):
  from mjx_recover import plots
  names = [r["name"] if r["joint"] is None else f"{r['joint']}: {r['name']}" for r in rows]
  unadapted = rec.unadapted.relative_xy
  recovered = rec.recovered.relative_xy
  plots.trajectories(intact.baseline_xy, dict(zip(names, unadapted)),
                     "Intact controller on the damaged bodies (Fig. 4b)", path=out / "fig4b_unadapted.png")
  plots.trajectory_panels(intact.baseline_xy, dict(zip(names, recovered)),
                          "Recovered controllers (solid) against the intact gait (dotted) (Fig. 6)",
                          path=out / "fig6_recovered.png")
  feet = [f.site.replace("foot_", "") for f in robot.spec.feet]
  dt = cfg.episode.control_dt(robot.timestep)
  for i, name in enumerate(names):
    runs = rec.error[i]
    best = int(np.argmin(runs))
    plots.gait_diagrams({"intact body, intact controller": intact.touch,
                         f"damaged ({name}), intact controller": rec.unadapted.touch[i],
                         f"damaged ({name}), recovered controller": rec.recovered.touch[i, best]},
                        feet, dt, seconds=min(cfg.episode_seconds, 4.0),
                        path=out / f"fig7_gait_{rec.damages[i].name.replace(':', '_').replace(',', '+')}.png")
  plots.fitness_curves({n: -rec.evolve.history.best[:, i] for i, n in enumerate(names)},
                       "trajectory error to the baseline (m)", "Recovery: best per generation",
                       path=out / "recovery_curves.png")


def setup_compilation_cache(enabled: bool) -> str | None:
  """Turns on JAX's persistent compilation cache in a user cache folder; returns it."""
  import jax
  if not enabled or os.environ.get("MJX_RECOVER_NO_CACHE"):
    return None
  folder = os.environ.get("MJX_RECOVER_CACHE_DIR") or os.path.join(
      os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "mjx_recover", "jax")
  jax.config.update("jax_compilation_cache_dir", folder)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  return folder


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  try:
    return _main(args)
  except USER_ERRORS as e:
    if args.debug:
      raise
    print(f"error: {e}", file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print("interrupted", file=sys.stderr)
    return 130


def _main(args) -> int:
  t0 = time.perf_counter()
  cfg = config_from_args(args)
  robot = load_robot(cfg.xml)
  cfg.episode.control_steps(robot.timestep)
  damages = None
  if args.experiment == "recover":
    if not args.damage:
      raise ValueError("--experiment recover needs --damage (e.g. --damage 5)")
    damages = [dmg.parse(args.damage, robot)]
    for d in damages:
      dmg.scenario(robot, d)  # refuses an out-of-range locked angle before any work
  elif args.damage:
    raise ValueError("--damage goes with --experiment recover")
  if args.intact and args.experiment == "intact":
    raise ValueError("--intact loads a gait for recovery; --experiment intact evolves one")
  summary = {"experiment": args.experiment, "device": device_info(), "versions": versions(),
             "config": cfg.to_dict()}
  out = rs.choose_folder(args.out, args.experiment, args.overwrite)
  cache = setup_compilation_cache(not args.no_compile_cache)
  print(device_line())
  print(f"results: {out}" + (f"  (compilation cache: {cache})" if cache else ""))
  if args.intact:
    intact, part = load_intact(args.intact, cfg)
  else:
    intact, part = run_intact(robot, cfg, out)
  summary.update(part)
  rs.write_json(out / rs.SUMMARY, summary)
  if args.experiment != "intact":
    damages = damages or ex.amputations(robot)
    label = "table 2" if args.experiment in ("pipeline", "table2") else f"recover {damages[0].name}"
    summary.update(run_recovery(robot, cfg, intact, damages, out, label))
  summary.setdefault("timing", {})["wall_s"] = time.perf_counter() - t0
  rs.write_json(out / rs.SUMMARY, summary)
  print(f"wrote {out / rs.SUMMARY}")
  return 0
