"""Recovery by CMA-ES beside the paper's GA, at the paper's evaluations per run.

    python benchmarks/recovery_methods.py --intact DIR --damage 3,7 [--fitness recovery]
        [--upright] [--runs 5] [--lam 25] [--generations 302] [--tries K --try-generations G] [--json OUT]

Each damaged body (our joint numbers) gets ``--runs`` independent CMA-ES runs of
``--lam`` offspring for ``--generations`` (default 25 x 302 = 7,550 evaluations, what
the paper's GA scores per run: 50 initial genomes, then 25 offspring in each of 300
generations), on the fitness the GA uses: the paper's trajectory error to the intact
gait (``recovery``, ``--upright`` adding the term that makes an upside-down sample cost
at least standing still), or distance along +X (``distance_x``: a bound's search). Rollouts
run on the configured backend (C MuJoCo on a CPU), 10 s episodes. The best genome of
each run is re-simulated on its damaged body; the table gives the distance along +X
as a ratio of the intact gait's, the upright share and the runs that end upside down,
as Table 2 does. With ``--tries K``, each run first searches K independent tries for
``--try-generations`` and continues only the best of them for the generations left (the
same evaluations per run: a run that starts in a poor basin gets other chances). ``--json``
writes the rows.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import numpy as np

from mjx_recover.config import Config
from mjx_recover.evolution import cmaes
from mjx_recover.evolution.evaluators import make_evaluator
from mjx_recover.evolution.ga import run_keys
from mjx_recover.evolution.starts import start_scenarios
from mjx_recover.experiments import intact as intact_exp
from mjx_recover.sim import damage as dmg
from mjx_recover.sim.robot import load_robot


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--intact", required=True, help="a results folder holding the intact gait")
  ap.add_argument("--damage", default="3,7", help="our joint numbers, comma-separated")
  ap.add_argument("--fitness", choices=("recovery", "distance_x"), default="recovery")
  ap.add_argument("--upright", action="store_true",
                  help="recovery with the upright term (an upside-down sample costs at least standing still)")
  ap.add_argument("--runs", type=int, default=5)
  ap.add_argument("--lam", type=int, default=25)
  ap.add_argument("--generations", type=int, default=302)
  ap.add_argument("--tries", type=int, default=1,
                  help="each run first searches this many independent tries for --try-generations, "
                       "then continues the best of them; the evaluations per run stay lam x generations")
  ap.add_argument("--try-generations", type=int, default=60)
  ap.add_argument("--sigma0", type=float, default=0.5)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--backend", default="auto")
  ap.add_argument("--json", default=None)
  args = ap.parse_args(argv)

  robot = load_robot()
  cfg = Config(recovery_runs=args.runs, seed=args.seed, backend=args.backend, upright=args.upright)
  intact, _ = intact_exp.load(args.intact, cfg, robot)
  damages = [dmg.parse(j.strip(), robot) for j in args.damage.split(",")]
  sc = start_scenarios(robot, cfg, damages)
  s = len(damages)
  baseline = np.broadcast_to(intact.baseline_xy, (s,) + intact.baseline_xy.shape) \
      if args.fitness == "recovery" else None
  p = cmaes.CMAParams(n=cfg.ga.genome_size, lam=args.lam, low=cfg.ga.init_low, high=cfg.ga.init_high,
                      sigma0=args.sigma0)
  t = time.perf_counter()
  with make_evaluator(robot, cfg, args.fitness) as ev:
    fitness = (lambda x: ev._fitness(sc, baseline, np.asarray(x))) if ev.backend == "mujoco" \
        else jax.jit(lambda x: ev._fitness(sc, baseline, x))

    def progress(g, best):
      if g % 25 == 0 or g == args.generations:
        print(f"generation {g}: best {np.array2string(best, precision=3)} ({time.perf_counter() - t:.0f} s)",
              flush=True)

    if args.tries == 1:
      states, history = cmaes.search(fitness, run_keys(args.seed, s, args.runs, stream=3), p, args.generations,
                                     progress)
    else:  # tries x try-generations, then the best try of each run for the generations left
      rest = args.generations - args.tries * args.try_generations
      if rest < 1:
        ap.error("--tries x --try-generations must leave generations for the best try")
      tried, early = cmaes.search(fitness, run_keys(args.seed, s, args.runs * args.tries, stream=3), p,
                                  args.try_generations, progress)
      states, late = cmaes.search(fitness, None, p, rest, progress, states=cmaes.best_tries(tried, args.tries))
      history = np.concatenate([early.reshape(early.shape[:2] + (args.runs, args.tries)).max(-1), late])
    traj = ev.simulate(sc, np.asarray(states.best))
    backend = ev.backend
  wall = time.perf_counter() - t
  distance = np.asarray(traj.displacement[..., 0])
  up = np.asarray(traj.up)
  rows = []
  tries = f", each the best of {args.tries} tries of {args.try_generations} generations" if args.tries > 1 else ""
  upright = " with the upright term" if args.upright else ""
  print(f"CMA-ES ({args.fitness}{upright}{tries}), {args.runs} runs x {args.lam} x {args.generations} "
        f"({args.lam * args.generations:,} evaluations per run), {backend}, {wall:.0f} s; "
        f"intact gait {intact.distance_x:.3f} m")
  for i, damage in enumerate(damages):
    row = {"damage": damage.name, "mean_distance_x": float(distance[i].mean()),
           "std_distance_x": float(distance[i].std()), "run_distances_x": distance[i].tolist(),
           "recovery_ratio": float(distance[i].mean() / intact.distance_x),
           "upright_fraction": float(np.mean(up[i] > 0)), "upside_down_runs": int(np.sum(up[i, :, -1] < 0)),
           "best_fitness": np.asarray(states.best_fitness)[i].tolist()}
    rows.append(row)
    print(f"  {damage.name}: {row['mean_distance_x']:.3f} +- {row['std_distance_x']:.3f} m, "
          f"ratio {row['recovery_ratio']:.1%}, upright {row['upright_fraction']:.0%}, "
          f"{row['upside_down_runs']} of {args.runs} upside down")
  if args.json:
    with open(args.json, "w") as f:
      json.dump({"method": "cmaes", "fitness": args.fitness, "upright": args.upright, "runs": args.runs, "lam": args.lam,
                 "generations": args.generations, "evaluations_per_run": args.lam * args.generations,
                 "sigma0": args.sigma0, "seed": args.seed, "tries": args.tries,
                 "try_generations": args.try_generations if args.tries > 1 else None, "backend": backend, "wall_s": wall,
                 "intact_distance_x": intact.distance_x, "episode_seconds": cfg.episode_seconds,
                 "rows": rows, "best_history": history.tolist()}, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
