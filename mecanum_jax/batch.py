"""Large batches of variants: memory-bounded chunks, sharded across local devices.

``jax.vmap`` over a million variants of a 10 s rollout would hold every trajectory at
once.  :func:`map_batched` runs a per-variant function over a batch in chunks of fixed
size (one compilation for all chunks: the last chunk is padded, then trimmed) and, when
several devices are present, splits each chunk across them (each share committed to its
device with ``jax.device_put``) so that every device (GPU, or CPU "device" under
``XLA_FLAGS=--xla_force_host_platform_device_count=N``) runs its share.  An optional
``reduce`` folds each chunk's results into a running value so that only that value stays in
memory.

Results do not depend on the chunk size or the number of devices: every variant is
computed by the same compiled block program at the same place in its block.

Progress: a chunk runs as several compiled calls of a few blocks (about 256 variants) per
device, so that even a batch that fits in one chunk reports as it goes; a
:class:`ProgressReporter` prints variants done, rate and time left at most every two
seconds.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax import lax

__all__ = ["map_batched", "batch_size", "Progress", "ProgressReporter"]


@dataclasses.dataclass(frozen=True)
class Progress:
    """Where a batch stands: ``done`` of ``total`` variants after ``elapsed_s`` seconds,
    at ``rate`` variants per second (since the first report, i.e. without compilation),
    ``eta_s`` seconds left at that rate (None before a rate is known)."""

    done: int
    total: int
    elapsed_s: float
    rate: float | None
    eta_s: float | None

    def line(self) -> str:
        rate = f"{self.rate:,.0f}/s" if self.rate else "rate pending"
        left = (
            "done"
            if self.done >= self.total
            else (f"{_duration(self.eta_s)} left" if self.eta_s is not None else "time left pending")
        )
        return f"{self.done:,}/{self.total:,} variants, {rate}, {left} ({_duration(self.elapsed_s)} so far)"


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


class ProgressReporter:
    """Collects ``update(done)`` calls (from any thread) and passes a :class:`Progress` to
    ``sink`` at most every ``every`` seconds and once at the end; the default sink prints
    :meth:`Progress.line` on stderr after ``label``."""

    def __init__(self, total: int, label: str = "", every: float = 2.0, sink: Callable[[Progress], None] | None = None):
        self.total, self.label, self.every = int(total), label, float(every)
        self.sink = sink if sink is not None else self._print
        self._lock = threading.Lock()
        self._start = time.perf_counter()
        self._first: tuple[float, int] | None = None  # (time, done) of the first report
        self._last = -math.inf
        self._done = 0

    def _print(self, p: Progress) -> None:
        print(f"{self.label}{p.line()}", file=sys.stderr, flush=True)

    def update(self, done: int) -> None:
        now = time.perf_counter()
        with self._lock:
            done = min(int(done), self.total)
            if done <= self._done:
                return
            self._done = done
            if self._first is None:
                self._first = (now, done)
            if done < self.total and now - self._last < self.every:
                return
            self._last = now
            t1, d1 = self._first
            rate = (done - d1) / (now - t1) if now > t1 and done > d1 else None
            eta = (self.total - done) / rate if rate else None
            progress = Progress(done, self.total, now - self._start, rate, eta)
        self.sink(progress)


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
    progress: bool | Callable[[int, int], None] = False,
    block_size: int = 64,
) -> Any:
    """Apply ``fn`` to each variant of ``batched`` (leaves with a shared leading axis N).

    The work is cut into blocks of ``block_size`` variants, each computed by the same
    compiled ``vmap`` of ``fn``; a chunk is a whole number of blocks per device, and each
    device runs ``lax.map`` over its own blocks.  Because XLA's CPU code for
    a batched loop depends on the batch length (vector body and remainder loops round
    differently in the last bit), this fixed block is what makes the results
    bit-identical for every ``chunk_size`` and device count.  A plain ``jax.vmap`` over
    all N agrees to rounding (about 1e-16 relative), and bit for bit when N equals
    ``block_size``.

    Args:
        fn: per-variant function of one unbatched pytree (it is vmapped here; close over
            anything shared by all variants).
        batched: pytree of arrays, leading axis N.
        chunk_size: variants per compiled call (rounded up to whole blocks on every
            device); default all of them.  It bounds memory: results of one chunk at a time
            live on the devices.
        devices: devices to shard over; default ``jax.local_devices()``.
        reduce: ``reduce(acc, chunk_result) -> acc``; ``acc`` starts as ``None`` and the
            chunk result has padded variants removed.  Without it, results are gathered to
            host memory (numpy) with leading axis N.
        progress: ``True``: a progress line (variants done, rate, time left) on stderr at
            most every two seconds; or ``progress(done, n)``, called as calls of about 256
            variants finish.
        block_size: variants per vmapped block (the unit of bit-reproducibility).

    Returns:
        The stacked results (numpy), or the final ``reduce`` value.
    """
    n = batch_size(batched)
    devices = list(devices) if devices is not None else jax.local_devices()
    n_dev = len(devices)
    block = int(block_size)
    if block < 1:
        raise ValueError(f"block_size must be positive, got {block_size!r}")
    wanted = n if chunk_size is None else int(chunk_size)
    if wanted < 1:
        raise ValueError(f"chunk_size must be positive, got {chunk_size!r}")
    per_device_blocks = max(1, math.ceil(min(wanted, n) / (block * n_dev)))
    chunk = per_device_blocks * block * n_dev
    batched = jax.tree_util.tree_map(np.asarray, batched)

    # Every device runs the same single-device program on its own share, dispatched
    # asynchronously so that the devices work at once.  (A GSPMD-partitioned jit over a
    # NamedSharding compiles the per-device loop differently and loses bit-identity with
    # the one-device result, which is why the shares are placed device by device.)
    report = progress if callable(progress) else None
    if progress is True:
        reporter = ProgressReporter(n)

        def report(done, total):
            reporter.update(done)

    # Each device's share of a chunk is dispatched as calls of a few blocks each (about
    # 256 variants: short enough to report progress between them, long enough that the
    # dispatch costs nothing), all queued at once; their results are read in order.
    compiled = jax.jit(lambda tree: lax.map(jax.vmap(fn), tree))
    share = chunk // n_dev
    call_blocks = max(d for d in range(1, max(1, 256 // block) + 1) if per_device_blocks % d == 0)
    calls = per_device_blocks // call_blocks
    done = [0]

    def blocks(tree, start):
        part = _take(tree, start, start + call_blocks * block, call_blocks * block)
        return jax.tree_util.tree_map(lambda x: x.reshape((call_blocks, block) + x.shape[1:]), part)

    def run_chunk(tree, real):
        outs = [
            [compiled(jax.device_put(blocks(tree, j * share + k * call_blocks * block), dev)) for k in range(calls)]
            for j, dev in enumerate(devices)
        ]
        results = [[None] * calls for _ in devices]
        for k in range(calls):  # in the order the calls finish, roughly
            for j in range(n_dev):
                results[j][k] = jax.tree_util.tree_map(np.asarray, outs[j][k])
                outs[j][k] = None
                if report is not None:
                    done[0] += min(call_blocks * block, max(0, real - j * share - k * call_blocks * block))
                    report(done[0], n)
        return jax.tree_util.tree_map(
            lambda *xs: np.concatenate([x.reshape((-1,) + x.shape[2:]) for x in xs]),
            *[r for row in results for r in row],
        )

    acc = None
    pieces = []
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        out = run_chunk(_take(batched, start, stop, chunk), stop - start)
        out = jax.tree_util.tree_map(lambda x: x[: stop - start], out)
        if reduce is None:
            pieces.append(out)
        else:
            acc = reduce(acc, out)
    if reduce is not None:
        return acc
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *pieces)
