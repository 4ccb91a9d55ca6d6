"""The robot: an MJCF file plus a description that names its parts.

Every robot-specific fact lives in the description (a JSON file beside the MJCF, e.g.
``xml/quadruped.json``): the joints in paper order with the segment each one carries,
the actuator that drives it and the foot below it, the feet with their touch sensors,
and the torso. Names are resolved to index arrays once, in :func:`load_robot`; jitted
code only gathers with those arrays. Another legged robot needs a new MJCF and a new
description, not new code.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.resources
import json
import os
import pathlib
from typing import NamedTuple, Optional

import mujoco
import numpy as np


def _robots() -> pathlib.Path:
  """The folder of the shipped robots: package data when installed from a wheel (the
  repository's xml/ becomes mjx_recover/xml), the repository's xml/ in a checkout."""
  installed = importlib.resources.files("mjx_recover") / "xml"
  if installed.is_dir():
    return pathlib.Path(str(installed))
  return pathlib.Path(__file__).resolve().parents[2] / "xml"


# The default robot (docs/model.md says why this one): legs out of a square torso's four
# faces, as in Bongard's ODE quadruped. CORNER_XML is the package's first robot (legs at a
# rectangular torso's corners, every hinge about the body's Y axis), kept as an alternative.
DEFAULT_XML = _robots() / "quadruped_cross.xml"
CORNER_XML = _robots() / "quadruped.xml"
SEGMENTS = ("upper", "lower")
# What a robot description holds, for its error messages.
HOLDS = ('names the "torso" body, its "joints" (each: number, name, body, segment, actuator, foot, and '
         'optionally paper_joint) and its "feet" (each: site, sensor)')


class RobotError(ValueError):
  """A robot MJCF or description that cannot be used; the message says why."""


@dataclasses.dataclass(frozen=True)
class JointSpec:
  """One actuated joint as the description names it.

  Attributes:
    number: this package's joint number (1-based; ``--damage 5``).
    name: MJCF joint name.
    segment: "upper" (hip: losing it loses the whole leg) or "lower" (knee).
    body: the MJCF body this joint carries (lost with everything below it).
    actuator: the MJCF actuator driving this joint.
    foot: the foot site at the end of this joint's leg.
    paper_joint: the joint of the paper's Table 2 that this one is (the same leg and
      segment), or None where the robot has no counterpart there.
  """

  number: int
  name: str
  segment: str
  body: str
  actuator: str
  foot: str
  paper_joint: Optional[int] = None


@dataclasses.dataclass(frozen=True)
class FootSpec:
  site: str
  sensor: str


@dataclasses.dataclass(frozen=True)
class RobotSpec:
  """The description of a robot; see the module docstring."""

  torso: str
  joints: tuple[JointSpec, ...]
  feet: tuple[FootSpec, ...]

  @classmethod
  def from_json(cls, path: pathlib.Path) -> RobotSpec:
    try:
      raw = json.loads(pathlib.Path(path).read_text())
      joints = tuple(JointSpec(**j) for j in raw["joints"])
      feet = tuple(FootSpec(**f) for f in raw["feet"])
      spec = cls(torso=raw["torso"], joints=joints, feet=feet)
    except FileNotFoundError:
      raise RobotError(f"robot description not found: {path} (beside an MJCF, a .json of the same name {HOLDS}; "
                       f"the example is {DEFAULT_XML.with_suffix('.json')})") from None
    except (json.JSONDecodeError, KeyError, TypeError) as e:
      raise RobotError(f"robot description {path} is malformed ({e!r}): it {HOLDS}; the example is "
                       f"{DEFAULT_XML.with_suffix('.json')}") from None
    numbers = [j.number for j in joints]
    if sorted(numbers) != list(range(1, len(joints) + 1)):
      raise RobotError(f"{path}: joint numbers must be 1..{len(joints)}, got {numbers}")
    paper = [j.paper_joint for j in joints if j.paper_joint is not None]
    if len(set(paper)) != len(paper):
      raise RobotError(f"{path}: paper_joint numbers must be distinct, got {paper}")
    for j in joints:
      if j.segment not in SEGMENTS:
        raise RobotError(f"{path}: joint {j.name} has segment {j.segment!r}, not one of {SEGMENTS}")
    return spec

  def joint(self, key: str | int) -> JointSpec:
    """Looks a joint up by paper number (``5``, ``"5"``) or by name."""
    for j in self.joints:
      if str(key) in (str(j.number), j.name):
        return j
    known = ", ".join(f"{j.number}={j.name}" for j in self.joints)
    raise RobotError(f"unknown joint {key!r}; known joints: {known}")


class Turn(NamedTuple):
  """Where a turn about Z, or a mirror and a turn, carries the robot onto itself
  (:meth:`Robot.turn`).

  Attributes:
    feet: (F,) foot i lands where foot ``feet[i]`` was.
    joints: (J,) joint index j (0-based, paper order) lands where joint ``joints[j]`` was.
    matrix: (2, 2) what the turn (and mirror) does to a horizontal displacement.
  """

  feet: tuple[int, ...]
  joints: tuple[int, ...]
  matrix: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
  """A loaded robot: the C MuJoCo model and the index arrays the simulation gathers with.

  Index arrays are numpy (static under jit). Joint-indexed arrays are in paper order.

  Attributes:
    spec: the description.
    xml_path: the MJCF it was loaded from.
    mj_model: the compiled C MuJoCo model.
    root_qpos: (7,) qpos addresses of the torso's free joint.
    actuator_ids: (J,) actuator of each joint.
    joint_qpos: (J,) qpos address of each joint.
    joint_dof: (J,) dof address of each joint.
    touch_adr: (F,) sensordata address of each foot's touch sensor.
    foot_sites: (F,) site id of each foot.
    collision_geoms: (G,) geoms that can touch the floor.
  """

  spec: RobotSpec
  xml_path: pathlib.Path
  mj_model: mujoco.MjModel
  root_qpos: np.ndarray
  actuator_ids: np.ndarray
  joint_qpos: np.ndarray
  joint_dof: np.ndarray
  touch_adr: np.ndarray
  foot_sites: np.ndarray
  collision_geoms: np.ndarray
  description_path: Optional[pathlib.Path] = None

  def fingerprint(self) -> dict:
    """What identifies this robot wherever its files lie: hashes of the MJCF's and the
    description's bytes, and the solver settings its physics runs with."""
    opt = self.mj_model.opt
    return {"mjcf_sha256": _sha256(self.xml_path), "description_sha256": _sha256(self.description_path),
            "timestep": float(opt.timestep), "integrator": int(opt.integrator), "cone": int(opt.cone),
            "solver": int(opt.solver), "iterations": int(opt.iterations),
            "ls_iterations": int(opt.ls_iterations), "tolerance": float(opt.tolerance)}

  @property
  def num_joints(self) -> int:
    return len(self.spec.joints)

  @property
  def num_feet(self) -> int:
    return len(self.spec.feet)

  @property
  def timestep(self) -> float:
    return float(self.mj_model.opt.timestep)

  def subtree_bodies(self, body: str) -> np.ndarray:
    """Ids of ``body`` and every body below it."""
    root = self.mj_model.body(body).id
    parent = self.mj_model.body_parentid
    below = [b for b in range(self.mj_model.nbody) if _is_below(parent, b, root)]
    return np.array(below, dtype=np.int32)

  def foot_index(self, site: str) -> int:
    return [f.site for f in self.spec.feet].index(site)

  def turn(self, degrees: float, mirror: bool = False) -> Turn:
    """The turn by ``degrees`` about the torso's vertical axis (after a mirror across its
    XZ plane, y -> -y, with ``mirror``), at rest, as a relabelling of feet and joints: every
    foot lands on a foot and every hinge on the hinge of the same segment there, about the
    same axis, or RobotError says which does not. On a robot that is its own image, a
    controller relabelled so (:func:`controller.move_legs`) walks the turned path."""
    m = self.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    a = np.radians(degrees)
    matrix = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ np.diag([1.0, -1.0 if mirror else 1.0])
    what = f"turned {degrees} deg{' after a mirror' if mirror else ''}"
    centre = d.xpos[m.body(self.spec.torso).id][:2]
    feet = d.site_xpos[self.foot_sites][:, :2] - centre
    where = []
    for i, foot in enumerate(feet @ matrix.T):
      hit = np.flatnonzero(np.linalg.norm(feet - foot, axis=1) < 1e-6)
      if len(hit) != 1:
        raise RobotError(f"{what}, foot {self.spec.feet[i].site} lands on no foot")
      where.append(int(hit[0]))
    # A hinge axis turns as an axial vector: a mirror turns it and flips it.
    axial = np.linalg.det(matrix) * np.block([[matrix, np.zeros((2, 1))], [np.zeros((1, 2)), np.ones((1, 1))]])
    joints = []
    for j in self.spec.joints:
      leg = where[self.foot_index(j.foot)]
      there = [k for k, o in enumerate(self.spec.joints) if o.foot == self.spec.feet[leg].site
               and o.segment == j.segment]
      if len(there) != 1:
        raise RobotError(f"{what}, joint {j.name} lands on {len(there)} {j.segment} joints")
      k = there[0]
      axis, other = (d.xaxis[m.joint(n).id] for n in (j.name, self.spec.joints[k].name))
      if np.abs(axial @ axis - other).max() > 1e-6:
        raise RobotError(f"{what}, joint {j.name}'s axis is not {self.spec.joints[k].name}'s")
      joints.append(k)
    return Turn(tuple(where), tuple(joints), matrix)


def _sha256(path: Optional[pathlib.Path]) -> Optional[str]:
  return None if path is None else hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


def _is_below(parent: np.ndarray, body: int, root: int) -> bool:
  while body != 0:
    if body == root:
      return True
    body = parent[body]
  return root == 0


def description_for(xml_path: pathlib.Path) -> pathlib.Path:
  """The description that sits beside an MJCF: ``robot.xml`` -> ``robot.json``."""
  return pathlib.Path(xml_path).with_suffix(".json")


def _check_file(path: pathlib.Path) -> None:
  if not path.exists():
    raise RobotError(f"robot MJCF not found: {path}")
  if not path.is_file():
    raise RobotError(f"robot MJCF {path} is not a file")
  if not os.access(path, os.R_OK):
    raise RobotError(f"robot MJCF {path} is not readable")


def load_mj_model(xml_path: pathlib.Path) -> mujoco.MjModel:
  """Compiles an MJCF, turning every failure into one clear :class:`RobotError`."""
  path = pathlib.Path(xml_path)
  _check_file(path)
  try:
    return mujoco.MjModel.from_xml_path(str(path))
  except (ValueError, OSError) as e:
    first = str(e).strip().splitlines()[0] if str(e).strip() else repr(e)
    raise RobotError(f"cannot load MJCF {path}: {first}") from None


def load_robot(xml_path: str | pathlib.Path = DEFAULT_XML,
               description: str | pathlib.Path | None = None) -> Robot:
  """Loads an MJCF and its description and resolves every name once.

  Args:
    xml_path: the MJCF.
    description: the JSON description; default: the ``.json`` beside the MJCF.

  Returns:
    The robot.

  Raises:
    RobotError: a missing or malformed file, or a name the MJCF lacks.
  """
  xml_path = pathlib.Path(xml_path)
  _check_file(xml_path)
  description = pathlib.Path(description) if description else description_for(xml_path)
  spec = RobotSpec.from_json(description)
  m = load_mj_model(xml_path)

  def lookup(kind: str, name: str) -> int:
    obj_type = getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}")
    i = mujoco.mj_name2id(m, obj_type, name)
    if i < 0:
      raise RobotError(f"{xml_path}: the description names {kind} {name!r}, which the MJCF lacks")
    return i

  torso = lookup("body", spec.torso)
  root_joints = [j for j in range(m.njnt) if m.jnt_bodyid[j] == torso
                 and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
  if not root_joints:
    raise RobotError(f"{xml_path}: torso body {spec.torso!r} has no free joint")
  root_adr = m.jnt_qposadr[root_joints[0]]

  joint_ids = [lookup("joint", j.name) for j in spec.joints]
  for j in spec.joints:
    lookup("body", j.body)
    lookup("site", j.foot)
  actuator_ids = np.array([lookup("actuator", j.actuator) for j in spec.joints], np.int32)
  for j, a in zip(spec.joints, actuator_ids):
    if m.actuator_trnid[a, 0] != m.joint(j.name).id:
      raise RobotError(f"{xml_path}: actuator {j.actuator!r} does not drive joint {j.name!r}")
  sensor_ids = [lookup("sensor", f.sensor) for f in spec.feet]
  for f, s in zip(spec.feet, sensor_ids):
    if m.sensor_type[s] != mujoco.mjtSensor.mjSENS_TOUCH:
      raise RobotError(f"{xml_path}: sensor {f.sensor!r} is not a touch sensor")
  collision = np.flatnonzero((m.geom_contype != 0) | (m.geom_conaffinity != 0))
  collision = collision[m.geom_bodyid[collision] != 0]
  return Robot(
      spec=spec,
      xml_path=xml_path,
      mj_model=m,
      root_qpos=np.arange(root_adr, root_adr + 7, dtype=np.int32),
      actuator_ids=actuator_ids,
      joint_qpos=m.jnt_qposadr[joint_ids].astype(np.int32),
      joint_dof=m.jnt_dofadr[joint_ids].astype(np.int32),
      touch_adr=m.sensor_adr[sensor_ids].astype(np.int32),
      foot_sites=np.array([lookup("site", f.site) for f in spec.feet], np.int32),
      collision_geoms=collision.astype(np.int32),
      description_path=description,
  )
