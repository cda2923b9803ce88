"""Large batches of variants: memory-bounded chunks, sharded across local devices.

``jax.vmap`` over a million variants of a 10 s rollout would hold every trajectory at
once.  :func:`map_batched` runs a per-variant function over a batch in chunks of fixed
size (one compilation for all chunks: the last chunk is padded, then trimmed) and, when
several devices are present, splits each chunk across them with ``jax.sharding`` so that
every device (GPU, or CPU "device" under
``XLA_FLAGS=--xla_force_host_platform_device_count=N``) runs its share.  An optional
``reduce`` folds each chunk's results into a running value so that only that value stays in
memory.

Results do not depend on the chunk size or the number of devices: each variant is
computed by the same element-wise program whatever batch it sits in.
"""

from __future__ import annotations

import math
import sys
from typing import Any, Callable, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["map_batched", "batch_size"]


def batch_size(batched: Any) -> int:
    """The common leading-axis length of every leaf of ``batched``."""
    sizes = {np.shape(leaf)[0] for leaf in jax.tree_util.tree_leaves(batched)}
    if len(sizes) != 1:
        raise ValueError(f"batched leaves must share one leading axis length, got {sorted(sizes)}")
    return sizes.pop()


def _take(tree: Any, start: int, stop: int, pad_to: int) -> Any:
    def take(leaf):
        part = leaf[start:stop]
        missing = pad_to - part.shape[0]
        if missing:
            # Repeat the last variant: a valid input, computed and then thrown away.
            part = np.concatenate([part, np.repeat(part[-1:], missing, axis=0)], axis=0)
        return part

    return jax.tree_util.tree_map(take, tree)


def map_batched(
    fn: Callable[[Any], Any],
    batched: Any,
    chunk_size: int | None = None,
    devices: Sequence[jax.Device] | None = None,
    reduce: Callable[[Any, Any], Any] | None = None,
    progress: bool = False,
) -> Any:
    """Apply ``fn`` to each variant of ``batched`` (leaves with a shared leading axis N).

    Args:
        fn: per-variant function of one unbatched pytree (it is vmapped here; close over
            anything shared by all variants).
        batched: pytree of arrays, leading axis N.
        chunk_size: variants per compiled call (rounded up to a multiple of the device
            count); default all of them.
        devices: devices to shard over; default ``jax.local_devices()``.
        reduce: ``reduce(acc, chunk_result) -> acc``; ``acc`` starts as ``None`` and the
            chunk result has padded variants removed.  Without it, results are gathered to
            host memory (numpy) with leading axis N.
        progress: print a line per chunk on stderr.

    Returns:
        The stacked results (numpy), or the final ``reduce`` value.
    """
    n = batch_size(batched)
    devices = list(devices) if devices is not None else jax.local_devices()
    n_dev = len(devices)
    chunk = n if chunk_size is None else min(int(chunk_size), n)
    if chunk < 1:
        raise ValueError(f"chunk_size must be positive, got {chunk_size!r}")
    chunk = int(math.ceil(chunk / n_dev) * n_dev)
    batched = jax.tree_util.tree_map(np.asarray, batched)

    if n_dev > 1:
        mesh = Mesh(np.asarray(devices), ("batch",))
        sharding = NamedSharding(mesh, PartitionSpec("batch"))
        compiled = jax.jit(jax.vmap(fn), in_shardings=(sharding,), out_shardings=sharding)
        place = lambda tree: jax.device_put(tree, sharding)  # noqa: E731
    else:
        compiled = jax.jit(jax.vmap(fn))
        place = lambda tree: jax.device_put(tree, devices[0])  # noqa: E731

    acc = None
    pieces = []
    n_chunks = int(math.ceil(n / chunk))
    for i, start in enumerate(range(0, n, chunk)):
        stop = min(start + chunk, n)
        out = compiled(place(_take(batched, start, stop, chunk)))
        out = jax.tree_util.tree_map(lambda x: np.asarray(x)[: stop - start], out)
        if reduce is None:
            pieces.append(out)
        else:
            acc = reduce(acc, out)
        if progress:
            print(f"chunk {i + 1}/{n_chunks}: {stop}/{n} variants", file=sys.stderr, flush=True)
    if reduce is not None:
        return acc
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *pieces)

