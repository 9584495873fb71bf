"""Trains jointNERF (paper §3.2.3): an MLP from a robot's joint angles to its signed self-distance.

Data: the exact sphere self-distance (storm_jax.costs.collision) of uniform + Halton in-limit
configurations, plus extra samples near contact (small perturbations of near-contact samples, kept
when |d| < near_band). Train / validation split with early stopping on the validation loss (optax
Adam, MSE in decimetres). The report is measured on a fresh test set (uniform, and near contact).
The ablation trains the same net without the positional encoding (q scaled to [-1, 1]).

    python experiments/train_self_collision.py       # at most 2 x 110 s of training (--time-budget) + data
    python experiments/train_self_collision.py --robot ur5e         # any robot with collision spheres
    python experiments/train_self_collision.py --quick              # smoke run (seconds), no files written

Writes DIR/self_collision_net.npz, self_collision_report.json and self_collision_report.png, DIR
being --output (default results/self_collision/<robot>, so a trial run never overwrites the net the
package ships). To replace a shipped net: --output robots/<robot> (e.g. robots/franka_panda). The
robot's robot.json names the net ("self_collision_net") for `Robot.self_collision_net` (loaded by load_robot).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--uniform", type=int, default=60_000, help="uniform training samples")
    parser.add_argument("--halton", type=int, default=30_000, help="Halton training samples")
    parser.add_argument("--near", type=int, default=30_000, help="extra near-contact samples")
    # 128-64: 1.3 mm MAE, accuracy 0.990 at 1/6 of 256-256-64's evaluation time (1.1 mm, 0.992;
    # 22.6 vs 3.8 ms for 15,000 configurations on 2 CPU cores): the cost runs on every rollout step.
    parser.add_argument("--features", type=int, nargs="+", default=[128, 64], help="hidden widths")
    parser.add_argument("--ablation-features", type=int, nargs="*", default=[256, 256, 64],
                        help="hidden widths of a second sin/cos net trained for the report (none: skip)")
    parser.add_argument("--epochs", type=int, default=120, help="maximum epochs")
    parser.add_argument("--patience", type=int, default=12, help="early stopping: epochs without improvement")
    parser.add_argument("--batch", type=int, default=512)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--time-budget", type=float, default=110.0, help="seconds of training per net at most")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="tiny run, writes nothing")
    parser.add_argument("--robot", default="franka_panda",
                        help="a shipped robot name or a robot folder / .json / .urdf (default franka_panda)")
    parser.add_argument("--output", type=Path, default=None,
                        help="folder for the net and its report (default results/self_collision/<robot>; the "
                             "shipped nets are in robots/<robot>)")
    return parser.parse_args(argv)


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.timing import time_calls  # noqa: E402
from storm_jax.costs.collision import chain_self_distance  # noqa: E402
from storm_jax.robot.collision_model import robot_collision_model  # noqa: E402
from storm_jax.robot.self_collision_net import (  # noqa: E402
    SelfCollisionMLP,
    SelfCollisionNet,
    encode,
    save_self_collision_net,
)
from storm_jax.sampling import halton  # noqa: E402

TARGET_SCALE = 10.0  # the net predicts decimetres: unit-scale targets for Adam
NEAR_BAND = 0.02  # |d| < 2 cm is "near contact" for the report


def sample_dataset(chain, uniform: int, halton_count: int, near: int, seed: int, spheres_file):
    """(q [N, dof] float32, d [N] metres): uniform + Halton + near-contact configurations.
    spheres_file: the robot's collision spheres."""
    lower, upper = np.asarray(chain.lower_limits, np.float64), np.asarray(chain.upper_limits, np.float64)
    rng = np.random.default_rng(seed)
    model = robot_collision_model(chain, spheres_file)
    distance = jax.jit(lambda q: chain_self_distance(chain, model, q))

    def exact(q):
        return np.concatenate([np.asarray(distance(q[i:i + 8192])) for i in range(0, len(q), 8192)])

    parts = [rng.uniform(lower, upper, (uniform, chain.dof))]
    if halton_count:
        parts.append(lower + (upper - lower) * halton(halton_count, chain.dof, skip=1 + seed * halton_count,
                                                      permute_seed=seed))
    q = np.concatenate(parts).astype(np.float32)
    d = exact(q)
    # Near contact: jitter the configurations closest to d = 0 and keep the jittered ones in the band.
    pool = q[np.argsort(np.abs(d))[: max(len(q) // 10, 1)]]
    extra_q, extra_d, kept = [], [], 0
    while kept < near:
        candidates = pool[rng.integers(len(pool), size=near)] + rng.normal(0, 0.05, (near, chain.dof))
        candidates = np.clip(candidates, lower, upper).astype(np.float32)
        values = exact(candidates)
        band = np.abs(values) < NEAR_BAND
        extra_q.append(candidates[band])
        extra_d.append(values[band])
        kept += int(band.sum())
    q = np.concatenate([q] + extra_q)[: uniform + halton_count + near]
    d = np.concatenate([d] + extra_d)[: uniform + halton_count + near]
    return q, d


def train(chain, q_train, d_train, q_val, d_val, features, encoding, args):
    """Adam on the MSE (decimetres), early stopping on validation; returns (net, history)."""
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    model = SelfCollisionMLP(tuple(features))
    x_train = np.asarray(encode(jnp.asarray(q_train), encoding, lower, upper))
    x_val = jnp.asarray(encode(jnp.asarray(q_val), encoding, lower, upper))
    y_train, y_val = TARGET_SCALE * d_train, jnp.asarray(TARGET_SCALE * d_val)
    params = model.init(jax.random.key(args.seed), x_train[:1])["params"]
    steps_per_epoch = max(len(x_train) // args.batch, 1)
    schedule = optax.cosine_decay_schedule(args.lr, args.epochs * steps_per_epoch, alpha=0.05)
    optimiser = optax.adam(schedule)
    state = optimiser.init(params)

    def loss_fn(p, x, y):
        return ((model.apply({"params": p}, x) - y) ** 2).mean()

    @jax.jit
    def epoch(p, s, x, y):
        def step(carry, batch):
            p, s = carry
            loss, grads = jax.value_and_grad(loss_fn)(p, *batch)
            updates, s = optimiser.update(grads, s, p)
            return (optax.apply_updates(p, updates), s), loss

        (p, s), losses = jax.lax.scan(step, (p, s), (x, y))
        return p, s, losses.mean()

    validation = jax.jit(loss_fn)
    rng = np.random.default_rng(args.seed)
    best, best_params, since, history = np.inf, params, 0, {"train": [], "val": []}
    started = time.perf_counter()
    for _ in range(args.epochs):
        order = rng.permutation(len(x_train))[: steps_per_epoch * args.batch].reshape(steps_per_epoch, args.batch)
        params, state, train_loss = epoch(params, state, jnp.asarray(x_train[order]), jnp.asarray(y_train[order]))
        val_loss = float(validation(params, x_val, y_val))
        history["train"].append(float(train_loss))
        history["val"].append(val_loss)
        if val_loss < best:
            best, best_params, since = val_loss, params, 0
        else:
            since += 1
        if since >= args.patience or time.perf_counter() - started > args.time_budget:
            break
    history["seconds"] = time.perf_counter() - started
    net = SelfCollisionNet(jax.tree.map(np.asarray, best_params), tuple(features), encoding, TARGET_SCALE,
                           lower.astype(np.float32), upper.astype(np.float32))
    return net, history


def evaluate(net, q, d) -> dict:
    """MAE [m] overall and near contact, in-collision accuracy (threshold 0), false negatives."""
    predicted = np.asarray(jax.jit(net.__call__)(jnp.asarray(q)))
    error = np.abs(predicted - d)
    near = np.abs(d) < NEAR_BAND
    colliding = d > 0
    return {
        "samples": int(len(d)),
        "mae_m": float(error.mean()),
        "mae_near_contact_m": float(error[near].mean()) if near.any() else None,
        "near_contact_samples": int(near.sum()),
        "collision_accuracy": float(((predicted > 0) == colliding).mean()),
        "false_negative_rate": float(((predicted <= 0) & colliding).sum() / max(colliding.sum(), 1)),
        # What the cost sees: max(0, net + margin) > 0 flags a collision with the default 2 cm margin.
        "false_negative_rate_at_2cm_margin": float(((predicted + 0.02 <= 0) & colliding).sum() / max(colliding.sum(), 1)),
        "false_positive_rate": float(((predicted > 0) & ~colliding).sum() / max((~colliding).sum(), 1)),
        "colliding_fraction": float(colliding.mean()),
    }


def evaluation_ms(net, q_sample, count: int = 15_000, calls: int = 30) -> float:
    """Median time [ms] of one jitted net evaluation on `count` configurations (500 x 30 rollout
    states: what the cost evaluates per MPC step)."""
    q = jnp.asarray(np.repeat(np.asarray(q_sample[:1], np.float32), count, 0))
    return round(time_calls(jax.jit(lambda q: net(q)), [(q,)], calls, warmup=0)["median_ms"], 2)


def plot(path: Path, histories: dict, robot_name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7, 4))
    for (name, history), colour in zip(histories.items(), ("tab:blue", "tab:orange", "tab:green")):
        axis.plot(history["train"], color=colour, ls="--", label=f"{name} train")
        axis.plot(history["val"], color=colour, label=f"{name} validation")
    axis.set(yscale="log", xlabel="epoch", ylabel="MSE [dm^2]", title=f"jointNERF self-distance training ({robot_name})")
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.quick:
        args.uniform, args.halton, args.near, args.epochs, args.features, args.ablation_features = (
            2000, 1000, 500, 2, [32, 32], [16])
    started = time.perf_counter()
    robot = sj.load_robot(args.robot)
    if robot.spheres_file is None:
        raise SystemExit(f"robot {robot.name!r} has no collision spheres (robot.json \"collision_spheres\"): "
                         "experiments/add_robot.py fits them")
    chain, spheres = robot.chain, robot.spheres_file
    output = Path("results") / "self_collision" / robot.name if args.output is None else args.output
    q, d = sample_dataset(chain, args.uniform, args.halton, args.near, args.seed, spheres)
    split = np.random.default_rng(args.seed + 1).permutation(len(q))
    n_val = len(q) // 7
    val, training = split[:n_val], split[n_val:]
    # Fresh test sets (other seed): uniform (the deployment distribution) and near contact only.
    q_test, d_test = sample_dataset(chain, max(args.uniform // 3, 1000), 0, max(args.near // 3, 500), args.seed + 100,
                                    spheres)
    uniform_test = slice(0, max(args.uniform // 3, 1000))
    print(f"data: {len(q)} samples ({(d > 0).mean():.1%} colliding, {(np.abs(d) < NEAR_BAND).mean():.1%} near contact), "
          f"generated in {time.perf_counter() - started:.1f} s")

    report = {"robot": robot.name, "features": list(args.features), "target_scale": TARGET_SCALE, "near_band_m": NEAR_BAND,
              "train_samples": int(len(training)), "val_samples": int(n_val),
              "data": {"uniform": args.uniform, "halton": args.halton, "near_contact": args.near}, "models": {}}
    nets, histories = {}, {}
    variants = [("sincos", "sincos", list(args.features)), ("scaled", "scaled", list(args.features))]
    if args.ablation_features and list(args.ablation_features) != list(args.features):
        variants.append((f"sincos_{'x'.join(map(str, args.ablation_features))}", "sincos", list(args.ablation_features)))
    for name, encoding, features in variants:
        net, history = train(chain, q[training], d[training], q[val], d[val], features, encoding, args)
        nets[name], histories[name] = net, history
        report["models"][name] = {
            "features": features, "encoding": encoding,
            "epochs": len(history["val"]), "train_seconds": round(history["seconds"], 1),
            "best_val_mse_dm2": float(min(history["val"])),
            "test_uniform": evaluate(net, q_test[uniform_test], d_test[uniform_test]),
            "test_all": evaluate(net, q_test, d_test),
            "eval_ms_15000": evaluation_ms(net, q_test[:1]),
        }
        m = report["models"][name]
        print(f"{name:>7}: {m['epochs']} epochs in {m['train_seconds']} s; uniform test MAE "
              f"{100 * m['test_uniform']['mae_m']:.2f} cm, near-contact MAE {100 * m['test_all']['mae_near_contact_m']:.2f} cm, "
              f"accuracy {m['test_uniform']['collision_accuracy']:.3f}, "
              f"false negatives {m['test_uniform']['false_negative_rate']:.3f}; "
              f"{m['eval_ms_15000']:.1f} ms per 15,000 evaluations")
    report["total_seconds"] = round(time.perf_counter() - started, 1)
    report["device"] = str(jax.devices()[0].device_kind)
    print(json.dumps(report, indent=1))
    if args.quick:
        return 0
    output.mkdir(parents=True, exist_ok=True)
    save_self_collision_net(output / "self_collision_net.npz", nets["sincos"])
    (output / "self_collision_report.json").write_text(json.dumps(report, indent=1) + "\n")
    plot(output / "self_collision_report.png", histories, robot.name)
    print(f"wrote {output / 'self_collision_net.npz'} and the report")
    return 0


if __name__ == "__main__":
    sys.exit(main())
