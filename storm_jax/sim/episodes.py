"""Many episodes through one compiled closed loop: chunks of worlds, sharded over the devices.

A chunk of worlds is one call of the jitted MJX loop. On several devices the world axis of each
chunk is split over them with JAX's own sharding (a 1-D mesh), so a multi-GPU machine is used
without code changes; on the CPU `XLA_FLAGS=--xla_force_host_platform_device_count=2` shows the
same path.
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from storm_jax.sim.closed_loop import ClosedLoop, EpisodeLog


def _chunk_size(worlds: int, requested: int | None, num_devices: int) -> int:
    size = worlds if requested is None else min(int(requested), worlds)
    if size < 1:
        raise ValueError(f"chunk size must be >= 1, got {requested}")
    return math.ceil(size / num_devices) * num_devices  # every device gets the same share


def run_episodes(loop: ClosedLoop, start_positions, goals: Sequence, seed: int, *, chunk_size: int | None = None,
                 devices: Sequence[jax.Device] | None = None, progress: bool = False, keys: Sequence | None = None,
                 weights: Sequence | None = None) -> EpisodeLog:
    """Runs len(goals) episodes (start_positions [W, dof], one goal / task-parameter pytree each) and
    returns one numpy log.

    Keys come from `seed` (world i gets split(key(seed), W)[i], whatever the chunking), so results
    do not depend on the chunk size or the number of devices; `keys` (W PRNG keys) overrides them.
    weights: None, or W (weights {term: {field: value}} or None, temperature or None) pairs: each
    world's runtime cost weights and temperature (a weight sweep in one compiled loop). The last
    chunk is padded by repeating its last world; the padding is dropped from the log.
    """
    starts = np.asarray(start_positions, np.float32)
    goals = list(goals)
    worlds = starts.shape[0]
    if len(goals) != worlds:
        raise ValueError(f"{len(goals)} goals for {worlds} start configurations")
    devices = list(devices or jax.devices())
    size = _chunk_size(worlds, chunk_size, len(devices))
    keys = jax.random.split(jax.random.key(seed), worlds) if keys is None else list(keys)
    if len(keys) != worlds or (weights is not None and len(weights) != worlds):
        raise ValueError(f"need one key and one weight setting per world ({worlds})")
    sharding = NamedSharding(Mesh(np.array(devices), ("worlds",)), PartitionSpec("worlds")) if len(devices) > 1 else None
    chunks = range(0, worlds, size)
    if progress:
        from tqdm import tqdm  # progress bars are for scripts; the library never imports tqdm

        chunks = tqdm(chunks, desc="episodes", unit="chunk", total=math.ceil(worlds / size))
    logs = []
    for first in chunks:
        index = np.minimum(np.arange(first, first + size), worlds - 1)  # pad with the last world
        chosen = None if weights is None else [weights[i] for i in index]
        params = loop.initial_params(starts[index], [goals[i] for i in index], [keys[i] for i in index],
                                     None if chosen is None else [w for w, _ in chosen],
                                     None if chosen is None else [t for _, t in chosen])
        chunk_starts = jnp.asarray(starts[index])
        if sharding is not None:
            chunk_starts, params = jax.device_put((chunk_starts, params), sharding)
        log = loop.simulate(chunk_starts, params).to_numpy()
        keep = min(size, worlds - first)
        logs.append(jax.tree.map(lambda x: x[:keep], log))
    return jax.tree.map(lambda *parts: np.concatenate(parts, axis=0), *logs)
