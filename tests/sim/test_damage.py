"""Damage: parsing, traced-field overrides validated against genuinely amputated models."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from mjx_recover.sim import damage as dmg

# Batched MJX "lost segment" (float32) against the MjSpec-amputated model in C MuJoCo,
# over 1 s. (Typically 1e-5 m; a contact event can then amplify MJX's own difference from C
# MuJoCo: on the default robot's lost:2, MJX in float64 is 1.6e-7 m off C MuJoCo's lost
# segment until 0.9 s and 1.4e-3 m off the amputation by 1 s, as float32 is: not rounding.
# A lost-segment model without the recomputed constants drifts about 1 cm/s, which this
# still catches; in C MuJoCo the lost segment tracks the amputation to 3e-5 m over 1 s. Past
# that, differences grow chaotically: benchmarks/validate_damage.py for 1-3 s.)
AMPUTATION_TOL_M = 3e-3
STEPS = 100  # 1 s at 10 ms


def test_parse_names_numbers_and_kinds(robot):
  assert dmg.parse("5", robot) == dmg.Damage((dmg.Fault("lost", 5),))
  assert dmg.parse("knee_front_left", robot) == dmg.parse("lost:5", robot)
  assert dmg.parse("lower_front_left", robot) == dmg.parse("5", robot)  # by segment name
  assert dmg.parse("limp:3,weak:2:0.5", robot) == dmg.Damage(
      (dmg.Fault("limp", 3), dmg.Fault("weak", 2, 0.5)))
  assert dmg.parse("locked:hip_rear_left:20", robot).faults == (dmg.Fault("locked", 4, 20.0),)
  assert dmg.parse("intact", robot) == dmg.INTACT


def test_table2_of_chosen_joints_keeps_the_papers_order(robot):
  assert dmg.amputations(robot) == [dmg.parse(str(j), robot) for j in range(1, 9)]
  assert dmg.amputations(robot, "knee_front_left, 1") == [dmg.parse("1", robot), dmg.parse("5", robot)]
  with pytest.raises(dmg.DamageError, match="name one joint twice"):
    dmg.amputations(robot, "5,lower_front_left")


@pytest.mark.parametrize("text,message", [
    ("9", "unknown joint '9'"),
    ("elbow", "unknown joint 'elbow'"),
    ("weak:2", "must read weak:JOINT:FACTOR"),
    ("limp:2:3", "must read limp:JOINT"),
    ("weak:2:x", "is not a number"),
])
def test_bad_damage_is_refused(robot, text, message):
  with pytest.raises(dmg.DamageError, match=message):
    dmg.parse(text, robot)


def test_locked_angle_outside_range_is_refused(robot):
  with pytest.raises(dmg.DamageError, match="outside the joint's range"):
    dmg.scenario(robot, dmg.parse("locked:1:80", robot))


def test_lost_segment_fields(robot):
  m = robot.mj_model
  sc = dmg.scenario(robot, dmg.parse("1", robot))  # hip: the whole front-left leg
  lost = robot.subtree_bodies("upper_front_left")
  assert set(m.body(b).name for b in lost) == {"upper_front_left", "lower_front_left"}
  assert np.all(sc.fields["body_mass"][lost] < 1e-5)
  assert np.all(sc.fields["geom_margin"][np.isin(m.geom_bodyid, lost)] < -100)
  for j in (1, 5):  # hip and the knee below it are both dead
    assert sc.fields["actuator_gainprm"][robot.actuator_ids[j - 1], 0] == 0
  assert sc.fields["actuator_gainprm"][robot.actuator_ids[1], 0] == m.actuator_gainprm[robot.actuator_ids[1], 0]
  np.testing.assert_array_equal(sc.touch_mask, [0, 1, 1, 1])
  # The derived constants follow the new masses (what makes the lost segment track the real thing).
  assert sc.fields["body_subtreemass"][0] == pytest.approx(m.body_subtreemass[0] - m.body_mass[lost].sum(), abs=1e-3)
  assert m.body_mass[lost].sum() > 0.1


@pytest.mark.slow
def test_batched_lost_segments_track_amputated_models(robot):
  """Joint 2 (upper) and 7 (lower) in one vmapped MJX program vs MjSpec amputations."""
  joints = [2, 7]
  damages = [dmg.parse(str(j), robot) for j in joints] + [dmg.INTACT]
  sc = dmg.stack([dmg.scenario(robot, d) for d in damages])
  rng = np.random.default_rng(7)
  ctrl = np.repeat(rng.uniform(-0.8, 0.8, (STEPS // 10, robot.mj_model.nu)), 10, axis=0)
  base = mjx.put_model(robot.mj_model)

  def episode(s):
    m = dmg.apply(base, s.fields)

    def step(d, c):
      d = mjx.step(m, d.replace(ctrl=c))
      return d, d.qpos[:7]

    return jax.lax.scan(step, s.data0, jnp.asarray(ctrl, jnp.float32))[1]

  q = np.asarray(jax.jit(jax.vmap(episode))(sc))  # (3, STEPS, 7)
  intact_final = q[2, -1, :3]
  for i, j in enumerate(joints):
    ref = dmg.amputated_open_loop(robot, damages[i], ctrl)
    err = np.abs(q[i, :, :3] - ref[:, :3]).max()
    assert err < AMPUTATION_TOL_M, (j, err)
    # Not vacuous: the amputated body ends far from where the intact one does.
    assert np.abs(ref[-1, :3] - intact_final).max() > 20 * AMPUTATION_TOL_M, j


def test_amputated_model_deletes_subtree_actuators_and_sensor(robot):
  am = dmg.amputated_model(robot, dmg.parse("3", robot))
  assert am.nbody == robot.mj_model.nbody - 2
  assert am.nu == 6 and am.nsensor == 3
  am = dmg.amputated_model(robot, dmg.parse("7", robot))
  assert am.nbody == robot.mj_model.nbody - 1 and am.nu == 7 and am.nsensor == 3


def test_weak_limp_locked_fields(robot):
  m = robot.mj_model
  sc = dmg.scenario(robot, dmg.parse("weak:2:0.5,limp:3,locked:8:30", robot))
  a2, a3, a8 = (robot.actuator_ids[j - 1] for j in (2, 3, 8))
  assert sc.fields["actuator_gainprm"][a2, 0] == pytest.approx(0.5 * m.actuator_gainprm[a2, 0])
  assert sc.fields["actuator_forcerange"][a2, 1] == pytest.approx(0.5 * m.actuator_forcerange[a2, 1])
  assert sc.fields["actuator_gainprm"][a3, 0] == 0 and sc.fields["actuator_biasprm"][a3, 1] == 0
  assert sc.fields["actuator_gainprm"][a8, 0] == 0
  jid = m.joint("knee_rear_left").id
  np.testing.assert_allclose(sc.fields["jnt_range"][jid], np.radians(30) + np.array([-1e-3, 1e-3]), atol=1e-6)
  assert float(sc.data0.qpos[robot.joint_qpos[7]]) == pytest.approx(np.radians(30), abs=1e-6)
  np.testing.assert_array_equal(sc.touch_mask, [1, 1, 1, 1])


def test_a_locked_joint_holds_its_body_at_the_lock_angle(robot):
  """A seized joint's body sits where its angle puts it, in every C model that simulates
  it: the scenario's start, the C backend's scenario model (started from the scenario's
  pose, also a perturbed one) and the plant's seized model. A hinge's ``qpos0`` is its
  reference angle, so a lock or a start carried in ``qpos0`` would turn the leg back to
  the reference pose while its encoder read the angle (it did, before 2026-12-15)."""
  import mujoco

  from mjx_recover.config import Config
  from mjx_recover.sim import poses
  from mjx_recover.sim import mujoco_backend as mb
  from mjx_recover.faults import plant as pl
  from mjx_recover.sim.rollout import EpisodeConfig, Layout

  def posed(model, qpos):
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_forward(model, d)
    return d.xpos.copy()

  damage = dmg.parse("locked:4:-20", robot)
  pose = dmg.start_pose(robot, damage)
  assert pose[robot.joint_qpos[3]] == pytest.approx(np.radians(-20))
  want = posed(robot.mj_model, pose)
  assert np.abs(want - posed(robot.mj_model, robot.mj_model.qpos0)).max() > 0.02  # the angle moves the leg
  sc = dmg.scenario(robot, damage)
  np.testing.assert_allclose(np.asarray(sc.data0.xpos), want, atol=1e-6)
  fields = {k: np.asarray(v) for k, v in sc.fields.items()}
  np.testing.assert_allclose(posed(mb.scenario_model(robot.mj_model, fields), np.asarray(sc.data0.qpos)), want,
                             atol=1e-6)
  np.testing.assert_allclose(posed(pl.faulty_model(robot, dmg.Fault("locked", 4), np.radians(-20)), pose), want,
                             atol=1e-9)
  # A C backend episode from a perturbed pose starts with the body in that pose.
  perturbed = poses.perturbed_poses(robot, 1, 5.0, [0])[0]
  seen = []
  mb.rollout(robot.mj_model, np.zeros(32), layout=Layout.of(robot), controller=Config().controller,
             episode=EpisodeConfig(seconds=2.0), qpos=perturbed,
             on_control_step=lambda k, d: seen.append(d.xpos.copy()) if k == 0 else None)
  np.testing.assert_allclose(seen[0], posed(robot.mj_model, perturbed), atol=1e-9)
