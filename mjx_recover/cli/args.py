"""The command line's arguments: the parser, and flags to a :class:`RunSpec` (or, with
``--resume``, the stored one, refusing flags that conflict with it)."""

from __future__ import annotations

import argparse
import dataclasses
import pathlib

from mjx_recover.config import (CLOSED_LOOP_LOCK_NOISE_DEG, CLOSED_LOOP_MODEL_SPREAD, CLOSED_LOOP_STARTS, RECOVERY_INITS,
                                RECOVERY_METHODS, Config)
from mjx_recover.config.parts import VARIATIONS
from mjx_recover.config.spec import RunSpec
from mjx_recover.experiments import CLOSED_LOOPS, EXPERIMENTS
from mjx_recover.sim.backends import BACKENDS
from mjx_recover.storage import checkpoint as ck
from mjx_recover.storage import results as rs

# Every flag that defines a run -> where it lands in the RunSpec ("config." + a Config
# path, or a RunSpec field). --resume compares exactly these with the stored run.
FLAGS = {
    "experiment": "experiment", "intact": "intact", "damage": "damage", "joints": "joints",
    "scenarios": "scenarios",
    "repertoire": "repertoire", "seed_runs": "seed_runs", "checkpoint_every": "checkpoint_every", "video": "video",
    "xml": "config.xml", "seed": "config.seed", "population": "config.population",
    "generations": "config.generations", "runs": "config.runs", "recovery_runs": "config.recovery_runs",
    "episode_seconds": "config.episode_seconds", "chunk": "config.chunk",
    "recovery_init": "config.recovery_init", "recovery": "config.recovery_method",
    "cmaes_restarts": "config.cmaes_restarts", "cmaes_restart_generations": "config.cmaes_restart_generations",
    "upright": "config.upright", "islands": "config.islands", "backend": "config.backend",
    "processes": "config.processes", "starts": "config.starts", "start_noise": "config.start_noise_deg",
    "resample_starts": "config.resample_starts", "lock_noise": "config.lock_noise_deg",
    "model_spread": "config.model_spread",
    "fault_time": "config.faults.fault_time", "intact_episodes": "config.faults.intact_episodes",
    "diagnosis_window": "config.faults.diagnosis.window_s",
    "torso_window": "config.faults.diagnosis.torso_window_s",
    "watch": "config.faults.diagnosis.watch_s",
    "silence_margin": "config.faults.diagnosis.silence_margin",
    "lock_refinements": "config.faults.diagnosis.lock_refinements",
    "residual_offsets": "config.faults.diagnosis.offsets",
    "noise_encoder": "config.faults.noise.encoder_rad", "noise_position": "config.faults.noise.position_m",
    "noise_orientation": "config.faults.noise.orientation_rad", "noise_gyro": "config.faults.noise.gyro_rad_s",
    "noise_touch": "config.faults.noise.touch_flip", "plant_mismatch": "config.faults.mismatch",
    "deploy_spread": "config.faults.deploy_spread",
    "repertoire_bins": "config.repertoire.bins",
    "repertoire_batch": "config.repertoire.batch", "repertoire_iterations": "config.repertoire.iterations",
    "repertoire_variation": "config.repertoire.variation", "iso_sigma": "config.repertoire.iso_sigma",
    "line_sigma": "config.repertoire.line_sigma", "final_elites": "config.repertoire.final_elites",
    "final_starts": "config.repertoire.final_starts",
}
DETECT_FLAGS = ("scenarios", "fault_time", "intact_episodes", "diagnosis_window", "torso_window", "watch",
                "silence_margin", "lock_refinements",
                "noise_encoder", "noise_position", "noise_orientation", "noise_gyro", "noise_touch",
                "plant_mismatch", "residual_offsets")
REPERTOIRE_FLAGS = ("repertoire_bins", "repertoire_batch", "repertoire_iterations", "repertoire_variation",
                    "iso_sigma", "line_sigma", "final_elites", "final_starts")


def _default(path: str):
  spec = RunSpec()
  return getattr(spec, path) if "." not in path else spec.config.at_path(path.split(".", 1)[1])


def build_parser() -> argparse.ArgumentParser:
  """The parser; every flag defaults to None, so that given flags can be told apart."""
  p = argparse.ArgumentParser(
      prog="python -m mjx_recover.run", allow_abbrev=False,
      description="Evolve a quadruped gait, damage the robot, and evolve its recovery (the paper's whole "
                  "experiment by default: population 50 x 300 generations, 5 recovery runs of each of the 8 "
                  "amputations).",
      epilog="Experiments (--experiment):\n" + "\n".join(f"  {name:18} {e.help}" for name, e in EXPERIMENTS.items())
             + "\n\nLook at a results folder: mjx_recover.load(FOLDER) in Python (docs/results.md).",
      formatter_class=argparse.RawDescriptionHelpFormatter)

  def flag(group, name, help, **kw):
    dest = name.lstrip("-").replace("-", "_")
    shown = _default(FLAGS[dest]) if dest in FLAGS else None
    if shown is not None and "default" not in help:
      help = f"{help} (default {shown})"
    group.add_argument(name, help=help, **kw)

  every = p.add_argument_group("everyday")
  flag(every, "--quick", "a small budget (population 16, 10 generations, 2 recovery runs, 4 s episodes): "
                         "about a minute on a 2-core CPU", action="store_true")
  flag(every, "--out", "results folder (default: a fresh folder under results/)")
  flag(every, "--resume", "continue the interrupted run in DIR from its latest checkpoint, with its settings",
       metavar="DIR")
  flag(every, "--seed", "random seed of the whole run", type=int)
  flag(every, "--video", "also render GIFs of the intact, damaged and recovered gaits and Fig. 8 strips "
                         "(needs off-screen OpenGL: EGL or OSMesa; skipped with a warning without)",
       action="store_true", default=None)

  exp = p.add_argument_group("experiment choice")
  flag(exp, "--experiment", "which experiment (listed below; default pipeline)", choices=tuple(EXPERIMENTS))
  flag(exp, "--intact", "reuse the intact gait of an earlier results folder instead of evolving one",
       metavar="DIR")
  flag(exp, "--damage", "for recover, upper-bound and closed-loop: e.g. 5, knee_front_left, limp:3,weak:2:0.5, "
                        "locked:4:20")
  flag(exp, "--joints", "for pipeline and table2: recover the amputations of these joints only, paper numbers "
                        "or names (e.g. 1,5; default all 8)")
  flag(exp, "--recovery", "the search of each damaged body (recovery and upper bound): the paper's GA, "
                          "CMA-ES with the GA's evaluations per run, or MAP-Elites for distance on the damaged "
                          "body (not the paper's fitness) with the --repertoire-* settings", choices=RECOVERY_METHODS)
  flag(exp, "--cmaes-restarts", "with --recovery cmaes: each run first makes N + 1 tries of "
                               "--cmaes-restart-generations from fresh distributions, then continues the best, "
                               "within the same evaluations", type=int, metavar="N")
  flag(exp, "--cmaes-restart-generations", "generations of each CMA-ES try", type=int, metavar="G")
  flag(exp, "--recovery-init", "recovery starts from a random population (the paper), one seeded with the "
                               "intact genome, or the repertoire's best elites for each damage (needs --repertoire); with "
                               "--recovery cmaes, each run's initial mean; with --recovery map-elites, its first batch "
                               "(pipeline, table2, recover; upper-bound takes repertoire, ranked by distance; the "
                               "closed loops take intact)",
       choices=RECOVERY_INITS)
  flag(exp, "--repertoire", "an earlier repertoire folder (its repertoire.npz), for --recovery-init repertoire",
       metavar="DIR")
  flag(exp, "--seed-runs", "for upper-bound: earlier results folders (comma separated; recoveries or bounds of "
                           "this robot) whose controllers for each damaged body lead its search, before the "
                           "--repertoire elites", metavar="DIR[,DIR...]")
  flag(exp, "--islands", "recovery's budget split: each run of joint J's amputation (or damage) keeps the best of K "
                         "independent searches, K times its evaluations, e.g. 1:2,2:2 (default none)",
       metavar="J:K[,J:K...]")
  flag(exp, "--upright", "recovery fitness term (not the paper's): a sample with the torso upside down costs "
                         "at least what standing still would (with --recovery map-elites: the distance counts "
                         "until the torso first turns upside down, and a gait that turns over ranks below "
                         "every one that does not)", action="store_true", default=None)

  budget = p.add_argument_group("budget")
  flag(budget, "--population", "genomes per GA run", type=int)
  flag(budget, "--generations", "generations per GA run", type=int)
  flag(budget, "--runs", "independent intact-gait runs (the best is kept)", type=int)
  flag(budget, "--recovery-runs", "independent recovery runs per damage (the paper: 5)", type=int)
  flag(budget, "--episode-seconds", "simulated seconds per episode", type=float, metavar="S")
  flag(budget, "--chunk", "generations per chunk (progress and checkpoint granularity)", type=int)
  flag(budget, "--starts", "score every genome from N start poses, the model's own and N-1 perturbed ones, by "
                           f"its mean (the closed loops: {CLOSED_LOOP_STARTS}, resampled, with lock noise "
                           f"{CLOSED_LOOP_LOCK_NOISE_DEG} and model spread {CLOSED_LOOP_MODEL_SPREAD})", type=int,
       metavar="N")
  flag(budget, "--start-noise", "how far the perturbed starts offset every hinge and the torso yaw, uniform",
       type=float, metavar="DEG")
  flag(budget, "--resample-starts", "with --starts: draw the perturbed starts afresh every generation and score "
                                    "the survivors again with the offspring (on in the closed loops)",
       action=argparse.BooleanOptionalAction, default=None)
  flag(budget, "--lock-noise", "with --starts: each perturbed start seizes a locked joint at its angle plus an "
                               f"offset within DEG (the closed loops: {CLOSED_LOOP_LOCK_NOISE_DEG})",
       type=float, metavar="DEG")

  flag(budget, "--model-spread", "with --starts: each perturbed start also scores on a self-model whose friction, "
                                 "masses, motor gains and damping are drawn off the model's at scale S, as "
                                 "--plant-mismatch draws the plant's (other draws; with --resample-starts, new ones "
                                 f"every generation; the closed loops: {CLOSED_LOOP_MODEL_SPREAD}, 0 for the model's "
                                 "own)", type=float, metavar="S")

  back = p.add_argument_group("backend")
  flag(back, "--backend", "auto: MJX-Warp on one NVIDIA GPU with warp (pip install -e '.[cuda]'), MJX-JAX on "
                          "other accelerators, C MuJoCo over a process pool on a CPU; or name one",
       choices=BACKENDS)
  flag(back, "--processes", "C MuJoCo pool size (default 0: one per core)", type=int)
  flag(back, "--xml", "robot MJCF, with its description (.json) beside it (default xml/quadruped_cross.xml; xml/quadruped.xml is the legs-at-the-corners robot)")
  flag(back, "--no-compile-cache", "do not use JAX's persistent compilation cache (also MJX_RECOVER_NO_CACHE=1)",
       action="store_true")
  hosts = p.add_argument_group(
      "several processes (jax.distributed; MJX only)",
      "start the same command once per process, each with its --process-id; process 0 writes "
      "the results, every process takes part in each step, and --out must be a folder they all see")
  flag(hosts, "--coordinator", "address of process 0's coordinator (default $JAX_COORDINATOR_ADDRESS)",
       metavar="HOST:PORT")
  flag(hosts, "--num-processes", "default $JAX_NUM_PROCESSES", type=int, metavar="N")
  flag(hosts, "--process-id", "0 .. N-1 (default $JAX_PROCESS_ID)", type=int, metavar="I")

  det = p.add_argument_group(
      "detection and closed loop (--experiment detect, closed-loop, closed-loop-table)",
      "the plant is C MuJoCo with the genuinely damaged body, seen through sensors with this noise")
  flag(det, "--scenarios", "single faults to detect, e.g. lost:5,limp:3,locked:4 (a locked joint seizes where "
                           "it is; default every joint lost, limp and locked)")
  flag(det, "--fault-time", "seconds into the plant episode the fault strikes", type=float, metavar="S")
  flag(det, "--diagnosis-window", "seconds after the alarm over which the hypotheses are ranked", type=float,
       metavar="S")
  flag(det, "--torso-window", "the same with the torso and touch sensors only", type=float, metavar="S")
  flag(det, "--watch", "seconds after the fault the detector watches (calibrated and judged on that span; a "
                       "later alarm is no detection)", type=float, metavar="S")
  flag(det, "--silence-margin", "with the torso and touch sensors only, alarm when a foot has not touched for "
                                "this x its longest intact silence (0: off)", type=float, metavar="X")
  flag(det, "--lock-refinements", "times a locked hypothesis' angle is corrected by its encoder's mean "
                                  "residual (0: the readings' mean)", type=int, metavar="N")
  flag(det, "--intact-episodes", "intact noisy episodes that calibrate, and as many that measure false alarms",
       type=int, metavar="N")
  for name, what, metavar in (("--noise-encoder", "encoder noise SD (rad)", "SD"),
                              ("--noise-position", "torso position noise SD (m)", "SD"),
                              ("--noise-orientation", "torso orientation noise SD (rad)", "SD"),
                              ("--noise-gyro", "gyro noise SD (rad/s)", "SD"),
                              ("--noise-touch", "probability that a touch reading flips", "P")):
    flag(det, name, what, type=float, metavar=metavar)
  flag(det, "--residual-offsets", "subtract each residual's mean over the intact calibration episodes (the "
                                  "self-model's steady error on this plant) before detecting and ranking",
       action=argparse.BooleanOptionalAction, default=None)
  flag(det, "--plant-mismatch", "the plant's parameter errors against the self-model, drawn once from the seed: "
                                "friction and damping x (1 +- S), each mass and motor gain x (1 +- S/2), each "
                                "encoder biased by up to S x 2 deg (0.1: '10 %%'; 0: the plant is the model)",
       type=float, metavar="S")
  flag(det, "--deploy-spread", "the closed loops deploy, of a damage's recovery runs, the one whose distance "
                               "holds best on self-models drawn at scale S off the model (as --plant-mismatch "
                               "draws, other draws; no plant run chooses it; 0: the farthest in the self-model)",
       type=float, metavar="S")
  rep = p.add_argument_group("behaviour repertoire (--experiment repertoire)")
  flag(rep, "--repertoire-bins", "cells per duty factor", type=int, metavar="N")
  flag(rep, "--repertoire-batch", "genomes per iteration", type=int, metavar="N")
  flag(rep, "--repertoire-iterations", "iterations after the random one", type=int, metavar="N")
  flag(rep, "--repertoire-variation", "how a child is made: the GA's mutation of one elite, Iso+LineDD of two "
                                      "(Vassiliades and Mouret 2018), or half of each batch by each", choices=VARIATIONS)
  flag(rep, "--iso-sigma", "Iso+LineDD's isotropic spread, in genome units", type=float, metavar="S")
  flag(rep, "--line-sigma", "Iso+LineDD's spread along the line between the two elites", type=float, metavar="S")
  flag(rep, "--final-elites", "with --recovery map-elites: of each archive's N best elites, keep the one that goes "
                              "farthest on average from --final-starts starts, each simulated afresh", type=int, metavar="N")
  flag(rep, "--final-starts", "the body's own start and N - 1 perturbed ones (within --start-noise) that "
                              "--final-elites are simulated from", type=int, metavar="N")

  out = p.add_argument_group("output")
  flag(out, "--overwrite", "replace the earlier results in --out (their checkpoints too: the run starts afresh)",
       action="store_true")
  flag(out, "--checkpoint-every", f"save a checkpoint every N generations (default {ck.DEFAULT_EVERY}; the last "
                                  "one is always saved)", type=int, metavar="N")
  flag(out, "--debug", "show tracebacks", action="store_true")
  return p


def given(args: argparse.Namespace) -> dict:
  """The run-defining flags the user gave: dest -> value."""
  return {dest: getattr(args, dest) for dest in FLAGS if getattr(args, dest) is not None}


def spec_from_args(args: argparse.Namespace) -> RunSpec:
  """The run a fresh command asks for: the experiment's presets with the given flags on top."""
  flags = given(args)
  experiment = flags.get("experiment", "pipeline")
  changes = {FLAGS[d][len("config."):]: v for d, v in flags.items() if FLAGS[d].startswith("config.")}
  try:
    cfg = Config.preset(quick=args.quick, closed_loop=experiment in CLOSED_LOOPS, **changes)
  except ValueError as e:
    raise ValueError(_flag_words(str(e))) from None
  run = {FLAGS[d]: v for d, v in flags.items() if not FLAGS[d].startswith("config.")}
  spec = RunSpec(**{**run, "experiment": experiment, "config": cfg})
  check(spec, flags)
  return spec


def _flag_words(message: str) -> str:
  """A config error in the words of the flag that set it (``intact_episodes`` ->
  ``--intact-episodes``)."""
  for dest, path in FLAGS.items():
    leaf = path.rsplit(".", 1)[-1]
    if message.startswith(leaf + " "):
      return f"--{dest.replace('_', '-')}{message[len(leaf):]}"
  return message


def check(spec: RunSpec, flags: dict) -> None:
  """Flags that go with another experiment are refused with one line."""
  name, cfg = spec.experiment, spec.config
  if spec.damage and name not in ("recover", "upper-bound", "closed-loop"):
    raise ValueError("--damage goes with --experiment recover, upper-bound or closed-loop")
  if spec.seed_runs and name != "upper-bound":
    raise ValueError("--seed-runs goes with --experiment upper-bound (recovery seeds by --recovery-init)")
  if spec.joints and name not in ("pipeline", "table2"):
    raise ValueError("--joints goes with --experiment pipeline or table2 (recover takes one --damage)")
  if spec.scenarios and name in CLOSED_LOOPS:
    raise ValueError("--scenarios goes with --experiment detect; closed-loop takes --damage, "
                     "closed-loop-table the 8 amputations")
  if cfg.islands and name not in ("pipeline", "table2", "recover"):
    raise ValueError(f"--islands splits a recovery's budget between its damages (pipeline, table2, recover); "
                     f"--experiment {name} does not take it")
  if cfg.upright and name in ("intact", "repertoire", "upper-bound", "detect"):
    raise ValueError(f"--upright is a term of recovery's fitness (pipeline, table2, recover, the closed loops); "
                     f"--experiment {name} recovers nothing")
  if name not in CLOSED_LOOPS and "deploy_spread" in flags:
    raise ValueError("--deploy-spread goes with the closed loops (closed-loop, closed-loop-table): they deploy "
                     "one recovery")
  if name not in ("detect", "pipeline", "table2", *CLOSED_LOOPS) and any(f in flags for f in DETECT_FLAGS):
    raise ValueError("--scenarios, --fault-time, --intact-episodes, --diagnosis-window, --torso-window, "
                     "--watch, --silence-margin, --lock-refinements and "
                     "--noise-* go with the experiments that detect faults on the plant (pipeline, table2, "
                     "detect, closed-loop)")
  if name in ("pipeline", "table2") and spec.scenarios:
    raise ValueError("--scenarios goes with --experiment detect; Table 2 detects its own damages")
  if name != "repertoire" and cfg.recovery_method != "map-elites" and any(f in flags for f in REPERTOIRE_FLAGS):
    raise ValueError("--repertoire-bins, --repertoire-batch, --repertoire-iterations, --repertoire-variation, "
                     "--iso-sigma, --line-sigma, --final-elites and --final-starts go with --experiment repertoire "
                     "or --recovery map-elites")
  if name == "repertoire" and any(f in flags for f in ("final_elites", "final_starts")):
    raise ValueError("--final-elites and --final-starts go with --recovery map-elites (a damaged body's search)")
  if cfg.repertoire.variation == "mutation" and any(f in flags for f in ("iso_sigma", "line_sigma")):
    raise ValueError("--iso-sigma and --line-sigma go with --repertoire-variation iso-line or mixed")
  if name in ("detect", "repertoire") and (cfg.starts != 1 or "start_noise" in flags or cfg.resample_starts
                                           or cfg.lock_noise_deg or cfg.model_spread):
    raise ValueError(f"--starts, --start-noise, --resample-starts, --lock-noise and --model-spread go with the "
                     f"experiments that evolve; --experiment {name} evolves nothing")
  if (cfg.recovery_init == "repertoire") != bool(spec.repertoire):
    raise ValueError("--recovery-init repertoire and --repertoire DIR go together")
  seeded_by = ("pipeline", "table2", "recover") + (("upper-bound",) if cfg.recovery_init == "repertoire" else
                                                   CLOSED_LOOPS)
  if cfg.recovery_init != "random" and name not in seeded_by:
    raise ValueError(f"--recovery-init {cfg.recovery_init} goes with {', '.join(seeded_by)}; "
                     f"--experiment {name} does not take it")
  if spec.intact and name == "intact":
    raise ValueError("--intact loads a gait for recovery; --experiment intact evolves one")
  if spec.checkpoint_every is not None and spec.checkpoint_every < 1:
    raise ValueError(f"--checkpoint-every must be at least 1, got {spec.checkpoint_every}")


def resume_spec(args: argparse.Namespace) -> RunSpec:
  """The stored run of ``--resume DIR``, refusing flags that conflict with it."""
  folder = pathlib.Path(args.resume)
  if not folder.is_dir():
    raise rs.ResultsError(f"--resume {folder}: no such folder")
  try:
    spec = RunSpec.from_json(rs.read_json(folder / rs.RUN))
  except (OSError, KeyError, ValueError, TypeError) as e:
    raise rs.ResultsError(f"--resume {folder}: not a readable mjx_recover run ({rs.RUN}: {e})") from None
  if args.quick:
    raise ValueError("--resume takes its settings from the run; drop --quick")
  if args.out is not None and pathlib.Path(args.out).resolve() != folder.resolve():
    raise ValueError(f"--resume writes into {folder}; drop --out")
  stored = {"config": spec.config, **{f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)}}
  conflicts = []
  for dest, value in given(args).items():
    head, _, rest = FLAGS[dest].partition(".")
    saved = stored[head] if not rest else spec.config.at_path(rest)
    if rest and value != saved:  # a setting as the config reads it (--islands 1:2 is ((1, 2),))
      try:
        value = spec.config.with_path(rest, value).at_path(rest)
      except ValueError:
        pass
    if value != saved:
      conflicts.append(f"--{dest.replace('_', '-')} {value} (the run has {saved!r})")
  if conflicts:
    raise ValueError(f"--resume {folder} continues with its stored settings; conflicting: " + "; ".join(conflicts))
  if not ck.has_steps(folder):
    raise ck.CheckpointError(f"--resume {folder}: no checkpoint there (the run stopped before its "
                             "first one); start it again with --out and --overwrite")
  return spec
