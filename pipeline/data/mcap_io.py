"""MCAP export of rollouts and datasets, and import of recorded logs as transitions.

Every message is JSON (MCAP message encoding ``json``, schema encoding ``jsonschema``),
so a file opens in Foxglove and in any MCAP reader without generated code.

Topics (one message per sensor reading or per transition, see docs/datasets.md):

    /observation   lwlspi.Observation      one per reading y_0 .. y_T of each episode
    /command       lwlspi.Command          one per transition: u_n
    /cost          lwlspi.Cost             one per transition: j_n and the end flags
    /joint_state   foxglove.JointStates    one per reading, from the true state (diagnostic)
    /tf            foxglove.FrameTransform the pendulum link / door leaf, for the 3D panel

Which published schemas fit. Foxglove publishes ``foxglove.JointStates`` (a timestamp and
a list of ``foxglove.JointState`` with name, position, velocity, acceleration, effort;
https://docs.foxglove.dev/docs/sdk/schemas/joint-states, JSON schema in
github.com/foxglove/foxglove-sdk, schemas/jsonschema/JointStates.json) and
``foxglove.FrameTransform`` (https://docs.foxglove.dev/docs/sdk/schemas/frame-transform,
schemas/jsonschema/FrameTransform.json). The hinge of the pendulum or door is one revolute
joint, so its true state goes out as ``foxglove.JointStates`` (ROS's
``sensor_msgs/JointState`` would need the ROS message encodings, not JSON) and its pose
as ``foxglove.FrameTransform``. Observations, commands and costs are plain vectors with no
published Foxglove type, so they get small JSON schemas of our own (``lwlspi.*``). The two
Foxglove schemas below are written from those documentation pages (same field names,
types and nesting; Foxglove matches on the schema name).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from pipeline.io import atomic_write
from sims.transitions import Rollout, Transitions

TOPIC_OBSERVATION = "/observation"
TOPIC_COMMAND = "/command"
TOPIC_COST = "/cost"
TOPIC_JOINT_STATE = "/joint_state"
TOPIC_TF = "/tf"
METADATA_NAME = "lwlspi"
EPISODE_GAP_S = 1.0  # pause inserted between exported episodes on the log-time axis

# ---------------------------------------------------------------------------------------------
# Schemas
# ---------------------------------------------------------------------------------------------

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}

# foxglove.JointStates, from https://docs.foxglove.dev/docs/sdk/schemas/joint-states and
# https://docs.foxglove.dev/docs/sdk/schemas/joint-state (foxglove-sdk, schemas/jsonschema).
FOXGLOVE_JOINT_STATES_SCHEMA = {
    "title": "foxglove.JointStates",
    "description": "The state of a set of joints at a given time.",
    "$comment": "Written from https://docs.foxglove.dev/docs/sdk/schemas/joint-states",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of the joint states"},
        "joints": {
            "type": "array",
            "description": "Joint states",
            "items": {
                "title": "foxglove.JointState",
                "description": "The state of a single joint (revolute or prismatic).",
                "type": "object",
                "properties": {
                    "name": {"type": "string", "description": "Joint name"},
                    "position": {"type": "number", "description": "Joint position (rad or m)"},
                    "velocity": {"type": "number", "description": "Joint velocity (rad/s or m/s)"},
                    "acceleration": {"type": "number", "description": "Joint acceleration"},
                    "effort": {"type": "number", "description": "Joint effort (N m or N)"},
                },
                "required": ["name"],
            },
        },
    },
    "required": ["timestamp", "joints"],
}

_VECTOR3 = {
    "title": "foxglove.Vector3",
    "type": "object",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
    "required": ["x", "y", "z"],
}

# foxglove.FrameTransform, from https://docs.foxglove.dev/docs/sdk/schemas/frame-transform
# (foxglove-sdk, schemas/jsonschema/FrameTransform.json).
FOXGLOVE_FRAME_TRANSFORM_SCHEMA = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "$comment": "Written from https://docs.foxglove.dev/docs/sdk/schemas/frame-transform",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of transform"},
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": {**_VECTOR3, "description": "Translation component of the transform"},
        "rotation": {
            "title": "foxglove.Quaternion",
            "description": "Rotation component of the transform",
            "type": "object",
            "properties": {k: {"type": "number"} for k in "xyzw"},
            "required": ["x", "y", "z", "w"],
        },
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}

_SAMPLE_FIELDS = {
    "timestamp": _TIME,
    "episode": {"type": "integer", "minimum": 0, "description": "episode index"},
    "step": {"type": "integer", "minimum": 0, "description": "sample index within the episode"},
    "time": {"type": "number", "description": "seconds since the start of the episode"},
}


def _vector_schema(title: str, description: str) -> dict[str, Any]:
    return {
        "title": title,
        "description": description,
        "type": "object",
        "properties": {
            **_SAMPLE_FIELDS,
            "values": {"type": "array", "items": {"type": "number"}},
            "names": {"type": "array", "items": {"type": "string"}},
        },
        "required": ["timestamp", "episode", "step", "time", "values"],
    }


OBSERVATION_SCHEMA = _vector_schema(
    "lwlspi.Observation", "One sensor reading y (what the learner sees), one entry per dimension")
COMMAND_SCHEMA = _vector_schema(
    "lwlspi.Command", "The command u sent at this sample and held until the next one")
COST_SCHEMA = {
    "title": "lwlspi.Cost",
    "description": "The instantaneous cost j of the transition that starts at this sample, and "
                   "whether the transition ends the episode",
    "type": "object",
    "properties": {
        **_SAMPLE_FIELDS,
        "value": {"type": "number"},
        "terminated": {"type": "boolean", "description": "ends in a terminal state"},
        "truncated": {"type": "boolean", "description": "the episode was cut after it"},
    },
    "required": ["timestamp", "episode", "step", "time", "value"],
}

SCHEMAS = {
    TOPIC_OBSERVATION: OBSERVATION_SCHEMA,
    TOPIC_COMMAND: COMMAND_SCHEMA,
    TOPIC_COST: COST_SCHEMA,
    TOPIC_JOINT_STATE: FOXGLOVE_JOINT_STATES_SCHEMA,
    TOPIC_TF: FOXGLOVE_FRAME_TRANSFORM_SCHEMA,
}


# ---------------------------------------------------------------------------------------------
# Export
# ---------------------------------------------------------------------------------------------


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _dumps(message: Mapping[str, Any]) -> bytes:
    # repr-exact floats: json round-trips every finite float64 bit for bit
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()


def rollout_to_transitions(rollout: Rollout) -> Transitions:
    """The n runs of a rollout as n episodes of transitions (truncated at the last sample)."""
    n, T = rollout.cost.shape
    step = np.tile(np.arange(T, dtype=np.int64), n)

    def flat(a):
        return a.reshape(n * a.shape[1], -1)

    return Transitions(
        episode=np.repeat(np.arange(n, dtype=np.int64), T), step=step, time=step * float(rollout.dt),
        state=flat(rollout.state[:, :-1]), observation=flat(rollout.observation[:, :-1]),
        action=flat(rollout.action), cost=rollout.cost.reshape(-1),
        next_state=flat(rollout.state[:, 1:]), next_observation=flat(rollout.observation[:, 1:]),
        terminated=np.zeros(n * T, bool), truncated=np.tile(np.arange(T) == T - 1, n),
    )


def _episode_slices(episode: np.ndarray) -> list[slice]:
    if episode.size == 0:
        return []
    cut = np.flatnonzero(episode[1:] != episode[:-1]) + 1
    edges = np.r_[0, cut, episode.size]
    return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _readings(now: np.ndarray, nxt: np.ndarray, name: str, e: int) -> np.ndarray:
    """The reading sequence r_0..r_T of one episode; raises if next[t] != now[t+1]."""
    if now.shape[0] > 1 and not np.array_equal(nxt[:-1], now[1:]):
        t = int(np.flatnonzero(np.any(nxt[:-1] != now[1:], axis=1))[0])
        raise ValueError(f"episode {e}: next_{name}[{t}] differs from {name}[{t + 1}]; MCAP export "
                         "writes one message per reading, so each episode must be one unbroken "
                         "sequence (split the episode at that row to export it)")
    return np.concatenate([now, nxt[-1:]], axis=0)


def _frames(system_name: str, q: float, length: float) -> list[tuple[str, str, tuple, tuple]]:
    """(parent, child, translation, quaternion xyzw) for the 3D panel, or [] if unknown."""
    if system_name.startswith("pendulum"):
        # hinge axis y; q = 0 upright (link along +z), positive q tips the bob towards +x
        half = 0.5 * q
        return [("world", "pendulum_link", (0.0, 0.0, 0.0), (0.0, math.sin(half), 0.0, math.cos(half))),
                ("pendulum_link", "bob", (0.0, 0.0, length), (0.0, 0.0, 0.0, 1.0))]
    if system_name.startswith("door"):
        half = 0.5 * q  # vertical hinge axis z; the leaf lies along +x when closed
        return [("world", "door_leaf", (0.0, 0.0, 0.0), (0.0, 0.0, math.sin(half), math.cos(half))),
                ("door_leaf", "handle", (length, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))]
    return []


def write_mcap(path: str | os.PathLike, transitions: Transitions, *, system_name: str,
               dt: float, metadata: Mapping[str, Any] | None = None,
               observation_names: list[str] | None = None, action_names: list[str] | None = None,
               joint_names: list[str] | None = None, link_length: float = 1.0) -> Path:
    """Write the episodes of `transitions` to one MCAP file (JSON messages), atomically.

    Episodes follow each other on the log-time axis with a pause of EPISODE_GAP_S between
    them; every message also carries its episode, step and time since the episode start.
    Each episode must be one unbroken sequence of readings (next_observation[t] equals
    observation[t+1]), which holds for babbling, rollouts and `add_noise` output.
    The true state, when recorded (P >= 2), goes to /joint_state as joint position
    state[0] and velocity state[1], and to /tf for the pendulum and the doors.
    The file holds no wall-clock time: the same input gives identical bytes.
    """
    path = Path(path)
    n_obs = transitions.observation.shape[1]
    n_act = transitions.action.shape[1]
    n_state = transitions.state.shape[1]
    obs_names = list(observation_names or [f"y{i}" for i in range(n_obs)])
    act_names = list(action_names or [f"u{i}" for i in range(n_act)])
    joint = (joint_names or ["hinge"])[0]
    with_state = n_state >= 2
    header = {"system": system_name, "dt": float(dt), "n_obs": n_obs, "n_act": n_act,
              "n_state": n_state, "metadata": dict(metadata or {})}

    def write(stream) -> None:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="", library="lwlspi.pipeline.data.mcap_io")
        writer.add_metadata(METADATA_NAME, {k: json.dumps(v, sort_keys=True) for k, v in header.items()})
        channels = {}
        topics = [TOPIC_OBSERVATION, TOPIC_COMMAND, TOPIC_COST]
        if with_state:
            topics.append(TOPIC_JOINT_STATE)
            if _frames(system_name, 0.0, link_length):
                topics.append(TOPIC_TF)
        for topic in topics:
            schema = SCHEMAS[topic]
            sid = writer.register_schema(name=schema["title"], encoding="jsonschema",
                                         data=json.dumps(schema, sort_keys=True).encode())
            channels[topic] = writer.register_channel(topic=topic, message_encoding="json",
                                                      schema_id=sid)
        sequence = dict.fromkeys(topics, 0)

        def put(topic: str, log_time: int, message: dict) -> None:
            writer.add_message(channels[topic], log_time=log_time, data=_dumps(message),
                               publish_time=log_time, sequence=sequence[topic])
            sequence[topic] += 1

        offset = 0
        for sl in _episode_slices(np.asarray(transitions.episode)):
            e = int(transitions.episode[sl.start])
            y = _readings(transitions.observation[sl], transitions.next_observation[sl], "observation", e)
            x = (_readings(transitions.state[sl], transitions.next_state[sl], "state", e)
                 if with_state else None)
            times = np.asarray(transitions.time[sl], dtype=np.float64)
            steps = np.asarray(transitions.step[sl], dtype=np.int64)
            T = times.size
            times = np.r_[times, times[-1] + dt]
            steps = np.r_[steps, steps[-1] + 1]
            start = times[0]
            for k in range(T + 1):
                ns = offset + int(round((times[k] - start) * 1e9))
                base = {"timestamp": _stamp(ns), "episode": e, "step": int(steps[k]),
                        "time": float(times[k])}
                put(TOPIC_OBSERVATION, ns, {**base, "values": y[k].tolist(), "names": obs_names})
                if k < T:
                    row = sl.start + k
                    put(TOPIC_COMMAND, ns, {**base, "values": transitions.action[row].tolist(),
                                            "names": act_names})
                    put(TOPIC_COST, ns, {**base, "value": float(transitions.cost[row]),
                                         "terminated": bool(transitions.terminated[row]),
                                         "truncated": bool(transitions.truncated[row])})
                if with_state:
                    js = {"name": joint, "position": float(x[k, 0]), "velocity": float(x[k, 1])}
                    if k < T and system_name.startswith("pendulum") and n_act == 1:
                        js["effort"] = float(transitions.action[sl.start + k, 0])
                    put(TOPIC_JOINT_STATE, ns, {"timestamp": _stamp(ns), "joints": [js]})
                    for parent, child, tr, rot in _frames(system_name, float(x[k, 0]), link_length):
                        put(TOPIC_TF, ns, {
                            "timestamp": _stamp(ns), "parent_frame_id": parent,
                            "child_frame_id": child,
                            "translation": dict(zip("xyz", tr, strict=True)),
                            "rotation": dict(zip("xyzw", rot, strict=True))})
            offset += int(round((times[-1] - start) * 1e9)) + int(EPISODE_GAP_S * 1e9)
        writer.finish()

    return atomic_write(path, write)


def export_rollout(path: str | os.PathLike, rollout: Rollout, *, system_name: str,
                   **kwargs) -> Path:
    """Write a `sims.Rollout` (n runs = n episodes) to MCAP; see `write_mcap` for kwargs."""
    return write_mcap(path, rollout_to_transitions(rollout), system_name=system_name,
                      dt=float(rollout.dt), **kwargs)


def export_dataset(dataset, path: str | os.PathLike) -> Path:
    """Write a dataset (a `pipeline.data.dataset.Dataset` or the path of its Parquet file) to MCAP."""
    from pipeline.data.dataset import Dataset, read_dataset

    ds = dataset if isinstance(dataset, Dataset) else read_dataset(dataset)
    meta = ds.metadata
    units = meta.get("units", {})
    system = meta.get("system", {})
    params = system.get("params", {}) if isinstance(system, dict) else {}
    return write_mcap(
        path, ds.transitions(), system_name=str(system.get("name", "unknown")),
        dt=float(meta["sample_period"]), metadata=meta,
        observation_names=[u["name"] for u in units.get("observation", [])] or None,
        action_names=[u["name"] for u in units.get("action", [])] or None,
        # pendulum length l; door handle radius (None means the free edge, the width)
        link_length=float(params.get("l") or params.get("handle_radius") or params.get("width") or 1.0),
    )


# ---------------------------------------------------------------------------------------------
# Reading and import
# ---------------------------------------------------------------------------------------------


def read_messages(path: str | os.PathLike, topics=None) -> dict[str, list[tuple[int, dict]]]:
    """{topic: [(log_time_ns, decoded JSON message), ...]} in log-time order."""
    out: dict[str, list[tuple[int, dict]]] = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        for _schema, channel, message in reader.iter_messages(topics=topics):
            if channel.message_encoding != "json":
                raise ValueError(f"{path}: topic {channel.topic!r} is {channel.message_encoding!r}, "
                                 "only JSON messages can be imported")
            out.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    return out


def read_schemas(path: str | os.PathLike) -> dict[str, dict]:
    """{topic: the JSON schema of its channel}, as stored in the file."""
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    return {ch.topic: json.loads(summary.schemas[ch.schema_id].data) for ch in summary.channels.values()}


def read_mcap_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The ``lwlspi`` metadata record written by `write_mcap` ({} if absent)."""
    with open(path, "rb") as stream:
        for record in make_reader(stream).iter_metadata():
            if record.name == METADATA_NAME:
                return {k: json.loads(v) for k, v in record.metadata.items()}
    return {}


def _field(message: dict, name: str, topic: str, path) -> Any:
    value = message
    for part in name.split("."):
        if not isinstance(value, dict) or part not in value:
            raise ValueError(f"{path}: a message on {topic!r} has no field {name!r}; fix: pass the "
                             f"right field name (its keys are {sorted(message)})")
        value = value[part]
    return value


def import_mcap(path: str | os.PathLike, *, observation_topic: str = TOPIC_OBSERVATION,
                action_topic: str = TOPIC_COMMAND, cost_topic: str = TOPIC_COST,
                observation_field: str = "values", action_field: str = "values",
                cost_field: str = "value", episode_field: str | None = "episode",
                time_field: str | None = "time", terminated_field: str | None = "terminated",
                episode_gap: float | None = None) -> Transitions:
    """Turn a recorded log into transitions (y_n, u_n, j_n, y_n+1).

    Each observation message is one reading; consecutive readings of one episode make a
    transition. Its command is the first command logged in [t_n, t_n+1) (a controller
    answers a reading), or, if none, the last one before t_n (the command is held). Its
    cost is the first cost message in [t_n, t_n+1); transitions before the first command
    or without a cost are dropped. Fields may be dotted paths ("data.position"); a field
    that holds a number is a 1-vector.

    Episodes: by `episode_field` of the observation messages when present; otherwise a
    new episode starts where two readings are more than `episode_gap` seconds apart
    (default: 5 x the median reading period). `time` is `time_field` when present, else
    the log time since the episode start. `terminated` is `terminated_field` of the cost
    message when present, else False; the last transition of each episode is truncated
    unless terminated. No hidden state is recorded (state has width 0).
    """
    wanted = [observation_topic, action_topic, cost_topic]
    messages = read_messages(path, topics=wanted)
    for topic in wanted:
        if not messages.get(topic):
            raise ValueError(f"{path}: no messages on topic {topic!r}; fix: pass the topic that "
                             f"carries it (topics found: {sorted(messages) or 'none'})")

    def vectors(topic, name):
        rows = [np.atleast_1d(np.asarray(_field(m, name, topic, path), dtype=np.float64))
                for _, m in messages[topic]]
        widths = {r.shape for r in rows}
        if len(widths) != 1 or len(next(iter(widths))) != 1:
            raise ValueError(f"{path}: field {name!r} on {topic!r} has varying sizes {sorted(widths)}")
        return np.array([t for t, _ in messages[topic]], dtype=np.int64), np.stack(rows)

    t_y, y = vectors(observation_topic, observation_field)
    t_u, u = vectors(action_topic, action_field)
    t_j, j = vectors(cost_topic, cost_field)
    j = j[:, 0]
    obs_msgs = [m for _, m in messages[observation_topic]]
    cost_msgs = [m for _, m in messages[cost_topic]]

    if episode_field is not None and all(episode_field in m for m in obs_msgs):
        episode = np.array([int(m[episode_field]) for m in obs_msgs], dtype=np.int64)
        new = np.r_[True, episode[1:] != episode[:-1]]
    else:
        dt = np.diff(t_y) / 1e9
        gap = episode_gap if episode_gap is not None else (5.0 * float(np.median(dt)) if dt.size else 1.0)
        new = np.r_[True, dt > gap]
        episode = np.cumsum(new) - 1
    if time_field is not None and all(time_field in m for m in obs_msgs):
        time = np.array([float(m[time_field]) for m in obs_msgs])
    else:
        start = np.maximum.accumulate(np.where(new, t_y, np.iinfo(np.int64).min))
        time = (t_y - start) / 1e9

    # transition n: reading n -> reading n+1 of the same episode
    n_idx = np.flatnonzero(~new[1:])
    t0, t1 = t_y[n_idx], t_y[n_idx + 1]
    first_u = np.searchsorted(t_u, t0, side="left")
    held_u = np.searchsorted(t_u, t0, side="right") - 1
    use_first = (first_u < t_u.size) & (t_u[np.minimum(first_u, t_u.size - 1)] < t1)
    k_u = np.where(use_first, first_u, held_u)
    k_j = np.searchsorted(t_j, t0, side="left")
    has_j = (k_j < t_j.size) & (t_j[np.minimum(k_j, t_j.size - 1)] < t1)
    keep = (k_u >= 0) & has_j
    n_idx, k_u, k_j = n_idx[keep], k_u[keep], k_j[keep]

    ep = episode[n_idx]
    if terminated_field is not None:
        terminated = np.array([bool(cost_msgs[k].get(terminated_field, False)) for k in k_j], bool)
    else:
        terminated = np.zeros(n_idx.size, bool)
    last = np.r_[ep[1:] != ep[:-1], True] if ep.size else np.zeros(0, bool)
    starts = np.r_[True, ep[1:] != ep[:-1]] if ep.size else np.zeros(0, bool)
    first_row = np.maximum.accumulate(np.where(starts, np.arange(ep.size), 0)) if ep.size else starts
    # renumber episodes 0, 1, ... in order of appearance
    ep_index = np.cumsum(starts) - 1
    return Transitions(
        episode=ep_index.astype(np.int64), step=(np.arange(ep.size) - first_row).astype(np.int64),
        time=time[n_idx], state=np.empty((n_idx.size, 0)), observation=y[n_idx],
        action=u[k_u], cost=j[k_j], next_state=np.empty((n_idx.size, 0)),
        next_observation=y[n_idx + 1], terminated=terminated, truncated=last & ~terminated,
    )


# ---------------------------------------------------------------------------------------------
# The sample file
# ---------------------------------------------------------------------------------------------


def swing_up_policy(tau_max: float = 5.0, m: float = 1.0, l: float = 1.0, g: float = 9.81):
    """A hand-written energy-pumping policy for the sample file (not a learnt one).

    With q = 0 upright, E = m l^2 qdot^2 / 2 + m g l cos q gives dE/dt = qdot tau - mu qdot^2,
    so tau = sign(qdot) k (m g l - E) pumps energy up to the top; near the top a PD law
    on the wrapped angle balances. y = (q, qdot), raw or wrapped angle.
    """

    def policy(y: np.ndarray) -> np.ndarray:
        q = np.mod(y[:, 0] + np.pi, 2 * np.pi) - np.pi
        qd = y[:, 1]
        energy = 0.5 * m * l**2 * qd**2 + m * g * l * np.cos(q)
        pump = np.where(qd >= 0, 1.0, -1.0) * np.clip(3.0 * (m * g * l - energy), -tau_max, tau_max)
        balance = -40.0 * q - 8.0 * qd
        u = np.where(np.abs(q) < 0.3, balance, pump)
        return np.clip(u, -tau_max, tau_max)[:, None]

    return policy


def write_sample(path: str | os.PathLike) -> Path:
    """The committed sample: the pendulum from three start states, 10 s each, at 40 Hz."""
    from sims import Pendulum, rollout

    system = Pendulum()
    starts = np.array([[np.pi, 0.0], [2.0, 0.0], [-1.0, 0.0]])
    run = rollout(system, swing_up_policy(float(system.u_max[0])), starts, n_steps=400)
    return export_rollout(path, run, system_name="pendulum", observation_names=["q", "qdot"],
                          action_names=["tau"], joint_names=["pendulum_hinge"],
                          link_length=float(system.params.l),
                          metadata={"policy": "pipeline.data.mcap_io.swing_up_policy (hand-written)",
                                    "sensor": system.sensor})


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m pipeline.data.mcap_io", description=__doc__.split("\n")[0])
    parser.add_argument("--sample", metavar="PATH", help="write the pendulum sample MCAP file")
    parser.add_argument("--dataset", metavar="PARQUET", help="export a dataset's episodes ...")
    parser.add_argument("--out", metavar="MCAP", help="... to this MCAP file")
    args = parser.parse_args(argv)
    if args.sample:
        print(write_sample(args.sample))
    elif args.dataset and args.out:
        print(export_dataset(args.dataset, args.out))
    else:
        parser.error("give --sample PATH, or --dataset PARQUET --out MCAP")


if __name__ == "__main__":
    main()
