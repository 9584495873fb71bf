"""Adds a robot: from a URDF (mesh or primitive collision geometry) to a robot folder storm_jax loads.

    python experiments/add_robot.py path/to/arm.urdf --output robots/my_arm
    python experiments/add_robot.py robots/ur5e/ur5e_primitives.urdf --output robots/ur5e

Writes into the output folder:

- `<name>.urdf`: the input URDF with its collision geometry replaced by the fitted spheres (what
  the MJX plant collides with, like the Panda's: spheres keep MJX fast and make the plant and the
  controller's collision model one and the same);
- `collision_spheres.json`: the spheres per link (link frame), the primitives they cover, the link
  pairs the self-collision check skips and the fit report (`storm_jax.robot.spheres` fits them: a
  box, cylinder or sphere as it is, a mesh as its convex hull; at most --max-spheres per link);
- `robot.json`: an existing one is kept and only its "urdf" and "collision_spheres" (and the links
  given on the command line) are set; a new one also gets an automatically chosen collision-free
  "start" configuration (unless --start gives it) and, where it has none, the MJX plant's joint
  gains derived from the URDF's masses and inertias (`storm_jax.sim.scene.derived_joint_gains`)
  and the arm's "manipulability_scale" (`storm_jax.robot.kinematics.manipulability_scale`);
- `spheres.png`: every link's spheres over its primitives.

Skipped pairs: MuJoCo's own contact filter already leaves out links of one rigid body and a body
and its parent; of the other link pairs, those whose spheres touch in at least --always-fraction of
random configurations (`link_pair_contact_rates`) overlap by construction and are skipped too.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import xml.etree.ElementTree as ElementTree
from pathlib import Path


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("urdf", type=Path, help="URDF with mesh (STL, OBJ, ...) or box / cylinder / sphere "
                                                "collision geometry")
    parser.add_argument("--output", type=Path, required=True, help="robot folder to write")
    parser.add_argument("--name", help="robot name (default: the URDF's <robot name>)")
    parser.add_argument("--base-link", help="the chain's root (default: robot.json's, else the URDF's root)")
    parser.add_argument("--end-effector-link", help="default: robot.json's, else the deepest link")
    # defaults None: SphereFitConfig's (importing it here would import JAX before --help answers)
    parser.add_argument("--max-spheres", type=int, help="the most spheres per link (default: SphereFitConfig's, 8)")
    parser.add_argument("--max-excess", type=float,
                        help="[m] how far a sphere may poke out of its primitive, unless --max-spheres needs more "
                             "(default: SphereFitConfig's, 0.03)")
    parser.add_argument("--resolution", type=float, help="[m] surface point spacing (default: SphereFitConfig's, 0.005)")
    parser.add_argument("--pair-samples", type=int, default=2000, help="configurations for the skipped pairs")
    parser.add_argument("--always-fraction", type=float, default=0.8,
                        help="skip link pairs in contact in at least this fraction of configurations")
    parser.add_argument("--start", type=float, nargs="+", help="the start configuration (default: robot.json's, "
                                                                "else chosen: collision free, well conditioned)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-plot", action="store_true", help="skip spheres.png")
    parser.add_argument("--rerun", type=Path, help="also write a rerun recording (.rrd) of the spheres over the "
                                                   "primitives, at the start and a few random configurations")
    args = parser.parse_args(argv)
    if not 0 < args.always_fraction <= 1:
        parser.error("--always-fraction must be in (0, 1]")
    if args.pair_samples < 1:
        parser.error("--pair-samples must be >= 1")
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

import numpy as np  # noqa: E402

from storm_jax.robot.chain import load_chain  # noqa: E402
from storm_jax.robot.robot import load_robot  # noqa: E402
from storm_jax.robot.spheres import (  # noqa: E402
    SphereFitConfig,
    fit_link_spheres,
    inside_any,
    primitive_surface_points,
    read_collision_primitives,
    sphere_volume_excess,
)
from storm_jax.sim.checks import link_pair_contact_rates  # noqa: E402


def _number(value: float) -> str:
    return f"{float(value):.6g}"


def spheres_urdf_text(source: Path, spheres: dict[str, np.ndarray], name: str) -> str:
    """The source URDF with every <collision> replaced by the links' spheres; every link stays a
    MuJoCo body (fusestatic off), so the plant's bodies are the chain's links."""
    root = ElementTree.parse(source).getroot()
    root.set("name", name)
    mujoco = root.find("mujoco")
    if mujoco is None:
        mujoco = ElementTree.Element("mujoco")
        root.insert(0, mujoco)
    compiler = mujoco.find("compiler")
    if compiler is None:
        compiler = ElementTree.SubElement(mujoco, "compiler")
    compiler.set("fusestatic", "false")
    for link in root.iter("link"):
        for collision in link.findall("collision"):
            link.remove(collision)
        for x, y, z, radius in spheres.get(link.get("name"), ()):
            collision = ElementTree.SubElement(link, "collision")
            ElementTree.SubElement(collision, "origin", xyz=" ".join(_number(v) for v in (x, y, z)), rpy="0 0 0")
            ElementTree.SubElement(ElementTree.SubElement(collision, "geometry"), "sphere", radius=_number(radius))
    ElementTree.indent(root, space="  ")
    header = f"<!-- Written by experiments/add_robot.py from {source.name}; do not edit by hand. -->\n"
    return '<?xml version="1.0"?>\n' + header + ElementTree.tostring(root, encoding="unicode") + "\n"


def primitive_record(primitive) -> dict:
    record = {"kind": primitive.kind, "size": [round(v, 6) for v in primitive.size],
              "translation": [round(v, 6) for v in primitive.translation.tolist()],
              "rotation": np.round(primitive.rotation, 9).tolist()}
    if primitive.hull is not None:  # a mesh: its hull's size (size: half its bounding box)
        record["hull_vertices"] = len(primitive.hull[0])
    return record


def fit_robot(primitives: dict, config: SphereFitConfig) -> tuple[dict, dict]:
    """({link: spheres [k, 4]}, {link: fit report}): every link fitted and checked on a grid twice
    as fine as the fit's (other points than it covered)."""
    spheres, report = {}, {}
    for link, shapes in primitives.items():
        began = time.perf_counter()
        fit = fit_link_spheres(shapes, config)
        spheres[link] = np.round(fit.spheres, 5)  # as written (10 um): the checks see the files' spheres
        check = np.concatenate([primitive_surface_points(p, config.resolution / 2) for p in shapes])
        excess, covered = sphere_volume_excess(shapes, spheres[link])
        report[link] = {"spheres": len(fit.spheres), "max_excess_m": round(fit.excess, 5),
                        "surface_coverage": float(inside_any(check, spheres[link], 1e-9).mean()),  # round-off
                        "check_points": len(check), "volume_excess": round(excess, 3),
                        "volume_covered": round(covered, 4)}
        row = report[link]
        if fit.excess > config.max_excess + 1e-12:
            print(f"warning: {link}: {config.max_spheres} spheres need an over-approximation of "
                  f"{100 * fit.excess:.1f} cm, more than --max-excess {100 * config.max_excess:.1f} cm "
                  "(raise --max-spheres for a tighter fit)", flush=True)
        print(f"{link}: {row['spheres']} spheres, excess <= {100 * row['max_excess_m']:.1f} cm, surface covered "
              f"{row['surface_coverage']:.2%}, volume excess {row['volume_excess']:.0%} "
              f"({time.perf_counter() - began:.1f} s)", flush=True)
    return spheres, report


def missing_limit_warnings(chain, description: dict) -> list[str]:
    """What the controller does for the joints whose acceleration or jerk limits robot.json lacks
    (a URDF has no field for them)."""
    from storm_jax.config import MPCConfig

    lines = []
    for key in ("acceleration_limits", "jerk_limits"):
        values = np.asarray(getattr(chain, key), np.float64)
        missing = [name for name, value in zip(chain.joint_names, values) if not np.isfinite(value)]
        if not missing:
            continue
        default = (f"the controller clamps sampled accelerations at MPCConfig.max_acceleration "
                   f"({MPCConfig().max_acceleration:g} rad/s^2)" if key == "acceleration_limits" else
                   "the controller limits no jerk (its B-spline samples are smooth; the Franka bridge clips jerk "
                   "with its own limits)")
        lines.append(f"warning: no {key} for joints {', '.join(missing)} (robot.json \"{key}\": [{chain.dof} values] "
                     f"sets them): {default}")
    return lines


def choose_start(robot, skip_pairs, seed: int, candidates: int = 400) -> list[float]:
    """A configuration in the middle half of every joint range, free of self-contact (the skipped
    pairs aside) and of the floor, of the highest manipulability among random candidates."""
    import mujoco

    import jax

    from storm_jax.robot.kinematics import jacobian, link_pose

    chain = robot.chain
    height_and_jacobian = jax.jit(lambda q: (link_pose(chain, q)[0][2], jacobian(chain, q)))
    model = mujoco.MjModel.from_xml_path(robot.urdf_path)
    data = mujoco.MjData(model)
    skipped = {tuple(sorted(pair)) for pair in skip_pairs}
    index = [model.jnt_qposadr[model.joint(name).id] for name in chain.joint_names]
    lower = np.where(np.isfinite(chain.lower_limits), chain.lower_limits, -np.pi)
    upper = np.where(np.isfinite(chain.upper_limits), chain.upper_limits, np.pi)
    middle, half = (lower + upper) / 2, (upper - lower) / 4
    best, best_score = None, -1.0
    for q in np.random.default_rng(seed).uniform(middle - half, middle + half, (candidates, chain.dof)):
        data.qpos[:] = 0.0
        data.qpos[index] = q
        mujoco.mj_forward(model, data)
        touching = {tuple(sorted((model.body(model.geom_bodyid[c.geom[0]]).name,
                                  model.body(model.geom_bodyid[c.geom[1]]).name))) for c in data.contact[:data.ncon]
                    if c.dist < 0}
        moving = model.geom_bodyid > 1  # the body after the world is the root link
        lowest = (data.geom_xpos[moving, 2] - model.geom_size[moving, 0]).min() if moving.any() else 1.0
        if touching - skipped or lowest < 0.02:
            continue
        height, jac = height_and_jacobian(q.astype(np.float32))
        jac = np.asarray(jac, np.float64)  # [6, dof]
        score = float(np.sqrt(max(np.linalg.det(jac @ jac.T if chain.dof >= 6 else jac.T @ jac), 0.0)))
        if float(height) > 0.1 and score > best_score:
            best, best_score = q, score
    if best is None:
        raise ValueError(f"no collision-free start among {candidates} configurations: pass --start")
    return [round(float(v), 4) for v in best]


def plot_spheres(path: Path, primitives: dict, spheres: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    links = list(primitives)
    columns = min(4, len(links))
    rows = -(-len(links) // columns)
    figure = plt.figure(figsize=(3.2 * columns, 3.2 * rows))
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 12), np.linspace(0, np.pi, 7))
    for k, link in enumerate(links):
        axis = figure.add_subplot(rows, columns, k + 1, projection="3d")
        surface = np.concatenate([primitive_surface_points(p, 0.01) for p in primitives[link]])
        axis.scatter(*surface.T, s=1, color="0.3", alpha=0.5)
        for x, y, z, r in spheres[link]:
            axis.plot_wireframe(x + r * np.cos(u) * np.sin(v), y + r * np.sin(u) * np.sin(v), z + r * np.cos(v),
                                color="tab:red", linewidth=0.3, alpha=0.6)
        everything = np.concatenate([surface, spheres[link][:, :3] + spheres[link][:, 3:],
                                     spheres[link][:, :3] - spheres[link][:, 3:]])
        centre, extent = everything.mean(0), np.ptp(everything, 0).max() / 2
        axis.set(xlim=(centre[0] - extent, centre[0] + extent), ylim=(centre[1] - extent, centre[1] + extent),
                 zlim=(centre[2] - extent, centre[2] + extent), title=f"{link}: {len(spheres[link])} spheres")
        axis.tick_params(labelsize=5)
    figure.suptitle("fitted spheres (red) over the collision primitives (grey surface points)")
    figure.tight_layout()
    figure.savefig(path, dpi=80)
    plt.close(figure)


def record_spheres(path: Path, folder: Path, primitives: dict, seed: int, poses: int = 4) -> None:
    """A rerun recording: the start configuration, then `poses` random ones in the joint limits."""
    from storm_jax.robot.spheres import load_spheres
    from storm_jax.viz.rerun_log import record_sphere_fit

    robot = load_robot(folder)
    chain = robot.chain
    lower = np.where(np.isfinite(chain.lower_limits), chain.lower_limits, -np.pi)
    upper = np.where(np.isfinite(chain.upper_limits), chain.upper_limits, np.pi)
    random = np.random.default_rng(seed).uniform(lower, upper, (poses, chain.dof))
    configurations = np.concatenate([robot.configuration("start")[None], random])
    record_sphere_fit(path, chain, load_spheres(chain, robot.spheres_file), primitives, configurations)
    print(f"wrote {path}")


def main(argv=None) -> int:
    args = parse_args(argv)
    config = SphereFitConfig(**{name: value for name, value in (("max_spheres", args.max_spheres),
                                                                ("max_excess", args.max_excess),
                                                                ("resolution", args.resolution)) if value is not None})
    source = args.urdf.resolve()
    primitives = read_collision_primitives(source)  # clear errors first: missing file, meshes, no primitives
    output = args.output
    output.mkdir(parents=True, exist_ok=True)
    description_path = output / "robot.json"
    description = json.loads(description_path.read_text()) if description_path.is_file() else {}
    for key, value in (("base_link", args.base_link), ("end_effector_link", args.end_effector_link)):
        if value is not None:
            description[key] = value
    chain = load_chain(source, description.get("base_link"), description.get("end_effector_link"))
    unknown = sorted(set(primitives) - set(chain.link_names))
    if unknown:
        print(f"note: links {unknown} are not in the chain below {chain.base_link!r}; their spheres are kept "
              "in the files but no cost uses them", flush=True)
    name = args.name or description.get("name") or chain.name
    urdf_name = f"{name}.urdf"
    if (output / urdf_name).resolve() == source:
        raise SystemExit(f"the output URDF {output / urdf_name} would overwrite the input: rename the input")

    started = time.perf_counter()
    spheres, report = fit_robot(primitives, config)
    (output / urdf_name).write_text(spheres_urdf_text(source, spheres, name))
    rates = link_pair_contact_rates(output / urdf_name, args.pair_samples, args.seed)
    skip_pairs = [list(pair) for pair, rate in rates.items() if rate >= args.always_fraction]
    document = {
        "description": "Collision spheres per link (link frame): [x, y, z, radius] in metres, fitted to the "
                       f"primitives of {source.name} by experiments/add_robot.py.",
        "primitives": {link: [primitive_record(p) for p in shapes] for link, shapes in primitives.items()},
        "spheres": {link: s.tolist() for link, s in spheres.items()},
        "skip_pairs": skip_pairs,
        "fit": {"config": {"max_spheres": config.max_spheres, "max_excess_m": config.max_excess,
                           "resolution_m": config.resolution, "candidate_spacing_m": config.candidate_spacing,
                           "coverage_margin_m": config.margin},
                "links": report, "total_spheres": int(sum(len(s) for s in spheres.values())),
                "pair_contact_rates": {f"{a} {b}": round(rate, 4) for (a, b), rate in rates.items()},
                "pair_samples": args.pair_samples, "always_fraction": args.always_fraction},
    }
    (output / "collision_spheres.json").write_text(json.dumps(document, indent=1) + "\n")
    description.setdefault("name", name)
    description["urdf"] = urdf_name
    description["collision_spheres"] = "collision_spheres.json"
    configurations = description.setdefault("configurations", {})
    if args.start is not None:
        configurations["start"] = list(args.start)
    description_path.write_text(json.dumps(description, indent=1) + "\n")
    if "start" not in configurations:
        configurations["start"] = choose_start(load_robot(output), skip_pairs, args.seed)
        description_path.write_text(json.dumps(description, indent=1) + "\n")
        print(f"start configuration (chosen): {configurations['start']}")
    if not args.no_plot:
        plot_spheres(output / "spheres.png", primitives, spheres)
    if args.rerun is not None:
        record_spheres(args.rerun, output, primitives, args.seed)
    print(f"{document['fit']['total_spheres']} spheres on {len(spheres)} links; skipped pairs: "
          f"{', '.join('-'.join(p) for p in skip_pairs) or 'none'}; wrote {output} ({time.perf_counter() - started:.0f} s)")
    robot = load_robot(output)
    if "manipulability_scale" not in description:
        from storm_jax.robot.kinematics import manipulability_scale

        description["manipulability_scale"] = manipulability_scale(robot.chain)
        description_path.write_text(json.dumps(description, indent=1) + "\n")
        print(f"manipulability scale (the arm's typical manipulability over the Panda's, for the manipulability "
              f"cost's threshold): {description['manipulability_scale']}")
    for line in missing_limit_warnings(robot.chain, description):
        print(line, flush=True)
    if "stiffness" not in description or "damping" not in description:
        from storm_jax.sim.scene import derived_joint_gains

        stiffness, damping = derived_joint_gains(robot)
        description.setdefault("stiffness", list(stiffness))
        description.setdefault("damping", list(damping))
        description_path.write_text(json.dumps(description, indent=1) + "\n")
        print(f"plant gains derived from the URDF's masses and inertias (derived_joint_gains): stiffness "
              f"{description['stiffness']} Nm/rad, damping {description['damping']} Nm s/rad")
    return 0


if __name__ == "__main__":
    sys.exit(main())
