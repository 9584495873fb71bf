"""Tests for storm_jax.config.MPCConfig: documented defaults, validation messages, hashing.

The default values are checked against the numbers STORM publishes for its Franka reacher (as
restated in MPCConfig's docstring), written out here by hand: a documentation-consistency check.
"""

import dataclasses
import pytest

import storm_jax as sj
from storm_jax import MPCConfig, SamplerConfig, storm_reacher_costs


def test_defaults_are_storms_franka_values_and_the_measured_changes():
    config = MPCConfig()
    assert config.num_particles == 500
    assert config.horizon == 30
    assert config.iterations == 1
    assert config.refine == sj.RefineConfig()
    assert (config.refine.steps, config.refine.method, config.refine.line_search) == (3, "lbfgs", "grid")
    assert config.refine.preconditioner == "integrator" and config.refine.exclude_from_gradient == ("manipulability",)
    assert config.beta == 1.0
    assert config.gamma == 0.98
    assert config.step_size_mean == 0.98
    assert config.num_null_particles == 5
    assert config.max_acceleration == 5.0
    assert (config.dt, config.max_dt) == (0.02, 0.2)  # "horizon 30 with dt 0.02 s rising to 0.2 s"
    # and the docstring states those numbers
    doc = " ".join(MPCConfig.__doc__.split())
    for text in ("500 particles", "horizon 30", "beta 1", "gamma 0.98", "mean step 0.98",
                 "5 null particles", "5 rad/s^2", "1 MPPI iteration", "3 projected L-BFGS steps", "feedback_position 0.2", "feedback_velocity 0",
                 "brake_times (0.1, 0.3)", "covariance floor 0.02", "StopCost max_acceleration 2"):
        assert text in doc, text
    assert (config.feedback_position, config.feedback_velocity) == (0.2, 0.0)
    assert config.brake_times == (0.1, 0.3) and config.covariance_floor == 0.02
    assert config.noise_scales == ((1.0, 0.7), (0.1, 0.3))


def test_num_sampled_particles():
    assert MPCConfig().num_sampled_particles == 500 - 5 - 1 - 2
    assert MPCConfig(num_particles=10, num_null_particles=0, include_mean_particle=False,
                     brake_times=()).num_sampled_particles == 10
    assert MPCConfig(num_particles=10, num_null_particles=0, include_mean_particle=False).num_sampled_particles == 8


@pytest.mark.parametrize("changes,error,field", [
    (dict(num_particles=0), ValueError, "num_particles"),
    (dict(num_particles=-5), ValueError, "num_particles"),
    (dict(num_particles=100.0), ValueError, "num_particles"),
    (dict(iterations=0), ValueError, "iterations"),
    (dict(horizon=0), ValueError, "horizon"),
    (dict(gamma=1.5), ValueError, "gamma"),
    (dict(gamma=-0.1), ValueError, "gamma"),
    (dict(step_size_mean=1.2), ValueError, "step_size_mean"),
    (dict(step_size_covariance=-0.1), ValueError, "step_size_covariance"),
    (dict(beta=0.0), ValueError, "beta"),
    (dict(dt=0.0), ValueError, "dt"),
    (dict(dt=0.3), ValueError, "max_dt"),
    (dict(covariance_floor=0.0), ValueError, "covariance_floor"),
    (dict(initial_covariance=-1.0), ValueError, "initial_covariance"),
    (dict(covariance_type="full"), ValueError, "covariance_type"),
    (dict(shift_fill="mean"), ValueError, "shift_fill"),
    (dict(command_from="sample"), ValueError, "command_from"),
    (dict(info="all"), ValueError, "info"),
    (dict(max_acceleration=0.0), ValueError, "max_acceleration"),
    (dict(num_particles=6), ValueError, "num_particles"),  # 5 null + 1 mean particles leave none
    (dict(num_particles=3, num_null_particles=3, include_mean_particle=False), ValueError, "num_particles"),
    (dict(num_null_particles=-1), ValueError, "num_null_particles"),
    (dict(shift_steps=30), ValueError, "shift_steps"),
    (dict(horizon=4, shift_steps=5), ValueError, "shift_steps"),
    (dict(num_particles=20, num_top_paths=21), ValueError, "num_top_paths"),
    (dict(iterations=0), ValueError, "iterations"),
    (dict(horizon=True), ValueError, "horizon"),
    (dict(sampler={"strategy": "halton"}), TypeError, "sampler"),
])
def test_invalid_fields_raise_naming_the_field(changes, error, field):
    with pytest.raises(error, match=rf"\b{field}\b"):
        MPCConfig(**changes)
    with pytest.raises(error, match=rf"\b{field}\b"):  # replace() validates too
        MPCConfig().replace(**changes)


def test_configs_are_hashable_and_equal_configs_hash_equal():
    a, b = MPCConfig(), MPCConfig()
    assert a is not b and a == b and hash(a) == hash(b)
    c = MPCConfig(num_particles=64, brake_times=[0.2], sampler=SamplerConfig())
    d = MPCConfig(num_particles=64, brake_times=(0.2,))
    assert c == d and hash(c) == hash(d)
    assert MPCConfig(num_particles=64) != MPCConfig(num_particles=65)
    # usable as a static key (what jit needs)
    cache = {a: 1}
    assert cache[b] == 1
    # the replace() shortcut returns a new validated config and leaves the original alone
    e = a.replace(horizon=10)
    assert e.horizon == 10 and a.horizon == 30 and e.sampler == a.sampler


def test_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        MPCConfig().horizon = 5


def test_reacher_costs_match_storm_weights():
    """The reacher weights as stated in storm_reacher_costs' docstring: pose 100 / 25 (STORM ships 15; the
    change is measured in GoalPoseCost's comment), stop 100, bounds 1000, manipulability 30."""
    pose, stop, bounds, manip = storm_reacher_costs()
    assert (pose.position_weight, pose.orientation_weight) == (100.0, 25.0)
    assert stop.weight == 100.0 and bounds.weight == 1000.0 and manip.weight == 30.0


def test_minimum_particle_count_and_horizon_are_stated_as_such():
    config = MPCConfig()
    minimum = config.num_null_particles + int(config.include_mean_particle) + len(config.brake_times) + 1
    MPCConfig(num_particles=minimum)
    for too_few in (0, minimum - 1):
        with pytest.raises(ValueError, match=rf"num_particles must be an integer >= {minimum}.*null, mean and brake"):
            MPCConfig(num_particles=too_few)
    with pytest.raises(ValueError, match=r"^MPCConfig.horizon must be > shift_steps \(1"):
        MPCConfig(horizon=1)
    MPCConfig(horizon=1, shift_steps=0)
