"""Run logs: round trips, name mapping, repairs, clear errors, third-party files, datasets."""

import json
import math
import os
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers import third_party
from mcap.writer import CompressionType, Writer
from mcap_ros2._dynamic import serialize_dynamic

import mecanum_jax as mj
from identification.cli import main
from mecanum_jax.logs.spec import wheel_order
from mecanum_jax.msgdefs import schema_text

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT / "datasets"


def write_messages(path, messages, metadata=None, chunk_size=1024):
    """Write (topic, type, stamp_ns, msg) tuples as given, in that order: a test's own writer."""
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, chunk_size=chunk_size)
        w.start(profile="ros2", library="test")
        chans, enc = {}, {}
        for topic, dtype, ns, msg in messages:
            if topic not in chans:
                text = schema_text(dtype)
                sid = w.register_schema(dtype, "ros2msg", text.encode())
                enc[topic] = serialize_dynamic(dtype, text)[dtype]
                chans[topic] = w.register_channel(topic, "cdr", sid, {"offered_qos_profiles": ""})
            w.add_message(chans[topic], log_time=ns, publish_time=ns, data=enc[topic](msg))
        for name, data in (metadata or {}).items():
            w.add_metadata(name, data)
        w.finish()


def header(ns):
    return {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "world"}


def joint_msg(ns, names, position=(), effort=(), velocity=()):
    return {
        "header": header(ns),
        "name": list(names),
        "position": list(position),
        "velocity": list(velocity),
        "effort": list(effort),
    }


def pose_msg(ns, x, y, psi, quat=None):
    q = quat or {"x": 0.0, "y": 0.0, "z": math.sin(psi / 2), "w": math.cos(psi / 2)}
    return {"header": header(ns), "pose": {"position": {"x": x, "y": y, "z": 0.0}, "orientation": q}}


T0 = 1_700_000_000 * 10**9
MS = 10**6


def simple_log(path, n=50, names=mj.WHEEL_NAMES, pose_fn=None, extra=()):
    # Wheel angles in radians (10 to 40 rad/s); whole numbers would read as encoder counts.
    msgs = []
    for i in range(n):
        ns = T0 + i * 10 * MS
        msgs.append(
            ("/wheel_torques", "sensor_msgs/msg/JointState", ns, joint_msg(ns, names, effort=[0.1, 0.2, 0.3, 0.4]))
        )
        msgs.append(
            (
                "/joint_states",
                "sensor_msgs/msg/JointState",
                ns,
                joint_msg(ns, names, position=[0.1 * i * k for k in (1, 2, 3, 4)]),
            )
        )
        msgs.append(
            (
                "/mocap/pose",
                "geometry_msgs/msg/PoseStamped",
                ns,
                (pose_fn or (lambda i, ns: pose_msg(ns, 0.01 * i, 0.0, 0.0)))(i, ns),
            )
        )
    write_messages(path, msgs + list(extra))


@pytest.fixture(scope="module")
def nexus_run():
    with warnings.catch_warnings():
        warnings.simplefilter("error", mj.LogWarning)  # the bundled run needs no repairs
        return mj.load_run(DATASETS / "nexus_run.mcap")


def test_round_trip_is_exact(tmp_path, nexus_run):
    out = mj.save_run(tmp_path / "copy.mcap", nexus_run)
    again = mj.load_run(out)
    for role, stream in nexus_run.streams().items():
        other = getattr(again, role)
        np.testing.assert_array_equal(other.t, stream.t)
        if role == "pose":  # heading goes through a quaternion and back
            np.testing.assert_array_equal(other.values[:, :2], stream.values[:, :2])
            np.testing.assert_allclose(other.values[:, 2], stream.values[:, 2], rtol=0, atol=1e-14)
        else:
            np.testing.assert_array_equal(other.values, stream.values)
        assert set(other.extra) == set(stream.extra)
        for k in stream.extra:
            np.testing.assert_array_equal(other.extra[k], stream.extra[k])
    assert again.vehicle == nexus_run.vehicle and again.truth == nexus_run.truth
    assert again.start_ns == nexus_run.start_ns


def test_nexus_run_is_multirate_with_jitter(nexus_run):
    rates = {r: (len(s) - 1) / s.duration for r, s in nexus_run.streams().items()}
    assert rates["pose"] == pytest.approx(120, rel=0.01)
    assert rates["joints"] == pytest.approx(100, rel=0.01)
    assert rates["torques"] == pytest.approx(50, rel=0.01)
    assert rates["imu"] == pytest.approx(200, rel=0.01)
    gaps = np.diff(nexus_run.pose.t)
    assert gaps.std() > 1e-5 and np.all(gaps > 0)  # jittered, yet strictly increasing
    assert nexus_run.truth["rho1"] != nexus_run.truth["rho2"]
    assert 55 <= nexus_run.duration <= 65


def test_wheels_are_mapped_by_name_not_order(tmp_path):
    names = ["rear_right_wheel_joint", "front_left_wheel_joint", "rear_left_wheel_joint", "front_right_wheel_joint"]
    simple_log(tmp_path / "s.mcap", names=names)
    run = mj.load_run(tmp_path / "s.mcap")
    # effort [0.1, 0.2, 0.3, 0.4] was given in the shuffled order above
    np.testing.assert_array_equal(run.torques.values[0], [0.2, 0.4, 0.3, 0.1])
    simple_log(tmp_path / "n.mcap", names=["wheel_3", "wheel_1", "wheel_4", "wheel_2"])
    np.testing.assert_array_equal(mj.load_run(tmp_path / "n.mcap").torques.values[0], [0.2, 0.4, 0.1, 0.3])


def test_reversed_wheels_negate_their_positions_rates_and_efforts(tmp_path, capsys):
    """A joint mounted mirrored counts the other way round: the vehicle file's
    reversed_wheels (or --reverse-wheels) negates its every column, and only its."""
    simple_log(tmp_path / "s.mcap")
    plain = mj.load_run(tmp_path / "s.mcap")
    spec = mj.spec_from_toml({"vehicle": {"reversed_wheels": ["rear_right", "front_right"]}})
    assert spec.reversed_wheels == ("front_right", "rear_right")  # wheel order, whatever the file's
    flipped = mj.load_run(tmp_path / "s.mcap", spec=spec)
    signs = np.array([1.0, -1.0, 1.0, -1.0])
    np.testing.assert_array_equal(flipped.torques.values, plain.torques.values * signs)
    np.testing.assert_array_equal(flipped.joints.values, plain.joints.values * signs)
    assert plain.joints.values[-1, 1] > 0 and flipped.joints.values[-1, 1] < 0  # the check has a sign to see
    # A later spec's own list wins over an earlier one's (--reverse-wheels over the file).
    assert spec.merged(mj.LogSpec(reversed_wheels=("rear_left",))).reversed_wheels == ("rear_left",)
    assert spec.merged(mj.LogSpec()).reversed_wheels == ("front_right", "rear_right")
    for bad, said in ((("front_rigth",), "unknown wheel 'front_rigth'"), ("front_right", "must be a list")):
        with pytest.raises(mj.SpecError, match=said):
            mj.LogSpec(reversed_wheels=bad)
    assert main(["inspect", str(tmp_path / "s.mcap"), "--reverse-wheels", "front_right,rear_rihgt"]) == 2
    err = capsys.readouterr().err
    assert "--reverse-wheels" in err and "'rear_rihgt'" in err and len(err.strip().splitlines()) == 1
    # A command the tools suggest keeps the setting (identification.commands._common.log_options).
    from identification.commands import build_parser
    from identification.commands._common import log_options

    args = build_parser().parse_args(["calibrate", "x.mcap", "--reverse-wheels", "front_right"])
    assert log_options(args)[-2:] == ["--reverse-wheels", "front_right"]


def test_heading_is_unwrapped_through_many_turns(tmp_path):
    psi = np.linspace(0, 14 * np.pi, 200)
    simple_log(tmp_path / "turns.mcap", n=200, pose_fn=lambda i, ns: pose_msg(ns, 0.0, 0.0, float(psi[i])))
    run = mj.load_run(tmp_path / "turns.mcap")
    np.testing.assert_allclose(run.pose.values[:, 2], psi, atol=1e-12)


def test_topics_can_be_remapped(tmp_path):
    msgs = [
        ("/vicon/robot", "geometry_msgs/msg/PoseStamped", T0 + i * MS, pose_msg(T0 + i * MS, 0.0, 0.0, 0.0))
        for i in range(5)
    ]
    write_messages(tmp_path / "r.mcap", msgs)
    with pytest.raises(mj.MissingTopicsError, match="/vicon/robot"):
        mj.load_run(tmp_path / "r.mcap")
    assert len(mj.load_run(tmp_path / "r.mcap", topics={"pose": "/vicon/robot"}).pose) == 5


def test_not_an_mcap_file(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("hello")
    with pytest.raises(mj.NotMcapError, match="not an MCAP file"):
        mj.load_run(bad)
    with pytest.raises(mj.LogError, match="no such file"):
        mj.load_run(tmp_path / "missing.mcap")


def test_wrong_message_type(tmp_path):
    ns = T0
    write_messages(tmp_path / "w.mcap", [("/joint_states", "geometry_msgs/msg/PoseStamped", ns, pose_msg(ns, 0, 0, 0))])
    with pytest.raises(
        mj.WrongTypeError,
        match="/joint_states has type geometry_msgs/msg/PoseStamped, expected sensor_msgs/msg/JointState",
    ):
        mj.load_run(tmp_path / "w.mcap")


def test_joint_state_without_the_four_wheels(tmp_path):
    simple_log(tmp_path / "j.mcap", names=["front_left", "front_right", "rear_left", "arm_joint"])
    with pytest.raises(mj.WheelNameError, match="arm_joint"):
        mj.load_run(tmp_path / "j.mcap")


def test_a_wheel_mapping_that_takes_another_wheels_joint_says_so():
    names = ["front_left", "front_right", "rear_left", "rear_right"]
    with pytest.raises(
        mj.WheelNameError,
        match="leaves rear_left without a joint .rear_left's joint 'rear_left' is mapped to front_left",
    ):
        wheel_order(names, {"front_left": "rear_left"}, "/joint_states", "its joints")
    with pytest.raises(mj.WheelNameError, match="gives one joint to two wheels"):
        wheel_order(names, {"front_left": "rear_left", "rear_left": "rear_left"}, "/joint_states", "its joints")
    # A swap named in full is what the mapping is for.
    swapped = wheel_order(names, {"front_left": "rear_left", "rear_left": "front_left"}, "/joint_states", "its joints")
    assert list(swapped) == [2, 1, 0, 3]


def test_inspect_says_once_where_a_missing_pose_may_be():
    spec = mj.LogSpec(topics={"pose": "/nothere"})
    problems = mj.describe_log(DATASETS / "mujoco_rollers_run.mcap", spec=spec)["problems"]
    assert "the pose topic /nothere is not in the log" in problems[0]
    assert sum("use --topic pose=/mocap/pose" in p for p in problems) == 1, problems


def test_nan_samples_are_dropped_counted_and_warned(tmp_path):
    def pose(i, ns):
        return pose_msg(ns, float("nan") if i % 10 == 3 else 0.01 * i, 0.0, 0.0)

    simple_log(tmp_path / "nan.mcap", pose_fn=pose)
    with pytest.warns(mj.LogWarning, match="dropped 5 of 50 samples with NaN"):
        run = mj.load_run(tmp_path / "nan.mcap")
    assert len(run.pose) == 45
    simple_log(tmp_path / "allnan.mcap", pose_fn=lambda i, ns: pose_msg(ns, float("inf"), 0.0, 0.0))
    with pytest.raises(mj.BadDataError, match="only 0 usable sample"):
        mj.load_run(tmp_path / "allnan.mcap", warn=False)


def test_backwards_and_repeated_stamps_are_sorted_and_deduplicated(tmp_path):
    stamps = [0, 10, 20, 15, 30, 30, 40, 35, 50]
    msgs = [
        ("/mocap/pose", "geometry_msgs/msg/PoseStamped", T0 + s * MS, pose_msg(T0 + s * MS, s * 1e-3, 0.0, 0.0))
        for s in stamps
    ]
    write_messages(tmp_path / "b.mcap", msgs)
    with pytest.warns(mj.LogWarning) as record:
        run = mj.load_run(tmp_path / "b.mcap")
    text = " ".join(str(w.message) for w in record)
    assert "2 timestamps went backwards" in text and "dropped 1 samples with a repeated timestamp" in text
    np.testing.assert_allclose(run.pose.t, np.array([0, 10, 15, 20, 30, 35, 40, 50]) * 1e-3, atol=1e-12)
    assert np.all(np.diff(run.pose.values[:, 0]) > 0)


def test_streams_that_do_not_overlap(tmp_path):
    msgs = []
    for i in range(10):
        a, b = T0 + i * MS, T0 + (100 + i) * MS
        msgs.append(("/wheel_torques", "sensor_msgs/msg/JointState", a, joint_msg(a, mj.WHEEL_NAMES, effort=[0.0] * 4)))
        msgs.append(("/mocap/pose", "geometry_msgs/msg/PoseStamped", b, pose_msg(b, 0.0, 0.0, 0.0)))
    write_messages(tmp_path / "o.mcap", msgs)
    with pytest.raises(mj.BadDataError, match="do not overlap in time"):
        mj.load_run(tmp_path / "o.mcap")


def test_run_too_short_to_fit(tmp_path):
    simple_log(tmp_path / "short.mcap", n=10)
    run = mj.load_run(tmp_path / "short.mcap")
    with pytest.raises(mj.BadDataError, match="overlap for 0.090 s; at least 1 s is needed"):
        run.require(["torques", "pose"], min_duration=1.0)
    with pytest.raises(mj.MissingTopicsError, match="/imu"):
        run.require(["imu"])


def test_quaternions_normalised_or_dropped(tmp_path):
    def pose(i, ns):
        if i == 5:
            return pose_msg(ns, 0.0, 0.0, 0.0, quat={"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0})
        s = 1.2 if i % 2 else 1.0
        return pose_msg(ns, 0.0, 0.0, 0.0, quat={"x": 0.0, "y": 0.0, "z": s * math.sin(0.3), "w": s * math.cos(0.3)})

    simple_log(tmp_path / "q.mcap", pose_fn=pose)
    with pytest.warns(mj.LogWarning) as record:
        run = mj.load_run(tmp_path / "q.mcap")
    text = " ".join(str(w.message) for w in record)
    assert "1 samples with a zero quaternion" in text and "normalised 24 quaternions" in text
    assert len(run.pose) == 49
    np.testing.assert_allclose(run.pose.values[:, 2], 0.6, atol=1e-12)


@pytest.fixture(scope="module")
def written_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("trunc") / "run.mcap"
    sc = mj.paper_scenario("complex", dt=0.01)
    p = mj.nexus_params(rho1=0.15)
    traj = mj.simulate(p, mj.rest_state(), sc.torques, sc.dt)
    mj.save_run(path, mj.run_from_trajectory(traj, sc.torques, p, noise="realistic"))
    return path


@pytest.mark.parametrize("fraction", [0.3, 0.55, 0.8, 0.97])
def test_truncated_log_is_salvaged(tmp_path, written_run, fraction):
    data = written_run.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    with pytest.warns(mj.LogWarning, match="damaged at byte"):
        run = mj.load_run(cut)
    full = mj.load_run(written_run)
    assert 0 < len(run.pose) < len(full.pose)
    n = len(run.pose)
    np.testing.assert_array_equal(run.pose.values, full.pose.values[:n])


def test_truncated_to_nothing_usable(tmp_path, written_run):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(written_run.read_bytes()[:200])
    with pytest.raises(mj.LogError, match="damaged at byte"):
        mj.load_run(cut, warn=False)


def test_corrupted_chunk_is_skipped(tmp_path, written_run):
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    data = bytearray(written_run.read_bytes())
    # Find the third chunk's compressed payload and scramble its middle.
    offsets = []
    with open(written_run, "rb") as fh:
        for record in StreamReader(fh, emit_chunks=True).records:
            if isinstance(record, Chunk):
                offsets.append((fh.tell(), len(record.data)))
    end, size = offsets[2]
    start = end - size
    data[start + size // 2 : start + size // 2 + 64] = bytes(64)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.warns(mj.LogWarning, match="skipped 1 chunk"):
        run = mj.load_run(bad)
    full = mj.load_run(written_run)
    assert 0.8 * len(full.pose) < len(run.pose) < len(full.pose)


def _third_party_logs():
    conf = sorted(third_party("mcap-conformance").rglob("*.mcap"))
    bags = sorted({p.parent for p in third_party("rosbag2").rglob("*.mcap")})
    return conf, bags


def test_the_whole_conformance_suite_loads_or_says_what_is_missing():
    conf, _ = _third_party_logs()
    assert len(conf) == 416
    outcomes = {}
    for path in conf:
        try:
            mj.load_run(path, warn=False)
            outcomes[path.name] = "run"
        except mj.MissingTopicsError as exc:
            assert "none of the needed topics" in str(exc)
            outcomes[path.name] = "missing"
    assert set(outcomes.values()) == {"missing"}  # dummy payloads: none has our topics


def test_rosbag2_recordings_and_split_folders():
    _, bags = _third_party_logs()
    assert len(bags) >= 10
    for folder in bags:
        files = sorted(folder.glob("*.mcap"))
        unrelated = (
            not (folder / "metadata.yaml").exists()
            and len(files) > 1
            and len({f.stem.rsplit("_", 1)[0] for f in files}) > 1
        )
        if unrelated:  # several separate recordings in one folder: refused, not merged into one run
            with pytest.raises(mj.NotMcapError, match="not the parts of one split recording"):
                mj.load_run(folder, warn=False)
            continue
        with pytest.raises(mj.MissingTopicsError, match="none of the needed topics") as info:
            mj.load_run(folder, warn=False)
        # The message names what the recording does hold (read from these files: wbag has
        # the String topics AAA to HHH, multiple_files one /chatter).
        if folder.name == "wbag":
            assert "it has AAA (std_msgs/msg/String), BBB" in str(info.value), str(info.value)
        if folder.name == "multiple_files":
            assert "it has /chatter (std_msgs/msg/String)" in str(info.value), str(info.value)
    for path in third_party("rosbag2").rglob("*.mcap"):
        with pytest.raises(mj.MissingTopicsError):
            mj.load_run(path, warn=False)


def test_split_rosbag2_folder_of_our_own(tmp_path, nexus_run):
    folder = tmp_path / "bag"
    folder.mkdir()
    half = nexus_run.duration / 2

    def part(lo, hi):
        out = mj.RunLog(vehicle=nexus_run.vehicle, start_ns=nexus_run.start_ns)
        for role, s in nexus_run.streams().items():
            keep = (s.t >= lo) & (s.t < hi)
            setattr(out, role, mj.Stream(s.t[keep], s.values[keep], {k: v[keep] for k, v in s.extra.items()}))
        return out

    mj.save_run(folder / "bag_0.mcap", part(0, half))
    mj.save_run(folder / "bag_1.mcap", part(half, 1e9))
    (folder / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  relative_file_paths:\n  - bag_0.mcap\n  - bag_1.mcap\n"
    )
    run = mj.load_run(folder)
    np.testing.assert_array_equal(run.pose.t, nexus_run.pose.t)
    np.testing.assert_array_equal(run.joints.values, nexus_run.joints.values)


def test_written_logs_follow_the_format(tmp_path, written_run):
    from mcap.reader import make_reader

    with open(written_run, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert {"/wheel_torques", "/joint_states", "/mocap/pose", "/sim/pose", "/tf", "/path"} <= set(topics)
        for c in topics.values():
            assert "offered_qos_profiles" in c.metadata and c.message_encoding == "cdr"
            assert summary.schemas[c.schema_id].encoding == "ros2msg"
        from mcap_ros2.decoder import DecoderFactory

        for _schema, _channel, message, decoded in make_reader(
            open(written_run, "rb"), decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages(topics=["/mocap/pose", "/joint_states"]):
            stamp = decoded.header.stamp.sec * 10**9 + decoded.header.stamp.nanosec
            assert stamp == message.log_time


def test_generate_reproduces_the_committed_datasets(tmp_path):
    sys.path.insert(0, str(DATASETS))
    try:
        import generate
    finally:
        sys.path.pop(0)
    for name, make in generate.DATASETS.items():
        fresh = mj.save_run(tmp_path / name, make())
        a, b = mj.load_run(fresh), mj.load_run(DATASETS / name)
        identical = True
        for role, stream in b.streams().items():
            np.testing.assert_array_equal(getattr(a, role).t, stream.t)
            # XLA's CPU code differs with the processor's vector units (fused multiply-adds),
            # so on another machine a rollout may differ in its last bit: equal to rounding
            # (seen: 1e-15 relative in the open-loop scenarios, up to 1e-10 where the closed loop
            # of nexus_run carries it along), bit for bit on the same kind.
            np.testing.assert_allclose(getattr(a, role).values, stream.values, rtol=1e-8, atol=1e-12)
            identical &= np.array_equal(getattr(a, role).values, stream.values)
        assert a.truth == b.truth and a.vehicle == b.vehicle
        if identical:
            assert fresh.read_bytes() == (DATASETS / name).read_bytes()


def test_inspect_cli(capsys, tmp_path):
    assert main(["inspect", str(DATASETS / "nexus_run.mcap")]) == 0
    out = capsys.readouterr().out
    assert "/mocap/pose" in out and "120.0" in out and "mecanum_jax.vehicle" in out and "none found" in out
    assert main(["inspect", "--json", str(DATASETS / "nexus_paper_scenarios.mcap")]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["topics"]["/wheel_torques"]["count"] > 1000
    bad = tmp_path / "x.mcap"
    bad.write_text("not a log")
    assert main(["inspect", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "not an MCAP file" in err and len(err.strip().splitlines()) == 1


def test_simulate_cli_writes_mcap(tmp_path, capsys):
    out = tmp_path / "run.mcap"
    assert main(["simulate", "--scenario", "left", "--rho1", "0.1", "--out", str(out), "--noise", "realistic"]) == 0
    run = mj.load_run(out)
    assert run.truth["rho1"] == 0.1 and len(run.pose) > 200 and run.sim_pose is not None
    assert oct(os.stat(out).st_mode & 0o777) != oct(0o600)
