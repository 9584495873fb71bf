"""The controller on a Franka arm in real time: four goals, then a moving target, through franky.

    python experiments/franka.py                          # starts franky-sim (MuJoCo FR3) on loopback itself
    python experiments/franka.py --host 172.16.0.2        # a robot (or a server) that already runs
    python experiments/franka.py --hz 100 --command position --particles 200

The arm first moves to the FR3's "ready" configuration (franky's own joint motion), then the bridge
(storm_jax.bridge.FrankaBridge) runs the MPC at --hz: each of four goals for --goal-time seconds
(goal poses with the flange pointing down, their IK posture near the arm's joints), then a target
moving on a vertical circle (radius 0.1 m, 10 s a turn) for --track-time seconds (goals set from this thread at 10 Hz while
the loop runs; its start is reached first, unscored), then a smooth stop. Writes DIR/results.json (--output, default runs/franka/):
control_hz, steps, deadline_misses, step_ms {p50, p90, p99, max}, the per-stage latencies, per goal
{reached, t_reach_s, final_position_error_m}, tracking_error_m {median, p90}, reflexes,
stopped_cleanly, and the configuration. --measurement FILE also writes the numbers there (the
docs' loop statistics: experiments/measurements/). A goal counts as reached when the tool-centre
point comes within --reach-tolerance of it. --rerun FILE.rrd also writes a rerun recording
(`record_run`, after the arm has stopped): the measured arm and tool-centre path, the commands
sent, the plan of each period, the goals, the distance to the goal and the loop's latencies.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

GOAL_POSITIONS = ((0.45, 0.2, 0.45), (0.45, -0.2, 0.45), (0.55, 0.0, 0.3), (0.35, 0.1, 0.6))
DOWN = (0.0, 1.0, 0.0, 0.0)  # flange z pointing down (w, x, y, z)
# this thread samples the arm (and sets the moving target) at 10 Hz: it shares the CPU with the loop
SAMPLE_S = 0.1
TRACK_CENTRE, TRACK_RADIUS, TRACK_HZ = (0.45, 0.0, 0.45), 0.1, 0.1  # [m], [m], revolutions per second


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--host", help="the robot's address (default: start franky-sim on loopback)")
    parser.add_argument("--hz", type=float, default=50.0, help="control rate")
    parser.add_argument("--command", choices=("position", "velocity"), default="velocity",
                        help="velocity targets (default: they track best, docs/franka.md) or position waypoints")
    # sized for 50 Hz on 2 shared CPU cores next to the simulator (the step's p99 must stay under 20 ms)
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--feedback-position", type=float, default=None,
                        help="MPCConfig.feedback_position (default: MPCConfig's)")
    parser.add_argument("--goal-time", type=float, default=10.0, help="seconds per goal")
    # longer than the library default (0.1 s): on 2 shared cores a step now and then takes a few 100 ms
    parser.add_argument("--watchdog", type=float, default=0.5,
                        help="seconds without a command before the smooth stop (BridgeConfig.watchdog_s)")
    parser.add_argument("--track-time", type=float, default=10.0, help="seconds of tracking")
    parser.add_argument("--reach-tolerance", type=float, default=0.01, help="[m]")
    parser.add_argument("--server-timeout", type=float, default=60.0, help="seconds for franky-sim to start")
    parser.add_argument("--output", type=Path, default=Path("runs/franka"))
    parser.add_argument("--measurement", type=Path, help="also write the numbers to this JSON file")
    parser.add_argument("--rerun", type=Path, metavar="FILE.rrd", help="also write a rerun recording of the run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--verbose", action="store_true", help="print the tracking samples")
    args = parser.parse_args(argv)
    if args.hz <= 0 or args.goal_time <= 0 or args.track_time < 0:
        parser.error("--hz and --goal-time must be > 0, --track-time >= 0")
    return args


def start_server(timeout_s: float) -> tuple[subprocess.Popen, str]:
    """franky-sim (MuJoCo, headless) on a loopback address it picks; (process, address)."""
    executable = shutil.which("franky-sim") or str(Path(sys.executable).parent / "franky-sim")
    if not Path(executable).exists():
        raise SystemExit("franky-sim is not installed: pip install 'storm_jax[franka-sim]' (or pass --host)")
    server = subprocess.Popen([executable, "-s", "mujoco"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, bufsize=1)
    deadline = time.monotonic() + timeout_s
    lines = []
    while time.monotonic() < deadline:
        line = server.stdout.readline()
        if not line:
            break
        lines.append(line)
        if "Connect to the server using '" in line:
            return server, line.split("'")[1]
    server.kill()
    raise SystemExit("franky-sim did not start within the timeout:\n" + "".join(lines))


def percentiles(values, names=(("median", 50), ("p90", 90))) -> dict:
    import numpy as np

    values = np.asarray(values, float)
    return {name: (float(np.percentile(values, q)) if values.size else None) for name, q in names}


class PeriodRecorder:
    """The bridge's on_period callback behind --rerun: each period the time, the joints just
    measured, the command sent last and the controller's mean controls (references only: nothing is
    computed on the loop's clock). `goals` [(time, position [3])] is filled by whoever sets goals."""

    def __init__(self):
        self.times, self.measured, self.commands, self.plans, self.goals = [], [], [], [], []

    def __call__(self, bridge) -> None:
        self.times.append(time.monotonic())
        self.measured.append(bridge.last_measurement)
        self.commands.append(bridge.last_command)
        self.plans.append(bridge.planned_controls)

    def goal(self, position) -> None:
        self.goals.append((time.monotonic(), [float(x) for x in position]))


def record_run(path: Path, robot, setup, recorder: PeriodRecorder, latencies: dict) -> Path:
    """Writes the rerun recording of a bridge run (rerun is imported here only). On the timeline
    "time" [s]: `arm/links` (the measured link origins), `arm/tcp`, `arm/commanded_tcp` (where the
    command sent last puts the tool-centre point), `plan/tcp` (the period's mean controls rolled out
    from the measured joints), `goal`, `error/tcp_to_goal_m`; static `tcp_path` and
    `commanded_path`; `latency/<stage>_ms` on the timelines "step" (read, step), "command" (send,
    cycle) and "period" (period). setup: the controller's MPCSetup (controller.setup)."""
    try:
        import rerun as rr
    except ImportError as missing:
        raise ImportError("--rerun needs rerun-sdk: pip install 'storm_jax[experiments]'") from missing
    import jax
    import jax.numpy as jnp
    import numpy as np

    from storm_jax.controller import rollout
    from storm_jax.robot.kinematics import forward_kinematics
    from storm_jax.types import JointState

    if not recorder.times:
        raise ValueError("the recorder saw no period: nothing to record")
    chain, ee = robot.chain, robot.chain.end_effector
    q = np.stack([np.asarray(m.joint_positions, np.float32) for m in recorder.measured])  # [n, dof]
    qd = np.stack([np.asarray(m.joint_velocities, np.float32) for m in recorder.measured])
    sent = np.array([c is not None for c in recorder.commands])
    commanded = np.stack([np.asarray(c.joint_positions if c is not None else m.joint_positions, np.float32)
                          for c, m in zip(recorder.commands, recorder.measured)])
    links_of = jax.jit(jax.vmap(lambda x: forward_kinematics(chain, x).positions))
    links, commanded_links = np.asarray(links_of(q)), np.asarray(links_of(commanded))  # [n, links, 3]
    planned = jax.jit(jax.vmap(lambda x, v, u: rollout(setup, JointState(x, v, jnp.zeros_like(x)), u).ee_positions))
    plan_tcp = np.asarray(planned(q, qd, jnp.stack(recorder.plans)))  # [n, horizon, 3]
    times = np.asarray(recorder.times) - recorder.times[0]
    goal_times = np.asarray([t for t, _ in recorder.goals]) - recorder.times[0]
    goal_positions = np.asarray([g for _, g in recorder.goals], float).reshape(-1, 3)
    # the goal in force at each period (NaN before the first one was recorded)
    current = np.searchsorted(goal_times, times, side="right") - 1
    error = np.where(current >= 0, np.linalg.norm(links[:, ee] - goal_positions[np.maximum(current, 0)], axis=-1)
                     if len(goal_positions) else np.nan, np.nan)

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recording = rr.RecordingStream("storm_jax_franka")
    recording.save(str(path))
    recording.log("tcp_path", rr.LineStrips3D([links[:, ee]], colors=[20, 20, 20]), static=True)
    if sent.any():
        recording.log("commanded_path", rr.LineStrips3D([commanded_links[sent, ee]], colors=[40, 120, 255]),
                      static=True)
    for index, t in enumerate(times):
        recording.set_time("time", duration=float(t))
        recording.log("arm/links", rr.LineStrips3D([links[index]], colors=[150, 150, 160]))
        recording.log("arm/tcp", rr.Points3D(links[index, ee][None], radii=0.01, colors=[20, 20, 20]))
        if sent[index]:
            recording.log("arm/commanded_tcp", rr.Points3D(commanded_links[index, ee][None], radii=0.008,
                                                           colors=[40, 120, 255]))
        recording.log("plan/tcp", rr.LineStrips3D([plan_tcp[index]], colors=[60, 200, 60]))
        if np.isfinite(error[index]):
            recording.log("error/tcp_to_goal_m", rr.Scalars([float(error[index])]))
    for t, position in zip(goal_times, goal_positions):
        recording.set_time("time", duration=float(max(t, 0.0)))
        recording.log("goal", rr.Points3D(position[None], radii=0.015, colors=[230, 60, 60]))
    timelines = {"read": "step", "step": "step", "send": "command", "cycle": "command", "period": "period"}
    for stage, values in latencies.items():
        for index, value in enumerate(values):
            recording.set_time(timelines.get(stage, stage), sequence=index)
            recording.log(f"latency/{stage}_ms", rr.Scalars([float(value)]))
    recording.flush()
    return path


def main(argv=None) -> int:
    args = parse_args(argv)
    server, host = (None, args.host) if args.host else start_server(args.server_timeout)
    try:
        return run(args, host)
    finally:
        if server is not None:
            server.terminate()
            try:
                server.wait(10)
            except subprocess.TimeoutExpired:
                server.kill()


def run(args, host: str) -> int:
    import jax
    import numpy as np

    import storm_jax as sj
    from storm_jax.bridge import BridgeConfig, FrankaBridge, connect_arm, within_arm_limits
    from storm_jax.bridge.franka import import_franky
    from storm_jax.robot.kinematics import link_pose

    config = BridgeConfig(host=host, control_hz=args.hz, command=args.command, watchdog_s=args.watchdog)
    arm = connect_arm(config)
    # the controller plans inside what the arm's trajectory generator accepts
    robot = within_arm_limits(sj.load_robot("franka_fr3"), arm, config)
    extra = {} if args.feedback_position is None else {"feedback_position": args.feedback_position}
    controller = sj.make_mpc(robot, sj.MPCConfig(num_particles=args.particles, horizon=args.horizon,
                                                 control_dt=config.period, info="none", **extra), sj.ReachTask())
    tcp_position = jax.jit(lambda q: link_pose(robot.chain, q)[0])

    def tcp():
        """The tool-centre point [3] at the loop's last measurement (the arm's start before one)."""
        measured = bridge.last_measurement
        return np.asarray(tcp_position(ready if measured is None else measured.joint_positions))

    goal_for = lambda position, near: sj.make_goal(robot, position, DOWN, posture_near=near)  # noqa: E731

    recorder = PeriodRecorder() if args.rerun else None
    bridge = FrankaBridge(controller, robot, None, config, key=jax.random.key(args.seed), on_period=recorder, arm=arm)

    def set_goal(goal, position):
        bridge.set_goal(goal)
        if recorder is not None:
            recorder.goal(position)

    bridge.connect()

    franky = import_franky()
    arm.move(franky.JointMotion(franky.JointState(np.asarray(robot.configuration("ready"), float))))
    ready = np.asarray(bridge.measured_state().joint_positions, np.float32)
    goals = [goal_for(position, ready) for position in GOAL_POSITIONS]
    set_goal(goals[0], GOAL_POSITIONS[0])
    print(f"connected to {host}; compiling the step ({args.particles} particles x {args.horizon})", flush=True)
    started = time.monotonic()
    results_goals = []
    tracking_errors = []
    with bridge:
        bridge.start()
        print(f"started in {time.monotonic() - started:.1f} s", flush=True)
        for index, (position, goal) in enumerate(zip(GOAL_POSITIONS, goals)):
            if index:
                set_goal(goal, position)
            begin, t_reach, error = time.monotonic(), None, math.inf
            while time.monotonic() - begin < args.goal_time and bridge.running:
                bridge.wait(SAMPLE_S)
                error = float(np.linalg.norm(tcp() - np.asarray(position)))
                if t_reach is None and error < args.reach_tolerance:
                    t_reach = time.monotonic() - begin
            results_goals.append({"position": list(position), "reached": t_reach is not None, "t_reach_s": t_reach,
                                  "final_position_error_m": error})
            print(f"goal {index}: reached {t_reach is not None}, t_reach {t_reach}, final error {error * 1e3:.1f} mm",
                  flush=True)
        # the moving target: first its start is reached (not scored, with its IK posture); the
        # targets on the circle carry no posture (posture_weight 0): the reaching task's tracked
        # posture follows them (ReachTask.tracked_posture_steps), no IK solve per target
        circle = lambda t: np.asarray(TRACK_CENTRE) + TRACK_RADIUS * np.array(  # noqa: E731
            [0.0, math.sin(2 * math.pi * TRACK_HZ * t), 1 - math.cos(2 * math.pi * TRACK_HZ * t)])
        first = goal_for(circle(0.0), np.asarray(bridge.last_measurement.joint_positions))
        set_goal(first, circle(0.0))
        begin = time.monotonic()
        while time.monotonic() - begin < args.goal_time and bridge.running:
            bridge.wait(SAMPLE_S)
            if np.linalg.norm(tcp() - circle(0.0)) < args.reach_tolerance:
                break
        begin = time.monotonic()
        while time.monotonic() - begin < args.track_time and bridge.running:
            target = circle(time.monotonic() - begin)
            set_goal(sj.make_goal(robot, target, DOWN), target)
            bridge.wait(SAMPLE_S)
            tracking_errors.append(float(np.linalg.norm(tcp() - circle(time.monotonic() - begin))))
            if args.verbose:
                print(f"track t {time.monotonic() - begin:.1f} s: tcp {np.round(tcp(), 3)}, target {np.round(target, 3)}")
    statistics = bridge.statistics()
    step = statistics["latency"]["step"]
    results = {
        "host": host,
        "robot": robot.name,
        "control_hz": args.hz,
        "command": args.command,
        "steps": statistics["steps"],
        "sent": statistics["sent"],
        "deadline_misses": statistics["deadline_misses"],
        "skipped_periods": statistics["skipped_periods"],
        "step_ms": {"p50": step["p50_ms"], "p90": step["p90_ms"], "p99": step["p99_ms"], "max": step["max_ms"]},
        "latency": statistics["latency"],
        "goals": results_goals,
        "tracking_error_m": percentiles(tracking_errors),
        "reflexes": statistics["reflexes"],
        "robot_time_rate": statistics["robot_time_rate"],
        "watchdog_stops": statistics["watchdog_stops"],
        "limit_rejections": statistics["limit_rejections"],
        "stopped_cleanly": statistics["stopped_cleanly"],
        "status": statistics["status"],
        "error": statistics["error"],
        "config": {"particles": args.particles, "horizon": args.horizon, "feedback_position": args.feedback_position, "goal_time_s": args.goal_time,
                   "track_time_s": args.track_time, "watchdog_s": args.watchdog, "reach_tolerance_m": args.reach_tolerance, "seed": args.seed,
                   "track": {"centre": TRACK_CENTRE, "radius_m": TRACK_RADIUS, "hz": TRACK_HZ}},
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "jax_devices": [str(d) for d in jax.devices()]},
    }
    args.output.mkdir(parents=True, exist_ok=True)
    text = json.dumps(results, indent=1) + "\n"
    (args.output / "results.json").write_text(text)
    if args.measurement is not None:
        args.measurement.parent.mkdir(parents=True, exist_ok=True)
        args.measurement.write_text(text)
    if recorder is not None:
        print(f"wrote {record_run(args.rerun, robot, controller.setup, recorder, bridge.latencies())}")
    print(f"steps {results['steps']}, deadline misses {results['deadline_misses']}, step p50/p99/max "
          f"{step['p50_ms']:.1f}/{step['p99_ms']:.1f}/{step['max_ms']:.1f} ms, tracking median "
          f"{results['tracking_error_m']['median']}, reflexes {results['reflexes']}, stopped cleanly "
          f"{results['stopped_cleanly']}; wrote {args.output / 'results.json'}")
    return 0 if all(g["reached"] for g in results_goals) and statistics["error"] is None else 1


if __name__ == "__main__":
    sys.exit(main())
