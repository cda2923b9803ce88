"""Studies as N cooperating processes on JAX's own multi-process runtime.

Every process runs the same command.  :func:`start` joins them with
``jax.distributed.initialize`` (coordinator address, process count and id from
``--coordinator``, ``--num-processes``, ``--process-id``, or from SLURM's environment as
JAX detects it); :func:`agree` checks that they were given the same study; each takes
:meth:`Processes.share` of the variant indices, blocks of 64 in index order, so that
every variant is computed by the same compiled block program at the same place in its
block as in a single process (:func:`mecanum_jax.map_batched`); :func:`gather_rows` and
:func:`sum_over` bring the shares together (``multihost_utils.process_allgather``, gloo
collectives on CPU).  The result is bit for bit the single process's; only process 0
writes.

Failures end in one line and a non-zero exit code, never a hang.  On the command line
each process runs its study in a forked child and watches it (Linux): JAX's runtime
aborts a process whose peer stopped sending heartbeats for ``timeout`` seconds, or whose
coordinator went away, with a long report; the watcher turns that report into one line
naming the process that stopped (exit code 1), or, at start-up, the coordinator that did
not answer or the processes that did not join (exit code 2).  A process that fails before
the study begins tells the others through the coordinator's key-value store, so that they
stop at once with its name instead of waiting.

Of JAX's internals this uses the distributed client's key-value store
(``jax._src.distributed.global_state.client``: the agreement, the exit), whether a backend
has started (``jax._src.xla_bridge``), and SLURM's coordinator address as JAX derives it
(``jax._src.clusters``, for the checks before joining only).  The watcher reads the
runtime's report (its wording, JAX 0.10); a report it does not know still ends in one line.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import hashlib
import math
import os
import re
import signal
import socket
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "Processes",
    "progress_reporter",
    "DistributedError",
    "DEFAULT_TIMEOUT",
    "add_arguments",
    "from_args",
    "from_environment",
    "start",
    "agree",
    "finished",
    "fingerprint",
    "gather_rows",
    "gather_owned",
    "from_process0",
    "sum_over",
]

#: Seconds to wait for the other processes: to join at start-up, to report at the
#: beginning of a study, and the heartbeat timeout after which a silent process counts as
#: dead.
DEFAULT_TIMEOUT = 120.0

_SLURM_VARS = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")


class DistributedError(ValueError):
    """Processes that cannot run a study together; the message is one line."""


@dataclasses.dataclass(frozen=True)
class Processes:
    """Who takes part: ``count`` processes, this one ``index``; ``coordinator`` HOST:PORT
    of process 0's service (None: detected, under SLURM); ``timeout`` seconds (see
    :data:`DEFAULT_TIMEOUT`); ``source``: "single", "flags" or "slurm"."""

    count: int = 1
    index: int = 0
    coordinator: str | None = None
    timeout: float = DEFAULT_TIMEOUT
    source: str = "single"

    @property
    def multi(self) -> bool:
        return self.count > 1

    @property
    def writes(self) -> bool:
        """Whether this process writes the study's outputs (process 0)."""
        return self.index == 0

    @property
    def label(self) -> str:
        return f"process {self.index} of {self.count}" if self.multi else ""

    def shares(self, n: int, block: int = 64) -> list[tuple[int, int]]:
        """``(first, count)`` of every process over indices ``0 .. n - 1``: whole blocks of
        ``block`` in order, the same number of blocks each (the last ones may get fewer
        indices, or none)."""
        per = math.ceil(math.ceil(n / block) / self.count) * block
        return [(min(i * per, n), max(0, min(per, n - i * per))) for i in range(self.count)]

    def share(self, n: int, block: int = 64) -> tuple[int, int]:
        """``(first, count)``: this process's part of indices ``0 .. n - 1``."""
        return self.shares(n, block)[self.index]


def add_arguments(parser) -> None:
    """The multi-process flags of a study command (argparse)."""
    g = parser.add_argument_group(
        "multi-process run",
        "N cooperating processes (jax.distributed) share one study: give all\n"
        "three, or none (one process; under srun, SLURM's environment)",
    )
    g.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="address of process 0, where it serves the coordinator (same on every process)",
    )
    g.add_argument("--num-processes", type=int, metavar="N", help="how many processes run the study")
    g.add_argument("--process-id", type=int, metavar="I", help="this process, 0 .. N-1 (0 writes the outputs)")
    g.add_argument(
        "--process-timeout",
        type=float,
        default=DEFAULT_TIMEOUT,
        metavar="S",
        help=f"seconds to wait for the others to join, and after which a silent one counts as "
        f"dead (default {DEFAULT_TIMEOUT:g})",
    )


def from_args(args) -> Processes:
    """The processes the flags of :func:`add_arguments` ask for; none given: SLURM's
    environment where it is set (:func:`from_environment`), else one process."""
    coordinator = getattr(args, "coordinator", None)
    count = getattr(args, "num_processes", None)
    index = getattr(args, "process_id", None)
    timeout = float(getattr(args, "process_timeout", DEFAULT_TIMEOUT))
    if not (timeout > 0 and math.isfinite(timeout)):
        raise DistributedError(f"--process-timeout must be a positive number of seconds, got {timeout:g}")
    given = [
        name
        for name, v in (("--coordinator", coordinator), ("--num-processes", count), ("--process-id", index))
        if v is not None
    ]
    if not given:
        return from_environment(timeout)
    if len(given) < 3:
        missing = sorted({"--coordinator", "--num-processes", "--process-id"} - set(given))
        raise DistributedError(
            f"{', '.join(given)} without {', '.join(missing)}: give --coordinator HOST:PORT, "
            "--num-processes N and --process-id I together (or none of them)"
        )
    assert count is not None and index is not None and coordinator is not None  # all three given
    if count < 1:
        raise DistributedError(f"--num-processes must be at least 1, got {count}")
    if not 0 <= index < count:
        raise DistributedError(f"--process-id {index} is outside 0..{count - 1} for --num-processes {count}")
    _split_address(coordinator, "--coordinator")
    return Processes(count, index, coordinator, timeout, "flags")


def from_environment(timeout: float = DEFAULT_TIMEOUT, environ=None) -> Processes:
    """SLURM's task count and rank where a step with several tasks runs us (``srun``), as
    ``jax.distributed.initialize()`` would detect them; otherwise one process."""
    env = os.environ if environ is None else environ
    if not all(k in env for k in _SLURM_VARS):
        return Processes(timeout=timeout)
    try:
        count, index = int(env["SLURM_NTASKS"]), int(env["SLURM_PROCID"])
    except ValueError:
        raise DistributedError(
            f"SLURM_NTASKS={env['SLURM_NTASKS']!r}, SLURM_PROCID={env['SLURM_PROCID']!r}: not integers"
        ) from None
    if count <= 1:
        return Processes(timeout=timeout)
    return Processes(count, index, None, timeout, "slurm")


def _split_address(address: str, flag: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise DistributedError(f"{flag} {address!r}: expected HOST:PORT with a port in 1..65535, e.g. node01:12345")
    return host, int(port)


def _slurm_coordinator() -> str | None:
    """The address JAX derives from SLURM's environment (first node of the step, a port
    from the job id), for the checks before joining; None where JAX's helper moved."""
    try:
        from jax._src.clusters.slurm_cluster import SlurmCluster

        return SlurmCluster.get_coordinator_address(None, os.environ.get("JAX_COORDINATOR_PORT"))
    except Exception:  # a private helper: without it, only the checks are skipped
        return None


# ---------------------------------------------------------------------------------------
# Joining


_state: dict[str, Any] = {"processes": None, "rounds": 0, "open_round": None, "complete": False}


def start(processes: Processes, watch: bool = False, prog: str = "mecanum-jax") -> int | None:
    """Join the other processes (nothing for one process); call before any JAX
    computation.  Returns None in the process that goes on to run the study; with
    ``watch`` (the command line, on Linux) this process forks, the child runs the study and
    this one returns the child's exit code once it ends, after turning a failure of JAX's
    runtime into one line ``PROG: error: ...`` (module docstring).  A script leaves
    ``watch`` off (both halves of a fork would go on with it): there a dead peer ends this
    process with JAX's own report.  Raises :class:`DistributedError` for a
    coordinator that cannot be used."""
    if not processes.multi:
        return None
    address = processes.coordinator or _slurm_coordinator()
    if address is not None:
        _preflight(processes, address)
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise DistributedError("the processes must join before JAX computes anything (start() came too late)")
    if watch and _can_watch():
        code = _fork_and_watch(processes, address, prog)
        if code is not None:
            return code
    _initialize(processes)
    return None


def _preflight(p: Processes, address: str) -> None:
    """Checks that give one clear line where JAX's runtime would abort: process 0's port
    must be free here; the others wait (up to the timeout) until something answers there."""
    host, port = _split_address(address, "--coordinator")
    try:
        socket.getaddrinfo(host, port)
    except OSError:
        raise DistributedError(f"--coordinator {address}: cannot resolve host {host!r}") from None
    if p.index == 0:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("", port))
            except OSError as exc:
                raise DistributedError(
                    f"--coordinator {address}: process 0 cannot serve on port {port} here "
                    f"({exc.strerror}); choose another port"
                ) from None
        return
    deadline = time.monotonic() + p.timeout
    while True:
        try:
            with socket.create_connection((host, port), timeout=min(2.0, p.timeout)):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise DistributedError(
                    f"--coordinator {address}: nothing answered there within {p.timeout:g} s (is process 0 "
                    "running, and is that an address this host reaches?)"
                ) from None
            time.sleep(0.25)


def _initialize(p: Processes) -> None:
    import jax

    # Cross-process collectives on CPU (the gather of the shares) go through gloo.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    t = max(1, int(math.ceil(p.timeout)))
    jax.distributed.initialize(
        coordinator_address=p.coordinator,
        num_processes=p.count,
        process_id=p.index,
        # (the others wait at the exit for process 0 to write the outputs, see _leaving,
        # so that JAX's own barrier at the exit is a short one)
        initialization_timeout=t,
        heartbeat_timeout_seconds=t,
        shutdown_timeout_seconds=t,
    )
    _state["processes"] = p
    atexit.register(_leaving)
    print(
        f"{p.label} joined ({jax.process_count()} processes, coordinator {p.coordinator or 'from SLURM'})",
        file=sys.stderr,
        flush=True,
    )


def _client():
    from jax._src import distributed

    client = distributed.global_state.client
    if client is None:
        raise DistributedError("the processes have not joined (call identification.studies.distributed.start first)")
    return client


def _leaving() -> None:
    """At exit.  After a study: process 0 (which has written the outputs by now) says so,
    the others wait for that, so that all reach JAX's barrier at the exit together.  Before
    or during one (a bad input found after joining, an exception): this process says that it
    stopped, so that the others stop at once (at the agreement) instead of waiting for it."""
    p = _state["processes"]
    if p is None:
        return
    try:
        client = _client()
        if _state["complete"]:
            if p.index == 0:
                client.key_value_set("mecanum-jax/written", "yes")
                return
            while True:  # process 0 may take a while to write; if it dies, JAX ends this one
                try:
                    client.blocking_key_value_get("mecanum-jax/written", int(p.timeout * 1000))
                    return
                except Exception as exc:
                    if "DEADLINE" not in str(exc).upper():
                        return
        k = _state["open_round"] or _state["rounds"] + 1
        client.key_value_set(f"mecanum-jax/agree/{k}/{p.index}", "!stopped")
        if p.index == 0:
            client.key_value_set(
                f"mecanum-jax/agree/{k}/verdict", "process 0 stopped before the study began (see its output)"
            )
    except Exception:  # the key is there already, or the service is gone
        pass


def finished(processes: Processes) -> None:
    """Mark the study done here (its results gathered): see :func:`_leaving`."""
    if processes.multi:
        _state["complete"] = True


# ---------------------------------------------------------------------------------------
# Agreement, gathering


def _canonical(obj) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [type(obj).__name__] + [[f.name, _canonical(getattr(obj, f.name))] for f in dataclasses.fields(obj)]
    if isinstance(obj, dict):
        return [[str(k), _canonical(v)] for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))]
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, (str, bool, int)) or obj is None:
        return obj
    if isinstance(obj, float):
        return float(obj).hex()
    if isinstance(obj, Path):
        return str(obj)
    a = np.asarray(obj)
    return [str(a.dtype), list(a.shape), hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()]


def fingerprint(*parts) -> str:
    """A digest of what defines a study (dataclasses, arrays, numbers, strings)."""
    return hashlib.sha256(repr(_canonical(list(parts))).encode()).hexdigest()[:32]


def agree(processes: Processes, digest: str, what: str = "study") -> None:
    """Every process must have the same ``digest`` (see :func:`fingerprint`): process 0
    compares them and announces the verdict.  Raises :class:`DistributedError` naming the
    first process that differs, stopped, or did not report within the timeout."""
    if not processes.multi:
        return
    client = _client()
    _state["rounds"] += 1
    k = _state["open_round"] = _state["rounds"]
    # Longer than the heartbeat timeout: a process that died is named by JAX's runtime
    # (see the watcher); this one is for a process that lives but does not come.
    ms = int((2 * processes.timeout + 5) * 1000)
    key = f"mecanum-jax/agree/{k}"
    client.key_value_set(f"{key}/{processes.index}", digest)
    if processes.index == 0:
        verdict = "ok"
        for i in range(1, processes.count):
            try:
                theirs = client.blocking_key_value_get(f"{key}/{i}", ms)
            except Exception:
                verdict = (
                    f"process {i} of {processes.count} did not reach the {what} within {2 * processes.timeout + 5:g} s"
                )
                break
            if theirs == "!stopped":
                verdict = f"process {i} of {processes.count} stopped before the {what} began (see its output)"
                break
            if theirs != digest:
                verdict = (
                    f"process {i} of {processes.count} was given another {what} than process 0 (spec, run, "
                    "options, --n or --seed differ): start every process with the same command and files"
                )
                break
        client.key_value_set(f"{key}/verdict", verdict)
    else:
        try:
            verdict = client.blocking_key_value_get(f"{key}/verdict", ms)
        except Exception:
            verdict = f"process 0 did not confirm the {what} within {2 * processes.timeout + 5:g} s"
    _state["open_round"] = None
    if verdict != "ok":
        raise DistributedError(verdict)


def _allgather(processes: Processes, array: np.ndarray) -> np.ndarray:
    """(count, ...) : every process's ``array`` (same shape and dtype on all)."""
    from jax.experimental import multihost_utils

    a = np.ascontiguousarray(array)
    if a.dtype == bool:
        return _allgather(processes, a.astype(np.uint8)).astype(bool)
    try:
        with _stdout_to_stderr():  # gloo greets its peers on stdout, where the study's table goes
            return np.asarray(multihost_utils.process_allgather(a, tiled=False))
    except Exception as exc:
        # A peer that died breaks the collective at once; JAX's runtime names it once its
        # heartbeats stop, which the watcher reports.  Give that the time to happen.
        time.sleep(2 * processes.timeout + 5)
        raise DistributedError(f"gathering the processes' shares failed ({str(exc).splitlines()[0]})") from None


@contextlib.contextmanager
def _stdout_to_stderr():
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def gather_rows(processes: Processes, rows: np.ndarray, n: int, block: int = 64) -> np.ndarray:
    """All ``n`` rows, in index order, from the processes' :meth:`Processes.share` of
    ``rows`` (this process's, leading axis its share's count)."""
    rows = np.asarray(rows)
    if not processes.multi:
        return rows
    shares = processes.shares(n, block)
    per = max(c for _, c in shares)
    pad = np.zeros((per,) + rows.shape[1:], rows.dtype)
    pad[: len(rows)] = rows
    every = _allgather(processes, pad)
    return np.concatenate([every[i, :c] for i, (_, c) in enumerate(shares)], axis=0)


def gather_owned(processes: Processes, rows: np.ndarray, n: int, block: int = 64) -> np.ndarray:
    """Rows ``0 .. len(rows) - 1`` of a study of ``n`` indices, each from the process whose
    :meth:`Processes.share` holds it (``rows`` has this process's filled in; copies, so
    exact)."""
    rows = np.asarray(rows)
    if not processes.multi:
        return rows
    every = _allgather(processes, rows)
    out = rows.copy()
    for i, (first, count) in enumerate(processes.shares(n, block)):
        out[first : first + count] = every[i, first : first + count]
    return out


def from_process0(processes: Processes, array: np.ndarray) -> np.ndarray:
    """Process 0's ``array`` (same shape and dtype on every process), on every process."""
    return _allgather(processes, array)[0] if processes.multi else np.asarray(array)


def sum_over(processes: Processes, array: np.ndarray) -> np.ndarray:
    """The sum of ``array`` over the processes, in process order (exact for integers)."""
    array = np.asarray(array)
    if not processes.multi:
        return array
    every = _allgather(processes, array)
    total = every[0].copy()
    for part in every[1:]:
        total += part
    return total


# ---------------------------------------------------------------------------------------
# The watcher


def _can_watch() -> bool:
    return sys.platform.startswith("linux") and hasattr(os, "fork")


_GLOG = re.compile(r"^[IWEF]\d{4} \d\d:\d\d:\d\d\.\d+\s+\d+ \S+:\d+\]")


def _fork_and_watch(p: Processes, address: str | None, prog: str) -> int | None:
    """Fork: the child returns None (and runs the study, its runtime's stderr through a
    pipe); the parent relays that stderr, waits, and returns the child's exit code."""
    sys.stdout.flush()
    sys.stderr.flush()
    parent = os.getpid()
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child
        os.close(r)
        _die_with(parent)
        own = os.dup(2)
        os.dup2(w, 2)  # JAX's and gloo's C++ logs go to the watcher ...
        os.close(w)
        sys.stderr = os.fdopen(own, "w", buffering=1)  # ... Python's own lines straight out
        return None
    os.close(w)
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGUSR1, signal.SIGUSR2):
        signal.signal(sig, lambda s, _f: os.kill(pid, s))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the terminal sends it to the child too
    held: list[str] = []
    size = 0
    with os.fdopen(r, "r", errors="replace") as pipe:
        for line in pipe:
            if line.startswith("[Gloo] "):  # connection chatter
                continue
            held.append(line)
            size += len(line)
            while size > 200_000 and len(held) > 1:
                size -= len(held.pop(0))
    _, status = os.waitpid(pid, 0)
    code = os.waitstatus_to_exitcode(status)
    report = "".join(held)
    if code >= 0 and "Terminating process because the JAX distributed service" not in report:
        sys.stderr.write(report)  # the runtime's warnings of a run that went well
        return code
    message, code = _explain(report, p, address, code)
    print(f"{prog}: error: {message}", file=sys.stderr, flush=True)
    return code


def _die_with(parent: int) -> None:
    """Linux: the child gets SIGKILL when the watcher dies (so that a killed process is
    really gone, and its peers see it)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:
        pass
    if os.getppid() != parent:
        os._exit(1)


def _explain(report: str, p: Processes, address: str | None, code: int) -> tuple[str, int]:
    """One line and an exit code for a child that JAX's runtime (or a signal) ended."""
    where = address or "the coordinator"
    dead = re.search(r"tasks are unhealthy \(stopped sending heartbeats\):\s*\n((?:\s*\d+\s*\n)+)", report)
    if dead:
        ids = ", ".join(dead.group(1).split())
        s = "" if "," not in ids else "es"
        return (
            f"process{s} {ids} of {p.count} stopped (no heartbeat for {p.timeout:g} s: died, killed, or its "
            f"host unreachable); {p.label} stops too"
        ), 1
    if "RegisterTask" in report or "DEADLINE_EXCEEDED" in report and "Connect" in report:
        if p.index == 0:
            return (
                f"not all {p.count} processes joined at {where} within {p.timeout:g} s (start every process, each "
                "with its own --process-id; under SLURM, start the study with srun)"
            ), 2
        return f"could not join the processes at {where} within {p.timeout:g} s (is process 0 running?)", 2
    if "ALREADY_EXISTS" in report or "already registered" in report.lower():
        return f"{p.label}: another process was started with the same --process-id {p.index}", 2
    if re.search(r"leader task|Failed to send RPC to coordination service|Connection reset|Socket closed", report):
        return (
            f"lost process 0, the coordinator at {where} (it died or its host became unreachable); {p.label} stops too"
        ), 1
    if code < 0:
        name = signal.Signals(-code).name if -code in signal.Signals._value2member_map_ else str(-code)
        return f"{p.label} was ended by signal {name}", 128 - code
    status = re.search(r"absl::Status: ([^\n]+)", report)
    return (f"{p.label}: JAX's distributed runtime stopped it ({status.group(1) if status else 'no reason given'})", 1)


def progress_reporter(progress, processes: Processes, total: int):
    """A :class:`mecanum_jax.ProgressReporter` of a study shared by ``processes``
    (``progress`` True: lines on stderr from the process that writes; a callable: a
    Progress to it, on every process), or None."""
    import mecanum_jax as mj

    if callable(progress):
        return mj.ProgressReporter(total, sink=progress)
    if progress and processes.writes:
        label = f"{processes.label}, its share: " if processes.multi else ""
        return mj.ProgressReporter(total, label=label)
    return None
