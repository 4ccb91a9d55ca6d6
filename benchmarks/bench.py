"""Throughput of the batched MJX rollout against a C MuJoCo process pool, one process;
the Table 2 pipeline end to end; compilation cold and with the persistent cache.

    python benchmarks/bench.py [--sizes 50 2000 8192 32768] [--peer-rollouts 64]
                               [--table2-generations 20]

Prints a table last, appends a JSON line to benchmarks/results.jsonl (or --jsonl).
Env-steps are physics steps (one mjx.step = one mujoco.mj_step), 10 s episodes of the
closed-loop paper controller on the intact robot, random genomes.

``--table2-generations N`` runs ``python -m mjx_recover.run --backend mjx`` (paper
settings but N generations for the intact gait and for the recoveries) in a fresh
compilation cache, and extrapolates its wall time to 300 generations from the
measured run time per generation (compile time counted once); then an intact-only run
in a second process with the same cache gives the warm compile time.
"""

from __future__ import annotations

import argparse
import datetime
import json
import multiprocessing as mp
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

# Paper Table 2 workload, in rollouts: intact 50 + 300 x 25, recovery 8 x 5 x that.
ROLLOUTS_INTACT = 50 + 300 * 25
ROLLOUTS_TABLE2 = ROLLOUTS_INTACT + 8 * 5 * ROLLOUTS_INTACT
TABLE2_SECONDS = 10.0


def _peer_worker(args):
  genomes, seconds = args
  from mjx_recover.config import Config
  from mjx_recover.sim import mujoco_backend as mb
  from mjx_recover.sim.robot import load_robot
  robot = load_robot()
  cfg = Config(episode_seconds=seconds)
  from mjx_recover.sim.rollout import Layout
  layout = Layout.of(robot)
  import mujoco
  data = mujoco.MjData(robot.mj_model)
  out = []
  for g in genomes:
    t = mb.rollout(robot.mj_model, g, layout=layout, controller=cfg.controller, episode=cfg.episode,
                   data=data)
    out.append(float(t.xy[-1, 0] - t.start_xy[0]))
  return out


def peer(n: int, workers: int, seconds: float) -> float:
  """C MuJoCo env-steps/s over a pool of ``workers`` processes (fork-join, as the paper)."""
  rng = np.random.default_rng(0)
  genomes = rng.uniform(-1, 1, (n, 32))
  chunks = [(genomes[i::workers], seconds) for i in range(workers)]
  ctx = mp.get_context("spawn")
  with ctx.Pool(workers) as pool:
    pool.map(_peer_worker, [(genomes[:1], seconds)] * workers)  # warm up imports
    t = time.perf_counter()
    pool.map(_peer_worker, chunks)
    dt = time.perf_counter() - t
  steps = n * round(seconds / 0.01)
  return steps / dt


def time_rollouts(run, sc, n: int):
  """Compile time, best-of-2 wall time of one batched episode of ``n`` random genomes, its
  trajectories (after a warm-up call) and the compiled executable."""
  import jax
  g = jax.random.uniform(jax.random.key(n), (1, n, 32), minval=-1, maxval=1)
  t = time.perf_counter()
  exe = run.lower(sc, g).compile()
  compile_s = time.perf_counter() - t
  out = jax.block_until_ready(exe(sc, g))  # warm
  times = []
  for _ in range(2):
    t = time.perf_counter()
    jax.block_until_ready(exe(sc, g))
    times.append(time.perf_counter() - t)
  return compile_s, min(times), out, exe


def mjx_throughput(sizes, seconds: float, impl: str = "jax", precision: bool = True):
  """One row per batch size: env-steps/s, ms per physics step, compile time, finite
  fraction, of the MJX implementation ``impl`` ("jax" or "warp"), traced as the evaluators
  trace it (:func:`rollout.physics_precision`), or without it (``precision=False``: the
  row's impl reads "jax-tf32" for MJX-JAX on a GPU, XLA's default matmuls)."""
  import contextlib
  import jax
  from mjx_recover.sim import damage as dmg
  from mjx_recover.sim import rollout as ro
  from mjx_recover.config import Config
  from mjx_recover.evolution import evaluators
  from mjx_recover.sim.robot import load_robot
  robot = load_robot()
  cfg = Config(episode_seconds=seconds)
  ev = evaluators.Evaluator(robot, cfg, "distance_x", impl=impl)
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
  run = jax.jit(ev._rollouts)

  def traced():
    return ro.physics_precision(impl, jax.devices()[0]) if precision else contextlib.nullcontext()

  name = impl if precision else f"{impl}-tf32"
  rows = []
  for n in sizes:
    with traced():
      compile_s, dt, out, _ = time_rollouts(run, sc, n)
    steps = n * ev.physics_steps
    stats = jax.devices()[0].memory_stats() or {}
    finite = float(np.asarray(out.finite).mean())
    rows.append({"impl": name, "batch": n, "compile_s": compile_s, "run_s": dt, "steps_per_s": steps / dt,
                 "ms_per_step": 1e3 * dt / ev.physics_steps, "finite": finite,
                 "peak_bytes": stats.get("peak_bytes_in_use")})
    print(f"{name} batch {n:6d}: {steps / dt:14,.0f} env-steps/s  ({1e3 * dt / ev.physics_steps:.3f} ms/step, "
          f"compile {compile_s:.1f} s, finite {finite:.3f})", flush=True)
    del out
  return rows


def _pipeline(out: pathlib.Path, cache: str, *args: str) -> tuple[dict, float]:
  env = {**os.environ, "MJX_RECOVER_CACHE_DIR": cache}
  t = time.perf_counter()
  proc = subprocess.run([sys.executable, "-m", "mjx_recover.run", "--out", str(out), *args],
                        capture_output=True, text=True, env=env, cwd=ROOT)
  wall = time.perf_counter() - t
  if proc.returncode:
    raise RuntimeError(f"pipeline failed: {proc.stderr[-2000:]}")
  return json.loads((out / "summary.json").read_text()), wall


def table2_end_to_end(generations: int, chunk: int, backend: str = "mjx") -> dict:
  """Wall time of the Table 2 pipeline at ``generations``, extrapolated to 300."""
  root = pathlib.Path(tempfile.mkdtemp(prefix="bench_table2_"))
  cache = str(root / "cache")
  summary, wall = _pipeline(root / "table2", cache, "--backend", backend, "--generations", str(generations),
                            "--chunk", str(chunk))
  intact, rec = summary["timing"], summary["recovery"]
  per_gen = (intact["run_s"] + rec["run_s"]) / generations
  warm, _ = _pipeline(root / "warm", cache, "--backend", backend, "--experiment", "intact",
                      "--generations", str(generations), "--chunk", str(chunk))
  return {"generations": generations, "wall_s": wall, "run_s_per_generation": per_gen,
          "table2_wall_s": wall + per_gen * (300 - generations),
          "compile_total_s": intact["compile_s"] + rec["compile_s"],
          "compile_cold_s": intact["compile_s"], "compile_warm_s": warm["timing"]["compile_s"],
          "intact_distance_x": summary["intact"]["distance_x"],
          "mean_recovery_ratio": sum(r["recovery_ratio"] for r in summary["table2"]) / len(summary["table2"])}


def results_row(r: dict) -> str:
  """One dated markdown row of a run (date, card, versions, rates, Table 2, command)."""
  fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
  rates = ", ".join(f"{b}: {v:,.0f}" for b, v in r["steps_per_s"].items())
  return (f"| {r['date']} | {r['device']} | {r['host_cores']} | jax {r['jax']}, mujoco {r['mujoco']} | "
          f"{rates} | {r['peer_steps_per_s']:,.0f} ({r['peer_workers']} procs), "
          f"{r['peer_one_core_steps_per_s']:,.0f} (1) | {fmt(r['table2_wall_s'], ',.0f')} | "
          f"{fmt(r['peer_table2_wall_s'], ',.0f')} | {fmt(r['speedup_table2'], '.2f')} | "
          f"{fmt(r['compile_cold_s'], '.1f')} / {fmt(r['compile_warm_s'], '.1f')} | `{r['command']}` |")


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--sizes", type=int, nargs="+", default=[25, 1000, 2000, 8192, 32768, 131072])
  p.add_argument("--impls", nargs="+", default=["jax"], choices=["jax", "warp"],
                 help="MJX implementations to time, each at every --sizes batch")
  p.add_argument("--jax-sizes", type=int, nargs="+",
                 help="batches for the jax implementation (default: --sizes)")
  p.add_argument("--jax-tf32", action="store_true",
                 help="also time MJX-JAX traced without float32 matmuls (jax-tf32 rows), for the "
                      "cost of rollout.physics_precision on a GPU")
  p.add_argument("--table2-backend", default="mjx", help="--backend of the Table 2 pipeline")
  p.add_argument("--seconds", type=float, default=10.0)
  p.add_argument("--peer-rollouts", type=int, default=64)
  p.add_argument("--workers", type=int, default=os.cpu_count())
  p.add_argument("--jsonl", default=str(ROOT / "benchmarks" / "results.jsonl"))
  p.add_argument("--results-md", default=str(ROOT / "benchmarks" / "RESULTS.md"),
                 help="markdown file the dated summary row is appended to")
  p.add_argument("--table2-generations", type=int, default=0,
                 help="also run the Table 2 pipeline at this many generations (0: skip)")
  p.add_argument("--table2-chunk", type=int, default=10)
  args = p.parse_args()
  if "warp" in args.impls:
    from mjx_recover.sim.backends import warp_available
    warp_available()  # Warp's runtime first, then JAX's GPU client
  import jax
  import mujoco
  e2e = (table2_end_to_end(args.table2_generations, args.table2_chunk, args.table2_backend)
         if args.table2_generations else None)
  rows = []
  for impl in args.impls:
    sizes = args.jax_sizes if impl == "jax" and args.jax_sizes else args.sizes
    rows += mjx_throughput(sizes, args.seconds, impl)
    if impl == "jax" and args.jax_tf32:
      rows += mjx_throughput(sizes, args.seconds, impl, precision=False)
  peer_pool = peer(args.peer_rollouts, args.workers, args.seconds)
  peer_one = peer(max(4, args.peer_rollouts // args.workers), 1, args.seconds)
  best = max(rows, key=lambda r: r["steps_per_s"])
  steps_per_rollout = round(TABLE2_SECONDS / 0.01)  # the Table 2 workload's 10 s episodes
  peer_table2_s = ROLLOUTS_TABLE2 * steps_per_rollout / peer_pool
  record = {
      "date": datetime.datetime.now().isoformat(timespec="seconds"),
      "device": str(jax.devices()[0].device_kind), "platform": jax.devices()[0].platform,
      "host_cores": os.cpu_count(), "jax": jax.__version__, "mujoco": mujoco.__version__,
      "impls": args.impls, "rows": rows,
      "steps_per_s": {f"{r['impl']} {r['batch']}": r["steps_per_s"] for r in rows},
      "compile_s": {f"{r['impl']} {r['batch']}": r["compile_s"] for r in rows},
      "peak_bytes": {f"{r['impl']} {r['batch']}": r["peak_bytes"] for r in rows},
      "peer_steps_per_s": peer_pool, "peer_one_core_steps_per_s": peer_one,
      "peer_workers": args.workers,
      "peer_table2_wall_s_extrapolated": peer_table2_s,
      "peer_table2_wall_s": peer_table2_s,
      "table2_wall_s": e2e and e2e["table2_wall_s"],
      "speedup_table2": e2e and peer_table2_s / e2e["table2_wall_s"],
      "compile_cold_s": e2e and e2e["compile_cold_s"], "compile_warm_s": e2e and e2e["compile_warm_s"],
      "table2_end_to_end": e2e,
      "command": " ".join(sys.argv),
  }
  with open(args.jsonl, "a") as f:
    f.write(json.dumps(record) + "\n")
  with open(args.results_md, "a") as f:
    f.write(results_row(record) + "\n")
  print()
  print(f"| what | env-steps/s | ms per step | compile s | finite | peak MB | ratio to C pool ({args.workers} procs) |")
  print("| --- | --- | --- | --- | --- | --- | --- |")
  for r in rows:
    mb = "-" if r["peak_bytes"] is None else f"{r['peak_bytes'] / 1e6:,.0f}"
    print(f"| MJX-{r['impl']} batch {r['batch']} | {r['steps_per_s']:,.0f} | {r['ms_per_step']:.3f} | "
          f"{r['compile_s']:.1f} | {r['finite']:.3f} | {mb} | {r['steps_per_s'] / peer_pool:.1f}x |")
  print(f"| C MuJoCo pool, {args.workers} procs | {peer_pool:,.0f} | | | | | 1.0x |")
  print(f"| C MuJoCo, 1 proc | {peer_one:,.0f} | | | | | {peer_one / peer_pool:.2f}x (pool speedup {peer_pool / peer_one:.1f}x) |")
  print(f"peer Table 2 workload ({ROLLOUTS_TABLE2} rollouts), extrapolated: {peer_table2_s:,.0f} s; "
        f"best MJX batch {best['batch']}")
  if e2e:
    print(f"Table 2 end to end (MJX, {e2e['generations']} generations measured, {e2e['wall_s']:.0f} s; "
          f"{e2e['run_s_per_generation']:.2f} s per generation of intact + recovery): "
          f"{e2e['table2_wall_s']:,.0f} s extrapolated to 300, vs peer {peer_table2_s:,.0f} s "
          f"= {peer_table2_s / e2e['table2_wall_s']:.2f}x; compile {e2e['compile_total_s']:.0f} s in all, "
          f"intact programs cold {e2e['compile_cold_s']:.1f} s / warm {e2e['compile_warm_s']:.1f} s")


if __name__ == "__main__":
  main()
