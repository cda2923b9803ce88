"""Compile time apart from run time.

A cold fit on two cores is mostly XLA compiling: users should see how much, and whether the
persistent compilation cache took it away.  :class:`CompileClock` sums JAX's own duration
events (``jax.monitoring``) for tracing, lowering and the backend compile while it is
entered; what is left of the wall time is running.

    with mj.CompileClock() as clock:
        result = fit_run(run)
    print(clock.summary())   # "41.2 s: compile 27.5 s (15 programs), run 13.7 s"
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import jax
import jax.monitoring

__all__ = ["CompileClock", "compilation_cache_dir", "enable_compilation_cache"]

#: Environment variable naming the folder of JAX's persistent compilation cache; "off"
#: (or "0", "") turns it off.  Default: a per-user cache folder.
CACHE_ENV = "MECANUM_JAX_CACHE"
#: Most bytes the persistent compilation cache keeps (least recently used entries go
#: first); a cold fit writes a few tens of MB.
CACHE_MAX_BYTES = 2 * 2**30

#: The ``jax.monitoring`` duration events that count as compiling: tracing to a jaxpr,
#: lowering it to MLIR, and XLA's backend compile (which, for a program found in the
#: persistent compilation cache, is the time to read it from there).
COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)
_BACKEND = "/jax/core/compile/backend_compile_duration"
_CACHE_HIT = "/jax/compilation_cache/cache_hits"

_lock = threading.Lock()
_open: list[CompileClock] = []
_listening = False


def _listener(event: str, duration_secs: float, **_kwargs: str | int) -> None:
    if event not in COMPILE_EVENTS:
        return
    with _lock:
        for clock in _open:
            clock.compile_s += duration_secs
            clock.programs += event == _BACKEND


def _count_listener(event: str, **_kwargs: str | int) -> None:
    if event != _CACHE_HIT:
        return
    with _lock:
        for clock in _open:
            clock.cache_hits += 1


class CompileClock:
    """Context manager: ``wall_s``, ``compile_s`` (tracing, lowering, backend compile),
    ``run_s`` (the rest), ``programs`` (backend compiles, cache reads included) and
    ``cache_hits`` (of those, read from the persistent cache) of what ran inside.  Clocks
    may nest; each counts every compile of the process while it is open (any thread)."""

    def __init__(self) -> None:
        self.wall_s = 0.0
        self.compile_s = 0.0
        self.programs = 0
        self.cache_hits = 0
        self._start = 0.0

    def __enter__(self) -> CompileClock:
        global _listening
        with _lock:
            if not _listening:  # jax.monitoring has no unregister: one listener for the process
                jax.monitoring.register_event_duration_secs_listener(_listener)
                jax.monitoring.register_event_listener(_count_listener)
                _listening = True
            _open.append(self)
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        self.wall_s = time.perf_counter() - self._start
        with _lock:
            _open.remove(self)

    @property
    def run_s(self) -> float:
        """Wall time less compile time (at least 0: compiles in other threads also count)."""
        return max(self.wall_s - self.compile_s, 0.0)

    def to_dict(self) -> dict[str, float | int]:
        return {
            "wall_s": self.wall_s,
            "compile_s": self.compile_s,
            "run_s": self.run_s,
            "programs_compiled": self.programs,
            "programs_from_cache": self.cache_hits,
        }

    def summary(self) -> str:
        cached = f", {self.cache_hits} from the cache" if self.cache_hits else ""
        return (
            f"{self.wall_s:.1f} s: compile {self.compile_s:.1f} s ({self.programs} programs{cached}), "
            f"run {self.run_s:.1f} s"
        )


def compilation_cache_dir() -> Path | None:
    """Where compiled programs are kept between runs (None: off): ``$MECANUM_JAX_CACHE``,
    else ``$XDG_CACHE_HOME/mecanum-jax/jax`` (``~/.cache/mecanum-jax/jax``)."""
    value = os.environ.get(CACHE_ENV)
    if value is not None:
        return None if value.strip().lower() in ("", "0", "off", "none") else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "mecanum-jax" / "jax"


def enable_compilation_cache(folder: str | Path | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache in ``folder`` (default
    :func:`compilation_cache_dir`; the command line calls this): a fit compiles for tens
    of seconds cold, and a second process fitting the same shapes then reads its programs
    instead.  Returns the folder, or None where the cache is off or the folder cannot be
    made (a read-only home: the fit runs without it rather than fail).

    A size limit (:data:`CACHE_MAX_BYTES`) is set because it is what makes JAX lock each
    read and write of the folder (with ``filelock``): without it an entry is written in
    place, and a second process can read it half-written (concurrent fits, a study over
    several processes); JAX then warns and compiles again.  (A truncated entry gives that
    warning, tested by hand; the two crashes seen in long test processes were inside JAX's
    deserialisation of entries, which is why the test suite runs without the cache.)"""
    path = Path(folder).expanduser() if folder is not None else compilation_cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Keep every program: a fit compiles some 60, most under half a second each; with a
    # 0.5 s floor the bench counted 49 of 64 left out, compiled again in every warm fit.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    _add_access_times(path)
    return path


def _add_access_times(path: Path) -> None:
    """Give every entry of the folder the access-time file that JAX's eviction reads: entries
    written without a size limit (an older mecanum-jax, or a script) have none, and then
    every later write failed with a warning and was not kept.  Under JAX's own lock."""
    import filelock

    try:
        with filelock.FileLock(path / ".lockfile", timeout=30):
            for entry in path.glob("*-cache"):
                stamp = path / (entry.name.removesuffix("-cache") + "-atime")
                if not stamp.exists():
                    stamp.write_bytes(entry.stat().st_mtime_ns.to_bytes(8, "little"))
    except (filelock.Timeout, OSError):
        pass  # another process holds the folder for long, or it is read-only: JAX copes
