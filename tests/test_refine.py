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


# (method, line_search): Adam, L-BFGS with the batched grid of step sizes (the default), optax's zoom
OPTIMISERS = [("adam", "grid"), ("lbfgs", "grid"), ("lbfgs", "zoom")]


@pytest.mark.parametrize("method, line_search", OPTIMISERS)
def test_refine_descends_and_stays_inside_the_limits(method, line_search):
    # the unconstrained minimum lies outside the box in one entry: the projected optimum is the clip
    target = np.array([[0.5, -1.0, 3.0], [0.0, 1.5, -0.2]], np.float32)
    config = sj.RefineConfig(steps=100, method=method, line_search=line_search, learning_rate=0.05)  # rate: Adam's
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



@pytest.mark.parametrize("method, line_search", [("adam", "grid"), ("lbfgs", "zoom")])
def test_a_plan_worse_by_the_full_score_is_not_kept(method, line_search):
    # the objective (the differentiable terms) pulls to 1.0; a term the gradient does not see (a
    # "wall" costing 100 beyond 0.5) makes that plan worse overall: the sampled plan comes back.
    # Without the wall in the score the refined plan is kept.
    objective = quadratic(np.ones((2, 3)))
    wall = lambda x: objective(x) + 100.0 * (x > 0.5).sum()  # noqa: E731
    start = jnp.zeros((2, 3), jnp.float32)
    config = sj.RefineConfig(steps=30, method=method, line_search=line_search, learning_rate=0.1)
    blocked = sj.refine_plan(objective, start, LIMIT, config, score=wall)
    np.testing.assert_array_equal(np.asarray(blocked.controls), np.zeros((2, 3)))
    assert float(blocked.cost) == float(blocked.initial_cost) == pytest.approx(float(wall(start)))
    free = sj.refine_plan(objective, start, LIMIT, config, score=objective)
    assert float(free.cost) < 0.1 * float(free.initial_cost)
    np.testing.assert_allclose(np.asarray(free.controls), np.ones((2, 3)), atol=0.1)


def test_the_grid_search_steps_by_the_full_score():
    # the grid L-BFGS chooses each step size by the full score: it goes toward the objective's
    # minimum (1.0) as far as the wall (0.5) allows and never into it, each step lowering the score
    objective = quadratic(np.ones((2, 3)))
    wall = lambda x: objective(x) + 100.0 * (x > 0.5).sum()  # noqa: E731
    start = jnp.zeros((2, 3), jnp.float32)
    result = sj.refine_plan(objective, start, LIMIT, sj.RefineConfig(steps=10), score=wall)
    controls = np.asarray(result.controls)
    assert np.all(controls <= 0.5) and np.all(controls > 0.2)
    assert float(result.cost) == pytest.approx(float(wall(result.controls)), rel=1e-6)
    assert float(result.cost) < float(result.initial_cost) == pytest.approx(float(wall(start)))


def numpy_lbfgs_direction(gradient, pairs, first_scale):
    """Nocedal & Wright's two-loop recursion, in float64, over the (s, y) pairs oldest first."""
    q = np.asarray(gradient, np.float64).copy()
    if not pairs:
        return -first_scale * q / np.abs(q).max()
    alphas = []
    for s, y in reversed(pairs):
        alpha = s @ q / (s @ y)
        q -= alpha * y
        alphas.append(alpha)
    s, y = pairs[-1]
    r = (s @ y) / (y @ y) * q
    for (s, y), alpha in zip(pairs, reversed(alphas)):
        r += s * (alpha - y @ r / (s @ y))
    return -r


@pytest.mark.parametrize("count", [0, 2, 5])
def test_lbfgs_direction_equals_the_two_loop_recursion(count):
    # a memory of 5 slots with `count` valid pairs (the newest last), against a plain numpy loop
    from storm_jax.refine import _History, lbfgs_direction

    rng = np.random.default_rng(count)
    n, m = 12, 5
    hessian = np.diag(rng.uniform(0.5, 4.0, n))
    steps = rng.normal(size=(m, n))
    changes = steps @ hessian + 0.01 * rng.normal(size=(m, n))  # curvature s.y > 0
    valid = np.arange(m) >= m - count
    gradient = rng.normal(size=n)
    history = _History(jnp.asarray(np.where(valid[:, None], steps, 0.0), jnp.float32),
                       jnp.asarray(np.where(valid[:, None], changes, 0.0), jnp.float32), jnp.asarray(valid))
    direction = lbfgs_direction(jnp.asarray(gradient, jnp.float32), history, jnp.float32(0.7))
    pairs = [(steps[i], changes[i]) for i in range(m) if valid[i]]
    np.testing.assert_allclose(np.asarray(direction), numpy_lbfgs_direction(gradient, pairs, 0.7), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("bad, message", [
    (dict(steps=-1), "steps"), (dict(steps=1.5), "steps"), (dict(method="sgd"), "method"),
    (dict(learning_rate=0.0), "learning_rate"), (dict(line_search="armijo"), "line_search"),
    (dict(step_sizes=()), "step_sizes"), (dict(step_sizes=(1.0, -0.5)), "step_sizes"),
    (dict(step_sizes=(1.0, float("nan"))), "step_sizes"), (dict(step_sizes="big"), "step_sizes"),
    (dict(memory=0), "memory"), (dict(first_step=0.0), "first_step"), (dict(exclude_from_gradient=(3,)), "exclude"),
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
    goal = sj.make_goal(ROBOT, [0.45, 0.25, 0.45], [0.0, 1.0, 0.0, 0.0], posture_near=START)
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
    # and a term named in RefineConfig.exclude_from_gradient is left out the same way
    for name, term, refine in (("sampled", sj.GoalPoseCost(), sj.RefineConfig(steps=0)),
                               ("refined", sj.GoalPoseCost(), sj.RefineConfig(steps=5)),
                               ("opaque", Opaque(), sj.RefineConfig(steps=5)),
                               ("excluded", sj.GoalPoseCost(), sj.RefineConfig(steps=5, exclude_from_gradient=("goal_pose",))),
                               ("opaque_zoom", Opaque(), sj.RefineConfig(steps=5, line_search="zoom"))):
        config = sj.MPCConfig(num_particles=32, horizon=8, refine=refine)
        controller = sj.make_mpc(ROBOT, config, sj.ReachTask(costs=(term,)))
        command, _, _ = controller.step(state, controller.init(state, goal, jax.random.key(1)))
        commands[name] = np.asarray(command.joint_accelerations)
    for name in ("opaque", "excluded", "opaque_zoom"):
        np.testing.assert_array_equal(commands[name], commands["sampled"], err_msg=name)
    assert not np.array_equal(commands["refined"], commands["sampled"])


def numpy_positions(accelerations, dt):
    """One joint's positions under semi-implicit Euler, a plain loop (the integrator's oracle)."""
    velocity, position, positions = 0.0, 0.0, []
    for acceleration, step in zip(accelerations, dt):
        velocity += step * acceleration
        position += step * velocity
        positions.append(position)
    return np.array(positions)


def test_integrator_preconditioner_inverts_the_position_map():
    from storm_jax.integrate import dt_schedule
    from storm_jax.refine import integrator_preconditioner

    dt = dt_schedule(30).astype(np.float64)
    discount = 0.98 ** np.arange(30)
    # the map from accelerations to positions, column by column from the numpy loop
    matrix = np.stack([numpy_positions(np.eye(30)[k], dt) for k in range(30)], axis=1)
    gram = matrix.T @ (discount[:, None] * matrix)
    for damping in (1e-3, 1.0):
        expected = np.linalg.inv(gram + damping * gram.diagonal().max() * np.eye(30))
        np.testing.assert_allclose(integrator_preconditioner(dt, discount, damping), expected, rtol=2e-4,
                                   atol=1e-6 * np.abs(expected).max())


def test_the_preconditioner_speeds_up_a_cost_of_positions():
    # a cost of where the joints are (as the pose terms are): with the integrator preconditioner
    # three grid L-BFGS steps get most of the way; from the identity they do not
    from storm_jax.integrate import dt_schedule, integrate
    from storm_jax.refine import integrator_preconditioner

    dt = dt_schedule(30)
    discount = jnp.asarray(0.98 ** np.arange(30), jnp.float32)
    # the positions of a plan inside the limits: the optimum costs 0
    reachable = jnp.asarray(2.0 * np.cos(np.linspace(0, 3, 30))[:, None] * np.array([1.0, -0.5]), jnp.float32)
    target = integrate(jnp.zeros(2), jnp.zeros(2), reachable, dt).joint_positions

    def objective(u):
        positions = integrate(jnp.zeros(2), jnp.zeros(2), u, dt).joint_positions
        return (discount[:, None] * (positions - target) ** 2).sum()

    limit = jnp.full(2, 5.0, jnp.float32)
    start = jnp.zeros((30, 2), jnp.float32)
    config = sj.RefineConfig(steps=3)
    plain = sj.refine_plan(objective, start, limit, config)
    preconditioned = sj.refine_plan(objective, start, limit, config,
                                    preconditioner=integrator_preconditioner(dt, np.asarray(discount), 1.0))
    assert float(preconditioned.cost) < 0.05 * float(preconditioned.initial_cost)
    assert float(plain.cost) > 10 * float(preconditioned.cost)
