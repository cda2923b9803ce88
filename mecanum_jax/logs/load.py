"""Reading a recording: :func:`load_run` (storage, decoding and the checks of one run) and
:func:`describe_log` (what a recording holds, like ``ros2 bag info``), with the hints that
say where a missing stream may be."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ..mounting import MOUNT_NAMES, Mounting
from ..params import PARAM_NAMES
from .decoding import decode, peek, yaw_from_quaternion
from .spec import ACCEPTED, LogSpec, type_key
from .storage import AllTopics, Raw, read_recording
from .types import (
    DEFAULT_TOPICS,
    BadDataError,
    DamagedLogError,
    LogError,
    LogWarning,
    MissingTopicsError,
    RunLog,
    Stream,
    WrongTypeError,
)


def _floats(meta: dict[str, str], where: str) -> dict[str, float]:
    out = {}
    for key, text in meta.items():
        if key not in PARAM_NAMES and key not in MOUNT_NAMES:
            continue
        try:
            out[key] = float(text)
        except ValueError:
            raise BadDataError(f"{where}: metadata {key} = {text!r} is not a number") from None
    return out


def _offers(raw: Raw, role: str, names: dict[str, str], present) -> list[tuple[str, str | None]]:
    """Topics of the recording that could be ``role``'s: ('TOPIC is TYPE: use --topic ...',
    the ``ROLE=TOPIC[:OPTION]`` to give where it needs no placeholder, else None)."""
    used = {names[r] for r in present if not (role == "torques" and r == "joints")}
    offers: list[tuple[str, str | None]] = []
    for topic, (dtype, _) in sorted(raw.channels.items()):
        kind = type_key(dtype)
        if topic in used or topic == "/sim/pose" or kind not in ACCEPTED[role]:
            continue
        use = f"{role}={topic}"
        runnable = True
        first = peek(raw, topic)
        if role == "torques" and kind == "sensor_msgs/JointState":
            if first is not None and len(first.effort) == 0:
                continue  # no effort in it
        elif role == "torques":
            use += ":JOINT,JOINT,... (its entries' joints, in order)"
            runnable = False
        elif role == "pose" and kind.lower().endswith("tfmessage"):
            if first is None:  # not read: only `mecanum-jax inspect` reads every topic
                use += ":CHILD_FRAME (inspect lists its frames)"
                runnable = False
            else:
                children = sorted({tr.child_frame_id for tr in first.transforms}) or ["CHILD_FRAME"]
                use += ":" + next((c for c in children if "base" in c), children[0])
                runnable = children != ["CHILD_FRAME"]
        offers.append((f"{topic} is {dtype}: use --topic {use}", use if runnable else None))
    return offers


def _hints(raw: Raw, names: dict[str, str], present, roles) -> tuple[dict[str, str], dict[str, str]]:
    """Per missing role of ``roles``: where it may be (text), and the first runnable
    ``ROLE=TOPIC`` among those."""
    hints, suggestions = {}, {}
    for role in roles:
        if role not in present:
            offers = _offers(raw, role, names, present)
            if offers:
                hints[role] = f"no {names[role]}, but " + ", ".join(text for text, _ in offers[:4])
                use = next((u for _, u in offers if u), None)
                if use:
                    suggestions[role] = use
    return hints, suggestions


def _candidates(raw: Raw, names: dict[str, str], roles) -> set[str]:
    """Topics not read that could hold a needed role that is missing (read them, so that an
    offer can say whether a JointState has efforts, which frames a /tf has)."""
    missing = [r for r in roles if names[r] not in raw.channels]
    return {
        topic
        for topic, (dtype, _) in raw.channels.items()
        if topic not in raw.messages and any(type_key(dtype) in ACCEPTED[r] for r in missing)
    }


def load_run(
    path,
    topics: dict[str, str] | None = None,
    warn: bool = True,
    spec: LogSpec | None = None,
    roles=None,
) -> RunLog:
    """Read a recorded run: a ``.mcap`` file or rosbag2 folder (MCAP or sqlite3 storage,
    split files included), a rosbag2 ``.db3`` file, or a ROS 1 ``.bag``.

    Args:
        path: the file or folder.
        topics: role -> topic remapping, roles ``torques``, ``joints``, ``pose``, ``imu``
            (defaults :data:`DEFAULT_TOPICS`); over ``spec.topics``.
        warn: issue each repair as a :class:`LogWarning` (they are in ``problems`` too).
        spec: how the recording names, types and scales its streams (:class:`LogSpec`).
        roles: the roles to read (default all of :data:`DEFAULT_TOPICS`); the others stay
            None, and the errors and hints speak of these only (a calibration reads
            ``("joints", "pose")`` and is never told about torques).

    Raises:
        LogError: what cannot be used, as one of its subclasses :class:`NotMcapError`,
            :class:`MissingTopicsError`, :class:`WrongTypeError`, :class:`WheelNameError`,
            :class:`BadDataError`, :class:`DamagedLogError` or :class:`SpecError`.
    """
    path = Path(path)
    spec = (spec or LogSpec()).merged(LogSpec(topics=topics) if topics else None)
    roles = tuple(DEFAULT_TOPICS) if roles is None else tuple(roles)
    unknown = [r for r in roles if r not in DEFAULT_TOPICS]
    if unknown:
        raise ValueError(f"unknown role(s) {unknown}; roles are {', '.join(DEFAULT_TOPICS)}")
    names = spec.role_topics()
    wanted = {names[r] for r in roles} | {"/sim/pose"}
    _, raw = read_recording(path, wanted)
    extra = _candidates(raw, names, roles)
    if extra:  # a needed role is missing: read the topics that may hold it, for the hints
        _, raw = read_recording(path, wanted | extra)
    run = _run_from_raw(path, raw, spec, roles)
    if warn:
        for p in run.problems:
            warnings.warn(p, LogWarning, stacklevel=2)
    return run


def _run_from_raw(path: Path, raw: Raw, spec: LogSpec, roles=tuple(DEFAULT_TOPICS)) -> RunLog:
    """Decode, clean and check what :func:`read_recording` read (the body of :func:`load_run`)."""
    names = spec.role_topics()
    problems = list(raw.notes)
    have = ", ".join(f"{t} ({ty or 'no schema'})" for t, (ty, _) in sorted(raw.channels.items())) or "no topics"
    in_log = [r for r, t in names.items() if t in raw.channels]
    for role in spec.topics:  # named by the user: must be there
        if role in roles and names[role] not in raw.channels:
            offers = _offers(raw, role, names, in_log)
            use = next((u for _, u in offers if u), None)
            raise MissingTopicsError(
                f"{path}: the {role} topic {names[role]} is not in the log; "
                + ("; ".join(text for text, _ in offers) if offers else f"it has {have}"),
                suggestions={role: use} if use else None,
            )
    present = [r for r in in_log if r in roles]
    hints, suggestions = _hints(raw, names, present, roles)
    main_roles = [r for r in ("torques", "joints", "pose") if r in roles]
    if main_roles and not any(r in present for r in main_roles):
        damaged = f" ({'; '.join(raw.notes)})" if raw.notes else ""
        hint = "".join(f"; {hints[r]}" for r in roles if r in hints)
        raise MissingTopicsError(
            f"{path}: none of the needed topics {', '.join(names[r] for r in main_roles)} is there; "
            f"it has {have}{damaged}{hint}",
            suggestions=suggestions,
        )
    decoded: dict[str, tuple] = {}
    cache: dict[str, list] = {}
    for role in ("torques", "joints", "pose", "imu"):
        if role in present:
            if not raw.messages.get(names[role]) and raw.notes:
                problems.append(f"{names[role]}: no messages survived the damage")
                continue
            try:
                decoded[role] = decode(raw, role, names[role], problems, spec, cache)
            except WrongTypeError as exc:
                if role not in spec.topics:
                    raise
                # A topic the user named, of another type: say where the role may be.
                offers = _offers(raw, role, names, [r for r in present if r != role])
                use = next((u for _, u in offers if u), None)
                hint = "; " + "; ".join(text for text, _ in offers) if offers else ""
                raise WrongTypeError(f"{exc}{hint}", suggestions={role: use} if use else None) from None
    if "/sim/pose" in raw.channels and raw.messages.get("/sim/pose") and names["pose"] != "/sim/pose":
        decoded["sim_pose"] = decode(raw, "pose", "/sim/pose", problems, LogSpec(), cache)
    if not decoded:
        raise DamagedLogError(f"{path}: nothing usable remains ({'; '.join(raw.notes)})")
    start_ns = min(int(v[0][0]) for v in decoded.values())
    run = RunLog(problems=problems, start_ns=start_ns, topics=names, hints=hints, suggestions=suggestions)
    if spec.pose_frame:
        run.topics["pose"] = f"{names['pose']}:{spec.pose_frame}"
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
    vehicle = _floats(raw.metadata.get("mecanum_jax.vehicle", {}), f"{path}: mecanum_jax.vehicle")
    run.vehicle = {k: v for k, v in vehicle.items() if k not in MOUNT_NAMES}
    run.truth = _floats(raw.metadata.get("mecanum_jax.truth", {}), f"{path}: mecanum_jax.truth")
    run.info = dict(raw.metadata.get("mecanum_jax.run", {}))
    # Format 1 carried the pose of C; format 2, and any recording without our metadata (a
    # real robot's), the pose of a point given from the geometric centre.
    run.mounting = Mounting.from_dict(vehicle, reference="C" if run.info.get("format_version") == "1" else "G")
    return run


def describe_log(path, spec: LogSpec | None = None) -> dict[str, Any]:
    """What a recording holds, like ``ros2 bag info``: per topic its type, message count,
    time span, mean rate and longest gap (from log times), plus metadata and the problems
    :func:`load_run` finds (with ``spec``), and where a missing stream may be.  Raises
    :class:`LogError` for what is not a readable recording."""
    path = Path(path)
    files, raw = read_recording(path, AllTopics())
    topics = {}
    for topic, (dtype, _) in sorted(raw.channels.items()):
        times = np.sort(np.asarray([lt for lt, _, _ in raw.messages.get(topic, [])], dtype=np.int64))
        span = float(times[-1] - times[0]) * 1e-9 if len(times) > 1 else 0.0
        topics[topic] = {
            "type": dtype,
            "count": int(len(times)),
            "start_s": float(times[0]) * 1e-9 if len(times) else None,
            "duration_s": span,
            "rate_hz": (len(times) - 1) / span if span > 0 else None,
            "max_gap_s": float(np.max(np.diff(times))) * 1e-9 if len(times) > 1 else None,
        }
    # The same checks as load_run, on what was already read (not a second pass over the file).
    spec = spec or LogSpec()
    try:
        run = _run_from_raw(path, raw, spec)
        problems = run.problems + list(run.hints.values())
    except LogError as exc:
        names = spec.role_topics()
        hints, _ = _hints(raw, names, [r for r, t in names.items() if t in raw.channels], DEFAULT_TOPICS)
        # The error already says where a missing topic may be: its role's hint only repeats it.
        problems = list(raw.notes) + [str(exc)] + [h for r, h in hints.items() if names[r] not in str(exc)]
    return {
        "path": str(path),
        "files": [str(f) for f in files],
        "topics": topics,
        "metadata": raw.metadata,
        "problems": problems,
    }
