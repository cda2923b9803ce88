"""ROS 2 message definitions (``ros2msg`` schema text) for the topics we write.

Schema text is the top-level definition followed, for each dependency, by a line of 80
``=`` and ``MSG: pkg/Type`` and that type's definition, as rosbag2 writes it.
"""

from __future__ import annotations

_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_POINT = "float64 x\nfloat64 y\nfloat64 z\n"
_QUATERNION = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_VECTOR3 = "float64 x\nfloat64 y\nfloat64 z\n"
_POSE = "Point position\nQuaternion orientation\n"
_POSE_STAMPED = "std_msgs/Header header\nPose pose\n"
_TRANSFORM = "Vector3 translation\nQuaternion rotation\n"
_TRANSFORM_STAMPED = "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"
_MULTI_ARRAY_LAYOUT = "MultiArrayDimension[] dim\nuint32 data_offset\n"
_MULTI_ARRAY_DIMENSION = "string label\nuint32 size\nuint32 stride\n"

_DEFS = {
    "builtin_interfaces/Time": _TIME,
    "std_msgs/Header": _HEADER,
    "geometry_msgs/Point": _POINT,
    "geometry_msgs/Quaternion": _QUATERNION,
    "geometry_msgs/Vector3": _VECTOR3,
    "geometry_msgs/Pose": _POSE,
    "geometry_msgs/PoseStamped": _POSE_STAMPED,
    "geometry_msgs/Transform": _TRANSFORM,
    "geometry_msgs/TransformStamped": _TRANSFORM_STAMPED,
    "std_msgs/MultiArrayLayout": _MULTI_ARRAY_LAYOUT,
    "std_msgs/MultiArrayDimension": _MULTI_ARRAY_DIMENSION,
}

_TOP = {
    "sensor_msgs/msg/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
        ["std_msgs/Header", "builtin_interfaces/Time"],
    ),
    "geometry_msgs/msg/PoseStamped": (
        _POSE_STAMPED,
        [
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/Pose",
            "geometry_msgs/Point",
            "geometry_msgs/Quaternion",
        ],
    ),
    "sensor_msgs/msg/Imu": (
        "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\n"
        "float64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\n"
        "float64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\n"
        "float64[9] linear_acceleration_covariance\n",
        ["std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Quaternion", "geometry_msgs/Vector3"],
    ),
    "tf2_msgs/msg/TFMessage": (
        "geometry_msgs/TransformStamped[] transforms\n",
        [
            "geometry_msgs/TransformStamped",
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/Transform",
            "geometry_msgs/Vector3",
            "geometry_msgs/Quaternion",
        ],
    ),
    "nav_msgs/msg/Path": (
        "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n",
        [
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/PoseStamped",
            "geometry_msgs/Pose",
            "geometry_msgs/Point",
            "geometry_msgs/Quaternion",
        ],
    ),
    # Body-velocity commands (/cmd_vel), e.g. for a mecanum drive controller.
    "geometry_msgs/msg/Twist": ("Vector3 linear\nVector3 angular\n", ["geometry_msgs/Vector3"]),
    # Commands of ros2_control's forward command controllers (effort_controllers/
    # JointGroupEffortController): one entry per joint, in the controller's joint order.
    "std_msgs/msg/Float64MultiArray": (
        "MultiArrayLayout layout\nfloat64[] data\n",
        ["std_msgs/MultiArrayLayout", "std_msgs/MultiArrayDimension"],
    ),
}


def schema_text(datatype: str) -> str:
    """The full ``ros2msg`` schema text of one of the types this project writes."""
    top, deps = _TOP[datatype]
    parts = [top]
    for dep in deps:
        parts.append("=" * 80 + f"\nMSG: {dep}\n" + _DEFS[dep])
    return "\n".join(parts)


TYPES = tuple(_TOP)
