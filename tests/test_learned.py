"""jointNERF: the committed weights still meet their report on fresh samples; cost and file I/O."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import storm_jax as sj
from storm_jax.controller import rollout as stage_rollout
from storm_jax.costs.collision import configuration_self_distance
from storm_jax.learned import LearnedSelfCollisionCost, load_self_collision_net, save_self_collision_net

# Fresh samples differ from the report's test set: allow 1 point of accuracy, 30% (+0.5 mm) of MAE.
ACCURACY_TOLERANCE = 0.01
MAE_FACTOR, MAE_SLACK = 1.3, 5e-4
PANDA = sj.load_robot("franka_panda", end_effector_link="panda_tcp")
PANDA_NET = PANDA.self_collision_net_file


@pytest.fixture(scope="module")
def chain():
    return PANDA.chain


@pytest.mark.parametrize("name", ["franka_panda", "ur5e", "franka_fr3"])
def test_committed_net_meets_its_report(name):
    robot = sj.load_robot(name)
    chain = robot.chain
    report = json.loads(sj.robot_file(name, "self_collision_report.json").read_text())
    net = robot.self_collision_net
    expected = report["models"][net.encoding]["test_uniform"]
    rng = np.random.default_rng(12345)
    q = rng.uniform(np.asarray(chain.lower_limits), np.asarray(chain.upper_limits), (4000, chain.dof)).astype(np.float32)
    exact = np.asarray(jax.jit(lambda x: configuration_self_distance(robot, x))(q))
    predicted = np.asarray(jax.jit(net.__call__)(q))
    accuracy = ((predicted > 0) == (exact > 0)).mean()
    mae = np.abs(predicted - exact).mean()
    assert accuracy >= expected["collision_accuracy"] - ACCURACY_TOLERANCE, (accuracy, expected)
    assert mae <= MAE_FACTOR * expected["mae_m"] + MAE_SLACK, (mae, expected)


def test_learned_cost_on_a_rollout(chain):
    net = PANDA.self_collision_net
    controller = sj.make_mpc(chain, sj.MPCConfig(num_particles=16, horizon=4))
    start = np.asarray([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8], np.float32)
    rollout = stage_rollout(controller.setup, sj.make_state(start), jnp.zeros((4, chain.dof)))
    term = LearnedSelfCollisionCost(margin=0.5)
    cost = np.asarray(term.bind(PANDA)(rollout, None, None, chain))
    expected = 5000 * np.maximum(np.asarray(net(rollout.joint_positions)) + 0.5, 0)
    assert cost.shape == (4,)
    np.testing.assert_allclose(cost, expected, rtol=1e-5)
    # the net is the robot's (bound, no lookup); a file given to the term is that file's net
    assert term.bind(PANDA).net is PANDA.self_collision_net
    own = LearnedSelfCollisionCost(margin=0.5, weights_file=PANDA_NET)
    np.testing.assert_array_equal(np.asarray(own(rollout, None, None, chain)), cost)
    assert own.bind(PANDA) is own
    with pytest.raises(ValueError, match="bind it to a robot"):
        term(rollout, None, None, chain)
    bare = sj.Robot.from_chain(chain)
    with pytest.raises(ValueError, match=f"LearnedSelfCollisionCost needs a learned self-collision net, and robot "
                                         f"'{bare.name}' has none"):
        sj.make_mpc(bare, sj.MPCConfig(num_particles=16, horizon=4), sj.ReachTask(costs=sj.storm_reacher_costs() + (term,)))


def test_save_load_roundtrip_and_errors(tmp_path):
    net = load_self_collision_net(PANDA_NET)
    path = tmp_path / "net.npz"
    save_self_collision_net(path, net)
    again = load_self_collision_net(path)
    q = jnp.zeros((2, 7))
    np.testing.assert_allclose(np.asarray(again(q)), np.asarray(net(q)), atol=1e-6)
    with pytest.raises(FileNotFoundError):
        LearnedSelfCollisionCost(weights_file=tmp_path / "missing.npz")
    np.savez(tmp_path / "bad.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a self-collision net"):
        load_self_collision_net(tmp_path / "bad.npz")


@pytest.mark.slow  # an end-to-end run: the slow tier (.ci/run's third step, pytest -m slow)
def test_training_script_quick_run():
    """The training script end to end on a tiny data set (--quick writes no files)."""
    import subprocess
    import sys
    from pathlib import Path

    experiments = Path(__file__).resolve().parents[1] / "experiments"
    result = subprocess.run([sys.executable, "train_self_collision.py", "--quick"], cwd=experiments,
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "sincos:" in result.stdout and "scaled:" in result.stdout
