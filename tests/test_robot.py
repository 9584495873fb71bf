"""Tests for storm_jax.robot (chain loading, kinematics) against independent oracles.

Oracles: MuJoCo's C kinematics (`mj_kinematics`, `mj_jacBody`, float64) and yourdfpy's scene-graph
FK (float64), both reading the same URDF files; plus `jax.jacfwd` of our own FK and finite
differences. Our FK runs in float32, so tolerances are float32-sized: 1e-5 m / 1e-5 rad for poses,
1e-4 for Jacobians.

Every batched check jits one `vmap`ped function per robot (module-scoped fixtures), so the whole
file compiles each kinematics function once.
"""

import importlib.util
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import yourdfpy

from storm_jax.robot.assets import PANDA_URDF, PLANAR_ARM_URDF, robot_file
from storm_jax.robot.robot import load_robot
from storm_jax.robot import kinematics as K
from storm_jax.robot import load_robot
from storm_jax.robot.chain import load_chain

POS_TOL = 1e-5  # metres
ROT_TOL = 1e-5  # radians
JAC_TOL = 1e-4

# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------


def rotation_angle(r_a, r_b):
    """Angle [..] of R_a^T R_b, robust near 0 and pi: atan2(|vee(skew part)|, (trace - 1) / 2)."""
    r = np.einsum("...ji,...jk->...ik", np.asarray(r_a, np.float64), np.asarray(r_b, np.float64))
    vee = 0.5 * np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    cos = 0.5 * (np.trace(r, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(np.linalg.norm(vee, axis=-1), cos)


def vee(skew):
    """[.., 3, 3] (approximately) skew-symmetric -> [.., 3], using the skew part."""
    s = 0.5 * (skew - np.swapaxes(skew, -1, -2))
    return np.stack([s[..., 2, 1], s[..., 0, 2], s[..., 1, 0]], -1)


def random_configs(chain, count, seed):
    """Uniform in the joint limits; infinite (continuous) limits are sampled in [-pi, pi]."""
    rng = np.random.default_rng(seed)
    lower = np.asarray(chain.lower_limits, np.float64)
    upper = np.asarray(chain.upper_limits, np.float64)
    lower = np.where(np.isfinite(lower), lower, -np.pi)
    upper = np.where(np.isfinite(upper), upper, np.pi)
    # float32 for our FK; the oracles get exactly the same (float32-representable) values.
    return rng.uniform(lower, upper, size=(count, chain.dof)).astype(np.float32)


class MujocoOracle:
    """MuJoCo's float64 kinematics for a URDF; bodies are named like the URDF links."""

    def __init__(self, urdf_path, chain):
        self.model = mujoco.MjModel.from_xml_path(str(urdf_path))
        self.data = mujoco.MjData(self.model)
        self.chain = chain
        joint_names = [self.model.joint(i).name for i in range(self.model.njnt)]
        # MuJoCo's qpos order is the URDF joint order; our controlled joints are a prefix of it
        # for the robots here (the Panda's fingers come last and stay at 0).
        self.qpos_index = np.array([self.model.jnt_qposadr[joint_names.index(n)] for n in chain.joint_names])
        self.dof_index = np.array([self.model.jnt_dofadr[joint_names.index(n)] for n in chain.joint_names])
        self.body_ids = np.array([self.model.body(name).id for name in chain.link_names])

    def set(self, q):
        self.data.qpos[:] = 0.0
        self.data.qpos[self.qpos_index] = np.asarray(q, np.float64)
        mujoco.mj_kinematics(self.model, self.data)

    def poses(self, q):
        """Positions [links, 3] and rotations [links, 3, 3] in the base-link frame."""
        self.set(q)
        base_p = self.data.xpos[self.body_ids[0]].copy()
        base_r = self.data.xmat[self.body_ids[0]].reshape(3, 3).copy()
        p = self.data.xpos[self.body_ids]
        r = self.data.xmat[self.body_ids].reshape(-1, 3, 3)
        return (p - base_p) @ base_r, np.einsum("ji,njk->nik", base_r, r)

    def jacobian(self, q, link):
        """[6, dof] geometric Jacobian of a body origin (base frame == world here)."""
        self.set(q)
        mujoco.mj_comPos(self.model, self.data)
        jacp = np.zeros((3, self.model.nv))
        jacr = np.zeros((3, self.model.nv))
        mujoco.mj_jacBody(self.model, self.data, jacp, jacr, self.model.body(link).id)
        return np.concatenate([jacp, jacr])[:, self.dof_index]


class YourdfpyOracle:
    def __init__(self, urdf_path, chain):
        self.urdf = yourdfpy.URDF.load(str(urdf_path), build_scene_graph=True, load_meshes=False)
        self.chain = chain
        actuated = list(self.urdf.actuated_joint_names)
        self.index = np.array([actuated.index(n) for n in chain.joint_names])
        self.size = len(actuated)

    def poses(self, q):
        cfg = np.zeros(self.size)
        cfg[self.index] = np.asarray(q, np.float64)
        self.urdf.update_cfg(cfg)
        transforms = np.stack([self.urdf.get_transform(link, self.chain.base_link) for link in self.chain.link_names])
        return transforms[:, :3, 3], transforms[:, :3, :3]


def batched(fn):
    return jax.jit(jax.vmap(fn))


# --------------------------------------------------------------------------
# fixtures: chains, oracles, one jitted batched FK per robot
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def panda():
    return load_robot("franka_panda").chain


@pytest.fixture(scope="module")
def planar():
    return load_robot("planar_arm").chain


@pytest.fixture(scope="module")
def point():
    return load_robot("point_robot").chain


@pytest.fixture(scope="module")
def ur5e():
    return load_robot("ur5e").chain


def urdf_path(robot: str) -> Path:
    """The URDF a test robot's chain is loaded from."""
    if robot == "ur5e":
        return Path(load_robot("ur5e").urdf_path)
    return robot_file(*{"panda": PANDA_URDF, "planar": PLANAR_ARM_URDF}[robot])


ROBOTS = ("panda", "planar", "ur5e")
SEEDS = {"panda": 1, "planar": 2, "ur5e": 3}  # per robot: a different draw of random configurations


@pytest.fixture(scope="module")
def chains(panda, planar, ur5e):
    return {"panda": panda, "planar": planar, "ur5e": ur5e}


@pytest.fixture(scope="module")
def mj(chains):
    return {name: MujocoOracle(urdf_path(name), chains[name]) for name in ROBOTS}


@pytest.fixture(scope="module")
def fk(chains):
    """Jitted vmap of forward_kinematics per robot: [batch, dof] -> positions, rotations."""
    return {name: batched(lambda q, c=chain: K.forward_kinematics(c, q)) for name, chain in chains.items()}


@pytest.fixture(scope="module")
def pose_jac(chains):
    """Jitted, vmapped: all-link FK, the FK's jacfwd (positions and rotations) and our geometric
    Jacobians of the links in JAC_LINKS, from one compile per robot."""

    def make(chain, links):
        def fn(q):
            poses = K.forward_kinematics(chain, q)
            dp, dr = jax.jacfwd(lambda x: tuple(K.forward_kinematics(chain, x)))(q)
            jac = jnp.stack([K.jacobian(chain, q, link) for link in links])
            return poses.positions, poses.rotations, dp, dr, jac

        return batched(fn)

    return {name: make(chains[name], JAC_LINKS[name]) for name in chains}


JAC_LINKS = {
    "panda": ["panda_tcp", "panda_link8", "panda_link4", "panda_link2", "panda_leftfinger"],
    "planar": ["tool", "slider", "link2", "marker"],
    "ur5e": ["tool0", "wrist_2_link", "forearm_link", "shoulder_link"],
}

# --------------------------------------------------------------------------
# 1, 2: FK of every link vs MuJoCo and yourdfpy
# --------------------------------------------------------------------------


@pytest.mark.parametrize("robot", ROBOTS)
def test_fk_matches_mujoco_and_yourdfpy(robot, chains, mj, fk):
    chain = chains[robot]
    qs = random_configs(chain, 1000, seed=SEEDS[robot])
    positions, rotations = jax.device_get(fk[robot](jnp.asarray(qs)))
    assert positions.shape == (1000, chain.num_links, 3) and positions.dtype == np.float32
    # yourdfpy takes ~1 ms per configuration, so all 1,000 fit in the time budget.
    ydf = YourdfpyOracle(urdf_path(robot), chain)
    for name, oracle in (("mujoco", mj[robot]), ("yourdfpy", ydf)):
        ref_p, ref_r = map(np.stack, zip(*(oracle.poses(q) for q in qs)))
        pos_err = np.linalg.norm(positions - ref_p, axis=-1)
        rot_err = rotation_angle(rotations, ref_r)
        worst = np.unravel_index(np.argmax(pos_err), pos_err.shape)
        assert pos_err.max() < POS_TOL, (name, chain.link_names[worst[1]], pos_err.max())
        worst = np.unravel_index(np.argmax(rot_err), rot_err.shape)
        assert rot_err.max() < ROT_TOL, (name, chain.link_names[worst[1]], rot_err.max())
    # the rotations we return are orthonormal to float32 precision
    eye_err = np.abs(np.einsum("bnji,bnjk->bnik", rotations, rotations) - np.eye(3)).max()
    assert eye_err < 1e-5


def test_planar_chain_structure(planar):
    assert set(planar.link_names) == {"base", "link1", "link2", "link3", "slider", "tool", "marker"}
    assert planar.joint_names == ("shoulder", "elbow", "wrist", "slide")
    assert np.isinf(planar.lower_limits[0]) and np.isinf(planar.upper_limits[0])  # continuous
    # topological order and the branch: marker hangs off link2, beside link3
    names = planar.link_names
    for i, parent in enumerate(planar.parents):
        assert parent < i
    assert names[planar.parents[names.index("marker")]] == "link2"
    assert names[planar.parents[names.index("link3")]] == "link2"


# --------------------------------------------------------------------------
# 3: Jacobians vs mj_jacBody and jacfwd of the FK
# --------------------------------------------------------------------------


@pytest.mark.parametrize("robot", ROBOTS)
def test_jacobian_matches_mujoco_and_autodiff(robot, chains, mj, pose_jac):
    chain = chains[robot]
    links = JAC_LINKS[robot]
    qs = random_configs(chain, 50, seed=SEEDS[robot] + 2)
    _, rotations, dp, dr, jac = jax.device_get(pose_jac[robot](jnp.asarray(qs)))
    assert jac.shape == (50, len(links), 6, chain.dof)
    for k, link in enumerate(links):
        index = chain.link_index(link)
        ref = np.stack([mj[robot].jacobian(q, link) for q in qs])
        np.testing.assert_allclose(jac[:, k], ref, atol=JAC_TOL, err_msg=f"{link} vs mj_jacBody")
        # linear rows: d p / d q
        np.testing.assert_allclose(jac[:, k, :3], dp[:, index], atol=JAC_TOL, err_msg=f"{link} vs jacfwd")
        # angular rows: column j is vee(dR/dq_j R^T)
        omega = vee(np.einsum("bijd,bkj->bdik", dr[:, index], rotations[:, index]))  # [b, dof, 3]
        np.testing.assert_allclose(jac[:, k, 3:], np.swapaxes(omega, 1, 2), atol=JAC_TOL,
                                   err_msg=f"{link} angular vs jacfwd")
    # the default link of jacobian() is the end-effector
    q = jnp.asarray(qs[0])
    np.testing.assert_array_equal(K.jacobian(chain, q), K.jacobian(chain, q, chain.end_effector_link))


def test_pose_and_jacobian_and_link_pose_agree(panda, pose_jac):
    qs = random_configs(panda, 4, seed=5)
    positions, rotations, _, _, jac = jax.device_get(pose_jac["panda"](jnp.asarray(qs)))
    fn = jax.jit(jax.vmap(lambda q: K.pose_and_jacobian(panda, q, "panda_link4")))
    p, r, j = jax.device_get(fn(jnp.asarray(qs)))
    index = panda.link_index("panda_link4")
    np.testing.assert_allclose(p, positions[:, index], atol=1e-6)
    np.testing.assert_allclose(r, rotations[:, index], atol=1e-6)
    np.testing.assert_allclose(j, jac[:, JAC_LINKS["panda"].index("panda_link4")], atol=1e-6)
    p_ee, r_ee = K.link_pose(panda, jnp.asarray(qs[0]))  # default: the end-effector (panda_tcp)
    np.testing.assert_allclose(p_ee, positions[0, panda.end_effector], atol=1e-6)
    np.testing.assert_allclose(r_ee, rotations[0, panda.end_effector], atol=1e-6)


# --------------------------------------------------------------------------
# 4: link velocity and acceleration vs float64 finite differences of MuJoCo
# --------------------------------------------------------------------------


def _mj_pose(oracle, q, link):
    oracle.set(q)
    body = oracle.model.body(link).id
    return oracle.data.xpos[body].copy(), oracle.data.xmat[body].reshape(3, 3).copy()


@pytest.mark.parametrize("robot,link", [("panda", "panda_tcp"), ("panda", "panda_link5"), ("planar", "tool"),
                                        ("planar", "marker"), ("ur5e", "tool0")])
def test_link_velocity_and_acceleration_match_finite_differences(robot, link, chains, mj):
    chain, oracle = chains[robot], mj[robot]
    rng = np.random.default_rng(6)
    qs = random_configs(chain, 10, seed=7).astype(np.float64)
    qds = rng.uniform(-1.0, 1.0, size=qs.shape).astype(np.float32).astype(np.float64)
    qdds = rng.uniform(-2.0, 2.0, size=qs.shape).astype(np.float32).astype(np.float64)
    vel_fn = jax.jit(jax.vmap(lambda q, qd: K.link_velocity(chain, q, qd, link)))
    acc_fn = jax.jit(jax.vmap(lambda q, qd, qdd: K.link_acceleration(chain, q, qd, qdd, link)))
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    vel = np.asarray(vel_fn(f32(qs), f32(qds)))
    acc = np.asarray(acc_fn(f32(qs), f32(qds), f32(qdds)))
    h = 1e-4
    # Central differences in float64: truncation error ~h^2 |d^3 p/dt^3| ~ 1e-8 for these speeds,
    # round-off ~1e-16 / h^2 = 1e-8 for the second difference; our float32 values are good to ~1e-5,
    # so the tolerance is 1e-4 (m/s, rad/s, m/s^2, rad/s^2).
    tol = 1e-4
    for q, qd, qdd, v, a in zip(qs, qds, qdds, vel, acc):
        # velocity along q + t qd
        p_plus, r_plus = _mj_pose(oracle, q + h * qd, link)
        p_minus, r_minus = _mj_pose(oracle, q - h * qd, link)
        _, r_0 = _mj_pose(oracle, q, link)
        np.testing.assert_allclose(v[:3], (p_plus - p_minus) / (2 * h), atol=tol)
        np.testing.assert_allclose(v[3:], vee((r_plus - r_minus) / (2 * h) @ r_0.T), atol=tol)
        # acceleration along q(t) = q + qd t + qdd t^2 / 2
        q_of = lambda t: q + qd * t + 0.5 * qdd * t * t  # noqa: E731
        p_f, _ = _mj_pose(oracle, q_of(h), link)
        p_0, _ = _mj_pose(oracle, q_of(0.0), link)
        p_b, _ = _mj_pose(oracle, q_of(-h), link)
        np.testing.assert_allclose(a[:3], (p_f - 2 * p_0 + p_b) / h**2, atol=tol)
        omega_f = oracle.jacobian(q_of(h), link)[3:] @ (qd + qdd * h)
        omega_b = oracle.jacobian(q_of(-h), link)[3:] @ (qd - qdd * h)
        np.testing.assert_allclose(a[3:], (omega_f - omega_b) / (2 * h), atol=tol)


# --------------------------------------------------------------------------
# 5: one code path for every robot; vmap == loop
# --------------------------------------------------------------------------


def test_point_robot_jacobian(point):
    assert point.dof == 2 and point.joint_names == ("x", "y")
    q = jnp.asarray([0.3, -0.7], jnp.float32)
    expected = np.zeros((6, 2))
    expected[0, 0] = expected[1, 1] = 1.0
    np.testing.assert_allclose(K.jacobian(point, q), expected, atol=1e-7)
    np.testing.assert_allclose(K.link_pose(point, q)[0], [0.3, -0.7, 0.0], atol=1e-7)
    np.testing.assert_allclose(K.link_acceleration(point, q, q, jnp.asarray([1.0, 2.0])),
                               [1.0, 2.0, 0, 0, 0, 0], atol=1e-6)


@pytest.mark.parametrize("robot", ROBOTS)
def test_vmap_equals_loop(robot, chains, fk):
    chain = chains[robot]
    qs = random_configs(chain, 3, seed=8)
    positions, rotations = fk[robot](jnp.asarray(qs))
    for q, p, r in zip(qs, positions, rotations):
        single = K.forward_kinematics(chain, jnp.asarray(q))  # un-jitted, one configuration
        np.testing.assert_allclose(single.positions, p, atol=1e-6)
        np.testing.assert_allclose(single.rotations, r, atol=1e-6)


# --------------------------------------------------------------------------
# 6: bad inputs get clear errors before anything is traced
# --------------------------------------------------------------------------


def test_missing_and_malformed_urdf(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_chain(tmp_path / "nothing.urdf")
    broken = tmp_path / "broken.urdf"
    broken.write_text('<?xml version="1.0"?>\n<robot name="x"><link name="a"></robot')
    with pytest.raises(ValueError, match="broken.urdf"):
        load_chain(broken)


def test_bad_links():
    urdf = robot_file(*PANDA_URDF)
    with pytest.raises(ValueError, match=r"unknown base link 'nope'.*links: panda_link0, panda_link1"):
        load_chain(urdf, "nope", "panda_tcp")
    with pytest.raises(ValueError, match=r"unknown end-effector link 'nope'.*links: panda_link0"):
        load_chain(urdf, "panda_link0", "nope")
    with pytest.raises(ValueError, match="'panda_link2' is not downstream of base link 'panda_link4'"):
        load_chain(urdf, "panda_link4", "panda_link2")


def test_bad_joint_vectors(panda):
    with pytest.raises(ValueError, match=r"shape \(7,\).*got \(6,\)"):
        K.forward_kinematics(panda, jnp.zeros(6))
    with pytest.raises(ValueError, match=r"shape \(7,\).*use jax.vmap"):
        K.jacobian(panda, jnp.zeros((2, 7)))
    with pytest.raises(TypeError, match="floating point.*int"):
        K.forward_kinematics(panda, np.zeros(7, dtype=np.int32))
    with pytest.raises(TypeError, match="floating point"):
        K.forward_kinematics(panda, [0, 0, 0, 0, 0, 0, 0])  # a list of Python ints
    q = np.zeros(7, np.float32)
    q[3] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        K.forward_kinematics(panda, q)
    with pytest.raises(ValueError, match="joint_velocities.*NaN or inf"):
        K.link_velocity(panda, np.zeros(7, np.float32), np.full(7, np.inf, np.float32))
    with pytest.raises(ValueError, match=r"unknown link 'panda_link9'.*links: panda_link0"):
        K.jacobian(panda, np.zeros(7, np.float32), "panda_link9")
    # the shape check is static, so it also fires (as a ValueError) while jit traces
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        jax.jit(lambda q: K.forward_kinematics(panda, q))(jnp.zeros(5))


# --------------------------------------------------------------------------
# 7, 8: the committed robot files; collision spheres
# --------------------------------------------------------------------------


@pytest.mark.parametrize("folder,documents", [
    ("franka_panda", {"panda.urdf", "collision_spheres.json", "robot.json"}),
    ("ur5e", {"ur5e_primitives.urdf", "robot.json"}),
    ("franka_fr3", {"fr3_primitives.urdf", "robot.json"}),
])
def test_committed_robot_files_are_up_to_date(folder, documents):
    script = robot_file(folder, "build_description.py")
    spec = importlib.util.spec_from_file_location(f"{folder}_build_description", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert set(module.DOCUMENTS) == documents
    for name, text in module.DOCUMENTS.items():
        committed = (script.parent / name).read_text()
        assert text() == committed, f"{name} is stale: run python {script}"


@pytest.mark.parametrize("robot,name", [("panda", "franka_panda"), ("ur5e", "ur5e")])
def test_collision_spheres_sit_on_their_links(robot, name, chains, mj, fk):
    chain = chains[robot]
    doc = json.loads(Path(load_robot(name).spheres_file).read_text())
    spheres = doc["spheres"]
    links, local, radii = [], [], []
    for link, items in spheres.items():
        assert link in chain.link_names, link
        for x, y, z, r in items:
            links.append(chain.link_index(link))
            local.append((x, y, z))
            radii.append(r)
    local = jnp.asarray(local, jnp.float32)
    for pair in doc["skip_pairs"]:
        assert all(link in spheres for link in pair), pair
    qs = random_configs(chain, 5, seed=9)
    positions, rotations = fk[robot](jnp.asarray(qs))
    oracle = mj[robot]
    for q, p, r in zip(qs, positions, rotations):
        centres = np.asarray(K.transform_points(p, r, links, local))
        assert centres.shape == (len(links), 3)
        assert np.all(np.linalg.norm(centres - np.asarray(p)[links], axis=-1) < 0.5)
        # The URDF carries the same spheres as collision geoms, in the same order: MuJoCo places
        # them (float64) where transform_points does.
        oracle.set(q)
        geoms = [g for g in range(oracle.model.ngeom) if oracle.model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE]
        np.testing.assert_allclose(centres, oracle.data.geom_xpos[geoms], atol=POS_TOL)
        np.testing.assert_allclose(oracle.model.geom_size[geoms, 0], radii)
        np.testing.assert_array_equal(oracle.model.geom_bodyid[geoms], oracle.body_ids[links])


# --------------------------------------------------------------------------
# 9: absolute sanity checks of the published parameters
# --------------------------------------------------------------------------


def test_start_configuration_tcp(panda, mj):
    meta = json.loads(robot_file("franka_panda", "robot.json").read_text())
    start = np.asarray(meta["configurations"]["start"], np.float32)
    ready = np.asarray(meta["configurations"]["ready"], np.float32)
    for q in (start, ready):
        assert np.all(q >= np.asarray(panda.lower_limits)) and np.all(q <= np.asarray(panda.upper_limits))
        p, r = K.link_pose(panda, jnp.asarray(q))
        ref_p, ref_r = mj["panda"].poses(q)
        np.testing.assert_allclose(p, ref_p[panda.end_effector], atol=POS_TOL)
        assert rotation_angle(r, ref_r[panda.end_effector]) < ROT_TOL
    assert meta["base_link"] == panda.base_link and meta["end_effector_link"] == panda.end_effector_link
    np.testing.assert_allclose(panda.acceleration_limits, meta["acceleration_limits"])
    np.testing.assert_allclose(panda.jerk_limits, meta["jerk_limits"])


def test_flange_at_zero_configuration(panda, mj):
    """q = 0 (joint 4 outside its limit; FK does not check limits): the flange is at
    x = a7 = 0.088, z = d1 + d3 + d5 - d_flange = 0.333 + 0.316 + 0.384 - 0.107 = 0.926,
    pointing down (z axis -z)."""
    expected = np.array([0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107])
    flange = panda.link_index("panda_link8")
    ours = K.forward_kinematics(panda, jnp.zeros(7, jnp.float32))
    np.testing.assert_allclose(ours.positions[flange], expected, atol=POS_TOL)
    np.testing.assert_allclose(np.asarray(ours.rotations[flange])[:, 2], [0, 0, -1], atol=1e-6)
    mj_p, _ = mj["panda"].poses(np.zeros(7))  # mj_kinematics ignores joint ranges
    np.testing.assert_allclose(mj_p[flange], expected, atol=1e-9)
    ydf = yourdfpy.URDF.load(str(robot_file(*PANDA_URDF)), build_scene_graph=True, load_meshes=False)
    ydf.update_cfg(np.zeros(len(ydf.actuated_joint_names)))
    np.testing.assert_allclose(ydf.get_transform("panda_link8", "panda_link0")[:3, 3], expected, atol=1e-9)
    # the TCP is 0.1034 m further along the flange axis
    np.testing.assert_allclose(ours.positions[panda.end_effector], expected - [0, 0, 0.1034], atol=POS_TOL)


# --------------------------------------------------------------------------
# 10: Robot / load_robot: the chain plus its robot.json facts
# --------------------------------------------------------------------------


def test_panda_robot_carries_its_robot_json(panda):
    from storm_jax.robot import Robot, load_robot

    robot = load_robot("franka_panda")
    meta = json.loads(robot_file("franka_panda", "robot.json").read_text())
    assert isinstance(robot, Robot) and robot.name == "franka_panda" and robot.dof == 7
    assert robot.joint_names == panda.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    assert (robot.base_link, robot.end_effector_link) == ("panda_link0", "panda_tcp")
    assert robot.urdf_path == str(robot_file(*PANDA_URDF))
    assert robot.spheres_file == str(robot_file("franka_panda", "collision_spheres.json"))
    assert robot.self_collision_net_file == str(robot_file("franka_panda", "self_collision_net.npz"))
    # the data of those files, loaded once: the spheres and their pairs, the learned net
    per_link = json.loads(Path(robot.spheres_file).read_text())["spheres"]
    assert len(robot.collision_model.spheres.radii) == sum(len(spheres) for spheres in per_link.values())
    assert len(robot.collision_model.pair_first) == 2081
    assert robot.self_collision_net.lower.shape == (7,)
    assert robot.static_links == ("panda_link0",)
    # Franka's joint impedance example gains (libfranka), now data in robot.json
    assert robot.stiffness == (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0) == tuple(meta["stiffness"])
    assert robot.damping == (50.0, 50.0, 50.0, 20.0, 20.0, 20.0, 10.0) == tuple(meta["damping"])
    assert robot.configuration_names == tuple(meta["configurations"]) == ("start", "ready")
    for name, q in meta["configurations"].items():
        got = robot.configuration(name)
        assert got.dtype == np.float32 and got.shape == (7,)
        np.testing.assert_array_equal(got, np.asarray(q, np.float32))
    got[0] = 99.0  # a fresh copy each call
    assert robot.configuration("ready")[0] == np.float32(meta["configurations"]["ready"][0])
    # the same chain as load_robot's, leaf for leaf
    for ours, theirs in zip(jax.tree.leaves(robot.chain), jax.tree.leaves(panda)):
        np.testing.assert_array_equal(ours, theirs)
    assert jax.tree.structure(robot.chain) == jax.tree.structure(panda)
    assert "franka_panda" in repr(robot) and "origin_rotation" not in repr(robot)


def test_robot_is_a_pytree_with_hashable_static_facts():
    from storm_jax.robot import load_robot

    robot = load_robot("franka_panda")
    leaves, treedef = jax.tree.flatten(robot)
    assert len(leaves) == len(jax.tree.leaves(robot.chain))  # only the chain's arrays are leaves
    hash(treedef)
    assert jax.tree.unflatten(treedef, leaves).stiffness == robot.stiffness
    # a jitted function takes the robot whole; static facts are usable while tracing
    tcp = jax.jit(lambda r, q: K.link_pose(r.chain, q)[0] + 0.0 * len(r.static_links))(
        robot, jnp.asarray(robot.configuration("start")))
    np.testing.assert_allclose(tcp, K.link_pose(robot.chain, jnp.asarray(robot.configuration("start")))[0], atol=1e-6)
    # end-effector swap keeps every fact
    flange = robot.with_end_effector("panda_link8")
    assert flange.end_effector_link == "panda_link8" and flange.configurations == robot.configurations


def test_planar_robots_load_by_name(planar, point):
    from storm_jax.robot import load_robot

    arm, dot = load_robot("planar_arm"), load_robot("point_robot")
    assert arm.name == "planar_arm" and arm.joint_names == planar.joint_names and arm.dof == 4
    assert (arm.base_link, arm.end_effector_link) == ("base", "tool")
    assert dot.name == "point_robot" and dot.joint_names == point.joint_names == ("x", "y")
    assert (dot.base_link, dot.end_effector_link) == ("world_base", "point")
    for robot in (arm, dot):
        assert robot.stiffness is None and robot.damping is None and robot.spheres_file is None
        assert robot.self_collision_net_file is None and robot.configurations == () and robot.static_links == ()
        assert robot.collision_model is None and robot.self_collision_net is None
    with pytest.raises(KeyError, match=r"robot 'planar_arm' has no configuration 'start'; known configurations: none"):
        arm.configuration("start")


def test_load_robot_from_folder_json_and_urdf_paths(tmp_path):
    from storm_jax.robot import load_robot

    by_name = load_robot("franka_panda")
    folder = robot_file("franka_panda")
    for source in (folder, str(folder), folder / "robot.json", folder / "panda.urdf"):
        robot = load_robot(source)
        # the same static facts (the treedef holds them) and the same chain arrays
        assert jax.tree.structure(robot) == jax.tree.structure(by_name), source
        for ours, theirs in zip(jax.tree.leaves(robot), jax.tree.leaves(by_name)):
            np.testing.assert_array_equal(ours, theirs)
    # A copied folder with its own robot.json (paths resolve relative to the json).
    copy = tmp_path / "my_panda"
    copy.mkdir()
    for name in ("panda.urdf", "robot.json", "collision_spheres.json", "self_collision_net.npz"):
        (copy / name).write_bytes((folder / name).read_bytes())
    robot = load_robot(copy, end_effector_link="panda_link8")
    assert robot.urdf_path == str(copy / "panda.urdf") and robot.spheres_file == str(copy / "collision_spheres.json")
    assert robot.end_effector_link == "panda_link8" and robot.stiffness == by_name.stiffness
    # A folder with exactly one URDF and no robot.json: the bare URDF (no facts beyond the file).
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "arm.urdf").write_bytes(robot_file(*PLANAR_ARM_URDF).read_bytes())
    robot = load_robot(bare)
    assert robot.joint_names == ("shoulder", "elbow", "wrist", "slide") and robot.stiffness is None
    # joint_names= beyond the description's joints: per-joint gains and poses are dropped, not misassigned
    fingers = load_robot("franka_panda", joint_names=[f"panda_joint{i}" for i in range(1, 8)] + ["panda_finger_joint1"])
    assert fingers.dof == 8 and fingers.stiffness is None and fingers.configurations == ()


def test_load_robot_errors(tmp_path):
    from storm_jax.robot import Robot, load_robot

    with pytest.raises(ValueError, match=r"unknown robot 'panda'; shipped robots: franka_panda, franka_fr3, planar_arm, point_robot, ur5e"):
        load_robot("panda")
    with pytest.raises(FileNotFoundError, match=r"robot description not found: .*nothing[/\\]here.urdf"):
        load_robot(tmp_path / "nothing" / "here.urdf")
    with pytest.raises(FileNotFoundError, match="no robot.json and no .urdf file in"):
        load_robot(tmp_path)
    with pytest.raises(ValueError, match=r"several URDFs \(planar_arm.urdf, point_robot.urdf\)"):
        load_robot(robot_file("planar"))
    (tmp_path / "robot.json").write_text(json.dumps({"urdf": "missing.urdf"}))
    with pytest.raises(FileNotFoundError, match=r"URDF file not found: .*missing.urdf \(named by .*robot.json\)"):
        load_robot(tmp_path)
    (tmp_path / "robot.json").write_text("{not json")
    with pytest.raises(ValueError, match="malformed robot metadata"):
        load_robot(tmp_path / "robot.json")
    with pytest.raises(ValueError, match="a robot is a folder, a robot .json or a .urdf file"):
        load_robot(robot_file("franka_panda", "self_collision_net.npz"))
    with pytest.raises(TypeError, match="robot name or a path"):
        load_robot(7)

    robot = load_robot("franka_panda")
    with pytest.raises(KeyError, match=r"no configuration 'home'; known configurations: 'start', 'ready'"):
        robot.configuration("home")
    with pytest.raises(ValueError, match=r"configuration 'bad' has 3 values; the robot has 7 joints"):
        robot.replace(configurations={"bad": [0.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match=r"Robot.stiffness must be >= 0"):
        robot.replace(stiffness=(-1.0,) * 7)
    with pytest.raises(ValueError, match=r"Robot.damping has 2 values"):
        robot.replace(damping=(1.0, 2.0))
    with pytest.raises(ValueError, match=r"static_links \['nope'\] are not links"):
        robot.replace(static_links=("nope",))
    with pytest.raises(TypeError, match="write \\('panda_link0',\\)"):
        robot.replace(static_links="panda_link0")
    with pytest.raises(TypeError, match="must be a KinematicChain"):
        Robot.from_chain("panda")


def test_robot_from_chain_is_bare(panda):
    from storm_jax.robot import Robot

    robot = Robot.from_chain(panda, robot_file(*PANDA_URDF), configurations={"zero": np.zeros(7)})
    assert robot.name == panda.name and robot.urdf_path == str(robot_file(*PANDA_URDF))
    assert robot.stiffness is None and robot.spheres_file is None and robot.static_links == ()
    np.testing.assert_array_equal(robot.configuration("zero"), np.zeros(7, np.float32))
    assert Robot.from_chain(panda).urdf_path is None


def test_robot_files_ship_from_an_override_folder(tmp_path, monkeypatch):
    import shutil

    from storm_jax.robot.assets import robots_dir
    from storm_jax.robot import load_robot

    shutil.copytree(robots_dir(), tmp_path / "robots")
    monkeypatch.setenv("STORM_JAX_ROBOTS", str(tmp_path / "robots"))
    assert robots_dir() == tmp_path / "robots"
    assert load_robot("point_robot").urdf_path == str(tmp_path / "robots" / "planar" / "point_robot.urdf")
    monkeypatch.setenv("STORM_JAX_ROBOTS", str(tmp_path / "none"))
    with pytest.raises(FileNotFoundError, match="STORM_JAX_ROBOTS"):
        load_robot("franka_panda")


def test_ur5e_flange_follows_the_published_dh_parameters(ur5e, fk):
    """The flange pose is the product of Universal Robots' standard DH transforms
    Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i) (their published UR5e table, float64), at random
    configurations; the URDF's origins were written from the same table by build_description.py."""
    d = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]
    a = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]
    alpha = [np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0]

    def dh(q):
        out = np.eye(4)
        for qi, di, ai, al in zip(q, d, a, alpha):
            cq, sq, ca, sa = np.cos(qi), np.sin(qi), np.cos(al), np.sin(al)
            out = out @ np.array([[cq, -sq * ca, sq * sa, ai * cq], [sq, cq * ca, -cq * sa, ai * sq],
                                  [0.0, sa, ca, di], [0.0, 0.0, 0.0, 1.0]])
        return out

    qs = random_configs(ur5e, 200, seed=21)
    positions, rotations = fk["ur5e"](jnp.asarray(qs))
    flange = ur5e.link_index("tool0")
    expected = np.stack([dh(q.astype(np.float64)) for q in qs])
    np.testing.assert_allclose(positions[:, flange], expected[:, :3, 3], atol=POS_TOL)
    assert rotation_angle(rotations[:, flange], expected[:, :3, :3]).max() < ROT_TOL
    # reach: the flange never gets further from the shoulder than the sum of the link lengths
    shoulder = np.array([0.0, 0.0, d[0]])
    assert np.linalg.norm(expected[:, :3, 3] - shoulder, axis=-1).max() < -a[1] - a[2] + sum(d[3:]) + 1e-9


def test_ur5e_start_is_in_limits_and_well_conditioned(ur5e, mj):
    """robot.json's start: inside the limits, the flange above the floor, and a manipulability
    sqrt(det(J J^T)) (MuJoCo's Jacobian) above the manipulability cost's 0.05 threshold, where
    that cost would push the arm away."""
    from storm_jax.costs.terms import ManipulabilityCost

    start = load_robot("ur5e").configuration("start")
    assert np.all(start > np.asarray(ur5e.lower_limits)) and np.all(start < np.asarray(ur5e.upper_limits))
    positions, _ = mj["ur5e"].poses(start)
    assert positions[ur5e.end_effector][2] > 0.2
    jac = mj["ur5e"].jacobian(start, "tool0")
    assert np.sqrt(np.linalg.det(jac @ jac.T)) > 2 * ManipulabilityCost().threshold
