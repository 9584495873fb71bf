"""Property-based tests (hypothesis) of the public entry points' input checks: random shapes,
dtypes, NaN / inf, huge values, out-of-limit states, non-unit quaternions, empty worlds. Each
input either gets the documented error (ValueError / TypeError with a message, before anything is
traced) or is accepted as finite float32 data: never a silent NaN or inf.

No example compiles anything: the checks run on the host before tracing (the controller's jitted
step must still be uncompiled at the end).
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import storm_jax as sj
from storm_jax.sim.closed_loop import LoopConfig
from storm_jax.sim.perturbed import INTEGER_FIELDS, PERTURBATION_FIELDS, Perturbations
from storm_jax.world import make_world

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
# every float, the awkward ones included: NaN, +-inf, beyond float32, subnormal
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
EDGE_FLOAT = st.sampled_from([math.nan, math.inf, -math.inf, 1e39, -1e39, 3.5e38, 0.0, -0.0, 1e-320])


def finite_float32(*arrays) -> bool:
    return all(np.all(np.isfinite(np.asarray(a, np.float32))) for a in arrays if a is not None)


@pytest.fixture(scope="module")
def robot():
    return sj.load_robot("franka_panda")


@pytest.fixture(scope="module")
def controller(robot):
    return sj.make_mpc(robot, sj.MPCConfig(num_particles=16, horizon=4, refine=sj.RefineConfig(steps=0)))


@pytest.fixture(scope="module")
def params(robot, controller):
    start = robot.configuration("start")
    return controller.init(sj.make_state(start), sj.make_goal(robot, [0.4, 0.0, 0.5]), jax.random.key(0))


def joint_vectors(dof: int):
    """[dof] float64 vectors mixing ordinary joint values with NaN, inf and huge entries."""
    return hnp.arrays(np.float64, dof, elements=st.one_of(st.floats(-4, 4), EDGE_FLOAT, ANY_FLOAT))


@settings(max_examples=12, deadline=None)
@given(name=st.text(max_size=30))
def test_load_robot_refuses_unknown_names_clearly(name):
    assume(name not in sj.SHIPPED_ROBOTS)
    with pytest.raises((ValueError, OSError)) as error:
        sj.load_robot(name)
    assert str(error.value)


@FAST
@given(value=st.one_of(st.integers(), st.floats(), st.none(), st.lists(st.integers(), max_size=3)))
def test_load_robot_refuses_what_is_no_name(value):
    with pytest.raises(TypeError, match="robot name or a path"):
        sj.load_robot(value)


@FAST
@given(positions=hnp.arrays(np.float32, hnp.array_shapes(min_dims=0, max_dims=3, max_side=8)))
def test_make_state_takes_one_joint_vector_of_the_robots_size(robot, positions):
    if positions.ndim != 1 or positions.shape[0] != robot.dof:
        with pytest.raises(ValueError, match="shape"):
            sj.make_state(positions, robot=robot)
    else:
        try:
            state = sj.make_state(positions, robot=robot)
        except ValueError as error:
            assert "NaN or inf" in str(error) or "joint limits" in str(error)
        else:
            assert finite_float32(*state)


@FAST
@given(dtype=st.sampled_from([np.complex64, np.complex128, np.bool_, np.str_, object]))
def test_make_state_refuses_what_is_no_real_number(robot, dtype):
    values = np.asarray(robot.configuration("start")).astype(dtype)
    with pytest.raises((TypeError, ValueError), match="real numbers|could not convert|dtype"):
        sj.make_state(values, robot=robot)


@FAST
@given(data=st.data())
def test_checked_states_are_finite_and_within_the_limits_or_refused(robot, controller, params, data):
    dof = robot.dof
    q, qd, qdd = (data.draw(joint_vectors(dof)) for _ in range(3))
    state = sj.JointState(q, qd, qdd)
    tolerance = controller.config.state_limit_tolerance
    try:
        checked = sj.check_state(robot.chain, state, tolerance)
    except ValueError as error:
        message = str(error)
        assert any(part in message for part in ("NaN or inf", "overflows float32", "joint limits", "velocity limits"))
        with pytest.raises(ValueError):  # the checked step refuses it too, before tracing
            controller.step(state, params)
        with pytest.raises(ValueError):
            controller.init(state, params.task_params, jax.random.key(0))
        return
    assert finite_float32(*checked)
    lower, upper = np.asarray(robot.chain.lower_limits), np.asarray(robot.chain.upper_limits)
    assert np.all(np.asarray(checked.joint_positions) >= lower - tolerance - 1e-6)
    assert np.all(np.asarray(checked.joint_positions) <= upper + tolerance + 1e-6)


@FAST
@given(position=hnp.arrays(np.float64, st.integers(0, 5), elements=st.one_of(st.floats(-2, 2), EDGE_FLOAT)),
       quaternion=hnp.arrays(np.float64, st.integers(3, 5), elements=st.one_of(st.floats(-2, 2), EDGE_FLOAT)))
def test_goals_are_finite_with_unit_quaternions_or_refused(robot, position, quaternion):
    try:
        goal = sj.make_goal(robot, position, quaternion)
    except (ValueError, TypeError) as error:
        assert str(error)
        return
    assert finite_float32(goal.position, goal.quaternion, goal.posture)
    assert abs(float(np.linalg.norm(np.asarray(goal.quaternion))) - 1.0) <= 1e-3
    assert np.asarray(goal.position).dtype == np.float32


@FAST
@given(quaternion=hnp.arrays(np.float64, 4, elements=st.floats(-3, 3)))
def test_non_unit_goal_quaternions_are_refused(robot, quaternion):
    norm = float(np.linalg.norm(quaternion))
    assume(abs(norm - 1.0) > 1e-2)
    with pytest.raises(ValueError, match="unit quaternion"):
        sj.make_goal(robot, [0.4, 0.0, 0.5], quaternion)


@FAST
@given(goal_position=hnp.arrays(np.float64, 3, elements=EDGE_FLOAT))
def test_the_step_refuses_a_bad_goal_before_tracing(robot, controller, params, goal_position):
    assume(not finite_float32(goal_position))
    bad = params.replace(task_params=params.task_params.replace(position=goal_position))
    with pytest.raises(ValueError, match="NaN or inf"):
        controller.step(sj.make_state(robot.configuration("start")), bad)


@FAST
@given(spheres=st.lists(hnp.arrays(np.float64, st.integers(3, 5), elements=st.one_of(st.floats(-2, 2), EDGE_FLOAT)),
                        max_size=3),
       boxes=st.lists(hnp.arrays(np.float64, 6, elements=st.one_of(st.floats(-2, 2), EDGE_FLOAT)), max_size=2),
       table=st.one_of(st.none(), EDGE_FLOAT, st.floats(-1, 1)))
def test_worlds_are_finite_or_refused(spheres, boxes, table):
    try:
        world = make_world(spheres=spheres, boxes=boxes, table_height=table, max_spheres=3, max_boxes=2)
    except ValueError as error:
        assert str(error)
        return
    assert finite_float32(*jax.tree.leaves(world))
    model = sj.make_world_model(primitives=world)
    assert finite_float32(*jax.tree.leaves(model))


@FAST
@given(value=EDGE_FLOAT, leaf=st.sampled_from(["sphere_centres", "sphere_radii", "box_centres", "table_height"]))
def test_world_models_refuse_nan_and_inf(value, leaf):
    world = make_world(spheres=[(0.5, 0.0, 0.4, 0.1)], table_height=0.0)
    assume(not np.isfinite(np.float32(value)))
    broken = world.replace(**{leaf: np.full(np.shape(getattr(world, leaf)), value, np.float64)})
    with pytest.raises(ValueError, match="NaN or inf"):
        sj.make_world_model(primitives=broken)


def test_an_empty_world_is_far_everywhere():
    from storm_jax.world import world_signed_distance

    distance = np.asarray(world_signed_distance(make_world(), np.zeros((4, 3), np.float32)))
    assert np.all(np.isfinite(distance)) and np.all(distance > 1.0)


@FAST
@given(field=st.sampled_from(["control_dt", "beta", "initial_covariance", "dt", "covariance_floor",
                              "state_limit_tolerance", "max_acceleration", "gamma", "feedback_position",
                              "offset_gain", "offset_rate", "offset_limit", "offset_speed"]),
       value=st.one_of(EDGE_FLOAT, st.floats(-2, 2)))
def test_controller_configs_are_finite_or_refused(field, value):
    try:
        config = sj.MPCConfig(**{field: value})
    except ValueError as error:
        assert field in str(error)
        return
    assert finite_float32(getattr(config, field))


@FAST
@given(field=st.sampled_from(PERTURBATION_FIELDS), value=st.one_of(EDGE_FLOAT, st.floats(-2, 5), st.integers(-3, 5),
                                                                    st.text(max_size=3), st.booleans()))
def test_fault_settings_are_valid_or_refused(field, value):
    try:
        errors = Perturbations.from_settings([{field: value}])
    except (ValueError, TypeError) as error:
        assert field in str(error)
        return
    leaves = [getattr(errors, name) for name in PERTURBATION_FIELDS if name != "velocity_saturation"]
    assert finite_float32(*leaves)
    if field in INTEGER_FIELDS:
        assert int(getattr(errors, field)[0]) == value


@FAST
@given(noise=st.one_of(EDGE_FLOAT, st.floats(-1, 1)), latency=st.integers(-2, 3))
def test_loop_configs_are_valid_or_refused(noise, latency):
    try:
        config = LoopConfig(velocity_noise=noise, latency_steps=latency)
    except ValueError as error:
        assert "velocity_noise" in str(error) or "latency_steps" in str(error)
        return
    assert finite_float32(config.velocity_noise) and config.velocity_noise >= 0 and config.latency_steps >= 0


@FAST
@given(value=st.one_of(EDGE_FLOAT, st.floats(-10, 10)))
def test_runtime_weights_are_finite_or_refused(controller, params, value):
    name = sorted(controller.default_weights())[0]
    field = sorted(controller.default_weights()[name])[0]
    try:
        changed = controller.with_weights(params, {name: {field: value}})
    except ValueError as error:
        assert name in str(error)
        return
    assert finite_float32(changed.weights[name][field]) and float(changed.weights[name][field]) >= 0


@FAST
@given(fov=st.one_of(EDGE_FLOAT, st.floats(-10, 200)), max_range=st.one_of(EDGE_FLOAT, st.floats(-1, 10)),
       quaternion=hnp.arrays(np.float64, 4, elements=st.one_of(st.floats(-2, 2), EDGE_FLOAT)))
def test_cameras_are_valid_or_refused(fov, max_range, quaternion):
    try:
        camera = sj.DepthCamera(fov_y_deg=fov, max_range=max_range, quaternion=tuple(quaternion))
    except (ValueError, TypeError) as error:
        assert str(error)
        return
    assert 0 < camera.fov_y_deg < 180 and math.isfinite(camera.max_range) and camera.max_range > camera.min_range
    assert finite_float32(camera.quaternion) and abs(np.linalg.norm(camera.quaternion) - 1) < 1e-3


@FAST
@given(points=hnp.arrays(np.float32, st.tuples(st.integers(0, 6), st.integers(2, 4)),
                         elements=st.one_of(st.floats(-2, 2, width=32), st.sampled_from([np.nan, np.inf]))))
def test_point_clouds_are_finite_where_valid_or_refused(points):
    valid = np.ones(points.shape[0], bool)
    try:
        cloud = sj.PointCloud(points, valid)
        grid = sj.VoxelGrid()
        sdf = sj.voxel_sdf_from_cloud(cloud.points, cloud.valid, grid)
    except (ValueError, TypeError) as error:
        assert str(error)
        return
    assert finite_float32(*jax.tree.leaves(sdf))


def test_no_example_compiled_the_step(controller):
    assert controller.mpc_step._cache_size() == 0
