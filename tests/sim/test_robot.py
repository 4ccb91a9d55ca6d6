"""The robot model: names resolve, errors are clear, and MJX agrees with C MuJoCo."""

import shutil

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import c_open_loop
from mujoco import mjx

from mjx_recover.sim import controller as ctl
from mjx_recover.sim import damage as dmg
from mjx_recover.sim.robot import CORNER_XML, DEFAULT_XML, RobotError, description_for, load_robot

# MJX against float64 C MuJoCo, same model and open-loop controls. In float64 MJX is the same
# physics to 4e-6 m and 1.1e-5 rad after 2 s on both robots, while the torso travels
# centimetres and the corner robot's old 4-iteration solve left 0.15 m (0.17 rad in a joint
# with pyramidal cones). In float32 (how the package runs it) the rounding stays near 1e-5 m
# for the first second; after it, contact events amplify it by a machine-dependent amount
# (4.0e-4 m at 2 s on one 2-core CPU, 1.1e-2 m on another), so float32 is held for 1 s.
TORSO_TOL_M = 1e-3
JOINT_TOL_RAD = 5e-3
X64_TORSO_TOL_M = 1e-4
X64_JOINT_TOL_RAD = 1e-3


def test_description_resolves_to_the_right_elements(robot):
  m = robot.mj_model
  assert [j.number for j in robot.spec.joints] == list(range(1, 9))
  for j, a, q in zip(robot.spec.joints, robot.actuator_ids, robot.joint_qpos):
    assert m.actuator(a).name == j.actuator
    assert m.jnt_qposadr[m.joint(j.name).id] == q
    assert m.joint(j.name).bodyid[0] == m.body(j.body).id
  assert [s.split("_", 1)[1] for s in (m.sensor(i).name for i in range(4))] == \
      [f.site.split("_", 1)[1] for f in robot.spec.feet]
  # Only robot-floor contacts can exist: every robot geom collides with the floor alone.
  floor = m.geom("floor").id
  for g in robot.collision_geoms:
    assert m.geom_contype[g] & m.geom_conaffinity[floor]
    assert not (m.geom_contype[g] & m.geom_conaffinity[robot.collision_geoms]).any()
  assert len(robot.collision_geoms) == 9  # torso + 8 leg segments


def test_the_default_robot_has_one_leg_out_of_each_face_swinging_across_it(robot):
  """Bongard's layout (docs/model.md): the feet on the diagonals 90 deg apart, front-left at
  +X +Y, so +X lies between the front legs; both hinges of a leg horizontal, parallel and
  across the leg; one mass for every part."""
  m = robot.mj_model
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  centre = d.xpos[m.body(robot.spec.torso).id]
  signs = {"front_left": (1, 1), "front_right": (1, -1), "rear_right": (-1, -1), "rear_left": (-1, 1)}
  radii = []
  for hip, knee in zip(robot.spec.joints[:4], robot.spec.joints[4:]):
    foot = d.site_xpos[m.site(hip.foot).id] - centre
    leg = foot[:2] / np.linalg.norm(foot[:2])
    np.testing.assert_allclose(np.abs(leg), np.sqrt(0.5), atol=1e-9)
    assert tuple(np.sign(leg)) == signs[hip.foot.removeprefix("foot_")]
    for j in (hip, knee):
      axis = d.xaxis[m.joint(j.name).id]
      assert abs(axis[2]) < 1e-9 and abs(axis[:2] @ leg) < 1e-9, j.name
    np.testing.assert_allclose(d.xaxis[m.joint(hip.name).id], d.xaxis[m.joint(knee.name).id], atol=1e-12)
    radii.append(np.linalg.norm(foot[:2]))
  np.testing.assert_allclose(radii, radii[0], rtol=1e-9)
  np.testing.assert_allclose(m.body_mass[1:], m.body_mass[1], rtol=1e-9)
  assert m.nbody == 10


def test_the_default_robot_has_no_front_or_back(robot):
  """Turned 90 or 180 deg about Z, or mirrored left to right, the default robot is itself
  ("the robot don't have front, back, right and left", the paper says): a controller with
  its legs relabelled so, on the body missing the relabelled leg, walks the turned path in
  C MuJoCo. So losing a front leg and walking +X is losing the opposite rear leg and walking
  -X, Table 2's front/rear difference is how far a three-legged body walks with its gap
  ahead against behind, and its left and right losses are one problem each. The corner
  robot (every hinge about Y) is its own mirror image and no turn's."""
  from mjx_recover.config import Config
  from mjx_recover.sim import mujoco_backend as mb
  from mjx_recover.sim.episode import EpisodeConfig, Layout

  # Feet in the description's order: front-left +45 deg, front-right -45, rear-right -135, rear-left +135.
  assert robot.turn(90).feet == (3, 0, 1, 2) and robot.turn(180).feet == (2, 3, 0, 1)
  assert robot.turn(90).joints == (3, 0, 1, 2, 7, 4, 5, 6)
  assert robot.turn(0, mirror=True).joints == (1, 0, 3, 2, 5, 4, 7, 6)
  corner = load_robot(CORNER_XML)
  for degrees in (90, 180):
    with pytest.raises(RobotError, match=f"turned {degrees} deg"):
      corner.turn(degrees)
  cfg = Config()
  episode = EpisodeConfig(seconds=2.0)

  def path(body, damage: str, genome: np.ndarray) -> np.ndarray:
    sc = dmg.scenario(body, dmg.parse(damage, body))
    model = mb.scenario_model(body.mj_model, {k: np.asarray(v) for k, v in sc.fields.items()})
    t = mb.rollout(model, genome, layout=Layout.of(body), controller=cfg.controller, episode=episode,
                   touch_mask=np.asarray(sc.touch_mask), qpos=np.asarray(sc.data0.qpos))
    return t.xy - t.start_xy

  genomes = np.random.default_rng(7).uniform(cfg.ga.init_low, cfg.ga.init_high,
                                                (2, cfg.controller.genome_size))
  for body, images in ((robot, ((90, False), (180, False), (0, True))), (corner, ((0, True),))):
    for joint in (1, 5):  # a whole leg, a lower segment
      paths = [path(body, f"lost:{joint}", g) for g in genomes]  # each genome's own path, once
      assert all(np.abs(p[-1]).max() > 0.02 for p in paths)  # they walk
      for degrees, mirror in images:
        turn = body.turn(degrees, mirror)
        image = f"lost:{turn.joints[joint - 1] + 1}"
        moved = ctl.move_legs(genomes, turn.feet, turn.joints, cfg.controller)  # the whole batch at once
        for g, m, p in zip(genomes, moved, paths):
          own = p @ turn.matrix.T
          np.testing.assert_allclose(path(body, image, m), own, atol=1e-9)
          assert np.abs(path(body, image, g) - own).max() > 0.01  # the relabelling is what matches


def test_upper_joints_carry_the_whole_leg(robot):
  hip = robot.spec.joint(1)
  knee = robot.spec.joint(5)
  assert hip.segment == "upper" and knee.segment == "lower"
  assert dmg.lost_joints(robot, 1) == [1, 5]
  assert dmg.lost_joints(robot, 5) == [5]


def test_the_sky_and_floor_textures_are_visual_only(robot):
  """The MJCF's skybox and floor grid change no physics: C MuJoCo steps bit for bit the same."""
  spec = mujoco.MjSpec.from_file(str(DEFAULT_XML))
  for texture in list(spec.textures):
    spec.delete(texture)
  for material in list(spec.materials):
    spec.delete(material)
  spec.geom("floor").material = ""
  bare = spec.compile()
  assert bare.ntex == 0 and robot.mj_model.ntex >= 2
  ctrl = np.random.default_rng(4).uniform(-0.8, 0.8, (100, robot.mj_model.nu))
  traces = []
  for m in (robot.mj_model, bare):
    d = mujoco.MjData(m)
    for c in ctrl:
      d.ctrl[:] = c
      mujoco.mj_step(m, d)
    traces.append(np.concatenate([d.qpos, d.qvel]))
  np.testing.assert_array_equal(*traces)


def _mjx_open_loop(robot, ctrl: np.ndarray, x64: bool) -> np.ndarray:
  """(T, nq) MJX-JAX's qpos after each step of ``ctrl`` (T, nu) from the intact start, in
  float64 when ``x64``, else float32."""
  with jax.enable_x64(x64):
    mx = mjx.put_model(robot.mj_model)
    d0 = dmg.scenario(robot, dmg.INTACT).data0
    if x64:  # the scenario's arrays are float32 / int32; the float64 step returns 64-bit ones
      wide = {jnp.dtype("float32"): jnp.float64, jnp.dtype("int32"): jnp.int64}
      d0 = jax.tree.map(lambda a: a.astype(wide.get(a.dtype, a.dtype)), d0)

    def step(dx, c):
      dx = mjx.step(mx, dx.replace(ctrl=c))
      return dx, dx.qpos

    _, q = jax.jit(lambda dx, c: jax.lax.scan(step, dx, c))(d0, jnp.asarray(ctrl, d0.qpos.dtype))
    return np.asarray(q)


@pytest.mark.slow
@pytest.mark.parametrize("xml", [DEFAULT_XML, CORNER_XML], ids=["default", "corner"])
def test_mjx_matches_c_mujoco_open_loop(xml):
  robot = load_robot(xml)
  m = robot.mj_model
  steps = 200  # 2 s at 10 ms
  rng = np.random.default_rng(3)
  ctrl = np.repeat(rng.uniform(-0.8, 0.8, (steps // 10, m.nu)), 10, axis=0)
  ref = c_open_loop(m, ctrl)
  joints = robot.joint_qpos

  q = _mjx_open_loop(robot, ctrl, x64=True)  # the same physics: 2 s
  torso_err, joint_err = np.abs(q[:, :3] - ref[:, :3]).max(), np.abs(q[:, joints] - ref[:, joints]).max()
  assert torso_err < X64_TORSO_TOL_M, torso_err
  assert joint_err < X64_JOINT_TOL_RAD, joint_err
  q = _mjx_open_loop(robot, ctrl[:100], x64=False)  # float32's rounding: the first second
  torso_err, joint_err = np.abs(q[:, :3] - ref[:100, :3]).max(), np.abs(q[:, joints] - ref[:100, joints]).max()
  assert torso_err < TORSO_TOL_M, torso_err
  assert joint_err < JOINT_TOL_RAD, joint_err
  # The comparison is not vacuous: the robot moved and its joints swung, within the first second too.
  assert np.abs(ref[:100, joints]).max() > 0.3
  assert np.abs(ref[-1, :2] - ref[0, :2]).max() > 100 * TORSO_TOL_M
  assert np.abs(ref[99, :2] - ref[0, :2]).max() > 10 * TORSO_TOL_M


def test_missing_mjcf_is_a_clear_error(tmp_path):
  with pytest.raises(RobotError, match="not found"):
    load_robot(tmp_path / "nope.xml")


def test_malformed_mjcf_is_a_clear_error(tmp_path):
  bad = tmp_path / "bad.xml"
  bad.write_text("<mujoco><worldbody><body></mujoco>")
  shutil.copy(description_for(DEFAULT_XML), description_for(bad))
  with pytest.raises(RobotError, match="cannot load MJCF"):
    load_robot(bad)


def test_mjcf_without_a_described_joint_names_it(tmp_path):
  xml = tmp_path / "robot.xml"
  xml.write_text(DEFAULT_XML.read_text().replace('"knee_rear_left"', '"knee_rl"'))
  shutil.copy(description_for(DEFAULT_XML), description_for(xml))
  with pytest.raises(RobotError, match="names joint 'knee_rear_left', which the MJCF lacks"):
    load_robot(xml)
