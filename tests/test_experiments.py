"""The experiment scripts run end to end at tiny sizes and write what they promise."""

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULT_KEYS = ("success_rate", "median_final_position_error_m", "p95_final_position_error_m",
               "median_final_orientation_error_rad", "median_time_to_reach_s", "max_joint_limit_violation_rad",
               "max_penetration_m", "episodes", "config")


def run_script(*args, env_extra=None):
    """A script in its own process (for what needs a fresh JAX, e.g. another host device count)."""
    # no wall-clock timeout: a loaded CI machine may be slow, never wrong
    env = dict(os.environ, **(env_extra or {}))
    result = subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True)
    assert result.returncode == 0, f"{args[0]} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def run_in_process(script: str, *args) -> str:
    """experiments/<script>'s main(args) in this process (no interpreter, JAX and MuJoCo start-up
    per run); returns what it printed (stdout, then stderr)."""
    import contextlib
    import importlib.util
    import io

    path = ROOT / "experiments" / script
    printed, errors = io.StringIO(), io.StringIO()
    sys.path.insert(0, str(path.parent))  # the scripts import their shared `common` module
    try:
        spec = importlib.util.spec_from_file_location(f"experiment_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(errors):
            spec.loader.exec_module(module)
            code = module.main([str(a) for a in args])
    finally:
        sys.path.remove(str(path.parent))
    assert code == 0, f"{script} returned {code}:\n{printed.getvalue()[-3000:]}\n{errors.getvalue()[-3000:]}"
    return printed.getvalue() + errors.getvalue()


# Tiny runs are sampling-only (--refine-steps 0): a refining step compiles ~5x longer, and the
# default controller's closed loops are test_sim.py's and test_controller.py's.
SAMPLING_ONLY = ("--refine-steps", "0")
REACH_ARGS = ("--episodes", "3", "--particles", "32", "--horizon", "10", "--duration", "0.4", "--seed", "7", *SAMPLING_ONLY)


@pytest.fixture(scope="module")
def reach_run(tmp_path_factory):
    """One run of the demo at tiny size (3 episodes in chunks of 2, with a recording): its folder and output."""
    out = tmp_path_factory.mktemp("reach")
    printed = run_in_process("reach.py", *REACH_ARGS, "--chunk-size", "2", "--rerun", "--rerun-episodes", "0", "2",
                             "--output", out)
    return out, printed


@pytest.mark.slow  # an end-to-end run: the slow tier (.ci/run's third step, pytest -m slow)
def test_reach_writes_results_plot_and_a_readable_recording(reach_run):
    out, printed = reach_run
    results = json.loads((out / "results.json").read_text())
    for key in RESULT_KEYS:
        assert key in results, key
    assert len(results["episodes"]) == 3
    assert results["config"]["mpc"]["num_particles"] == 32
    assert results["config"]["task"]["type"] == "ReachTask"
    assert results["config"]["task"]["costs"][0]["name"] == "goal_pose"
    assert 0.0 <= results["success_rate"] <= 1.0
    assert all(episode["final_position_error_m"] >= 0 for episode in results["episodes"])
    assert (out / "errors.png").stat().st_size > 1000
    assert "compiling the closed loop (2 worlds x 20 steps) and running its first chunk" in printed
    assert "floor penetration" in printed  # self-contact and floor reported apart
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    assert rerun is not None, "the rerun CLI (rerun-sdk) is not installed"
    check = subprocess.run([rerun, "rrd", "verify", str(out / "episodes.rrd")], capture_output=True, text=True,
                           env=dict(os.environ, RERUN_ANALYTICS="0"))
    assert check.returncode == 0, check.stdout + check.stderr


@pytest.mark.slow  # an end-to-end run: the slow tier (.ci/run's third step, pytest -m slow)
def test_reach_is_reproducible_from_the_seed(reach_run, tmp_path):
    """The same seed in chunks of 3 instead of 2 (another compile, other padding): the same goals and outcomes."""
    run_in_process("reach.py", *REACH_ARGS, "--chunk-size", "3", "--no-progress", "--output", tmp_path)
    first = json.loads((reach_run[0] / "results.json").read_text())["episodes"]
    second = json.loads((tmp_path / "results.json").read_text())["episodes"]
    assert len(first) == len(second) == 3
    for a, b in zip(first, second):
        assert a["goal_position"] == b["goal_position"]
        assert a["final_position_error_m"] == pytest.approx(b["final_position_error_m"], abs=1e-5)


def test_benchmark_writes_goal_sets_and_one_run_per_set_and_plant(tmp_path):
    printed = run_in_process("benchmark.py", "--sets", "local", "hard", "--plants", "kinematic", "latency_1",
                        "--episodes", "3", "--particles", "24", "--horizon", "6", "--iterations", "1", "--duration",
                        "0.3", *SAMPLING_ONLY, "--no-progress", "--output", str(tmp_path))
    results = json.loads((tmp_path / "results.json").read_text())
    assert set(results["goal_sets"]) == {"local", "hard"}
    for record in results["goal_sets"].values():
        assert record["count"] == 3 and record["tries"] == 3 + sum(record["rejected"].values())
    assert [(run["set"], run["plant"]) for run in results["runs"]] == [
        ("local", "kinematic"), ("hard", "kinematic"), ("local", "latency_1"), ("hard", "latency_1")]
    for run in results["runs"]:
        assert 0.0 <= run["summary"]["success_rate"] <= run["summary"]["reach_rate"] <= 1.0
        assert len(run["episodes"]) == 3
    assert [episode["kind"] for episode in results["runs"][1]["episodes"]] == ["near_limit", "low_manipulability",
                                                                                 "large_rotation"]
    assert results["mpc"]["num_particles"] == 24 and results["mpc"]["refine"]["steps"] == 0
    assert "held to end" in printed


@pytest.mark.slow  # an end-to-end run: the slow tier (.ci/run's third step, pytest -m slow)
def test_sweep_on_two_host_devices_writes_csv_and_plot(tmp_path):
    out = tmp_path / "sweep"
    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    # 2 static settings (particles) x 2 runtime ones (the temperature): 2 compiled loops for 4 rows.
    # The kinematic plant: the grid, the sharding and the outputs do not depend on the plant, and
    # the MJX loop is what the reach tests compile (two MJX compiles here took ~70 s of this test).
    result = run_script("experiments/sweep.py", "--grid", "particles=16,24", "beta=0.5,2", "refine_steps=0", "--plant",
                        "kinematic",
                        "--episodes", "2", "--duration", "0.2", "--output", str(out), env_extra={"XLA_FLAGS": flags})
    assert "kinematic plant, on 2 device(s)" in result.stdout
    assert "4 setting(s) ran through 2 compiled loop(s)" in result.stdout
    assert "compiling the closed loop (4 worlds x 10 steps)" in result.stderr  # progress inside a setting
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert len(rows) == 4
    assert {(row["particles"], row["beta"]) for row in rows} == {("16", "0.5"), ("16", "2.0"), ("24", "0.5"),
                                                                 ("24", "2.0")}
    assert all(0.0 <= float(row["success_rate"]) <= 1.0 for row in rows)
    assert all(float(row["median_final_position_error_m"]) >= 0 for row in rows)  # units in the column names
    assert (out / "sweep.png").stat().st_size > 1000


def test_sweep_rejects_unknown_settings(tmp_path):
    with pytest.raises(SystemExit) as rejected:
        run_in_process("sweep.py", "--grid", "temperature=1,2", "--output", tmp_path)
    assert "temperature" in str(rejected.value)


def test_every_script_answers_help_before_importing_jax():
    """--help prints the usage and exits without importing JAX (so it answers at once)."""
    scripts = sorted(p.name for p in (ROOT / "experiments").glob("*.py") if p.name != "common.py")
    probe = (
        "import json, runpy, sys\n"
        "sys.path.insert(0, 'experiments')\n"
        "report = {}\n"
        f"for name in {scripts!r}:\n"
        "    sys.argv = [name, '--help']\n"
        "    try:\n"
        "        runpy.run_path('experiments/' + name, run_name='__main__')\n"
        "    except SystemExit as exit:\n"
        "        report[name] = [exit.code, 'jax' in sys.modules]\n"
        "print(json.dumps(report))\n")
    result = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.count("usage:") == len(scripts)
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report == {name: [0, False] for name in scripts}


def test_the_scripts_light_name_lists_match_the_library():
    sys.path.insert(0, str(ROOT / "experiments"))
    try:
        import common
    finally:
        sys.path.remove(str(ROOT / "experiments"))
    import storm_jax as sj
    from storm_jax.bench.goals import GOAL_SETS
    from storm_jax.bench.latency import COST_STACKS, cost_stack
    from storm_jax.bench.scenes import SCENES
    from storm_jax.tasks.track import PATHS

    assert common.GOAL_SET_NAMES == GOAL_SETS and common.TARGET_PATH_NAMES == PATHS
    assert common.OBSTACLE_SCENE_NAMES == tuple(SCENES)
    assert common.COST_STACK_NAMES == COST_STACKS and all(cost_stack(name) for name in COST_STACKS)
    config = sj.MPCConfig()  # the defaults the help texts name
    assert common.MPC_DEFAULTS == dict(particles=config.num_particles, horizon=config.horizon,
                                       iterations=config.iterations, refine_steps=config.refine.steps)


def test_readme_loop_example_runs():
    """The README's "use it from your own loop" block runs as written and gets near its goal."""
    import re

    text = (ROOT / "README.md").read_text()
    block = re.search(r"## Use it from your own loop\n\n```python\n(.*?)```", text, re.S)
    assert block is not None, "README lost its loop example"
    namespace = {}
    exec(compile(block.group(1), "README.md", "exec"), namespace)
    sj, chain, state = namespace["sj"], namespace["robot"].chain, namespace["state"]
    position, _ = sj.link_pose(chain, state.joint_positions)
    distance = float(((position - namespace["goal"].position) ** 2).sum() ** 0.5)
    assert distance < 0.02, distance
    assert namespace["controller"].mpc_step._cache_size() == 1


def test_readme_collision_example_runs():
    """The collision page's block (docs/collision.md), run on its own, builds a controller, a goal carrying the
    scene's world and the MJX plant of the same scene, and runs the closed loop on it."""
    import re

    import numpy as np

    text = (ROOT / "docs" / "collision.md").read_text()
    block = re.search(r"^# Collision avoidance\n\n```python\n(.*?)```", text, re.S | re.M)
    assert block is not None, "docs/collision.md lost its collision example"
    namespace = {}
    exec(compile(block.group(1), "docs/collision.md", "exec"), namespace)  # on its own, as written
    controller, goal, plant, log = namespace["controller"], namespace["goal"], namespace["plant"], namespace["log"]
    world = namespace["world"].primitives
    assert int(world.box_mask.sum()) == 1 and int(world.sphere_mask.sum()) == 1
    assert plant.model.ngeom == 82 + 1 + 2  # robot spheres, floor, the two obstacles
    assert {"learned_self_collision", "world_collision"} <= set(controller.default_weights())
    assert log.joint_positions.shape == (1, 25, 7) and np.all(np.isfinite(log.joint_positions))
    distance = np.linalg.norm(log.ee_positions[0] - np.asarray(goal.position), axis=-1)
    assert distance[-1] < distance[0] - 0.02  # the hand moved toward the goal in its 0.5 s


def test_readme_task_and_plant_examples_run():
    """The README's new-task block builds a controller for a task the library does not ship and
    steps it; the plant block (after it) runs a closed loop with a schedule. Each runs as written."""
    import re

    import numpy as np

    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Robots, tasks, plants"):text.index("## XLA flag on the CPU")]
    task_block, plant_block = re.findall(r"```python\n(.*?)```", section, re.S)
    namespace = {}
    exec(compile(task_block, "README.md", "exec"), namespace)
    controller, state, params = namespace["controller"], namespace["state"], namespace["params"]
    command, params, info = controller.step(state, params)
    assert set(info.term_costs) == {"height", "stop", "joint_bounds"}
    exec(compile(plant_block, "README.md", "exec"), namespace)
    log = namespace["log"]
    np.testing.assert_allclose(log.task_log["height"][0], np.linspace(0.45, 0.35, 200), atol=1e-6)
    assert log.joint_positions.shape == (1, 200, 7) and np.all(np.isfinite(log.joint_positions))
    assert abs(log.ee_positions[0, -1, 2] - 0.35) < 0.03  # the hand followed the lowered height


# Sections (of the README and the docs/ topic pages) whose python blocks the tests here run, each
# with checks of what the block does; test_every_other_readme_python_block_runs runs the rest.
README_SECTIONS_WITH_THEIR_OWN_TEST = ("Use it from your own loop", "Robots, tasks, plants",
                                       "Conventions: units, frames, timing, what to send to the robot",
                                       "Collision avoidance",
                                       "Install and start")  # docs/franka.md: tests/test_franka.py runs it


def readme_python_blocks() -> list[tuple[str, str]]:
    """(section heading, code) of every python block of the README and of the docs/ topic pages,
    in order (a page's blocks under its latest heading of any level up to ###)."""
    import re

    blocks = []
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        section = None
        for match in re.finditer(r"^#{1,3} (.+?)$|^```python\n(.*?)^```", page.read_text(), re.S | re.M):
            if match.group(1) is not None:
                section = match.group(1).strip()
            else:
                blocks.append((section, match.group(2)))
    return blocks


def test_readme_conventions_examples_run():
    """The end-effector pose block and the many-problems block run as written."""
    import numpy as np

    blocks = [code for section, code in readme_python_blocks() if section == README_SECTIONS_WITH_THEIR_OWN_TEST[2]]
    assert len(blocks) == 2, "README lost an example of its conventions section"
    pose = {}
    exec(compile(blocks[0], "README.md", "exec"), pose)
    assert np.linalg.norm(np.asarray(pose["quaternion"])) == pytest.approx(1.0, abs=1e-5)
    batch = {}
    exec(compile(blocks[1], "README.md", "exec"), batch)
    commands, info = batch["commands"], batch["info"]
    assert commands.joint_positions.shape == (3, 7) and np.all(np.asarray(info.goal_beyond_reach) == 0)
    assert not np.allclose(commands.joint_accelerations[0], commands.joint_accelerations[1])  # three problems
    np.testing.assert_allclose(batch["new_params"].command.joint_positions, commands.joint_positions)


# docs sections whose example is a whole run (a tuning study, the live viewer reaching a goal): the
# slow tier runs them (together ~3 min on 2 cores), in a scratch folder (the study writes study.db)
SLOW_DOCS_SECTIONS = ("From the library", "The handle")


def test_every_other_readme_python_block_runs():
    blocks = readme_python_blocks()
    sections = {section for section, _ in blocks}
    assert set(README_SECTIONS_WITH_THEIR_OWN_TEST) <= sections, "a README section lost its python block"
    for section, code in blocks:
        if section not in README_SECTIONS_WITH_THEIR_OWN_TEST + SLOW_DOCS_SECTIONS:
            exec(compile(code, f"docs ({section})", "exec"), {})  # each block on its own, as written


@pytest.mark.slow  # whole runs: the slow tier (.ci/run's third step, pytest -m slow)
def test_the_docs_examples_that_are_whole_runs_run(tmp_path, monkeypatch):
    blocks = [(section, code) for section, code in readme_python_blocks() if section in SLOW_DOCS_SECTIONS]
    assert {section for section, _ in blocks} == set(SLOW_DOCS_SECTIONS), "a docs section lost its python block"
    monkeypatch.chdir(tmp_path)
    for section, code in blocks:
        exec(compile(code, f"docs ({section})", "exec"), {})


@pytest.mark.slow  # an end-to-end run: the slow tier (.ci/run's third step, pytest -m slow)
def test_obstacles_script_writes_its_table_plot_and_recording(tmp_path):
    """One scene, the collision cost set, one short episode: the script runs and records clearance
    and contact for the scene it built (the MJX closed-loop property is tests/test_sim.py's)."""
    printed = run_in_process("obstacles.py", "--scenes", "blocks", "--cost-sets", "reacher+collision", "--episodes",
                             "1", "--duration", "0.2", "--particles", "16", "--horizon", "6", *SAMPLING_ONLY, "--rerun",
                             "--output", tmp_path)
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["args"]["episodes"] == 1 and results["args"]["scenes"] == ["blocks"]  # typed, not strings
    record = results["scenes"]["blocks"]["reacher+collision"]
    for key in ("success_rate", "min_clearance_m", "scene_contact_steps_mean", "self_contact_steps_mean",
                "max_scene_penetration_m", "median_final_position_error_m", "episodes"):
        assert key in record, key
    assert len(record["episodes"]) == 1 and record["min_clearance_m"] > 0  # 0.2 s from the start: far from the blocks
    assert (tmp_path / "clearance.png").stat().st_size > 1000 and (tmp_path / "episodes.rrd").stat().st_size > 1000
    assert printed.index("1 scene(s) x 1 cost set(s)") < printed.index("compiling the closed loop")  # says first


def test_obstacles_moving_target_goes_into_a_block_and_out():
    """--moving-target's path: from A into the first block (no contact-free hand reaches it) and back to A."""
    import numpy as np

    from storm_jax.bench.scenes import MOVING_TARGET, moving_target_path, scene_config
    from storm_jax.world import world_signed_distance

    paths, hidden = moving_target_path(3, 0, 8.0, 0.02)
    assert paths.shape == (3, 401, 3) and hidden.shape == (401,)
    times = np.arange(401) * 0.02
    timeline = MOVING_TARGET
    np.testing.assert_array_equal(hidden, (times >= timeline["inside"]) & (times <= timeline["back"]))
    world = scene_config("blocks").obstacle_world().arrays()
    distance = np.asarray(world_signed_distance(world, paths.reshape(-1, 3).astype(np.float32))).reshape(3, 401)
    assert (distance[:, hidden] < -0.03).all()  # deep inside the block while hidden
    assert (distance[:, times <= timeline["leave"]] > 0.15).all() and (distance[:, -1] > 0.15).all()  # out at A
    np.testing.assert_allclose(paths[:, 0], paths[:, -1])  # back where it started
    assert len({tuple(np.round(p[0], 4)) for p in paths}) == 3  # a different offset per episode


@pytest.mark.slow  # an end-to-end run: the slow tier (.ci/run's third step, pytest -m slow)
def test_track_script_writes_its_table_plot_and_recording(tmp_path):
    """Two paths x two modes at tiny size through one compiled MJX loop: rows, PNG, recording."""
    printed = run_in_process("track.py", "--paths", "circle", "steps", "--modes", "prediction, noise",
               "no prediction, no noise", "--episodes", "1", "--duration", "3.2", "--particles", "16", "--horizon", "6",
               "--iterations", "1", *SAMPLING_ONLY, "--rerun", "--output", str(tmp_path))
    results = json.loads((tmp_path / "results.json").read_text())
    assert [(row["path"], row["mode"]) for row in results["rows"]] == [
        ("circle", "prediction, noise"), ("circle", "no prediction, no noise"),
        ("steps", "prediction, noise"), ("steps", "no prediction, no noise")]
    for row in results["rows"]:
        assert 0 <= row["median_error_cm"] <= row["p95_error_cm"] < 100
    assert "median_reacquire_s" in results["rows"][2]
    assert results["config"]["task"]["costs"][0]["position_weight"] == 1000.0
    assert (tmp_path / "tracking.png").stat().st_size > 1000 and (tmp_path / "episodes.rrd").stat().st_size > 1000
    for path in ("circle", "steps"):  # every run is reported with its time (the first ones with their compile)
        for mode in ("prediction, noise", "no prediction, no noise"):
            assert f"{path}, {mode} (1 episodes): " in printed
    assert "compiling the closed loop, then running circle, prediction, noise (1 episodes) ..." in printed


@pytest.mark.slow  # an end-to-end run: the slow tier (.ci/run's third step, pytest -m slow)
def test_orient_script_writes_its_table_and_plot(tmp_path):
    printed = run_in_process("orient.py", "--episodes", "1", "--dwell", "0.3", "--particles", "16", "--horizon", "6",
               "--iterations", "1", *SAMPLING_ONLY, "--rerun", "--output", str(tmp_path))
    results = json.loads((tmp_path / "results.json").read_text())
    assert [row["costs"] for row in results["rows"]] == [
        "goal orientation", "goal orientation + cone 300", "goal orientation + cone 3000",
        "goal orientation 100 + cone 3000", "goal orientation 250 + cone 3000", "position only",
        "position only + cone 3000"]
    for row in results["rows"]:
        assert 0 <= row["median_quaternion_error_percent"] < 100 and row["waypoints_within_1cm"].endswith("/4")
        assert row["max_cone_violation_deg"] >= 0
    assert (tmp_path / "orientation.png").stat().st_size > 1000 and (tmp_path / "episodes.rrd").stat().st_size > 1000
    assert "compiling the closed loop, then running 1 episodes x 7 settings" in printed


def test_benchmark_takes_another_robot(tmp_path):
    """--robot: the same benchmark on the UR5e (6 joints): its goal sets, its start, its chain."""
    printed = run_in_process("benchmark.py", "--robot", "ur5e", "--sets", "local", "--plants", "kinematic",
                             "--episodes", "2", "--particles", "16", "--horizon", "6", "--iterations", "1", "--duration",
                             "0.2", *SAMPLING_ONLY, "--no-progress", "--output", str(tmp_path))
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["robot"] == "ur5e" and "robot ur5e: 6 joints" in printed
    episodes = results["runs"][0]["episodes"]
    assert len(episodes) == 2 and all(len(episode["goal_configuration"]) == 6 for episode in episodes)
