"""Gradient refinement (storm_jax.refine): the optimiser on known objectives, and inside the step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import storm_jax as sj

ROBOT = sj.load_robot("franka_panda")
START = ROBOT.configuration("start")
LIMIT = jnp.full(3, 2.0, jnp.float32)


def quadratic(target):
    target = jnp.asarray(target, jnp.float32)
    return lambda x: ((x - target) ** 2).sum()


@pytest.mark.parametrize("method", ["adam", "lbfgs"])
def test_refine_descends_and_stays_inside_the_limits(method):
    # the unconstrained minimum lies outside the box in one entry: the projected optimum is the clip
    target = np.array([[0.5, -1.0, 3.0], [0.0, 1.5, -0.2]], np.float32)
    config = sj.RefineConfig(steps=100, method=method, learning_rate=0.05)  # the rate is Adam's only
    result = jax.jit(lambda x: sj.refine_plan(quadratic(target), x, LIMIT, config))(jnp.zeros((2, 3), jnp.float32))
    assert float(result.initial_cost) == pytest.approx(float(quadratic(target)(jnp.zeros((2, 3)))))
    assert float(result.cost) == pytest.approx(float(quadratic(target)(result.controls)), rel=1e-6)
    optimum = float(quadratic(target)(np.clip(target, -2, 2)))  # the box's best: 1.0, from the clipped entry
    assert float(result.cost) - optimum < 0.05 * (float(result.initial_cost) - optimum)
    assert np.all(np.abs(np.asarray(result.controls)) <= 2.0 + 1e-6)
    np.testing.assert_allclose(np.asarray(result.controls), np.clip(target, -2, 2), atol=0.05)


def test_refine_never_returns_a_worse_plan():
    # a learning rate far too large for this objective: the iterates get worse, the input is kept
    objective = lambda x: ((x - 0.01) ** 2).sum() * 1e3  # noqa: E731
    start = jnp.zeros((4, 3), jnp.float32)
    result = sj.refine_plan(objective, start, LIMIT, sj.RefineConfig(steps=3, method="adam", learning_rate=1.9))
    assert float(result.cost) <= float(result.initial_cost)
    assert float(result.cost) == pytest.approx(float(objective(result.controls)), rel=1e-6)


def test_refine_ignores_non_finite_gradients():
    # sqrt(|x|^2) has a NaN gradient at 0 (without an epsilon); the other entries must still move
    def objective(x):
        return jnp.sqrt((x[:, :1] ** 2).sum()) + ((x[:, 1:] - 1.0) ** 2).sum()

    start = jnp.zeros((2, 3), jnp.float32)
    result = sj.refine_plan(objective, start, LIMIT, sj.RefineConfig(steps=20, method="adam", learning_rate=0.1))
    assert np.all(np.isfinite(np.asarray(result.controls)))
    assert float(result.cost) < 0.5 * float(result.initial_cost)


def test_steps_zero_is_the_clipped_input():
    start = jnp.array([[3.0, -3.0, 0.5]], jnp.float32)
    result = sj.refine_plan(quadratic(np.zeros((1, 3))), start, LIMIT, sj.RefineConfig(steps=0))
    np.testing.assert_array_equal(np.asarray(result.controls), [[2.0, -2.0, 0.5]])
    assert float(result.cost) == float(result.initial_cost)



@pytest.mark.parametrize("method", ["adam", "lbfgs"])
def test_a_plan_worse_by_the_full_score_is_not_kept(method):
    # the objective (the differentiable terms) pulls to 1.0; a term the gradient does not see (a
    # "wall" costing 100 beyond 0.5) makes that plan worse overall: the sampled plan comes back.
    # Without the wall in the score the refined plan is kept.
    objective = quadratic(np.ones((2, 3)))
    wall = lambda x: objective(x) + 100.0 * (x > 0.5).sum()  # noqa: E731
    start = jnp.zeros((2, 3), jnp.float32)
    config = sj.RefineConfig(steps=30, method=method, learning_rate=0.1)
    blocked = sj.refine_plan(objective, start, LIMIT, config, score=wall)
    np.testing.assert_array_equal(np.asarray(blocked.controls), np.zeros((2, 3)))
    assert float(blocked.cost) == float(blocked.initial_cost) == pytest.approx(float(wall(start)))
    free = sj.refine_plan(objective, start, LIMIT, config, score=objective)
    assert float(free.cost) < 0.1 * float(free.initial_cost)
    np.testing.assert_allclose(np.asarray(free.controls), np.ones((2, 3)), atol=0.1)

@pytest.mark.parametrize("bad, message", [
    (dict(steps=-1), "steps"), (dict(steps=1.5), "steps"), (dict(method="sgd"), "method"),
    (dict(learning_rate=0.0), "learning_rate"),
])
def test_refine_config_rejects_bad_values(bad, message):
    with pytest.raises((ValueError, TypeError), match=message):
        sj.RefineConfig(**bad)


def test_mpc_config_checks_the_refine_type():
    with pytest.raises(TypeError, match="RefineConfig"):
        sj.MPCConfig(refine=5)


@pytest.fixture(scope="module")
def refined_steps():
    """One step of a small controller with and without refinement, same key and state."""
    goal = sj.make_goal(ROBOT.chain, [0.45, 0.25, 0.45], [0.0, 1.0, 0.0, 0.0], posture_near=START)
    state = sj.make_state(START)
    results = {}
    for steps in (0, 5):
        config = sj.MPCConfig(num_particles=64, horizon=12, iterations=1, refine=sj.RefineConfig(steps=steps))
        controller = sj.make_mpc(ROBOT, config)
        params = controller.init(state, goal, jax.random.key(3))
        command, params, info = controller.step(state, params)
        command2, params2, info2 = controller.step(state, params)  # a second call: no recompile
        results[steps] = (controller, info, info2, params2)
    return results


def test_refinement_lowers_the_mean_plans_cost_in_the_step(refined_steps):
    # the sampled mean is the same (same key, same state, same particles); every reacher term is
    # differentiable, so the refined plan's full cost (StepInfo.total_cost: the mean's) is lower
    plain, refined = refined_steps[0][1], refined_steps[5][1]
    assert float(refined.total_cost) < float(plain.total_cost)
    assert float(refined_steps[5][2].total_cost) < float(refined_steps[0][2].total_cost)


def test_refinement_does_not_recompile(refined_steps):
    controller = refined_steps[5][0]
    assert controller.mpc_step._cache_size() == 1  # two steps with different params, one compile


def test_terms_marked_not_differentiable_are_left_out_of_the_refinement():
    # every term opted out: the refined objective is 0 everywhere, so the plan (and the command)
    # must be exactly the sampled one; were the flag ignored, the gradient steps would move it
    class Opaque(sj.GoalPoseCost):
        differentiable = False

    goal = sj.make_goal(ROBOT.chain, [0.45, 0.25, 0.45], [0.0, 1.0, 0.0, 0.0])
    state = sj.make_state(START)
    commands = {}
    for name, term, steps in (("sampled", sj.GoalPoseCost(), 0), ("refined", sj.GoalPoseCost(), 5),
                              ("opaque", Opaque(), 5)):
        config = sj.MPCConfig(num_particles=32, horizon=8, refine=sj.RefineConfig(steps=steps))
        controller = sj.make_mpc(ROBOT, config, sj.ReachTask(costs=(term,)))
        command, _, _ = controller.step(state, controller.init(state, goal, jax.random.key(1)))
        commands[name] = np.asarray(command.joint_accelerations)
    np.testing.assert_array_equal(commands["opaque"], commands["sampled"])
    assert not np.array_equal(commands["refined"], commands["sampled"])
