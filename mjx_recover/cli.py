"""Command line: ``python -m mjx_recover.run [--experiment ...]``. Host-side, impure.

Bad input ends in one ``error: ...`` line on stderr and exit status 2, before any
file is touched (``--debug`` shows the traceback instead).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import pathlib
import signal
import sys
import time
from typing import Callable, NamedTuple

import numpy as np

from mjx_recover import checkpoint as ck
from mjx_recover import damage as dmg
from mjx_recover import experiment as ex
from mjx_recover import plant
from mjx_recover import results as rs
from mjx_recover import rollout as ro
from mjx_recover.detection import DetectionConfig
from mjx_recover.diagnosis import DiagnosisConfig
from mjx_recover.robot import RobotError, load_robot
from mjx_recover.rollout import EpisodeError

EXPERIMENTS = ("pipeline", "intact", "table2", "recover", "detect", "closed-loop", "closed-loop-table",
               "upper-bound", "repertoire")
USER_ERRORS = (RobotError, dmg.DamageError, EpisodeError, rs.ResultsError, ck.CheckpointError, ValueError,
               FileNotFoundError)
RUN_FILE = "run.json"  # what was asked for; --resume reads it
# Flags that define a run (stored in run.json): name -> Config field, or None for run-level ones.
RUN_FLAGS = {"experiment": None, "intact": None, "damage": None, "checkpoint_every": None, "video": None,
             "xml": "xml", "seed": "seed", "population": "population", "generations": "generations",
             "runs": "runs", "episode_seconds": "episode_seconds", "chunk": "chunk",
             "recovery_runs": "recovery_runs", "recovery_init": "recovery_init", "upright": "upright",
             "backend": "backend", "processes": "processes", "starts": "starts",
             "start_noise": "start_noise_deg", "resample_starts": "resample_starts", "lock_noise": "lock_noise_deg",
             "scenarios": None, "fault_time": None,
             "intact_episodes": None, "diagnosis_window": None, "lock_refinements": None,
             "noise_encoder": None, "noise_position": None, "noise_orientation": None, "noise_gyro": None,
             "noise_touch": None, "repertoire": None, "repertoire_bins": None, "repertoire_batch": None,
             "repertoire_iterations": None}


CLOSED_LOOPS = ("closed-loop", "closed-loop-table")
CLOSED_LOOP_STARTS = 2  # the closed loop's default --starts (resampled, with lock noise)
CLOSED_LOOP_LOCK_NOISE_DEG = 0.25  # its default --lock-noise: the diagnosed angle is up to ~0.1 deg off
# Run-level flags a run saved before they existed ran with (not today's default).
SAVED_BEFORE = {"lock_refinements": 0}
# The sensor-noise flags of --experiment detect -> plant.SensorNoise fields.
NOISE_FLAGS = {"noise_encoder": "encoder_rad", "noise_position": "position_m",
               "noise_orientation": "orientation_rad", "noise_gyro": "gyro_rad_s", "noise_touch": "touch_flip"}


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
      prog="python -m mjx_recover.run",
      description="Evolve a quadruped gait, damage the robot, and evolve its recovery (MJX).")
  p.add_argument("--experiment", choices=EXPERIMENTS,
                 help="pipeline (default): the intact gait, then Table 2; intact: the gait only; "
                      "table2: the 8 amputations x --recovery-runs; recover: one --damage scenario; "
                      "detect: residual fault detection and diagnosis on the plant (see below); "
                      "closed-loop: one --damage breaks the plant, which is detected, diagnosed and recovered "
                      "in the self-model, the new controller run on the plant; closed-loop-table: the 8 "
                      "amputations so")
  p.add_argument("--intact", metavar="DIR",
                 help="load the intact gait from an earlier results folder instead of evolving it")
  p.add_argument("--damage", help="for --experiment recover (or upper-bound, instead of the 8 amputations): "
                                  "e.g. 5, knee_front_left, limp:3,weak:2:0.5")
  p.add_argument("--recovery-runs", type=int, help="independent recovery runs per scenario (paper: 5)")
  det = p.add_argument_group(
      "fault detection and diagnosis on the plant (--experiment detect)",
      "the plant is C MuJoCo with the genuinely damaged body; it is seen through sensors with this noise")
  det.add_argument("--scenarios", help="single faults to detect, e.g. lost:5,limp:3,locked:4 (a locked joint "
                                       "seizes where it is); default: every joint lost, limp and locked")
  det.add_argument("--fault-time", type=float, help="seconds into the plant episode the fault strikes (default 1)")
  det.add_argument("--diagnosis-window", type=float, metavar="S",
                   help="seconds after the alarm over which the hypotheses are ranked (default 2)")
  det.add_argument("--lock-refinements", type=int, metavar="N",
                   help="times a locked hypothesis' angle is corrected by its encoder's mean residual "
                        "(default 1; 0: the readings' mean)")
  det.add_argument("--intact-episodes", type=int, metavar="N",
                   help="intact noisy episodes that calibrate, and as many that measure false alarms (default 100)")
  noise = plant.SensorNoise()
  for flag, field in NOISE_FLAGS.items():
    what = ("probability that a touch reading flips" if field == "touch_flip"
            else f"standard deviation ({field.split('_', 1)[1].replace('_', '/')})")
    det.add_argument(f"--{flag.replace('_', '-')}", type=float, metavar="P" if field == "touch_flip" else "SD",
                     help=f"{what}; default {getattr(noise, field)}")
  p.add_argument("--recovery-init", choices=ex.RECOVERY_INITS,
                 help="recovery starts from a random population (paper), one seeded with the intact genome, "
                      "or one seeded with the repertoire's best elites for each damage (needs --repertoire)")
  p.add_argument("--upright", action="store_true", default=None,
                 help="recovery fitness term (not the paper's): a sample with the torso upside down costs at "
                      "least what standing still would")
  rep = p.add_argument_group(
      "behaviour repertoire (--experiment repertoire: MAP-Elites over each foot's duty factor, then recovery "
      "by the best elite on each damaged body)")
  rep.add_argument("--repertoire", metavar="DIR",
                   help="an earlier repertoire folder (its repertoire.npz), for --recovery-init repertoire")
  rep.add_argument("--repertoire-bins", type=int, metavar="N", help="cells per duty factor (default 5)")
  rep.add_argument("--repertoire-batch", type=int, metavar="N", help="genomes per iteration (default 1024)")
  rep.add_argument("--repertoire-iterations", type=int, metavar="N", help="iterations after the random one "
                                                                          "(default 100)")
  p.add_argument("--starts", type=int, metavar="N",
                 help="score every genome from N start poses, the model's own and N-1 perturbed ones, by "
                      "its mean (default 1, the paper's one start; a chaotic reflex gait can owe its distance "
                      f"to one exact start; the closed loops: {CLOSED_LOOP_STARTS}, resampled, with lock noise "
                      f"{CLOSED_LOOP_LOCK_NOISE_DEG})")
  p.add_argument("--start-noise", type=float, metavar="DEG",
                 help="how far the perturbed starts offset every hinge and the torso yaw (uniform, default 1)")
  p.add_argument("--resample-starts", action=argparse.BooleanOptionalAction, default=None,
                 help="with --starts: draw the perturbed starts afresh every generation and score the survivors "
                      "again with the offspring (twice the rollouts), so no fixed set of starts is over-fitted "
                      "(default: off; on in the closed loops)")
  p.add_argument("--lock-noise", type=float, metavar="DEG",
                 help="with --starts: each perturbed start seizes a locked joint at its angle plus an offset "
                      "within DEG (default 0; the closed loops: "
                      f"{CLOSED_LOOP_LOCK_NOISE_DEG}), so a recovery cannot rely on the diagnosed angle being exact")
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
  p.add_argument("--backend", choices=ex.BACKENDS,
                 help="mjx (batched MJX, JAX implementation), mjx-warp (batched MJX, Warp "
                      "implementation: NVIDIA GPUs, pip install -e '.[cuda]'), mujoco (C MuJoCo over "
                      "a process pool) or auto (default: mjx on a GPU/TPU, C MuJoCo on a CPU, where it is "
                      "faster)")
  p.add_argument("--processes", type=int, help="C MuJoCo pool size (default: one per core)")
  p.add_argument("--checkpoint-every", type=int, metavar="N",
                 help=f"save a checkpoint every N generations (default {ck.DEFAULT_EVERY}; "
                      "the last one is always saved)")
  p.add_argument("--video", action="store_true", default=None,
                 help="also render GIFs of the intact, damaged and recovered gaits and Fig. 8 frame "
                      "strips (needs off-screen OpenGL: EGL or OSMesa; skipped with a warning without)")
  p.add_argument("--resume", metavar="DIR",
                 help="continue the interrupted run in DIR from its latest checkpoint, with its settings")
  hosts = p.add_argument_group(
      "several processes (jax.distributed; MJX only)",
      "start the same command once per process, each with its --process-id; process 0 writes "
      "the results, every process takes part in each step, and --out must be a folder they all see")
  hosts.add_argument("--coordinator", metavar="HOST:PORT",
                     help="address of process 0's coordinator (default: $JAX_COORDINATOR_ADDRESS)")
  hosts.add_argument("--num-processes", type=int, metavar="N", help="default: $JAX_NUM_PROCESSES")
  hosts.add_argument("--process-id", type=int, metavar="I", help="0 .. N-1 (default: $JAX_PROCESS_ID)")
  p.add_argument("--no-compile-cache", action="store_true",
                 help="do not use JAX's persistent compilation cache (also MJX_RECOVER_NO_CACHE=1)")
  p.add_argument("--debug", action="store_true", help="show tracebacks")
  return p


def config_from_args(args: argparse.Namespace) -> ex.Config:
  overrides = {field: getattr(args, flag) for flag, field in RUN_FLAGS.items()
               if field is not None and getattr(args, flag) is not None}
  if args.experiment in CLOSED_LOOPS:
    overrides = closed_loop_defaults(overrides)
  return ex.Config.quick(**overrides) if args.quick else ex.Config(**overrides)


def closed_loop_defaults(given: dict) -> dict:
  """A closed loop's evolution settings: the given ones, the rest robust to a chaotic plant.

  From one start, a recovery evolved in the self-model owes much of its distance to that
  exact start: with the seized hips' angles 0.07 deg off, 9 of 10 reached less than 0.9 of
  it on the plant; from starts drawn afresh every generation, with the lock angle
  jittered, 74 of 75 seized, limp and lost recoveries reached 0.9 or more (15 on a CPU, 60
  on an H100; benchmarks/RESULTS.md, 2026-12-15 and 2026-12-17). ``--starts 1`` is the
  paper's one start.
  """
  starts = given.get("starts", CLOSED_LOOP_STARTS)
  several = {"resample_starts": True, "lock_noise_deg": CLOSED_LOOP_LOCK_NOISE_DEG} if starts > 1 else {}
  return {**several, "starts": starts, **given}


def resume_args(args: argparse.Namespace) -> tuple[argparse.Namespace, ex.Config]:
  """The stored run of ``--resume DIR``, refusing flags that conflict with it."""
  folder = pathlib.Path(args.resume)
  if not folder.is_dir():
    raise rs.ResultsError(f"--resume {folder}: no such folder")
  try:
    stored = rs.read_json(folder / RUN_FILE)
    cfg = ex.Config.from_dict(stored["config"])
  except (OSError, KeyError, ValueError, TypeError) as e:
    raise rs.ResultsError(f"--resume {folder}: not a readable mjx_recover run ({RUN_FILE}: {e})") from None
  if args.quick:
    raise ValueError("--resume takes its settings from the run; drop --quick")
  if args.out is not None and pathlib.Path(args.out).resolve() != folder.resolve():
    raise ValueError(f"--resume writes into {folder}; drop --out")
  conflicts = []
  for flag, field in RUN_FLAGS.items():
    given = getattr(args, flag)
    saved = stored.get(flag, SAVED_BEFORE.get(flag)) if field is None else getattr(cfg, field)
    if given is not None and given != saved:
      conflicts.append(f"--{flag.replace('_', '-')} {given} (the run has {saved!r})")
  if conflicts:
    raise ValueError(f"--resume {folder} continues with its stored settings; conflicting: "
                     + "; ".join(conflicts))
  for flag, field in RUN_FLAGS.items():
    if field is None:
      setattr(args, flag, stored.get(flag, SAVED_BEFORE.get(flag)))
  if not ck.has_steps(folder):
    raise ck.CheckpointError(f"--resume {folder}: no checkpoint there (the run stopped before its "
                             "first one); start it again with --out and --overwrite")
  return args, cfg


class Processes(NamedTuple):
  """Where this process stands among the processes of one run."""

  coordinator: str | None  # None: a single process, no jax.distributed
  count: int
  index: int

  @property
  def primary(self) -> bool:
    return self.index == 0


def processes_from(args: argparse.Namespace) -> Processes:
  """The multi-process flags (or their JAX_* environment variables), checked."""
  env = os.environ
  coordinator = args.coordinator or env.get("JAX_COORDINATOR_ADDRESS")
  raw = {"--num-processes": args.num_processes if args.num_processes is not None
         else env.get("JAX_NUM_PROCESSES"),
         "--process-id": args.process_id if args.process_id is not None else env.get("JAX_PROCESS_ID")}
  if coordinator is None and all(v is None for v in raw.values()):
    return Processes(None, 1, 0)
  missing = [flag for flag, v in {"--coordinator": coordinator, **raw}.items() if v is None]
  if missing:
    raise ValueError(f"several processes need --coordinator, --num-processes and --process-id; "
                     f"missing {', '.join(missing)}")
  try:
    count, index = int(raw["--num-processes"]), int(raw["--process-id"])
  except ValueError:
    raise ValueError(f"--num-processes and --process-id must be whole numbers, got "
                     f"{raw['--num-processes']!r} and {raw['--process-id']!r}") from None
  if count < 1 or not 0 <= index < count:
    raise ValueError(f"--process-id must be in 0..{count - 1} and --num-processes at least 1, "
                     f"got {index} of {count}")
  if ":" not in coordinator:
    raise ValueError(f"--coordinator must be HOST:PORT, got {coordinator!r}")
  return Processes(coordinator, count, index)


def start_processes(procs: Processes) -> None:
  """Joins the run's other processes (blocks until all have started)."""
  import jax
  jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU devices across processes
  jax.config.update("jax_enable_preemption_service", False)  # it would take SIGTERM from StopRequest
  jax.distributed.initialize(procs.coordinator, num_processes=procs.count, process_id=procs.index)


def agreed(stop) -> Callable[[], bool]:
  """``stop`` polled on every process, true when any is: all stop after the same chunk."""
  from jax.experimental import multihost_utils
  return lambda: bool(np.any(multihost_utils.process_allgather(np.array(stop()))))


class StopRequest:
  """SIGINT/SIGTERM handler: the first asks the run to stop after the current chunk
  (it then checkpoints and exits); a second one stops at once."""

  def __init__(self):
    self.signum = None
    self._previous = {}

  def install(self):
    for sig in (signal.SIGINT, signal.SIGTERM):
      self._previous[sig] = signal.signal(sig, self._handle)

  def uninstall(self):
    for sig, handler in self._previous.items():
      signal.signal(sig, handler)

  def _handle(self, signum, frame):
    if self.signum is not None:
      raise KeyboardInterrupt
    self.signum = signum
    print(f"\n{signal.Signals(signum).name}: stopping after the current chunk and writing a checkpoint "
          "(signal again to stop at once)", file=sys.stderr)

  def __call__(self) -> bool:
    return self.signum is not None


def device_line() -> str:
  import jax
  devices = jax.devices()
  hosts = f" over {jax.process_count()} processes" if jax.process_count() > 1 else ""
  return f"device: {devices[0].platform} ({devices[0].device_kind}) x{len(devices)}{hosts}"


def device_info() -> dict:
  import jax
  devices = jax.devices()
  return {"platform": devices[0].platform, "kind": devices[0].device_kind, "count": len(devices),
          "processes": jax.process_count()}


def versions() -> dict:
  import jax
  import mujoco

  import mjx_recover
  from importlib import metadata
  return {"jax": jax.__version__, "mujoco": mujoco.__version__,
          "mujoco_mjx": metadata.version("mujoco-mjx"), "mjx_recover": mjx_recover.__version__,
          "python": sys.version.split()[0]}


class Work:
  """The run's work per phase (rollouts, env-steps), printed at start-up, and the
  estimate of when the whole run ends, from the rate of the chunk just done.

  On a CPU the time follows the env-steps. On an accelerator a batched program costs
  about the same at any batch (the step's latency bounds it: MJX-Warp on an H200 runs a
  step at batch 50 in 0.66 ms and at 2,000 in 1.1 ms), so there (``latency_bound``) the
  estimate counts batched episodes, ``rounds``, instead: one a generation, plus the
  initial population and the re-simulations.
  """

  def __init__(self, phases: dict[str, tuple[int, int]], rounds: dict[str, int] | None = None,
               latency_bound: bool = False):
    self.phases = phases  # label -> (rollouts, env-steps), in the order they run
    self.rounds = rounds or {k: 1 for k in phases}  # label -> batched episodes, one after another
    self.latency_bound = latency_bound

  @classmethod
  def of(cls, cfg: ex.Config, physics_steps: int, evolve_intact: bool, recovery: str | None,
         scenarios: int, calibration: int | None, latency_bound: bool = False) -> Work:
    """Intact gait (if evolved), the paper's detection before and after recovery (unless
    ``calibration`` is None), and recovery."""
    phases, rounds = {}, {}
    if evolve_intact:
      phases["intact gait"] = ex.evolution_rollouts(cfg, 1, cfg.runs) + 1  # + the best's re-simulation
      rounds["intact gait"] = cfg.generations + 2
    if recovery is not None and calibration is not None:
      phases["detection"], rounds["detection"] = 2 * (scenarios + calibration), 2
    if recovery is not None:
      phases[recovery] = ex.evolution_rollouts(cfg, scenarios, cfg.recovery_runs) + scenarios * cfg.starts * (
          cfg.recovery_runs + 1)  # + the recovered and unadapted re-simulations from every start
      rounds[recovery] = cfg.generations + 3
    return cls({k: (n, n * physics_steps) for k, n in phases.items()}, rounds, latency_bound)

  def text(self) -> str:
    def steps(n):
      return f"{n / 1e6:,.1f} M" if n >= 1e6 else f"{n / 1e3:,.0f} k"

    parts = [f"{k} {n:,} rollouts ({steps(k_steps)} env-steps)" for k, (n, k_steps) in self.phases.items()]
    total = sum(k_steps for _, k_steps in self.phases.values())
    return f"work: {'; '.join(parts)}; total {steps(total)} env-steps"

  def left(self, label: str, fraction: float) -> float:
    """Env-steps still to run when phase ``label`` is ``fraction`` done."""
    labels = list(self.phases)
    if label not in self.phases:
      return 0.0
    i = labels.index(label)
    return self.phases[label][1] * (1 - fraction) + sum(self.phases[k][1] for k in labels[i + 1:])

  def seconds_left(self, label: str, fraction: float, steps_per_s: float) -> float:
    """Seconds the run still needs, phase ``label`` being ``fraction`` done at
    ``steps_per_s`` (env-steps; or, latency-bound, that phase's seconds per round)."""
    if not self.latency_bound or label not in self.phases:
      return self.left(label, fraction) / steps_per_s
    labels = list(self.phases)
    per_round = self.phases[label][1] / self.rounds[label] / steps_per_s
    later = sum(self.rounds[k] for k in labels[labels.index(label) + 1:])
    return per_round * (self.rounds[label] * (1 - fraction) + later)


def duration(seconds: float) -> str:
  minutes = round(seconds / 60)
  return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{max(minutes, 1)} min"


class ProgressBar:
  """A tqdm bar on stderr showing generation, best and mean fitness, env-steps/s and,
  with the run's :class:`Work`, the time left for the whole run (printed once as a
  line after the phase's first chunk)."""

  def __init__(self, label: str, generations: int, work: Work | None = None):
    from tqdm import tqdm
    self.tqdm, self.label, self.work, self.told = tqdm, label, work, False
    self.bar = tqdm(total=generations, desc=label, unit="gen", file=sys.stderr, dynamic_ncols=True,
                    disable=not primary())

  def __call__(self, p: ex.Progress):
    self.bar.n = p.generation
    eta = ""
    if self.work is not None and p.steps_per_s > 0:
      seconds = self.work.seconds_left(self.label, p.generation / p.generations, p.steps_per_s)
      eta = f" run left ~{duration(seconds)}"
      if not self.told and primary():
        self.told = True
        end = time.strftime("%H:%M", time.localtime(time.time() + seconds))
        rate = ("this chunk's seconds a generation, for every batched episode left" if self.work.latency_bound
                else f"this chunk's {p.steps_per_s:,.0f} env-steps/s")
        self.tqdm.write(f"{self.label}: the whole run should end at about {end} (in {duration(seconds)}, "
                        f"at {rate}; compilation not counted)", file=sys.stderr)
    self.bar.set_postfix_str(f"best {p.best:.3f} mean {p.mean:.3f} steps/s {p.steps_per_s:,.0f}"
                             + (f" diverged {p.diverged}" if p.diverged else "") + eta)
    self.bar.refresh()

  def close(self):
    self.bar.close()


def primary() -> bool:
  """Whether this process writes the results (the only one, or process 0 of several)."""
  import jax
  return jax.process_index() == 0


def checkpoints(out: pathlib.Path, phase: str, cfg: ex.Config, every: int | None, **meta) -> ck.Checkpoints:
  config = cfg.to_dict()
  if cfg.starts == 1:  # the start noise is unused, and runs saved before --starts existed still resume
    del config["starts"], config["start_noise_deg"]
  for key, off in (("resample_starts", False), ("lock_noise_deg", 0.0)):
    if config[key] == off:  # so do runs saved before these existed
      del config[key]
  return ck.Checkpoints(out, phase, {"phase": phase, "config": config, **meta},
                        every=every or ck.DEFAULT_EVERY)


def run_intact(robot, cfg: ex.Config, out: pathlib.Path, every=None, stop=None, work=None
               ) -> tuple[ex.Intact, dict]:
  """Evolves the intact gait and writes its files; returns it and its summary part."""
  from mjx_recover import plots
  bar = ProgressBar("intact gait", cfg.generations, work)
  try:
    res = ex.evolve_intact(robot, cfg, progress=bar, checkpoints=checkpoints(out, "intact", cfg, every),
                           should_stop=stop)
  finally:
    bar.close()
  if res.evolve.resumed_from:
    print(f"intact gait: resumed from the checkpoint of generation {res.evolve.resumed_from}")
  ev = res.evolve
  if primary():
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
      "resumed_from": ev.resumed_from,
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
  return intact, {"intact": {**summary["intact"], "loaded_from": str(path)}}


def run_upper_bound(robot, cfg: ex.Config, intact: ex.Intact, damages: list, out: pathlib.Path,
                    label: str, every=None, stop=None, work=None) -> dict:
  """Evolves each damaged body for distance; writes upper_bound.md and its arrays."""
  from mjx_recover import report
  bar = ProgressBar(label, cfg.generations, work)
  try:
    ub = ex.upper_bound(robot, cfg, damages, progress=bar, should_stop=stop,
                        checkpoints=checkpoints(out, "upper_bound", cfg, every, damages=[d.name for d in damages]))
  finally:
    bar.close()
  rows = ex.upper_bound_rows(robot, ub, intact.distance_x)
  table = report.upper_bound_markdown(rows, intact.distance_x, cfg.recovery_runs, cfg.generations,
                                      cfg.population)
  print(table)
  if primary():
    rs.write_text(out / "upper_bound.md", table)
    rs.write_npz(out / "upper_bound.npz", genomes=ub.genomes, distance_x=ub.distance_x,
                 best_fitness=ub.evolve.history.best, damages=np.array([d.name for d in damages]))
  return {"upper_bound": rows,
          "upper_bound_timing": {"compile_s": ub.compile_s, "run_s": ub.evolve.run_s,
                                 "env_steps": ub.evolve.env_steps, "resumed_from": ub.evolve.resumed_from}}


def repertoire_config(args):
  from mjx_recover.repertoire import RepertoireConfig
  given = {k: getattr(args, f"repertoire_{k}") for k in ("bins", "batch", "iterations")}
  return RepertoireConfig(**{k: v for k, v in given.items() if v is not None})


def run_repertoire(robot, cfg: ex.Config, intact: ex.Intact, rcfg, intact_folder, out: pathlib.Path) -> dict:
  """Builds the repertoire, recovers the 8 amputations from it, and compares with the GA
  (the Table 2 of ``--intact DIR``, when that folder holds one)."""
  from mjx_recover import plots
  from mjx_recover import repertoire as rp
  from mjx_recover import report
  damages = ex.amputations(robot)
  from tqdm import tqdm
  bar = tqdm(total=rcfg.iterations + 1, desc="repertoire", unit="it", file=sys.stderr, dynamic_ncols=True,
             disable=not primary())

  def progress(done, total, coverage, best):
    bar.n = done
    bar.set_postfix_str(f"cells filled {100 * coverage:.0f} % best {best:.3f} m")
    bar.refresh()

  with ex.make_evaluator(robot, cfg, "distance_x") as ev:
    try:
      built = rp.build(robot, cfg, rcfg, ev, progress=progress)
    finally:
      bar.close()
    rec = rp.recover(robot, intact, built.archive, damages, ev)
  ga_rows, ga_wall = {}, None
  if intact_folder is not None:
    earlier = rs.read_json(pathlib.Path(intact_folder) / rs.SUMMARY)
    ga_rows = {r["damage"]: r for r in earlier.get("table2", [])}
    ga_wall = earlier.get("recovery", {}).get("run_s")
  rows = []
  for i, damage in enumerate(damages):
    ga_row = ga_rows.get(damage.name)
    rows.append({**ex.scenario_columns(robot, damage), "distance_x": float(rec.distance_x[i]), "error": float(rec.error[i]),
                 "recovery_ratio": float(rec.distance_x[i] / intact.distance_x),
                 "upright_fraction": float(rec.trajectory.upright_fraction[i]),
                 "upside_down": bool(rec.trajectory.upside_down[i]),
                 "ga_recovery_ratio": ga_row["recovery_ratio"] if ga_row else None})
  part = {"cells": int(rcfg.bins ** robot.num_feet), "filled": int(np.isfinite(built.archive.fitness).sum()),
          "bins": rcfg.bins, "batch": rcfg.batch, "iterations": rcfg.iterations, "rollouts": built.rollouts,
          "build_wall_s": built.wall_s, "recovery_wall_s": rec.wall_s, "ga_recovery_wall_s": ga_wall,
          "best_distance_x": float(np.max(built.archive.fitness)), "rows": rows, "file": "repertoire.npz"}
  table = report.repertoire_markdown(part, intact.distance_x)
  print(table)
  if primary():
    rp.save(out / "repertoire.npz", built, rcfg)
    plots.repertoire_grid(built.archive.fitness, rcfg.bins, [f.site.replace("foot_", "") for f in robot.spec.feet],
                          path=out / "repertoire.png")
    rs.write_text(out / "repertoire.md", table)
  return {"repertoire": part}


def repertoire_seeds(robot, cfg: ex.Config, intact: ex.Intact, folder: str, damages: list, ev) -> np.ndarray:
  """(S, P // 2, G): for each damage, the repertoire's best elites on that body."""
  from mjx_recover import repertoire as rp
  archive, _ = rp.load(pathlib.Path(folder) / "repertoire.npz")
  ranked = rp.recover(robot, intact, archive, damages, ev).ranked
  k = min(cfg.population // 2, ranked.shape[1])
  print(f"recovery seeded with the repertoire's best {k} elites for each damage ({folder})")
  return rp.seeds(archive, ranked, k)


def run_recovery(robot, cfg: ex.Config, intact: ex.Intact, damages: list, out: pathlib.Path,
                 label: str, every=None, stop=None, video=False, work=None, repertoire=None) -> dict:
  """Detects, recovers and reports the damages; writes table, arrays, plots (and videos)."""
  with ex.make_evaluator(robot, cfg, "recovery") as ev:
    seeds = repertoire_seeds(robot, cfg, intact, repertoire, damages, ev) if repertoire else None
    return _run_recovery(robot, cfg, intact, damages, out, label, ev, every, stop, video, work, seeds)


class DetectPlan(NamedTuple):
  faults: list
  noise: plant.SensorNoise
  fault_time: float
  episodes: int
  diagnosis: DiagnosisConfig


def parse_faults(flag: str, text: str, robot) -> list:
  """Single faults from ``KIND:JOINT,...`` (KIND lost, limp or locked; a bare joint is lost)."""
  faults = []
  for item in text.split(","):
    kind, _, joint = item.strip().rpartition(":")
    kind = kind or "lost"
    if kind not in ex.FAULT_KINDS or not joint:
      raise ValueError(f"{flag} {item.strip()!r}: each scenario is KIND:JOINT with KIND one of "
                       f"{', '.join(ex.FAULT_KINDS)} (e.g. lost:5)")
    number = dmg.parse(f"lost:{joint}", robot).faults[0].joint
    faults.append(dmg.Fault(kind, number, None))
  return faults


def detect_plan(args: argparse.Namespace, robot) -> DetectPlan:
  """The checked settings of --experiment detect (one-line errors before any work)."""
  faults = parse_faults("--scenarios", args.scenarios, robot) if args.scenarios else ex.single_faults(robot)
  noise = plant.SensorNoise(**{field: getattr(args, flag) for flag, field in NOISE_FLAGS.items()
                               if getattr(args, flag) is not None})
  episodes = 100 if args.intact_episodes is None else args.intact_episodes
  if episodes < 1:
    raise ValueError(f"--intact-episodes must be at least 1, got {episodes}")
  fault_time = 1.0 if args.fault_time is None else args.fault_time
  if not fault_time > 0:
    raise ValueError(f"--fault-time must be positive, got {fault_time}")
  given = {"window_s": args.diagnosis_window, "lock_refinements": args.lock_refinements}
  return DetectPlan(faults, noise, fault_time, episodes,
                    DiagnosisConfig(**{k: v for k, v in given.items() if v is not None}))


def run_detect(robot, cfg: ex.Config, intact: ex.Intact, plan: DetectPlan, out: pathlib.Path) -> dict:
  """Residual detection and diagnosis of every planned fault; writes diagnosis.md."""
  from mjx_recover import report
  t = time.perf_counter()
  print(f"fault diagnosis: {len(plan.faults)} faults x (noise, noise-free) on the plant, "
        f"{plan.episodes} + {plan.episodes} intact episodes at each noise level")
  res = ex.diagnose(robot, cfg, intact.genome, plan.faults, plan.diagnosis, noise=plan.noise,
                    fault_time=plan.fault_time, calibration=plan.episodes, holdout=plan.episodes, seed=cfg.seed)
  summary = report.diagnosis_summary(res.rows)
  table = report.diagnosis_markdown(res.rows, summary, res.false_alarms, res.settings)
  print(table)
  if primary():
    rs.write_text(out / "diagnosis.md", table)
  return {"fault_diagnosis": {"settings": res.settings, "false_alarms": res.false_alarms,
                              "thresholds": {k: (c.threshold * c.reach[c.use]).tolist() for k, c in res.calibration.items()},
                              "persistence_thresholds": {k: (c.threshold * c.persist_reach[c.use]).tolist()
                                                         for k, c in res.calibration.items()},
                              "summary": summary, "rows": res.rows, "wall_s": time.perf_counter() - t}}


FRESH_STARTS = 8  # randomised plant starts the recovered controllers are also measured from


def run_closed_loop(robot, cfg: ex.Config, intact: ex.Intact, plan: DetectPlan, out: pathlib.Path, label: str,
                    every=None, stop=None, work=None) -> dict:
  """The plant breaks, detection fires, diagnosis picks a hypothesis, recovery evolves a
  controller in the self-model built from it, and that controller runs on the plant."""
  from mjx_recover import report
  res = ex.diagnose(robot, cfg, intact.genome, plan.faults, plan.diagnosis, noise=plan.noise,
                    fault_time=plan.fault_time, calibration=plan.episodes, holdout=plan.episodes, seed=cfg.seed,
                    levels=("noise",))
  seen = [r for r in res.rows if r["sensors"] == "all"]  # the robot uses every sensor it has
  for r in seen:
    delay = "-" if r["detection_delay_s"] is None else f"{r['detection_delay_s']:.2f} s"
    print(f"  {r['fault']:>9}: detected {'yes' if r['detected'] else 'no'} (delay {delay}), "
          f"diagnosis {r['diagnosis'] or '-'}")
  found = [r for r in seen if r["detected"]]
  rec = None
  fresh = ex.fresh_poses(robot, FRESH_STARTS, cfg.seed)
  if found:
    damages = [dmg.parse(r["diagnosis_damage"], robot) for r in found]
    print(f"  recovery in the self-model from {cfg.starts} start{'s' if cfg.starts > 1 else ''}"
          + (", resampled every generation" if cfg.resample_starts else "")
          + (f", lock angles jittered by up to {cfg.lock_noise_deg:g} deg" if cfg.lock_noise_deg else "")
          + ("" if cfg.starts == 1 else " (--starts 1: the paper's one start)"))
    bar = ProgressBar(label, cfg.generations, work)
    try:
      with ex.make_evaluator(robot, cfg, "recovery") as ev:
        rec = ex.recover(robot, cfg, intact, damages, progress=bar, evaluator=ev, should_stop=stop,
                         checkpoints=checkpoints(out, "recovery", cfg, every, damages=[d.name for d in damages]))
        model_fresh = ex.model_distances(robot, ev, rec.genomes, damages, fresh)  # (S, R)
    finally:
      bar.close()
  # Self-model and plant from the same start poses, the GA's (the model's own start, and
  # with --starts the perturbed ones: with --resample-starts those of generation 0), each
  # distance their mean; then on the plant from starts the GA never saw.
  starts = ex.start_poses(robot, cfg)

  def on_plant(genomes, damage, poses):
    """(N, len(poses)) distances of each genome from each pose."""
    n, m = len(genomes), len(poses)
    return ex.plant_distances(robot, cfg, np.repeat(genomes, m, 0), [damage] * (n * m), plan.noise, cfg.seed,
                              poses=np.tile(poses, (n, 1))).reshape(n, m)

  plant_intact = float(on_plant(intact.genome[None], "intact", starts).mean())
  plant_intact_fresh = float(on_plant(intact.genome[None], "intact", fresh).mean())
  rows = []
  for r in seen:
    runs = range(cfg.recovery_runs) if r["detected"] else [None]
    if r["detected"]:
      s = found.index(r)
      on_starts = on_plant(rec.genomes[s], r["true_damage"], starts).mean(1)
      on_fresh = on_plant(rec.genomes[s], r["true_damage"], fresh).mean(1)
    for k in runs:
      row = {"damage": r["fault"], "run": k, "detected": r["detected"],
             "detection_delay_s": r["detection_delay_s"], "diagnosis": r["diagnosis"],
             "diagnosed_correctly": r["diagnosed_correctly"], "starts": cfg.starts,
             "resample_starts": cfg.resample_starts, "lock_noise_deg": cfg.lock_noise_deg,
             "model_distance_x": None,
             "plant_distance_x": None, "transfer_ratio": None, "recovery_ratio": None,
             "plant_distance_x_new_starts": None, "recovery_ratio_new_starts": None,
             "model_distance_x_new_starts": None, "transfer_ratio_new_starts": None}
      if k is not None:
        model = float(rec.start_distance_x[s, k].mean())
        row.update(model_distance_x=model, plant_distance_x=float(on_starts[k]),
                   transfer_ratio=float(on_starts[k] / model) if model else None,
                   recovery_ratio=float(on_starts[k] / plant_intact),
                   plant_distance_x_new_starts=float(on_fresh[k]),
                   recovery_ratio_new_starts=float(on_fresh[k] / plant_intact_fresh),
                   model_distance_x_new_starts=float(model_fresh[s, k]),
                   transfer_ratio_new_starts=float(on_fresh[k] / model_fresh[s, k]) if model_fresh[s, k] else None)
      rows.append(row)
  table = report.closed_loop_markdown(rows, plant_intact, intact.distance_x, plant_intact_fresh)
  print(table)
  if primary():
    rs.write_text(out / "closed_loop.md", table)
  return {"closed_loop": rows, "closed_loop_transfer": report.transfer_at_target(rows),
          "closed_loop_plant_intact_distance_x": plant_intact,
          "closed_loop_plant_intact_distance_x_new_starts": plant_intact_fresh,
          "fault_diagnosis": {"settings": res.settings, "false_alarms": res.false_alarms, "rows": res.rows}}


VIDEO_SECONDS, VIDEO_FPS = 4.0, 10.0


def write_videos(robot, cfg: ex.Config, intact: ex.Intact, rec, out: pathlib.Path) -> None:
  """GIFs of the intact gait, and per damage of the intact and the best recovered
  controller on the damaged body, with a Fig. 8 strip; a warning if GL is missing."""
  from mjx_recover import render
  seconds = min(VIDEO_SECONDS, cfg.episode_seconds)

  def film(damage, genome):
    return render.frames(robot, damage, genome, cfg.controller, cfg.episode, fps=VIDEO_FPS, seconds=seconds)

  try:
    gait = film(dmg.INTACT, intact.genome)
  except render.RenderError as e:
    print(f"warning: no videos: {e}", file=sys.stderr)
    return
  render.write_gif(out / "video_intact.gif", gait, VIDEO_FPS)
  for i, damage in enumerate(rec.damages if rec is not None else []):
    tag = damage.name.replace(":", "_").replace(",", "+")
    damaged = film(damage, intact.genome)
    recovered = film(damage, rec.genomes[i, int(np.argmin(rec.error[i]))])
    render.write_gif(out / f"video_damaged_{tag}.gif", damaged, VIDEO_FPS)
    render.write_gif(out / f"video_recovered_{tag}.gif", recovered, VIDEO_FPS)
    render.strips_png(out / f"fig8_frames_{tag}.png", {
        "intact body, intact controller": gait, f"{damage.name}, intact controller": damaged,
        f"{damage.name}, recovered controller": recovered})
  print(f"videos: {out}/video_*.gif, fig8_frames_*.png")


def _run_recovery(robot, cfg, intact, damages, out, label, ev, every, stop, video, work, seeds=None) -> dict:
  from mjx_recover import report
  before = ex.detect(robot, cfg, intact, damages, evaluator=ev)
  detection = {"scenarios": before.scenarios, "threshold": before.calibration.threshold,
               "false_alarm_rate": before.calibration.false_alarm_rate,
               "detection_rate": float(np.mean([v["detected"] for v in before.scenarios])),
               "calibration_scores": before.calibration.calibration_scores.tolist(),
               "holdout_scores": before.calibration.holdout_scores.tolist()}
  print(report.detection_text(detection))
  bar = ProgressBar(label, cfg.generations, work)
  try:
    rec = ex.recover(robot, cfg, intact, damages, progress=bar, evaluator=ev,
                     unadapted=before.trajectories, should_stop=stop, seeds=seeds,
                     checkpoints=checkpoints(out, "recovery", cfg, every,
                                             damages=[d.name for d in damages]))
  finally:
    bar.close()
  if rec.evolve.resumed_from:
    print(f"{label}: resumed from the checkpoint of generation {rec.evolve.resumed_from}")
  after = ex.detect(robot, cfg, intact, damages, evaluator=ev, genomes=rec.genomes[:, 0])
  detection["after_recovery"] = after.scenarios
  rows = ex.table2_rows(robot, rec, intact)
  table = report.table2_markdown(rows, intact.distance_x, cfg.recovery_runs, cfg.upright)
  print(table)
  if primary():
    rs.write_text(out / "table2.md", table)
    rs.write_text(out / "table2.csv", report.table2_csv(rows))
    rs.write_npz(out / "recovery.npz", genomes=rec.genomes, error=rec.error, distance_x=rec.distance_x,
                 xy=rec.recovered.xy, start_xy=rec.recovered.start_xy, touch=rec.recovered.touch,
                 unadapted_xy=rec.unadapted.xy, unadapted_start_xy=rec.unadapted.start_xy,
                 unadapted_touch=rec.unadapted.touch, best_error=-rec.evolve.history.best,
                 damages=np.array([d.name for d in damages]))
    _recovery_plots(robot, cfg, intact, rec, rows, out)
    if video:
      write_videos(robot, cfg, intact, rec, out)
  ev_res = rec.evolve
  return {
      "table2": rows,
      "detection": detection,
      "recovery": {"runs": cfg.recovery_runs, "init": cfg.recovery_init, "upright": cfg.upright,
                   "file": "recovery.npz",
                   "resumed_from": rec.evolve.resumed_from,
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
  stop = StopRequest()
  stop.install()
  procs = None
  try:
    procs = processes_from(args)
    if procs.primary:
      return _main(args, stop, procs)
    with open(os.devnull, "w") as quiet, contextlib.redirect_stdout(quiet):
      return _main(args, stop, procs)  # process 0 reports; errors still reach stderr
  except USER_ERRORS as e:
    if args.debug:
      raise
    print(f"error: {e}", file=sys.stderr)
    return 2
  except ex.Interrupted as e:
    every = (" on every process, each with its --coordinator, --num-processes, --process-id"
             if procs is not None and procs.count > 1 else "")
    print(f"interrupted: {e}; checkpoint in {args.out}/{ck.FOLDER}. Resume with{every}:\n"
          f"  python -m mjx_recover.run --resume {args.out}", file=sys.stderr)
    return 128 + (stop.signum or signal.SIGTERM)  # no signal here: another process of the run had one
  except KeyboardInterrupt:
    print("interrupted (no checkpoint of the current chunk)", file=sys.stderr)
    return 130
  finally:
    stop.uninstall()


def backend_line(cfg: ex.Config) -> str:
  backend = ex.resolve_backend(cfg.backend)
  if backend == "mujoco":
    why = "no accelerator: C MuJoCo is faster on CPU" if cfg.backend == "auto" else "asked for"
    return f"backend: mujoco (C MuJoCo over {cfg.processes or os.cpu_count()} processes; {why})"
  if backend == "mjx-warp":
    why = "; one NVIDIA GPU with warp" if cfg.backend == "auto" else ""
    return (f"backend: mjx-warp (batched MuJoCo MJX, Warp implementation, solver at "
            f"{ro.WARP_MIN_ITERATIONS} or more iterations{why})")
  return "backend: mjx (batched MuJoCo MJX, JAX implementation)"


def _main(args, stop: StopRequest, procs: Processes) -> int:
  t0 = time.perf_counter()
  if args.resume:
    args, cfg = resume_args(args)
    args.out = args.resume
  else:
    args.experiment = args.experiment or "pipeline"
    cfg = config_from_args(args)
  if args.checkpoint_every is not None and args.checkpoint_every < 1:
    raise ValueError(f"--checkpoint-every must be at least 1, got {args.checkpoint_every}")
  if procs.count > 1:  # before anything starts JAX: jax.distributed must come first
    if cfg.backend == "mujoco":
      raise ValueError("--backend mujoco runs in one process; several processes need --backend mjx")
    if args.out is None:
      raise ValueError("several processes need --out, a folder every process sees")
    if not args.resume:
      rs.choose_folder(args.out, args.experiment, args.overwrite, create=False)  # before anyone writes
    start_processes(procs)
    stop = agreed(stop)
  robot = load_robot(cfg.xml)
  cfg.episode.control_steps(robot.timestep)
  damages = None
  if args.experiment == "recover" or (args.experiment == "upper-bound" and args.damage):
    if not args.damage:
      raise ValueError("--experiment recover needs --damage (e.g. --damage 5)")
    damages = [dmg.parse(args.damage, robot)]
    for d in damages:
      dmg.scenario(robot, d)  # refuses an out-of-range locked angle before any work
  elif args.damage and args.experiment != "closed-loop":
    raise ValueError("--damage goes with --experiment recover, upper-bound or closed-loop")
  detecting = None
  if args.experiment in ("detect", *CLOSED_LOOPS):
    detecting = detect_plan(args, robot)
  if args.scenarios and args.experiment in CLOSED_LOOPS:
    raise ValueError("--scenarios goes with --experiment detect; closed-loop takes --damage, "
                     "closed-loop-table the 8 amputations")
  if args.experiment == "closed-loop":
    if not args.damage:
      raise ValueError("--experiment closed-loop needs --damage KIND:JOINT (e.g. lost:5, limp:3, locked:4)")
    detecting = detecting._replace(faults=parse_faults("--damage", args.damage, robot))
  elif args.experiment == "closed-loop-table":
    detecting = detecting._replace(faults=[d.faults[0] for d in ex.amputations(robot)])
  elif detecting is None and any(getattr(args, f) is not None for f in (
      "scenarios", "fault_time", "intact_episodes", "diagnosis_window", "lock_refinements", *NOISE_FLAGS)):
    raise ValueError("--scenarios, --fault-time, --intact-episodes, --diagnosis-window, --lock-refinements and "
                     "--noise-* go with --experiment detect or closed-loop")
  if args.experiment != "repertoire" and any(getattr(args, f"repertoire_{k}") is not None
                                             for k in ("bins", "batch", "iterations")):
    raise ValueError("--repertoire-bins, --repertoire-batch and --repertoire-iterations go with "
                     "--experiment repertoire")
  if args.experiment in ("detect", "repertoire") and (cfg.starts != 1 or args.start_noise is not None
                                                     or cfg.resample_starts or cfg.lock_noise_deg):
    raise ValueError(f"--starts, --start-noise, --resample-starts and --lock-noise go with the experiments "
                     f"that evolve; --experiment {args.experiment} evolves nothing")
  rcfg = repertoire_config(args) if args.experiment == "repertoire" else None
  if (cfg.recovery_init == "repertoire") != bool(args.repertoire):
    raise ValueError("--recovery-init repertoire and --repertoire DIR go together")
  if args.repertoire:
    from mjx_recover import repertoire as rp
    rp.load(pathlib.Path(args.repertoire) / "repertoire.npz")  # a missing or bad one fails before any work
  if args.intact and args.experiment == "intact":
    raise ValueError("--intact loads a gait for recovery; --experiment intact evolves one")
  loaded = load_intact(args.intact, cfg) if args.intact else None  # a bad one fails before any folder
  summary = {"experiment": args.experiment, "device": device_info(), "versions": versions(),
             "backend": ex.resolve_backend(cfg.backend), "config": cfg.to_dict()}
  if args.resume:
    out = pathlib.Path(args.resume)
  else:
    if primary():
      out = rs.choose_folder(args.out, args.experiment, args.overwrite)
      rs.write_json(out / RUN_FILE, {**{flag: getattr(args, flag) for flag, field in RUN_FLAGS.items()
                                        if field is None}, "config": cfg.to_dict()})
    else:
      out = pathlib.Path(args.out)
    args.out = str(out)
  cache = setup_compilation_cache(not args.no_compile_cache)
  print(device_line())
  print(backend_line(cfg))
  print(f"results: {out}" + (f"  (compilation cache: {cache})" if cache else ""))
  closed = args.experiment in CLOSED_LOOPS
  bound = args.experiment == "upper-bound"
  if args.experiment in ("pipeline", "table2", "recover") or bound:
    damages = damages or ex.amputations(robot)
    label = ("upper bound" if bound else "table 2" if args.experiment in ("pipeline", "table2")
             else f"recover {damages[0].name}")
  elif closed:
    label = f"closed loop: recover {len(detecting.faults)} diagnosed"
  else:
    label = None
  det = DetectionConfig()
  import jax  # started by now (jax.distributed, where used, came first)
  latency_bound = ex.resolve_backend(cfg.backend) != "mujoco" and jax.default_backend() != "cpu"
  work = Work.of(cfg, cfg.episode.physics_steps(robot.timestep), not args.intact, label,
                 len(detecting.faults) if closed else len(damages or []),
                 None if closed or bound else det.calibration + det.holdout,  # upper bound: no detection
                 latency_bound)
  print(work.text())
  if loaded:
    intact, part = loaded
    print(f"intact gait from {args.intact}: {intact.distance_x:.3f} m along +X")
  else:
    intact, part = run_intact(robot, cfg, out, args.checkpoint_every, stop, work)
  summary.update(part)
  if primary():
    rs.write_json(out / rs.SUMMARY, summary)
  if args.experiment == "intact" and args.video and primary():
    write_videos(robot, cfg, intact, None, out)
  if closed:
    summary.update(run_closed_loop(robot, cfg, intact, detecting, out, label, args.checkpoint_every, stop, work))
  elif detecting is not None:
    summary.update(run_detect(robot, cfg, intact, detecting, out))
  if rcfg is not None:
    summary.update(run_repertoire(robot, cfg, intact, rcfg, args.intact, out))
  elif bound:
    summary.update(run_upper_bound(robot, cfg, intact, damages, out, label, args.checkpoint_every, stop, work))
  elif label is not None and not closed:
    summary.update(run_recovery(robot, cfg, intact, damages, out, label, args.checkpoint_every, stop,
                                args.video, work, repertoire=args.repertoire))
  summary.setdefault("timing", {})["wall_s"] = time.perf_counter() - t0
  if primary():
    rs.write_json(out / rs.SUMMARY, summary)
  if procs.count > 1:
    from jax.experimental import multihost_utils
    multihost_utils.sync_global_devices("mjx_recover: results written")  # none exits while others work
  print(f"wrote {out / rs.SUMMARY}")
  return 0
