"""The package as users install it, not the checkout the tests run from.

A wheel built from the repository must carry the robot descriptions (robots/ ships as
storm_jax/robots/, see pyproject.toml), so a non-editable install loads the Panda and runs a
controller step from any folder; an editable install must keep finding robots/ in its checkout.

Each install goes into a fresh virtual environment outside the repository, created without pip;
a .pth file lists this environment's site-packages for the dependencies (jax, mujoco, ...). Path
entries from a .pth file are not site directories, so this environment's own .pth files (among
them the editable install's finder) are not run there: only the freshly installed storm_jax is
importable. Its python runs from an empty temporary folder with PYTHONPATH and STORM_JAX_ROBOTS
unset.

The wheel is built from a copy of the source tree (what git tracks, plus untracked files it does
not ignore) rather than in place: an in-place build writes build/ and egg-info into the checkout,
and a stale build/lib would carry deleted modules into the wheel.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def run(command, **kwargs) -> str:
    """Runs a command (no timeout: CI machines may be loaded); its output, or a failure showing it."""
    result = subprocess.run([str(c) for c in command], capture_output=True, text=True, **kwargs)
    output = result.stdout + result.stderr
    assert result.returncode == 0, f"{' '.join(map(str, command))} failed ({result.returncode}):\n{output}"
    return output


def clean_env() -> dict[str, str]:
    env = dict(os.environ)
    for name in ("PYTHONPATH", "PYTHONHOME", "STORM_JAX_ROBOTS", "PIP_REQUIRE_VIRTUALENV"):
        env.pop(name, None)
    return env


def source_files() -> list[str]:
    """The repository's files as a fresh clone would have them (plus untracked, unignored ones)."""
    try:
        listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO,
                                capture_output=True, check=True).stdout.decode()
        return [name for name in listed.split("\0") if name and (REPO / name).is_file()]
    except (OSError, subprocess.CalledProcessError):
        # Not a git checkout: what the build reads.
        roots = [REPO / "pyproject.toml", REPO / "README.md", REPO / "storm_jax", REPO / "robots"]
        files = [p for root in roots for p in ([root] if root.is_file() else root.rglob("*")) if p.is_file()]
        return [str(p.relative_to(REPO)) for p in files if "__pycache__" not in p.parts]


@pytest.fixture(scope="module")
def source_copy(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("source") / "storm_jax_src"
    for name in source_files():
        target = root / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, target)
    return root


@pytest.fixture(scope="module")
def wheel(source_copy, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    run([sys.executable, "-m", "pip", "wheel", ".", "--no-deps", "--no-build-isolation", "--no-index",
         "--disable-pip-version-check", "-q", "-w", out], cwd=source_copy, env=clean_env())
    wheels = sorted(out.glob("storm_jax-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def fresh_venv(folder: Path) -> tuple[Path, Path]:
    """(python, site-packages) of a new environment that sees this one's packages but not its
    storm_jax."""
    run([sys.executable, "-m", "venv", "--without-pip", folder])
    python = folder / "bin" / "python"
    site = Path(run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).strip())
    ours = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "storm_jax_test_dependencies.pth").write_text("".join(f"{path}\n" for path in sorted(ours)))
    return python, site


def pip_install(python: Path, *args) -> None:
    run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index",
         "--disable-pip-version-check", "-q", *args], env=clean_env())


# The packages of the extras (pyproject.toml): the core controller must run without any of them.
# Not scipy: jax itself requires it (jax's CPU linear-algebra kernels, e.g. the tracked posture's
# least-squares solve in every step, load scipy's LAPACK), so no installation lacks it.
EXTRA_MODULES = ("mujoco", "rerun", "matplotlib", "tqdm", "optuna", "ray", "franky", "franky_sim", "viser")

# The controller use is kept minimal on purpose: this checks the installation, not the controller.
# The extras' modules are blocked, so the step also shows the core dependencies suffice.
ONE_STEP = f"""
import importlib.abc, sys

class BlockExtras(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {EXTRA_MODULES!r}:
            raise ImportError(f"{{name}} is an extra: blocked to show the core runs without it")

sys.meta_path.insert(0, BlockExtras())
import jax
import storm_jax as sj
from storm_jax.robot import load_robot

robot = load_robot("franka_panda")
c = sj.make_mpc(robot.chain, sj.MPCConfig(num_particles=32, horizon=8, iterations=1))
p = c.init(sj.make_state(robot.configuration("start")), sj.make_goal(robot.chain, [0.4, 0.0, 0.5]), jax.random.key(0))
c.step(sj.make_state(robot.configuration("start")), p)
print("PACKAGE", sj.__file__)
print("ROBOTS", sj.robots_dir())
print("URDF", robot.urdf_path)
"""


def reported(output: str, key: str) -> Path:
    lines = [line.split(" ", 1)[1] for line in output.splitlines() if line.startswith(key + " ")]
    assert len(lines) == 1, output
    return Path(lines[0]).resolve()


def test_wheel_ships_every_subpackage_and_robot_file(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    packages = sorted(p.parent.relative_to(REPO).as_posix() for p in (REPO / "storm_jax").rglob("__init__.py"))
    missing = [package for package in packages if f"{package}/__init__.py" not in names]
    assert not missing, f"subpackages missing from the wheel (add them to pyproject.toml's packages): {missing}"
    robot_files = [p.relative_to(REPO / "robots").as_posix() for p in (REPO / "robots").rglob("*")
                   if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"]
    assert "franka_panda/robot.json" in robot_files
    missing = [name for name in robot_files if f"storm_jax/robots/{name}" not in names]
    assert not missing, f"robot files missing from the wheel: {missing}"
    assert not [name for name in names if name.endswith(".pyc") or name.startswith("robots/")]


def test_installed_wheel_loads_the_panda_and_steps_from_anywhere(wheel, tmp_path):
    python, site = fresh_venv(tmp_path / "venv")
    pip_install(python, wheel)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    output = run([python, "-c", ONE_STEP], cwd=elsewhere, env=clean_env())
    package = reported(output, "PACKAGE")
    assert package.is_relative_to(site.resolve()) and not package.is_relative_to(REPO), package
    assert reported(output, "ROBOTS") == (site / "storm_jax" / "robots").resolve()
    assert reported(output, "URDF") == (site / "storm_jax" / "robots" / "franka_panda" / "panda.urdf").resolve()


def test_core_dependencies_are_minimal_and_dev_holds_every_extra():
    """The quick start installs `.[dev]`: it must bring every extra's packages; the core carries
    only what the controller imports (ONE_STEP above runs with the extras' modules blocked)."""
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    names = [requirement.split(">")[0].split("<")[0].split("=")[0] for requirement in project["dependencies"]]
    assert names == ["numpy", "jax", "jaxlib", "flax", "yourdfpy", "optax", "orbax-checkpoint"]
    # the last is no package the core imports: only a cap on flax's own dependency (an upper bound alone)
    cap = project["dependencies"][-1]
    assert cap.startswith("orbax-checkpoint<") and ">" not in cap and "=" not in cap.replace("<=", "<"), cap
    extras = project["optional-dependencies"]
    for extra in ("sim", "experiments", "docs", "tune", "franka", "franka-sim", "viewer"):
        missing = [requirement for requirement in extras[extra] if requirement not in extras["dev"]]
        assert not missing, f"dev lacks {extra}'s {missing}"


def test_editable_install_finds_the_checkouts_robots(source_copy, tmp_path):
    # On a copy: an editable install writes egg-info into the source folder.
    python, _ = fresh_venv(tmp_path / "venv")
    pip_install(python, "--no-build-isolation", "-e", source_copy)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    code = ("import storm_jax, storm_jax.robot.assets as a; from storm_jax.robot import load_robot; "
            "print('PACKAGE', storm_jax.__file__); print('ROBOTS', a.robots_dir()); "
            "print('URDF', load_robot('point_robot').urdf_path)")
    output = run([python, "-c", code], cwd=elsewhere, env=clean_env())
    assert reported(output, "PACKAGE") == (source_copy / "storm_jax" / "__init__.py").resolve()
    assert reported(output, "ROBOTS") == (source_copy / "robots").resolve()
    assert reported(output, "URDF") == (source_copy / "robots" / "planar" / "point_robot.urdf").resolve()
