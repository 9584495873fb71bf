"""Times batched Panda FK + end-effector Jacobian (`pose_and_jacobian`) over particles x horizon.

It also times the same kinematics with the 3x3 products written as `@` (jnp.matmul) instead of
`storm_jax.robot.kinematics.matmul3` / `matvec3` (broadcast-multiply-and-sum), to show why the
library uses the latter.

    python experiments/bench_kinematics.py --particles 500 --horizon 30 --repeats 100 --output kinematics.json

JSON (--output): metadata (storm_jax.bench.runner.run_metadata) and one row per variant with
compile_s (trace + compile + one run), calls and median_ms / p10_ms / p90_ms / min_ms / max_ms /
mean_ms (storm_jax.bench.timing.time_calls, after one untimed call).
"""

from __future__ import annotations

import argparse
import contextlib


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=500)
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", help="write the metadata and the rows as JSON here")
    return parser.parse_args(argv)


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()  # before the first computation (README: "XLA flag on the CPU")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from storm_jax.bench.runner import metadata_line, run_metadata, write_json  # noqa: E402
from storm_jax.bench.timing import time_calls  # noqa: E402
from storm_jax.robot import kinematics as K  # noqa: E402
from storm_jax.robot.robot import load_robot  # noqa: E402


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


def main(argv=None):
    args = parse_args(argv)

    chain = load_robot("franka_panda").chain
    rng = np.random.default_rng(args.seed)
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    qs = jnp.asarray(rng.uniform(lower, upper, size=(args.particles, args.horizon, chain.dof)), jnp.float32)

    meta = run_metadata()
    print(metadata_line(meta))
    print(f"Panda FK + Jacobian ({chain.end_effector_link}) for {args.particles} particles x {args.horizon} "
          f"steps = {args.particles * args.horizon} configurations, {args.repeats} timed calls")

    rows, outputs = [], []
    for label, products in (("matmul3 (broadcast-sum)", contextlib.nullcontext), ("jnp.matmul (@)", matmul_products)):
        fn = jax.jit(jax.vmap(jax.vmap(lambda q: K.pose_and_jacobian(chain, q))))
        with products():  # the first call traces: a patch active around it is compiled in
            row = dict(variant=label, **time_calls(fn, [(qs,)], args.repeats, warmup=1))
        outputs.append(fn(qs))  # the executable traced above
        rows.append(row)
        print(f"{label:24s} compile {row['compile_s']:6.2f} s | per call: median {row['median_ms']:8.3f} ms, "
              f"p10 {row['p10_ms']:8.3f} ms, p90 {row['p90_ms']:8.3f} ms")
    assert K.matmul3 is not matmul3_at

    # both variants compute the same thing
    for a, b in zip(*outputs):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
    ratio = rows[1]["median_ms"] / rows[0]["median_ms"]
    print(f"median(@) / median(matmul3) = {ratio:.2f}")
    if args.output:
        write_json(args.output, dict(metadata=meta, args=vars(args), rows=rows, ratio=ratio))
        print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
