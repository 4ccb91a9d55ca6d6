"""Fault detection by residuals and diagnosis by a hypothesis bank, on a plant that is not the model."""

import json

import numpy as np
import pytest
from conftest import TINY

from mjx_recover import cli
from mjx_recover.config import DiagnosisConfig
from mjx_recover.sim import controller as ctl
from mjx_recover.sim import damage as dmg
from mjx_recover.faults import diagnosis as dg
from mjx_recover.faults import observer
from mjx_recover.faults import residuals
from mjx_recover.faults import plant as pl
from mjx_recover.sim.rollout import EpisodeConfig


def _even_calibration(robot, sensors: str) -> residuals.Calibration:
  """A calibration of the sensor set ``sensors`` with every residual spread 1 cm (rad) and
  no offsets: the bank's scores, without a calibration run."""
  n = len(residuals.components(robot, "all"))
  use = residuals.components(robot, sensors)
  return residuals.Calibration(scale=np.full(n, 0.01), threshold=1.0, use=use, reach=np.ones(n), persist_use=use,
                               persist_reach=np.ones(n), drift=1.0, persist_steps=0, persist_quantile=0.4,
                               lock_scale=0.005, offset=np.zeros(n))


@pytest.mark.slow
def test_the_self_model_on_c_mujoco_is_the_plant_and_mjx_follows_it(robot):
  """Noise-free intact plant episode of 1 s. The C MuJoCo self-model, synchronised only at
  the start, steps the plant's own engine and model: it predicts every observation. With
  the encoders re-synchronised every control step (detection's default), the MJX
  self-model predicts what the C one does, up to float32 rounding."""
  episode = EpisodeConfig(seconds=1.0, samples=1)
  controller = ctl.ControllerConfig()
  genome = np.random.default_rng(2).uniform(-1, 1, controller.genome_size)
  log = pl.run(robot, genome, controller, episode, None, 0.0, pl.NOISE_FREE, np.random.default_rng(0))
  bank = dg.Bank.of(robot, [dmg.INTACT])
  m = robot.mj_model

  def predict(backend, resync_every):
    tracker = observer.Tracker(robot, episode.control_substeps, resync_every, controller.touch_threshold, batch=2,
                               backend=backend)
    return tracker({k: v[:1] for k, v in bank.fields.items()}, bank.encoder_mask, bank.touch_mask, m.qpos0[None],
                   np.zeros((1, m.nv)), log.ctrl[None], log.obs[None], np.ones((1, robot.num_joints), bool))[0][0]

  ch = pl.Channels.of(robot)
  moved = np.linalg.norm(log.obs[-1, ch.position][:2] - log.obs[0, ch.position][:2])
  assert moved > 0.01  # the robot did move: the agreement below means something
  np.testing.assert_allclose(predict("mujoco", 10_000), log.obs[1:], atol=1e-6)
  c, j = predict("mujoco", 1), predict("mjx", 1)
  for part, tol in ((ch.position, 1e-4), (ch.encoders, 1e-3), (ch.quaternion, 1e-3)):
    assert np.median(np.abs(c[:, part] - j[:, part])) < tol * 1e-2 and np.abs(c[:, part] - j[:, part]).max() < tol
  assert np.mean(c[:, ch.touch] == j[:, ch.touch]) > 0.99


def test_a_lost_segment_reads_zero_and_its_plant_body_is_amputated(robot):
  episode = EpisodeConfig(seconds=0.4, samples=1)
  genome = np.random.default_rng(2).uniform(-1, 1, ctl.ControllerConfig().genome_size)
  log = pl.run(robot, genome, ctl.ControllerConfig(), episode, dmg.Fault("lost", 1), 0.2, pl.NOISE_FREE,
               np.random.default_rng(0))
  ch = pl.Channels.of(robot)
  after = log.obs[log.fault_step:]
  lost = [j - 1 for j in dmg.lost_joints(robot, 1)]  # the hip and the knee below it
  assert np.all(after[:, ch.encoders][:, lost] == 0) and np.any(log.obs[:log.fault_step, ch.encoders][:, 0] != 0)
  foot = robot.foot_index(robot.spec.joint(1).foot)
  assert np.all(after[:, ch.touch][:, foot] == 0)
  assert pl.faulty_model(robot, dmg.Fault("lost", 1), 0.0).nbody == robot.mj_model.nbody - 2


def test_a_locked_hypothesis_corrects_its_angle_by_its_encoders_residual(robot):
  """The seized joint's readings sit off its lock angle (it rests against one side of
  its lock and bends under load); the locked hypothesis at their mean reads that offset
  again, so one step on its own encoder's mean residual lands closer to the angle."""
  episode = EpisodeConfig(seconds=0.8, samples=1)
  controller = ctl.ControllerConfig()
  genome = np.random.default_rng(2).uniform(-1, 1, controller.genome_size)
  log = pl.run(robot, genome, controller, episode, dmg.Fault("locked", 4), 0.2, pl.NOISE_FREE,
               np.random.default_rng(0))
  seized = log.true_qpos[log.fault_step, robot.joint_qpos[3]]  # the plant's lock angle
  tracker = observer.Tracker(robot, episode.control_substeps, resync_every=1,
                             touch_threshold=controller.touch_threshold, backend="mujoco")
  bank = dg.Bank.of(robot, [dmg.INTACT, dmg.Damage((dmg.Fault("locked", 4, 0.0),))])
  obs, ctrl = log.obs[None], log.ctrl[None]
  window = 20  # control steps; the intact tracking runs as long, so one compiled program
  assert log.fault_step + 1 <= window
  tracked = dg.track_intact(tracker, bank, obs[:, :window + 1], ctrl[:, :window])
  jobs = [(0, "all", log.fault_step + 1, _even_calibration(robot, "all"))]
  off, scores = {}, {}
  for refinements in (0, 1):
    scores[refinements], angles, _ = dg.score_bank(tracker, bank, obs, ctrl, jobs, tracked, window,
                                                  refinements=refinements)
    off[refinements] = abs(angles[0, 3] - seized)
  readings = log.obs[log.fault_step + 1:log.fault_step + window + 2, pl.Channels.of(robot).encoders][:, 3]
  assert off[0] == pytest.approx(abs(readings.mean() - seized))  # no refinement: the readings' mean
  assert off[0] > 2e-4 and off[1] < 0.5 * off[0], off
  assert scores[1][0, 1] < scores[0][0, 1]  # the locked hypothesis, rerun there, fits better
  assert scores[1][0, 0] == scores[0][0, 0]  # the intact one is not run again


def test_a_torso_only_job_is_scored_from_its_likeliest_onset(robot):
  """A lost leg at 0.2 s, the torso-only window starting 0.3 s later: each hypothesis
  scores its lowest, over the starts back to the fault, statistic less the intact one's
  from the same start (the intact hypothesis 0); a locked hypothesis keeps the angle of
  its best start. Checked against the bank run from each start on its own."""
  episode = EpisodeConfig(seconds=1.4, samples=1)
  controller = ctl.ControllerConfig()
  genome = np.random.default_rng(2).uniform(-1, 1, controller.genome_size)
  log = pl.run(robot, genome, controller, episode, dmg.Fault("lost", 5), 0.2, pl.NOISE_FREE,
               np.random.default_rng(0))
  tracker = observer.Tracker(robot, episode.control_substeps, resync_every=1,
                             touch_threshold=controller.touch_threshold, backend="mujoco")
  bank = dg.Bank.of(robot, [dmg.INTACT, dmg.parse("lost:5", robot), dmg.parse("lost:6", robot),
                            dmg.Damage((dmg.Fault("locked", 5, 0.0),))])
  obs, ctrl = log.obs[None], log.ctrl[None]
  tracked = dg.track_intact(tracker, bank, obs, ctrl, torso_every=5)
  cal = _even_calibration(robot, "torso")
  window, start, onsets = 25, log.fault_step + 15, (0, 5, 10, 15)
  scores, angles, _ = dg.score_bank(tracker, bank, obs, ctrl, [(0, "torso", start, cal)], tracked, window,
                                    torso_onsets=onsets)
  each = [dg.score_bank(tracker, bank, obs, ctrl, [(0, "torso", start - k, cal)], tracked, window) for k in onsets]
  ratio = np.stack([sc[0] - sc[0, 0] for sc, _, _ in each])  # (starts, H)
  np.testing.assert_allclose(scores[0], ratio.min(0))
  assert scores[0, 0] == 0.0
  best = int(ratio[:, 3].argmin())
  assert angles[0, 4] == each[best][1][0, 4]  # locked:5's angle, from its best start
  # The onset matters: from the fault's own step the lost knee explains the torso better
  # than the intact robot does, and best of the hypotheses.
  assert ratio[-1, 1] < 0 and ratio[-1, 1] == ratio[-1].min(), ratio[-1]
  assert scores[0].argmin() == 1, scores


def test_torso_only_jobs_re_synchronise_at_their_own_interval(robot):
  """``torso_every`` sets how often the torso-only jobs' hypotheses are put back on the
  observed torso: scored as a tracker of that interval scores them, and differently from
  every step; the jobs with every sensor keep the tracker's interval."""
  episode = EpisodeConfig(seconds=1.0, samples=1)
  controller = ctl.ControllerConfig()
  genome = np.random.default_rng(2).uniform(-1, 1, controller.genome_size)
  log = pl.run(robot, genome, controller, episode, dmg.Fault("limp", 2), 0.2, pl.NOISE_FREE,
               np.random.default_rng(0))
  trackers = {k: observer.Tracker(robot, episode.control_substeps, resync_every=k,
                                  touch_threshold=controller.touch_threshold, backend="mujoco") for k in (1, 5)}
  bank = dg.Bank.of(robot, [dmg.INTACT, dmg.parse("limp:2", robot), dmg.parse("lost:2", robot)])
  obs, ctrl = log.obs[None], log.ctrl[None]
  tracked = dg.track_intact(trackers[1], bank, obs, ctrl, torso_every=5)
  start, window = log.fault_step + 2, 20
  jobs = [(0, "torso", start, _even_calibration(robot, "torso")), (0, "all", start, _even_calibration(robot, "all"))]
  every5 = dg.score_bank(trackers[1], bank, obs, ctrl, jobs, tracked, window, torso_every=5)[0]
  np.testing.assert_allclose(every5[0], dg.score_bank(trackers[5], bank, obs, ctrl, jobs[:1], tracked, window)[0][0])
  np.testing.assert_allclose(every5[1], dg.score_bank(trackers[1], bank, obs, ctrl, jobs[1:], tracked, window)[0][0])
  every1 = dg.score_bank(trackers[1], bank, obs, ctrl, jobs[:1], tracked, window)[0][0]
  assert np.abs(every5[0] - every1).max() > 1e-3 * np.abs(every1).max(), (every5[0], every1)


def test_a_foot_that_stops_touching_raises_the_torso_only_alarm(robot):
  """A foot's silence counts the seconds since its last contact and restarts on a touch.
  The torso-only detector alarms at the first step where one foot's silence passes
  silence_margin x its longest over the calibration episodes, with every residual at 0;
  the every-sensor detector and a margin of 0 do not watch it."""
  np.testing.assert_allclose(residuals.silence(np.array([[1.0], [0], [0], [1], [0]]), 0.5)[:, 0], [0.5, 1, 0, 0.5])
  np.testing.assert_allclose(residuals.silence(np.zeros((3, 1)), 0.5)[:, 0], [0.5, 1.0])
  dt, steps, feet = 0.02, 80, robot.num_feet
  touch = np.zeros((6, steps + 1, feet))
  touch[:, ::10] = 1.0  # every foot touches every 10th step: 9 steps (0.18 s) its longest silence
  touch[5, 21:, 2] = 0.0  # the last episode's third foot touches for the last time at step 20
  silent = residuals.silence(touch, dt)
  r = np.zeros((6, steps, len(residuals.components(robot, "all"))))
  cal = residuals.calibrate(r[:5], robot, "torso", DiagnosisConfig(silence_margin=1.2), 0.002, dt, silent[:5])
  np.testing.assert_allclose(cal.silence_reach, 0.18)
  alarm = residuals.first_alarm(residuals.detector(r, cal, silent), cal.threshold)
  # 0.2 s after its last touch is under 1.2 x 0.18 s, 0.22 s over: observation 31, residual step 30
  assert alarm.tolist() == [-1] * 5 + [30]
  for quiet in (residuals.calibrate(r[:5], robot, "all", DiagnosisConfig(), 0.002, dt, silent[:5]),
                residuals.calibrate(r[:5], robot, "torso", DiagnosisConfig(silence_margin=0), 0.002, dt)):
    assert quiet.silence_reach is None
    assert (residuals.first_alarm(residuals.detector(r, quiet, silent), quiet.threshold) == -1).all()


def test_cusum_accumulates_only_above_the_intact_mean():
  s = np.array([1.0, 1.0, 4.0, 4.0, 0.0, 0.0, 0.0])
  g = residuals.cusum(s, drift=1.0)
  np.testing.assert_allclose(g, [0, 0, 2, 4, 2, 0, 0])
  assert residuals.first_alarm(g, 3.0) == 3 and residuals.first_alarm(g, 5.0) == -1


def test_the_running_quantile_ignores_a_burst_and_follows_a_steady_excess():
  z2 = np.zeros(40)
  z2[5:10] = 100.0  # a burst of 5 steps
  z2[20:] = 9.0  # a steady excess from step 20
  p = residuals.persistence(np.sqrt(z2)[:, None], np.ones(1), np.arange(1), steps=10, quantile=0.4)[0]
  np.testing.assert_allclose(p[:20], 0.0)  # 5 of 10 raised: the 40th percentile stays down
  # 6 of the last 10 raised at step 25: between the 4th and 5th smallest, 0.6 of the way
  assert p[25] == pytest.approx(0.6 * 9.0) and p[24] == 0.0
  np.testing.assert_allclose(p[29:], 9.0)
  np.testing.assert_array_equal(p, [np.quantile(z2[max(0, t - 9):t + 1], 0.4) if t >= 9 else 0.0
                                    for t in range(40)])


def test_a_steady_excess_alarms_where_a_larger_burst_does_not(robot):
  """The CUSUM's level is set by the intact bursts; the running quantile's is not, so a
  fault that moves one component a little but for good is found within its window."""
  rng = np.random.default_rng(0)
  steps, dt, fault = 120, 0.02, 60
  r = rng.normal(size=(41, steps, 21))
  for e in range(40):  # intact: every episode one burst of 8 steps at 12 x, somewhere
    t = rng.integers(0, steps - 8)
    r[e, t:t + 8, 0] *= 12.0
  r[40, fault:, 0] *= 5.0  # the fault: component 0 at 5 x its noise from step 60 on
  found = {}
  for persist_s in (0.0, 0.6):
    dcfg = DiagnosisConfig(persist_s=persist_s)
    cal = residuals.calibrate(r[:30], robot, "all", dcfg, 0.002, dt)
    alarm = residuals.first_alarm(residuals.detector(r, cal), cal.threshold)
    assert np.all(alarm[30:40] == -1), alarm  # hold-out intact episodes
    found[persist_s] = alarm[40]
  assert found[0.0] == -1 or found[0.0] > fault + 50  # the CUSUM alone: not within 1 s
  # the quantile: once 60 % of its 0.6 s (30 steps) window is raised, and within it
  assert fault + 18 <= found[0.6] <= fault + 30, found


def test_touch_sensors_are_left_to_the_cusum(robot):
  """A touch residual is a disagreement, 0 or 1. Intact episodes that disagree on half of
  one 0.6 s stretch keep its running 40th percentile at 0, so a hold-out episode that
  disagrees on two thirds of one would pass any multiple of that level: the touch
  components are watched by the CUSUM only, which has seen such stretches. A foot that
  never touches again (a lost leg) is still found, by the CUSUM."""
  rng = np.random.default_rng(1)
  steps, dt = 120, 0.02
  touch = robot.num_joints + 9  # the first foot's touch component
  r = rng.normal(size=(42, steps, 21))
  r[..., touch:] = 0.0
  for e in range(41):  # 30 calibration, 10 hold-out: one stretch a half; episode 40: two thirds
    t = rng.integers(0, steps - 30)
    r[e, t:t + 30:2, touch] = 1.0
    if e == 40:
      r[e, t + 1:t + 30:6, touch] = 1.0
  r[41, 60:, touch] = 1.0  # the foot stops touching for good at step 60
  cal = residuals.calibrate(r[:30], robot, "all", DiagnosisConfig(), 0.002, dt)
  assert touch not in cal.persist_use and touch in cal.use and len(cal.persist_use) == 17
  alarm = residuals.first_alarm(residuals.detector(r, cal), cal.threshold)
  assert np.all(alarm[30:41] == -1), alarm
  rise = 1.0 / cal.scale[touch] ** 2 - 1.0 - cal.drift  # the CUSUM's climb a step of disagreement
  assert alarm[41] == 60 + int(np.floor(cal.threshold * cal.reach[touch] / rise)), alarm[41]
  # What the persistence statistic on that component would have said of episode 40:
  p = residuals.persistence(r[:41], cal.scale, np.array([touch]), cal.persist_steps, cal.persist_quantile)
  assert p[:30].max() == 0.0 and p[40].max() > 0.0


def test_a_still_encoder_decides_between_the_kinds_of_fault(robot):
  """The bank's order, then the encoders: a still joint off its stop is locked, one on its
  stop limp; an amputation's cut wires (still zeros) change nothing."""
  names = dg.Bank.of(robot, dg.hypotheses(robot)).names
  scores = np.arange(len(names), dtype=float)

  def scored(*best):  # the named hypotheses score best, in this order
    s = scores.copy()
    for k, name in enumerate(best):
      s[names.index(name)] = -10.0 + k
    return s

  def top(ranking):
    return [name for name, _ in ranking[:2]]

  still = np.zeros(robot.num_joints, bool)
  still[3] = True  # joint 4
  stop = np.zeros(robot.num_joints, bool)
  assert top(dg.rank(scored("limp:4", "locked:4"), names)) == ["limp:4", "locked:4"]  # scores alone
  assert top(dg.rank(scored("limp:4", "locked:4"), names, still, stop)) == ["locked:4", "limp:4"]
  assert top(dg.rank(scored("weak:1:0.5", "locked:1"), names, still, stop))[0] == "locked:4"
  assert top(dg.rank(scored("lost:4", "lost:8"), names, still, stop)) == ["lost:4", "lost:8"]
  assert top(dg.rank(scored("locked:4", "limp:4"), names, still, stop | still)) == ["limp:4", "locked:4"]
  # A locked hypothesis whose joint moved goes last; without encoders nothing is ruled out.
  moving = np.zeros(robot.num_joints, bool)
  assert top(dg.rank(scored("locked:2", "limp:2"), names, moving, stop)) == ["limp:2", "intact"]
  assert all(name.startswith("locked:") for name, _ in dg.rank(scores, names, moving, stop)[-robot.num_joints:])
  assert top(dg.rank(scored("locked:2", "limp:2"), names, None, None)) == ["locked:2", "limp:2"]
  # The returned scores are the statistics, whatever the order.
  ranking = dg.rank(scored("limp:4"), names, still, stop)
  assert dict(ranking)["limp:4"] == -10.0 and dict(ranking)["locked:4"] == scores[names.index("locked:4")]
  lo, hi = robot.mj_model.jnt_range[robot.mj_model.joint(robot.spec.joints[4].name).id]
  angles = np.zeros((3, robot.num_joints))
  angles[:, 4] = [lo - 0.001, 0.5 * (lo + hi), hi - 0.01]
  np.testing.assert_array_equal(dg.at_stop(robot, angles)[:, 4], [True, False, True])
  assert not dg.at_stop(robot, angles)[:, :4].any()


def test_a_hypothesis_that_predicts_a_component_closer_pays_its_normaliser():
  r = np.array([[0.1, 2.0]])  # one step, two components
  scale = np.array([1.0, 1.0])
  use = np.arange(2)
  assert residuals.statistic(r, scale, use) == pytest.approx((0.01 + 4.0) / 2)
  tight = np.array([0.1, 1.0])  # the first component predicted to within 0.1
  assert residuals.statistic(r, tight, use, log_scale=scale) == pytest.approx((1.0 + 2 * np.log(0.1) + 4.0) / 2)


def test_detect_through_the_cli_diagnoses_amputations_with_few_false_alarms(pipeline_run, tmp_path, capfd):
  out = tmp_path / "detect"
  code = cli.main(["--experiment", "detect", "--intact", str(pipeline_run), "--episode-seconds",
                   str(TINY["episode_seconds"]), "--out", str(out), "--scenarios", "lost:1,lost:5",
                   "--intact-episodes", "50", "--fault-time", "0.5", "--diagnosis-window", "0.5",
                   "--torso-window", "0.5", "--watch", "1"])
  assert code == 0, capfd.readouterr().err[-2000:]
  result = json.loads((out / "summary.json").read_text())["fault_diagnosis"]
  assert len(result["settings"]["hypotheses"]) == 33
  # The seeded intact hold-out stays below threshold but for a few. (Re-synchronised every
  # step, the per-component alarm levels are maxima over the calibration episodes and need
  # enough of them: a hold-out episode exceeds the largest of 50 calibration episodes in one
  # component with probability about 1 in 51, and there are 21 components, so on this tiny
  # 2 s gait a few of 50 alarm (4 with the MJX self-model, 6 with C MuJoCo's); a detector
  # whose levels were wrong would alarm on most. On the paper-settings gait with the
  # default 100 + 100, 0-2 of 100 do: benchmarks/RESULTS.md.)
  assert result["false_alarms"]["all"]["rate"] <= 0.2
  # The noise-free faults are judged against noise-free intact runs: a calibration of their own.
  assert result["false_alarms"]["all, noise-free"]["episodes"] == 50
  # Each residual component its own alarm level: 21 with every sensor, 13 without encoders.
  levels = result["thresholds"]
  assert len(levels["all"]) == 21 and len(levels["torso"]) == 13 and min(levels["all"]) > 0
  assert levels["all, noise-free"] != levels["all"]
  persistent = result["persistence_thresholds"]
  # The persistence statistic leaves the 4 binary touch sensors to the CUSUM.
  assert len(persistent["all"]) == 17 and len(persistent["torso"]) == 9 and min(persistent["all"]) > 0
  rows = {(r["fault"], r["noise"], r["sensors"]): r for r in result["rows"]}
  assert len(rows) == 8  # 2 faults x (noise, noise-free) x (all, torso)
  for fault in ("lost:1", "lost:5"):
    for noise in ("noise", "noise-free"):
      row = rows[(fault, noise, "all")]
      assert row["detected"] and 0 <= row["detection_delay_s"] <= 1.0, row
      assert row["diagnosis"] == fault and row["diagnosed_correctly"], row
  assert sum(line.startswith("| lost:") for line in (out / "diagnosis.md").read_text().splitlines()) == 8


def test_closed_loop_detects_diagnoses_recovers_and_transfers_through_the_cli(pipeline_run, tmp_path, capfd):
  out = tmp_path / "closed"
  code = cli.main(["--experiment", "closed-loop", "--damage", "lost:1", "--intact", str(pipeline_run),
                   "--episode-seconds", str(TINY["episode_seconds"]), "--population", "8", "--generations", "2",
                   "--chunk", "1", "--recovery-runs", "2", "--intact-episodes", "10", "--fault-time", "0.5",
                   "--diagnosis-window", "0.5", "--watch", "1", "--out", str(out)])  # the closed loop's default: 2 starts, resampled
  assert code == 0, capfd.readouterr().err[-2000:]
  summary = json.loads((out / "summary.json").read_text())
  rows = summary["closed_loop"]
  assert [r["run"] for r in rows] == [0, 1]
  for r in rows:
    assert r["damage"] == "lost:1" and r["detected"] and r["diagnosis"] == "lost:1" and r["diagnosed_correctly"]
    assert np.isclose(r["transfer_ratio"], r["plant_distance_x"] / r["model_distance_x"])
    assert np.isclose(r["recovery_ratio"], r["plant_distance_x"] / summary["closed_loop_plant_intact_distance_x"])
    assert np.isclose(r["recovery_ratio_new_starts"], r["plant_distance_x_new_starts"]
                      / summary["closed_loop_plant_intact_distance_x_new_starts"])
    assert r["starts"] == 2 and r["resample_starts"] and r["lock_noise_deg"] == 0.25
    assert r["plant_distance_x_new_starts"] != r["plant_distance_x"]
    assert np.isclose(r["transfer_ratio_new_starts"],
                      r["plant_distance_x_new_starts"] / r["model_distance_x_new_starts"])
    assert r["model_distance_x_new_starts"] != r["model_distance_x"]
    assert r["transfer_ratio"] > 0.5  # the self-model's lost segment is close to the real amputation
  table = (out / "closed_loop.md").read_text()
  assert "| lost:1 | yes |" in table
  target = summary["closed_loop_transfer"]
  assert target["recoveries"] == 2 and target["target"] == 0.9
  assert target["at_target_starts"] == sum(r["transfer_ratio"] >= 0.9 for r in rows)
  low = min(rows, key=lambda r: r["transfer_ratio_new_starts"])
  assert target["lowest_new_starts"] == {"damage": "lost:1", "run": low["run"],
                                         "transfer_ratio": low["transfer_ratio_new_starts"]}
  assert f"for {target['at_target_starts']} of 2 recoveries" in table
  # One run deployed, chosen by its worst distance on the drawn self-models, not by the plant.
  chosen = [r for r in rows if r["deployed"]]
  assert len(chosen) == 1 and chosen[0] == max(rows, key=lambda r: r["deploy_score_x"])
  assert all(r["deploy_spread"] == 0.1 for r in rows)
  deployed = summary["closed_loop_deployed"]
  assert deployed["deployed"] == 1 and deployed["rows"][0]["run"] == chosen[0]["run"]
  assert deployed["at_target_starts"] == int(chosen[0]["transfer_ratio"] >= 0.9)
  assert f"lost:1 run {chosen[0]['run']}: transfer {chosen[0]['transfer_ratio']:.3f}" in table


def test_the_deployed_run_is_scored_by_its_worst_drawn_self_model_in_c_mujoco(robot, tiny_cfg):
  """:func:`closed_loop.deploy_scores`: each genome's worst distance over the drawn self-models
  (each the mean over the GA's start poses) equals C MuJoCo's on ``Mismatch.apply`` of each
  draw; with a spread of 0 its mean distance on the self-model itself."""
  import dataclasses

  from conftest import c_distance

  from mjx_recover.evolution.evaluators import PoolEvaluator
  from mjx_recover.evolution.starts import start_poses
  from mjx_recover.experiments import closed_loop as cl
  from mjx_recover.faults import mismatch as mm
  cfg = tiny_cfg.replace(starts=2, faults=dataclasses.replace(tiny_cfg.faults, deploy_models=2))
  genomes = np.random.default_rng(3).uniform(-1, 1, (1, 2, cfg.controller.genome_size)).astype(np.float32)
  poses, damage = start_poses(robot, cfg), "lost:5"
  with PoolEvaluator(robot, cfg, "recovery", processes=1) as ev:
    drawn = cl.deploy_scores(robot, cfg, ev, genomes, [dmg.parse(damage, robot)], poses)
    own = cl.deploy_scores(robot, cfg.replace(faults=dataclasses.replace(cfg.faults, deploy_spread=0.0)), ev,
                           genomes, [dmg.parse(damage, robot)], poses)
  errors = [mm.draw(robot, 0.1, cfg.seed, index=(cl.DEPLOY_STREAM, k)) for k in range(2)]
  each = np.array([[np.mean([c_distance(robot, damage, g, e, p) for p in poses]) for e in errors] for g in genomes[0]])
  assert drawn.shape == (1, 2) and np.allclose(drawn[0], each.min(1), atol=1e-5), (drawn, each)
  assert np.allclose(own[0], [np.mean([c_distance(robot, damage, g, qpos=p) for p in poses]) for g in genomes[0]],
                     atol=1e-5)
  assert np.abs(each[:, 0] - each[:, 1]).max() > 1e-3  # the two drawn self-models differ


def test_the_transfer_target_counts_only_recoveries_evolved_on_the_right_hypothesis():
  from mjx_recover.storage import report

  def row(damage, run, right, transfer, new):
    return {"damage": damage, "run": run, "diagnosed_correctly": right, "transfer_ratio": transfer,
            "transfer_ratio_new_starts": new}
  rows = [row("locked:2", 0, True, 0.95, 0.85), row("locked:2", 1, True, 0.742, 0.93),
          row("limp:3", 0, False, 0.2, 0.2),  # recovered on the wrong hypothesis: not the target's
          row("lost:4", None, True, None, None),  # not detected: nothing recovered
          row("locked:2", 2, True, 1.02, None),  # its self-model went nowhere from the new starts
          row("locked:2", 3, True, None, None)]  # and from the GA's starts
  t = report.transfer_at_target(rows)
  assert t["recoveries"] == 4 and t["measured_starts"] == 3 and t["measured_new_starts"] == 2
  assert t["at_target_starts"] == 2 and t["at_target_new_starts"] == 1
  assert t["lowest_starts"] == {"damage": "locked:2", "run": 1, "transfer_ratio": 0.742}
  assert t["lowest_new_starts"] == {"damage": "locked:2", "run": 0, "transfer_ratio": 0.85}
  assert "for 2 of 3 recoveries" in report._target_line(t) and "from new starts 1 of 2" in report._target_line(t)
  assert "not measured" in report._target_line(report.transfer_at_target(rows[2:4]))
  # The deployed run of each damage, on the right hypothesis only; a ratio that could not be
  # measured counts as missing the target.
  for r, deployed in zip(rows, (True, False, True, None, False, False)):
    r.update(deployed=deployed, deploy_spread=0.1, deploy_score_x=1.0, model_distance_x=1.0,
             plant_distance_x=0.9, plant_distance_x_new_starts=0.8)
  rows.append(dict(row("lost:6", 0, True, None, 0.95), deployed=True, deploy_spread=0.1, deploy_score_x=0.0,
                   model_distance_x=0.0, plant_distance_x=0.1, plant_distance_x_new_starts=0.2))
  d = report.deployed_transfer(rows)
  assert d["deployed"] == 2 and [r["run"] for r in d["rows"]] == [0, 0]  # limp:3 was the wrong hypothesis
  assert d["at_target_starts"] == 1 and d["at_target_new_starts"] == 1
  assert "1 of 2 at 0.9 or more, from new starts 1 of 2" in report._deployed_line(d)
  assert "lost:6 run 0: transfer -, from new starts 0.950" in report._deployed_line(d)


def test_the_bank_holds_a_robot_whose_joint_ranges_exclude_zero(tmp_path):
  """A locked hypothesis starts at its joint's rest angle moved into its range, not at 0 deg
  (which such a robot cannot seize at)."""
  from mjx_recover.sim.robot import CORNER_XML, load_robot
  xml = tmp_path / "offset.xml"
  assert CORNER_XML.read_text().count('range="-70 70"') == 4  # the knees
  xml.write_text(CORNER_XML.read_text().replace('range="-70 70"', 'range="30 70"'))
  xml.with_suffix(".json").write_bytes(CORNER_XML.with_suffix(".json").read_bytes())
  robot = load_robot(xml)
  knees = [j.number for j in robot.spec.joints if j.segment == "lower"]
  bank = dg.Bank.of(robot, dg.hypotheses(robot))  # raised "0 deg is outside the joint's range" before
  locked = {d.faults[0].joint: d.faults[0].value for d in dg.hypotheses(robot) if d.faults and d.faults[0].kind == "locked"}
  assert all(30 <= locked[k] <= 70 for k in knees) and all(locked[j] == 0.0 for j in locked if j not in knees)
  assert len(bank.names) == 1 + 4 * robot.num_joints


def test_a_stop_during_detection_on_the_plant_ends_it_at_the_next_episode(robot, tiny_cfg, tmp_path):
  """The main job's detection keeps no checkpoint: a stop request ends it before the next
  plant episode (seconds, not the whole phase), and it starts again on --resume."""
  from mjx_recover.evolution.evolve import Interrupted
  from mjx_recover.experiments.context import RunContext
  from mjx_recover.experiments.detect import on_the_plant
  from mjx_recover.experiments.intact import Intact
  polls = []

  def stop():
    polls.append(1)
    return len(polls) > 3  # the check before the phase, then two plant episodes, then stop

  ctx = RunContext(tmp_path, stop=stop, say=lambda line: None)
  gait = Intact(np.zeros(32, np.float32), np.zeros((100, 2)), 1.0)
  with pytest.raises(Interrupted, match="during fault detection on the plant, which starts again on --resume"):
    on_the_plant(ctx, robot, tiny_cfg, gait, [dmg.parse("lost:5", robot)])
  assert len(polls) == 4 and not (tmp_path / "diagnosis.md").exists()


def test_residual_offsets_take_the_self_models_steady_error_out(robot):
  """Intact residuals with a steady error in one encoder (the self-model is off there, as
  a mismatched robot's is): calibrated about their mean, that encoder's spread is its
  noise, and a step of 2 noise SDs in it alarms within 1 s (50 steps); calibrated about zero, the
  steady error inflates its spread and the same step is seen later, if at all."""
  from mjx_recover.config import DiagnosisConfig
  rng = np.random.default_rng(0)
  n = len(residuals.components(robot, "all"))
  intact = rng.normal(0.0, 0.01, (40, 200, n))
  intact[..., 0] += 0.05  # the steady error
  fault = rng.normal(0.0, 0.01, (1, 200, n))
  fault[..., 0] += 0.05
  fault[:, 100:, 0] += 0.02  # the fault: 2 SDs more, from step 100
  plain = residuals.calibrate(intact, robot, "all", DiagnosisConfig(), 0.002, 0.02)
  centred = residuals.calibrate(intact, robot, "all", DiagnosisConfig(offsets=True), 0.002, 0.02)
  assert plain.offset[0] == 0 and abs(centred.offset[0] - 0.05) < 1e-3
  assert abs(centred.scale[0] - 0.01) < 1e-3 and plain.scale[0] > 0.05
  seen = residuals.first_alarm(residuals.detector(fault, centred), centred.threshold)[0]
  late = residuals.first_alarm(residuals.detector(fault, plain), plain.threshold)[0]
  assert 100 <= seen < 150 and (late == -1 or late > seen + 5), (seen, late)
  held = rng.normal(0.0, 0.01, (20, 200, n))
  held[..., 0] += 0.05
  assert np.mean(residuals.first_alarm(residuals.detector(held, centred), centred.threshold) >= 0) <= 0.1


def test_a_longer_ranking_window_leaves_the_detector_as_it_was(robot, tiny_cfg):
  """The detector is calibrated and judged on the first ``fault_time + watch_s`` seconds of
  each episode, each episode drawn from its own random stream: a longer torso-only window
  lengthens the episodes but changes no threshold, false alarm or alarm, nor the
  every-sensor diagnosis."""
  from mjx_recover.experiments.detect import diagnose
  cfg = (tiny_cfg.with_path("faults.intact_episodes", 4).with_path("faults.fault_time", 0.5)
         .with_path("faults.diagnosis.watch_s", 0.5).with_path("faults.diagnosis.window_s", 0.3))
  genome = np.random.default_rng(1).uniform(-1, 1, 32).astype(np.float32)
  runs = [diagnose(robot, cfg.with_path("faults.diagnosis.torso_window_s", w), genome,
                   [dmg.Fault("lost", 1, None), dmg.Fault("limp", 6, None)], levels=("noise",))
          for w in (0.3, 0.8)]
  short, long = runs
  assert (short.settings["episode_s"], long.settings["episode_s"]) == (1.3, 1.8)
  assert short.false_alarms == long.false_alarms
  for name, c in short.calibration.items():
    assert np.array_equal(c.reach, long.calibration[name].reach), name
    assert np.array_equal(c.persist_reach, long.calibration[name].persist_reach), name
  delays = [[r["detection_delay_s"] for r in res.rows] for res in runs]
  assert delays[0] == delays[1] and any(d is not None for d in delays[0])
  every = [[(r["diagnosis"], r["scores"]) for r in res.rows if r["sensors"] == "all"] for res in runs]
  assert every[0] == every[1]
