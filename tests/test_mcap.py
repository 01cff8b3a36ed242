"""MCAP export and import: lossless round trips, valid schemas, and logs turned into transitions."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from pipeline.data.dataset import read_dataset, write_dataset
from pipeline.data.mcap_io import (
    export_dataset,
    export_rollout,
    import_mcap,
    read_mcap_metadata,
    read_messages,
    read_schemas,
    rollout_to_transitions,
    write_mcap,
)
from pipeline.data.noise import add_noise
from sims.transitions import Rollout, Transitions

SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "samples" / "pendulum_rollout.mcap"
LEARNER = ("episode", "step", "time", "observation", "action", "cost", "next_observation",
           "terminated", "truncated")
DT = 0.025


def _pendulum_like_rollout(n=3, T=60, seed=0) -> Rollout:
    """A damped pendulum (q = 0 up) under random torques, Euler steps: a Rollout by hand."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n, T + 1, 2))
    x[:, 0, 0] = np.linspace(-np.pi, np.pi, n)
    u = rng.uniform(-5, 5, size=(n, T, 1))
    for t in range(T):
        q, qd = x[:, t, 0], x[:, t, 1]
        x[:, t + 1, 0] = q + DT * qd
        x[:, t + 1, 1] = qd + DT * (9.81 * np.sin(q) - 0.01 * qd + u[:, t, 0])
    cost = -np.cos(x[:, :-1, 0]) + 7.5e-4 * u[..., 0] ** 2
    return Rollout(state=x, observation=x.copy(), action=u, cost=cost, dt=DT)


def _validate_every_message(path):
    schemas = read_schemas(path)
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        for schema in summary.schemas.values():
            assert schema.encoding == "jsonschema"
        for channel in summary.channels.values():
            assert channel.message_encoding == "json"
    for topic, messages in read_messages(path).items():
        validator_cls = jsonschema.validators.validator_for(schemas[topic])
        validator_cls.check_schema(schemas[topic])
        validator = validator_cls(schemas[topic])
        for _, message in messages:
            validator.validate(message)
    return schemas


def _assert_same(a: Transitions, b: Transitions, names=LEARNER):
    for name in names:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.shape == y.shape, name
        assert x.tobytes() == y.astype(x.dtype).tobytes(), name


def test_rollout_round_trip_is_lossless(tmp_path):
    run = _pendulum_like_rollout()
    path = export_rollout(tmp_path / "run.mcap", run, system_name="pendulum")
    _assert_same(rollout_to_transitions(run), import_mcap(path))
    joints = read_messages(path, topics=["/joint_state"])["/joint_state"]
    position = np.array([m["joints"][0]["position"] for _, m in joints]).reshape(3, -1)
    velocity = np.array([m["joints"][0]["velocity"] for _, m in joints]).reshape(3, -1)
    np.testing.assert_array_equal(position, run.state[..., 0])
    np.testing.assert_array_equal(velocity, run.state[..., 1])
    meta = read_mcap_metadata(path)
    assert meta["system"] == "pendulum" and meta["dt"] == DT


def test_every_message_matches_its_schema(tmp_path):
    path = export_rollout(tmp_path / "run.mcap", _pendulum_like_rollout(), system_name="pendulum")
    schemas = _validate_every_message(path)
    assert schemas["/joint_state"]["title"] == "foxglove.JointStates"
    assert schemas["/tf"]["title"] == "foxglove.FrameTransform"
    assert {schemas[t]["title"] for t in ("/observation", "/command", "/cost")} == {
        "lwlspi.Observation", "lwlspi.Command", "lwlspi.Cost"}


def test_frame_transform_is_a_unit_quaternion_about_the_hinge(tmp_path):
    run = _pendulum_like_rollout(n=1)
    path = export_rollout(tmp_path / "run.mcap", run, system_name="pendulum")
    tf = [m for _, m in read_messages(path)["/tf"] if m["child_frame_id"] == "pendulum_link"]
    rot = np.array([[m["rotation"][k] for k in "xyzw"] for m in tf])
    np.testing.assert_allclose(np.linalg.norm(rot, axis=1), 1.0)
    angle = 2 * np.arctan2(rot[:, 1], rot[:, 3])  # rotation about y by q
    q = run.state[0, :, 0]
    np.testing.assert_allclose(np.cos(angle), np.cos(q), atol=1e-12)
    np.testing.assert_allclose(np.sin(angle), np.sin(q), atol=1e-12)


def test_noisy_dataset_round_trip(tmp_path):
    clean = rollout_to_transitions(_pendulum_like_rollout(n=2))
    noisy = add_noise(clean, 0.1, np.random.default_rng(0))
    src = write_dataset(tmp_path / "d.parquet", noisy,
                        {"system": {"name": "pendulum", "params": {"l": 1.0}}, "sample_period": DT,
                         "action_bounds": {"low": [-5], "high": [5]}})
    path = export_dataset(src, tmp_path / "d.mcap")
    _assert_same(read_dataset(src).transitions(), import_mcap(path))
    _validate_every_message(path)
    assert read_mcap_metadata(path)["metadata"]["format"] == "lwlspi-transitions"


def test_same_input_gives_identical_bytes(tmp_path):
    run = _pendulum_like_rollout()
    a = export_rollout(tmp_path / "a.mcap", run, system_name="pendulum")
    b = export_rollout(tmp_path / "b.mcap", run, system_name="pendulum")
    assert a.read_bytes() == b.read_bytes()


def test_export_rejects_a_broken_reading_sequence(tmp_path):
    t = rollout_to_transitions(_pendulum_like_rollout(n=1))
    y_next = t.next_observation.copy()
    y_next[5] += 1.0
    with pytest.raises(ValueError, match=r"next_observation\[5\]"):
        write_mcap(tmp_path / "x.mcap", t.replace(next_observation=y_next), system_name="toy", dt=DT)
    assert not (tmp_path / "x.mcap").exists()


def _json_log(path, messages):
    """An MCAP file of JSON messages, (topic, log time in ns, message) in the order given (each
    topic's channel registered at its first message)."""
    with open(path, "wb") as stream:
        w = Writer(stream)
        w.start()
        sid = w.register_schema("robot", "jsonschema", b'{"type": "object"}')
        chans = {}
        for seq, (topic, t, msg) in enumerate(messages):
            if topic not in chans:
                chans[topic] = w.register_channel(topic, "json", sid)
            w.add_message(chans[topic], log_time=t, publish_time=t, sequence=seq, data=json.dumps(msg).encode())
        w.finish()
    return path


def _robot_log(path, readings, commands, costs):
    """A log as a robot would record it: own topics and field names, no episode field."""
    rows = ([("/arm/joints", t, {"data": {"pos": list(v)}}) for t, v in readings]
            + [("/arm/effort", t, {"effort": v}) for t, v in commands]
            + [("/task/cost", t, {"c": v}) for t, v in costs])
    return _json_log(path, sorted(rows, key=lambda r: r[1]))


def test_import_a_robot_log(tmp_path):
    ms = 1_000_000
    # episode 0: readings every 10 ms from t = 0; episode 1 starts 2 s later
    t_read = [k * 10 * ms for k in range(6)] + [2000 * ms + k * 10 * ms for k in range(4)]
    y = [(float(k), float(-k)) for k in range(len(t_read))]
    # the controller answers each reading 2 ms later; the cost is logged with the reading
    commands = [(t + 2 * ms, 100.0 + k) for k, t in enumerate(t_read)]
    del commands[3]  # a dropped command: the previous one is held
    costs = [(t, 0.5 * k) for k, t in enumerate(t_read)]
    path = _robot_log(tmp_path / "robot.mcap", list(zip(t_read, y, strict=True)), commands, costs)
    tr = import_mcap(path, observation_topic="/arm/joints", action_topic="/arm/effort",
                     cost_topic="/task/cost", observation_field="data.pos", action_field="effort",
                     cost_field="c")
    np.testing.assert_array_equal(tr.episode, [0] * 5 + [1] * 3)
    np.testing.assert_array_equal(tr.step, [0, 1, 2, 3, 4, 0, 1, 2])
    np.testing.assert_allclose(tr.time, [0, 0.01, 0.02, 0.03, 0.04, 0, 0.01, 0.02])
    np.testing.assert_array_equal(tr.observation[:, 0], [0, 1, 2, 3, 4, 6, 7, 8])
    np.testing.assert_array_equal(tr.next_observation[:, 0], [1, 2, 3, 4, 5, 7, 8, 9])
    np.testing.assert_array_equal(tr.action[:, 0], [100, 101, 102, 102, 104, 106, 107, 108])
    np.testing.assert_array_equal(tr.cost, 0.5 * np.array([0, 1, 2, 3, 4, 6, 7, 8]))
    np.testing.assert_array_equal(np.flatnonzero(tr.truncated), [4, 7])
    assert not tr.terminated.any() and tr.state.shape == (8, 0)
    # the imported log is a dataset
    ds = read_dataset(write_dataset(tmp_path / "robot.parquet", tr,
                                    {"sample_period": 0.01, "action_bounds": {"low": [0], "high": [200]}}))
    assert ds.arrays()[0].shape == (8, 2)


def test_import_names_a_missing_topic_or_field(tmp_path):
    path = export_rollout(tmp_path / "run.mcap", _pendulum_like_rollout(n=1), system_name="pendulum")
    with pytest.raises(ValueError, match="'/reward'"):
        import_mcap(path, cost_topic="/reward")
    with pytest.raises(ValueError, match="no field 'reward'"):
        import_mcap(path, cost_field="reward")


def test_committed_sample_opens_and_validates():
    assert SAMPLE.is_file(), "regenerate: python -m pipeline.data.mcap_io --sample " + str(SAMPLE)
    assert SAMPLE.stat().st_size < 400_000
    _validate_every_message(SAMPLE)
    tr = import_mcap(SAMPLE)
    assert len(tr) == 3 * 400 and read_mcap_metadata(SAMPLE)["system"] == "pendulum"


# ---------------------------------------------------------------------------------------------
# Several fields and topics, field paths, our own /joint_state read back, damaged files
# ---------------------------------------------------------------------------------------------


def test_field_paths():
    from pipeline.data.mcap_io import _PathError, _resolve, parse_field

    msg = {"joints": [{"position": 1.0, "velocity": 2.0}, {"position": 3.0, "velocity": 4.0}],
           "position": [0.0, 1.0, 2.0, 3.0], "velocity": [5.0, 6.0]}
    assert _resolve(msg, parse_field("joints.0.position")) == 1.0
    assert _resolve(msg, parse_field("joints[1].velocity")) == 4.0
    assert _resolve(msg, parse_field("joints.position")) == [1.0, 3.0]
    assert _resolve(msg, parse_field("position[0:3]")) == [0.0, 1.0, 2.0]
    assert _resolve(msg, parse_field("position[::2]")) == [0.0, 2.0]
    assert _resolve(msg, parse_field("position[-1]")) == 3.0
    assert _resolve(msg, parse_field("velocity[1]")) == 6.0
    named = {"joints": [{"name": "hip", "position": 1.0}, {"name": "knee", "position": 3.0}],
             "name": ["a", "b", "c"], "position": [0.0, 1.0, 2.0]}
    assert _resolve(named, parse_field("joints[name=knee].position")) == 3.0
    assert _resolve(named, parse_field("joints[name=knee,hip].position")) == [3.0, 1.0]
    assert _resolve(named, parse_field("position[name=c]")) == 2.0
    assert _resolve(named, parse_field("position[ name = c, a ]")) == [2.0, 0.0]
    with pytest.raises(_PathError, match="no name 'd' there; the names there are a, b, c"):
        _resolve(named, parse_field("position[name=d]"))
    with pytest.raises(_PathError, match="no field 'label' there"):
        _resolve(named, parse_field("position[label=a]"))
    for bad in ("position[", "a..b", "", "[]", ".a", "position[name=]", "position[name=a,]"):
        with pytest.raises(ValueError):
            parse_field(bad)
    with pytest.raises(ValueError, match=r"slice step 0 in field path 'position\[0:2:0\]'.*non-zero"):
        parse_field("position[0:2:0]")  # was Python's own ValueError when a message was read


def test_a_zero_slice_step_is_an_import_error_before_the_file_is_read(tmp_path):
    from pipeline.data.mcap_io import McapImportError

    with pytest.raises(McapImportError, match="slice step 0 in field path.*fix: give a slice") as info:
        import_mcap(tmp_path / "not-read.mcap", observation="/js:position[0:2:0]")
    assert str(info.value).count("fix:") == 1


def test_observation_from_several_fields_of_a_json_log(tmp_path):
    ms = 1_000_000
    t_read = [k * 10 * ms for k in range(6)]
    path = _json_log(tmp_path / "robot.mcap", [m for k, t in enumerate(t_read) for m in (
        ("/arm/joints", t, {"joints": [{"position": k, "velocity": -k}, {"position": 10 + k, "velocity": 0.5}]}),
        ("/arm/effort", t, {"effort": [k, 2 * k, 3 * k]}),
        ("/task/cost", t, {"c": k, "penalty": 0.25}))])
    tr = import_mcap(path, observation=["/arm/joints:joints.0.position", "/arm/joints:joints[1].position",
                                        "/arm/joints:joints.velocity"],
                     action="/arm/effort:effort[1:3]", cost=["/task/cost:c", "/task/cost:penalty"])
    k = np.arange(5.0)
    np.testing.assert_array_equal(tr.observation, np.c_[k, 10 + k, -k, np.full(5, 0.5)])
    np.testing.assert_array_equal(tr.action, np.c_[2 * k, 3 * k])
    np.testing.assert_array_equal(tr.cost, k + 0.25)  # the sum of the cost sources


@pytest.mark.parametrize("sample_period", [None, DT])
def test_own_joint_state_reads_back_as_observations(tmp_path, sample_period):
    run = _pendulum_like_rollout()
    path = export_rollout(tmp_path / "run.mcap", run, system_name="pendulum")
    tr = import_mcap(path, observation={"topic": "/joint_state",
                                        "fields": ["joints.0.position", "joints.0.velocity"]},
                     sample_period=sample_period)
    ref = rollout_to_transitions(run)
    for name in ("observation", "action", "cost", "next_observation", "episode", "step", "terminated",
                 "truncated"):
        np.testing.assert_array_equal(getattr(tr, name), getattr(ref, name
                                      if name not in ("observation", "next_observation") else
                                      name.replace("observation", "state")), err_msg=name)
    np.testing.assert_allclose(tr.time, ref.time, rtol=0, atol=1e-9)
    if sample_period is not None:  # the grid's time is step * sample_period, as written
        np.testing.assert_array_equal(tr.time, ref.time)


def test_damaged_files_give_a_dataset_error(tmp_path):
    from pipeline.data.dataset import DatasetError

    path = export_rollout(tmp_path / "run.mcap", _pendulum_like_rollout(), system_name="pendulum")
    data = path.read_bytes()
    cases = {"half.mcap": data[: len(data) // 2], "cut.mcap": data[:-40], "empty.mcap": b"",
             "text.mcap": b"episode,step\n0,0\n" * 20, "magic.mcap": data[:8] + b"\x00" * 64}
    for name, content in cases.items():
        bad = tmp_path / name
        bad.write_bytes(content)
        for call in (import_mcap, read_mcap_metadata):
            with pytest.raises(DatasetError) as info:
                call(bad)
            text = str(info.value)
            assert str(bad) in text and "fix:" in text, (name, text)
            assert "not an MCAP file" in text or "mcap recover" in text, (name, text)
    with pytest.raises(DatasetError, match="no such MCAP file"):
        import_mcap(tmp_path / "missing.mcap")


def test_other_message_encodings_are_named(tmp_path):
    from pipeline.data.dataset import DatasetError

    path = tmp_path / "proto.mcap"
    with open(path, "wb") as stream:
        w = Writer(stream)
        w.start()
        sid = w.register_schema("pkg.Joints", "protobuf", b"\x00")
        ch = w.register_channel("/joints", "protobuf", sid)
        w.add_message(ch, log_time=0, publish_time=0, data=b"\x00", sequence=0)
        w.finish()
    with pytest.raises(DatasetError, match=r"'/joints' has message encoding 'protobuf'.*out of scope"):
        import_mcap(path, observation="/joints:position", action="/joints:u", cost="/joints:c")


# ---------------------------------------------------------------------------------------------
# Input errors: the command line, bad values in a log, repeated clock times, the sample file
# ---------------------------------------------------------------------------------------------

ROOT = Path(__file__).resolve().parents[1]


def _mcap_cli(args, cwd):
    import os
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "pipeline.data.mcap_io", *map(str, args)], cwd=cwd,
                          env=env, capture_output=True, text=True)


def _one_error_line(result, *parts):
    """Exit 2, one stderr line `error: ...; fix: ...` holding every part, no traceback."""
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1, result.stderr
    assert "Traceback" not in result.stderr and "; fix: " in result.stderr, result.stderr
    for part in parts:
        assert part in result.stderr, (part, result.stderr)


def test_command_line_input_errors_are_one_line_and_write_nothing(tmp_path):
    """A missing dataset was a DatasetError traceback (exit 1), a dataset that export refuses a
    ValueError traceback: both are now `error: ...` and exit 2, with no MCAP file written."""
    out = tmp_path / "x.mcap"
    _one_error_line(_mcap_cli(["--dataset", tmp_path / "missing.parquet", "--out", out], tmp_path),
                    f"{tmp_path / 'missing.parquet'}: no such dataset file")
    t = rollout_to_transitions(_pendulum_like_rollout(n=1))
    y_next = t.next_observation.copy()
    y_next[5] += 1.0  # a dataset may hold it (a dropped log row), MCAP export cannot
    broken = write_dataset(tmp_path / "broken.parquet", t.replace(next_observation=y_next),
                           {"sample_period": DT, "action_bounds": {"low": [-5], "high": [5]}})
    _one_error_line(_mcap_cli(["--dataset", broken, "--out", out], tmp_path),
                    f"{broken}: episode 0: next_observation[5] differs from observation[6]", "split the episode")
    (tmp_path / "folder.mcap").mkdir()
    good = write_dataset(tmp_path / "good.parquet", t, {"sample_period": DT,
                                                         "action_bounds": {"low": [-5], "high": [5]}})
    _one_error_line(_mcap_cli(["--dataset", good, "--out", tmp_path / "folder.mcap"], tmp_path),
                    "folder.mcap: cannot write the MCAP file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.parquet", "folder.mcap", "good.parquet"]
    assert list((tmp_path / "folder.mcap").iterdir()) == []
    ok = _mcap_cli(["--dataset", good, "--out", out], tmp_path)
    assert ok.returncode == 0 and ok.stdout.strip() == str(out) and out.is_file(), ok.stderr


def test_export_of_a_broken_dataset_names_the_file(tmp_path):
    from pipeline.data.dataset import DatasetError

    t = rollout_to_transitions(_pendulum_like_rollout(n=2))
    y_next = t.next_observation.copy()
    y_next[70] += 1.0  # row 10 of episode 1
    src = write_dataset(tmp_path / "d.parquet", t.replace(next_observation=y_next),
                        {"sample_period": DT, "action_bounds": {"low": [-5], "high": [5]}})
    with pytest.raises(DatasetError, match=r"d\.parquet: episode 1: next_observation\[10\] differs"):
        export_dataset(src, tmp_path / "d.mcap")
    assert not (tmp_path / "d.mcap").exists()


@pytest.mark.parametrize("bad, what", [(float("nan"), "NaN or inf"), (None, "NaN or inf (or null)"),
                                       (float("inf"), "NaN or inf"), (1e200, "beyond +-1e+150")])
def test_a_bad_value_in_a_log_names_the_file_topic_field_and_time(tmp_path, bad, what):
    """A NaN in a message reached write_dataset, whose error named a row of a file the user never
    wrote: the import now names the log, the topic, the field and the first message's log time."""
    ms = 1_000_000
    t_read = [1000 * ms + k * 10 * ms for k in range(8)]
    y = [(float(k), float(-k)) for k in range(8)]
    y[3] = (bad, 0.0)
    y[6] = (0.0, bad)  # a second bad message: counted, the first one named
    path = _robot_log(tmp_path / "robot.mcap", list(zip(t_read, y, strict=True)),
                      [(t, 1.0) for t in t_read], [(t, 0.5) for t in t_read])
    from pipeline.data.mcap_io import McapImportError

    with pytest.raises(McapImportError) as info:
        import_mcap(path, observation="/arm/joints:data.pos", action="/arm/effort:effort", cost="/task/cost:c")
    text = str(info.value)
    for part in (str(path), "field 'data.pos' of topic '/arm/joints'", what, "in 2 of its 8 messages",
                 "the first at log time 1.030000000 s", "fix: clean or drop those messages in the log"):
        assert part in text, (part, text)
    assert "write_dataset" not in text and "row" not in text


def _repeated_time_log(tmp_path):
    """Readings 0..5 at 0, 10, 20, 20, 40, 50 ms: reading 3 was logged at reading 2's time.
    Each reading's command (100 + k, 2 ms later) and cost (k / 2) carry the reading's index."""
    ms = 1_000_000
    t_read = [0, 10 * ms, 20 * ms, 20 * ms, 40 * ms, 50 * ms]
    return _robot_log(tmp_path / "dup.mcap", [(t, (float(k), 0.0)) for k, t in enumerate(t_read)],
                      [(t + 2 * ms, 100.0 + k) for k, t in enumerate(t_read)],
                      [(t, 0.5 * k) for k, t in enumerate(t_read)])


KEYS = {"observation": "/arm/joints:data.pos", "action": "/arm/effort:effort", "cost": "/task/cost:c"}


def test_repeated_clock_times_drop_that_reading_with_a_warning(tmp_path):
    """A clock message at the time of the one before it has no time step of its own: it was
    silently kept with the next reading's window (reading 3 paired with reading 2's command and
    cost) or made a transition vanish. Now that reading and the transitions into and out of it
    are dropped, the episode is split there, and a DatasetWarning says so."""
    from pipeline.data.dataset import DatasetWarning

    path = _repeated_time_log(tmp_path)
    with pytest.warns(DatasetWarning) as caught:
        tr = import_mcap(path, **KEYS)
    assert len(caught) == 1
    text = str(caught[0].message)
    for part in (str(path), "1 of 6 messages on the clock topic '/arm/joints'", "same log time",
                 "the first at 0.020000000 s", "(2 transitions)", "episode split", "Fix: "):
        assert part in text, (part, text)
    np.testing.assert_array_equal(tr.observation[:, 0], [0, 1, 4])
    np.testing.assert_array_equal(tr.next_observation[:, 0], [1, 2, 5])
    np.testing.assert_array_equal(tr.action[:, 0], [100, 101, 104])  # each reading's own command
    np.testing.assert_array_equal(tr.cost, [0, 0.5, 2.0])
    np.testing.assert_array_equal(tr.episode, [0, 0, 1])
    np.testing.assert_array_equal(np.flatnonzero(tr.truncated), [1, 2])


def test_repeated_clock_times_on_a_grid_warn(tmp_path):
    from pipeline.data.dataset import DatasetWarning

    with pytest.warns(DatasetWarning, match=r"1 of 6 messages on the clock topic '/arm/joints'.*"
                                            r"the last message at a repeated time is the one read"):
        import_mcap(_repeated_time_log(tmp_path), sample_period=0.01, **KEYS)


def test_distinct_clock_times_give_no_warning(tmp_path):
    import warnings

    from pipeline.data.dataset import DatasetWarning

    run = _pendulum_like_rollout()
    path = export_rollout(tmp_path / "run.mcap", run, system_name="pendulum")
    with warnings.catch_warnings():
        warnings.simplefilter("error", DatasetWarning)
        import_mcap(path)
        import_mcap(path, sample_period=DT)


def test_the_committed_sample_is_what_the_documented_command_writes(tmp_path):
    """`python -m pipeline.data.mcap_io --sample OUT` must give the committed file byte for byte
    (the header names the writing module: a rename made it drift once)."""
    out = tmp_path / "sample.mcap"
    result = _mcap_cli(["--sample", out], tmp_path)
    assert result.returncode == 0, result.stderr
    assert out.read_bytes() == SAMPLE.read_bytes(), (
        "the committed sample is stale; regenerate it: python -m pipeline.data.mcap_io --sample " + str(SAMPLE))


# ---------------------------------------------------------------------------------------------
# The time column taken from a message field; the log's own episode ids
# ---------------------------------------------------------------------------------------------


def _clock_log(path, fields, labels=None, terminal_at=()):
    """Readings k = 0, 1, ... every 20 ms from 1 s on /s ({q: k} and `fields(k)`, plus
    {episode: labels[k]} if given), a command on /u and a cost on /c ({c, terminated}) 1 us
    after each reading."""
    ms = 1_000_000
    n = len(labels) if labels is not None else 50
    messages = []
    for k in range(n):
        t = 1000 * ms + k * 20 * ms
        reading = {"q": float(k), **fields(k)}
        if labels is not None:
            reading["episode"] = labels[k]
        messages += [("/s", t, reading), ("/u", t + 1000, {"u": float(k % 3)}),
                     ("/c", t + 1000, {"c": 0.5 * k, "terminated": k in terminal_at})]
    return _json_log(path, messages)


CLOCK = {"observation": "/s:q", "action": "/u:u", "cost": "/c:c"}


def test_a_time_field_that_is_not_seconds_is_refused_naming_both_spacings(tmp_path):
    """Readings 20 ms apart in log time whose own 'time' field is in ms since the epoch became
    the time column as they were: a sample period of 20 s, silently (and a wrong discount).
    The field is now checked against the clock's log times; a field in seconds still counts."""
    from pipeline.data.mcap_io import McapImportError

    path = _clock_log(tmp_path / "ms.mcap", lambda k: {"time": 1.7e12 + 20.0 * k})
    with pytest.raises(McapImportError) as info:
        import_mcap(path, **CLOCK)
    text = str(info.value)
    for part in (str(path), "field 'time' of the clock topic '/s'", "advances 20 s per message",
                 "log times advance 0.02 s", "a factor 1000 apart", "fix: ",
                 "data.mcap.time_field=null", "data.mcap.timestamp=header.stamp"):
        assert part in text, (part, text)
    assert "\n" not in text
    tr = import_mcap(path, time_field=None, **CLOCK)  # the time from the log times
    np.testing.assert_allclose(tr.time[:3], [0.0, 0.02, 0.04], rtol=0, atol=1e-12)
    seconds = _clock_log(tmp_path / "s.mcap", lambda k: {"time": 1.7e9 + 0.021 * k})
    np.testing.assert_array_equal(import_mcap(seconds, **CLOCK).time[:2], [1.7e9, 1.7e9 + 0.021])


def test_episode_ids_survive_an_export_and_import(tmp_path):
    """A dataset whose episodes are 100, 5, 7 came back from MCAP as 0, 1, 2: the held-out
    split, drawn by id, changed. Ids carried by the log are now kept."""
    t = rollout_to_transitions(_pendulum_like_rollout(n=3, T=10))
    t = t.replace(episode=np.repeat(np.array([100, 5, 7], np.int64), 10))
    src = write_dataset(tmp_path / "d.parquet", t, {"sample_period": DT,
                                                      "action_bounds": {"low": [-5], "high": [5]}})
    out = tmp_path / "d.mcap"
    result = _mcap_cli(["--dataset", src, "--out", out], tmp_path)
    assert result.returncode == 0, result.stderr
    for sample_period in (None, DT):
        back = import_mcap(out, sample_period=sample_period)
        np.testing.assert_array_equal(back.episode, t.episode)
    _assert_same(read_dataset(src).transitions(), import_mcap(out))


@pytest.mark.parametrize("ids", [[2**53 + 1, 2**53 + 3], [2**60, 2**60 + 1], [-(2**63), 0]])
def test_episode_ids_beyond_2_53_are_refused_at_export(tmp_path, ids):
    """Ids above 2**53 came back changed (2**53 + 1 -> 2**53; 2**60 -> 0, without a warning):
    the import reads numbers as float64. The export refuses them; 2**53 itself goes through."""
    from pipeline.data.mcap_io import McapExportError

    t = rollout_to_transitions(_pendulum_like_rollout(n=2, T=3))
    src = write_dataset(tmp_path / "d.parquet", t.replace(episode=np.repeat(np.array(ids, np.int64), 3)),
                        {"sample_period": DT, "action_bounds": {"low": [-5], "high": [5]}})
    with pytest.raises(McapExportError, match=rf"row 0: episode {ids[0]} is beyond \+-2\*\*53.*fix: renumber"):
        export_dataset(src, tmp_path / "d.mcap")
    assert not (tmp_path / "d.mcap").exists()
    edge = t.replace(episode=np.repeat(np.array([2**53, -(2**53)], np.int64), 3))
    np.testing.assert_array_equal(import_mcap(write_mcap(tmp_path / "e.mcap", edge, system_name="x", dt=DT)).episode,
                                  edge.episode)


def test_a_split_episode_keeps_its_id_for_the_first_part_only(tmp_path):
    """Ids 3 (readings 0-4) and 8 (5-7); transition 1 -> 2 is terminal, so the import splits
    episode 3: its first part keeps 3, the rest is numbered after the largest id, with a warning."""
    from pipeline.data.dataset import DatasetWarning

    path = _clock_log(tmp_path / "ids.mcap", lambda k: {}, labels=[3, 3, 3, 3, 3, 8, 8, 8],
                      terminal_at=(1,))
    with pytest.warns(DatasetWarning) as caught:
        tr = import_mcap(path, **CLOCK)
    assert len(caught) == 1
    text = str(caught[0].message)
    for part in (str(path), "1 of the 3 imported episodes", "field 'episode' of topic '/s'",
                 "numbered from 9 on", "at 1.040000000 s", "later part of episode 3"):
        assert part in text, (part, text)
    np.testing.assert_array_equal(tr.episode, [3, 3, 9, 9, 8, 8])
    np.testing.assert_array_equal(tr.step, [0, 1, 0, 1, 0, 1])
    np.testing.assert_array_equal(tr.observation[:, 0], [0, 1, 2, 3, 5, 6])
    assert tr.terminated.tolist() == [False, True, False, False, False, False]


def test_an_export_keeps_its_steps_and_end_flags_on_import(tmp_path):
    """The import counted steps from 0 and truncated each episode's last row: a cropped log's
    steps 3, 5, 7, 9 came back 0, 1, 2, 3, and an episode that was not cut came back truncated.
    A file of write_mcap now gives its own steps and truncated flags back."""
    from pipeline.data.dataset import dataset_from_arrays

    y = np.arange(9.0)
    t = dataset_from_arrays(np.r_[y[:4], y[4:8]], np.zeros(8), np.r_[y[1:5], y[5:9]], np.ones(8),
                            episode=np.repeat([0, 1], 4), step=[3, 5, 7, 9, 0, 1, 2, 3],
                            truncated=[False] * 8, dt=0.1)
    src = write_dataset(tmp_path / "crop.parquet", t, {"sample_period": 0.1,
                                                         "action_bounds": {"low": [-1], "high": [1]}})
    back = import_mcap(export_dataset(src, tmp_path / "crop.mcap"))
    assert back.step.tolist() == [3, 5, 7, 9, 0, 1, 2, 3] and not back.truncated.any()
    _assert_same(read_dataset(src).transitions(), back)


def test_a_foreign_logs_step_field_is_not_taken_for_the_steps(tmp_path):
    path = _clock_log(tmp_path / "steps.mcap", lambda k: {"step": 10 + 2 * k})
    tr = import_mcap(path, **CLOCK)
    assert tr.step.tolist() == list(range(49)) and tr.truncated.tolist() == [False] * 48 + [True]


def test_an_episode_the_import_splits_starts_its_time_at_zero(tmp_path):
    """After a terminal transition the next episode's step restarted at 0 but its time went on
    from the segment's start (0.06 s): time is the seconds since the episode's start."""
    path = _clock_log(tmp_path / "split.mcap", lambda k: {}, terminal_at=(2,))
    tr = import_mcap(path, **CLOCK)
    assert tr.episode[:5].tolist() == [0, 0, 0, 1, 1] and tr.step[:5].tolist() == [0, 1, 2, 0, 1]
    np.testing.assert_allclose(tr.time[:5], [0.0, 0.02, 0.04, 0.0, 0.02], rtol=0, atol=1e-12)


def test_episode_labels_that_are_not_integers_are_numbered_in_log_order(tmp_path):
    import warnings

    from pipeline.data.dataset import DatasetWarning

    path = _clock_log(tmp_path / "f.mcap", lambda k: {}, labels=[0.5] * 4 + [0.25] * 4)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DatasetWarning)
        tr = import_mcap(path, **CLOCK)
    np.testing.assert_array_equal(tr.episode, [0, 0, 0, 1, 1, 1])


# ---------------------------------------------------------------------------------------------
# task=from_dataset on an exported MCAP: the file's metadata (pipeline.stages.load)
# ---------------------------------------------------------------------------------------------


def _exported(tmp_path, n_act=1):
    """A dataset at 50 ms with a 100 ms control period, units and system params, exported."""
    from pipeline.data.dataset import dataset_from_arrays

    rng = np.random.default_rng(0)
    readings = np.cumsum(rng.normal(0, 0.1, (4, 31, 2)), axis=1)  # 4 episodes of 30 transitions
    y, y_next = readings[:, :-1].reshape(-1, 2), readings[:, 1:].reshape(-1, 2)
    u = rng.uniform(-1.5, 1.5, (120, n_act))
    tr = dataset_from_arrays(y, u, y_next, (y**2).sum(1), episode=np.repeat(np.arange(4), 30), dt=0.05)
    meta = {"system": {"name": "rig", "params": {"mass": 2.0}}, "sample_period": 0.05,
            "control_period": 0.1, "action_bounds": {"low": [-2.0] * n_act, "high": [2.0] * n_act},
            "units": {"observation": [{"name": "x", "unit": "m"}, {"name": "v", "unit": "m/s"}],
                      "action": [{"name": f"f{i}", "unit": "N"} for i in range(n_act)],
                      "cost": {"name": "j", "unit": "J"}}}
    src = write_dataset(tmp_path / f"src{n_act}.parquet", tr, meta)
    return read_dataset(src), export_dataset(src, tmp_path / f"src{n_act}.mcap")


def _load_stage(tmp_path, log, mcap=None, bounds=None):
    from pipeline.stages import DATASET, load

    out = tmp_path / f"entry{len(list(tmp_path.glob('entry*')))}"
    out.mkdir()
    load({"path": str(log), "suffix": ".mcap", "mcap": mcap or {}, "bounds": bounds}, {}, out)
    return read_dataset(out / DATASET)


def test_from_dataset_on_an_exported_mcap_keeps_its_sample_period_and_metadata(tmp_path):
    """The stage read meta["sample_period"], which the lwlspi record does not have (it has dt and
    the dataset's metadata): the period was the time column's median step (0.04999999999999999,
    or 1 s for one-step episodes), and the control period, units and system params were dropped."""
    src, log = _exported(tmp_path)
    ds = _load_stage(tmp_path, log)
    for key in ("sample_period", "control_period", "system", "action_bounds", "units"):
        assert ds.metadata[key] == src.metadata[key], key
    _assert_same(src.transitions(), ds.transitions())
    grid = _load_stage(tmp_path, log, mcap={"sample_period": 0.1})  # grid mode: the user's period
    assert grid.metadata["sample_period"] == 0.1 and grid.metadata["control_period"] == 0.1
    mine = _load_stage(tmp_path, log, bounds=([-1.5], [1.5]))       # model.u_min / u_max win
    assert mine.metadata["action_bounds"] == {"low": [-1.5], "high": [1.5]}


def test_importing_some_command_dimensions_takes_their_range_not_the_files_bounds(tmp_path):
    """/command:values[0] of a Q = 3 export failed: the file's 3 bounds went to write_dataset
    with a 1-wide command. Bounds that do not fit the import are not used: as for a log
    without bounds, the imported commands' range (model.u_min / u_max set them)."""
    src, log = _exported(tmp_path, n_act=3)
    full = _load_stage(tmp_path, log)
    assert full.metadata["action_bounds"] == {"low": [-2.0] * 3, "high": [2.0] * 3}
    one = _load_stage(tmp_path, log, mcap={"action": "/command:values[0]"})
    u = src.arrays()[1][:, 0]
    assert one.n_act == 1 and one.metadata["action_bounds"] == {"low": [u.min()], "high": [u.max()]}
    assert one.metadata["units"]["action"] == [{"name": "u0", "unit": ""}]  # not the file's 'f0'
    assert one.metadata["units"]["observation"] == src.metadata["units"]["observation"]
    given = _load_stage(tmp_path, log, mcap={"action": "/command:values[0]"}, bounds=([-2.0], [2.0]))
    assert given.metadata["action_bounds"] == {"low": [-2.0], "high": [2.0]}


def test_a_log_without_our_record_gets_its_period_from_the_time_column(tmp_path):
    from pipeline.data.mcap_io import import_metadata

    src, log = _exported(tmp_path)
    meta = import_metadata({}, import_mcap(log))
    assert meta["sample_period"] == pytest.approx(0.05, rel=1e-12) and meta["system"]["name"] == "recorded"
    u = src.arrays()[1]
    assert meta["action_bounds"] == {"low": u.min(0).tolist(), "high": u.max(0).tolist()}
    assert "units" not in meta and "control_period" not in meta


def test_a_log_of_one_transition_episodes_warns_that_its_period_is_assumed(tmp_path):
    """A cost at half the clock's rate drops every other transition: each episode is one
    transition, no time step is left, and sample_period became 1 s silently (the discount)."""
    from pipeline.data.dataset import DatasetWarning
    from pipeline.data.mcap_io import import_metadata

    ms = 1_000_000
    path = _json_log(tmp_path / "half.mcap", [  # readings at 10 Hz, a cost at every other one
        (topic, k * 100 * ms + at, msg) for k in range(20)
        for topic, msg, at in (("/s", {"q": float(k)}, 0), ("/u", {"u": 1.0}, ms), ("/c", {"c": 1.0}, 2 * ms))
        if topic != "/c" or k % 2 == 0])
    one = import_mcap(path, **CLOCK)
    assert len(one) == 10 and np.unique(one.episode).size == 10
    with pytest.warns(DatasetWarning, match="assumed sample_period = 1 s.*data.mcap.sample_period"):
        assert import_metadata({}, one)["sample_period"] == 1.0
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", DatasetWarning)
        tr = import_mcap(_clock_log(tmp_path / "all.mcap", lambda k: {}), **CLOCK)
        assert import_metadata({}, tr)["sample_period"] == pytest.approx(0.02)


@pytest.mark.parametrize("key, value, needle", [
    ("time_tolerance", -0.15, "time_tolerance must be a non-negative number of seconds, got -0.15"),
    ("time_tolerance", "abc", "time_tolerance must be a non-negative number of seconds, got 'abc'"),
    ("episode_gap", -1, "episode_gap must be a positive number of seconds, got -1"),
    ("episode_gap", 0, "episode_gap must be a positive number of seconds, got 0"),
    ("sample_period", True, "sample_period must be a positive number of seconds, got True"),
    ("sample_period", "abc", "sample_period must be a positive number of seconds, got 'abc'"),
])
def test_import_keys_are_checked_naming_the_key_and_the_fix(tmp_path, key, value, needle):
    """A negative tolerance paired other messages silently, a negative gap or a bool period
    (taken as 1 s) ended in a misleading 'no transition', and 'abc' gave float()'s message."""
    from pipeline.data.mcap_io import McapImportError

    path = _clock_log(tmp_path / "log.mcap", lambda k: {})
    with pytest.raises(McapImportError) as info:
        import_mcap(path, **CLOCK, **{key: value})
    text = str(info.value)
    assert f"data.mcap.{needle}; fix: set data.mcap.{key} to one" in text and text.count("fix:") == 1
    valid = {"sample_period": "0.02", "time_tolerance": 0, "episode_gap": 0.5}[key]
    assert len(import_mcap(path, **CLOCK, **{key: valid})) == 49


def test_a_terminated_flag_of_several_values_is_refused(tmp_path):
    from pipeline.data.mcap_io import McapImportError

    path = _clock_log(tmp_path / "log.mcap", lambda k: {"flags": [0, 0]})
    with pytest.raises(McapImportError, match=r"data.mcap.terminated '/s:flags' holds 2 values per "
                                              r"message, not one flag; fix: select one entry"):
        import_mcap(path, **CLOCK, terminated="/s:flags")
    assert not import_mcap(path, **CLOCK, terminated="/s:flags[0]").terminated.any()


def test_the_export_refuses_to_overwrite_its_input(tmp_path):
    """--out equal to --dataset replaced the dataset by the MCAP file: refused, under any spelling
    of the path or a hard link, with one line and the file untouched."""
    import os

    t = rollout_to_transitions(_pendulum_like_rollout(n=1))
    good = write_dataset(tmp_path / "good.parquet", t, {"sample_period": DT,
                                                         "action_bounds": {"low": [-5], "high": [5]}})
    before = good.read_bytes()
    os.link(good, tmp_path / "linked.parquet")
    (tmp_path / "sub").mkdir()
    for out in ("good.parquet", "./sub/../good.parquet", tmp_path / "good.parquet", "linked.parquet"):
        _one_error_line(_mcap_cli(["--dataset", "good.parquet", "--out", out], tmp_path),
                        "the MCAP output is the input dataset", "pass another output path")
    assert good.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.parquet", "linked.parquet", "sub"]


def test_the_export_of_a_folder_says_it_is_a_folder(tmp_path):
    (tmp_path / "shards").mkdir()
    _one_error_line(_mcap_cli(["--dataset", tmp_path / "shards", "--out", tmp_path / "x.mcap"], tmp_path),
                    "shards: a folder, not a dataset file", "pass one of its .parquet files")
    assert not (tmp_path / "x.mcap").exists()
