"""The live viewer: a controller running in the browser; drag the goal, move the obstacle, turn the weights.

    python experiments/live.py                       # Panda, kinematic plant: open http://127.0.0.1:8080/
    python experiments/live.py --robot ur5e --plant mjx --port 8081
    python experiments/live.py --screenshot docs/images/live.png      # a headless Chromium's view, then exit
    python experiments/live.py --measure 300          # step time without and with a browser -> JSON, then exit

The page (storm_jax.viz.live.LiveViewer): the arm (its URDF), the goal as a 6-DoF gizmo, a sphere
obstacle to drag, the mean plan (green) and the best particles' end-effector paths (grey); the side
panel has the task mode (reach / track a moving target / orientation cone), pause / reset, the
weight and temperature sliders (next step, no recompile) and plots of the cost terms, the pose error
and the step time. Ctrl-C stops it. The compile comes first (~30-80 s on a 2-core CPU).

--measure N runs N control steps at the control rate with no browser connected, then N with a
headless Chromium showing the page, and writes the step times (the controller's compiled step, and
the whole loop iteration) to --output (default experiments/measurements/live_viewer_cpu_<date>.json).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from common import add_mpc_arguments

ROBOTS = ("franka_panda", "ur5e")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robot", default="franka_panda", help=f"a shipped robot ({', '.join(ROBOTS)}) or a folder")
    parser.add_argument("--plant", default="kinematic", choices=("kinematic", "mjx"))
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8080, help="0: any free port")
    add_mpc_arguments(parser)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--screenshot", type=Path, help="save a headless Chromium's screenshot of the page, then exit")
    parser.add_argument("--measure", type=int, metavar="STEPS",
                        help="measure the step time without and with a browser (STEPS each), then exit")
    parser.add_argument("--output", type=Path, help="--measure's JSON (default experiments/measurements/"
                                                    "live_viewer_cpu_<date>.json)")
    args = parser.parse_args(argv)
    if not 0 <= args.port < 65536:
        parser.error("--port must be in [0, 65535]")
    if args.measure is not None and args.measure < 10:
        parser.error("--measure needs at least 10 steps")
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import numpy as np  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.runner import config_record, mpc_overrides, run_metadata  # noqa: E402
from storm_jax.viz.browser import HeadlessBrowser, save_png  # noqa: E402
from storm_jax.viz.live import LiveConfig, LiveViewer, live_task  # noqa: E402

# a smaller controller than MPCConfig's default (500 x 30), so that a step fits the 20 ms period
# on a laptop CPU; --particles / --horizon override it
LIVE_SIZE = dict(num_particles=200, horizon=20)
# hides viser's "software WebGL" notice (a headless browser has no GPU) before a screenshot
CLOSE_NOTICES = ("(() => { let closed = 0; for (const e of document.querySelectorAll('*')) {"
                 " if (e.childElementCount || !e.textContent.includes('Software WebGL')) continue;"
                 " let box = e; while (box && !box.querySelector('button')) box = box.parentElement;"
                 " if (box) { box.querySelector('button').click(); closed++; } } return closed; })()")
SCREENSHOT_STEPS = 40  # control steps between the goal's move and the screenshot: the arm on its way


def build_viewer(args, history: int = 250) -> LiveViewer:
    robot = sj.load_robot(args.robot)
    start = robot.configuration("start")
    config = sj.MPCConfig(**{**LIVE_SIZE, **mpc_overrides(args)})
    controller = sj.make_mpc(robot, config, live_task(robot, start))
    from storm_jax import sim

    if args.plant == "mjx":
        plant = sim.make_plant(robot, config.control_dt)
    else:
        plant = sim.make_kinematic_plant(robot.chain, config.control_dt)
    position = np.asarray(sj.link_pose(robot.chain, start)[0], np.float64)
    # the obstacle beside the path from the start to the default goal (10 cm in front): drag it in
    obstacle = (tuple(position + np.array([0.05, -0.2, 0.0])), 0.06)
    return LiveViewer(robot, controller, plant, start, obstacles=[obstacle],
                      config=LiveConfig(host=args.host, port=args.port, history=history), seed=args.seed)


def step_times(stats) -> dict:
    step = np.array([s.step_time for s in stats]) * 1000
    loop = np.array([s.loop_time for s in stats]) * 1000
    return dict(steps=len(stats), step_p50_ms=float(np.median(step)), step_p90_ms=float(np.percentile(step, 90)),
                loop_p50_ms=float(np.median(loop)), loop_p90_ms=float(np.percentile(loop, 90)))


def measure(viewer: LiveViewer, steps: int) -> list[dict]:
    """Rows of step times: `steps` control steps without a browser, then `steps` with one."""
    rows = []

    def run(label: str) -> None:
        first = viewer.latest().step
        viewer.wait_for(lambda s: s.step >= first + steps, max_steps=steps + 1)
        ran = [s for s in viewer.history() if s.step > first]
        rows.append(dict(browser=label, **step_times(ran)))
        print(f"{label:28s} step p50 {rows[-1]['step_p50_ms']:.1f} ms, p90 {rows[-1]['step_p90_ms']:.1f} ms; "
              f"loop p50 {rows[-1]['loop_p50_ms']:.1f} ms", flush=True)

    run("none")
    with HeadlessBrowser() as browser:
        browser.open(viewer.url)
        if not viewer.wait_for_client():
            raise RuntimeError("the headless browser never connected")
        browser.drawn_screenshot()  # the page has loaded and drawn the scene
        run("headless Chromium (drawing)")
    return rows


def main(argv=None) -> int:
    args = parse_args(argv)
    began = time.perf_counter()
    viewer = build_viewer(args, history=max(args.measure or 0, 250))
    print(f"compiling the {args.robot} controller and the {args.plant} plant ...", flush=True)
    viewer.start()
    print(f"serving {viewer.url} ({time.perf_counter() - began:.0f} s to start)", flush=True)
    try:
        if args.screenshot is not None:
            with HeadlessBrowser() as browser:
                browser.open(viewer.url)
                if not viewer.wait_for_client():
                    raise RuntimeError("the headless browser never connected")
                # a drag of the goal, as a user would: the arm reaches for it, and the plots show it
                goal = viewer.latest().ee_position + np.array([0.0, -0.1, -0.08])
                viewer.set_goal(goal)
                moved = viewer.wait_for(lambda s: np.allclose(s.target_position, goal, atol=1e-6), max_steps=5)
                later = viewer.wait_for(lambda s: s.step >= moved.step + SCREENSHOT_STEPS, max_steps=SCREENSHOT_STEPS)
                print(f"goal moved: error {100 * moved.position_error:.1f} cm -> {100 * later.position_error:.1f} cm "
                      f"in {SCREENSHOT_STEPS} steps", flush=True)
                browser.evaluate(CLOSE_NOTICES)
                browser.drawn_screenshot()
                print(f"wrote {save_png(args.screenshot, browser.screenshot())}")
        if args.measure is not None:
            rows = measure(viewer, args.measure)
            dated = f"live_viewer_cpu_{time.strftime('%Y-%m-%d')}.json"
            output = args.output or Path(__file__).resolve().parent / "measurements" / dated
            record = dict(rows=rows, args={k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                          mpc=config_record(viewer.controller.config), control_dt=viewer.controller.config.control_dt,
                          metadata=run_metadata())
            output.parent.mkdir(parents=True, exist_ok=True)
            output.write_text(json.dumps(record, indent=1) + "\n")
            print(f"wrote {output}")
        if args.screenshot is None and args.measure is None:
            print("Ctrl-C stops it", flush=True)
            viewer.wait_for(lambda s: False, max_steps=sys.maxsize)
    except KeyboardInterrupt:
        print("stopped")
    finally:
        viewer.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
