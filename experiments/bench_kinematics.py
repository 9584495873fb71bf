"""Times batched Panda FK + end-effector Jacobian (`pose_and_jacobian`) over particles x horizon.

It also times the same kinematics with the 3x3 products written as `@` (jnp.matmul) instead of
`storm_jax.robot.kinematics.matmul3` / `matvec3` (broadcast-multiply-and-sum), to show why the
library uses the latter.

    python experiments/bench_kinematics.py --particles 500 --horizon 30 --repeats 100
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import platform
import time

from common import set_xla_flags


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=500)
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args(argv)


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

set_xla_flags()  # before jax is imported (README: "XLA flag on the CPU")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from storm_jax.robot.robot import load_panda  # noqa: E402
from storm_jax.robot import kinematics as K  # noqa: E402


def matmul3_at(a, b):
    return jnp.matmul(a, b)


def matvec3_at(a, v):
    return jnp.matmul(a, v[..., None])[..., 0]


@contextlib.contextmanager
def matmul_products():
    """Temporarily swaps kinematics.matmul3/matvec3 for `@` versions (only while tracing)."""
    saved = K.matmul3, K.matvec3
    K.matmul3, K.matvec3 = matmul3_at, matvec3_at
    try:
        yield
    finally:
        K.matmul3, K.matvec3 = saved


def build(chain, qs):
    """jit(vmap(vmap(pose_and_jacobian))) lowered and compiled for qs; returns (compiled, seconds)."""
    fn = jax.jit(jax.vmap(jax.vmap(lambda q: K.pose_and_jacobian(chain, q))))
    start = time.perf_counter()
    compiled = fn.lower(qs).compile()  # traced now, so a patch active around build() is used
    jax.block_until_ready(compiled(qs))
    return compiled, time.perf_counter() - start


def time_calls(compiled, qs, repeats):
    jax.block_until_ready(compiled(qs))  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(qs))
        times.append(time.perf_counter() - start)
    return 1e3 * np.asarray(times)


def main(argv=None):
    args = parse_args(argv)

    chain = load_panda()
    rng = np.random.default_rng(args.seed)
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    qs = jnp.asarray(rng.uniform(lower, upper, size=(args.particles, args.horizon, chain.dof)), jnp.float32)

    device = jax.devices()[0]
    print(f"date: {datetime.datetime.now().isoformat(timespec='seconds')}")
    print(f"jax {jax.__version__}, device: {device.platform} {device.device_kind} "
          f"(x{jax.device_count()}), host: {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cpus")
    print(f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')}")
    print(f"Panda FK + Jacobian ({chain.end_effector_link}) for {args.particles} particles x {args.horizon} "
          f"steps = {args.particles * args.horizon} configurations, {args.repeats} timed calls")

    ours, ours_compile = build(chain, qs)
    with matmul_products():
        at, at_compile = build(chain, qs)
    assert K.matmul3 is not matmul3_at

    # both variants compute the same thing
    for a, b in zip(ours(qs), at(qs)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)

    rows = []
    for label, compiled, compile_s in (("matmul3 (broadcast-sum)", ours, ours_compile),
                                       ("jnp.matmul (@)", at, at_compile)):
        ms = time_calls(compiled, qs, args.repeats)
        rows.append((label, compile_s, ms))
        print(f"{label:24s} compile {compile_s:6.2f} s | per call: median {np.median(ms):8.3f} ms, "
              f"p10 {np.percentile(ms, 10):8.3f} ms, p90 {np.percentile(ms, 90):8.3f} ms")
    ratio = np.median(rows[1][2]) / np.median(rows[0][2])
    print(f"median(@) / median(matmul3) = {ratio:.2f}")


if __name__ == "__main__":
    main()
