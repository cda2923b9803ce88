"""Run logs: read and write ROS 2 recordings in MCAP (``../shared/design/run-log-format.md``).

A :class:`RunLog` holds, per stream, its own timestamps (seconds from the first sample of
the run) and values; nothing puts the streams on a common grid.  :func:`load_run` reads a
``.mcap`` file or a rosbag2 folder (split files included), checks what it reads and says
what it repaired; :func:`save_run` writes a log in the same format, plus ``/tf``, a
``nav_msgs/msg/Path`` and a simulated-pose topic for viewing in Foxglove.

Every problem with an input raises a :class:`LogError` subclass whose message says what is
wrong and where; repairs (dropped NaNs, sorted stamps, normalised quaternions, salvaged
chunks) are listed in ``RunLog.problems`` and issued as :class:`LogWarning`.
"""

from __future__ import annotations

import dataclasses
import io
import math
import re
import warnings
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ._atomic import atomic_path
from .kinematics import WHEEL_NAMES
from .msgdefs import schema_text
from .params import PARAM_NAMES

__all__ = [
    "DEFAULT_TOPICS",
    "LogError",
    "LogWarning",
    "NotMcapError",
    "MissingTopicsError",
    "WrongTypeError",
    "WheelNameError",
    "BadDataError",
    "DamagedLogError",
    "Stream",
    "RunLog",
    "describe_log",
    "load_run",
    "save_run",
    "wheel_index",
    "yaw_from_quaternion",
    "zoh_resample",
]

#: Default topic names by role; every one can be remapped (``topics={"pose": "/vicon"}``).
DEFAULT_TOPICS = {
    "torques": "/wheel_torques",
    "joints": "/joint_states",
    "pose": "/mocap/pose",
    "imu": "/imu",
}

_TYPES = {
    "torques": "sensor_msgs/msg/JointState",
    "joints": "sensor_msgs/msg/JointState",
    "pose": "geometry_msgs/msg/PoseStamped",
    "imu": "sensor_msgs/msg/Imu",
}

_MAGIC = b"\x89MCAP0\r\n"
_QOS = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n"
    "  deadline:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  avoid_ros_namespace_conventions: false\n"
)
#: Deviation of a quaternion's norm from 1 beyond which normalising it is reported.
QUATERNION_TOLERANCE = 1e-3
#: Fewest samples a stream may keep after cleaning.
MIN_SAMPLES = 2


class LogError(Exception):
    """A recording cannot be used as it is; the message says what and where."""


class NotMcapError(LogError):
    pass


class MissingTopicsError(LogError):
    pass


class WrongTypeError(LogError):
    pass


class WheelNameError(LogError):
    pass


class BadDataError(LogError):
    pass


class DamagedLogError(LogError):
    pass


class LogWarning(UserWarning):
    """Something in a recording was repaired (the message says what and how much)."""


@dataclasses.dataclass
class Stream:
    """One measured stream: ``t`` (n,) seconds from the start of the run, ``values`` (n, k).

    ``extra`` holds further per-sample arrays of the same stream (wheel rates of the
    encoders, linear acceleration of the IMU).
    """

    t: np.ndarray
    values: np.ndarray
    extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0


@dataclasses.dataclass
class RunLog:
    """A recorded (or simulated) run.

    Attributes:
        torques: wheel torques [N m], values (T, 4) in wheel order 1..4, each held until the
            next sample.
        joints: wheel angles [rad] (N, 4); ``extra["velocity"]`` wheel rates where logged.
        pose: x, y [m] and unwrapped heading psi [rad] of C, values (K, 3).
        imu: yaw rate [rad/s] (M, 1); ``extra["linear_acceleration"]`` (M, 2) body x, y.
        sim_pose: a simulated pose to show beside the measured one (written as ``/sim/pose``).
        vehicle: ``mecanum_jax.vehicle`` metadata as floats (parameter defaults).
        truth: ``mecanum_jax.truth`` metadata (synthetic logs only; fits never read it).
        info: ``mecanum_jax.run`` metadata.
        start_ns: absolute time of t = 0 [ns since the epoch].
        frame_id: world frame of the pose.
        problems: what was repaired while reading.
    """

    torques: Stream | None = None
    joints: Stream | None = None
    pose: Stream | None = None
    imu: Stream | None = None
    sim_pose: Stream | None = None
    vehicle: dict[str, float] = dataclasses.field(default_factory=dict)
    truth: dict[str, float] = dataclasses.field(default_factory=dict)
    info: dict[str, str] = dataclasses.field(default_factory=dict)
    start_ns: int = 0
    frame_id: str = "world"
    problems: list[str] = dataclasses.field(default_factory=list)

    def streams(self) -> dict[str, Stream]:
        return {k: getattr(self, k) for k in ("torques", "joints", "pose", "imu", "sim_pose")
                if getattr(self, k) is not None}

    @property
    def duration(self) -> float:
        ts = [s.t for s in self.streams().values() if len(s)]
        return float(max(t[-1] for t in ts) - min(t[0] for t in ts)) if ts else 0.0

    def require(self, roles: Iterable[str], min_duration: float = 0.0, source: str = "") -> None:
        """Raise :class:`MissingTopicsError` / :class:`BadDataError` unless the run has the
        given streams, overlapping for at least ``min_duration`` seconds."""
        where = f"{source}: " if source else ""
        missing = [r for r in roles if getattr(self, r) is None]
        if missing:
            names = ", ".join(f"{DEFAULT_TOPICS.get(r, r)} ({_TYPES.get(r, '?')})" for r in missing)
            raise MissingTopicsError(f"{where}this needs {names}, which the log does not have")
        streams = [getattr(self, r) for r in roles]
        if streams:
            start = max(s.t[0] for s in streams)
            stop = min(s.t[-1] for s in streams)
            if stop - start < min_duration:
                raise BadDataError(
                    f"{where}the streams {', '.join(roles)} overlap for {max(stop - start, 0):.3f} s; "
                    f"at least {min_duration:g} s is needed"
                )


# ---------------------------------------------------------------------------- helpers


def wheel_index(name: str) -> int | None:
    """The paper's wheel index 0..3 of a joint name, or None (run-log-format: wheel names)."""
    base = name.strip().lower()
    for suffix in ("_wheel_joint", "_joint", "_wheel"):
        if base.endswith(suffix):
            base = base[: -len(suffix)]
            break
    if base in WHEEL_NAMES:
        return WHEEL_NAMES.index(base)
    match = re.fullmatch(r"wheel_([1-4])", base)
    return int(match.group(1)) - 1 if match else None


def yaw_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Heading from unit quaternions (..., 4) in (x, y, z, w) order; roll, pitch ignored."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def zoh_resample(t_samples: np.ndarray, values: np.ndarray, t_grid: np.ndarray) -> np.ndarray:
    """Zero-order hold: at each ``t_grid`` the latest sample at or before it (the first
    sample before the stream starts)."""
    idx = np.searchsorted(t_samples, t_grid, side="right") - 1
    return values[np.clip(idx, 0, len(t_samples) - 1)]


def _stamp_ns(header, log_time: int) -> int:
    ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    return ns if ns != 0 else int(log_time)


def _is_mcap(path: Path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(len(_MAGIC)) == _MAGIC


def _log_files(path: Path) -> list[Path]:
    if path.is_dir():
        listed: list[Path] = []
        meta = path / "metadata.yaml"
        if meta.is_file():
            names = re.findall(r"^\s*-\s*(\S+\.mcap)\s*$", meta.read_text(errors="replace"), re.M)
            listed = [path / n for n in names if (path / n).is_file()]
        if not listed:
            def order(p: Path):
                m = re.search(r"_(\d+)\.mcap$", p.name)
                return (int(m.group(1)) if m else -1, p.name)

            listed = sorted(path.glob("*.mcap"), key=order)
        if not listed:
            raise NotMcapError(f"{path}: folder holds no .mcap files (a rosbag2 folder has metadata.yaml and *_0.mcap)")
        return listed
    if not path.exists():
        raise LogError(f"{path}: no such file or folder")
    return [path]


# ---------------------------------------------------------------------------- reading


@dataclasses.dataclass
class _Raw:
    """What one pass over the files gathered, before decoding."""

    channels: dict[str, tuple[str, str]] = dataclasses.field(default_factory=dict)  # topic -> (type, encoding)
    messages: dict[str, list[tuple[int, bytes, Any]]] = dataclasses.field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)
    notes: list[str] = dataclasses.field(default_factory=list)


def _scan_indexed(fh, wanted: set[str], raw: _Raw) -> None:
    from mcap.reader import make_reader

    # CRCs catch a chunk that decompresses to garbage; the linear scan then skips it.
    reader = make_reader(fh, validate_crcs=True)
    summary = reader.get_summary()
    if summary is not None:
        for ch in summary.channels.values():
            sc = summary.schemas.get(ch.schema_id)
            raw.channels[ch.topic] = (sc.name if sc else "", ch.message_encoding)
    if isinstance(wanted, _AllTopics):
        topics = None
    else:
        topics = [t for t in wanted if t in raw.channels] if summary is not None else list(wanted)
    found: dict[str, list] = {}
    if topics is None or topics:
        for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=False):
            raw.channels.setdefault(channel.topic, (schema.name if schema else "", channel.message_encoding))
            found.setdefault(channel.topic, []).append((message.log_time, message.data, schema))
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    for topic, items in found.items():
        raw.messages.setdefault(topic, []).extend(items)
    raw.metadata.update(metadata)


def _scan_linear(fh, wanted: set[str], raw: _Raw, name: str) -> None:
    """Record by record; skips chunks that fail to decompress, stops at the damage."""
    from mcap.records import Channel, Chunk, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    size = fh.seek(0, io.SEEK_END)
    fh.seek(0)
    schemas: dict[int, Any] = {}
    chan: dict[int, Any] = {}
    kept = skipped_chunks = 0

    def take(record) -> None:
        nonlocal kept
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            chan[record.id] = record
            sc = schemas.get(record.schema_id)
            raw.channels.setdefault(record.topic, (sc.name if sc else "", record.message_encoding))
        elif isinstance(record, Message):
            ch = chan.get(record.channel_id)
            if ch is not None and ch.topic in wanted:
                raw.messages.setdefault(ch.topic, []).append(
                    (record.log_time, record.data, schemas.get(ch.schema_id)))
                kept += 1
        elif isinstance(record, Metadata):
            raw.metadata[record.name] = dict(record.metadata)

    reader = StreamReader(fh, emit_chunks=True, record_size_limit=size)
    try:
        for record in reader.records:
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception:  # noqa: BLE001 -- any decompression or CRC failure
                    skipped_chunks += 1
                    continue
                for r in inner:
                    take(r)
            else:
                take(record)
    except Exception as exc:  # noqa: BLE001 -- truncation surfaces as many error types
        raw.notes.append(
            f"{name}: damaged at byte {fh.tell()} of {size} ({type(exc).__name__}); "
            f"kept the {kept} messages before it"
        )
    if skipped_chunks:
        raw.notes.append(f"{name}: skipped {skipped_chunks} chunk(s) that would not decompress")


def _gather(files: list[Path], wanted: set[str]) -> _Raw:
    raw = _Raw()
    for path in files:
        if not _is_mcap(path):
            raise NotMcapError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
        with open(path, "rb") as fh:
            attempt = _Raw()
            try:
                _scan_indexed(fh, wanted, attempt)
            except Exception as exc:  # noqa: BLE001 -- fall back to the linear scan
                attempt = _Raw()
                attempt.notes.append(f"{path}: indexed read failed ({type(exc).__name__}); read it linearly")
                fh.seek(0)
                _scan_linear(fh, wanted, attempt, str(path))
        for topic, value in attempt.channels.items():
            raw.channels.setdefault(topic, value)
        for topic, items in attempt.messages.items():
            raw.messages.setdefault(topic, []).extend(items)
        raw.metadata.update(attempt.metadata)
        raw.notes.extend(attempt.notes)
    return raw


def _floats(meta: dict[str, str], where: str) -> dict[str, float]:
    out = {}
    for key, text in meta.items():
        if key not in PARAM_NAMES:
            continue
        try:
            out[key] = float(text)
        except ValueError:
            raise BadDataError(f"{where}: metadata {key} = {text!r} is not a number") from None
    return out


def _clean(topic: str, t_ns: np.ndarray, cols: dict[str, np.ndarray], problems: list[str]):
    """Drop non-finite samples, sort, drop exact duplicate stamps; returns t_ns, cols."""
    where = topic
    finite = np.ones(len(t_ns), bool)
    for arr in cols.values():
        finite &= np.all(np.isfinite(arr.reshape(len(t_ns), -1)), axis=1)
    bad = int(np.sum(~finite))
    if bad:
        problems.append(f"{where}: dropped {bad} of {len(t_ns)} samples with NaN or infinite values")
        t_ns = t_ns[finite]
        cols = {k: v[finite] for k, v in cols.items()}
    backwards = int(np.sum(np.diff(t_ns) < 0))
    if backwards:
        order = np.argsort(t_ns, kind="stable")
        t_ns = t_ns[order]
        cols = {k: v[order] for k, v in cols.items()}
        problems.append(f"{where}: {backwards} timestamps went backwards; sorted by stamp")
    dup = np.concatenate([[False], np.diff(t_ns) == 0]) if len(t_ns) else np.zeros(0, bool)
    if dup.any():
        problems.append(f"{where}: dropped {int(dup.sum())} samples with a repeated timestamp")
        t_ns = t_ns[~dup]
        cols = {k: v[~dup] for k, v in cols.items()}
    if len(t_ns) < MIN_SAMPLES:
        raise BadDataError(
            f"{where}: only {len(t_ns)} usable sample(s) left after cleaning; need at least {MIN_SAMPLES}"
        )
    return t_ns, cols


def _decode(raw: _Raw, role: str, topic: str, problems: list[str]):
    from mcap_ros2.decoder import DecoderFactory

    dtype, encoding = raw.channels[topic]
    want = _TYPES[role]
    if dtype.replace("/msg/", "/") != want.replace("/msg/", "/"):
        raise WrongTypeError(f"topic {topic} has type {dtype or 'unknown'}, expected {want}")
    items = raw.messages.get(topic, [])
    if not items:
        raise BadDataError(f"topic {topic} ({dtype}) has no messages")
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    stamps: list[int] = []
    rows: list[Any] = []
    undecodable = 0
    for log_time, data, schema in items:
        key = id(schema)
        if key not in decoders:
            decoders[key] = factory.decoder_for(encoding, schema)
            if decoders[key] is None:
                raise WrongTypeError(f"topic {topic}: cannot decode message encoding {encoding!r}")
        try:
            msg = decoders[key](data)
        except Exception:  # noqa: BLE001 -- a corrupt payload
            undecodable += 1
            continue
        stamps.append(_stamp_ns(msg.header, log_time))
        rows.append(msg)
    if undecodable:
        problems.append(f"{topic}: {undecodable} message(s) could not be decoded and were dropped")
    t_ns = np.asarray(stamps, dtype=np.int64)
    if role in ("torques", "joints"):
        mapping_cache: dict[tuple, np.ndarray] = {}
        fields = ("effort",) if role == "torques" else ("position", "velocity")
        cols: dict[str, list] = {f: [] for f in fields}
        has_velocity = True
        for msg in rows:
            names = tuple(msg.name)
            if names not in mapping_cache:
                idx = [wheel_index(n) for n in names]
                order = np.full(4, -1)
                for j, w in enumerate(idx):
                    if w is not None:
                        order[w] = j
                if np.any(order < 0):
                    raise WheelNameError(
                        f"topic {topic}: JointState names {list(names)} do not name all four wheels "
                        f"(expected {', '.join(WHEEL_NAMES)}, optionally with _wheel, _joint or "
                        "_wheel_joint, or wheel_1 ... wheel_4)"
                    )
                mapping_cache[names] = order
            order = mapping_cache[names]
            for f in fields:
                arr = np.asarray(getattr(msg, f), dtype=float)
                if f == "velocity" and len(arr) == 0:
                    has_velocity = False
                    arr = np.full(len(names), np.nan)
                if len(arr) != len(names):
                    raise BadDataError(
                        f"topic {topic}: JointState has {len(names)} names but {len(arr)} {f} values"
                    )
                cols[f].append(arr[order])
        out = {f: np.asarray(v, dtype=float).reshape(-1, 4) for f, v in cols.items()}
        if role == "joints" and not has_velocity:
            del out["velocity"]
        main = "effort" if role == "torques" else "position"
    elif role == "pose":
        pos = np.array([[m.pose.position.x, m.pose.position.y] for m in rows], dtype=float).reshape(-1, 2)
        quat = np.array([[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
                          m.pose.orientation.w] for m in rows], dtype=float).reshape(-1, 4)
        norm = np.linalg.norm(quat, axis=1)
        zero = norm < 1e-9
        if zero.any():
            problems.append(f"{topic}: dropped {int(zero.sum())} samples with a zero quaternion")
            quat[zero] = np.nan
            norm[zero] = 1.0
        off = np.abs(norm - 1.0) > QUATERNION_TOLERANCE
        off &= np.isfinite(norm) & ~zero
        if off.any():
            problems.append(
                f"{topic}: normalised {int(off.sum())} quaternions whose norm was off 1 by up to "
                f"{float(np.max(np.abs(norm[off] - 1))):.3g}"
            )
        quat = quat / norm[:, None]
        out = {"position": pos, "quaternion": quat}
        main = "position"
        frames = {m.header.frame_id for m in rows}
        out["_frame"] = sorted(frames)[0] if frames else "world"
    else:  # imu
        gyro = np.array([m.angular_velocity.z for m in rows], dtype=float).reshape(-1, 1)
        acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y] for m in rows],
                       dtype=float).reshape(-1, 2)
        out = {"angular_velocity": gyro, "linear_acceleration": acc}
        main = "angular_velocity"
    frame = out.pop("_frame", None)
    t_ns, out = _clean(topic, t_ns, out, problems)
    return t_ns, main, out, frame


def load_run(path, topics: dict[str, str] | None = None, warn: bool = True) -> RunLog:
    """Read a recorded run from a ``.mcap`` file or a rosbag2 folder.

    Args:
        path: the file or folder.
        topics: role -> topic remapping, roles ``torques``, ``joints``, ``pose``, ``imu``
            (defaults :data:`DEFAULT_TOPICS`).
        warn: issue each repair as a :class:`LogWarning` (they are in ``problems`` too).

    Raises:
        NotMcapError, MissingTopicsError, WrongTypeError, WheelNameError, BadDataError,
        DamagedLogError: all subclasses of :class:`LogError`.
    """
    path = Path(path)
    names = dict(DEFAULT_TOPICS)
    if topics:
        unknown = set(topics) - set(names)
        if unknown:
            raise LogError(f"unknown topic role(s) {sorted(unknown)}; roles are {', '.join(names)}")
        names.update(topics)
    raw = _gather(_log_files(path), set(names.values()) | {"/sim/pose"})
    run = _run_from_raw(path, raw, names)
    if warn:
        for p in run.problems:
            warnings.warn(p, LogWarning, stacklevel=2)
    return run


def _run_from_raw(path: Path, raw: _Raw, names: dict[str, str]) -> RunLog:
    """Decode, clean and check what :func:`_gather` read (the body of :func:`load_run`)."""
    problems = list(raw.notes)
    present = [r for r, t in names.items() if t in raw.channels]
    if not any(r in present for r in ("torques", "joints", "pose")):
        have = ", ".join(f"{t} ({ty or 'no schema'})" for t, (ty, _) in sorted(raw.channels.items())) or "no topics"
        damaged = f" ({'; '.join(raw.notes)})" if raw.notes else ""
        raise MissingTopicsError(
            f"{path}: none of the needed topics {names['torques']}, {names['joints']}, "
            f"{names['pose']} is there; it has {have}{damaged}"
        )
    decoded: dict[str, tuple] = {}
    for role in ("torques", "joints", "pose", "imu"):
        if role in present:
            if not raw.messages.get(names[role]) and raw.notes:
                problems.append(f"{names[role]}: no messages survived the damage")
                continue
            decoded[role] = _decode(raw, role, names[role], problems)
    if "/sim/pose" in raw.channels and raw.messages.get("/sim/pose"):
        decoded["sim_pose"] = _decode(raw, "pose", "/sim/pose", problems)
    if not decoded:
        raise DamagedLogError(f"{path}: nothing usable remains ({'; '.join(raw.notes)})")
    start_ns = min(int(v[0][0]) for v in decoded.values())
    run = RunLog(problems=problems, start_ns=start_ns)
    for role, (t_ns, main, cols, frame) in decoded.items():
        t = (t_ns - start_ns).astype(np.float64) * 1e-9
        if role in ("pose", "sim_pose"):
            psi = np.unwrap(yaw_from_quaternion(cols["quaternion"]))
            values = np.column_stack([cols["position"], psi])
            extra = {}
            if role == "pose" and frame:
                run.frame_id = frame
        else:
            values = cols.pop(main)
            extra = cols
        setattr(run, role, Stream(t=t, values=values, extra=extra))
    # Streams that do not overlap in time cannot describe one run.
    spans = {r: (s.t[0], s.t[-1]) for r, s in run.streams().items() if r != "sim_pose"}
    for a, (a0, a1) in spans.items():
        for b, (b0, b1) in spans.items():
            if a < b and (a1 < b0 or b1 < a0):
                raise BadDataError(
                    f"{path}: streams {names[a]} ({a0:.3f}-{a1:.3f} s) and {names[b]} "
                    f"({b0:.3f}-{b1:.3f} s) do not overlap in time"
                )
    run.vehicle = _floats(raw.metadata.get("mecanum_jax.vehicle", {}), f"{path}: mecanum_jax.vehicle")
    run.truth = _floats(raw.metadata.get("mecanum_jax.truth", {}), f"{path}: mecanum_jax.truth")
    run.info = dict(raw.metadata.get("mecanum_jax.run", {}))
    return run


def describe_log(path) -> dict[str, Any]:
    """What a recording holds, like ``ros2 bag info``: per topic its type, message count,
    time span, mean rate and longest gap (from log times), plus metadata and the problems
    :func:`load_run` finds.  Raises :class:`LogError` for what is not a readable MCAP."""
    path = Path(path)
    files = _log_files(path)
    raw = _gather(files, wanted=_AllTopics())
    topics = {}
    for topic, (dtype, _) in sorted(raw.channels.items()):
        times = np.sort(np.asarray([lt for lt, _, _ in raw.messages.get(topic, [])], dtype=np.int64))
        span = float(times[-1] - times[0]) * 1e-9 if len(times) > 1 else 0.0
        topics[topic] = {
            "type": dtype, "count": int(len(times)),
            "start_s": float(times[0]) * 1e-9 if len(times) else None,
            "duration_s": span,
            "rate_hz": (len(times) - 1) / span if span > 0 else None,
            "max_gap_s": float(np.max(np.diff(times))) * 1e-9 if len(times) > 1 else None,
        }
    # The same checks as load_run, on what was already read (not a second pass over the file).
    try:
        problems = _run_from_raw(path, raw, DEFAULT_TOPICS).problems
    except LogError as exc:
        problems = list(raw.notes) + [str(exc)]
    return {"path": str(path), "files": [str(f) for f in files], "topics": topics,
            "metadata": raw.metadata, "problems": problems}


class _AllTopics(set):
    def __contains__(self, item) -> bool:  # every topic is wanted
        return True


# ---------------------------------------------------------------------------- writing


def _time_msg(ns: int) -> dict:
    return {"sec": int(ns // 1_000_000_000), "nanosec": int(ns % 1_000_000_000)}


def _quat(psi: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(psi / 2.0), "w": math.cos(psi / 2.0)}


def _ns(run: RunLog, t: np.ndarray) -> np.ndarray:
    return run.start_ns + np.round(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)


def save_run(path, run: RunLog, path_rate_hz: float = 10.0) -> Path:
    """Write ``run`` as a ROS 2 MCAP recording, atomically (temporary file, then rename).

    Writes the measured streams on the default topics, ``/sim/pose`` if present, ``/tf``
    (``world`` -> ``base_link`` at every pose sample) and ``/path`` (a ``nav_msgs/msg/Path``
    of the pose, decimated to ``path_rate_hz``).  ``log_time`` equals the header stamp.
    """
    from mcap.writer import CompressionType, Writer
    from mcap_ros2._dynamic import serialize_dynamic

    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        # Small chunks: a recording cut short keeps all but its last 64 KiB.
        writer = Writer(fh, compression=CompressionType.ZSTD, chunk_size=64 * 1024)
        writer.start(profile="ros2", library="mecanum-jax")
        encoders: dict[str, Any] = {}
        channels: dict[str, int] = {}
        queue: list[tuple[int, str, dict]] = []

        def channel(topic: str, datatype: str) -> None:
            if topic in channels:
                return
            text = schema_text(datatype)
            schema_id = writer.register_schema(datatype, "ros2msg", text.encode())
            encoders[topic] = serialize_dynamic(datatype, text)[datatype]
            channels[topic] = writer.register_channel(
                topic, "cdr", schema_id, metadata={"offered_qos_profiles": _QOS})

        def header(ns: int, frame: str = "") -> dict:
            return {"stamp": _time_msg(ns), "frame_id": frame}

        def joint_rows(topic, stream, fields):
            channel(topic, "sensor_msgs/msg/JointState")
            for i, ns in enumerate(_ns(run, stream.t)):
                msg = {"header": header(int(ns)), "name": list(WHEEL_NAMES),
                       "position": [], "velocity": [], "effort": []}
                for f, arr in fields.items():
                    msg[f] = [float(v) for v in arr[i]]
                queue.append((int(ns), topic, msg))

        if run.torques is not None:
            joint_rows(DEFAULT_TOPICS["torques"], run.torques, {"effort": run.torques.values})
        if run.joints is not None:
            fields = {"position": run.joints.values}
            if "velocity" in run.joints.extra:
                fields["velocity"] = run.joints.extra["velocity"]
            joint_rows(DEFAULT_TOPICS["joints"], run.joints, fields)
        for topic, stream in ((DEFAULT_TOPICS["pose"], run.pose), ("/sim/pose", run.sim_pose)):
            if stream is None:
                continue
            channel(topic, "geometry_msgs/msg/PoseStamped")
            for ns, (x, y, psi) in zip(_ns(run, stream.t), stream.values):
                queue.append((int(ns), topic, {
                    "header": header(int(ns), run.frame_id),
                    "pose": {"position": {"x": float(x), "y": float(y), "z": 0.0}, "orientation": _quat(float(psi))},
                }))
        if run.imu is not None:
            channel(DEFAULT_TOPICS["imu"], "sensor_msgs/msg/Imu")
            acc = run.imu.extra.get("linear_acceleration", np.zeros((len(run.imu), 2)))
            for i, ns in enumerate(_ns(run, run.imu.t)):
                queue.append((int(ns), DEFAULT_TOPICS["imu"], {
                    "header": header(int(ns), "base_link"),
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    "orientation_covariance": [-1.0] + [0.0] * 8,  # orientation not provided
                    "angular_velocity": {"x": 0.0, "y": 0.0, "z": float(run.imu.values[i, 0])},
                    "angular_velocity_covariance": [0.0] * 9,
                    "linear_acceleration": {"x": float(acc[i, 0]), "y": float(acc[i, 1]), "z": 0.0},
                    "linear_acceleration_covariance": [0.0] * 9,
                }))
        view = run.pose if run.pose is not None else run.sim_pose
        if view is not None:
            channel("/tf", "tf2_msgs/msg/TFMessage")
            poses = []
            step = max(1, int(round(1.0 / (path_rate_hz * max(np.median(np.diff(view.t)), 1e-9)))))
            for i, (ns, (x, y, psi)) in enumerate(zip(_ns(run, view.t), view.values)):
                queue.append((int(ns), "/tf", {"transforms": [{
                    "header": header(int(ns), run.frame_id), "child_frame_id": "base_link",
                    "transform": {"translation": {"x": float(x), "y": float(y), "z": 0.0},
                                  "rotation": _quat(float(psi))},
                }]}))
                if i % step == 0 or i == len(view.t) - 1:
                    poses.append({"header": header(int(ns), run.frame_id), "pose": {
                        "position": {"x": float(x), "y": float(y), "z": 0.0},
                        "orientation": _quat(float(psi))}})
            channel("/path", "nav_msgs/msg/Path")
            last = int(_ns(run, view.t[-1:])[0])
            queue.append((last, "/path", {"header": header(last, run.frame_id), "poses": poses}))
        queue.sort(key=lambda item: item[0])
        for ns, topic, msg in queue:
            writer.add_message(channels[topic], log_time=ns, data=encoders[topic](msg), publish_time=ns)
        writer.add_metadata("mecanum_jax.run", {"format_version": "1", **{k: str(v) for k, v in run.info.items() if k != "format_version"}})
        if run.vehicle:
            writer.add_metadata("mecanum_jax.vehicle", {k: repr(float(v)) for k, v in run.vehicle.items()})
        if run.truth:
            writer.add_metadata("mecanum_jax.truth", {k: repr(float(v)) for k, v in run.truth.items()})
        writer.finish()
    return path

