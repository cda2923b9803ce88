"""Writing: :func:`save_run` and :func:`save_messages` write a ROS 2 recording in MCAP
storage, atomically (one ``.mcap`` file, or a rosbag2 folder with the ``metadata.yaml`` that
``ros2 bag record`` makes); :func:`check_save_path` says beforehand whether a path can
take one."""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from .._atomic import atomic_path
from ..kinematics import WHEEL_NAMES
from ..msgdefs import schema_text
from .types import DEFAULT_TOPICS, RunLog

_QOS = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n"
    "  deadline:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  avoid_ros_namespace_conventions: false\n"
)
#: Standard gravity [m/s^2]: an accelerometer at rest reads +g on its z axis (REP 145).
STANDARD_GRAVITY = 9.80665
#: ``version`` of the rosbag2 ``metadata.yaml`` written: that of rosbag2's own test
#: recordings (``../shared/fixtures/third_party/rosbag2``); older readers (Humble's, Iron's)
#: take it too, skipping the keys they do not know.
ROSBAG2_VERSION = 8
#: Endings that name a file, not a rosbag2 folder (``save_run`` refuses to make a folder of them).
_FILE_SUFFIXES = (".db3", ".bag", ".npz", ".csv", ".json", ".yaml", ".yml", ".png", ".zstd", ".toml")


def _time_msg(ns: int) -> dict:
    return {"sec": int(ns // 1_000_000_000), "nanosec": int(ns % 1_000_000_000)}


def _quat(psi: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(psi / 2.0), "w": math.cos(psi / 2.0)}


def _ns(run: RunLog, t: np.ndarray) -> np.ndarray:
    return run.start_ns + np.round(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)


def _covariance(run: RunLog, key: str) -> list[float]:
    """Diagonal 3x3 covariance (row-major) of a noise std of ``run.noise``; all 0 (unknown,
    as sensor_msgs says) where the std is not given."""
    std = run.noise.get(key)
    var = float(std) ** 2 if std is not None and math.isfinite(float(std)) and float(std) > 0 else 0.0
    return [var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var]


def save_run(path, run: RunLog, path_rate_hz: float = 10.0) -> Path:
    """Write ``run`` as a ROS 2 recording in MCAP storage, atomically; returns ``path``.

    A ``path`` ending in ``.mcap`` is one MCAP file (a temporary file, then renamed).  Any
    other path is a rosbag2 folder as ``ros2 bag record -s mcap`` makes it: ``path/``
    holding ``<folder name>_0.mcap`` and ``metadata.yaml`` (see :func:`save_messages`),
    which ``ros2 bag info``, ``ros2 bag play`` and the ``rosbags`` package open.

    Writes the measured streams on the default topics, ``/sim/pose`` if present, ``/tf``
    (``world`` -> ``base_link`` at every pose sample) and ``/path`` (a ``nav_msgs/msg/Path``
    of the pose, decimated to ``path_rate_hz``).  ``log_time`` equals the header stamp.  The
    IMU follows REP 145: ``linear_acceleration.z`` is +g (the accelerometer at rest reads
    +9.80665 m/s^2 up), the covariances are diagonal with the variances of ``run.noise``
    (``gyro``, ``accel``; 0, unknown, where not given), ``orientation_covariance[0]`` is -1
    (no orientation).
    """
    topics: dict[str, str] = {}
    queue: list[tuple[int, str, dict]] = []

    def channel(topic: str, datatype: str) -> None:
        topics.setdefault(topic, datatype)

    def header(ns: int, frame: str = "") -> dict:
        return {"stamp": _time_msg(ns), "frame_id": frame}

    def joint_rows(topic, stream, fields):
        channel(topic, "sensor_msgs/msg/JointState")
        for i, ns in enumerate(_ns(run, stream.t)):
            msg = {"header": header(int(ns)), "name": list(WHEEL_NAMES), "position": [], "velocity": [], "effort": []}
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
            queue.append(
                (
                    int(ns),
                    topic,
                    {
                        "header": header(int(ns), run.frame_id),
                        "pose": {
                            "position": {"x": float(x), "y": float(y), "z": 0.0},
                            "orientation": _quat(float(psi)),
                        },
                    },
                )
            )
    if run.imu is not None:
        channel(DEFAULT_TOPICS["imu"], "sensor_msgs/msg/Imu")
        acc = run.imu.extra.get("linear_acceleration", np.zeros((len(run.imu), 2)))
        gyro_cov, acc_cov = _covariance(run, "gyro"), _covariance(run, "accel")
        for i, ns in enumerate(_ns(run, run.imu.t)):
            queue.append(
                (
                    int(ns),
                    DEFAULT_TOPICS["imu"],
                    {
                        "header": header(int(ns), "base_link"),
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                        "orientation_covariance": [-1.0] + [0.0] * 8,  # orientation not provided
                        "angular_velocity": {"x": 0.0, "y": 0.0, "z": float(run.imu.values[i, 0])},
                        "angular_velocity_covariance": gyro_cov,
                        "linear_acceleration": {"x": float(acc[i, 0]), "y": float(acc[i, 1]), "z": STANDARD_GRAVITY},
                        "linear_acceleration_covariance": acc_cov,
                    },
                )
            )
    view = run.pose if run.pose is not None else run.sim_pose
    if view is not None:
        channel("/tf", "tf2_msgs/msg/TFMessage")
        poses = []
        step = max(1, int(round(1.0 / (path_rate_hz * max(np.median(np.diff(view.t)), 1e-9)))))
        for i, (ns, (x, y, psi)) in enumerate(zip(_ns(run, view.t), view.values)):
            queue.append(
                (
                    int(ns),
                    "/tf",
                    {
                        "transforms": [
                            {
                                "header": header(int(ns), run.frame_id),
                                "child_frame_id": "base_link",
                                "transform": {
                                    "translation": {"x": float(x), "y": float(y), "z": 0.0},
                                    "rotation": _quat(float(psi)),
                                },
                            }
                        ]
                    },
                )
            )
            if i % step == 0 or i == len(view.t) - 1:
                poses.append(
                    {
                        "header": header(int(ns), run.frame_id),
                        "pose": {
                            "position": {"x": float(x), "y": float(y), "z": 0.0},
                            "orientation": _quat(float(psi)),
                        },
                    }
                )
        channel("/path", "nav_msgs/msg/Path")
        last = int(_ns(run, view.t[-1:])[0])
        queue.append((last, "/path", {"header": header(last, run.frame_id), "poses": poses}))
    version = "1" if run.mounting.reference == "C" else "2"
    metadata = [
        (
            "mecanum_jax.run",
            {"format_version": version, **{k: str(v) for k, v in run.info.items() if k != "format_version"}},
        )
    ]
    vehicle = {**run.vehicle, **(run.mounting.to_dict() if version == "2" else {})}
    if vehicle:
        metadata.append(("mecanum_jax.vehicle", {k: repr(float(v)) for k, v in vehicle.items()}))
    if run.truth:
        metadata.append(("mecanum_jax.truth", {k: repr(float(v)) for k, v in run.truth.items()}))
    return _save(Path(path), topics, queue, metadata)


def save_messages(
    path, messages: Iterable[tuple[int, str, str, dict]], metadata: dict[str, dict[str, str]] | None = None
) -> Path:
    """Write any messages as a ROS 2 recording in MCAP storage, atomically, as
    :func:`save_run` writes a run (a ``.mcap`` file, or a rosbag2 folder for any other path).

    Args:
        path: ``NAME.mcap``, or a folder ``NAME`` that is made to hold ``NAME_0.mcap`` and
            the rosbag2 ``metadata.yaml`` (``version`` :data:`ROSBAG2_VERSION`,
            ``storage_identifier: mcap``, ``relative_file_paths``, ``duration``,
            ``starting_time``, ``message_count``, ``topics_with_message_count`` with each
            topic's name, type, ``serialization_format: cdr`` and ``offered_qos_profiles``,
            and ``files``), written in a temporary folder beside it and then renamed.  An
            existing folder is replaced only if it holds nothing but such a recording.
        messages: ``(stamp_ns, topic, datatype, message)``, the message a dict of the type's
            fields; each is logged at its stamp (``log_time`` = ``publish_time``), in time
            order.  The types are those of :mod:`mecanum_jax.msgdefs`.
        metadata: MCAP metadata records, name -> {key: value}.

    Raises ``ValueError`` for a path that names another kind of file (``.db3``, ``.npz``,
    ...) or a topic given two types, ``FileExistsError`` for a path that is a file where a
    folder is meant (or the reverse) or a folder holding anything else.
    """
    topics: dict[str, str] = {}
    queue: list[tuple[int, str, dict]] = []
    for ns, topic, datatype, msg in messages:
        if topics.setdefault(topic, datatype) != datatype:
            raise ValueError(f"topic {topic} is given two types, {topics[topic]} and {datatype}")
        queue.append((int(ns), topic, msg))
    return _save(Path(path), topics, queue, list((metadata or {}).items()))


def check_save_path(path) -> Path:
    """``path`` if :func:`save_run` / :func:`save_messages` can write there, else raise
    ``ValueError`` (it names another kind of file) or ``FileExistsError`` (a file where a
    folder is meant or the reverse, or a folder holding more than a recording)."""
    path = Path(path)
    if not path.name or path.name in (".", ".."):
        raise ValueError(f"{path}: give the recording a name (NAME.mcap, or a folder NAME)")
    if path.suffix == ".mcap":
        if path.is_dir():
            raise FileExistsError(f"{path}: is a folder; a .mcap recording is a file")
        return path
    if path.suffix.lower() in _FILE_SUFFIXES:
        raise ValueError(
            f"{path}: a recording is written as NAME.mcap or as a rosbag2 folder NAME (no {path.suffix} ending)"
        )
    if path.exists():
        if not path.is_dir():
            raise FileExistsError(f"{path}: a file is there; a rosbag2 recording is a folder")
        mine = {"metadata.yaml", f"{path.name}_0.mcap"}
        other = sorted(p.name for p in path.iterdir() if p.name not in mine)
        if other:
            raise FileExistsError(
                f"{path}: the folder exists and holds {', '.join(other[:3])}"
                + (f" and {len(other) - 3} more" if len(other) > 3 else "")
                + f"; only a folder holding just metadata.yaml and {path.name}_0.mcap is replaced"
            )
    return path


def _save(
    path: Path, topics: dict[str, str], queue: list[tuple[int, str, dict]], metadata: list[tuple[str, dict[str, str]]]
) -> Path:
    import os
    import secrets
    import shutil
    import tempfile

    check_save_path(path)
    queue.sort(key=lambda item: item[0])  # stable: equal stamps keep their order
    if path.suffix == ".mcap":
        with atomic_path(path) as tmp:
            _write_mcap(tmp, topics, queue, metadata)
        return path
    name, parent = path.name, path.parent
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=parent))
    try:
        files = [f"{name}_0.mcap"]
        _write_mcap(tmp / files[0], topics, queue, metadata)
        (tmp / "metadata.yaml").write_text(_rosbag2_metadata(topics, queue, files))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700; give the usual mode
        if path.exists():  # a recording of ours (checked): swap, then remove the old one
            old = parent / f".{name}.{secrets.token_hex(6)}.old"
            os.rename(path, old)
            try:
                os.rename(tmp, path)
            except BaseException:
                os.rename(old, path)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _write_mcap(
    file: Path, topics: dict[str, str], queue: list[tuple[int, str, dict]], metadata: list[tuple[str, dict[str, str]]]
) -> None:
    from mcap.writer import CompressionType, Writer
    from mcap_ros2._dynamic import serialize_dynamic

    with open(file, "wb") as fh:
        # Small chunks: a recording cut short keeps all but its last 64 KiB.
        writer = Writer(fh, compression=CompressionType.ZSTD, chunk_size=64 * 1024)
        writer.start(profile="ros2", library="mecanum-jax")
        schemas: dict[str, tuple[int, Any]] = {}
        encoders: dict[str, Any] = {}
        channels: dict[str, int] = {}
        for topic, datatype in topics.items():
            if datatype not in schemas:  # one schema per type, as rosbag2 writes
                text = schema_text(datatype)
                schemas[datatype] = (
                    writer.register_schema(datatype, "ros2msg", text.encode()),
                    serialize_dynamic(datatype, text)[datatype],
                )
            schema_id, encoders[topic] = schemas[datatype]
            channels[topic] = writer.register_channel(topic, "cdr", schema_id, metadata={"offered_qos_profiles": _QOS})
        for ns, topic, msg in queue:
            writer.add_message(channels[topic], log_time=ns, data=encoders[topic](msg), publish_time=ns)
        for name, data in metadata:
            writer.add_metadata(name, data)
        writer.finish()


def _yaml_text(text: str) -> str:
    """A YAML scalar of ``text``: plain where that reads back as the same string, else a
    double-quoted (JSON) string."""
    import json

    if re.fullmatch(r"[A-Za-z_/][A-Za-z0-9_/.\-]*", text) and text.lower() not in (
        "true",
        "false",
        "yes",
        "no",
        "on",
        "off",
        "null",
    ):
        return text
    return json.dumps(text)


def _rosbag2_metadata(topics: dict[str, str], queue: list[tuple[int, str, dict]], files: list[str]) -> str:
    """rosbag2's ``metadata.yaml`` of a recording in one MCAP file, laid out as ``ros2 bag``
    writes it (keys in its order, two-space indents)."""
    counts = {topic: 0 for topic in topics}
    for _, topic, _ in queue:
        counts[topic] += 1
    start = queue[0][0] if queue else 0
    duration = queue[-1][0] - start if queue else 0
    qos = _yaml_text(_QOS.rstrip("\n"))
    lines = [
        "rosbag2_bagfile_information:",
        f"  version: {ROSBAG2_VERSION}",
        "  storage_identifier: mcap",
        "  duration:",
        f"    nanoseconds: {duration}",
        "  starting_time:",
        f"    nanoseconds_since_epoch: {start}",
        f"  message_count: {len(queue)}",
        "  topics_with_message_count:" + ("" if topics else " []"),
    ]
    for topic in sorted(topics):
        lines += [
            "    - topic_metadata:",
            f"        name: {_yaml_text(topic)}",
            f"        type: {_yaml_text(topics[topic])}",
            "        serialization_format: cdr",
            f"        offered_qos_profiles: {qos}",
            '        type_description_hash: ""',
            f"      message_count: {counts[topic]}",
        ]
    lines += ['  compression_format: ""', '  compression_mode: ""', "  relative_file_paths:"]
    lines += [f"    - {_yaml_text(f)}" for f in files]
    lines += ["  files:"]
    for f in files:
        lines += [
            f"    - path: {_yaml_text(f)}",
            "      starting_time:",
            f"        nanoseconds_since_epoch: {start}",
            "      duration:",
            f"        nanoseconds: {duration}",
            f"      message_count: {len(queue)}",
        ]
    lines += ["  custom_data: ~", '  ros_distro: ""']
    return "\n".join(lines) + "\n"
