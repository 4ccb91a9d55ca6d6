"""The plant's parameter errors: drawn from a seed within their stated ranges, applied to
every model the plant runs, invisible at scale 0."""

import math

import mujoco
import numpy as np
import pytest

from mjx_recover.config import Config
from mjx_recover.faults import mismatch as mm
from mjx_recover.faults import plant as pl
from mjx_recover.sim import controller as ctl
from mjx_recover.sim import damage as dmg
from mjx_recover.sim.rollout import EpisodeConfig


def test_a_mismatch_is_drawn_from_its_seed_within_its_ranges(robot):
  assert mm.draw(robot, 0.0, seed=3) is None
  a, b, c = mm.draw(robot, 0.2, seed=3), mm.draw(robot, 0.2, seed=3), mm.draw(robot, 0.2, seed=4)
  assert a.to_dict() == b.to_dict() and a.to_dict() != c.to_dict()
  assert abs(a.friction - 1) <= 0.2 and a.friction != 1
  assert set(a.gain) == {j.actuator for j in robot.spec.joints} and set(a.damping) == {j.name for j in robot.spec.joints}
  for table, half in ((a.mass, 0.1), (a.gain, 0.1), (a.damping, 0.2)):
    values = np.array(list(table.values()))
    assert np.all(np.abs(values - 1) <= half) and np.std(values) > 0  # one factor each, not one for all
  assert np.all(np.abs(a.encoder_bias) <= 0.2 * mm.ENCODER_BIAS_RAD) and a.encoder_bias.shape == (robot.num_joints,)
  with pytest.raises(ValueError, match="plant mismatch must be a fraction"):
    Config().with_path("faults.mismatch", 1.5)


def test_the_errors_land_in_the_model_fields_of_the_intact_and_the_amputated_body(robot):
  a = mm.draw(robot, 0.2, seed=3)
  m0 = robot.mj_model
  m = a.apply(m0)
  np.testing.assert_allclose(m.geom_friction[:, 0], m0.geom_friction[:, 0] * a.friction)
  for name, f in a.mass.items():
    assert math.isclose(m.body(name).mass[0], m0.body(name).mass[0] * f, rel_tol=1e-12)
  joint = robot.spec.joints[2]
  i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, joint.actuator)
  f = a.gain[joint.actuator]
  assert math.isclose(m.actuator_gainprm[i, 0], m0.actuator_gainprm[i, 0] * f)
  assert math.isclose(m.actuator_biasprm[i, 1], m0.actuator_biasprm[i, 1] * f)
  dof = m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint.name)]
  assert math.isclose(m.dof_damping[dof], m0.dof_damping[dof] * a.damping[joint.name])
  assert m0.geom_friction[0, 0] == robot.mj_model.geom_friction[0, 0]  # the self-model is untouched
  cut = a.apply(pl.faulty_model(robot, dmg.Fault("lost", 1), 0.0))  # two bodies fewer, the others' errors kept
  kept = next(name for name in a.mass if mujoco.mj_name2id(cut, mujoco.mjtObj.mjOBJ_BODY, name) >= 0)
  assert math.isclose(cut.body(kept).mass[0], m.body(kept).mass[0], rel_tol=1e-12)


def test_the_mismatched_plant_walks_otherwise_and_its_encoders_read_their_bias(robot):
  """Noise-free, one genome, 0.5 s: at scale 0 the plant is the self-model's C copy
  bit for bit; mismatched, the torso ends elsewhere and every attached encoder reads its
  true angle plus its bias (a lost joint's cut wire still reads 0)."""
  episode = EpisodeConfig(seconds=0.5, samples=1)
  genome = np.random.default_rng(2).uniform(-1, 1, ctl.ControllerConfig().genome_size)

  def run(mismatch, fault=None):
    return pl.run(robot, genome, ctl.ControllerConfig(), episode, fault, 0.2, pl.NOISE_FREE,
                  np.random.default_rng(0), mismatch=mismatch)

  exact, zero, off = run(None), run(mm.draw(robot, 0.0, 1)), run(mm.draw(robot, 0.2, 1))
  np.testing.assert_array_equal(zero.obs, exact.obs)
  assert np.abs(off.true_qpos[-1, robot.root_qpos[:3]] - exact.true_qpos[-1, robot.root_qpos[:3]]).max() > 1e-4
  ch = pl.Channels.of(robot)
  bias = mm.draw(robot, 0.2, 1).encoder_bias
  np.testing.assert_allclose(off.obs[:, ch.encoders] - off.true_qpos[:, robot.joint_qpos], np.broadcast_to(bias, (len(off.obs), robot.num_joints)), atol=1e-12)
  lost = run(mm.draw(robot, 0.2, 1), dmg.Fault("lost", 1))
  gone = [j - 1 for j in dmg.lost_joints(robot, 1)]
  assert np.all(lost.obs[lost.fault_step:, ch.encoders][:, gone] == 0)
