"""Write the bundled NEXUS run as a ros2_control robot would record it, for the README's
worked example: ``python datasets/ros2_control_example.py --out robot_bag``.

What changes against our own dialect (``nexus_run.mcap``), as on a real robot:

- storage: a rosbag2 folder in **sqlite3** (``robot_bag/metadata.yaml``, ``robot_bag/robot_bag.db3``);
- torques: the effort controller's commands, ``std_msgs/msg/Float64MultiArray`` on
  ``/effort_controller/commands``, in **motor current** [A] (torque = current x
  ``TORQUE_SCALE``), joint order fl, fr, rl, rr; no header, so the log time is the stamp;
- wheel angles: ``/joint_states`` with joint names ``wheel_fl_joint`` ... and one arm
  joint, positions in **counts** of a motor encoder behind a gearbox
  (``COUNTS_PER_REV`` counts per wheel turn), velocities in counts/s;
- pose: a Vicon bridge's ``nav_msgs/msg/Odometry`` on ``/vicon/base/odom``;
- IMU: ``/imu/data``.

``ros2_control_robot.toml`` beside this file is the vehicle file that reads it.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

import mecanum_jax as mj

mj.enable_x64()  # recordings and fits in float64, as the command line computes them
HERE = Path(__file__).resolve().parent
#: N m of wheel torque per ampere: torque constant 0.05 N m/A x gear ratio 16 x efficiency 0.9.
TORQUE_SCALE = 0.72
#: A 1024-line quadrature encoder (4096 counts) on the motor, 16:1 gearbox.
COUNTS_PER_REV = 4096 * 16
JOINTS = {
    "front_left": "wheel_fl_joint",
    "front_right": "wheel_fr_joint",
    "rear_left": "wheel_rl_joint",
    "rear_right": "wheel_rr_joint",
}


def write(out: Path, run: mj.RunLog) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types

    def header(ns, frame):
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=int(ns // 10**9), nanosec=int(ns % 10**9)), frame_id=frame
        )

    def vec(kind, x, y, z):
        return T[f"geometry_msgs/msg/{kind}"](x=float(x), y=float(y), z=float(z))

    def ns_of(t):
        return run.start_ns + np.round(np.asarray(t) * 1e9).astype(np.int64)

    messages = []
    for ns, tau in zip(ns_of(run.torques.t), run.torques.values):
        msg = T["std_msgs/msg/Float64MultiArray"](
            layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
            data=np.asarray(tau / TORQUE_SCALE, dtype=np.float64),
        )
        messages.append((int(ns), "/effort_controller/commands", "std_msgs/msg/Float64MultiArray", msg))
    # joint_state_broadcaster's order is its own (alphabetical here), never the wheels'.
    names = ["arm_joint", "wheel_fl_joint", "wheel_fr_joint", "wheel_rl_joint", "wheel_rr_joint"]
    per_rad = COUNTS_PER_REV / (2 * math.pi)
    for ns, pos, vel in zip(ns_of(run.joints.t), run.joints.values, run.joints.extra["velocity"]):
        msg = T["sensor_msgs/msg/JointState"](
            header=header(ns, ""),
            name=names,
            position=np.r_[0.3, pos * per_rad],
            velocity=np.r_[0.0, vel * per_rad],
            effort=np.zeros(0),
        )
        messages.append((int(ns), "/joint_states", "sensor_msgs/msg/JointState", msg))
    cov = np.zeros(36)
    for ns, (x, y, psi) in zip(ns_of(run.pose.t), run.pose.values):
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(psi / 2), w=math.cos(psi / 2)),
        )
        twist = T["geometry_msgs/msg/Twist"](linear=vec("Vector3", 0, 0, 0), angular=vec("Vector3", 0, 0, 0))
        msg = T["nav_msgs/msg/Odometry"](
            header=header(ns, "world"),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
        )
        messages.append((int(ns), "/vicon/base/odom", "nav_msgs/msg/Odometry", msg))
    acc = run.imu.extra["linear_acceleration"]
    for ns, (gz,), (ax, ay) in zip(ns_of(run.imu.t), run.imu.values, acc):
        msg = T["sensor_msgs/msg/Imu"](
            header=header(ns, "imu_link"),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.r_[-1.0, np.zeros(8)],
            angular_velocity=vec("Vector3", 0, 0, gz),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=vec("Vector3", ax, ay, 9.80665),
            linear_acceleration_covariance=np.zeros(9),
        )
        messages.append((int(ns), "/imu/data", "sensor_msgs/msg/Imu", msg))
    messages.sort(key=lambda m: m[0])
    if out.exists():
        raise SystemExit(f"{out} exists; give another --out")
    with Writer(out, version=8, storage_plugin=StoragePlugin.SQLITE3) as writer:
        connections = {}
        for ns, topic, dtype, msg in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, dtype, typestore=store)
            writer.write(connections[topic], ns, store.serialize_cdr(msg, dtype))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="rosbag2 folder to write (must not exist)")
    args = parser.parse_args(argv)
    run = mj.load_run(HERE / "nexus_run.mcap", warn=False)
    out = write(Path(args.out), run)
    print(
        f"wrote {out} (sqlite3 rosbag2: /effort_controller/commands, /joint_states, /vicon/base/odom, /imu/data)",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
