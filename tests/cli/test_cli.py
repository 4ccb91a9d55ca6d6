"""``python -m mjx_recover.run``: the results folder, and clear errors for bad input."""

import json

import numpy as np
import pytest
from conftest import PIPELINE_ARGS, TINY, TINY_ARGS, c_distance

from mjx_recover import cli
from mjx_recover import config as configs
from mjx_recover.cli import args as cli_args
from mjx_recover.cli.progress import Work
from mjx_recover.sim.backends import POOL_STEPS_PER_PROCESS, faster_engine
from mjx_recover.sim import damage as dmg
from mjx_recover.config import Config
from mjx_recover import paper
from mjx_recover.evolution import evaluators
from mjx_recover.experiments import upper_bound
from mjx_recover.sim.robot import load_robot


@pytest.fixture(scope="module")
def intact_run(pipeline_run):
  return pipeline_run


def test_table2_is_computed_from_the_saved_controllers(intact_run, robot):
  summary = json.loads((intact_run / "summary.json").read_text())
  rows = summary["table2"]
  assert [r["joint"] for r in rows] == list(range(1, 9))
  assert [r["segment"] for r in rows] == ["upper"] * 4 + ["lower"] * 4
  # Each loss is paired with the paper's joint of the same kind: our hips with its upper
  # joints 5-8, our knees with its lower joints 1-4, the same leg order.
  assert [r["paper_joint"] for r in rows] == [5, 6, 7, 8, 1, 2, 3, 4]
  for r in rows:
    assert paper.SEGMENTS[r["paper_joint"]] == r["segment"], r["name"]
    assert r["paper_recovery_ratio"] == paper.TABLE2[r["paper_joint"]][2]
  assert "| 1 | hip_front_left | upper |" in (intact_run / "table2.md").read_text()
  saved = np.load(intact_run / "recovery.npz")
  assert saved["genomes"].shape == (8, 2, 32)
  intact_distance = summary["intact"]["distance_x"]
  for i, r in enumerate(rows):
    d = saved["distance_x"][i]
    assert r["mean_distance_x"] == pytest.approx(d.mean(), rel=1e-6)
    assert r["recovery_ratio"] == pytest.approx(d.mean() / intact_distance, rel=1e-6)
  # Re-simulate one recovered controller on its damaged body (the run's backend, C
  # MuJoCo on this CPU machine): the same distance.
  assert summary["backend"] == "mujoco"
  np.testing.assert_allclose(c_distance(robot, "7", saved["genomes"][6, 0]), rows[6]["run_distances_x"][0],
                             rtol=1e-5, atol=1e-6)
  # Recovery lowered the trajectory error: the best of generation 4 beats generation 1.
  best_error = saved["best_error"]  # (generations, 8, 2)
  assert np.all(np.diff(best_error, axis=0) <= 0)
  assert np.mean(best_error[-1] < best_error[0]) > 0.5
  det = summary["detection"]
  assert len(det["scenarios"]) == 8 and 0 <= det["false_alarm_rate"] <= 1
  assert det["threshold"] > 0
  # Beside the paper's detector, the residual detector on the plant with every sensor (the
  # torso-only set is the detect experiment's): it finds each whole leg lost at once (a limb
  # gone is a large, immediate residual) and 7 of the 8 amputations at least (on this tiny
  # 4-generation gait the rear-left knee's loss, lost:8, stays under the threshold with the
  # per-episode random streams, whether the detector watches 1 s or 3 s after the fault;
  # on the paper-settings gait all 8 are found within 1 s: benchmarks/RESULTS.md); its rows
  # are diagnosis.md's.
  plant = {s["sensors"]: s for s in det["plant"]["summary"]}
  assert list(plant) == ["all"] and plant["all"]["faults"] == 8 and plant["all"]["detected"] >= 7
  found = {r["fault"]: r for r in det["plant"]["rows"] if r["detected"]}
  assert all(found[f"lost:{j}"]["detection_delay_s"] <= 0.1 for j in range(1, 5)), found
  assert {r["sensors"] for r in det["plant"]["rows"]} == {"all"}
  assert sorted({r["fault"] for r in det["plant"]["rows"]}) == sorted(f"lost:{j}" for j in range(1, 9))
  assert det["plant"]["false_alarms"]["all"]["episodes"] == 10
  assert "lost:5" in (intact_run / "diagnosis.md").read_text()
  for name in ("table2.md", "table2.csv", "fig4b_unadapted.png", "fig6_recovered.png",
               "recovery_curves.png", "fig7_gait_lost_7.png"):
    assert (intact_run / name).stat().st_size > 0


def test_intact_run_writes_its_results(intact_run, robot):
  summary = json.loads((intact_run / "summary.json").read_text())
  assert summary["device"]["platform"] == "cpu"
  assert summary["config"]["population"] == 8 and summary["config"]["generations"] == 4
  assert summary["timing"]["wall_s"] >= summary["timing"]["compile_s"] > 0
  assert summary["timing"]["env_steps_per_s"] > 0
  # 8 initial genomes, then 4 offspring in each of 4 generations, 200 physics steps each.
  assert summary["timing"]["env_steps"] == (8 + 4 * 4) * 200
  intact = summary["intact"]
  assert intact["distance_x"] >= intact["initial_best_distance_x"]
  saved = np.load(intact_run / "intact.npz")
  assert saved["genome"].shape == (32,) and saved["baseline_xy"].shape == (100, 2)
  assert saved["touch"].shape == (100, 4)
  # The reported distance is the saved genome's, re-simulated.
  np.testing.assert_allclose(c_distance(robot, "intact", saved["genome"]), intact["distance_x"], rtol=1e-5)
  np.testing.assert_allclose(saved["baseline_xy"][-1], intact["final_xy"], rtol=1e-6)
  for png in ("baseline_trajectory.png", "intact_fitness.png"):
    assert (intact_run / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_existing_results_are_refused_and_kept(intact_run, capsys):
  before = {p: p.read_bytes() for p in intact_run.rglob("*") if p.is_file()}
  assert cli.main(["--out", str(intact_run), *TINY_ARGS]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "already holds results" in err[0]
  assert {p: p.read_bytes() for p in intact_run.rglob("*") if p.is_file()} == before


def test_help_renders_and_states_the_paper_defaults(capsys):
  with pytest.raises(SystemExit) as stop:
    cli.main(["--help"])
  assert stop.value.code == 0
  text = " ".join(capsys.readouterr().out.split())
  defaults = Config()
  for flag, default in (("--population POPULATION genomes per GA run", defaults.ga.population),
                        ("--generations GENERATIONS generations per GA run", defaults.ga.generations),
                        ("--seed SEED random seed of the whole run", defaults.seed)):
    assert flag in text and f"(default {default})" in text.split(flag, 1)[1][:200], flag


def test_the_closed_loops_evolve_from_resampled_starts_unless_told_otherwise():
  def config(*flags, experiment="closed-loop"):
    return cli_args.spec_from_args(cli.build_parser().parse_args(["--experiment", experiment, *flags])).config

  def evolution(cfg):
    return cfg.starts, cfg.resample_starts, cfg.lock_noise_deg, cfg.model_spread

  spread = configs.CLOSED_LOOP_MODEL_SPREAD
  robust = (configs.CLOSED_LOOP_STARTS, True, configs.CLOSED_LOOP_LOCK_NOISE_DEG, spread)
  assert spread > 0
  assert evolution(config()) == evolution(config(experiment="closed-loop-table")) == robust
  assert evolution(config("--starts", "1")) == (1, False, 0.0, 0.0)  # the paper's one start
  assert evolution(config("--starts", "4")) == (4, True, configs.CLOSED_LOOP_LOCK_NOISE_DEG, spread)
  assert evolution(config("--no-resample-starts", "--lock-noise", "0")) == (configs.CLOSED_LOOP_STARTS, False, 0.0,
                                                                            spread)
  assert evolution(config("--model-spread", "0")) == (*robust[:3], 0.0)  # scored on the model's own parameters
  assert evolution(config(experiment="recover")) == evolution(config(experiment="table2")) == (1, False, 0.0, 0.0)


def test_the_start_up_work_line_counts_every_rollout_of_the_run():
  cfg = Config(**TINY)  # population 8 (4 offspring a generation), 4 generations, 2 recovery runs
  work = Work.of(cfg, physics_steps=200, evolve_intact=True, recovery="table 2", scenarios=8,
                     calibration=32)
  intact = 8 + 4 * 4 + 1  # initial population, offspring, the best one re-simulated
  detection = 2 * (8 + 32)  # before and after recovery: the damages and the perturbed starts
  table2 = 8 * 2 * (8 + 4 * 4) + 8 * (2 + 1)  # evolutions, then recovered and unadapted re-runs
  assert work.phases == {"intact gait": (intact, intact * 200), "detection": (detection, detection * 200),
                         "table 2": (table2, table2 * 200)}
  assert work.text().endswith(f"total {(intact + detection + table2) * 200 / 1e3:,.0f} k env-steps")
  # Half-way through the intact gait: half of it and everything after it are left.
  assert work.left("intact gait", 0.5) == (intact / 2 + detection + table2) * 200
  assert work.left("table 2", 1.0) == 0
  assert work.seconds_left("intact gait", 0.5, 1000.0) == work.left("intact gait", 0.5) / 1000.0
  loaded = Work.of(cfg, 200, evolve_intact=False, recovery="recover lost:5", scenarios=1, calibration=32)
  assert list(loaded.phases) == ["detection", "recover lost:5"]
  # On an accelerator: batched episodes left (the intact gait's 4 generations, its initial
  # population and re-simulation; detection's 2; recovery's 4 + 3), each at the current
  # phase's seconds per episode.
  gpu = Work.of(cfg, 200, evolve_intact=True, recovery="table 2", scenarios=8, calibration=32,
                engine=lambda batch: "mjx-warp", accelerator=True)
  assert gpu.rounds == {"intact gait": 6, "detection": 2, "table 2": 7}
  per_round = intact * 200 / 6 / 1000.0
  assert gpu.seconds_left("intact gait", 0.5, 1000.0) == pytest.approx(per_round * (3 + 2 + 7))


def test_auto_puts_each_phase_on_the_engine_its_batch_runs_fastest_on():
  """The paper's run on a 16-core host with one GPU: the intact gait's 25 offspring a
  generation on the C MuJoCo pool, Table 2's 8 x 5 x 25 on MJX-Warp; the time left after
  the intact gait is Table 2's modelled time, not the pool's rate applied to it."""
  cfg = Config()
  assert faster_engine("mjx-warp", 25, 16) == "mujoco"
  assert faster_engine("mjx-warp", 1000, 16) == "mjx-warp"
  assert faster_engine("mjx-warp", 1000, 2000) == "mujoco"  # a pool wider than a GPU's edge
  plan = Work.of(cfg, 500, evolve_intact=True, recovery="table 2", scenarios=8, calibration=100,
                 engine=lambda batch: faster_engine("mjx-warp", batch, 16), accelerator=True, processes=16)
  assert {r["phase"]: (r["engine"], r["batch"]) for r in plan.plan()} == {
      "intact gait": ("mujoco", 25), "detection": ("mjx-warp", 1000), "table 2": ("mjx-warp", 1000)}
  steps = plan.phases["intact gait"][1]
  assert plan.modelled_seconds("intact gait") == pytest.approx(steps / (16 * POOL_STEPS_PER_PROCESS))
  step_s = 0.66e-3 + 0.21e-6 * 1000  # MJX-Warp's step at batch 1,000, a round being one episode
  assert plan.modelled_seconds("table 2") == pytest.approx(303 * 500 * step_s)
  later = plan.modelled_seconds("detection") + plan.modelled_seconds("table 2")
  assert plan.seconds_left("intact gait", 1.0, 123.0) == pytest.approx(later)


def assert_kept_the_best_mean(saved, run_distances):
  """A folder made with --final-elites 3 --final-starts 2 (one damage, 2 runs): its saved
  record holds each archive's 3 candidates and their distance from both starts, the kept
  controller is the candidate with the best mean, and ``run_distances`` (the table's) are
  that candidate's from the own start (the first)."""
  candidates, per_start = saved["final_genomes"], saved["final_distance_x"]
  assert candidates.shape == (1, 2, 3, 32) and per_start.shape == (1, 2, 3, 2)  # S, R, K (, G or starts)
  pick = np.argmax(per_start.mean(-1), -1)[..., None]  # (S, R, 1)
  np.testing.assert_array_equal(saved["genomes"], np.take_along_axis(candidates, pick[..., None], -2)[..., 0, :])
  np.testing.assert_allclose(run_distances, np.take_along_axis(per_start[..., 0], pick, -1)[0, :, 0], atol=1e-4)


def test_overwrite_starts_afresh_instead_of_resuming_the_earlier_run(tmp_path):
  """--overwrite on a folder of another seed's finished run: the earlier checkpoints go, and
  the folder then holds this seed's gait (it used to refuse them as another experiment's,
  or, with the same settings, to resume them and evolve nothing)."""
  out = tmp_path / "o"
  run = ["--experiment", "intact", "--out", str(out), *TINY_ARGS]
  assert cli.main([*run, "--seed", "1"]) == 0
  first = np.load(out / "intact.npz")["genome"]
  assert cli.main([*run, "--seed", "2", "--overwrite"]) == 0
  assert json.loads((out / "summary.json").read_text())["config"]["seed"] == 2
  assert not np.array_equal(np.load(out / "intact.npz")["genome"], first)


def test_islands_keep_each_runs_best_search_and_leave_the_other_damages_alone(intact_run, robot, tmp_path):
  """--islands 1:2 on Table 2 of joints 1 and 2, against the shared main job's Table 2 of
  all 8 (the same settings and seed, C MuJoCo): joint 2 searches exactly as it did there;
  joint 1's first search is its search there, its second another, and each run keeps the
  one its own fitness scores best; the recovery simulated 3 searches' rollouts where the main
  job's simulated 8; the table's distances are the kept controllers', re-simulated in C MuJoCo."""
  out = tmp_path / "islands"
  assert cli.main(["--experiment", "table2", "--intact", str(intact_run), "--joints", "1,2", "--islands", "1:2",
                   "--out", str(out), *PIPELINE_ARGS]) == 0
  mine, main = np.load(out / "recovery.npz"), np.load(intact_run / "recovery.npz")
  np.testing.assert_array_equal(mine["island_damage"], [0, 1, 0])
  np.testing.assert_array_equal(mine["island_number"], [0, 0, 1])
  np.testing.assert_array_equal(mine["genomes"][1], main["genomes"][1])  # joint 2: no islands
  np.testing.assert_array_equal(mine["island_genomes"][:2], main["genomes"][:2])  # each damage's own search
  assert not np.array_equal(mine["island_genomes"][2], mine["island_genomes"][0])  # the second: its own keys
  # the same genomes; their fitness, summed in a program of another batch shape, within rounding
  np.testing.assert_allclose(mine["island_score"][:2], -main["best_error"][-1, :2], rtol=1e-6)
  kept = np.argmax(mine["island_score"][[0, 2]], 0)  # joint 1's two searches
  np.testing.assert_array_equal(mine["island"], [kept, [0, 0]])
  np.testing.assert_array_equal(mine["genomes"][0], mine["island_genomes"][[0, 2]][kept, [0, 1]])
  np.testing.assert_array_equal(mine["best_error"][-1, 0], -mine["island_score"][[0, 2]].max(0))
  summary, earlier = (json.loads((f / "summary.json").read_text()) for f in (out, intact_run))
  assert 8 * summary["recovery"]["env_steps"] == 3 * earlier["recovery"]["env_steps"]
  rows = summary["table2"]
  assert [r["searches_per_run"] for r in rows] == [2, 1] and rows[0]["kept_islands"] == kept.tolist()
  for r, damage in enumerate(("1", "2")):
    np.testing.assert_allclose(rows[r]["run_distances_x"][1], c_distance(robot, damage, mine["genomes"][r, 1]),
                               atol=1e-4)


@pytest.mark.parametrize("search", [[], ["--recovery", "map-elites", "--repertoire-batch", "8",
                                          "--repertoire-iterations", "1", "--repertoire-bins", "2"]],
                         ids=["ga", "map-elites"])
def test_upper_bound_evolves_the_damaged_body_for_distance(intact_run, robot, tmp_path, search):
  """--experiment upper-bound at tiny size, by the GA and by MAP-Elites: its table's
  distance is the saved controller's, re-simulated in C MuJoCo on the damaged body, and
  the search's own best on that body (the GA's last generation, the archive's best elite)."""
  out = tmp_path / "ub"
  code = cli.main(["--experiment", "upper-bound", "--intact", str(intact_run), "--damage", "5",
                   "--out", str(out), *TINY_ARGS, "--population", "4", "--generations", "2",
                   "--recovery-runs", "1", "--backend", "mujoco", "--processes", "1", *search])
  assert code == 0
  summary = json.loads((out / "summary.json").read_text())
  (row,) = summary["upper_bound"]
  saved = np.load(out / "upper_bound.npz")
  assert row["max_distance_x"] == pytest.approx(c_distance(robot, "5", saved["genomes"][0, 0]), abs=1e-4)
  assert row["max_distance_x"] == pytest.approx(saved["best_fitness"][-1, 0, 0], abs=1e-4)
  assert row["upper_bound_ratio"] == pytest.approx(row["max_distance_x"] / summary["intact"]["distance_x"])
  assert "| 5 | knee_front_left | lower |" in (out / "upper_bound.md").read_text()


def test_the_upper_bound_keeps_what_its_final_choice_was_made_from(intact_run, robot, tmp_path):
  """upper-bound by MAP-Elites with --final-elites K --final-starts N: upper_bound.npz holds
  the K candidates and their distance from every start, the bound's controller is the one
  with the best mean, and its table distance is that candidate's from the own start."""
  out = tmp_path / "ub"
  assert cli.main(["--experiment", "upper-bound", "--intact", str(intact_run), "--damage", "5", "--out", str(out),
                   *TINY_ARGS, "--recovery-runs", "2", "--recovery", "map-elites", "--repertoire-batch", "8",
                   "--repertoire-iterations", "1", "--repertoire-bins", "2", "--final-elites", "3",
                   "--final-starts", "2", "--backend", "mujoco", "--processes", "1"]) == 0
  saved = np.load(out / "upper_bound.npz")
  (row,) = json.loads((out / "summary.json").read_text())["upper_bound"]
  assert_kept_the_best_mean(saved, row["run_distances_x"])
  np.testing.assert_allclose(row["run_distances_x"][1], c_distance(robot, "5", saved["genomes"][0, 1]), atol=1e-4)


def test_upper_bound_starts_from_the_controllers_of_earlier_runs(intact_run, robot, tmp_path):
  """--seed-runs: the upper bound's GA starts from the controllers an earlier run holds for
  the body (here the intact gait, twice, in a folder of this robot), so the bound goes at
  least as far as they do, re-simulated in C MuJoCo. More controllers than seed slots, a
  folder that lacks the body and a folder of another robot each raise one error (the CLI
  checks them before it makes a results folder: test_bad_input.py)."""
  seeded = tmp_path / "seeds"
  seeded.mkdir()
  (seeded / "summary.json").write_text((intact_run / "summary.json").read_text())
  gait = np.load(intact_run / "intact.npz")["genome"]
  np.savez(seeded / "recovery.npz", damages=np.array(["lost:5"]), genomes=np.stack([gait, -gait])[None])
  out = tmp_path / "ub"
  args = ["--experiment", "upper-bound", "--intact", str(intact_run), *TINY_ARGS, "--population", "4",
          "--generations", "1", "--recovery-runs", "1", "--backend", "mujoco", "--processes", "1"]
  assert cli.main([*args, "--damage", "5", "--seed-runs", str(seeded), "--out", str(out)]) == 0
  summary = json.loads((out / "summary.json").read_text())
  (row,) = summary["upper_bound"]
  seeds = max(c_distance(robot, "5", gait), c_distance(robot, "5", -gait))
  assert row["max_distance_x"] >= seeds - 1e-4
  assert row["seed_max_distance_x"] == pytest.approx(seeds, abs=1e-4)  # the seeds simulated afresh: a bound too
  assert row["bound_distance_x"] == max(row["max_distance_x"], row["seed_max_distance_x"])
  assert row["upper_bound_ratio"] == pytest.approx(row["bound_distance_x"] / summary["intact"]["distance_x"])
  assert summary["upper_bound_timing"]["seed_runs"] == str(seeded)
  assert "seeded with the 2 controllers" in (out / "upper_bound.md").read_text()
  with pytest.raises(ValueError, match="gives 4 controllers a body, more than the search's 2 seed slots"):
    upper_bound.seed_controllers(f"{seeded},{seeded}", [dmg.parse("5", robot)], Config(**{**TINY, "population": 4}), robot)
  with pytest.raises(ValueError, match="holds no controllers for lost:6"):
    upper_bound.seed_controllers(str(seeded), [dmg.parse("6", robot)], Config(**TINY), robot)
  corner = load_robot("xml/quadruped.xml")
  with pytest.raises(ValueError, match="evolved for another robot"):
    upper_bound.seed_controllers(str(seeded), [dmg.parse("5", corner)], Config(**TINY, xml="xml/quadruped.xml"),
                                 corner)


def test_recovery_by_map_elites_keeps_each_archives_farthest_elite(intact_run, robot, tmp_path):
  """--recovery map-elites recovers by distance: each run's controller is its archive's
  best elite, scored by its mean over the starts; re-simulated from every start, that
  mean is the last iteration's best, and from the damage's own start (in C MuJoCo) the
  row's distance; the curves are distances, not the paper's error."""
  out = tmp_path / "me"
  assert cli.main(["--experiment", "recover", "--damage", "5", "--intact", str(intact_run), "--out", str(out),
                   *TINY_ARGS, "--recovery", "map-elites", "--repertoire-batch", "8", "--repertoire-iterations", "1",
                   "--repertoire-bins", "2", "--starts", "2", "--processes", "1"]) == 0
  summary = json.loads((out / "summary.json").read_text())
  (row,) = summary["table2"]
  saved = np.load(out / "recovery.npz")
  assert "best_error" not in saved.files and saved["best_distance_x"].shape == (2, 1, 2)  # iterations, S, R
  assert row["mean_distance_x_over_starts"] == pytest.approx(saved["best_distance_x"][-1, 0].mean(), abs=1e-4)
  assert row["mean_distance_x_over_starts"] != pytest.approx(row["mean_distance_x"], abs=1e-3)  # two starts
  np.testing.assert_allclose(row["run_distances_x"][1], c_distance(robot, "5", saved["genomes"][0, 1]), atol=1e-4)
  assert summary["recovery"]["method"] == "map-elites" and "MAP-Elites" in (out / "table2.md").read_text()


def test_map_elites_keeps_what_its_final_choice_was_made_from(intact_run, tmp_path):
  """--final-elites K --final-starts N: recovery.npz holds each archive's K candidates and
  their distance from every start; each run's controller is the candidate with the best
  mean, and its distance from the own start (the first) is the one Table 2 reports."""
  out = tmp_path / "final"
  assert cli.main(["--experiment", "recover", "--damage", "5", "--intact", str(intact_run), "--out", str(out),
                   *TINY_ARGS, "--recovery", "map-elites", "--repertoire-batch", "8", "--repertoire-iterations", "1",
                   "--repertoire-bins", "2", "--final-elites", "3", "--final-starts", "2", "--processes", "1"]) == 0
  saved = np.load(out / "recovery.npz")
  (row,) = json.loads((out / "summary.json").read_text())["table2"]
  assert_kept_the_best_mean(saved, row["run_distances_x"])
  per_start = saved["final_distance_x"]
  assert len({round(float(d), 4) for d in per_start[0, :, :, 1].ravel()}) > 1  # the second start is simulated


def test_recovery_with_the_upright_term(intact_run, robot, tmp_path):
  """--upright reaches the GA: of the same controllers, those on a robot sliding on its back
  score worse with the term, those on the upright robot the same; the CLI stores the choice."""
  from mjx_recover.evolution import fitness as fit
  baseline = np.load(intact_run / "intact.npz")["baseline_xy"]
  flipped = robot.mj_model.qpos0.copy()
  flipped[robot.root_qpos[2]] = 0.3
  # pitched 120 deg: it lands on its back and slides about 13 cm along +X, towards the baseline
  flipped[robot.root_qpos[3:7]] = [np.cos(np.pi / 3), 0, np.sin(np.pi / 3), 0]
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT), dmg.scenario(robot, dmg.INTACT, qpos=flipped)])
  genomes = np.repeat(np.random.default_rng(0).uniform(-1, 1, (1, 4, 32)), 2, 0).astype(np.float32)
  ev = evaluators.make_evaluator(robot, Config(**TINY, upright=True, processes=1), "recovery")
  try:
    with_term = np.asarray(ev._fitness(sc, np.stack([baseline, baseline]), genomes))  # the GA's fitness
    traj = ev.pool.rollouts(sc, genomes)
  finally:
    ev.close()
  paper = -np.asarray(fit.trajectory_error(traj, baseline))
  assert np.all(np.asarray(traj.up[0]) > 0) and np.all(np.asarray(traj.up[1]) < 0)
  np.testing.assert_allclose(with_term[0], paper[0], rtol=1e-6)
  assert np.all(with_term[1] < paper[1] - 1.0)  # sliding 13 cm towards the baseline no longer pays
  np.testing.assert_allclose(with_term, -np.asarray(fit.trajectory_error(traj, baseline, upright=True)), rtol=1e-5)
  out = tmp_path / "upright"
  assert cli.main(["--experiment", "recover", "--damage", "5", "--intact", str(intact_run), "--out", str(out),
                   *TINY_ARGS, "--generations", "1", "--upright", "--processes", "1"]) == 0
  summary = json.loads((out / "summary.json").read_text())
  assert summary["config"]["upright"] is True and summary["recovery"]["upright"] is True
  assert "upright term" in (out / "table2.md").read_text()


def test_a_results_folder_loads_in_one_call_and_replays_its_controllers(pipeline_run):
  """mjx_recover.load gives the run's settings, gait and Table 2, and replaying a saved
  recovered controller on its damaged body gives the distance the table reports (the C
  backend re-simulates exactly)."""
  import mjx_recover
  res = mjx_recover.load(pipeline_run)
  summary = json.loads((pipeline_run / "summary.json").read_text())
  assert res.config.population == TINY["population"] and res.spec.experiment == "pipeline"
  assert res.intact.distance_x == summary["intact"]["distance_x"]
  row = next(r for r in res.table2 if r["damage"] == "lost:5")
  replayed = res.replay(res.genome("lost:5", run=1), "lost:5")
  assert abs(float(replayed.displacement[0]) - row["run_distances_x"][1]) < 1e-5
  assert abs(float(res.replay(res.intact.genome).displacement[0]) - res.intact.distance_x) < 1e-5
  with pytest.raises(ValueError, match="was not recovered"):
    res.genome("lost:9")


def test_an_intact_gait_is_reused_by_robot_content_not_by_path(pipeline_run, tmp_path):
  """The same robot files elsewhere (another checkout or install) reuse the gait; a robot
  whose physics differ is refused, naming what differs."""
  from mjx_recover.experiments import intact as gait
  from mjx_recover.sim.robot import DEFAULT_XML, load_robot
  from mjx_recover.storage.results import ResultsError
  elsewhere = tmp_path / "checkout" / "xml"
  elsewhere.mkdir(parents=True)
  for f in (DEFAULT_XML, DEFAULT_XML.with_suffix(".json")):
    (elsewhere / f.name).write_bytes(f.read_bytes())
  copy = elsewhere / DEFAULT_XML.name
  cfg = Config(**TINY, xml=str(copy))
  loaded, part = gait.load(str(pipeline_run), cfg, load_robot(copy))
  assert loaded.distance_x == json.loads((pipeline_run / "summary.json").read_text())["intact"]["distance_x"]
  assert part["intact"]["robot"] == load_robot().fingerprint()
  text = copy.read_text()
  assert 'timestep="0.01"' in text
  copy.write_text(text.replace('timestep="0.01"', 'timestep="0.005"'))
  with pytest.raises(ResultsError, match="another robot.*mjcf_sha256, timestep differ"):
    gait.load(str(pipeline_run), cfg, load_robot(copy))
