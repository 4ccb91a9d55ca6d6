"""Damage scenarios, applied as per-scenario values of traced ``mjx.Model`` fields.

A scenario is a set of faults, each on one joint (named by paper number, joint name
or the name of the segment it carries):

* ``lost`` (the paper's, the default): the joint breaks and the body below it is gone.
  Its bodies get negligible mass and inertia, their geoms a strongly negative
  ``geom_margin`` (a contact is active only below ``dist < margin``, so they never
  touch anything), the actuators of the lost joints zero gain and bias, and the
  foot's touch sensor reads "no touch". :func:`amputated_model` builds the real thing
  with ``mujoco.MjSpec`` (subtree, actuators and sensor deleted) to validate against.
* ``limp``: the motor is dead (zero gain and bias); the joint swings freely.
* ``locked:J:ANGLE``: the joint is stuck at ANGLE degrees (its range shrinks to that
  angle, the motor is dead, the episode starts there).
* ``weak:J:FACTOR``: the motor's gains and force limit are scaled by FACTOR.

Text form: comma-separated faults, ``[kind:]joint[:value]``, e.g. ``5``,
``lower_front_left``, ``limp:3,weak:2:0.5``; ``intact`` means no fault.

Every scenario sets the same fields (:data:`FIELDS`), so a batch of scenarios is one
more ``jax.vmap`` axis of one compiled program: no recompilation per scenario.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mjx_recover.sim.quiet_mjx import mjx

from mjx_recover.sim.robot import Robot, RobotError

KINDS = ("lost", "limp", "locked", "weak")
FIELDS = ("body_mass", "body_inertia", "geom_margin", "actuator_gainprm", "actuator_biasprm",
          "actuator_forcerange", "jnt_range",
          # Derived by mj_setConst from the masses; the contact softness depends on them.
          "body_subtreemass", "body_invweight0", "dof_invweight0")
# The fields a self-model's parameter error also changes (sim.damage's own do not): a
# scenario with an error carries FIELDS + ERROR_FIELDS, and so must every scenario of its batch.
ERROR_FIELDS = ("geom_friction", "dof_damping")
LOST_MASS = 1e-6  # kg: negligible against the 3.6 kg robot, yet a valid body
LOST_INERTIA = 1e-9  # kg m^2
LOST_MARGIN = -1e3  # m: no contact is ever this deep
LOCK_WIDTH = 1e-3  # rad: half-width of a locked joint's range


class DamageError(ValueError):
  """A damage text that names no such joint or kind; the message says which."""


@dataclasses.dataclass(frozen=True)
class Fault:
  kind: str
  joint: int  # paper number
  value: float | None = None


@dataclasses.dataclass(frozen=True)
class Damage:
  """What broke. ``faults == ()`` is the intact body."""

  faults: tuple[Fault, ...] = ()

  @property
  def name(self) -> str:
    if not self.faults:
      return "intact"
    parts = []
    for f in self.faults:
      s = f"{f.kind}:{f.joint}"
      parts.append(s if f.value is None else f"{s}:{f.value:g}")
    return ",".join(parts)


INTACT = Damage()


def parse(text: str, robot: Robot) -> Damage:
  """Parses ``"5"``, ``"knee_front_left"``, ``"limp:3,weak:2:0.5"``, ``"intact"``."""
  text = text.strip()
  if text in ("", "intact", "none"):
    return INTACT
  faults = []
  for item in text.split(","):
    parts = [p.strip() for p in item.strip().split(":")]
    kind = parts[0] if parts[0] in KINDS else "lost"
    rest = parts[1:] if parts[0] in KINDS else parts
    if not rest or not rest[0]:
      raise DamageError(f"damage {item!r} names no joint")
    joint = _joint_number(rest[0], robot)
    need_value = kind in ("locked", "weak")
    if need_value != (len(rest) == 2) or len(rest) > 2:
      form = f"{kind}:JOINT:{'ANGLE_DEG' if kind == 'locked' else 'FACTOR'}" if need_value else f"{kind}:JOINT"
      raise DamageError(f"damage {item!r} must read {form}")
    value = None
    if need_value:
      try:
        value = float(rest[1])
      except ValueError:
        raise DamageError(f"damage {item!r}: {rest[1]!r} is not a number") from None
      if kind == "weak" and not 0 <= value:
        raise DamageError(f"damage {item!r}: a weak motor's factor must be >= 0")
    faults.append(Fault(kind, joint, value))
  return Damage(tuple(faults))


def _joint_number(key: str, robot: Robot) -> int:
  for j in robot.spec.joints:
    if key in (str(j.number), j.name, j.body):
      return j.number
  known = ", ".join(f"{j.number}={j.name} ({j.body})" for j in robot.spec.joints)
  raise DamageError(f"unknown joint {key!r}; known joints: {known}")


def lost_joints(robot: Robot, joint: int) -> list[int]:
  """Paper numbers of ``joint`` and every joint below it (they go with the segment)."""
  bodies = set(robot.subtree_bodies(robot.spec.joints[joint - 1].body).tolist())
  return [j.number for j in robot.spec.joints
          if robot.mj_model.jnt_bodyid[robot.mj_model.joint(j.name).id] in bodies]


class Scenario(NamedTuple):
  """Per-scenario values; a stack of scenarios has a leading axis on every leaf.

  Attributes:
    fields: {name: array} for each of :data:`FIELDS`, full model-sized arrays.
    data0: initial MJX data at rest in the scenario's initial pose, forward-computed
      by C MuJoCo on the damaged model (so the compiled program holds no
      ``mjx.forward``; the two agree to float32 rounding).
    touch_mask: (F,) 1.0 for a working foot sensor, 0.0 for a lost foot.
  """

  fields: dict[str, np.ndarray]
  data0: mjx.Data
  touch_mask: np.ndarray


def damaged_mj_model(robot: Robot, damage: Damage) -> mujoco.MjModel:
  """A copy of the C model with the damage applied to its fields (lost geoms hidden).

  After the fields are set, ``mj_setConst`` recomputes the quantities the compiler
  derives from masses (``body_invweight0`` and friends, which scale every contact's
  softness). Without that step the lost-segment model drifts about 1 cm per second
  from the genuinely amputated one; with it they agree to about 1e-4 m over 3 s.
  """
  m = copy.deepcopy(robot.mj_model)

  def dead(j: int):
    a = robot.actuator_ids[j - 1]
    m.actuator_gainprm[a] = 0.0
    m.actuator_biasprm[a] = 0.0

  for fault in damage.faults:
    spec = robot.spec.joints[fault.joint - 1]
    if fault.kind == "lost":
      bodies = robot.subtree_bodies(spec.body)
      geoms = np.isin(m.geom_bodyid, bodies)
      m.body_mass[bodies] = LOST_MASS
      m.body_inertia[bodies] = LOST_INERTIA
      m.geom_margin[geoms] = LOST_MARGIN
      m.geom_rgba[geoms, 3] = 0.0
      for j in lost_joints(robot, fault.joint):
        dead(j)
    elif fault.kind == "limp":
      dead(fault.joint)
    elif fault.kind == "locked":
      # Its range shrinks (joint_ranges); not qpos0, which is the joint's reference angle
      # (its body's rotation is measured from it): the episode starts at the angle (start_pose).
      dead(fault.joint)
    elif fault.kind == "weak":
      a = robot.actuator_ids[fault.joint - 1]
      m.actuator_gainprm[a] *= fault.value
      m.actuator_biasprm[a] *= fault.value
      m.actuator_forcerange[a] *= fault.value
  m.jnt_range[:] = joint_ranges(robot, damage)
  mujoco.mj_setConst(m, mujoco.MjData(m))
  return m


def joint_ranges(robot: Robot, damage: Damage) -> np.ndarray:
  """(njnt, 2) the damaged body's joint ranges (rad): a locked joint's shrinks to
  ``LOCK_WIDTH`` either side of its angle; an angle outside the range is refused."""
  ranges = np.array(robot.mj_model.jnt_range)
  for fault in damage.faults:
    if fault.kind == "locked":
      angle = math.radians(fault.value)
      jid = joint_id(robot, fault.joint)
      lo, hi = robot.mj_model.jnt_range[jid]
      if not lo <= angle <= hi:
        raise DamageError(f"locked:{fault.joint}: {fault.value:g} deg is outside the joint's range "
                          f"[{math.degrees(lo):.0f}, {math.degrees(hi):.0f}] deg")
      ranges[jid] = (angle - LOCK_WIDTH, angle + LOCK_WIDTH)
  return ranges


def seizable(robot: Robot, joint: int, angle):
  """``angle`` (rad; a number or an array) where joint ``joint`` (paper number) can seize:
  inside its range by ``LOCK_WIDTH``."""
  lo, hi = robot.mj_model.jnt_range[joint_id(robot, joint)]
  return np.clip(angle, lo + LOCK_WIDTH, hi - LOCK_WIDTH)


def joint_id(robot: Robot, joint: int) -> int:
  """The MuJoCo joint id of joint ``joint`` (paper number)."""
  return robot.mj_model.joint(robot.spec.joints[joint - 1].name).id


def touch_mask(robot: Robot, damage: Damage) -> np.ndarray:
  """(F,) 0.0 for each foot lost with its segment (it reads "no touch"), else 1.0."""
  mask = np.ones(robot.num_feet, np.float32)
  m = robot.mj_model
  for fault in damage.faults:
    if fault.kind == "lost":
      bodies = robot.subtree_bodies(robot.spec.joints[fault.joint - 1].body)
      for i, foot in enumerate(robot.spec.feet):
        if m.site_bodyid[m.site(foot.site).id] in bodies:
          mask[i] = 0.0
  return mask


def start_pose(robot: Robot, damage: Damage, qpos: np.ndarray | None = None) -> np.ndarray:
  """(nq,) the pose a damaged body's episode starts from: ``qpos`` (default the model's),
  with every locked joint at its lock angle."""
  q = np.array(robot.mj_model.qpos0 if qpos is None else qpos, np.float64)
  for fault in damage.faults:
    if fault.kind == "locked" and fault.value is not None:
      q[robot.joint_qpos[fault.joint - 1]] = math.radians(fault.value)
  return q


def scenario(robot: Robot, damage: Damage, qpos: np.ndarray | None = None, model_error=None,
             fields: tuple = FIELDS) -> Scenario:
  """The field values that make the intact model into the damaged one.

  Args:
    robot: the robot.
    damage: what broke.
    qpos: (nq,) initial pose instead of the model's (for perturbed starts); a locked
      joint keeps its lock angle.
    model_error: parameter errors applied to the damaged model after the damage (anything
      with ``apply(MjModel) -> MjModel``: :class:`mjx_recover.faults.mismatch.Mismatch`);
      None: the model's own parameters.
    fields: the model fields the scenario carries (FIELDS; with model errors in the batch,
      FIELDS + ERROR_FIELDS).
  """
  m = _with_error(damaged_mj_model(robot, damage), model_error)
  d = mujoco.MjData(m)
  d.qpos[:] = start_pose(robot, damage, qpos)
  mujoco.mj_forward(m, d)
  fields = _fields(m, fields)
  data0 = mjx.put_data(m, d, device=jax.local_devices()[0])
  return Scenario(fields=fields, data0=data0, touch_mask=touch_mask(robot, damage))


def model_fields(robot: Robot, damage: Damage, model_error=None, fields: tuple = FIELDS) -> dict:
  """The ``fields`` of the damaged model with ``model_error`` (as :func:`scenario`'s), without
  a start state."""
  return _fields(_with_error(damaged_mj_model(robot, damage), model_error), fields)


def _with_error(m: mujoco.MjModel, model_error) -> mujoco.MjModel:
  return m if model_error is None else model_error.apply(m)


def _fields(m: mujoco.MjModel, fields: tuple) -> dict:
  return {name: np.asarray(getattr(m, name), np.float32).copy() for name in fields}


def stack(scenarios: list[Scenario]) -> Scenario:
  """Stacks scenarios along a new leading axis (device arrays), on the host: ``jnp.stack``,
  and ``jnp.asarray`` of a host array too, would compile one small program per field and
  scenario count."""
  return jax.tree.map(lambda *xs: jax.device_put(np.stack([np.asarray(x) for x in xs])), *scenarios)


class Restart(NamedTuple):
  """New starts for scenarios (S leading; ``resample_starts``): the pose (S, nq) each
  starts from at rest, and its joint ranges (S, njnt, 2), which place a locked joint;
  ``fields``, if not None, every model field of the scenarios anew (self-models with
  parameter errors drawn for this generation)."""

  qpos: jax.Array
  jnt_range: jax.Array
  fields: Optional[dict] = None


def restarted(scenarios: Scenario, start: Restart) -> Scenario:
  """``scenarios`` from the poses, joint ranges (and fields) of ``start``; the rest of
  ``data0`` is stale until forward-computed."""
  new = {**(start.fields or {}), "jnt_range": start.jnt_range}
  fields = {**scenarios.fields, **{k: jnp.asarray(v, scenarios.fields[k].dtype) for k, v in new.items()}}
  return scenarios._replace(fields=fields,
                            data0=scenarios.data0.replace(qpos=jnp.asarray(start.qpos, scenarios.data0.qpos.dtype)))


def apply(model: mjx.Model, fields: dict) -> mjx.Model:
  """The model with a scenario's field values (inside vmap: one scenario's slice)."""
  return model.replace(**{k: v.astype(getattr(model, k).dtype) for k, v in fields.items()})


def amputated_model(robot: Robot, damage: Damage) -> mujoco.MjModel:
  """The genuinely damaged model, for validation: lost subtrees, their actuators and
  sensors deleted with ``mujoco.MjSpec``; limp/locked/weak faults applied to the spec.
  """
  spec = mujoco.MjSpec.from_file(str(robot.xml_path))
  for fault in damage.faults:
    if fault.kind != "lost":
      raise NotImplementedError(f"amputated_model only builds 'lost' faults, not {fault.kind!r}")
    joint = robot.spec.joints[fault.joint - 1]
    gone = {robot.spec.joints[j - 1] for j in lost_joints(robot, fault.joint)}
    for a in list(spec.actuators):
      if a.name in {j.actuator for j in gone}:
        spec.delete(a)
    for s in list(spec.sensors):
      if s.objname in {j.foot for j in gone if j.foot in _sites_below(robot, joint.body)}:
        spec.delete(s)
    spec.delete(spec.body(joint.body))
  try:
    return spec.compile()
  except ValueError as e:
    raise RobotError(f"cannot build the amputated model for {damage.name}: {e}") from None


def amputated_open_loop(robot: Robot, damage: Damage, ctrl: np.ndarray) -> np.ndarray:
  """Torso free-joint qpos (T, 7) of the amputated model in C MuJoCo, for validation.

  Args:
    ctrl: (T, nu) controls of the intact model's actuators; those of deleted
      actuators are dropped.
  """
  am = amputated_model(robot, damage)
  keep = [robot.mj_model.actuator(am.actuator(i).name).id for i in range(am.nu)]
  d = mujoco.MjData(am)
  mujoco.mj_forward(am, d)
  out = []
  for c in ctrl:
    d.ctrl[:] = c[keep]
    mujoco.mj_step(am, d)
    out.append(d.qpos[:7].copy())
  return np.array(out)


def _sites_below(robot: Robot, body: str) -> set[str]:
  m = robot.mj_model
  bodies = set(robot.subtree_bodies(body).tolist())
  return {m.site(i).name for i in range(m.nsite) if m.site_bodyid[i] in bodies}


# The scenario sets the experiments use, and the columns that name a scenario in a table.


def amputations(robot: Robot, joints: str | None = None) -> list:
  """The paper's eight scenarios: joint k broken, the body below it lost; with ``joints``
  (``"1,5"``, ``"hip_front_left,5"``) those joints' only, in the paper's order."""
  numbers = [j.number for j in robot.spec.joints]
  if joints is not None:
    chosen = [_joint_number(key.strip(), robot) for key in joints.split(",")]
    if len(set(chosen)) != len(chosen):
      raise DamageError(f"the joints {joints!r} name one joint twice")
    numbers = sorted(chosen)
  return [Damage((Fault("lost", n),)) for n in numbers]


def joint_of(robot: Robot, damage: Damage):
  """The joint of a single-fault damage (None for several faults)."""
  return robot.spec.joints[damage.faults[0].joint - 1] if len(damage.faults) == 1 else None


def scenario_columns(robot: Robot, damage: Damage) -> dict:
  """The columns that name a scenario in every table: joint, name, segment, damage."""
  joint = joint_of(robot, damage)
  return {"joint": joint.number if joint else None, "name": joint.name if joint else damage.name,
          "segment": joint.segment if joint else None, "damage": damage.name}


FAULT_KINDS = ("lost", "limp", "locked")  # the single-joint plant faults that detection is measured on


def single_faults(robot: Robot, kinds=FAULT_KINDS) -> list[Fault]:
  """Every joint with every kind of fault (a locked joint seizes at the angle it has then)."""
  return [Fault(kind, j.number, None) for kind in kinds
          for j in robot.spec.joints]
