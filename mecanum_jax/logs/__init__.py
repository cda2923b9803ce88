"""Run logs: read and write ROS 2 recordings in MCAP (``../shared/design/run-log-format.md``).

A :class:`RunLog` holds, per stream, its own timestamps (seconds from the first sample of
the run) and values; nothing puts the streams on a common grid.  :func:`load_run` reads a
``.mcap`` file or a rosbag2 folder (split files included), and also what real robots record
as it is: rosbag2 sqlite3 (a ``.db3`` file, or a folder of split ``.db3`` files), ROS 1 bags
(``.bag`` v2.0, both through the ``rosbags`` package), poses in any of the usual message
types, torques in ``/joint_states`` or a ``Float64MultiArray``, motor currents, encoder
counts and joint names that follow no convention (a :class:`LogSpec` says which).  It checks
what it reads and says what it repaired; :func:`save_run` writes a log in the MCAP format
(one ``.mcap`` file, or a rosbag2 folder with ``metadata.yaml`` as ``ros2 bag record``
makes it), plus ``/tf``, a ``nav_msgs/msg/Path`` and a simulated-pose topic for viewing in
Foxglove; :func:`save_messages` writes any other messages the same way.

Every problem with an input raises a :class:`LogError` subclass whose message says what is
wrong and where; repairs (dropped NaNs, sorted stamps, normalised quaternions, salvaged
chunks) are listed in ``RunLog.problems`` and issued as :class:`LogWarning`.

The package's modules, each importing only those before it: ``types`` (:class:`RunLog`,
:class:`Stream`, the errors), ``spec`` (:class:`LogSpec`: topics, message types, wheels,
units), ``storage`` (the files of a recording and one pass over them), ``decoding`` (each
message type into a stream's columns), ``load`` (:func:`load_run`, :func:`describe_log`) and
``write`` (:func:`save_run`, :func:`save_messages`).  Users import from here (or from
``mecanum_jax``), not from the modules.
"""

# MIN_SAMPLES, QUATERNION_TOLERANCE and ROSBAG2_VERSION were public names of mecanum_jax.logs
# (then one module) but not in its __all__: still importable from here, still not in __all__.
from .decoding import MIN_SAMPLES as MIN_SAMPLES
from .decoding import QUATERNION_TOLERANCE as QUATERNION_TOLERANCE
from .decoding import yaw_from_quaternion
from .load import describe_log, load_run
from .spec import (
    JOINT_VELOCITY_UNITS,
    ROLE_TYPES,
    SPEC_VEHICLE_KEYS,
    LogSpec,
    spec_from_toml,
    wheel_index,
)
from .types import (
    DEFAULT_TOPICS,
    NOISE_KEYS,
    BadDataError,
    DamagedLogError,
    LogError,
    LogWarning,
    MissingTopicsError,
    NotMcapError,
    RunLog,
    SpecError,
    Stream,
    WheelNameError,
    WrongTypeError,
    hold_on_grid,
    zoh_resample,
)
from .write import ROSBAG2_VERSION as ROSBAG2_VERSION
from .write import STANDARD_GRAVITY, check_save_path, save_messages, save_run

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
    "SpecError",
    "LogSpec",
    "ROLE_TYPES",
    "SPEC_VEHICLE_KEYS",
    "JOINT_VELOCITY_UNITS",
    "spec_from_toml",
    "Stream",
    "RunLog",
    "describe_log",
    "load_run",
    "save_run",
    "save_messages",
    "check_save_path",
    "NOISE_KEYS",
    "STANDARD_GRAVITY",
    "wheel_index",
    "yaw_from_quaternion",
    "zoh_resample",
    "hold_on_grid",
]
