"""A live viewer in the browser (viser): drag the goal, move obstacles, turn the weights.

    robot = storm_jax.load_robot("franka_panda")
    start = robot.configuration("start")
    task = live_task(robot, start)                            # reach + cone + obstacle terms
    controller = storm_jax.make_mpc(robot, MPCConfig(num_particles=200, horizon=20), task)
    plant = make_kinematic_plant(robot.chain, controller.config.control_dt)
    viewer = LiveViewer(robot, controller, plant, start, obstacles=[((0.4, 0.3, 0.4), 0.08)])
    viewer.start()                                            # compiled, serving http://127.0.0.1:8080/
    viewer.set_goal([0.5, 0.1, 0.4]); viewer.set_weight("goal_pose", "position_weight", 300.0)
    stats = viewer.wait_for(lambda s: s.position_error < 0.02, max_steps=500)
    viewer.stop()

Three threads and no shared state beyond two small mailboxes:
- the control thread runs plant and controller at the control rate (`MPCConfig.control_dt`); at the
  start of each step it takes what the page (or the handle) changed since the last step, under a
  lock held for a copy: goal, obstacles, weights, temperature, task mode, pause / reset;
- viser's threads run the page's callbacks, which only write into that mailbox;
- the drawing thread reads the latest step's results (`LiveStats`) and sends the arm, the plan and
  the plots to the browsers, at most `LiveConfig.draw_hz` times a second.
So a slow or absent browser never delays a control step, and nothing recompiles: weights and
temperature are runtime data of `MPCParams`, goal and obstacles data of the task parameters (their
shapes fixed when the viewer starts), and the step is compiled ahead of time in `start`.

The task modes of the side panel switch runtime weights and the target of one compiled task
(`live_task`): "reach" holds the goal pose; "track" moves the target on a circle around the goal
gizmo (with its velocity, which the pose cost predicts over the horizon); "orientation cone" keeps
the tool axis within a 5 degree cone of its start direction (ToolAxisCost) and lets the goal's
orientation go. viser is imported by `LiveViewer.start` only (the `viewer` extra).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from storm_jax.costs.collision import WorldCollisionCost
from storm_jax.costs.terms import ToolAxisCost
from storm_jax.geometry import quaternion_to_matrix, rotation_angle
from storm_jax.robot.kinematics import link_pose
from storm_jax.tasks.reach import ReachTask, make_goal, reach_costs
from storm_jax.types import Goal
from storm_jax.types import JointState
from storm_jax.world.model import WorldModel, make_world_model
from storm_jax.world.primitives import make_world

MODES = ("reach", "track", "orientation cone")
TOOL_AXIS = (0.0, 0.0, 1.0)  # the end-effector frame's z (the Panda TCP's points out of the gripper)
# the default goal's orientation: the tool axis pointing down (w, x, y, z)
DEFAULT_GOAL_QUATERNION = (0.0, 1.0, 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class LiveConfig:
    """How the viewer serves and draws (the controller's own settings are its MPCConfig).

    host, port: where the page is served (port 0: a free port, see `LiveViewer.port`).
    draw_hz: most scene updates per second sent to the browsers; plot_hz: most plot updates.
    history: control steps the plots show. particle_paths: sampled particles' EE paths drawn
    (at most MPCConfig.num_top_paths). realtime: pace the control loop at control_dt (False: as
    fast as it runs, for measurements). track_radius [m] / track_period [s]: the "track" mode's circle.
    """

    host: str = "127.0.0.1"
    port: int = 8080
    draw_hz: float = 30.0
    plot_hz: float = 4.0
    history: int = 250
    particle_paths: int = 5
    realtime: bool = True
    track_radius: float = 0.1
    track_period: float = 6.0

    def __post_init__(self):
        if not (0 <= self.port < 65536):
            raise ValueError(f"LiveConfig.port must be in [0, 65535], got {self.port!r}")
        for name in ("draw_hz", "plot_hz", "track_radius", "track_period"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"LiveConfig.{name} must be a finite number > 0, got {getattr(self, name)!r}")
        if self.history < 2 or self.particle_paths < 0:
            raise ValueError("LiveConfig.history must be >= 2 and particle_paths >= 0")


def live_task(robot, start, cone_angle: float = math.radians(5.0)) -> ReachTask:
    """The viewer's one task: `reach_costs()`, a ToolAxisCost (the end-effector z kept within
    `cone_angle` of its direction at `start` [dof]; its weight is 0 outside the "orientation cone"
    mode) and a WorldCollisionCost (the obstacles of the task parameters)."""
    chain = robot.chain
    _, rotation = link_pose(chain, jnp.asarray(start, jnp.float32))
    direction = tuple(float(x) for x in np.asarray(rotation, np.float64) @ np.asarray(TOOL_AXIS))
    return ReachTask(costs=reach_costs() + (ToolAxisCost(axis=TOOL_AXIS, direction=direction, max_angle=cone_angle),
                                            WorldCollisionCost()))


def mode_weights(mode: str, defaults: dict) -> dict:
    """The runtime weights a task mode sets ({name: {field: value}}), from the task's `defaults`."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}: one of {MODES}")
    weights = {}
    if "tool_axis" in defaults:
        weights["tool_axis"] = {"weight": defaults["tool_axis"]["weight"] if mode == "orientation cone" else 0.0}
    if "goal_pose" in defaults:
        weights["goal_pose"] = {"orientation_weight": 0.0 if mode == "orientation cone"
                                else defaults["goal_pose"]["orientation_weight"]}
    return weights


def world_params(obstacles) -> WorldModel:
    """The obstacles (spheres ((x, y, z), radius)) as the world the collision term reads
    (`MPCParams.world`; their number fixes its shapes)."""
    if not obstacles:
        return make_world_model()
    return make_world_model(primitives=make_world(spheres=[(*centre, radius) for centre, radius in obstacles],
                                                  max_spheres=len(obstacles), max_boxes=0, max_capsules=0))


class LiveStats(NamedTuple):
    """What one control step reports to the page and to the handle (numpy / floats)."""

    step: int  # control steps run since the start or the last reset
    joint_positions: np.ndarray  # [dof] the plant's, after the step
    ee_position: np.ndarray  # [3]
    target_position: np.ndarray  # [3] where the controller was sent (the moving target in "track")
    position_error: float  # [m] |ee - target| after the step
    orientation_error: float  # [rad] to the goal orientation
    step_time: float  # [s] the controller's step (compiled call to results ready)
    loop_time: float  # [s] plant + controller + bookkeeping of the step
    total_cost: float
    term_costs: dict  # {name: float} discounted cost of the mean trajectory per term
    mean_ee_path: np.ndarray  # [horizon, 3]
    top_ee_paths: np.ndarray  # [k, horizon, 3]
    mode: str
    paused: bool


@dataclasses.dataclass
class _Requests:
    """What the page and the handle ask of the control thread (guarded by LiveViewer._lock)."""

    goal_position: np.ndarray
    goal_quaternion: np.ndarray
    obstacles: list  # [((x, y, z), radius)]
    weights: dict = dataclasses.field(default_factory=dict)  # {name: {field: value}} to apply
    temperature: float | None = None
    mode: str = "reach"
    paused: bool = False
    reset: bool = False
    version: int = 0  # bumped by every request: the control thread rebuilds the goal when it changed


class LiveViewer:
    """The browser viewer of one controller on one plant (module docstring).

    robot: the storm_jax Robot (its URDF is drawn: visual meshes, or the collision geometry of a
    URDF without any); controller: from make_mpc with `live_task(robot, start)` (any ReachTask
    works; the cone mode needs its ToolAxisCost, obstacles its WorldCollisionCost) and info="full";
    plant: a JAX plant (storm_jax.sim: kinematic or MJX); start [dof]: the start (and reset)
    configuration; goal: (position [3], quaternion [4]) or None (10 cm in front of the start's
    end-effector position, tool pointing down); obstacles: spheres ((x, y, z), radius), draggable
    on the page (their number is fixed).
    """

    def __init__(self, robot, controller, plant, start, goal=None, obstacles=(), config: LiveConfig = LiveConfig(),
                 seed: int = 0):
        if controller.config.info != "full":
            raise ValueError("the viewer draws the plan: build the controller with MPCConfig(info='full')")
        if not isinstance(config, LiveConfig):
            raise TypeError(f"config must be a LiveConfig, got {type(config).__name__}")
        self.robot, self.controller, self.plant, self.config = robot, controller, plant, config
        self.chain = controller.chain
        self.start_positions = np.asarray(start, np.float32)
        if self.start_positions.shape != (self.chain.dof,):
            raise ValueError(f"start must have shape ({self.chain.dof},), got {self.start_positions.shape}")
        self.seed = seed
        self.defaults = {name: {field: float(v) for field, v in fields.items()}
                         for name, fields in controller.default_weights().items()}
        self.temperature = float(controller.config.beta)
        if goal is None:
            position, _ = link_pose(self.chain, jnp.asarray(self.start_positions))
            goal = (np.asarray(position, np.float64) + np.array([0.1, 0.0, 0.0]), DEFAULT_GOAL_QUATERNION)
        checked_obstacles = []
        for centre, radius in obstacles:
            centre = np.asarray(centre, np.float64)
            if centre.shape != (3,) or not np.all(np.isfinite(centre)) or not float(radius) > 0:
                raise ValueError(f"an obstacle is ((x, y, z), radius > 0), got {(centre.tolist(), radius)}")
            checked_obstacles.append((tuple(centre), float(radius)))
        position, quaternion = (np.asarray(x, np.float64) for x in goal)
        self._requests = _Requests(position, quaternion / np.linalg.norm(quaternion), checked_obstacles,
                                   weights=mode_weights("reach", self.defaults))
        self._lock = threading.Lock()  # guards _requests and _latest / _history
        self._stepped = threading.Condition(self._lock)  # notified after every step and every request
        self._latest: LiveStats | None = None
        self._history: list[LiveStats] = []
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._client_connected = threading.Event()
        self._threads: list[threading.Thread] = []
        self.server = None
        self.clients_seen = 0  # browser connections since start (the page's own count)
        self._gizmos: dict = {}  # the page's transform controls, by "goal" / "obstacle_<i>"
        self._urdf = None

    # ------------------------------------------------------------------ the handle
    @property
    def port(self) -> int:
        """The port the page is served on (after `start`)."""
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.config.host}:{self.port}/"

    def set_goal(self, position, quaternion=None) -> None:
        """Moves the goal (and its gizmo on the page) to position [3] (and quaternion (w, x, y, z) [4])."""
        position = np.asarray(position, np.float64)
        if position.shape != (3,) or not np.all(np.isfinite(position)):
            raise ValueError(f"the goal position must be 3 finite numbers, got {position.tolist()}")
        if quaternion is not None:
            quaternion = np.asarray(quaternion, np.float64)
            if quaternion.shape != (4,) or not np.linalg.norm(quaternion) > 0:
                raise ValueError(f"the goal quaternion must be (w, x, y, z), got {quaternion.tolist()}")
            quaternion = quaternion / np.linalg.norm(quaternion)
        self._request(goal_position=position, **({} if quaternion is None else {"goal_quaternion": quaternion}))
        if self._gizmos:
            self._gizmos["goal"].position = position
            if quaternion is not None:
                self._gizmos["goal"].wxyz = quaternion

    def set_obstacle(self, index: int, centre) -> None:
        """Moves obstacle `index` to centre [3]."""
        with self._lock:
            obstacles = list(self._requests.obstacles)
        if not 0 <= index < len(obstacles):
            raise IndexError(f"obstacle {index} of {len(obstacles)}")
        centre = np.asarray(centre, np.float64)
        if centre.shape != (3,) or not np.all(np.isfinite(centre)):
            raise ValueError(f"an obstacle centre is 3 finite numbers, got {centre.tolist()}")
        obstacles[index] = (tuple(centre), obstacles[index][1])
        self._request(obstacles=obstacles)
        if self._gizmos:
            self._gizmos[f"obstacle_{index}"].position = centre

    def set_weight(self, name: str, field: str, value: float) -> None:
        """Sets one runtime cost weight (e.g. "goal_pose", "position_weight"); the next step uses it."""
        if name not in self.defaults or field not in self.defaults[name]:
            raise KeyError(f"no weight {name}.{field}; the task's: "
                           f"{[f'{n}.{f}' for n, fs in self.defaults.items() for f in fs]}")
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"a weight must be a finite number >= 0, got {value!r}")
        with self._lock:
            merged = {n: dict(f) for n, f in self._requests.weights.items()}
        merged.setdefault(name, {})[field] = float(value)
        self._request(weights=merged)

    def set_temperature(self, value: float) -> None:
        """Sets the MPPI temperature (> 0) of the next step."""
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"the temperature must be a finite number > 0, got {value!r}")
        self._request(temperature=float(value))

    def set_mode(self, mode: str) -> None:
        """Switches the task mode (MODES): its weights apply from the next step."""
        weights = mode_weights(mode, self.defaults)
        with self._lock:
            merged = {n: dict(f) for n, f in self._requests.weights.items()}
        for name, fields in weights.items():
            merged.setdefault(name, {}).update(fields)
        self._request(mode=mode, weights=merged)

    def show_robot(self, visible: bool) -> None:
        """Shows or hides the arm on the page (the controller runs on either way)."""
        if self._urdf is not None:
            if self._urdf_visuals:
                self._urdf.show_visual = visible
            else:
                self._urdf.show_collision = visible

    def pause(self) -> None:
        self._request(paused=True)

    def resume(self) -> None:
        self._request(paused=False)

    def reset(self) -> None:
        """Puts the plant back at the start configuration and restarts the controller's plan."""
        self._request(reset=True)

    def latest(self) -> LiveStats | None:
        """The last step's stats (None before the first step); raises what the control thread raised."""
        with self._lock:
            if self._error is not None:
                raise RuntimeError("the control thread failed") from self._error
            return self._latest

    def wait_for(self, predicate: Callable[[LiveStats], bool], max_steps: int) -> LiveStats:
        """Blocks until a step's stats satisfy `predicate`, for at most `max_steps` control steps
        (counted, not timed); returns the stats that did, or raises TimeoutError with the last ones."""
        seen = None
        with self._stepped:
            first = None
            while True:
                if self._error is not None:
                    raise RuntimeError("the control thread failed") from self._error
                latest = self._latest
                if latest is not None and latest is not seen:
                    seen = latest
                    first = latest.step if first is None else first
                    if predicate(latest):
                        return latest
                    if latest.step - first >= max_steps:
                        raise TimeoutError(f"not reached in {max_steps} steps; last: step {latest.step}, "
                                           f"position error {latest.position_error:.4f} m")
                if self._stop.is_set():
                    raise RuntimeError("the viewer stopped")
                self._stepped.wait()

    def history(self) -> list[LiveStats]:
        """The stats of the last `LiveConfig.history` steps, oldest first."""
        with self._lock:
            return list(self._history)

    def _request(self, **changes) -> None:
        with self._stepped:
            for name, value in changes.items():
                setattr(self._requests, name, value)
            self._requests.version += 1
            self._stepped.notify_all()

    # ------------------------------------------------------------------ start / stop
    def start(self) -> "LiveViewer":
        """Compiles the step, starts the page server and the control and drawing threads; returns
        once the server accepts connections and the first step has run."""
        try:
            import viser
        except ImportError as missing:
            raise ImportError("the live viewer needs viser: pip install 'storm_jax[viewer]'") from missing
        self._compile()
        self.server = viser.ViserServer(host=self.config.host, port=self.config.port, verbose=False)
        self._build_scene(viser)
        self._build_panel()
        self.server.on_client_connect(self._on_connect)
        self._stop.clear()
        self._client_connected.clear()
        self._threads = [threading.Thread(target=self._control_loop, name="storm_jax-control", daemon=True),
                         threading.Thread(target=self._draw_loop, name="storm_jax-draw", daemon=True)]
        for thread in self._threads:
            thread.start()
        self.wait_for(lambda stats: True, max_steps=1)
        return self

    def stop(self) -> None:
        """Stops the threads and the server (idempotent)."""
        self._stop.set()
        with self._stepped:
            self._stepped.notify_all()
        for thread in self._threads:
            thread.join()
        self._threads = []
        if self.server is not None:
            self.server.stop()
            self.server = None
        self._gizmos = {}

    def __enter__(self) -> "LiveViewer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------ the control thread
    def _target_motion(self, requests: _Requests, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(position [3], velocity [3]) the controller is sent at `step`: the gizmo's, or in
        "track" a point circling from it (the circle's centre track_radius in -x of the gizmo)."""
        if requests.mode != "track":
            return requests.goal_position, np.zeros(3)
        rate = 2 * math.pi / self.config.track_period
        angle = rate * step * self.controller.config.control_dt
        radius = self.config.track_radius
        return (requests.goal_position + radius * np.array([math.cos(angle) - 1.0, math.sin(angle), 0.0]),
                radius * rate * np.array([-math.sin(angle), math.cos(angle), 0.0]))

    def _goal_now(self, requests: _Requests, step: int) -> Goal:
        position, velocity = self._target_motion(requests, step)
        return make_goal(self.chain, position, requests.goal_quaternion, velocity=velocity)

    def _initial(self, requests: _Requests):
        plant_state = self._plant_reset(jnp.asarray(self.start_positions))
        measured = self._measured(plant_state)
        params = self.controller.init(measured, self._goal_now(requests, 0), jax.random.key(self.seed),
                                      world=world_params(requests.obstacles))
        return plant_state, measured, params

    def _measured(self, plant_state) -> JointState:
        seen = self._plant_observe(plant_state)
        return JointState(seen.joint_positions, seen.joint_velocities, seen.joint_accelerations)

    def _compile(self) -> None:
        """The plant's functions jitted and the controller's step compiled ahead of time (the
        loop's inputs keep these shapes: a change would be an error, never a recompile)."""
        self._plant_reset = jax.jit(self.plant.reset)
        self._plant_step = jax.jit(self.plant.step)
        self._plant_observe = jax.jit(self.plant.observe)
        with self._lock:
            requests = dataclasses.replace(self._requests)
        _, measured, params = self._initial(requests)
        self._step = self.controller.compile(measured, params)
        self._plant_step(self._plant_reset(jnp.asarray(self.start_positions)),
                         JointState(measured.joint_positions, measured.joint_velocities, measured.joint_accelerations))

        def errors(q, goal_position, goal_quaternion):
            position, rotation = link_pose(self.chain, q)
            relative = quaternion_to_matrix(goal_quaternion).T @ rotation
            return position, jnp.linalg.norm(position - goal_position), rotation_angle(relative)

        self._errors = jax.jit(errors)

    def _control_loop(self) -> None:
        try:
            self._run_control()
        except BaseException as error:  # reported by latest() / wait_for() and on the page
            with self._stepped:
                self._error = error
                self._stepped.notify_all()

    def _run_control(self) -> None:
        dt = self.controller.config.control_dt
        with self._lock:
            requests = dataclasses.replace(self._requests)
        plant_state, measured, params = self._initial(requests)
        applied_version, step, weights_applied, temperature_applied = -1, 0, {}, None
        next_tick = time.perf_counter()
        while not self._stop.is_set():
            with self._stepped:
                while self._requests.paused and not self._requests.reset and not self._stop.is_set():
                    if self._latest is not None and not self._latest.paused:
                        self._latest = self._latest._replace(paused=True)
                        self._stepped.notify_all()
                    self._stepped.wait()
                requests = dataclasses.replace(self._requests, weights=dict(self._requests.weights))
                self._requests.reset = False
            if self._stop.is_set():
                break
            began = time.perf_counter()
            if requests.reset:
                plant_state, measured, params = self._initial(requests)
                step, weights_applied, temperature_applied = 0, {}, None
                next_tick = began
                with self._lock:
                    self._history.clear()
            if requests.weights != weights_applied or requests.temperature != temperature_applied:
                params = self.controller.with_weights(params, requests.weights, requests.temperature)
                weights_applied, temperature_applied = requests.weights, requests.temperature
            if requests.version != applied_version:  # a new goal, obstacle or mode: checked
                params = params.replace(task_params=self._goal_now(requests, step),
                                        world=world_params(requests.obstacles))
                applied_version = requests.version
            elif requests.mode == "track":  # only the moving target's position and velocity change
                position, velocity = self._target_motion(requests, step)
                params = params.replace(task_params=params.task_params.replace(
                    position=jnp.asarray(position, jnp.float32), velocity=jnp.asarray(velocity, jnp.float32)))
            command, params, info = self._step(measured, params)
            jax.block_until_ready(command)
            stepped = time.perf_counter()
            plant_state = self._plant_step(plant_state, command)
            measured = self._measured(plant_state)
            goal = params.task_params
            ee, position_error, orientation_error = self._errors(measured.joint_positions, goal.position,
                                                                 goal.quaternion)
            step += 1
            stats = LiveStats(step=step, joint_positions=np.asarray(measured.joint_positions),
                              ee_position=np.asarray(ee), target_position=np.asarray(goal.position),
                              position_error=float(position_error), orientation_error=float(orientation_error),
                              step_time=stepped - began, loop_time=time.perf_counter() - began,
                              total_cost=float(info.total_cost),
                              term_costs={k: float(v) for k, v in info.term_costs.items()},
                              mean_ee_path=np.asarray(info.mean_ee_path),
                              top_ee_paths=np.asarray(info.top_ee_paths)[: self.config.particle_paths],
                              mode=requests.mode, paused=False)
            with self._stepped:
                self._latest = stats
                self._history.append(stats)
                del self._history[:-self.config.history]
                self._stepped.notify_all()
            if self.config.realtime:
                next_tick = max(next_tick + dt, time.perf_counter() - dt)  # a late step does not bank time
                self._stop.wait(max(0.0, next_tick - time.perf_counter()))

    # ------------------------------------------------------------------ the page
    def _on_connect(self, client) -> None:
        self.clients_seen += 1
        self._client_connected.set()

    def wait_for_client(self, timeout: float = 300.0) -> bool:
        """Blocks until a browser has connected since `start` (the server's own signal); False if
        none did within `timeout` seconds (a guard against a browser that never comes)."""
        return self._client_connected.wait(timeout)

    def _build_scene(self, viser) -> None:
        import yourdfpy
        from viser.extras import ViserUrdf

        scene, urdf_path = self.server.scene, Path(self.robot.urdf_path)
        urdf = yourdfpy.URDF.load(urdf_path, build_scene_graph=True, load_meshes=True,
                                  build_collision_scene_graph=True, load_collision_meshes=True)
        has_visuals = any(link.visuals for link in urdf.robot.links)
        # A URDF without visual geometry (the shipped ones: collision spheres only, to keep MJX fast)
        # is drawn by its collision geometry.
        self._urdf_visuals = has_visuals
        self._urdf = ViserUrdf(self.server, urdf, root_node_name="/robot", load_meshes=has_visuals,
                               load_collision_meshes=not has_visuals,
                               collision_mesh_color_override=(0.85, 0.55, 0.2, 1.0))
        names = self._urdf.get_actuated_joint_names()
        index = {name: i for i, name in enumerate(self.chain.joint_names)}
        self._urdf_joints = [(slot, index[name]) for slot, name in enumerate(names) if name in index]
        self._urdf_config = np.zeros(len(names))
        scene.add_grid("/grid", width=2.0, height=2.0, cell_size=0.1, plane="xy")
        with self._lock:
            requests = dataclasses.replace(self._requests)
        self._gizmos = {"goal": scene.add_transform_controls("/goal", scale=0.2, position=requests.goal_position,
                                                             wxyz=requests.goal_quaternion)}
        scene.add_frame("/goal/frame", axes_length=0.08, axes_radius=0.006)
        self._target_marker = scene.add_icosphere("/target", radius=0.015, color=(230, 40, 40),
                                           position=requests.goal_position)

        @self._gizmos["goal"].on_update
        def _(event) -> None:
            self._request(goal_position=np.asarray(event.target.position, np.float64),
                          goal_quaternion=np.asarray(event.target.wxyz, np.float64))

        for i, (centre, radius) in enumerate(requests.obstacles):
            gizmo = scene.add_transform_controls(f"/obstacle_{i}", scale=max(2 * radius, 0.15), position=centre,
                                                 disable_rotations=True)
            scene.add_icosphere(f"/obstacle_{i}/sphere", radius=radius, color=(90, 120, 200), opacity=0.7)
            self._gizmos[f"obstacle_{i}"] = gizmo

            def moved(event, i=i) -> None:
                with self._lock:
                    obstacles = list(self._requests.obstacles)
                obstacles[i] = (tuple(float(x) for x in event.target.position), obstacles[i][1])
                self._request(obstacles=obstacles)

            gizmo.on_update(moved)
        horizon = self.controller.setup.horizon
        self._mean_path = scene.add_line_segments("/plan/mean", np.zeros((horizon - 1, 2, 3), np.float32),
                                                  colors=(20, 200, 60), thickness=5.0,
                                                  thickness_units="screen")
        count = min(self.config.particle_paths, self.controller.config.num_top_paths)
        self._particle_paths = scene.add_line_segments(
            "/plan/particles", np.zeros((max(count, 1) * (horizon - 1), 2, 3), np.float32),
            colors=(110, 110, 110), thickness=2.0, thickness_units="screen", visible=count > 0)
        self.server.initial_camera.position = (1.3, -0.75, 0.75)
        self.server.initial_camera.look_at = (0.3, 0.15, 0.3)

    def _build_panel(self) -> None:
        gui = self.server.gui
        self._status = gui.add_markdown("starting")
        mode = gui.add_dropdown("task", MODES, initial_value=self._requests.mode)
        pause = gui.add_button("pause / resume")
        reset = gui.add_button("reset")

        @mode.on_update
        def _(event) -> None:
            self.set_mode(mode.value)
            for (name, field), slider in self._sliders.items():
                values = mode_weights(mode.value, self.defaults)
                if field in values.get(name, {}):
                    slider.value = values[name][field]

        @pause.on_click
        def _(event) -> None:
            with self._lock:
                paused = self._requests.paused
            self._request(paused=not paused)

        @reset.on_click
        def _(event) -> None:
            self.reset()

        empty = (np.zeros(2), np.zeros(2))
        terms = list(self.defaults)
        with gui.add_folder("plots"):
            self._plot_costs = gui.add_uplot(
                (np.zeros(2),) + tuple(np.zeros(2) for _ in terms), series=({"label": "t [s]"},) + tuple(
                    {"label": name, "stroke": _colour(i), "width": 1.5} for i, name in enumerate(terms)),
                title="cost terms (mean plan)", aspect=2.2, scales=_STEP_AXIS, legend=_LEGEND)
            self._plot_errors = gui.add_uplot(
                empty + (np.zeros(2),), series=({"label": "t [s]"}, {"label": "position [cm]", "stroke": _colour(0)},
                                                {"label": "orientation [deg]", "stroke": _colour(1)}),
                title="error", aspect=2.2, scales=_STEP_AXIS, legend=_LEGEND)
            self._plot_times = gui.add_uplot(
                empty + (np.zeros(2),), series=({"label": "t [s]"}, {"label": "step [ms]", "stroke": _colour(2)},
                                                {"label": "loop [ms]", "stroke": _colour(3)}),
                title="time per control step", aspect=2.2, scales=_STEP_AXIS, legend=_LEGEND)
        self._sliders = {}
        with gui.add_folder("weights", expand_by_default=False):
            temperature = gui.add_slider("temperature", min=0.05, max=10.0, step=0.05,
                                         initial_value=self.temperature)
            temperature.on_update(lambda event: self.set_temperature(float(temperature.value)))
            initial = {n: dict(f) for n, f in self.defaults.items()}
            for name, fields in mode_weights(self._requests.mode, self.defaults).items():
                initial[name].update(fields)
            for name, fields in self.defaults.items():
                for field, default in fields.items():
                    top = max(4.0 * default, 1.0)
                    slider = gui.add_slider(f"{name}.{field}", min=0.0, max=top, step=top / 200,
                                            initial_value=initial[name][field])
                    slider.on_update(lambda event, n=name, f=field, s=slider: self.set_weight(n, f, float(s.value)))
                    self._sliders[(name, field)] = slider

    def _draw_loop(self) -> None:
        drawn, plotted = None, 0.0
        while not self._stop.is_set():
            with self._stepped:
                if self._latest is drawn and not self._stop.is_set():
                    self._stepped.wait()
                stats, error = self._latest, self._error
            if self._stop.is_set():
                break
            if error is not None:
                self._status.content = f"**control thread failed:** {error!r}"
                break
            if stats is None or stats is drawn:
                continue
            began = time.perf_counter()
            self._draw(stats)
            drawn = stats
            if began - plotted >= 1.0 / self.config.plot_hz:
                self._plot()
                plotted = began
            self._stop.wait(max(0.0, 1.0 / self.config.draw_hz - (time.perf_counter() - began)))

    def _draw(self, stats: LiveStats) -> None:
        for slot, joint in self._urdf_joints:
            self._urdf_config[slot] = stats.joint_positions[joint]
        self._urdf.update_cfg(self._urdf_config)
        self._mean_path.points = _segments(stats.mean_ee_path[None])
        if len(stats.top_ee_paths):
            self._particle_paths.points = _segments(stats.top_ee_paths)
        self._target_marker.position = stats.target_position
        self._status.content = (f"**{stats.mode}**{' (paused)' if stats.paused else ''} · step {stats.step} · "
                                f"error {100 * stats.position_error:.1f} cm / "
                                f"{math.degrees(stats.orientation_error):.1f} deg · "
                                f"step {1000 * stats.step_time:.1f} ms")

    def _plot(self) -> None:
        history = self.history()
        if len(history) < 2:
            return
        dt = self.controller.config.control_dt
        t = np.array([s.step * dt for s in history])
        self._plot_costs.data = (t,) + tuple(np.array([s.term_costs.get(name, 0.0) for s in history])
                                             for name in self.defaults)
        self._plot_errors.data = (t, np.array([100 * s.position_error for s in history]),
                                  np.array([math.degrees(s.orientation_error) for s in history]))
        self._plot_times.data = (t, np.array([1000 * s.step_time for s in history]),
                                 np.array([1000 * s.loop_time for s in history]))


def _segments(paths: np.ndarray) -> np.ndarray:
    """Line segments [k (H - 1), 2, 3] joining consecutive points of paths [k, H, 3]."""
    paths = np.asarray(paths, np.float32)
    return np.stack([paths[:, :-1], paths[:, 1:]], axis=2).reshape(-1, 2, 3)


# the plots' x axis is the time of the episode in seconds, not a date (uPlot's default)
_STEP_AXIS = {"x": {"time": False}}
_LEGEND = {"live": False}  # the series' names only: values under the cursor would make the panel jump
_PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#17becf")


def _colour(index: int) -> str:
    return _PALETTE[index % len(_PALETTE)]
