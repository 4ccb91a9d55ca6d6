"""The experiments, one module each, behind one registry.

Every experiment first has an intact gait (evolved by :mod:`.intact`, or loaded from an
earlier results folder); :func:`plan` checks a :class:`mjx_recover.config.RunSpec`
before any work and says what will run; :func:`run` runs it in a
:class:`.context.RunContext` and returns the experiment's part of summary.json.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

from mjx_recover.config.spec import RunSpec
from mjx_recover.evolution import islands
from mjx_recover.experiments import closed_loop, detect, intact, recovery, repertoire, upper_bound
from mjx_recover.experiments.context import RunContext
from mjx_recover.sim import damage as dmg
from mjx_recover.sim.robot import Robot


class Plan(NamedTuple):
  """What an experiment will do, checked before any work.

  Attributes:
    label: the name of its evolution phase (None: it evolves nothing after the gait).
    damages: the damages it recovers or bounds (S of them).
    faults: the single plant faults it detects (detect, closed loops).
    calibration: perturbed intact episodes of the paper's detector (None: it has none).
  """

  label: Optional[str] = None
  damages: tuple = ()
  faults: tuple = ()
  calibration: Optional[int] = None


class Experiment(NamedTuple):
  """A registry entry: a line of help, the files it adds to the results folder, and how
  to plan and run it."""

  help: str
  files: str
  plan: Callable[[RunSpec, Robot], Plan]
  run: Callable[[RunContext, Robot, RunSpec, intact.Intact, Plan], dict]


def _recovery_plan(spec: RunSpec, robot: Robot) -> Plan:
  if spec.experiment == "recover" and not spec.damage:
    raise ValueError("--experiment recover needs --damage (e.g. --damage 5)")
  damages = [dmg.parse(spec.damage, robot)] if spec.experiment == "recover" else dmg.amputations(robot, spec.joints)
  for d in damages:
    dmg.scenario(robot, d)  # refuses an out-of-range locked angle before any work
  islands.check(robot, spec.config, damages)  # and islands for a joint the run does not recover
  det = spec.config.detection
  return Plan(recovery.label(damages, spec.experiment), tuple(damages), calibration=det.calibration + det.holdout)


def _run_recovery(ctx, robot, spec, gait, plan) -> dict:
  return recovery.run(ctx, robot, spec.config, gait, list(plan.damages), plan.label, spec.video,
                      spec.repertoire)


def _upper_bound_plan(spec: RunSpec, robot: Robot) -> Plan:
  damages = [dmg.parse(spec.damage, robot)] if spec.damage else dmg.amputations(robot)
  for d in damages:
    dmg.scenario(robot, d)
  return Plan(upper_bound.LABEL, tuple(damages))


def _detect_plan(spec: RunSpec, robot: Robot) -> Plan:
  return Plan(faults=tuple(detect.faults(robot, spec.scenarios)))


def _closed_loop_plan(spec: RunSpec, robot: Robot) -> Plan:
  if spec.experiment == "closed-loop":
    if not spec.damage:
      raise ValueError("--experiment closed-loop needs --damage KIND:JOINT (e.g. lost:5, limp:3, locked:4)")
    faults = detect.faults(robot, spec.damage, "--damage")
  else:
    faults = [d.faults[0] for d in dmg.amputations(robot)]
  return Plan(closed_loop.label(faults), faults=tuple(faults))


def _run_closed_loop(ctx, robot, spec, gait, plan) -> dict:
  return closed_loop.run(ctx, robot, spec.config, gait, list(plan.faults))


RECOVERY_FILES = "table2.md, table2.csv, recovery.npz, fig4b, fig6, fig7 per damage, recovery_curves.png"

EXPERIMENTS = {
    "pipeline": Experiment("the paper's whole experiment: the intact gait, the paper's detector, Table 2 "
                           "(the default)", RECOVERY_FILES, _recovery_plan, _run_recovery),
    "intact": Experiment("the intact gait only", "intact.npz, baseline_trajectory.png, intact_fitness.png",
                         lambda spec, robot: Plan(), lambda ctx, robot, spec, gait, plan: {}),
    "table2": Experiment("Table 2 (with --intact DIR to reuse a gait)", RECOVERY_FILES, _recovery_plan,
                         _run_recovery),
    "recover": Experiment("recovery of one --damage scenario (5, knee_front_left, limp:3,weak:2:0.5, locked:4:20)",
                          RECOVERY_FILES, _recovery_plan, _run_recovery),
    "upper-bound": Experiment("each damaged body (or --damage) evolved for distance: what its body reaches",
                              "upper_bound.md, upper_bound.npz", _upper_bound_plan,
                              lambda ctx, robot, spec, gait, plan: upper_bound.run(
                                  ctx, robot, spec.config, gait, list(plan.damages), spec.repertoire, spec.seed_runs)),
    "repertoire": Experiment("MAP-Elites repertoire on the intact body, each amputation recovered by its "
                             "best elite, beside the GA", "repertoire.md, repertoire.npz, repertoire.png",
                             lambda spec, robot: Plan(),
                             lambda ctx, robot, spec, gait, plan: repertoire.run(
                                 ctx, robot, spec.config, gait, spec.intact)),
    "detect": Experiment("residual fault detection and diagnosis on a damaged C MuJoCo plant",
                         "diagnosis.md", _detect_plan,
                         lambda ctx, robot, spec, gait, plan: detect.run(
                             ctx, robot, spec.config, gait, list(plan.faults))),
    "closed-loop": Experiment("one --damage breaks the plant: detected, diagnosed, recovered in the "
                              "self-model, the recovery run on the plant", "closed_loop.md", _closed_loop_plan,
                              _run_closed_loop),
    "closed-loop-table": Experiment("the closed loop for each of the 8 amputations", "closed_loop.md",
                                    _closed_loop_plan, _run_closed_loop),
}
CLOSED_LOOPS = ("closed-loop", "closed-loop-table")


def plan(spec: RunSpec, robot: Robot) -> Plan:
  """The checked plan of ``spec`` (one clear ``ValueError`` before any work)."""
  if spec.experiment not in EXPERIMENTS:
    raise ValueError(f"unknown experiment {spec.experiment!r}; one of {', '.join(EXPERIMENTS)}")
  if spec.config.recovery_method == "map-elites" and spec.experiment not in ("pipeline", "table2", "recover",
                                                                              "upper-bound"):
    raise ValueError("--recovery map-elites goes with the experiments that search a damaged body (pipeline, "
                     "table2, recover, upper-bound)")
  return EXPERIMENTS[spec.experiment].plan(spec, robot)


def run(ctx: RunContext, robot: Robot, spec: RunSpec, gait: intact.Intact, checked: Plan) -> dict:
  """Runs ``spec``'s experiment after its gait; returns its part of summary.json."""
  return EXPERIMENTS[spec.experiment].run(ctx, robot, spec, gait, checked)
