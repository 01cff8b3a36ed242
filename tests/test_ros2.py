"""ROS 2 (CDR) logs: sensor_msgs/JointState with several joints and a separate command topic,
at different rates, imported on a chosen sample period with exact alignment values."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mcap_ros2", reason="mcap-ros2-support is a test dependency (pip install 'lwlspi[test]')")
from mcap_ros2.writer import Writer  # noqa: E402

from pipeline.data.dataset import DatasetError, read_dataset, write_dataset  # noqa: E402
from pipeline.data.mcap_io import import_mcap, read_messages  # noqa: E402

# The ros2msg definitions as `ros2 bag record -s mcap` stores them: the message, then each
# dependency after a line of '=' and "MSG: package/Type".
JOINT_STATE = """std_msgs/Header header

string[] name
float64[] position
float64[] velocity
float64[] effort
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
FLOAT64_MULTI_ARRAY = """std_msgs/MultiArrayLayout layout
float64[] data
================================================================================
MSG: std_msgs/MultiArrayLayout
MultiArrayDimension[] dim
uint32 data_offset
================================================================================
MSG: std_msgs/MultiArrayDimension
string label
uint32 size
uint32 stride
"""
FLOAT64 = "float64 data\n"
BOOL = "bool data\n"
INT32 = "int32 data\n"

MS = 1_000_000
T0 = 1_700_000_000 * 1_000_000_000  # a realistic epoch start (ns)


def write_robot_log(path, *, n_joint=100, n_cmd=25, latency_ns=0, gap_after=None, done_at=(),
                    episodes=None, rotate_joints=False):
    """JointState (3 joints) every 10 ms, a 2-D command every 40 ms, a cost every 10 ms.

    Joint message k (time T0 + 10 k ms): position = (k, 2k, 3k), velocity = (k/4, 0, -k/4).
    Command m (time T0 + 40 m ms): data = (m, -m). Cost k: data = k / 2.
    The header stamp is the true time; the log time is `latency_ns` later. With gap_after = K
    the messages after the K-th joint message are shifted by 1 s (a pause between episodes).
    With rotate_joints, message k lists its joints (name, position, velocity alike) rotated by
    k mod 3 places, as a driver that publishes them in no fixed order would.
    """
    with open(path, "wb") as stream:
        w = Writer(stream)
        js = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE)
        cmd = w.register_msgdef("std_msgs/msg/Float64MultiArray", FLOAT64_MULTI_ARRAY)
        f64 = w.register_msgdef("std_msgs/msg/Float64", FLOAT64)
        flag = w.register_msgdef("std_msgs/msg/Bool", BOOL)
        i32 = w.register_msgdef("std_msgs/msg/Int32", INT32)

        def shift(t_ms):
            return 1000 * MS if gap_after is not None and t_ms > gap_after * 10 else 0

        rows = []
        for k in range(n_joint):
            t = T0 + k * 10 * MS + shift(10 * k)
            msg = {"header": {"stamp": {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000},
                              "frame_id": "base"},
                   "name": ["shoulder", "elbow", "wrist"], "position": [k, 2.0 * k, 3.0 * k],
                   "velocity": [k / 4, 0.0, -k / 4], "effort": []}
            if rotate_joints:
                r = k % 3
                for f in ("name", "position", "velocity"):
                    msg[f] = msg[f][r:] + msg[f][:r]
            rows.append((t, "/joint_states", js, msg))
            rows.append((t, "/task/cost", f64, {"data": k / 2}))
            rows.append((t, "/done", flag, {"data": k in done_at}))
            if episodes is not None:
                rows.append((t, "/episode", i32, {"data": int(episodes[k])}))
        for m in range(n_cmd):
            t = T0 + m * 40 * MS + shift(40 * m)
            rows.append((t, "/arm/command", cmd, {"layout": {"dim": [], "data_offset": 0},
                                                  "data": [float(m), -float(m)]}))
        for seq, (t, topic, schema, msg) in enumerate(sorted(rows, key=lambda r: r[0])):
            w.write_message(topic, schema, msg, log_time=t + latency_ns, publish_time=t, sequence=seq)
        w.finish()
    return path


OBS = ["/joint_states:position[0:2]", "/joint_states:velocity[0]"]
LEGACY_OFF = {"episode_field": None, "time_field": None, "terminated_field": None}


def test_messages_decode_through_mcap_ros2(tmp_path):
    path = write_robot_log(tmp_path / "log.mcap", n_joint=3, n_cmd=1)
    msgs = read_messages(path, topics=["/joint_states"])["/joint_states"]
    assert [list(m.position) for _, m in msgs] == [[0, 0, 0], [1, 2, 3], [2, 4, 6]]
    assert list(msgs[0][1].name) == ["shoulder", "elbow", "wrist"]


def test_zero_order_hold_on_a_grid(tmp_path):
    path = write_robot_log(tmp_path / "log.mcap")
    tr = import_mcap(path, observation=OBS, action="/arm/command:data", cost="/task/cost:data",
                     sample_period=0.02, **LEGACY_OFF)
    # the grid t_k = 20 k ms over joint messages 0..99: 50 readings, 49 transitions
    k = np.arange(49)
    np.testing.assert_array_equal(tr.observation, np.c_[2 * k, 4 * k, 2 * k / 4])
    np.testing.assert_array_equal(tr.next_observation, np.c_[2 * k + 2, 4 * k + 4, (2 * k + 2) / 4])
    m = (20 * k) // 40  # the command held at 20 k ms
    np.testing.assert_array_equal(tr.action, np.c_[m, -m].astype(float))
    np.testing.assert_array_equal(tr.cost, k)  # cost message 2k holds 2k / 2
    np.testing.assert_array_equal(tr.time, k * 0.02)
    np.testing.assert_array_equal(tr.step, k)
    assert (tr.episode == 0).all() and tr.truncated.tolist() == [False] * 48 + [True]
    assert not tr.terminated.any() and tr.state.shape == (49, 0)


def test_joints_selected_by_name_whatever_order_each_message_lists_them(tmp_path):
    """sensor_msgs/JointState's name and position are parallel arrays in any order: position[0:2]
    reads whichever joints come first; position[name=elbow,shoulder] reads those two joints."""
    path = write_robot_log(tmp_path / "log.mcap", rotate_joints=True)
    by_name = import_mcap(path, observation=["/joint_states:position[name=elbow,shoulder]",
                                             "/joint_states:velocity[name=wrist]"],
                          action="/arm/command:data", cost="/task/cost:data", sample_period=0.02, **LEGACY_OFF)
    k = 2 * np.arange(49)  # the grid t = 20 ms x step reads joint message 2 x step
    np.testing.assert_array_equal(by_name.observation, np.c_[2.0 * k, k, -k / 4])
    by_place = import_mcap(path, observation="/joint_states:position[0:2]", action="/arm/command:data",
                           cost="/task/cost:data", sample_period=0.02, **LEGACY_OFF)
    assert not np.array_equal(by_place.observation, by_name.observation[:, [1, 0]])
    with pytest.raises(DatasetError, match=r"no name 'knee' there; the names there are shoulder, elbow, wrist"):
        import_mcap(path, observation="/joint_states:position[name=knee]", action="/arm/command:data",
                    cost="/task/cost:data", sample_period=0.02, **LEGACY_OFF)


def test_linear_alignment_between_messages(tmp_path):
    path = write_robot_log(tmp_path / "log.mcap")
    tr = import_mcap(path, observation=OBS, action="/arm/command:data", cost="/task/cost:data",
                     sample_period=0.005, alignment="linear", **LEGACY_OFF)
    # grid 5 k ms; the command ends at 960 ms (message 24), no extrapolation past it
    k = np.arange(192)
    t_ms = 5.0 * k
    np.testing.assert_array_equal(tr.observation, np.c_[t_ms / 10, 2 * t_ms / 10, t_ms / 40])
    np.testing.assert_array_equal(tr.action, np.c_[t_ms / 40, -t_ms / 40])
    np.testing.assert_array_equal(tr.cost, t_ms / 20)
    # a per-source alignment: zoh for the command only
    tr2 = import_mcap(path, observation=OBS, cost="/task/cost:data", sample_period=0.005,
                      alignment="linear", action={"topic": "/arm/command", "field": "data",
                                                  "alignment": "zoh"}, **LEGACY_OFF)
    held = np.floor(5.0 * np.arange(len(tr2)) / 40)
    np.testing.assert_array_equal(tr2.action, np.c_[held, -held])
    assert len(tr2) == 99 * 2  # the zoh command holds to the clock's last message (990 ms)


def test_header_stamps_and_offsets(tmp_path):
    # every message is logged 3 ms after its stamp: log times shift the grid, stamps do not
    path = write_robot_log(tmp_path / "log.mcap", latency_ns=3 * MS)
    tr = import_mcap(
        path, sample_period=0.02, timestamp="header.stamp", **LEGACY_OFF,
        observation=[{"topic": "/joint_states", "fields": ["position[0:2]", "velocity[0]"]}],
        action={"topic": "/arm/command", "field": "data", "timestamp": "publish"},
        cost={"topic": "/task/cost", "field": "data", "timestamp": "publish"})
    k = np.arange(49)
    np.testing.assert_array_equal(tr.observation[:, 0], 2 * k)
    np.testing.assert_array_equal(tr.action[:, 0], (20 * k) // 40)
    # a global header.stamp on a topic without a header names the fix
    with pytest.raises(DatasetError, match=r"'/task/cost' \(std_msgs/msg/Float64\).*no field 'header'.*timestamp: log"):
        import_mcap(path, observation=OBS, action="/arm/command:data", cost="/task/cost:data",
                    sample_period=0.02, timestamp="header.stamp", **LEGACY_OFF)
    # an offset reads a source later: the command 40 ms ahead of the reading
    ahead = import_mcap(path, observation=OBS, sample_period=0.02, cost="/task/cost:data",
                        action={"topic": "/arm/command", "field": "data", "offset": 0.04},
                        **LEGACY_OFF)
    # (the last command, m = 24 at 960 ms, is held to the end)
    np.testing.assert_array_equal(ahead.action[:, 0],
                                  np.minimum((20 * np.arange(len(ahead)) + 40) // 40, 24))


def test_episodes_from_gaps_topics_and_flags(tmp_path):
    gap = write_robot_log(tmp_path / "gap.mcap", gap_after=49)
    tr = import_mcap(gap, observation=OBS, action="/arm/command:data", cost="/task/cost:data",
                     sample_period=0.02, **LEGACY_OFF)
    assert np.unique(tr.episode).tolist() == [0, 1]
    assert tr.time[tr.episode == 1][0] == 0.0 and np.flatnonzero(tr.truncated).size == 2
    # an episode counter topic: a new episode where the value changes
    labels = np.repeat([0, 1, 2, 3], 25)
    counted = write_robot_log(tmp_path / "ep.mcap", episodes=labels)
    tr = import_mcap(counted, observation=OBS, action="/arm/command:data", cost="/task/cost:data",
                     sample_period=0.02, episode="/episode:data", **LEGACY_OFF)
    assert np.unique(tr.episode).tolist() == [0, 1, 2, 3]
    # each message on a topic starting an episode: here every joint message is a mark
    with pytest.raises(DatasetError, match="no transition"):
        import_mcap(counted, observation=OBS, action="/arm/command:data", cost="/task/cost:data",
                    sample_period=0.02, episode="/episode", **LEGACY_OFF)
    # a terminal flag: transition 20 -> 21 (joint messages 40 -> 42) ends in the terminal state
    done = write_robot_log(tmp_path / "done.mcap", done_at=(42,))
    tr = import_mcap(done, observation=OBS, action="/arm/command:data", cost="/task/cost:data",
                     sample_period=0.02, terminated="/done:data", **LEGACY_OFF)
    assert np.flatnonzero(tr.terminated).tolist() == [20]
    assert tr.episode[20] == 0 and tr.episode[21] == 1 and not tr.truncated[20]
    assert tr.observation[21, 0] == 44  # the row that starts in the terminal state (42) is dropped


def test_missing_topics_and_fields_name_what_exists(tmp_path):
    path = write_robot_log(tmp_path / "log.mcap", n_joint=5, n_cmd=2)
    with pytest.raises(DatasetError, match=r"no topic '/joint_state'.*/joint_states \(sensor_msgs/msg/JointState, cdr\)"):
        import_mcap(path, observation="/joint_state:position", action="/arm/command:data",
                    cost="/task/cost:data")
    with pytest.raises(DatasetError, match=r"no field 'positions'.*header, name, position, velocity, effort"):
        import_mcap(path, observation="/joint_states:positions", action="/arm/command:data",
                    cost="/task/cost:data")
    with pytest.raises(DatasetError, match=r"index \[5\] is out of range: the sequence there has 3"):
        import_mcap(path, observation="/joint_states:position[5]", action="/arm/command:data",
                    cost="/task/cost:data")
    with pytest.raises(DatasetError, match=r"unknown MCAP import key\(s\) \['observation_topics'\]"):
        import_mcap(path, observation_topics="/joint_states")


def test_a_ros2_log_becomes_a_dataset(tmp_path):
    path = write_robot_log(tmp_path / "log.mcap")
    tr = import_mcap(path, observation=OBS, action="/arm/command:data", cost="/task/cost:data",
                     sample_period=0.02, **LEGACY_OFF)
    ds = read_dataset(write_dataset(tmp_path / "log.parquet", tr, {
        "sample_period": 0.02, "action_bounds": {"low": [0, -24], "high": [24, 0]}}))
    assert ds.arrays()[0].shape == (49, 3) and ds.n_act == 2


def test_without_the_decoder_package_the_error_says_what_to_install(tmp_path, monkeypatch):
    import sys

    path = write_robot_log(tmp_path / "log.mcap", n_joint=3, n_cmd=1)
    monkeypatch.setitem(sys.modules, "mcap_ros2.decoder", None)  # as if not installed
    with pytest.raises(DatasetError, match=r"CDR.*pip install 'lwlspi\[ros2\]'"):
        import_mcap(path, observation=OBS, action="/arm/command:data", cost="/task/cost:data")
