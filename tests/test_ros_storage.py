"""Robots' recordings as they are: rosbag2 sqlite3 and ROS 1 storage, every pose message type,
torques in /joint_states or a Float64MultiArray, motor currents, encoder counts, joint names
that follow no convention; and the errors that say what to change.

The bags here are written with rosbags' own writers and serialisers (not the code that reads
them) from one short synthetic run; each must load equal (to rounding) to the same run
written in our own MCAP dialect.
"""

import math
import shutil
import sqlite3

import numpy as np
import pytest
from helpers import third_party
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

import mecanum_jax as mj
from identification.cli import main

T0 = 1_700_000_000 * 10**9
WHEEL_JOINTS = ["wheel_fl_joint", "wheel_fr_joint", "wheel_rl_joint", "wheel_rr_joint"]
KT = 0.08  # N m per A: the drives log motor current
CPR = 1024 * 4 * 19.2  # quadrature counts per wheel turn through a 19.2:1 gearbox


# ---------------------------------------------------------------------------- the run


@pytest.fixture(scope="module")
def run():
    """3 s of the paper's complex manoeuvre through realistic sensors (no simulated pose)."""
    sc = mj.paper_scenario("complex", dt=0.01)
    p = mj.nexus_params(rho1=0.15)
    torques = sc.torques[:300]
    traj = mj.simulate(p, mj.rest_state(), torques, sc.dt)
    rec = mj.record(traj, np.asarray(traj.time)[:-1], torques, p, mj.REALISTIC, seed=3)
    rec.start_ns = T0
    return rec


def same_stamps_torques(run):
    """The run with its torques sampled at the joint stamps, as one /joint_states carries both."""
    out = mj.RunLog(**{f: getattr(run, f) for f in ("joints", "pose", "imu", "start_ns")})
    out.torques = mj.Stream(run.joints.t, mj.zoh_resample(run.torques.t, run.torques.values, run.joints.t))
    return out


@pytest.fixture(scope="module")
def ours(run, tmp_path_factory):
    """The run written and read back in our own dialect: what every other form must equal."""
    return mj.load_run(mj.save_run(tmp_path_factory.mktemp("ours") / "run.mcap", run))


def assert_same(got, want, rtol=1e-12):
    for role in ("torques", "joints", "pose", "imu"):
        a, b = getattr(got, role), getattr(want, role)
        assert (a is None) == (b is None), role
        if b is None:
            continue
        np.testing.assert_array_equal(a.t, b.t, err_msg=role)
        np.testing.assert_allclose(a.values, b.values, rtol=rtol, atol=1e-12, err_msg=role)
        assert set(a.extra) == set(b.extra), role
        for k in b.extra:
            np.testing.assert_allclose(a.extra[k], b.extra[k], rtol=rtol, atol=1e-12, err_msg=f"{role} {k}")
    assert got.start_ns == want.start_ns and got.frame_id == want.frame_id


# ---------------------------------------------------------------------------- messages through rosbags


class Msgs:
    """rosbags message objects of one type store (ROS 2 Humble or ROS 1 Noetic)."""

    def __init__(self, ros1=False):
        self.ros1 = ros1
        self.store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if ros1:  # Noetic's store has no tf2_msgs; a ROS 1 bag carries its definition
            self.store.register(
                get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
            )
        self.T = self.store.types

    def header(self, ns, frame="world"):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=int(ns // 10**9), nanosec=int(ns % 10**9))
        if self.ros1:
            return self.T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def vec(self, kind, *xyz):
        return self.T[f"geometry_msgs/msg/{kind}"](*(float(v) for v in xyz))

    def quat(self, psi):
        return self.T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(psi / 2), w=math.cos(psi / 2))

    def pose(self, x, y, psi):
        return self.T["geometry_msgs/msg/Pose"](position=self.vec("Point", x, y, 0.0), orientation=self.quat(psi))

    def joint_state(self, ns, names, position=(), velocity=(), effort=()):
        def arr(v):
            return np.asarray(v, dtype=np.float64)

        return self.T["sensor_msgs/msg/JointState"](
            header=self.header(ns, ""),
            name=list(names),
            position=arr(position),
            velocity=arr(velocity),
            effort=arr(effort),
        )

    def transform(self, ns, child, x, y, psi, parent="world"):
        tr = self.T["geometry_msgs/msg/Transform"](translation=self.vec("Vector3", x, y, 0.0), rotation=self.quat(psi))
        return self.T["geometry_msgs/msg/TransformStamped"](
            header=self.header(ns, parent), child_frame_id=child, transform=tr
        )

    def pose_msg(self, kind, ns, x, y, psi):
        """(type, message) of a pose of base_link in world, in each of the accepted types."""
        T, cov = self.T, np.zeros(36)
        if kind == "PoseStamped":
            return "geometry_msgs/msg/PoseStamped", T["geometry_msgs/msg/PoseStamped"](
                header=self.header(ns), pose=self.pose(x, y, psi)
            )
        with_cov = T["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(x, y, psi), covariance=cov)
        if kind == "PoseWithCovarianceStamped":
            return (
                "geometry_msgs/msg/PoseWithCovarianceStamped",
                T["geometry_msgs/msg/PoseWithCovarianceStamped"](header=self.header(ns), pose=with_cov),
            )
        if kind == "Odometry":
            twist = T["geometry_msgs/msg/Twist"](
                linear=self.vec("Vector3", 0, 0, 0), angular=self.vec("Vector3", 0, 0, 0)
            )
            return "nav_msgs/msg/Odometry", T["nav_msgs/msg/Odometry"](
                header=self.header(ns),
                child_frame_id="base_link",
                pose=with_cov,
                twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
            )
        if kind == "TransformStamped":
            return "geometry_msgs/msg/TransformStamped", self.transform(ns, "base_link", x, y, psi)
        assert kind == "TFMessage"  # with a camera in the same message, as a /tf topic has
        return "tf2_msgs/msg/TFMessage", T["tf2_msgs/msg/TFMessage"](
            transforms=[self.transform(ns, "camera", 1.0, 2.0, 0.5), self.transform(ns, "base_link", x, y, psi)]
        )

    def imu(self, ns, gz, ax, ay):
        T = self.T
        return T["sensor_msgs/msg/Imu"](
            header=self.header(ns, "base_link"),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.r_[-1.0, np.zeros(8)],
            angular_velocity=self.vec("Vector3", 0, 0, gz),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=self.vec("Vector3", ax, ay, 0),
            linear_acceleration_covariance=np.zeros(9),
        )

    def float64_array(self, values):
        T = self.T
        return T["std_msgs/msg/Float64MultiArray"](
            layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0), data=np.asarray(values, dtype=np.float64)
        )


def ns_of(run, t):
    return run.start_ns + np.round(np.asarray(t) * 1e9).astype(np.int64)


def our_dialect(m, run, pose_topic="/mocap/pose", pose_kind="PoseStamped"):
    """(topic, type, ns, message) of the run on the default topics, time ordered."""
    out = []
    for ns, eff in zip(ns_of(run, run.torques.t), run.torques.values):
        out.append(("/wheel_torques", "sensor_msgs/msg/JointState", ns, m.joint_state(ns, mj.WHEEL_NAMES, effort=eff)))
    for ns, pos, vel in zip(ns_of(run, run.joints.t), run.joints.values, run.joints.extra["velocity"]):
        out.append(("/joint_states", "sensor_msgs/msg/JointState", ns, m.joint_state(ns, mj.WHEEL_NAMES, pos, vel)))
    for ns, (x, y, psi) in zip(ns_of(run, run.pose.t), run.pose.values):
        dtype, msg = m.pose_msg(pose_kind, ns, x, y, psi)
        out.append((pose_topic, dtype, ns, msg))
    acc = run.imu.extra["linear_acceleration"]
    for ns, (gz,), (ax, ay) in zip(ns_of(run, run.imu.t), run.imu.values, acc):
        out.append(("/imu", "sensor_msgs/msg/Imu", ns, m.imu(ns, gz, ax, ay)))
    return sorted(out, key=lambda item: item[2])


def ros2_control_dialect(m, run, rpm=False, array=False):
    """What a ros2_control robot records: joint_state_broadcaster's /joint_states with motor
    current as effort, encoder counts (velocities in counts/s, or RPM) and one more joint;
    a Vicon pose as nav_msgs/Odometry, the IMU on /imu/data; optionally the effort controller's commands."""
    ref = same_stamps_torques(run)
    out = []
    names = ["arm_joint", "wheel_rr_joint", "wheel_fl_joint", "wheel_rl_joint", "wheel_fr_joint"]
    perm = [3, 0, 2, 1]  # wheel index of names[1:]
    for ns, pos, vel, tau in zip(
        ns_of(ref, ref.joints.t), ref.joints.values, ref.joints.extra["velocity"], ref.torques.values
    ):
        counts = pos[perm] * CPR / (2 * math.pi)
        rate = vel[perm] * (60 / (2 * math.pi) if rpm else CPR / (2 * math.pi))
        out.append(
            (
                "/joint_states",
                "sensor_msgs/msg/JointState",
                ns,
                m.joint_state(ns, names, np.r_[0.3, counts], np.r_[0.0, rate], np.r_[1.5, tau[perm] / KT]),
            )
        )
        if array:  # the commands, in the controller's joint order
            out.append(
                (
                    "/effort_controller/commands",
                    "std_msgs/msg/Float64MultiArray",
                    ns,
                    m.float64_array(np.r_[tau[[0, 1, 2, 3]] / KT, 9.0]),
                )
            )
    for ns, (x, y, psi) in zip(ns_of(ref, ref.pose.t), ref.pose.values):
        out.append(("/vicon/base/odom", "nav_msgs/msg/Odometry", ns, m.pose_msg("Odometry", ns, x, y, psi)[1]))
    for ns, (gz,), (ax, ay) in zip(ns_of(ref, ref.imu.t), ref.imu.values, ref.imu.extra["linear_acceleration"]):
        out.append(("/imu/data", "sensor_msgs/msg/Imu", ns, m.imu(ns, gz, ax, ay)))
    return ref, sorted(out, key=lambda item: item[2])


def write_db3(folder, m, messages):
    """A rosbag2 folder in sqlite3 storage (metadata.yaml and folder/<name>.db3)."""
    with Writer2(folder, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        conns = {}
        for topic, dtype, ns, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, dtype, typestore=m.store)
            w.write(conns[topic], int(ns), m.store.serialize_cdr(msg, dtype))
    return folder


def write_bag(path, m, messages):
    """A ROS 1 bag (format 2.0)."""
    with Writer1(path) as w:
        conns = {}
        for topic, dtype, ns, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, dtype, typestore=m.store)
            w.write(conns[topic], int(ns), m.store.serialize_ros1(msg, dtype))
    return path


@pytest.fixture(scope="module")
def ros2():
    return Msgs()


@pytest.fixture(scope="module")
def db3_folder(run, ros2, tmp_path_factory):
    return write_db3(tmp_path_factory.mktemp("db3") / "bag", ros2, our_dialect(ros2, run))


# ---------------------------------------------------------------------------- storage


def test_sqlite3_folder_and_file_equal_our_dialect(db3_folder, ours):
    assert_same(mj.load_run(db3_folder), ours)
    assert_same(mj.load_run(db3_folder / "bag.db3"), ours)
    info = mj.describe_log(db3_folder)
    assert info["files"] == [str(db3_folder / "bag.db3")] and info["problems"] == []
    assert info["topics"]["/mocap/pose"]["type"] == "geometry_msgs/msg/PoseStamped"
    assert info["topics"]["/imu"]["count"] == len(ours.imu)


def test_split_sqlite3_folders(run, ros2, ours, tmp_path):
    messages = our_dialect(ros2, run)
    half = len(messages) // 2
    a = write_db3(tmp_path / "a", ros2, messages[:half])
    b = write_db3(tmp_path / "b", ros2, messages[half:])
    # As `ros2 bag record --max-bag-duration` leaves it: metadata.yaml lists the parts.
    split = tmp_path / "split"
    split.mkdir()
    shutil.copy(a / "a.db3", split / "split_0.db3")
    shutil.copy(b / "b.db3", split / "split_1.db3")
    meta = (a / "metadata.yaml").read_text()
    assert "- a.db3" in meta
    (split / "metadata.yaml").write_text(meta.replace("- a.db3", "- split_0.db3\n  - split_1.db3"))
    assert_same(mj.load_run(split), ours)
    # A folder of parts without metadata.yaml (a recording killed before it was written).
    (split / "metadata.yaml").unlink()
    assert_same(mj.load_run(split), ours)


def test_ros1_bag_equals_our_dialect(run, ours, tmp_path):
    m = Msgs(ros1=True)
    bag = write_bag(tmp_path / "run.bag", m, our_dialect(m, run))
    assert_same(mj.load_run(bag), ours)
    # /tf of a ROS 1 robot: frames with a leading slash are the same frames.
    m1 = our_dialect(m, run, pose_topic="/tf", pose_kind="TFMessage")
    for *_, msg in m1:
        for tr in getattr(msg, "transforms", []):
            tr.child_frame_id = "/" + tr.child_frame_id
    bag = write_bag(tmp_path / "tf.bag", m, m1)
    assert_same(mj.load_run(bag, topics={"pose": "/tf:base_link"}), ours)
    folder = tmp_path / "bags"
    folder.mkdir()
    shutil.copy(tmp_path / "run.bag", folder / "run_0.bag")
    assert_same(mj.load_run(folder), ours)


@pytest.mark.parametrize("kind", ["PoseWithCovarianceStamped", "TransformStamped", "Odometry", "TFMessage"])
def test_every_pose_type(run, ros2, ours, tmp_path, kind):
    bag = write_db3(tmp_path / "bag", ros2, our_dialect(ros2, run, pose_topic="/robot/pose", pose_kind=kind))
    pose = "/robot/pose:base_link" if kind == "TFMessage" else "/robot/pose"
    assert_same(mj.load_run(bag, topics={"pose": pose}), ours)
    # Same through a LogSpec, with the frame as its own field.
    spec = mj.LogSpec(
        topics={"pose": "/robot/pose"}, pose_frame="base_link" if kind != "PoseWithCovarianceStamped" else None
    )
    assert_same(mj.load_run(bag, spec=spec), ours)


def test_ros1_type_names_in_mcap(tmp_path):
    """A schema named the ROS 1 way (geometry_msgs/PoseStamped) is the same type."""
    from mcap.writer import Writer
    from mcap_ros2._dynamic import serialize_dynamic

    from mecanum_jax.msgdefs import schema_text

    path = tmp_path / "r1.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="test")
        text = schema_text("geometry_msgs/msg/PoseStamped")
        enc = serialize_dynamic("geometry_msgs/PoseStamped", text)["geometry_msgs/PoseStamped"]
        ch = w.register_channel(
            "/mocap/pose", "cdr", w.register_schema("geometry_msgs/PoseStamped", "ros2msg", text.encode())
        )
        for i in range(5):
            ns = T0 + i * 10**7
            msg = {
                "header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "world"},
                "pose": {
                    "position": {"x": 0.1 * i, "y": 0.0, "z": 0.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                },
            }
            w.add_message(ch, log_time=ns, publish_time=ns, data=enc(msg))
        w.finish()
    np.testing.assert_allclose(mj.load_run(path).pose.values[:, 0], 0.1 * np.arange(5))


# ---------------------------------------------------------------------------- the ros2_control dialect


CONTROL_TOML = """
[vehicle]
m0 = 20.0
torque_scale = {kt}
encoder_counts_per_rev = {cpr}
{unit}

[topics]
torques = "{torques}"
joints = "/joint_states"
pose = "/vicon/base/odom"
imu = "/imu/data"

[wheels]
front_left = "wheel_fl_joint"
front_right = "wheel_fr_joint"
rear_left = "wheel_rl_joint"
rear_right = "wheel_rr_joint"
"""


@pytest.mark.parametrize("rpm, array", [(False, False), (True, True)])
def test_ros2_control_recording(run, ros2, tmp_path, rpm, array, capsys):
    ref, messages = ros2_control_dialect(ros2, run, rpm=rpm, array=array)
    bag = write_db3(tmp_path / "bag", ros2, messages)
    want = mj.load_run(mj.save_run(tmp_path / "ref.mcap", ref))
    torques = "/effort_controller/commands:" + ",".join(WHEEL_JOINTS) + "," if array else "/joint_states"
    toml = CONTROL_TOML.format(kt=KT, cpr=CPR, unit='joint_velocity_unit = "rpm"' if rpm else "", torques=torques)
    import tomllib

    spec = mj.spec_from_toml(tomllib.loads(toml))
    assert (
        spec.torque_scale == KT and spec.encoder_counts_per_rev == CPR and spec.wheels["rear_right"] == "wheel_rr_joint"
    )
    got = mj.load_run(bag, spec=spec)
    assert_same(got, want, rtol=1e-11)
    assert got.topics["pose"] == "/vicon/base/odom"
    # The CLI reads it the same way, from the vehicle file and from flags (flags win).
    vehicle = tmp_path / "robot.toml"
    vehicle.write_text(toml)
    assert main(["inspect", "--vehicle", str(vehicle), str(bag)]) == 0
    assert "none found" in capsys.readouterr().out
    flags = ["--topic", "pose=/vicon/base/odom"] + [f"--wheel={w}={j}" for w, j in zip(mj.WHEEL_NAMES, WHEEL_JOINTS)]
    assert main(["inspect", str(bag), "--vehicle", str(vehicle), *flags]) == 0
    from identification.cli import UserError, _load_log, build_parser

    args = build_parser().parse_args(["calibrate", str(bag), "--vehicle", str(vehicle), "--topic", "imu=/joint_states"])
    with pytest.raises(
        UserError, match="/joint_states has type sensor_msgs/msg/JointState, expected sensor_msgs/msg/Imu"
    ):
        _load_log(str(bag), args=args)
    args = build_parser().parse_args(["calibrate", str(bag), "--vehicle", str(vehicle)])
    assert_same(_load_log(str(bag), args=args), want, rtol=1e-11)


def test_without_the_spec_the_errors_say_what_to_give(run, ros2, tmp_path):
    _, messages = ros2_control_dialect(ros2, run, array=True)
    bag = write_db3(tmp_path / "bag", ros2, messages)
    with pytest.raises(mj.WheelNameError, match=r"wheel_fl_joint.*--wheel front_left=JOINT"):
        mj.load_run(bag)
    wheels = dict(zip(mj.WHEEL_NAMES, WHEEL_JOINTS))
    run_ = mj.load_run(bag, spec=mj.LogSpec(wheels=wheels), warn=False)
    assert run_.torques is None and run_.pose is None
    with pytest.raises(mj.MissingTopicsError) as info:
        run_.require(["torques", "pose", "joints"])
    text = str(info.value)
    assert "/vicon/base/odom is nav_msgs/msg/Odometry: use --topic pose=/vicon/base/odom" in text
    assert "/joint_states is sensor_msgs/msg/JointState: use --topic torques=/joint_states" in text
    assert (
        "/effort_controller/commands is std_msgs/msg/Float64MultiArray: use --topic torques=/effort_controller/commands:"
        in text
    )
    problems = " ".join(mj.describe_log(bag)["problems"])
    assert "use --topic pose=/vicon/base/odom" in problems
    with pytest.raises(mj.SpecError, match="entries name no joints: give their order"):
        mj.load_run(bag, spec=mj.LogSpec(wheels=wheels, topics={"torques": "/effort_controller/commands"}))
    with pytest.raises(mj.BadDataError, match="5 values but the torque joint order names 4"):
        mj.load_run(
            bag,
            spec=mj.LogSpec(
                wheels=wheels, topics={"torques": "/effort_controller/commands"}, torque_joint_order=WHEEL_JOINTS
            ),
        )
    with pytest.raises(
        mj.WheelNameError, match=r"front_left = 'wheel_fl'.*its joints are \['arm_joint', 'wheel_rr_joint'"
    ):
        mj.load_run(bag, spec=mj.LogSpec(wheels={**wheels, "front_left": "wheel_fl"}))
    # Only the /tf a robot publishes: which frame is asked, and which frames there are.
    tf_only = [
        ("/tf", "tf2_msgs/msg/TFMessage", ns, ros2.pose_msg("TFMessage", ns, x, y, psi)[1])
        for ns, (x, y, psi) in zip(ns_of(run, run.pose.t), run.pose.values)
    ]
    tf_bag = write_db3(tmp_path / "tf", ros2, tf_only)
    # load_run reads the topics that may hold a missing role, so it names the frame too.
    with pytest.raises(
        mj.MissingTopicsError, match=r"/tf is tf2_msgs/msg/TFMessage: use --topic pose=/tf:base_link"
    ) as info:
        mj.load_run(tf_bag)
    assert info.value.suggestions == {"pose": "pose=/tf:base_link"}
    assert "/tf is tf2_msgs/msg/TFMessage: use --topic pose=/tf:base_link" in mj.describe_log(tf_bag)["problems"][-1]
    with pytest.raises(mj.SpecError, match=r"name the child frame.*--topic pose=/tf:base_link.*world -> camera"):
        mj.load_run(tf_bag, topics={"pose": "/tf"})
    with pytest.raises(
        mj.MissingTopicsError,
        match=r"no pose of child frame 'base_footprint'; it has world -> base_link, world -> camera",
    ):
        mj.load_run(tf_bag, topics={"pose": "/tf:base_footprint"})


# ---------------------------------------------------------------------------- bad input


def test_bad_specs_are_one_line_errors(db3_folder):
    cases = [
        (lambda: mj.LogSpec.parse(["pose=/a", "pose=/b"]), "topic role pose is given twice (/a and /b)"),
        (lambda: mj.LogSpec.parse(wheels=["front_left=a", "front_left=b"]), "wheel front_left is given twice"),
        (lambda: mj.LogSpec.parse(["pose"]), "expected ROLE=TOPIC"),
        (
            lambda: mj.LogSpec(topics={"odometry": "/odom"}),
            "unknown topic role 'odometry'; roles are torques, joints, pose, imu",
        ),
        (lambda: mj.LogSpec(wheels={"left": "j"}), "unknown wheel 'left'; wheels are front_left"),
        (lambda: mj.LogSpec(wheels={"front_left": "j", "rear_left": "j"}), "joint 'j' is mapped to two wheels"),
        (lambda: mj.LogSpec(torque_scale=0), "torque_scale must be a positive finite number, got 0"),
        (lambda: mj.LogSpec(torque_scale=-0.1), "torque_scale must be a positive"),
        (lambda: mj.LogSpec(torque_scale=float("nan")), "torque_scale must be a positive"),
        (lambda: mj.LogSpec(encoder_counts_per_rev=0), "encoder_counts_per_rev must be a positive"),
        (lambda: mj.LogSpec(joint_velocity_unit="deg/s"), "use one of rad/s, rpm, counts/s"),
        (lambda: mj.LogSpec(joint_velocity_unit="counts/s"), "counts/s needs encoder_counts_per_rev"),
        (lambda: mj.LogSpec(topics={"imu": "/imu:base_link"}), "the imu role takes no ':' option"),
        (
            lambda: mj.spec_from_toml({"vehicle": {"torque_scale": 0.0}}, "robot.toml"),
            "robot.toml: torque_scale must be",
        ),
        (lambda: mj.spec_from_toml({"topics": {"pose": 3}}), "[topics] must be a table of names"),
        (
            lambda: mj.load_run(db3_folder, topics={"pose": "/odom"}),
            "the pose topic /odom is not in the log; /mocap/pose is geometry_msgs/msg/PoseStamped: use --topic pose=/mocap/pose",
        ),
        (
            lambda: mj.load_run(db3_folder, topics={"pose": "/mocap/pose:base_link"}),
            "PoseStamped, which names no child frame",
        ),
        (
            lambda: mj.load_run(db3_folder, topics={"pose": "/imu"}),
            "/imu has type sensor_msgs/msg/Imu, expected geometry_msgs/msg/PoseStamped",
        ),
        (
            lambda: mj.load_run(db3_folder, spec=mj.LogSpec(wheels={"rear_left": "rl"})),
            "rear_left = 'rl' names no joint it has; its joints are ['front_left'",
        ),
    ]
    for make, words in cases:
        with pytest.raises(mj.LogError) as info:
            make()
        assert words in str(info.value) and "\n" not in str(info.value), (words, str(info.value))
    assert issubclass(mj.SpecError, mj.LogError)


def test_bad_storage(tmp_path, db3_folder, run):
    old = tmp_path / "old.bag"
    old.write_bytes(b"#ROSBAG V1.2\n" + bytes(100))
    with pytest.raises(mj.NotMcapError, match="ROS 1 bag of format 1.2"):
        mj.load_run(old)
    m = Msgs(ros1=True)
    bag = write_bag(tmp_path / "run.bag", m, our_dialect(m, run))
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])  # a robot whose battery died
    with pytest.raises(mj.DamagedLogError, match="cannot be read as a ROS 1 bag"):
        mj.load_run(cut)
    broken = tmp_path / "broken.db3"
    broken.write_bytes((db3_folder / "bag.db3").read_bytes()[:4096])
    with pytest.raises(mj.LogError, match="broken.db3"):
        mj.load_run(broken)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(mj.NotMcapError, match="folder holds no recording"):
        mj.load_run(empty)
    con = sqlite3.connect(tmp_path / "other.sqlite")
    con.execute("create table t (x)")
    con.commit()
    con.close()
    with pytest.raises(mj.NotMcapError, match=r"a rosbag2 sqlite3 recording is named \*.db3"):
        mj.load_run(tmp_path / "other.sqlite")


@pytest.mark.parametrize(
    "argv, words",
    [
        (["inspect", "{bag}", "--topic", "pose=/a", "--topic", "pose=/b"], "topic role pose is given twice"),
        (["inspect", "{bag}", "--topic", "odometry=/odom"], "unknown topic role 'odometry'"),
        (["calibrate", "{bag}", "--topic", "pose=/odom"], "the pose topic /odom is not in the log"),
        (["calibrate", "{bag}", "--wheel", "front_left=fl"], "front_left = 'fl' names no joint it has; its joints are"),
        (["fit", "{bag}", "--vehicle", "{zero}"], "torque_scale must be a positive finite number, got 0.0"),
        (["sensitivity", "--run", "{bag}", "--topic", "imu=/nope"], "the imu topic /nope is not in the log"),
        (
            ["montecarlo", "--identify", "{bag}", "--n", "2", "--out", "{tmp}/mc", "--wheel", "left=x"],
            "unknown wheel 'left'",
        ),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(db3_folder, tmp_path, capsys, argv, words):
    zero = tmp_path / "zero.toml"
    zero.write_text("[vehicle]\nm0 = 20.0\ntorque_scale = 0.0\n")
    argv = [a.format(bag=db3_folder, zero=zero, tmp=tmp_path) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert words in err and len(err.strip().splitlines()) == 1, err


# ---------------------------------------------------------------------------- third-party bags


def test_rosbag2_sqlite3_recordings_load_or_say_what_is_missing():
    root = third_party("rosbag2")
    files = sorted(root.rglob("*.db3"))
    folders = sorted({p.parent for p in files})
    assert len(files) >= 19 and len(folders) >= 13
    for path in folders + files:
        mcaps = sorted(path.glob("*.mcap")) if path.is_dir() else []
        if len({f.stem.rsplit("_", 1)[0] for f in mcaps}) > 1 and not (path / "metadata.yaml").exists():
            # A folder of several separate recordings: refused, not merged into one run.
            with pytest.raises(mj.NotMcapError, match="not the parts of one split recording"):
                mj.load_run(path, warn=False)
            continue
        with pytest.raises(mj.MissingTopicsError, match="none of the needed topics") as info:
            mj.load_run(path, warn=False)
        text = str(info.value)
        assert "/wheel_torques" in text and "it has " in text and "no topics" not in text
        if path.name in ("wbag", "multiple_files"):  # split parts: every part's topics
            assert ("AAA" in text and "HHH" in text) or "/chatter" in text
        if path.name == "wrong_rmw_test":  # metadata.yaml names a format nobody writes
            assert "metadata.yaml: not usable" in text and "/test_topic" in text
        info = mj.describe_log(path)
        assert info["files"] and info["problems"]


def test_third_party_rule_skips_or_fails(tmp_path, monkeypatch):
    missing = tmp_path / "no-shared"
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="third-party test files not found"):
        third_party("rosbag2", root=missing)
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI=true"):
        third_party("rosbag2", root=missing)
    assert third_party("x", root=tmp_path) == tmp_path / "x"
