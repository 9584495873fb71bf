"""A real-time loop between the controller and a Franka arm (FR3 / Panda) through franky.

    robot = storm_jax.load_robot("franka_fr3")
    controller = storm_jax.make_mpc(robot, MPCConfig(control_dt=1 / 50, info="none"), ReachTask())
    with FrankaBridge(controller, robot, goal, BridgeConfig(host="172.16.0.2")) as bridge:
        bridge.start()                              # connects, compiles, starts the loop thread
        bridge.set_goal(new_goal)                   # from any thread (a short lock)
        print(bridge.statistics())                  # while it runs
    # leaving the block (or close(), an exception, Ctrl-C in wait()) brings the arm to a smooth stop

The loop thread, every period of a monotonic clock: read the measured joints; apply a pending goal;
run the user's `on_period` callback; one compiled controller step; check the command against the
arm's limits; send it through franky's asynchronous motion API (a joint waypoint reached at the
period's end, or a joint velocity). A step that ends after its period's deadline sends nothing
(its command was planned for a time already past): the miss is counted, the plan is shifted by the
periods that went by, and the loop continues at the next tick. A watchdog thread brings the arm to
a smooth stop (franky's stop motion, under the arm's own limits) when no command has gone out for
`watchdog_s`; the loop then ends. A reflex (the arm's own collision or limit errors) or a motion
the arm aborted (`aborted_motion`) is counted, cleared with `recover_from_errors` and the
controller restarted from the measured state.

franky is imported when a bridge connects, never by `import storm_jax`.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import threading
import time
from typing import Callable

import jax
import numpy as np

from storm_jax.controller import Controller, make_state
from storm_jax.controller import shift as shift_plan
from storm_jax.robot.robot import Robot
from storm_jax.types import JointState

FRANKA_COMMAND_PORT = 1337  # libfranka's command connection (TCP)
# edges [ms] of the latency histogram's bins (the last bin holds everything above 50 ms)
HISTOGRAM_EDGES_MS = (0.0, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0)
COMMAND_FORMS = ("position", "velocity")


class BridgeError(RuntimeError):
    """The bridge cannot connect, or the loop ended on an error (the original is its __cause__)."""


class LimitViolation(BridgeError):
    """A command outside the arm's limits: never sent; the loop stops the arm."""


@dataclasses.dataclass(frozen=True)
class BridgeConfig:
    """How the bridge drives the arm (static).

    host: the robot's (or franky-sim's) address. control_hz: the loop rate; the controller's
        MPCConfig.control_dt must be its period. command: "velocity" (default: it tracks best,
        docs/franka.md) sends the planned joint velocity (JointVelocityMotion held for
        `watchdog_s`), "position" the planned joint state as a waypoint reached at the period's
        end (JointWaypointMotion with a minimum time).
    watchdog_s: no command sent for this long -> smooth stop and the loop ends.
    connect_timeout_s: how long the address may take to answer before a clear error.
    dynamics_factor: franky's relative dynamics factor (0, 1]: the share of the arm's velocity,
        acceleration and jerk limits its own trajectory generator may use.
    limit_scale: the commands are checked against this share of the robot description's velocity,
        acceleration and jerk limits; position_margin [rad]: against the position limits pulled
        in by this much.
    max_recoveries: reflexes recovered before the loop gives up and stops.
    realtime: franky's RealtimeConfig.Enforce (a real-time kernel); False: Ignore (simulator, laptop).
    stop_timeout_s: how long close() waits for the arm to come to rest.
    """

    host: str = "127.0.0.1"
    control_hz: float = 50.0
    command: str = "velocity"
    watchdog_s: float = 0.1
    connect_timeout_s: float = 3.0
    dynamics_factor: float = 1.0
    limit_scale: float = 1.0
    position_margin: float = 0.01
    max_recoveries: int = 3
    realtime: bool = False
    stop_timeout_s: float = 5.0

    def __post_init__(self):
        if not 1.0 <= self.control_hz <= 1000.0:
            raise ValueError(f"control_hz must be in [1, 1000], got {self.control_hz}")
        if self.command not in COMMAND_FORMS:
            raise ValueError(f"command must be one of {COMMAND_FORMS}, got {self.command!r}")
        if not self.watchdog_s > 1.0 / self.control_hz:
            raise ValueError(f"watchdog_s ({self.watchdog_s}) must exceed one period (1 / control_hz)")
        if not 0.0 < self.dynamics_factor <= 1.0 or not 0.0 < self.limit_scale <= 1.0:
            raise ValueError("dynamics_factor and limit_scale must be in (0, 1]")
        if self.connect_timeout_s <= 0 or self.stop_timeout_s <= 0 or self.position_margin < 0:
            raise ValueError("connect_timeout_s and stop_timeout_s must be > 0, position_margin >= 0")

    @property
    def period(self) -> float:
        return 1.0 / self.control_hz


@dataclasses.dataclass(frozen=True)
class JointLimits:
    """Per-joint limits a command is checked against (each [dof]): positions [rad], velocity
    [rad/s], acceleration [rad/s^2], jerk [rad/s^3]."""

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray

    @classmethod
    def of(cls, robot: Robot, config: BridgeConfig, arm=None) -> "JointLimits":
        """The robot description's limits, lowered to what the connected arm's trajectory generator
        accepts (`arm_limits`) when `arm` is given."""
        chain = robot.chain
        limits = [np.asarray(x, float) for x in (chain.velocity_limits, chain.acceleration_limits, chain.jerk_limits)]
        if arm is not None:
            limits = [np.minimum(ours, theirs) for ours, theirs in zip(limits, arm_limits(arm, config))]
        if not all(np.isfinite(x).all() for x in limits):
            raise ValueError(f"robot {robot.name!r} lacks finite velocity / acceleration / jerk limits (URDF and "
                             "robot.json): the bridge checks every command against them")
        scale = config.limit_scale
        return cls(np.asarray(chain.lower_limits, float) + config.position_margin,
                   np.asarray(chain.upper_limits, float) - config.position_margin,
                   *(scale * x for x in limits))

    def violations(self, command: JointState, previous_acceleration: np.ndarray, dt: float) -> list[str]:
        """What is wrong with `command` (numpy [dof] each): an empty list when it may be sent."""
        q, qd, qdd = (np.asarray(x, float) for x in command)
        jerk = (qdd - previous_acceleration) / dt
        found = []
        for name, bad in (("position", (q < self.lower) | (q > self.upper)),
                          ("velocity", np.abs(qd) > self.velocity),
                          ("acceleration", np.abs(qdd) > self.acceleration),
                          ("jerk", np.abs(jerk) > self.jerk),
                          ("finite", ~(np.isfinite(q) & np.isfinite(qd) & np.isfinite(qdd)))):
            if bad.any():
                found.append(f"{name} limit on joints {np.flatnonzero(bad).tolist()}")
        return found


class LatencyLog:
    """Durations [s] of one stage of the loop (read / step / send / period), all kept (8 bytes a
    period: an hour at 125 Hz is 3.6 MB) and summarised on request."""

    def __init__(self):
        self._values: list[float] = []

    def add(self, seconds: float) -> None:
        self._values.append(seconds)  # list.append is atomic under the GIL: readers may summarise

    def milliseconds(self) -> np.ndarray:
        """Every duration so far [ms], in the order they came [count]."""
        return np.asarray(self._values[:], float) * 1e3

    def summary(self) -> dict:
        """{count, p50_ms, p90_ms, p99_ms, max_ms, histogram: {edges_ms, counts}}."""
        values = self.milliseconds()
        counts = np.histogram(values, bins=np.append(HISTOGRAM_EDGES_MS, np.inf))[0] if values.size else \
            np.zeros(len(HISTOGRAM_EDGES_MS), int)
        out = {"count": int(values.size)}
        for name, q in (("p50_ms", 50), ("p90_ms", 90), ("p99_ms", 99)):
            out[name] = float(np.percentile(values, q)) if values.size else None
        out["max_ms"] = float(values.max()) if values.size else None
        out["histogram"] = {"edges_ms": list(HISTOGRAM_EDGES_MS), "counts": counts.tolist()}
        return out


def arm_limits(arm, config: BridgeConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(velocity, acceleration, jerk) [dof] each that the connected arm's trajectory generator
    accepts: franky's joint limits times the dynamics factor (a target beyond them is refused)."""
    return tuple(config.dynamics_factor * np.asarray(limit.max, float)
                 for limit in (arm.joint_velocity_limit, arm.joint_acceleration_limit, arm.joint_jerk_limit))


def within_arm_limits(robot: Robot, arm, config: BridgeConfig, share: float = 0.9) -> Robot:
    """The robot with its chain's velocity / acceleration / jerk limits lowered to `share` of what
    the arm accepts (`arm_limits`), for building the controller: it then plans inside what the
    bridge's check lets through (franky reports the Panda's limits also for an FR3, which are lower
    than the FR3 datasheet's)."""
    chain = robot.chain
    velocity, acceleration, jerk = (share * x for x in arm_limits(arm, config))
    lowered = chain.replace(
        velocity_limits=np.minimum(np.asarray(chain.velocity_limits), velocity).astype(np.float32),
        acceleration_limits=np.minimum(np.asarray(chain.acceleration_limits), acceleration).astype(np.float32),
        jerk_limits=np.minimum(np.asarray(chain.jerk_limits), jerk).astype(np.float32))
    return robot.replace(chain=lowered)


def check_reachable(host: str, timeout_s: float, port: int = FRANKA_COMMAND_PORT) -> None:
    """Raises BridgeError within `timeout_s` when nothing answers on the robot's command port
    (libfranka itself may wait much longer on a wrong address)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as error:
        raise BridgeError(f"no Franka control interface at {host}:{port} ({error or 'timed out'}) after at most "
                          f"{timeout_s:g} s: check the address, the network and that FCI is enabled "
                          "(or that franky-sim runs)") from error


def import_franky():
    try:
        import franky
    except ImportError as missing:
        raise ImportError("the Franka bridge needs franky: pip install 'storm_jax[franka]'") from missing
    return franky


def commanded_rest(arm, timeout_s: float, tolerance: float = 1e-3) -> bool:
    """Waits (at most timeout_s) until the arm's commanded joint velocities (RobotState.dq_d) are all
    below `tolerance` [rad/s]: the stop has ended on the arm's side. The measured joints settle
    after it (a simulator's servo, a real arm's joint controllers)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if np.abs(np.asarray(arm.state.dq_d)).max() < tolerance:
            return True
        time.sleep(0.01)
    return False


def aborted_motion(error: BaseException) -> bool:
    """Whether an exception from franky's `move` is the arm ending our motion, which the bridge
    recovers from: libfranka's ControlException (a reflex aborts the motion with it) or franky's
    trajectory generator refusing a target ("Motion planner failed": a plain RuntimeError in
    franky 2.0), e.g. when the arm's limits were lowered under the bridge. Anything else (a lost
    connection, a wrong argument) ends the loop."""
    franky = import_franky()
    return isinstance(error, franky.ControlException) or (
        type(error) is RuntimeError and str(error).startswith("Motion planner failed"))


def connect_arm(config: BridgeConfig):
    """A franky.Robot at config.host with the config's dynamics factor, its errors cleared (a clear
    BridgeError within connect_timeout_s when nothing answers)."""
    check_reachable(config.host, config.connect_timeout_s)
    franky = import_franky()
    realtime = franky.RealtimeConfig.Enforce if config.realtime else franky.RealtimeConfig.Ignore
    # libfranka's handshake waits without a bound where the port answers but the arm does not (a
    # server that serves another client): it runs in a helper thread given connect_timeout_s
    outcome = {}

    def handshake():
        try:
            outcome["arm"] = franky.Robot(config.host, realtime_config=realtime)
        except Exception as error:  # franky raises its own types (NetworkException, ...)
            outcome["error"] = error

    helper = threading.Thread(target=handshake, name="storm_jax-franka-connect", daemon=True)
    helper.start()
    helper.join(config.connect_timeout_s)
    if "error" in outcome:
        raise BridgeError(f"could not connect to the Franka arm at {config.host}: {outcome['error']}") \
            from outcome["error"]
    if "arm" not in outcome:
        raise BridgeError(f"{config.host} accepted the connection but the arm did not answer libfranka's handshake "
                          f"within {config.connect_timeout_s:g} s (is another client connected?)")
    arm = outcome["arm"]
    arm.relative_dynamics_factor = config.dynamics_factor
    if arm.has_errors:
        arm.recover_from_errors()
    return arm


def command_motion(config: BridgeConfig, command: JointState, seconds_left: float):
    """The franky motion that executes one period's command (numpy [dof] each): a waypoint reached
    when the period ends ("position") or the velocity ("velocity")."""
    franky = import_franky()
    q, qd, _ = (np.asarray(x, float) for x in command)
    if config.command == "position":
        # reach the planned state when its period ends, not as fast as the arm can
        waypoint = franky.JointWaypoint(franky.JointState(q, qd),
                                        minimum_time=franky.Duration(max(1, int(seconds_left * 1e3))))
        return franky.JointWaypointMotion([waypoint], return_when_finished=False)
    # held until the watchdog would fire: a lost loop ends the motion on its own
    return franky.JointVelocityMotion(qd, duration=franky.Duration(int(config.watchdog_s * 1e3)))


def stop_motion(config: BridgeConfig):
    """franky's smooth stop of the config's command form (a motion may not change its signal type)."""
    franky = import_franky()
    return franky.JointStopMotion() if config.command == "position" else franky.JointVelocityStopMotion()


class FrankaBridge:
    """The controller in its own thread at a fixed rate against a Franka arm (module docstring).

    controller: built by make_mpc for `robot` with MPCConfig.control_dt == 1 / config.control_hz
        (info="none" keeps the step lean). goal: the first task parameters (e.g. make_goal(...)).
    key: the controller's PRNG key. on_period: optional callable(bridge) run in the loop thread
        every period before the step (its time counts against the deadline; an exception it
        raises stops the arm and ends the loop like any other). arm: a franky.Robot already
        connected (by `connect_arm`, say) to use instead of connecting: it stays connected after
        close() (an arm serves one client at a time, so one connection can serve several bridges
        in turn); by default the bridge connects on first use and disconnects in close().
    """

    def __init__(self, controller: Controller, robot: Robot, goal, config: BridgeConfig = BridgeConfig(),
                 key: jax.Array | None = None, on_period: Callable[["FrankaBridge"], None] | None = None,
                 arm=None):
        if not math.isclose(controller.config.control_dt, config.period, rel_tol=1e-6):
            raise ValueError(f"the controller's control_dt ({controller.config.control_dt}) must be the bridge's "
                             f"period 1 / control_hz ({config.period})")
        if controller.chain.dof != 7:
            raise ValueError(f"a Franka arm has 7 joints, the controller's robot has {controller.chain.dof}")
        self.controller, self.robot, self.config = controller, robot, config
        self.limits = JointLimits.of(robot, config)  # lowered to the arm's own on connect()
        self.on_period = on_period
        self._key = jax.random.key(0) if key is None else key
        self._goal = goal
        self._goal_pending = False
        self._goal_lock = threading.Lock()  # held only to swap the goal reference
        self._send_lock = threading.Lock()  # the loop's send and the watchdog's stop never interleave
        self._stop_lock = threading.Lock()
        self._stop_requested = threading.Event()
        self._finished = threading.Event()
        self._arm = arm
        self._owns_arm = arm is None
        self._loop_thread: threading.Thread | None = None
        self._watchdog_thread: threading.Thread | None = None
        self._last_send = math.inf
        self._status = "idle"
        self._error: BaseException | None = None
        self._counts = dict(steps=0, sent=0, deadline_misses=0, skipped_periods=0, reflexes=0, recoveries=0,
                            watchdog_stops=0, limit_rejections=0, goal_updates=0)
        self._latency = {name: LatencyLog() for name in ("read", "step", "send", "cycle", "period")}
        self._measured: JointState | None = None
        self._command: JointState | None = None
        self._last_reflex: dict | None = None
        self._started_at = None
        self._stopped_cleanly = None

    # ---- the user's side -------------------------------------------------------------------

    def __enter__(self) -> "FrankaBridge":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close(raise_error=exc_info[0] is None)

    def connect(self):
        """Connects to the arm (a clear BridgeError within connect_timeout_s if nothing answers)."""
        if self._arm is None:
            self._arm = connect_arm(self.config)
        if not getattr(self, "_limits_from_arm", False):
            self.limits = JointLimits.of(self.robot, self.config, self._arm)
            self._limits_from_arm = True
        return self._arm

    def measured_state(self) -> JointState:
        """The arm's joint positions and velocities now (numpy [dof] each, zero acceleration)."""
        joints = self.connect().current_joint_state
        q, qd = np.asarray(joints.position, float), np.asarray(joints.velocity, float)
        return JointState(q, qd, np.zeros_like(q))

    def start(self) -> "FrankaBridge":
        """Connects, compiles the step for the arm's state (before the clock starts) and starts the
        loop and watchdog threads. Returns self."""
        if self._loop_thread is not None:
            raise BridgeError("the bridge was started already (a bridge runs once; build another)")
        measured = self.measured_state()
        with self._goal_lock:  # the first goal goes into init, not into the loop's first period
            self._goal_pending = False
        params = self.controller.init(make_state(measured.joint_positions, measured.joint_velocities),
                                      self._goal, self._key)
        state = make_state(measured.joint_positions, measured.joint_velocities)
        self._step = self.controller.compile(state, params)
        # the first calls of a compiled function are slower (allocation, thread pools): not on the clock
        for _ in range(3):
            jax.block_until_ready(self._step(state, params))
        setup = self.controller.setup
        self._shift = jax.jit(lambda policy: shift_plan(setup, policy)).lower(params.policy).compile()
        self._params = params
        self._robot_clock = [(time.monotonic(), self._arm.state.time.to_sec())]  # the arm's own clock [s]
        self._status = "running"
        self._started_at = time.monotonic()
        self._loop_thread = threading.Thread(target=self._run, name="storm_jax-franka-loop", daemon=True)
        self._watchdog_thread = threading.Thread(target=self._watch, name="storm_jax-franka-watchdog", daemon=True)
        self._loop_thread.start()
        self._watchdog_thread.start()
        return self

    def set_goal(self, goal) -> None:
        """Replaces the task parameters from any thread; the loop takes them at its next period.
        After start() the goal is converted here (in the caller's thread) to the dtypes the compiled
        step was built for; a goal of another structure is an error here, not in the loop."""
        template = getattr(self, "_params", None)
        if template is not None:
            old = template.task_params
            if jax.tree.structure(goal) != jax.tree.structure(old):
                raise ValueError("the new goal's structure differs from the one the step was compiled for")
            goal = jax.tree.map(lambda new, like: np.asarray(new, like.dtype).reshape(like.shape), goal, old)
        with self._goal_lock:
            self._goal, self._goal_pending = goal, True

    @property
    def running(self) -> bool:
        return self._loop_thread is not None and not self._finished.is_set()

    @property
    def status(self) -> str:
        """idle | running | stopped | watchdog | error | recovery_failed."""
        return self._status

    @property
    def error(self) -> BaseException | None:
        return self._error

    @property
    def last_measurement(self) -> JointState | None:
        """The joints the loop read last (float32 [dof] each; None before its first period): cheap,
        unlike statistics(), which summarises every latency."""
        return self._measured

    @property
    def last_command(self) -> JointState | None:
        """The joint state sent last (numpy [dof] each; None before the first command)."""
        return self._command

    @property
    def planned_controls(self) -> jax.Array:
        """The controller's mean controls [horizon, dof] (joint accelerations) the next step starts
        from; read it from `on_period` (the loop thread), where it matches the joints just measured."""
        params = getattr(self, "_params", None)
        if params is None:
            raise BridgeError("the bridge has no plan before start()")
        return params.policy.mean

    def latencies(self) -> dict[str, np.ndarray]:
        """Every duration [ms] of each stage (read / step / send / cycle / period), in order."""
        return {name: log.milliseconds() for name, log in self._latency.items()}

    def wait(self, seconds: float | None = None) -> bool:
        """Blocks until the loop ends or `seconds` pass (True: it ended). Ctrl-C here closes the
        bridge (the arm stops) and re-raises."""
        try:
            return self._finished.wait(seconds)
        except KeyboardInterrupt:
            self.close(raise_error=False)
            raise

    def statistics(self) -> dict:
        """Counts, latencies (p50 / p90 / p99 / max and a histogram, per stage) and the last
        measured joints; readable while the loop runs."""
        elapsed = None if self._started_at is None else time.monotonic() - self._started_at
        measured = self._measured
        return {
            "status": self._status,
            "control_hz": self.config.control_hz,
            "command": self.config.command,
            "elapsed_s": elapsed,
            **dict(self._counts),
            "latency": {name: log.summary() for name, log in self._latency.items()},
            "joint_positions": None if measured is None else np.asarray(measured.joint_positions).tolist(),
            "error": None if self._error is None else repr(self._error),
            # the last reflex: {step, error, joint_positions (measured, the controller restarted there)}
            "last_reflex": self._last_reflex,
            "stopped_cleanly": self._stopped_cleanly,
            # the arm's clock over the monotonic one from start() to close(): 1 on a real arm; a
            # simulator that cannot keep up runs slower (known after close())
            "robot_time_rate": self._robot_time_rate(),
        }

    def _robot_time_rate(self) -> float | None:
        clock = getattr(self, "_robot_clock", ())
        if len(clock) < 2 or clock[1][0] <= clock[0][0]:
            return None
        return (clock[1][1] - clock[0][1]) / (clock[1][0] - clock[0][0])

    def close(self, raise_error: bool = True) -> None:
        """Ends the loop, brings the arm to a smooth stop and waits for it (stop_timeout_s); raises
        the loop's error (as BridgeError) if it ended on one and `raise_error`."""
        self._stop_requested.set()
        if self._loop_thread is not None:
            self._loop_thread.join(self.config.stop_timeout_s + 1.0)
        if self._watchdog_thread is not None:
            self._watchdog_thread.join(1.0)
        self._stop_once()
        if self._status == "running":
            self._status = "stopped"
        if self._arm is not None and len(getattr(self, "_robot_clock", ())) == 1:
            self._robot_clock.append((time.monotonic(), self._arm.state.time.to_sec()))
        if self._owns_arm:
            self._arm = None  # disconnects (the arm serves one client); measured_state() reconnects
        self._finished.set()
        if raise_error and self._error is not None:
            raise BridgeError(f"the control loop ended on an error: {self._error!r}") from self._error

    # ---- the loop ----------------------------------------------------------------------------

    def _stop_once(self) -> None:
        """The smooth stop, once, whoever asks first (the loop, the watchdog or close())."""
        with self._stop_lock:
            if self._stopped_cleanly is None and self._arm is not None:
                self._stopped_cleanly = self._stop_arm()

    def _stop_arm(self) -> bool:
        """A smooth stop under the arm's own limits; True when the arm came to rest without error."""
        stop = stop_motion(self.config)
        with self._send_lock:
            try:
                if self._arm.has_errors:
                    self._arm.recover_from_errors()
                self._arm.move(stop, asynchronous=True)
            except Exception as error:  # a stop that fails is reported, never hidden
                self._error = self._error or error
                return False
        try:
            finished = self._arm.join_motion(timeout=self.config.stop_timeout_s)
        except Exception as error:  # the stop motion itself ended on an error (a reflex)
            self._error = self._error or error
            return False
        return bool(finished) and commanded_rest(self._arm, self.config.stop_timeout_s) and not self._arm.has_errors

    def _watch(self) -> None:
        while not self._stop_requested.wait(self.config.watchdog_s / 4):
            # armed by the first command sent: before it the arm runs no motion of ours
            if time.monotonic() - self._last_send > self.config.watchdog_s:
                self._counts["watchdog_stops"] += 1
                self._status = "watchdog"
                self._stop_requested.set()
                self._stop_once()
                return

    def _recover(self, franky_error: Exception | None) -> bool:
        """A reflex (or an aborted motion): counted, cleared, the controller restarted from the
        measured state; False (status recovery_failed) after max_recoveries."""
        self._counts["reflexes"] += 1
        self._last_reflex = {"step": self._counts["steps"], "error": None if franky_error is None else repr(franky_error),
                             "joint_positions": None}
        if self._counts["recoveries"] >= self.config.max_recoveries:
            self._status = "recovery_failed"
            self._error = franky_error or BridgeError("the arm reported errors more often than max_recoveries")
            return False
        with self._send_lock:
            self._arm.recover_from_errors()
        self._counts["recoveries"] += 1
        measured = self.measured_state()
        with self._goal_lock:
            goal = self._goal
        self._params = self.controller.init(make_state(measured.joint_positions, measured.joint_velocities), goal,
                                            self._params.key)
        self._last_reflex["joint_positions"] = np.asarray(measured.joint_positions).tolist()
        self._previous_acceleration = np.zeros(7)
        return True

    def _run(self) -> None:
        period = self.config.period
        tick = time.monotonic()
        self._previous_acceleration = np.zeros(7)
        last_tick = None
        try:
            while not self._stop_requested.is_set():
                if self._stop_requested.wait(max(0.0, tick - time.monotonic())):
                    break
                started = time.monotonic()
                if last_tick is not None:
                    self._latency["period"].add(started - last_tick)
                last_tick = started
                arm = self._arm
                if arm.has_errors and not self._recover(None):
                    break
                joints = arm.current_joint_state
                q, qd = np.asarray(joints.position, np.float32), np.asarray(joints.velocity, np.float32)
                self._measured = JointState(q, qd, self._previous_acceleration.astype(np.float32))
                read = time.monotonic()
                with self._goal_lock:
                    goal, pending, self._goal_pending = self._goal, self._goal_pending, False
                if pending:
                    self._params = self._params.replace(task_params=goal)
                    self._counts["goal_updates"] += 1
                if self.on_period is not None:
                    self.on_period(self)
                command, self._params, _ = self._step(self._measured, self._params)
                command = JointState(*(np.asarray(x, float) for x in command))
                stepped = time.monotonic()
                self._latency["read"].add(read - started)
                self._latency["step"].add(stepped - read)
                self._counts["steps"] += 1
                deadline = tick + period  # the command is the planned state at this instant
                if stepped >= deadline:
                    # planned for the past: not sent; the plan moves on by the periods that went by
                    missed = int((stepped - tick) // period)
                    self._counts["deadline_misses"] += 1
                    self._counts["skipped_periods"] += missed
                    policy = self._params.policy
                    for _ in range(missed - 1):  # the step itself already shifted by one
                        policy = self._shift(policy)
                    self._params = self._params.replace(policy=policy)
                    tick += missed * period
                    continue
                problems = self.limits.violations(command, self._previous_acceleration, period)
                if problems:
                    self._counts["limit_rejections"] += 1
                    raise LimitViolation("command not sent: " + "; ".join(problems))
                with self._send_lock:
                    if self._stop_requested.is_set():  # the watchdog stopped the arm meanwhile
                        break
                    try:
                        arm.move(command_motion(self.config, command, deadline - time.monotonic()), asynchronous=True)
                    except Exception as error:  # the last motion's error comes out of the next move
                        if not (aborted_motion(error) or arm.has_errors):
                            raise
                        send_error = error
                    else:
                        send_error = None
                        self._last_send = time.monotonic()
                if send_error is not None:
                    if not self._recover(send_error):
                        break
                    tick += period
                    continue
                self._latency["send"].add(self._last_send - stepped)
                self._latency["cycle"].add(self._last_send - started)
                self._counts["sent"] += 1
                self._command = command
                self._previous_acceleration = command.joint_accelerations
                tick += period
        except BaseException as error:  # anything (the step, the callback, franky): stop the arm
            self._error = error
            self._status = "error"
        finally:
            self._stop_requested.set()
            if self._status == "running":
                self._status = "stopped"
            self._stop_once()
            self._finished.set()
