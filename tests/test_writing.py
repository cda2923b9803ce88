"""What the project writes is what a real robot records: rosbag2 folders as ``ros2 bag
record -s mcap`` makes them (checked with rosbags' reader and against rosbag2's own
metadata.yaml files), the IMU as REP 145 has it, epoch stamps, and the designed torque
programme as effort-controller commands for ``ros2 bag play``."""

import datetime
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers import third_party
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from ruamel.yaml import YAML

import mecanum_jax as mj
from identification.cli import main
from identification.studies.design import COMMAND_TOPIC, JOINT_ORDER, Design, save_programme
from mecanum_jax.logs import STANDARD_GRAVITY, check_save_path, save_messages
from mecanum_jax.msgdefs import schema_text

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT / "datasets"
EPOCH_2026_NOON = int(datetime.datetime(2026, 1, 1, 12, tzinfo=datetime.UTC).timestamp()) * 10**9
STORE = get_typestore(Stores.ROS2_HUMBLE)


def metadata_of(folder):
    return YAML(typ="safe").load((Path(folder) / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


def rosbags_messages(folder):
    """Every message of a rosbag2 folder through rosbags (reader and CDR deserialiser)."""
    with Reader(Path(folder)) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        out = [(c.topic, ns, STORE.deserialize_cdr(raw, c.msgtype)) for c, ns, raw in reader.messages()]
        return reader.message_count, counts, out


@pytest.fixture(scope="module")
def run():
    """2 s of the paper's complex manoeuvre through realistic sensors (IMU included)."""
    sc = mj.paper_scenario("complex", dt=0.01)
    p = mj.nexus_params(rho1=0.15)
    traj = mj.simulate(p, mj.rest_state(), sc.torques[:200], sc.dt)
    out = mj.run_from_trajectory(traj, sc.torques[:200], p, noise="realistic", seed=5)
    out.info["description"] = "a short test run"
    return out


@pytest.fixture(scope="module")
def written(run, tmp_path_factory):
    folder = tmp_path_factory.mktemp("w")
    return mj.save_run(folder / "run.mcap", run), mj.save_run(folder / "bag", run)


# ---------------------------------------------------------------------------- rosbag2 folders


def test_folder_is_laid_out_as_ros2_bag_record_makes_it(written):
    _, folder = written
    assert folder.is_dir() and sorted(p.name for p in folder.iterdir()) == ["bag_0.mcap", "metadata.yaml"]
    # Nothing left beside it (the temporary folder was renamed); the usual modes.
    assert sorted(p.name for p in folder.parent.iterdir()) == ["bag", "run.mcap"]
    umask = os.umask(0)
    os.umask(umask)
    assert folder.stat().st_mode & 0o777 == 0o777 & ~umask
    assert (folder / "bag_0.mcap").stat().st_mode & 0o777 == 0o666 & ~umask


def test_metadata_yaml_matches_what_rosbag2_writes(written):
    _, folder = written
    meta = metadata_of(folder)
    assert meta["version"] >= 5 and meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == ["bag_0.mcap"]
    from mcap.reader import make_reader

    with open(folder / "bag_0.mcap", "rb") as fh:
        summary = make_reader(fh).get_summary()
    stats = summary.statistics
    assert meta["message_count"] == stats.message_count
    assert meta["starting_time"]["nanoseconds_since_epoch"] == stats.message_start_time
    assert meta["duration"]["nanoseconds"] == stats.message_end_time - stats.message_start_time
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == set(channels)
    for name, t in topics.items():
        tm = t["topic_metadata"]
        assert tm["type"] == summary.schemas[channels[name].schema_id].name
        assert tm["serialization_format"] == "cdr"
        assert YAML(typ="safe").load(tm["offered_qos_profiles"])[0]["reliability"] == 1
        assert t["message_count"] == stats.channel_message_counts[channels[name].id]
    assert sum(t["message_count"] for t in topics.values()) == meta["message_count"]
    assert meta["files"] == [
        {
            "path": "bag_0.mcap",
            "starting_time": meta["starting_time"],
            "duration": meta["duration"],
            "message_count": meta["message_count"],
        }
    ]


def test_metadata_yaml_has_the_keys_of_rosbag2s_own(written):
    # rosbag2's own test recordings, written by `ros2 bag` at the same version.
    _, folder = written
    ours = metadata_of(folder)
    real = None
    for path in third_party("rosbag2").rglob("metadata.yaml"):
        meta = YAML(typ="safe").load(path.read_text())["rosbag2_bagfile_information"]
        if meta["version"] == ours["version"] and meta["storage_identifier"] == "mcap":
            real = meta
    assert real is not None, "no rosbag2 recording of our metadata version to compare with"
    assert list(ours) == list(real)  # the same keys, in ros2 bag's order
    assert set(ours["topics_with_message_count"][0]) == set(real["topics_with_message_count"][0])
    assert set(ours["topics_with_message_count"][0]["topic_metadata"]) == set(
        real["topics_with_message_count"][0]["topic_metadata"]
    )
    assert set(ours["files"][0]) == set(real["files"][0])
    assert (ours["custom_data"], ours["compression_format"], ours["compression_mode"]) == (None, "", "")


def test_rosbags_reads_every_message_of_the_folder(run, written):
    _, folder = written
    total, counts, messages = rosbags_messages(folder)
    meta = metadata_of(folder)
    assert len(messages) == total == meta["message_count"]
    assert counts["/mocap/pose"] == len(run.pose) and counts["/imu"] == len(run.imu)
    assert counts["/wheel_torques"] == len(run.torques) and counts["/joint_states"] == len(run.joints)
    assert {c for c in counts} == {
        "/wheel_torques",
        "/joint_states",
        "/mocap/pose",
        "/sim/pose",
        "/imu",
        "/tf",
        "/path",
    }
    poses = [m for topic, _, m in messages if topic == "/mocap/pose"]
    np.testing.assert_array_equal([[m.pose.position.x, m.pose.position.y] for m in poses], run.pose.values[:, :2])
    for _topic, ns, m in messages:  # log time = header stamp, an epoch time in 2026
        if hasattr(m, "header"):
            assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == ns
        assert EPOCH_2026_NOON <= ns < EPOCH_2026_NOON + 10 * 10**9


def test_folder_loads_equal_to_the_mcap_file(written):
    single, folder = written
    with warnings.catch_warnings():
        warnings.simplefilter("error", mj.LogWarning)
        a, b = mj.load_run(folder), mj.load_run(single)
    assert set(a.streams()) == set(b.streams()) == {"torques", "joints", "pose", "imu", "sim_pose"}
    for role, stream in b.streams().items():
        other = getattr(a, role)
        np.testing.assert_array_equal(other.t, stream.t)
        np.testing.assert_array_equal(other.values, stream.values)
        assert set(other.extra) == set(stream.extra)
        for k in stream.extra:
            np.testing.assert_array_equal(other.extra[k], stream.extra[k])
    assert (a.vehicle, a.truth, a.info, a.start_ns, a.frame_id) == (b.vehicle, b.truth, b.info, b.start_ns, b.frame_id)
    assert mj.describe_log(folder)["files"] == [str(folder / "bag_0.mcap")]


def test_rewriting_replaces_only_a_recording_of_ours(run, tmp_path):
    folder = mj.save_run(tmp_path / "bag", run)
    first = (folder / "bag_0.mcap").read_bytes()
    assert mj.save_run(tmp_path / "bag", run) == folder  # our own recording: replaced
    assert (folder / "bag_0.mcap").read_bytes() == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]
    (folder / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="notes.txt"):
        mj.save_run(folder, run)
    assert (folder / "notes.txt").read_text() == "mine" and (folder / "bag_0.mcap").read_bytes() == first
    (tmp_path / "afile").write_text("x")
    with pytest.raises(FileExistsError, match="a file is there"):
        mj.save_run(tmp_path / "afile", run)
    for bad in ("run.db3", "run.bag", "run.npz"):
        with pytest.raises(ValueError, match="NAME.mcap"):
            check_save_path(tmp_path / bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "bag"]


def test_a_failed_write_leaves_nothing_behind(run, tmp_path, monkeypatch):
    from mecanum_jax.logs import write  # the module whose _save calls it

    old = mj.save_run(tmp_path / "bag", run)
    before = (old / "metadata.yaml").read_text()

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(write, "_rosbag2_metadata", broken)
    for target in ("bag", "new"):
        with pytest.raises(RuntimeError, match="disk full"):
            mj.save_run(tmp_path / target, run)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]
    assert (old / "metadata.yaml").read_text() == before


def test_save_messages_writes_any_messages_the_same_way(tmp_path):
    msg = {
        "layout": {"dim": [{"label": "wheels", "size": 4, "stride": 4}], "data_offset": 0},
        "data": [1.0, 2.0, 3.0, 4.0],
    }
    out = save_messages(
        tmp_path / "any",
        [(mj.sensors.START_NS + k, "/cmd", "std_msgs/msg/Float64MultiArray", msg) for k in (2, 1)],
        metadata={"note": {"a": "b"}},
    )
    total, counts, messages = rosbags_messages(out)
    assert total == 2 and counts == {"/cmd": 2}
    assert [ns for _, ns, _ in messages] == [mj.sensors.START_NS + 1, mj.sensors.START_NS + 2]  # time order
    assert messages[0][2].layout.dim[0].label == "wheels" and list(messages[0][2].data) == [1.0, 2.0, 3.0, 4.0]
    assert metadata_of(out)["duration"]["nanoseconds"] == 1
    assert mj.describe_log(out)["metadata"]["note"] == {"a": "b"}
    with pytest.raises(ValueError, match="two types"):
        save_messages(
            tmp_path / "x",
            [(1, "/cmd", "std_msgs/msg/Float64MultiArray", msg), (2, "/cmd", "sensor_msgs/msg/JointState", {})],
        )
    assert not (tmp_path / "x").exists()


# ---------------------------------------------------------------------------- the IMU, REP 145


def test_imu_reads_plus_g_on_z_and_carries_the_noise_covariances(run, written):
    _, folder = written
    assert run.noise["gyro"] == mj.REALISTIC.gyro_noise and run.noise["accel"] == mj.REALISTIC.accel_noise
    _, _, messages = rosbags_messages(folder)
    imu = [m for topic, _, m in messages if topic == "/imu"]
    assert {m.linear_acceleration.z for m in imu} == {STANDARD_GRAVITY}
    np.testing.assert_array_equal(imu[0].angular_velocity_covariance, np.diag([mj.REALISTIC.gyro_noise**2] * 3).ravel())
    np.testing.assert_array_equal(
        imu[0].linear_acceleration_covariance, np.diag([mj.REALISTIC.accel_noise**2] * 3).ravel()
    )
    np.testing.assert_array_equal(imu[0].orientation_covariance, np.r_[-1.0, np.zeros(8)])
    # The reader takes x and y as they were (z, gravity, is not the body's acceleration).
    back = mj.load_run(folder)
    np.testing.assert_array_equal(back.imu.extra["linear_acceleration"], run.imu.extra["linear_acceleration"])
    np.testing.assert_array_equal(back.imu.values, run.imu.values)


def test_covariances_stay_unknown_without_noise(run, tmp_path):
    bare = mj.RunLog(pose=run.pose, imu=run.imu, start_ns=run.start_ns)  # noise not given
    _, _, messages = rosbags_messages(mj.save_run(tmp_path / "bag", bare))
    imu = [m for topic, _, m in messages if topic == "/imu"]
    assert not np.any(imu[0].angular_velocity_covariance) and not np.any(imu[0].linear_acceleration_covariance)
    assert imu[0].linear_acceleration.z == STANDARD_GRAVITY


def test_record_fills_the_noise_and_an_epoch_start(run):
    assert run.start_ns == EPOCH_2026_NOON == mj.sensors.START_NS
    assert set(run.noise) <= set(mj.logs.NOISE_KEYS)
    assert run.noise["pose_position"] == mj.REALISTIC.pose_noise
    assert run.noise["encoder_position"] == pytest.approx(2 * np.pi / 4096 / np.sqrt(12))


@pytest.mark.parametrize("name", ["nexus_run.mcap", "nexus_paper_scenarios.mcap", "mujoco_rollers_run.mcap"])
def test_bundled_datasets_start_at_a_fixed_epoch_time(name):
    assert mj.load_run(DATASETS / name, warn=False).start_ns == EPOCH_2026_NOON


# ---------------------------------------------------------------------------- the designed programme


def test_float64_multiarray_schema_is_std_msgs():
    name = "std_msgs/msg/Float64MultiArray"
    ours = get_types_from_msg(schema_text(name), name)
    assert set(ours) == {name, "std_msgs/msg/MultiArrayLayout", "std_msgs/msg/MultiArrayDimension"}
    for typename, fields in ours.items():
        assert fields == STORE.fielddefs[typename], typename


def programme(T=150, dt=0.01):
    t = np.arange(T) * dt
    torques = 0.9 * np.tanh(np.column_stack([np.sin(2 * np.pi * f * t) for f in (0.3, 0.5, 0.7, 1.1)]))
    return Design(
        free=("m0", "J0"),
        time=t,
        torques=torques,
        initial_torques=torques,
        log_det=3.0,
        initial_log_det=1.0,
        crb={"m0": 0.1, "J0": 0.01},
        initial_crb={"m0": 0.2, "J0": 0.02},
        path=np.zeros((T + 1, 3)),
        max_abs_position=0.0,
        history=[],
        wall_time_s=0.0,
    )


@pytest.mark.parametrize("name", ["design", "design.mcap"])
def test_programme_is_a_recording_of_effort_controller_commands(tmp_path, name):
    d = programme()
    out = save_programme(tmp_path / name, d, params=mj.nexus_params())
    if out.suffix == ".mcap":
        assert out.is_file() and mj.describe_log(out)["topics"][COMMAND_TOPIC]["count"] == len(d.time) + 1
    else:
        _, counts, messages = rosbags_messages(out)
        assert counts == {COMMAND_TOPIC: len(d.time) + 1}
        data = np.array([m.data for _, _, m in messages])
        np.testing.assert_array_equal(data[:-1], d.torques)
        np.testing.assert_array_equal(data[-1], np.zeros(4))  # the controller holds its last command
        stamps = np.array([ns for _, ns, _ in messages])
        np.testing.assert_array_equal(np.diff(stamps), 10**7)  # the programme's rate, 100 Hz
        assert stamps[0] == mj.sensors.START_NS
        assert (
            metadata_of(out)["topics_with_message_count"][0]["topic_metadata"]["type"]
            == "std_msgs/msg/Float64MultiArray"
        )
    info = mj.describe_log(out)
    assert (
        info["metadata"]["mecanum_jax.run"]["joint_order"]
        == ",".join(JOINT_ORDER)
        == "front_left,front_right,rear_left,rear_right"
    )
    assert info["metadata"]["mecanum_jax.run"]["command_topic"] == COMMAND_TOPIC
    assert float(info["metadata"]["mecanum_jax.vehicle"]["m0"]) == float(mj.nexus_params().m0)
    # Our own reader takes the commands back as torques, given the joint order.
    back = mj.load_run(out, topics={"torques": f"{COMMAND_TOPIC}:{info['metadata']['mecanum_jax.run']['joint_order']}"})
    np.testing.assert_array_equal(back.torques.values[:-1], d.torques)
    np.testing.assert_allclose(back.torques.t[:-1], d.time, rtol=0, atol=1e-12)


@pytest.mark.ci_study  # a closed-loop design and its rollouts (about 25 s on 2 cores): CI runs it
def test_design_cli_writes_the_bag(tmp_path, capsys):
    """The closed-loop design's torques as an effort programme, where they hold open loop:
    the short design of test_studies (2 s, its compiled programs shared) in the default
    arena of +-2 m, the centre of mass known to +-1 cm (at the default +-3 cm the draw
    with C 3 cm back reaches 1.52 m/s open loop, and the bag is refused)."""
    out = tmp_path / "prog"
    argv = [
        "design",
        "--duration",
        "2",
        "--iterations",
        "12",
        "--free",
        "m0,J1",
        "--spread",
        "rho1=0.01",
        "--quiet",
        "--out-bag",
        str(out),
        "--command-topic",
        "/my_robot/effort_controller/commands",
    ]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "std_msgs/msg/Float64MultiArray on /my_robot/effort_controller/commands" in text
    # Open loop, every draw within +-2 m and 1.5 m/s: what allowed the bag.
    reach, speed = (
        float(v) for v in text.split("played open loop instead: |x|, |y| up to ")[1].split(" m/s")[0].split(" m, ")
    )
    assert reach <= 2.0 and speed <= 1.5, text
    _, counts, messages = rosbags_messages(out)
    assert counts == {"/my_robot/effort_controller/commands": 201}
    assert np.abs(np.array([m.data for _, _, m in messages])).max() <= 0.9


@pytest.mark.slow
def test_design_cli_writes_the_open_loop_bag(tmp_path, capsys):
    """--loop open, an effort programme designed as such (its own compiled programs, about a
    minute on 2 cores): ``pytest -m slow tests/test_writing.py -k open_loop_bag``."""
    out = tmp_path / "prog"
    argv = [
        "design",
        "--loop",
        "open",
        "--duration",
        "0.5",
        "--iterations",
        "1",
        "--free",
        "m0,J0",
        "--quiet",
        "--out-bag",
        str(out),
        "--command-topic",
        "/my_robot/effort_controller/commands",
    ]
    assert main(argv) == 0
    assert "std_msgs/msg/Float64MultiArray on /my_robot/effort_controller/commands" in capsys.readouterr().out
    _, counts, messages = rosbags_messages(out)
    assert counts == {"/my_robot/effort_controller/commands": 51}
    assert np.abs(np.array([m.data for _, _, m in messages])).max() <= 0.9


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--command-topic", "effort controller"], "not a ROS 2 topic name"),
        (["--command-topic", "/2bad"], "not a ROS 2 topic name"),
        (["--out-bag", "prog.db3"], "NAME.mcap"),
        (["--out-bag", "nofolder/prog"], "does not exist"),
    ],
)
def test_design_cli_refuses_a_bad_bag_before_optimising(argv, words, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["design", "--quiet", *argv]) == 2
    err = capsys.readouterr().err
    assert words in err and len(err.strip().splitlines()) == 1
