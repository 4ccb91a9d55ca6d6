"""Full episodes of random genomes: finite, above the floor, and close to C MuJoCo."""

import jax
import numpy as np
import pytest

from mjx_recover.sim import damage as dmg
from mjx_recover.config import Config
from mjx_recover.evolution import evaluators
from mjx_recover.sim import mujoco_backend as mb

# The lower legs are capsules of 2 cm radius; no geom may sink deeper than 3 cm.
MAX_PENETRATION_M = 0.03


@pytest.fixture(scope="module")
def full_episode(robot):
  """12 random genomes over the default 10 s episode, touch recorded (one program)."""
  cfg = Config()
  ev = evaluators.Evaluator(robot, cfg, "distance_x")
  genomes = np.asarray(jax.random.uniform(jax.random.key(0), (1, 12, 32), minval=-1, maxval=1))
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
  return cfg, ev, genomes[0], jax.tree.map(lambda a: a[0], ev.simulate(sc, genomes))


@pytest.mark.slow
def test_random_genomes_stay_finite_and_above_the_floor(full_episode):
  cfg, ev, genomes, traj = full_episode
  assert traj.xy.shape == (12, 100, 2)
  assert traj.touch.shape == (12, 500, 4)
  assert np.all(traj.finite)
  assert np.all(np.isfinite(traj.xy))
  assert traj.min_height.min() > -MAX_PENETRATION_M
  # The torso starts above the floor and the feet do touch it.
  assert traj.touch.any(axis=1).all()
  # Random reflex networks do move the robot (the comparison below is not vacuous).
  assert np.abs(traj.xy[:, -1, 0] - traj.start_xy[:, 0]).max() > 0.2


@pytest.mark.slow
def test_closed_loop_matches_c_mujoco_over_one_second(full_episode, robot):
  """Same genome, same controller code, MJX float32 vs C MuJoCo float64.

  A foot's binary touch can flip one step earlier in one engine, after which the two
  closed loops part ways (the gait is chaotic), so the bound is loose and over 1 s:
  the open-loop test in test_robot.py checks the physics to 1e-4 m.
  """
  cfg, ev, genomes, traj = full_episode
  errors, touch_agree, tilt = [], [], []
  for i in range(6):
    c = mb.rollout(robot.mj_model, genomes[i], layout=ev.layout, controller=cfg.controller,
                   episode=cfg.episode, record_touch=True)
    errors.append(np.linalg.norm(c.xy[9] - traj.xy[i, 9]))  # sample 10 ends at t = 1 s
    touch_agree.append((c.touch[:50] == traj.touch[i, :50]).mean())
    np.testing.assert_allclose(c.start_xy, traj.start_xy[i], atol=1e-6)
    tilt.append(abs(c.up[9] - traj.up[i, 9]))  # the torso's up axis, at 1 s too
  assert np.median(errors) < 1e-3, errors
  assert max(errors) < 1e-2, errors
  assert np.median(tilt) < 1e-3 and max(tilt) < 5e-2, tilt
  assert min(touch_agree) > 0.95, touch_agree


def test_short_episode_is_refused(robot):
  from mjx_recover.sim.rollout import EpisodeConfig, EpisodeError
  with pytest.raises(EpisodeError, match="at least 100"):
    EpisodeConfig(seconds=1.0).control_steps(robot.timestep)
  with pytest.raises(EpisodeError, match="multiple of 2 s"):
    EpisodeConfig(seconds=3.0).control_steps(robot.timestep)


def test_uprightness_of_a_standing_and_an_upside_down_robot(robot):
  """A still controller (all weights 0: every joint held mid-range) on its feet stays
  upright on every sample; the same robot dropped on its back stays upside down."""
  cfg = Config(episode_seconds=2.0)
  from mjx_recover.sim.rollout import Layout
  standing = mb.rollout(robot.mj_model, np.zeros(32), layout=Layout.of(robot), controller=cfg.controller,
                        episode=cfg.episode)
  assert standing.upright_fraction == 1.0 and not standing.upside_down
  flipped = robot.mj_model.qpos0.copy()
  flipped[robot.root_qpos[2]] = 0.3
  flipped[robot.root_qpos[3:7]] = [0, 1, 0, 0]  # half a turn about the torso's x axis
  sc = dmg.scenario(robot, dmg.INTACT, qpos=flipped)
  m = mb.scenario_model(robot.mj_model, sc.fields)
  upside_down = mb.rollout(m, np.zeros(32), layout=Layout.of(robot), controller=cfg.controller,
                           episode=cfg.episode, qpos=np.asarray(sc.data0.qpos))
  assert upside_down.upright_fraction == 0.0 and upside_down.upside_down
  assert upside_down.up.max() < -0.9
