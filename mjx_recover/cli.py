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

from mjx_recover import damage as dmg
from mjx_recover import experiment as ex
from mjx_recover import results as rs
from mjx_recover.robot import RobotError, load_robot
from mjx_recover.rollout import EpisodeError

EXPERIMENTS = ("intact",)
USER_ERRORS = (RobotError, dmg.DamageError, EpisodeError, rs.ResultsError, ValueError, FileNotFoundError)


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
      prog="python -m mjx_recover.run",
      description="Evolve a quadruped gait, damage the robot, and evolve its recovery (MJX).")
  p.add_argument("--experiment", choices=EXPERIMENTS, default="intact",
                 help="what to run (default: %(default)s)")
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
      "chunk": args.chunk,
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


def run_intact(robot, cfg: ex.Config, out: pathlib.Path) -> dict:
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
  return {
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
  out = rs.choose_folder(args.out, args.experiment, args.overwrite)
  cache = setup_compilation_cache(not args.no_compile_cache)
  print(device_line())
  print(f"results: {out}" + (f"  (compilation cache: {cache})" if cache else ""))
  summary = {"experiment": args.experiment, "device": device_info(), "versions": versions(),
             "config": cfg.to_dict()}
  if args.experiment == "intact":
    summary.update(run_intact(robot, cfg, out))
  summary.setdefault("timing", {})["wall_s"] = time.perf_counter() - t0
  rs.write_json(out / rs.SUMMARY, summary)
  print(f"wrote {out / rs.SUMMARY}")
  return 0
