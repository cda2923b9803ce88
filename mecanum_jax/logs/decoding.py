"""Decoding: the raw messages of one topic (:class:`Raw`) turned into the stamps
and columns of its role's stream, for every accepted message type (JointState,
Float64MultiArray, the pose types, Imu), with the units of a :class:`LogSpec` applied
and the samples cleaned (NaNs, stamps out of order, repeated stamps, quaternions off 1)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from .spec import ACCEPTED, JOINT_VELOCITY_UNITS, ROLE_TYPES, LogSpec, type_key, wheel_order
from .storage import Raw
from .types import BadDataError, LogError, MissingTopicsError, SpecError, WrongTypeError

#: Deviation of a quaternion's norm from 1 beyond which normalising it is reported.
QUATERNION_TOLERANCE = 1e-3
#: Fewest samples a stream may keep after cleaning.
MIN_SAMPLES = 2


def _expected(role: str) -> str:
    types = [t for t in ROLE_TYPES[role] if not t.startswith("tf/")]
    if role == "torques":
        return "sensor_msgs/msg/JointState (effort) or std_msgs/msg/Float64MultiArray"
    return types[0] if len(types) == 1 else ", ".join(types[:-1]) + " or " + types[-1]


def yaw_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Heading from unit quaternions (..., 4) in (x, y, z, w) order; roll, pitch ignored."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _stamp_ns(header, log_time: int) -> int:
    ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    return ns if ns != 0 else int(log_time)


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


def _decoder(raw: Raw, topic: str):
    """A function (data, schema or connection) -> message for ``topic``'s messages."""
    dtype, encoding = raw.channels[topic]
    if raw.typestore is not None:
        store = raw.typestore
        if dtype not in store.fielddefs:
            raise WrongTypeError(
                f"topic {topic}: the recording carries no definition of {dtype}, and rosbags' type store has none"
            )
        if raw.ros1:
            return lambda data, conn: store.deserialize_ros1(data, conn.msgtype)
        if encoding != "cdr":
            raise WrongTypeError(f"topic {topic}: cannot decode message encoding {encoding!r}")
        return lambda data, conn: store.deserialize_cdr(data, conn.msgtype)
    from mcap_ros2.decoder import DecoderFactory

    factory = DecoderFactory()
    decoders: dict[int, Any] = {}

    def decode(data, schema):
        key = id(schema)
        if key not in decoders:
            try:
                decoders[key] = factory.decoder_for(encoding, schema)
            except Exception as exc:  # noqa: BLE001 -- a schema mcap_ros2 cannot parse
                raise WrongTypeError(f"topic {topic}: cannot parse the schema of {dtype} ({exc})") from None
            if decoders[key] is None:
                raise WrongTypeError(f"topic {topic}: cannot decode message encoding {encoding!r}")
        return decoders[key](data)

    return decode


def _messages(raw: Raw, topic: str, problems: list[str], cache: dict) -> list[tuple[int, Any]]:
    """(log time, decoded message) of every message of ``topic`` that decodes; cached, for
    roles that share a topic (torques and joints in one ``/joint_states``)."""
    if topic not in cache:
        decode = _decoder(raw, topic)
        out, undecodable = [], 0
        for log_time, data, schema in raw.messages.get(topic, []):
            try:
                out.append((int(log_time), decode(data, schema)))
            except LogError:
                raise
            except Exception:  # noqa: BLE001 -- a corrupt payload
                undecodable += 1
        if undecodable:
            problems.append(f"{topic}: {undecodable} message(s) could not be decoded and were dropped")
        cache[topic] = out
    return cache[topic]


def peek(raw: Raw, topic: str):
    """The first message of ``topic`` if it was read and decodes, else None."""
    items = raw.messages.get(topic)
    try:
        return _decoder(raw, topic)(items[0][1], items[0][2]) if items else None
    except Exception:  # noqa: BLE001 -- only a hint: a message that does not decode gives none
        return None


def _joint_columns(topic: str, msgs, fields, spec: LogSpec):
    """Stamps, (n, 4) columns of the JointState ``fields`` mapped to wheels by name, and per
    field which messages carry it."""
    orders: dict[tuple, np.ndarray] = {}
    stamps: list[int] = []
    cols: dict[str, list] = {f: [] for f in fields}
    present: dict[str, list] = {f: [] for f in fields}
    for log_time, msg in msgs:
        names = tuple(msg.name)
        if names not in orders:
            orders[names] = wheel_order(names, spec.wheels, topic, "JointState names")
        stamps.append(_stamp_ns(msg.header, log_time))
        for f in fields:
            arr = np.asarray(getattr(msg, f), dtype=float).reshape(-1)
            present[f].append(len(arr) > 0)
            if len(arr) == 0:
                arr = np.full(len(names), np.nan)
            elif len(arr) != len(names):
                raise BadDataError(f"topic {topic}: JointState has {len(names)} names but {len(arr)} {f} values")
            cols[f].append(arr[orders[names]])
    out = {f: np.asarray(v, dtype=float).reshape(-1, 4) for f, v in cols.items()}
    return np.asarray(stamps, dtype=np.int64), out, {f: np.asarray(v, bool) for f, v in present.items()}


def _array_columns(topic: str, dtype: str, msgs, spec: LogSpec):
    """Stamps (log times: a MultiArray has no header) and (n, 4) torques of a
    ``Float64MultiArray`` whose entries are the joints of ``spec.torque_joint_order``."""
    joints = spec.torque_joint_order
    if joints is None:
        raise SpecError(
            f"topic {topic} is {dtype}, whose entries name no joints: give their order, "
            f"e.g. --topic torques={topic}:front_left,front_right,rear_left,rear_right"
        )
    order = wheel_order(joints, spec.wheels, topic, "torque joint order")
    stamps, rows = [], []
    for log_time, msg in msgs:
        data = np.asarray(msg.data, dtype=float).reshape(-1)
        if len(data) != len(joints):
            raise BadDataError(
                f"topic {topic}: a message has {len(data)} values but the torque joint "
                f"order names {len(joints)} joints ({', '.join(joints)})"
            )
        stamps.append(int(log_time))
        rows.append(data[order])
    return np.asarray(stamps, dtype=np.int64), np.asarray(rows, dtype=float).reshape(-1, 4)


def _tf_pairs(items) -> str:
    pairs = sorted({f"{parent or '?'} -> {child}" for parent, child in items})
    return ", ".join(pairs[:8]) + (f" and {len(pairs) - 8} more" if len(pairs) > 8 else "") or "none"


def _pose_columns(topic: str, dtype: str, msgs, frame: str | None):
    """Stamps, positions (n, 2), quaternions (n, 4) and world frames of a pose topic of any
    accepted type; ``frame`` picks (TFMessage) or checks the child frame."""
    kind = type_key(dtype).split("/")[-1]
    tf = kind.lower() == "tfmessage"
    if frame is not None and kind in ("PoseStamped", "PoseWithCovarianceStamped"):
        raise SpecError(f"topic {topic} is {dtype}, which names no child frame; drop the pose frame {frame!r}")
    if frame is None and tf:
        seen = {(tr.header.frame_id, tr.child_frame_id) for _, m in msgs[:50] for tr in m.transforms}
        example = next((c for _, c in sorted(seen) if "base" in c), min(seen)[1] if seen else "base_link")
        raise SpecError(
            f"topic {topic} is {dtype}: name the child frame whose pose it is, e.g. "
            f"--topic pose={topic}:{example} (its transforms: {_tf_pairs(seen)})"
        )
    want = frame.lstrip("/") if frame else None
    stamps, pos, quat, frames, others = [], [], [], set(), set()
    for log_time, msg in msgs:
        if tf:
            items = [
                (tr.header, tr.child_frame_id, tr.transform.translation, tr.transform.rotation) for tr in msg.transforms
            ]
        elif kind == "TransformStamped":
            items = [(msg.header, msg.child_frame_id, msg.transform.translation, msg.transform.rotation)]
        elif kind == "Odometry":
            items = [(msg.header, msg.child_frame_id, msg.pose.pose.position, msg.pose.pose.orientation)]
        elif kind == "PoseWithCovarianceStamped":
            items = [(msg.header, None, msg.pose.pose.position, msg.pose.pose.orientation)]
        else:
            items = [(msg.header, None, msg.pose.position, msg.pose.orientation)]
        for header, child, p, q in items:
            if want is not None and str(child).lstrip("/") != want:
                others.add((header.frame_id, child))
                continue
            stamps.append(_stamp_ns(header, log_time))
            pos.append((p.x, p.y))
            quat.append((q.x, q.y, q.z, q.w))
            frames.add(header.frame_id)
    if not stamps and want is not None:
        raise MissingTopicsError(f"topic {topic} has no pose of child frame {frame!r}; it has {_tf_pairs(others)}")
    return (
        np.asarray(stamps, dtype=np.int64),
        np.asarray(pos, dtype=float).reshape(-1, 2),
        np.asarray(quat, dtype=float).reshape(-1, 4),
        frames,
    )


def decode(
    raw: Raw, role: str, topic: str, problems: list[str], spec: LogSpec | None = None, cache: dict | None = None
):
    spec = spec or LogSpec()
    cache = {} if cache is None else cache
    dtype, _ = raw.channels[topic]
    kind = type_key(dtype)
    if kind not in ACCEPTED[role]:
        raise WrongTypeError(f"topic {topic} has type {dtype or 'unknown'}, expected {_expected(role)}")
    if not raw.messages.get(topic):
        raise BadDataError(f"topic {topic} ({dtype}) has no messages")
    msgs = _messages(raw, topic, problems, cache)
    frame = None
    if role == "torques" and kind != "sensor_msgs/JointState":
        t_ns, effort = _array_columns(topic, dtype, msgs, spec)
        out = {"effort": effort}
        main = "effort"
    elif role in ("torques", "joints"):
        fields = ("effort",) if role == "torques" else ("position", "velocity")
        main = fields[0]
        t_ns, out, present = _joint_columns(topic, msgs, fields, spec)
        if len(t_ns) and not present[main].any():
            raise BadDataError(
                f"topic {topic}: its JointState messages carry no {main} values"
                + (", so no torques" if role == "torques" else "")
            )
        keep = present[main]
        if not keep.all():
            problems.append(f"{topic}: dropped {int((~keep).sum())} of {len(keep)} messages without {main} values")
            t_ns = t_ns[keep]
            out = {f: v[keep] for f, v in out.items()}
        if role == "joints" and not present["velocity"][keep].all():
            del out["velocity"]
    elif role == "pose":
        t_ns, pos, quat, frames = _pose_columns(topic, dtype, msgs, spec.pose_frame)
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
        frame = min(frames) if frames else "world"
    else:  # imu
        t_ns = np.asarray([_stamp_ns(m.header, lt) for lt, m in msgs], dtype=np.int64)
        gyro = np.array([m.angular_velocity.z for _, m in msgs], dtype=float).reshape(-1, 1)
        acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y] for _, m in msgs], dtype=float).reshape(
            -1, 2
        )
        out = {"angular_velocity": gyro, "linear_acceleration": acc}
        main = "angular_velocity"
    t_ns, out = _clean(topic, t_ns, out, problems)
    if role == "torques":  # from a JointState or an array alike: the unit, then the joints' sense
        out["effort"] = out["effort"] * (spec.torque_scale or 1.0) * spec.wheel_signs()
    if role == "joints":
        check_joint_units(topic, t_ns, out, spec)
        to_rad, to_rad_s = spec.joint_factors()
        signs = spec.wheel_signs()
        out["position"] = out["position"] * to_rad * signs
        if "velocity" in out:
            out["velocity"] = out["velocity"] * to_rad_s * signs
    return t_ns, main, out, frame


#: Fewest logged units a wheel's position must span before whole numbers are taken for
#: encoder counts (a wheel that barely turned says nothing about its units).
COUNTS_MIN_SPAN = 10.0


def _rate_ratio(t_ns: np.ndarray, position: np.ndarray, velocity: np.ndarray) -> float | None:
    """Logged position units per second per logged velocity unit: the least-squares ratio
    of the positions' finite differences to the velocities (midpoints), or None where the
    wheels hardly turn or the two do not follow each other (correlation under 0.9)."""
    dt = np.diff(t_ns).astype(float) * 1e-9
    if len(dt) < 2 or not np.all(dt > 0):
        return None
    d = (np.diff(position, axis=0) / dt[:, None]).ravel()
    v = (0.5 * (velocity[1:] + velocity[:-1])).ravel()
    ok = np.isfinite(d) & np.isfinite(v)
    d, v = d[ok], v[ok]
    if len(v) < 10 or not np.any(v) or not np.any(d):
        return None
    if np.corrcoef(d, v)[0, 1] < 0.9:
        return None
    return float(np.dot(d, v) / np.dot(v, v))


def check_joint_units(topic: str, t_ns: np.ndarray, cols: dict[str, np.ndarray], spec: LogSpec) -> None:
    """Refuse joint positions whose units are plainly not what ``spec`` says: whole numbers
    stepping by many per wheel turn (encoder counts) where no ``encoder_counts_per_rev`` is
    set, and wheel rates that are the positions' rate x 60 / 2 pi (rpm) where they are read
    as rad/s.  Raises :class:`BadDataError` naming what was seen and what to set."""
    position = cols["position"]
    velocity = cols.get("velocity")
    finite = position[np.isfinite(position)]
    span = float(np.max(np.ptp(position, axis=0))) if len(position) else 0.0
    if spec.encoder_counts_per_rev is None and finite.size and span >= COUNTS_MIN_SPAN:
        if np.all(finite == np.round(finite)):
            step = float(np.max(np.abs(np.diff(position, axis=0)))) if len(position) > 1 else 0.0
            guess = ""
            ratio = _rate_ratio(t_ns, position, velocity) if velocity is not None else None
            if ratio is not None:
                guess = (
                    f"; against the logged wheel rates that is about {ratio * 60:.4g} counts per wheel turn "
                    f"if the rates are rpm, {ratio * 2 * np.pi:.4g} if rad/s"
                )
            raise BadDataError(
                f"topic {topic}: the joint positions are whole numbers stepping by up to {step:.0f} per "
                f"message ({span:.0f} over the run): they look like encoder counts, not radians; set "
                "encoder_counts_per_rev (counts per wheel revolution) in the vehicle file's [vehicle] "
                f"table, or give --encoder-counts N{guess}"
            )
    if velocity is None:
        return
    to_rad, to_rad_s = spec.joint_factors()
    ratio = _rate_ratio(t_ns, position * to_rad, velocity * to_rad_s)
    if ratio is None or abs(ratio - 1) < 0.1:
        return
    unit = spec.joint_velocity_unit or ("counts/s" if spec.encoder_counts_per_rev else "rad/s")
    for other in JOINT_VELOCITY_UNITS:
        if other == unit or (other == "counts/s" and not spec.encoder_counts_per_rev):
            continue
        factor = dataclasses.replace(spec, joint_velocity_unit=other).joint_factors()[1]
        if abs(ratio * to_rad_s / factor - 1) < 0.1:
            raise BadDataError(
                f"topic {topic}: read as {unit}, the joint velocities are {1 / ratio:.3g} times the rate "
                f'of the joint positions: they look like {other}; set joint_velocity_unit = "{other}" '
                "in the vehicle file's [vehicle] table"
            )
