"""The FR3 description against franky-sim's own MuJoCo model, and the Franka bridge against the
franky-sim server on loopback (started and stopped by a fixture, with a start timeout).

Skipped, with the reason, where franky-sim / franky are not installed (pip install -e ".[dev]"
brings both). The bridge tests use a small controller (64 particles x horizon 16) at 20 Hz; each
runs the arm for at most a few seconds of its loop (a bound on the loop's step count, not on the
test's wall clock).
"""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

import jax
import numpy as np
import pytest

import storm_jax as sj
from storm_jax.bridge import BridgeConfig, BridgeError, FrankaBridge, JointLimits
from storm_jax.robot.kinematics import forward_kinematics, link_pose
from storm_jax.types import JointState

SERVER_START_TIMEOUT_S = 60.0
# A loaded 2-core CI machine (another pytest worker compiling, franky-sim's physics) slows the
# step 2-4x and the simulated arm's clock to ~0.2x of real time: at 50 Hz the step (7 ms idle for
# 100 x 20 on this CPU) then misses most deadlines and nothing is sent for seconds. The tests run
# the loop at 20 Hz with a 64 x 16 controller (4.5 ms idle: ~10x headroom) and a watchdog that
# waits 2 s (the default, 0.1 s, suits a dedicated machine); what they check does not depend on
# the rate.
CONTROL_HZ = 20.0
PATIENT = dict(control_hz=CONTROL_HZ, watchdog_s=2.0)
DOWN = (0.0, 1.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def fr3():
    return sj.load_robot("franka_fr3")


def test_fr3_ships_the_datasheet_limits(fr3):
    chain = fr3.chain
    assert chain.dof == 7 and chain.link_names[chain.end_effector] == "fr3_hand_tcp"
    np.testing.assert_allclose(chain.lower_limits, [-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159],
                               atol=1e-6)
    np.testing.assert_allclose(chain.upper_limits, [2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159],
                               atol=1e-6)
    np.testing.assert_allclose(chain.velocity_limits, [2.62] * 4 + [5.26, 4.18, 5.26], atol=1e-6)
    np.testing.assert_allclose(chain.acceleration_limits, [10.0] * 7)
    np.testing.assert_allclose(chain.jerk_limits, [5000.0] * 7)
    assert fr3.self_collision_net is not None and fr3.collision_model is not None


def test_fr3_kinematics_match_franky_sims_mujoco_model(fr3):
    """Every link frame and the hand, at random in-limit configurations, against MuJoCo's C forward
    kinematics of the model the simulator runs (franky_sim/assets/fr3.xml)."""
    franky_sim = pytest.importorskip("franky_sim", reason="franky-sim is not installed (the [franka-sim] extra)")
    mujoco = pytest.importorskip("mujoco")
    assets = Path(franky_sim.__file__).parent / "assets"
    # the file names its meshes relative to the package, as the simulator reads it: point them home
    text = (assets / "fr3.xml").read_text().replace('meshdir="assets"', f'meshdir="{assets / "meshes"}"')
    model = mujoco.MjModel.from_xml_string(text)
    data = mujoco.MjData(model)
    chain = fr3.chain
    joints = [model.joint(f"fr3_joint{i}").qposadr[0] for i in range(1, 8)]
    rng = np.random.default_rng(30)
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    bodies = {f"fr3_link{i}": f"fr3_link{i}" for i in range(1, 8)} | {"fr3_hand": "hand"}
    fk = jax.jit(lambda q: forward_kinematics(chain, q))
    for q in rng.uniform(lower, upper, size=(20, 7)):
        data.qpos[:] = 0.0
        data.qpos[joints] = q
        mujoco.mj_kinematics(model, data)
        poses = fk(q.astype(np.float32))
        for ours, theirs in bodies.items():
            index = chain.link_index(ours)
            np.testing.assert_allclose(poses.positions[index], data.body(theirs).xpos, atol=2e-5, err_msg=ours)
            np.testing.assert_allclose(poses.rotations[index], data.body(theirs).xmat.reshape(3, 3), atol=2e-5,
                                       err_msg=ours)


def test_limits_reject_what_the_arm_would_refuse(fr3):
    limits = JointLimits.of(fr3, BridgeConfig())
    q = np.asarray(fr3.configuration("ready"), float)
    zero = np.zeros(7)
    assert limits.violations(JointState(q, zero, zero), zero, 0.02) == []
    too_fast = zero.copy()
    too_fast[4] = 5.3
    assert limits.violations(JointState(q, too_fast, zero), zero, 0.02) == ["velocity limit on joints [4]"]
    jump = zero.copy()
    jump[0] = 9.0  # inside the acceleration limit (10); from rest within 1 ms: 9,000 rad/s^3 > 5,000
    assert limits.violations(JointState(q, zero, jump), zero, 0.001) == ["jerk limit on joints [0]"]
    outside = q.copy()
    outside[5] = 0.5
    assert limits.violations(JointState(outside, zero, zero), zero, 0.02) == ["position limit on joints [5]"]
    assert limits.violations(JointState(q * np.nan, zero, zero), zero, 0.02)[-1].startswith("finite")


def test_wrong_host_is_a_clear_error(fr3):
    controller = sj.make_mpc(fr3, sj.MPCConfig(num_particles=16, horizon=5, control_dt=0.02, info="none"))
    # TEST-NET-1 (RFC 5737): routed nowhere, so the connection times out
    bridge = FrankaBridge(controller, fr3, None, BridgeConfig(host="192.0.2.1", connect_timeout_s=1.0))
    with pytest.raises(BridgeError, match="no Franka control interface at 192.0.2.1"):
        bridge.start()


def test_import_storm_jax_does_not_import_franky():
    code = "import sys, storm_jax, storm_jax.bridge; print(sorted(m for m in sys.modules if m.startswith('franky')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


# ---- against the server ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def server():
    pytest.importorskip("franky", reason="franky is not installed (the [franka] extra)")
    executable = Path(sys.executable).parent / "franky-sim"
    if not executable.exists():
        pytest.skip("franky-sim is not installed (the [franka-sim] extra)")
    process = subprocess.Popen([str(executable), "-s", "mujoco"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, bufsize=1)
    found = {}

    def read():
        for line in process.stdout:
            if "Connect to the server using '" in line and "host" not in found:
                found["host"] = line.split("'")[1]
                ready.set()

    ready = threading.Event()
    threading.Thread(target=read, daemon=True).start()
    if not ready.wait(SERVER_START_TIMEOUT_S):
        process.kill()
        pytest.fail(f"franky-sim did not start within {SERVER_START_TIMEOUT_S} s")
    yield found["host"]
    process.terminate()
    try:
        process.wait(10)
    except subprocess.TimeoutExpired:
        process.kill()


@pytest.mark.slow  # the docs page's example end to end against the server: the slow tier
def test_the_docs_example_runs(server):
    """docs/franka.md's block against the server (before the shared connection below exists: the
    server serves one client at a time)."""
    import gc
    import re

    text = (ROOT / "docs" / "franka.md").read_text()
    block = re.search(r"^```python\n(.*?)^```", text, re.S | re.M)
    assert block is not None, "docs/franka.md lost its example"
    code = block.group(1).replace('"127.0.0.1"', repr(server))
    # the tests' rate and watchdog (PATIENT: a loaded CI machine), not the page's 50 Hz and 0.1 s
    assert "control_hz=50)" in code, "docs/franka.md's BridgeConfig line changed: update this test"
    code = code.replace("control_hz=50)", f"control_hz={CONTROL_HZ}, watchdog_s={PATIENT['watchdog_s']})")
    namespace = {}
    try:
        exec(compile(code, "docs/franka.md", "exec"), namespace)
        stats = namespace["bridge"].statistics()
        assert stats["status"] == "stopped" and stats["stopped_cleanly"] and stats["goal_updates"] == 1, stats
    finally:
        namespace.clear()
        gc.collect()  # drops the block's connection (also on a failure: the later tests connect)


@pytest.fixture(scope="module")
def arm(server):
    """One connection for every test: the server serves one client at a time."""
    from storm_jax.bridge.franka import connect_arm

    return connect_arm(BridgeConfig(host=server))


@pytest.fixture(scope="module")
def controller(fr3):
    return sj.make_mpc(fr3, sj.MPCConfig(num_particles=64, horizon=16, control_dt=1.0 / CONTROL_HZ, info="none"))


def tcp_of(robot, q) -> np.ndarray:
    return np.asarray(link_pose(robot.chain, np.asarray(q, np.float32))[0])


def distance(robot, bridge: FrankaBridge, target) -> float:
    """[m] from the tool-centre point at the loop's last measurement to `target`."""
    seen = bridge.last_measurement
    q = bridge.measured_state().joint_positions if seen is None else seen.joint_positions
    return float(np.linalg.norm(tcp_of(robot, q) - target))


def run_until(bridge: FrankaBridge, done, max_steps: int) -> None:
    """Lets the loop run until done() or max_steps periods have gone by (or the loop ended)."""
    while bridge.running and bridge.statistics()["steps"] < max_steps and not done():
        bridge.wait(0.05)


def near_goal(robot, bridge, offset):
    q = bridge.measured_state().joint_positions
    target = tcp_of(robot, q) + np.asarray(offset)
    return target, sj.make_goal(robot, target, DOWN, posture_near=q)


def at_rest(bridge: FrankaBridge, polls: int = 100) -> bool:
    """The commanded motion has stopped and the measured joints settle below 0.1 rad/s (polled at
    most `polls` times: the simulated servo lags the command). Not tighter: the simulator's joint 7
    chatters at +-0.077 rad/s when idle (its friction loss against a light link)."""
    for _ in range(polls):
        if float(np.abs(bridge.measured_state().joint_velocities).max()) < 0.1:
            return float(np.abs(np.asarray(bridge.connect().state.dq_d)).max()) < 1e-3
        bridge.wait(0.05)
    return False


def franka_experiment():
    """experiments/franka.py as a module (its imports are light: jax and storm_jax load in run())."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("franka_experiment", ROOT / "experiments" / "franka.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_goal_is_reached(server, arm, fr3, controller, tmp_path):
    """... and the run's rerun recording (experiments/franka.py --rerun) is written from it."""
    experiment = franka_experiment()
    recorder = experiment.PeriodRecorder()
    bridge = FrankaBridge(controller, fr3, None, BridgeConfig(host=server, **PATIENT), on_period=recorder, arm=arm)
    target, goal = near_goal(fr3, bridge, (0.0, 0.08, -0.05))
    bridge.set_goal(goal)
    recorder.goal(target)
    with bridge:
        bridge.start()
        error = lambda: distance(fr3, bridge, target)  # noqa: E731
        run_until(bridge, lambda: error() < 0.015, max_steps=400)
        assert error() < 0.015, bridge.statistics()
    stats = bridge.statistics()
    assert stats["status"] == "stopped" and stats["stopped_cleanly"] and stats["reflexes"] == 0
    assert stats["sent"] > 0 and stats["limit_rejections"] == 0
    assert len(recorder.times) == stats["steps"]  # one sample a step
    pytest.importorskip("rerun", reason="rerun-sdk is not installed (the [experiments] extra)")
    path = experiment.record_run(tmp_path / "run.rrd", fr3, controller.setup, recorder, bridge.latencies())
    assert path.stat().st_size > 10_000


def test_a_stalled_step_triggers_the_watchdog(server, arm, fr3, controller):
    stall, sent_before = threading.Event(), []

    def on_period(bridge):
        sent = bridge.statistics()["sent"]
        if not sent_before and sent >= 10:  # counted in commands sent: a loaded machine misses some periods
            sent_before.append(sent)
            stall.wait(2.5 * bridge.config.watchdog_s)  # the loop hangs past the watchdog

    bridge = FrankaBridge(controller, fr3, None, BridgeConfig(host=server, **PATIENT), on_period=on_period, arm=arm)
    _, goal = near_goal(fr3, bridge, (0.0, -0.1, 0.0))
    bridge.set_goal(goal)
    bridge.start()
    bridge.wait(30.0)
    stats = bridge.statistics()
    assert stats["status"] == "watchdog" and stats["watchdog_stops"] == 1
    # nothing was sent after the stall: the loop found the arm stopped and ended
    assert sent_before[0] > 0 and stats["sent"] == sent_before[0] and stats["stopped_cleanly"]
    bridge.close()
    assert not bridge.connect().has_errors
    assert at_rest(bridge), (np.asarray(bridge.measured_state().joint_velocities), np.asarray(arm.state.dq_d))


def test_an_exception_in_the_loop_stops_the_arm(server, arm, fr3, controller):
    def on_period(bridge):
        if bridge.statistics()["steps"] == 10:
            raise RuntimeError("a perception thread died")

    bridge = FrankaBridge(controller, fr3, None, BridgeConfig(host=server, **PATIENT), on_period=on_period, arm=arm)
    _, goal = near_goal(fr3, bridge, (0.0, 0.1, 0.0))
    bridge.set_goal(goal)
    bridge.start()
    bridge.wait(30.0)
    assert bridge.status == "error" and isinstance(bridge.error, RuntimeError)
    with pytest.raises(BridgeError, match="a perception thread died"):
        bridge.close()
    assert bridge.statistics()["stopped_cleanly"] and at_rest(bridge)


def test_a_goal_set_from_another_thread_takes_effect(server, arm, fr3, controller):
    bridge = FrankaBridge(controller, fr3, None, BridgeConfig(host=server, **PATIENT), arm=arm)
    q = bridge.measured_state().joint_positions
    start = tcp_of(fr3, q)
    bridge.set_goal(sj.make_goal(fr3, start, DOWN, posture_near=q))  # hold where it is
    target, goal = near_goal(fr3, bridge, (0.0, 0.0, -0.08))
    with bridge:
        bridge.start()
        run_until(bridge, lambda: False, max_steps=8)
        held = distance(fr3, bridge, target)
        setter = threading.Thread(target=bridge.set_goal, args=(goal,))
        setter.start()
        setter.join()
        error = lambda: distance(fr3, bridge, target)  # noqa: E731
        run_until(bridge, lambda: error() < 0.02, max_steps=400)
        assert bridge.statistics()["goal_updates"] == 1
        assert held > 0.07 and error() < 0.02


# franky-sim simulates no error state: its robot state's error flags are constants (always clear),
# its automatic error recovery always succeeds, and its move replies are never "aborted by reflex".
# What it does do is run franky's own (client-side, as on hardware) trajectory generator, which
# aborts the motion when a target is beyond the arm's limits: lowering the arm's dynamics factor
# under a running bridge (its checks still at the old limits) makes the arm refuse the next
# waypoint, the closest real error the simulated arm raises. The bridge recovers from it as from a
# reflex (recover_from_errors, the controller restarted from the measured joints).


def lower_the_arm_limits_at(step: int, restore_after_reflexes: int | None):
    """on_period: at `step` the arm's dynamics factor drops to 0.02 (its trajectory generator then
    refuses the bridge's waypoints); restored to 1 once the bridge has counted
    `restore_after_reflexes` reflexes (None: never)."""

    def on_period(bridge):
        stats = bridge.statistics()
        if stats["steps"] == step:
            bridge.connect().relative_dynamics_factor = 0.02
        elif restore_after_reflexes is not None and stats["reflexes"] >= restore_after_reflexes:
            bridge.connect().relative_dynamics_factor = 1.0

    return on_period


def recording_init(controller):
    """The controller with its init recording the states it starts from."""
    states = []

    def init(state, *args, **kwargs):
        states.append(state)
        return controller.init(state, *args, **kwargs)

    return controller._replace(init=init), states


def test_an_aborted_motion_is_recovered_and_the_goal_reached(server, arm, fr3, controller):
    spied, starts = recording_init(controller)
    # position waypoints: the motion franky's generator refuses when the dynamics factor drops
    # (the one real error franky-sim gives); velocity targets are never refused
    bridge = FrankaBridge(spied, fr3, None, BridgeConfig(host=server, command="position", **PATIENT),
                          on_period=lower_the_arm_limits_at(10, restore_after_reflexes=1), arm=arm)
    target, goal = near_goal(fr3, bridge, (0.0, -0.08, -0.05))
    bridge.set_goal(goal)
    try:
        with bridge:
            bridge.start()
            error = lambda: distance(fr3, bridge, target)  # noqa: E731
            run_until(bridge, lambda: bridge.statistics()["reflexes"] > 0 and error() < 0.015, max_steps=400)
            stats = bridge.statistics()
            assert stats["reflexes"] == 1 and stats["recoveries"] == 1, stats
            assert error() < 0.015 and stats["status"] == "running", stats
    finally:
        arm.relative_dynamics_factor = 1.0
    stats = bridge.statistics()
    assert stats["status"] == "stopped" and stats["stopped_cleanly"] and stats["limit_rejections"] == 0
    reflex = stats["last_reflex"]
    assert reflex["step"] > 10 and "Motion planner failed" in reflex["error"]
    # restarted where the arm was then: the measured joints, not the start nor the plan
    assert len(starts) == 2
    restarted = np.asarray(starts[1].joint_positions)
    np.testing.assert_allclose(restarted, reflex["joint_positions"], atol=1e-6)
    assert np.linalg.norm(restarted - np.asarray(starts[0].joint_positions)) > 1e-3


def test_recovery_gives_up_after_max_recoveries(server, arm, fr3, controller):
    bridge = FrankaBridge(controller, fr3, None, BridgeConfig(host=server, command="position", max_recoveries=2,
                                                              **PATIENT),
                          on_period=lower_the_arm_limits_at(10, restore_after_reflexes=None), arm=arm)
    _, goal = near_goal(fr3, bridge, (0.0, 0.08, -0.05))
    bridge.set_goal(goal)
    try:
        bridge.start()
        bridge.wait(30.0)
        stats = bridge.statistics()
        assert stats["status"] == "recovery_failed" and stats["reflexes"] == 3 and stats["recoveries"] == 2, stats
        with pytest.raises(BridgeError, match="Motion planner failed"):
            bridge.close()
    finally:
        arm.relative_dynamics_factor = 1.0
        bridge.close(raise_error=False)
    assert bridge.statistics()["stopped_cleanly"] and at_rest(bridge)


@pytest.mark.slow
def test_the_arm_as_a_plant_in_the_jitted_closed_loop(server, arm, fr3, controller):
    """FrankaPlant in make_closed_loop: the arm moves to the start, then the loop runs 40 periods
    against the server and the tool-centre point closes on the goal."""
    from storm_jax import sim
    from storm_jax.bridge.plant import FrankaPlant

    plant = FrankaPlant(fr3, BridgeConfig(host=server, control_hz=CONTROL_HZ), arm=arm)
    try:
        start = np.asarray(fr3.configuration("ready"), np.float32)
        target = tcp_of(fr3, start) + np.array([0.0, 0.06, -0.04])
        goal = sj.make_goal(fr3, target, DOWN, posture_near=start)
        loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=40))
        log = loop.run(start[None], [goal], 0)
        final = float(np.linalg.norm(tcp_of(fr3, np.asarray(log.joint_positions)[0, -1]) - target))
        assert final < 0.5 * float(np.linalg.norm(tcp_of(fr3, start) - target))
    finally:
        plant.close()
