"""MCAP export of rollouts and datasets, and import of recorded logs as transitions.

Export: every message is JSON (MCAP message encoding ``json``, schema encoding
``jsonschema``), so a file opens in Foxglove and in any MCAP reader without generated code.
Import (`import_mcap`): JSON or ROS 2 messages (``cdr`` with ``ros2msg`` schemas, decoded by
mcap-ros2-support), observation, action and cost each from several fields and topics, on
the clock's readings or on a sample-period grid (zero-order hold or linear); see
docs/datasets.md, "Importing your own log".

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
import array
import contextlib
import json
import math
import os
import re
import sys
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap.records import Channel as McapChannel
from mcap.records import Schema as McapSchema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from pipeline.data.dataset import VALUE_LIMIT, DatasetError, DatasetWarning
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


class McapExportError(DatasetError):
    """Transitions or a dataset cannot be written as MCAP; the message names the row and the fix."""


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
    """The reading sequence r_0..r_T of one episode; McapExportError if next[t] != now[t+1]."""
    if now.shape[0] > 1 and not np.array_equal(nxt[:-1], now[1:]):
        t = int(np.flatnonzero(np.any(nxt[:-1] != now[1:], axis=1))[0])
        raise McapExportError(f"episode {e}: next_{name}[{t}] differs from {name}[{t + 1}]; MCAP "
                              "export writes one message per reading, so each episode must be one "
                              "unbroken sequence; fix: split the episode after that row (a new "
                              "episode index for the rows after it), then export")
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
    for name in ("episode", "step"):  # the import reads numbers as float64: exact up to 2**53
        ids = np.asarray(getattr(transitions, name), dtype=np.int64)
        big = np.flatnonzero((ids > ID_LIMIT) | (ids < -ID_LIMIT))
        if big.size:
            r = int(big[0])
            how = ("numpy.unique(episode, return_inverse=True)[1] numbers them 0, 1, ..." if name == "episode"
                   else "count them from 0 within each episode")
            raise McapExportError(
                f"row {r}: {name} {int(ids[r])} is beyond +-2**53, which the MCAP import (numbers read "
                f"as float64) would change; fix: renumber the {name}s within +-2**53 ({how}), then export")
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
    out = Path(path)
    if out.resolve() == ds.path.resolve() or (out.exists() and ds.path.exists()
                                               and os.path.samefile(out, ds.path)):
        raise McapExportError(f"{out}: the MCAP output is the input dataset {ds.path}, which writing "
                              f"would replace; fix: pass another output path, e.g. "
                              f"{ds.path.with_suffix('.mcap')}")
    meta = ds.metadata
    units = meta.get("units", {})
    system = meta.get("system", {})
    params = system.get("params", {}) if isinstance(system, dict) else {}
    try:
        return write_mcap(
            path, ds.transitions(), system_name=str(system.get("name", "unknown")),
            dt=float(meta["sample_period"]), metadata=meta,
            observation_names=[u["name"] for u in units.get("observation", [])] or None,
            action_names=[u["name"] for u in units.get("action", [])] or None,
            # pendulum length l; door handle radius (None means the free edge, the width)
            link_length=float(params.get("l") or params.get("handle_radius") or params.get("width") or 1.0),
        )
    except McapExportError as exc:
        raise McapExportError(f"{ds.path}: {exc}") from None


# ---------------------------------------------------------------------------------------------
# Reading and import
# ---------------------------------------------------------------------------------------------


class McapImportError(DatasetError):
    """An MCAP file cannot be read or imported; the message names the file, the problem and the fix."""


_RECOVER = ("re-record or copy the file again; a log cut short by a crash can often be repaired "
            "with the mcap command-line tool: `mcap recover IN.mcap -o OUT.mcap`")


class _JsonDecoderFactory(McapDecoderFactory):
    """Decodes channels with message encoding ``json`` (our own files, Foxglove's JSON logs)."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def _decoder_factories(encodings: set[str], path) -> list[McapDecoderFactory]:
    factories: list[McapDecoderFactory] = [_JsonDecoderFactory()]
    if "cdr" in encodings:
        try:
            from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
        except ImportError:
            raise McapImportError(
                f"{path}: holds ROS 2 (CDR) messages, and the decoder package mcap-ros2-support is "
                "not installed; fix: pip install 'lwlspi[ros2]' (or mcap-ros2-support)") from None
        factories.append(Ros2DecoderFactory())
    return factories


class _Reading:
    """Opens an MCAP file and turns every low-level failure into a McapImportError."""

    def __init__(self, path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise McapImportError(f"{self.path}: no such MCAP file; fix: check the path (data.path)")

    def fail(self, exc: BaseException, what: str) -> McapImportError:
        if isinstance(exc, McapImportError):
            return exc
        if type(exc).__name__ == "InvalidMagic":
            return McapImportError(f"{self.path}: not an MCAP file (it does not start with the MCAP "
                                   "magic bytes); fix: pass a .mcap log (e.g. ros2 bag record -s mcap) "
                                   "or a .parquet dataset")
        return McapImportError(f"{self.path}: {what} failed, the file is truncated or corrupt "
                               f"({type(exc).__name__}: {exc}); fix: {_RECOVER}")

    def channels(self) -> dict[str, dict[str, str]]:
        """{topic: {message_encoding, schema, schema_encoding}} from the summary, else by a scan."""
        try:
            with open(self.path, "rb") as stream:
                summary = make_reader(stream).get_summary()
            if summary is not None:
                return {ch.topic: _channel_info(ch, summary.schemas.get(ch.schema_id))
                        for ch in summary.channels.values()}
            schemas, out = {}, {}
            with open(self.path, "rb") as stream:  # no summary section: one pass over the records
                for record in StreamReader(stream).records:
                    if isinstance(record, McapSchema):
                        schemas[record.id] = record
                    elif isinstance(record, McapChannel):
                        out[record.topic] = _channel_info(record, schemas.get(record.schema_id))
            return out
        except Exception as exc:  # the mcap reader raises many kinds on a damaged file
            raise self.fail(exc, "reading the list of topics") from None

    def messages(self, topics: list[str], encodings: set[str]):
        """Yields (topic, message record, decoded message) in log-time order."""
        factories = _decoder_factories(encodings, self.path)
        try:
            with open(self.path, "rb") as stream:
                reader = make_reader(stream, decoder_factories=factories)
                for _schema, channel, message, decoded in reader.iter_decoded_messages(topics=topics):
                    yield channel.topic, message, decoded
        except McapImportError:
            raise
        except Exception as exc:
            raise self.fail(exc, "reading the messages") from None


def _channel_info(channel, schema) -> dict[str, str]:
    return {"message_encoding": channel.message_encoding,
            "schema": schema.name if schema is not None else "",
            "schema_encoding": schema.encoding if schema is not None else ""}


def _topics_text(channels: dict[str, dict[str, str]]) -> str:
    if not channels:
        return "the file has no topics"
    return "topics in the file: " + ", ".join(
        f"{t} ({c['schema'] or '?'}, {c['message_encoding']})" for t, c in sorted(channels.items()))


def _check_encodings(path, channels: dict[str, dict[str, str]]) -> None:
    for topic, info in channels.items():
        enc = info["message_encoding"]
        if enc == "cdr" and info["schema_encoding"] not in ("ros2msg", ""):
            raise McapImportError(f"{path}: topic {topic!r} is CDR with schema encoding "
                                  f"{info['schema_encoding']!r}; only ros2msg schemas are read (ROS 2 "
                                  "IDL is not); fix: record with ros2msg schemas, or convert the log")
        if enc not in ("json", "cdr"):
            raise McapImportError(f"{path}: topic {topic!r} has message encoding {enc!r}; only JSON and "
                                  "ROS 2 CDR messages are imported (protobuf and others are out of "
                                  "scope); fix: convert the log, or map another topic")


def read_messages(path: str | os.PathLike, topics=None) -> dict[str, list[tuple[int, Any]]]:
    """{topic: [(log_time_ns, decoded message), ...]} in log-time order.

    JSON messages decode to dicts; ROS 2 (CDR) messages to the objects of mcap_ros2's
    decoder (fields as attributes).
    """
    reading = _Reading(path)
    channels = reading.channels()
    wanted = list(channels) if topics is None else [t for t in topics if t in channels]
    _check_encodings(path, {t: channels[t] for t in wanted})
    out: dict[str, list[tuple[int, Any]]] = {}
    for topic, message, decoded in reading.messages(wanted, {channels[t]["message_encoding"] for t in wanted}):
        out.setdefault(topic, []).append((message.log_time, decoded))
    return out


def read_schemas(path: str | os.PathLike) -> dict[str, dict]:
    """{topic: the JSON schema of its channel}, as stored in the file (JSON-schema channels)."""
    reading = _Reading(path)
    try:
        with open(reading.path, "rb") as stream:
            summary = make_reader(stream).get_summary()
    except Exception as exc:
        raise reading.fail(exc, "reading the summary") from None
    return {ch.topic: json.loads(summary.schemas[ch.schema_id].data) for ch in summary.channels.values()
            if summary.schemas[ch.schema_id].encoding == "jsonschema"}


def read_mcap_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The ``lwlspi`` metadata record written by `write_mcap` ({} if absent).

    Keys: ``system``, ``dt``, ``n_obs``, ``n_act``, ``n_state``, ``metadata`` (the dataset's
    metadata, for an exported dataset) and, when that metadata has them, ``action_bounds``.
    """
    reading = _Reading(path)
    try:
        with open(reading.path, "rb") as stream:
            for record in make_reader(stream).iter_metadata():
                if record.name == METADATA_NAME:
                    meta = {k: json.loads(v) for k, v in record.metadata.items()}
                    inner = meta.get("metadata")
                    if isinstance(inner, dict) and isinstance(inner.get("action_bounds"), dict):
                        meta.setdefault("action_bounds", inner["action_bounds"])
                    return meta
    except Exception as exc:
        raise reading.fail(exc, "reading the metadata records") from None
    return {}


def _seconds_or_none(value: Any) -> float | None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0
    return float(value) if ok else None


def import_metadata(header: Mapping[str, Any], transitions: Transitions, *,
                    sample_period: float | None = None, bounds=None) -> dict[str, Any]:
    """The `write_dataset` metadata of `transitions` imported from an MCAP file whose ``lwlspi``
    record is `header` (`read_mcap_metadata`; {} for a log of another origin).

    sample_period : the import's grid (grid mode), which wins; else the file's dataset
        ``sample_period``, else its ``dt``, else the median time step within episodes (1 s
        without one, with a DatasetWarning: e.g. episodes of one transition each).
    bounds : (low, high) given by the user (model.u_min / u_max), which win; else the file's
        ``action_bounds`` when they have one entry per imported command dimension, else (a log
        without bounds, or only some of the exported commands imported) the data's min and max.

    The file's system (name and params) and control period are kept, and its units where the
    import has as many entries as the file (an observation or command of other sources gets
    neutral names).
    """
    stored = header.get("metadata")
    stored = stored if isinstance(stored, dict) else {}
    n_obs, n_act = transitions.observation.shape[1], transitions.action.shape[1]
    dt = _seconds_or_none(sample_period)
    if dt is None:
        dt = _seconds_or_none(stored.get("sample_period")) or _seconds_or_none(header.get("dt"))
    if dt is None:
        steps = np.diff(np.asarray(transitions.time, dtype=float))[np.diff(transitions.episode) == 0]
        dt = float(np.median(steps)) if steps.size else 1.0
        if not steps.size:  # as a plain Parquet file without a time step says (dataset._warn_plain)
            warnings.warn(
                f"the imported log has no episode of two transitions or more ({len(transitions)} "
                f"transitions, {np.unique(transitions.episode).size} episodes) and no lwlspi record, "
                "so no time step to take the sample period from; assumed sample_period = 1 s, which "
                "sets the discount. Fix: import on a grid with data.mcap.sample_period=SECONDS (the "
                "log's sample period), or check why transitions are dropped (e.g. a cost topic "
                "slower than the clock)", DatasetWarning, stacklevel=2)
    if bounds is None:
        ab = header.get("action_bounds")
        fits = isinstance(ab, dict) and all(isinstance(ab.get(k), list) and len(ab[k]) == n_act
                                            for k in ("low", "high"))
        bounds = (ab["low"], ab["high"]) if fits else (transitions.action.min(0).tolist(),
                                                       transitions.action.max(0).tolist())
    system = stored.get("system")
    if not isinstance(system, dict):
        name = header.get("system")
        system = {"name": name if isinstance(name, str) and name else "recorded", "params": {}}
    meta: dict[str, Any] = {"system": system, "sample_period": dt,
                            "action_bounds": {"low": list(bounds[0]), "high": list(bounds[1])}}
    control = _seconds_or_none(stored.get("control_period"))
    if control is not None:
        meta["control_period"] = control
    units = stored.get("units") if isinstance(stored.get("units"), dict) else {}
    kept = {key: units[key] for key, width in (("observation", n_obs), ("action", n_act))
            if isinstance(units.get(key), list) and len(units[key]) == width}
    if isinstance(units.get("cost"), dict):
        kept["cost"] = units["cost"]
    if kept:
        meta["units"] = kept
    return meta


# --------------------------------------------------------------------------- field paths

_TOKEN = re.compile(r"\.?([A-Za-z_]\w*)|\.?(\d+)|\[\s*(-?\d*)\s*(:\s*(-?\d*)\s*(:\s*(-?\d*)\s*)?)?\]"
                    r"|\[\s*([A-Za-z_]\w*)\s*=\s*([^\]]*)\]")


def parse_field(text: str) -> list[tuple[str, Any]]:
    """A field path as tokens: ``joints.0.position`` -> [key joints, index 0, key position].

    Names are separated by dots; ``[i]`` or ``.i`` indexes a sequence (``[-1]`` the last);
    ``[a:b]`` / ``[a:b:c]`` slices it; a name after a sequence applies to every element
    (``joints.position`` is the position of each joint). ``[KEY=A,B]`` selects by name, in the
    order given: elements of a sequence of messages whose field KEY is A, B
    (``joints[name=elbow].position``), or, in a sequence of numbers, the entries at the places
    where the sibling sequence KEY holds A, B (``position[name=shoulder,elbow]`` of a
    sensor_msgs/JointState, whose ``name`` and ``position`` are parallel and whose order any
    publisher may change).
    """
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"a field path must be a non-empty string, got {text!r}")
    text = text.strip()
    tokens, pos = [], 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None or (pos == 0 and text[0] == "."):
            raise ValueError(f"cannot parse field path {text!r} at {text[pos:]!r}; use names, dots, "
                             "[i] and [a:b] (e.g. joints.0.position, position[0:3], velocity[1])")
        name, dotted, a, colon, b, colon2, c, key, wanted = m.groups()
        if key is not None:
            names = tuple(v.strip() for v in wanted.split(","))
            if not all(names):
                raise ValueError(f"empty name in [{key}={wanted}] of field path {text!r}; write e.g. "
                                 f"[{key}=elbow] or [{key}=shoulder,elbow]")
            tokens.append(("names", (key, names)))
        elif name is not None:
            tokens.append(("key", name))
        elif dotted is not None:
            tokens.append(("index", int(dotted)))
        elif colon is not None:
            def num(s):
                return int(s) if s else None
            step = num(c) if colon2 else None
            if step == 0:
                raise ValueError(f"slice step 0 in field path {text!r} (a slice's step cannot be 0); fix: "
                                 "give a slice [a:b:c] a non-zero step c, or none (e.g. [0:2], [0:4:2], "
                                 "[::-1])")
            tokens.append(("slice", slice(num(a), num(b), step)))
        elif a:
            tokens.append(("index", int(a)))
        else:
            raise ValueError(f"empty index [] in field path {text!r}; write [i] or [a:b]")
        pos = m.end()
    return tokens


def _is_sequence(value: Any) -> bool:
    return isinstance(value, (list, tuple, np.ndarray, array.array))


def _keys(value: Any) -> list[str]:
    if isinstance(value, Mapping):
        return sorted(str(k) for k in value)
    return list(getattr(type(value), "__slots__", None) or [])


class _PathError(Exception):
    """A field path does not fit a message: (the failing part, what exists there)."""


def _field(value: Any, name: str) -> Any:
    """The field `name` of a dict or a ROS 2 message object (a _PathError naming the fields there)."""
    keys = _keys(value)
    if name not in keys:
        raise _PathError(f"no field {name!r} there; the fields there are "
                         + (", ".join(keys) if keys else f"none (a {type(value).__name__})"))
    return value[name] if isinstance(value, Mapping) else getattr(value, name)


def _select(value: Any, parent: Any, key: str, names: tuple[str, ...]) -> Any:
    """[key=A,B]: the elements named A, B of a sequence (see parse_field); one name, one element."""
    items = list(value)
    if items and all(_keys(v) for v in items):  # a sequence of messages: their own field `key`
        labels = [str(_field(v, key)) for v in items]
    else:  # numbers: the parent's parallel sequence `key` (sensor_msgs/JointState name/position)
        if parent is None:
            raise _PathError(f"[{key}=...] on a sequence of numbers needs a sibling sequence {key!r} "
                             "beside it, and there is no message around it")
        labels = _field(parent, key)
        if not _is_sequence(labels) or len(labels) != len(items):
            raise _PathError(f"[{key}=...] needs {key!r} to be a sequence as long as the one selected "
                             f"({len(items)} entries), got {labels!r}")
        labels = [str(v) for v in labels]
    missing = [n for n in names if n not in labels]
    if missing:
        raise _PathError(f"no {key} {', '.join(map(repr, missing))} there; the {key}s there are "
                         + (", ".join(labels) if labels else "none (an empty sequence)"))
    chosen = [items[labels.index(n)] for n in names]
    return chosen[0] if len(names) == 1 else chosen


def _resolve(value: Any, tokens: list[tuple[str, Any]]) -> Any:
    """The value at `tokens` inside one decoded message (a dict or a ROS 2 message object)."""
    parent = None
    for i, (kind, arg) in enumerate(tokens):
        if kind == "key":
            if _is_sequence(value):
                return [_resolve(v, tokens[i:]) for v in value]
            parent, value = value, _field(value, arg)
            continue
        if not _is_sequence(value):
            what = f"{arg[0]}={','.join(arg[1])}" if kind == "names" else arg
            raise _PathError(f"[{what}] needs a sequence, but a {type(value).__name__} is there")
        if kind == "names":
            value = _select(value, parent, *arg)
        elif kind == "index":
            if not -len(value) <= arg < len(value):
                raise _PathError(f"index [{arg}] is out of range: the sequence there has "
                                 f"{len(value)} entries")
            value = value[arg]
        else:
            value = list(value)[arg]
    return value


# --------------------------------------------------------------------------- signal sources

ALIGNMENTS = ("zoh", "linear")
_SOURCE_KEYS = ("topic", "field", "fields", "scale", "offset", "alignment", "timestamp")


@dataclass(frozen=True)
class Source:
    """One field of one topic that feeds a signal.

    field : a field path (None: only the message times are used)
    scale : multiplies the values (e.g. -1 to turn a reward into a cost)
    offset : seconds added to the sample time when this source is read (a command logged
        some latency after the reading it answers: offset = that latency)
    alignment, timestamp : None = the import's own setting
    """

    topic: str
    field: str | None
    scale: float = 1.0
    offset: float = 0.0
    alignment: str | None = None
    timestamp: str | None = None

    @property
    def label(self) -> str:
        return f"{self.topic}:{self.field}"


def parse_sources(spec: Any, what: str) -> list[Source]:
    """Sources from a config value: ``"TOPIC:FIELD"``, a dict, or a list of these.

    A dict has ``topic`` and ``field`` (or ``fields``, a list), and optionally ``scale``,
    ``offset``, ``alignment`` and ``timestamp``. In the string form the topic ends at the
    first ``:`` (use the dict form for a topic with a colon in its name).
    """
    if spec is None:
        return []
    items = list(spec) if isinstance(spec, (list, tuple)) else [spec]
    if not items:
        raise ValueError(f"{what} is an empty list; give at least one 'TOPIC:FIELD'")
    out: list[Source] = []
    for item in items:
        if isinstance(item, str):
            topic, sep, fld = item.partition(":")
            if not (sep and topic.strip() and fld.strip()):
                raise ValueError(f"{what}: {item!r} is not 'TOPIC:FIELD' (e.g. '/joint_states:position[0:2]')")
            out.append(Source(topic.strip(), fld.strip()))
        elif isinstance(item, Mapping):
            unknown = sorted(set(item) - set(_SOURCE_KEYS))
            if unknown:
                raise ValueError(f"{what}: unknown key(s) {unknown}; a source takes {list(_SOURCE_KEYS)}")
            if "topic" not in item or ("field" in item) == ("fields" in item):
                raise ValueError(f"{what}: {dict(item)!r} needs 'topic' and one of 'field' or 'fields'")
            names = [item["field"]] if "field" in item else list(item["fields"])
            try:
                scale, offset = float(item.get("scale", 1.0)), float(item.get("offset", 0.0))
            except (TypeError, ValueError):
                raise ValueError(f"{what}: scale and offset must be numbers, got {dict(item)!r}") from None
            align = item.get("alignment")
            if align is not None and align not in ALIGNMENTS:
                raise ValueError(f"{what}: alignment must be one of {list(ALIGNMENTS)}, got {align!r}")
            stamp = item.get("timestamp")
            out += [Source(str(item["topic"]), str(n), scale, offset, align, stamp) for n in names]
        else:
            raise ValueError(f"{what}: expected 'TOPIC:FIELD', a dict or a list of them, got {item!r}")
    for s in out:
        parse_field(s.field)  # syntax errors now, before the file is read
        if s.timestamp not in (None, "log", "publish"):
            parse_field(s.timestamp)
    return out


@dataclass
class _Series:
    """The messages of one source: times t (ns, sorted), values (n, width), present (n,)."""

    source: Source
    t: np.ndarray
    values: np.ndarray
    present: np.ndarray


def _stamp_ns(message, decoded, spec: str) -> int:
    if spec == "log":
        return int(message.log_time)
    if spec == "publish":
        return int(message.publish_time)
    value = _resolve(decoded, parse_field(spec))
    if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
        return int(round(float(value) * 1e9))

    def part(*names):
        for n in names:
            v = value.get(n) if isinstance(value, Mapping) else getattr(value, n, None)
            if v is not None:
                return int(v)
        raise _PathError(f"{spec!r} is not a time stamp (seconds, or {{sec, nanosec | nsec}})")

    return part("sec") * 1_000_000_000 + part("nanosec", "nsec")


def _collect(path, reading: _Reading, channels, sources: list[Source], timestamp: str,
             optional: frozenset = frozenset()) -> dict[Source, _Series]:
    """Reads the sources' topics once and extracts each source's times and values.

    A source in `optional` may be missing from some messages (present False, value NaN).
    A value that is NaN, inf or beyond +-VALUE_LIMIT is a McapImportError naming the file,
    the topic, the field and the log time of the first such message (see `_bad_values`).
    """
    topics = sorted({s.topic for s in sources})
    for t in topics:
        if t not in channels:
            raise McapImportError(f"{path}: no topic {t!r}; fix: map a topic that exists "
                                  f"({_topics_text(channels)})")
    _check_encodings(path, {t: channels[t] for t in topics})
    by_topic: dict[str, list[Source]] = {}
    for s in sources:
        by_topic.setdefault(s.topic, []).append(s)
    tokens = {s: parse_field(s.field) for s in sources if s.field is not None}
    rows: dict[Source, tuple[list, list, list]] = {s: ([], [], []) for s in sources}
    bad: dict[Source, list] = {}  # [messages, first log time (ns), first bad value]
    counts = dict.fromkeys(topics, 0)
    for topic, message, decoded in reading.messages(topics, {channels[t]["message_encoding"] for t in topics}):
        counts[topic] += 1
        for s in by_topic[topic]:
            stamp = s.timestamp or timestamp
            times, values, present = rows[s]
            try:
                times.append(_stamp_ns(message, decoded, stamp))
            except _PathError as exc:
                raise _path_failure(path, channels, s, stamp, exc) from None
            if s.field is None:
                values.append(np.zeros(1))
                present.append(True)
                continue
            try:
                value = _resolve(decoded, tokens[s])
            except _PathError as exc:
                if s in optional:
                    values.append(np.full(1, np.nan))
                    present.append(False)
                    continue
                raise _path_failure(path, channels, s, s.field, exc) from None
            try:
                vec = np.asarray(value, dtype=np.float64).reshape(-1) * s.scale
            except (TypeError, ValueError):
                raise McapImportError(f"{path}: {s.label} holds {type(value).__name__} values, not "
                                      "numbers; fix: point the path at a number or a numeric array") from None
            if not np.all(np.isfinite(vec) & (np.abs(vec) <= VALUE_LIMIT)):
                first = vec[~(np.isfinite(vec) & (np.abs(vec) <= VALUE_LIMIT))][0]
                bad.setdefault(s, [0, int(message.log_time), float(first)])[0] += 1
            values.append(vec)
            present.append(True)
    if bad:
        s, (count, log_time, value) = min(bad.items(), key=lambda item: item[1][1])
        raise _bad_values(path, s, count, counts[s.topic], log_time, value)
    for t in topics:
        if counts[t] == 0:
            raise McapImportError(f"{path}: topic {t!r} has no messages; fix: map a topic with "
                                  f"messages ({_topics_text(channels)})")
    out = {}
    for s in sources:
        times, values, present = rows[s]
        widths = sorted({v.size for v, p in zip(values, present, strict=True) if p})
        if len(widths) > 1:
            raise McapImportError(f"{path}: {s.label} has varying sizes {widths} over the log; fix: "
                                  "select a fixed part by name, index or slice, e.g. position[name=shoulder,elbow] "
                                  "or position[0:2]")
        width = widths[0] if widths else 1
        if width == 0:
            raise McapImportError(f"{path}: {s.label} is empty in every message; fix: map a field "
                                  "that holds values")
        values = [v if p else np.full(width, np.nan) for v, p in zip(values, present, strict=True)]
        t = np.asarray(times, dtype=np.int64)
        order = np.argsort(t, kind="stable")
        out[s] = _Series(s, t[order], np.stack(values)[order], np.asarray(present, bool)[order])
    return out


def _bad_values(path, s: Source, count: int, total: int, log_time: int, value: float) -> McapImportError:
    """The error for a source whose messages hold NaN, inf or huge values (the earliest one)."""
    what = ("NaN or inf (or null)" if not math.isfinite(value) else
            f"values beyond +-{VALUE_LIMIT:g} (which overflow float64 once squared)")
    first = _seconds(log_time) + ("" if not math.isfinite(value) else f", value {value:g}")
    return McapImportError(
        f"{path}: field {s.field!r} of topic {s.topic!r} holds {what} in {count} of its {total} "
        f"messages, the first at log time {first}; fix: clean or drop those messages in the log "
        "(or map a field without them), then import again")


def _seconds(ns: int) -> str:
    """A time in ns as seconds with all nine decimals (log times are often epoch times)."""
    sign = "-" if ns < 0 else ""
    return f"{sign}{abs(ns) // 1_000_000_000}.{abs(ns) % 1_000_000_000:09d} s"


def _repeated_times(t: np.ndarray, new: np.ndarray, tol: int) -> np.ndarray:
    """Mask of the clock messages whose time is within `tol` of the message before it in
    the same segment (t sorted, ns; `new` marks the first message of each segment)."""
    return np.r_[False, np.diff(t) <= tol] & ~new


TIME_FIELD_RATIO = 2.0  # how far the time field's steps may stray from the clock's (median ratio)


def _check_time_field(path, field: Source, stamp: str, time: np.ndarray, t: np.ndarray,
                      new: np.ndarray, tol: int) -> None:
    """McapImportError unless the clock's time field (the time column, read as seconds)
    advances like the clock's own times: the median ratio of their steps between consecutive
    messages of a segment (where the clock advances by more than `tol`) must lie within
    [1 / TIME_FIELD_RATIO, TIME_FIELD_RATIO]. A field in ms (or of another clock) would
    otherwise give a sample period 1000 times too long, and a wrong discount, silently."""
    step = np.diff(t)
    within = ~new[1:] & (step > tol)
    if not within.any():
        return  # the clock does not advance within a segment: nothing to compare with
    d_clock = step[within] / 1e9
    d_field = np.diff(time)[within]
    ratio = float(np.median(d_field / d_clock))
    if 1.0 / TIME_FIELD_RATIO <= ratio <= TIME_FIELD_RATIO:
        return
    what = {"log": "log times", "publish": "publish times"}.get(stamp, f"time stamps {stamp!r}")
    raise McapImportError(
        f"{path}: field {field.field!r} of the clock topic {field.topic!r}, the time column (read as "
        f"seconds), advances {float(np.median(d_field)):.6g} s per message (median) while the "
        f"messages' {what} advance {float(np.median(d_clock)):.6g} s, a factor {ratio:.4g} apart, so "
        f"the sample period would be wrong; fix: if {field.field!r} is not seconds since the "
        f"episode start (e.g. ms), take the time from the {what} with data.mcap.time_field=null "
        f"(or convert the field to seconds in the log); if it is seconds and the {what} are off, "
        "import on the messages' own stamps (data.mcap.timestamp=header.stamp, or a field in seconds)")


def _warn_repeated(path, clock: Source, stamp: str, t: np.ndarray, repeated: np.ndarray,
                   done: str) -> None:
    """A DatasetWarning: how many clock messages repeat the time before them, and `done`
    (what the import did with them)."""
    what = {"log": "log time", "publish": "publish time"}.get(stamp, f"time stamp {stamp!r}")
    warnings.warn(
        f"{path}: {int(repeated.sum())} of {t.size} messages on the clock topic {clock.topic!r} have "
        f"the same {what} as the message before them (the first at {_seconds(int(t[repeated][0]))}); "
        f"{done}. Fix: import on the messages' own stamps (data.mcap.timestamp=header.stamp) if they "
        "have them, or record the log with distinct times", DatasetWarning, stacklevel=3)


def _path_failure(path, channels, s: Source, spec: str, exc: _PathError) -> McapImportError:
    schema = channels[s.topic]["schema"] or "no schema"
    fix = "pass a path that exists"
    if spec != s.field:
        fix = ("give this topic its own time stamp: {topic: ..., field: ..., timestamp: log}, or use "
               "data.mcap.timestamp=log")
    return McapImportError(f"{path}: a message on {s.topic!r} ({schema}) does not fit the field path "
                           f"{spec!r}: {exc.args[0]}; fix: {fix}")


def _sample(series: _Series, at: np.ndarray, seg: np.ndarray, seg_of: np.ndarray, alignment: str,
            tol: int) -> tuple[np.ndarray, np.ndarray]:
    """Values of a source at the times `at` (ns) of segments `seg`; returns (values, ok).

    zoh: the last message at or before the time (one within `tol` after it counts as at
    it); linear: the straight line between the messages around the time (a message within
    `tol` is taken as it is; no extrapolation). Only messages of the same segment are used.
    """
    t, n = series.t, series.t.size
    at = at + int(round(series.source.offset * 1e9))
    i0 = np.searchsorted(t, at + tol, side="right") - 1
    i0c = np.clip(i0, 0, n - 1)
    ok = (i0 >= 0) & (seg_of[i0c] == seg)
    v0 = series.values[i0c]
    if alignment == "zoh":
        return v0, ok
    exact = ok & (np.abs(t[i0c] - at) <= tol)
    i1 = np.clip(i0 + 1, 0, n - 1)
    ok_next = ok & (i0 + 1 < n) & (seg_of[i1] == seg)
    span = (t[i1] - t[i0c]).astype(np.float64)
    span = np.where(span > 0, span, 1.0)
    frac = ((at - t[i0c]).astype(np.float64) / span)[:, None]
    return np.where(exact[:, None], v0, v0 + frac * (series.values[i1] - v0)), exact | ok_next


def _window(series: _Series, t0: np.ndarray, t1: np.ndarray, seg: np.ndarray, seg_of: np.ndarray,
            hold: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index of the first message in [t0, t1) (shifted by the offset), else (hold) the last
    one before t0, of the same segment; returns (values, ok, index)."""
    t, n = series.t, series.t.size
    off = int(round(series.source.offset * 1e9))
    first = np.searchsorted(t, t0 + off, side="left")
    firstc = np.clip(first, 0, n - 1)
    inside = (first < n) & (t[firstc] < t1 + off)
    k = first
    if hold:
        k = np.where(inside, first, np.searchsorted(t, t0 + off, side="right") - 1)
    kc = np.clip(k, 0, n - 1)
    ok = (inside | hold) & (k >= 0) & (k < n) & (seg_of[kc] == seg)
    return series.values[kc], ok, kc


def _seconds_key(key: str, value: Any, kind: str, example: str) -> float:
    """data.mcap.`key` as seconds: a finite number that is positive (`kind` "a positive") or
    at least 0 ("a non-negative"); a ValueError naming the key and the fix otherwise (a bool
    is not taken as 1 s; a string must spell a number)."""
    seconds = math.nan
    if isinstance(value, (int, float, np.integer, np.floating, str)) and not isinstance(value, (bool, np.bool_)):
        with contextlib.suppress(ValueError):
            seconds = float(value)
    if not (math.isfinite(seconds) and (seconds > 0 or (seconds == 0 and kind == "a non-negative"))):
        raise ValueError(f"data.mcap.{key} must be {kind} number of seconds, got {value!r}; fix: set "
                         f"data.mcap.{key} to one ({example})")
    return seconds


IMPORT_KEYS = ("observation", "action", "cost", "sample_period", "alignment", "episode",
               "episode_gap", "terminated", "timestamp", "time_tolerance", "observation_topic",
               "action_topic", "cost_topic", "observation_field", "action_field", "cost_field",
               "episode_field", "time_field", "terminated_field")


def import_mcap(path: str | os.PathLike, *, observation=None, action=None, cost=None,
                sample_period: float | None = None, alignment: str = "zoh", episode: str | None = None,
                episode_gap: float | None = None, terminated=None, timestamp: str = "log",
                time_tolerance: float = 1e-6, observation_topic: str | None = None,
                action_topic: str | None = None, cost_topic: str | None = None,
                observation_field: str | None = None, action_field: str | None = None,
                cost_field: str | None = None, episode_field: str | None = "episode",
                time_field: str | None = "time", terminated_field: str | None = "terminated",
                **unknown) -> Transitions:
    """Turn a recorded log (JSON or ROS 2 CDR messages) into transitions (y_n, u_n, j_n, y_n+1).

    observation, action, cost : each a source ``"TOPIC:FIELD"``, a dict ``{topic, field |
        fields, scale, offset, alignment, timestamp}``, or a list of them. The observation
        and action are the concatenation of their sources, the cost the sum of its sources'
        values. Field paths take dots, indices, slices and names (``joints.0.position``,
        ``position[0:3]``, ``velocity[1]``, ``position[name=elbow]``; see parse_field). Default: our own topics ``/observation:values``,
        ``/command:values``, ``/cost:value``, or the ``*_topic`` / ``*_field`` pairs.
    sample_period : None (event mode) or seconds (grid mode).
        Event mode: each message of the first observation source's topic (the clock) is
        one reading; other observation sources are read at the reading times by
        `alignment`; the command of transition n is the first one in [t_n, t_n+1), else
        the one held from before; its cost the first cost message in [t_n, t_n+1).
        Grid mode: every source is read at t_k = t_0 + k * sample_period of each episode by
        `alignment`; t_0 is the first time every source has a value; the grid ends at the
        clock's last message of the episode (earlier for a linear source that ends first).
    alignment : "zoh" (default: the last message at or before t, held) or "linear" (the
        line between the messages before and after t; no extrapolation).
    episode : None, ``"TOPIC"`` (each message on it starts an episode) or ``"TOPIC:FIELD"``
        (an episode starts where the value changes). None: the clock messages'
        ``episode_field`` when all have it, else a pause of the clock longer than
        `episode_gap` (default 5 x its median message period). Episodes keep the ids a
        field gives them (integers within +-2**53; see `_episode_ids` for an episode the
        import splits); episodes from a topic, pauses or labels that are not integers are
        numbered 0, 1, ... in log order.
    terminated : None or one flag source; transition n is terminal when the flag, read at
        t_n+1, is true and was false at t_n; rows that start while it is true are dropped.
        None: the ``terminated_field`` of the transition's cost message, when present.
    timestamp : "log" (default), "publish", or a field path such as ``header.stamp``
        ({sec, nanosec}) or one holding seconds.
    time_tolerance : seconds; a message this close after a sample time counts as at it.

    A new episode also starts after a terminal transition and where a transition had to be
    dropped (a missing value), so each episode is one unbroken sequence of readings. `time`
    is ``step * sample_period`` in grid mode; in event mode the clock's ``time_field`` when
    all messages have it (in seconds: a McapImportError if its median step is not within a
    factor 2 of the clock's own times', see `_check_time_field`), else the time since the
    episode's first reading. The last transition of each episode is truncated unless
    terminated; in event mode a file of `write_mcap` (topics of schemas lwlspi.Observation
    and lwlspi.Cost) gives back its own steps and truncated flags instead, so an export
    imports bit-identically. No hidden state is recorded.
    Clock messages at the time of the one before them (within `time_tolerance`) give a
    `DatasetWarning` with their count: in event mode each such reading is dropped with the
    transitions into and out of it (a transition needs a positive time step), splitting its
    episode; in grid mode the last message at a time is the one read. Errors are
    `McapImportError` (a `DatasetError`) naming the file, the topic or field and what exists
    there; a NaN, inf or null value names the topic, the field and the log time of the first
    message holding one.
    """
    if unknown:
        raise McapImportError(f"{path}: unknown MCAP import key(s) {sorted(unknown)}; fix: use only "
                              f"{', '.join(IMPORT_KEYS)} (data.mcap, docs/datasets.md)")
    try:
        obs_src = parse_sources(observation, "data.mcap.observation") or [
            Source(observation_topic or TOPIC_OBSERVATION, observation_field or "values")]
        act_src = parse_sources(action, "data.mcap.action") or [
            Source(action_topic or TOPIC_COMMAND, action_field or "values")]
        cost_src = parse_sources(cost, "data.mcap.cost") or [
            Source(cost_topic or TOPIC_COST, cost_field or "value")]
        term_src = parse_sources(terminated, "data.mcap.terminated")
        if len(term_src) > 1:
            raise ValueError("data.mcap.terminated takes one 'TOPIC:FIELD' flag")
        if alignment not in ALIGNMENTS:
            raise ValueError(f"data.mcap.alignment must be one of {list(ALIGNMENTS)}, got {alignment!r}")
        if timestamp not in ("log", "publish"):
            parse_field(timestamp)
        if sample_period is not None:
            sample_period = _seconds_key("sample_period", sample_period, "a positive", "e.g. 0.025 for 40 Hz")
        ep_src = None
        if episode is not None:
            ep_topic, _, ep_field = str(episode).partition(":")
            ep_src = Source(ep_topic.strip(), ep_field.strip() or None)
            if ep_src.field is not None:
                parse_field(ep_src.field)
        tol = int(round(_seconds_key("time_tolerance", time_tolerance, "a non-negative",
                                     "e.g. 1e-6, the default") * 1e9))
        gap_s = None if episode_gap is None else _seconds_key(
            "episode_gap", episode_gap, "a positive", "e.g. 1.0, or null for 5 x the clock's median period")
    except (TypeError, ValueError) as exc:
        fix = "" if "; fix: " in str(exc) else "; fix: see the data.mcap keys in docs/datasets.md"
        raise McapImportError(f"{path}: {exc}{fix}") from None

    reading = _Reading(path)
    channels = reading.channels()
    clock = obs_src[0]
    main = list(dict.fromkeys(obs_src + act_src + cost_src + term_src))
    legacy = {}
    if ep_src is None and episode_field:
        legacy["episode"] = Source(clock.topic, episode_field, timestamp=clock.timestamp)
    if sample_period is None and time_field:
        legacy["time"] = Source(clock.topic, time_field, timestamp=clock.timestamp)
    if not term_src and terminated_field:
        c = cost_src[0]
        legacy["terminated"] = Source(c.topic, terminated_field, 1.0, c.offset, c.alignment, c.timestamp)
    if sample_period is None and _written_by_us(channels, clock, cost_src[0]):
        # a file of write_mcap: its steps and truncated flags come back as they were written
        # (a cropped log's steps 3, 5, ...; an episode's last row that is not truncated)
        c = cost_src[0]
        legacy["step"] = Source(clock.topic, "step", timestamp=clock.timestamp)
        legacy["truncated"] = Source(c.topic, "truncated", 1.0, c.offset, c.alignment, c.timestamp)
    extra = [ep_src] if ep_src is not None else []
    series = _collect(path, reading, channels, list(dict.fromkeys(main + extra + list(legacy.values()))),
                      timestamp, optional=frozenset(legacy.values()))
    for name, s in list(legacy.items()):  # a legacy field counts only where every message has it
        if s in series and not series[s].present.all():
            legacy.pop(name)
    if term_src and series[term_src[0]].values.shape[1] != 1:
        s = term_src[0]
        raise McapImportError(f"{path}: data.mcap.terminated {s.label!r} holds "
                              f"{series[s].values.shape[1]} values per message, not one flag; fix: "
                              f"select one entry (e.g. '{s.topic}:{s.field}[0]') or map a boolean field")

    # ---- segments on the clock: episode topic, episode field, or pauses
    t_clock = series[clock].t
    if t_clock.size < 2:
        raise McapImportError(f"{path}: topic {clock.topic!r} has {t_clock.size} message(s), too few "
                              "for one transition; fix: map the observation topic of a longer log")
    ids = None  # (the label of each segment, where it comes from) when the log numbers its episodes
    if ep_src is not None:
        e = series[ep_src]
        i = np.searchsorted(e.t, t_clock + tol, side="right") - 1
        if ep_src.field is None:
            label = i[:, None].astype(np.float64)
        else:
            label = np.where(i[:, None] >= 0, e.values[np.clip(i, 0, None)], -np.inf)
        new = np.r_[True, np.any(label[1:] != label[:-1], axis=1)]
        if ep_src.field is not None:
            ids = (label, f"field {ep_src.field!r} of topic {ep_src.topic!r}")
    elif "episode" in legacy:
        label = series[legacy["episode"]].values
        new = np.r_[True, np.any(label[1:] != label[:-1], axis=1)]
        ids = (label, f"field {episode_field!r} of topic {clock.topic!r}")
    else:
        dt = np.diff(t_clock) / 1e9
        gap = gap_s if gap_s is not None else 5.0 * float(np.median(dt))
        new = np.r_[True, dt > gap]
    first = np.flatnonzero(new)
    if ids is not None:  # one id per segment: a scalar label, else none
        ids = (ids[0][first, 0] if ids[0].shape[1] == 1 else np.full(first.size, np.nan), ids[1])
    seg_start = t_clock[first]
    seg_end = t_clock[np.r_[first[1:] - 1, t_clock.size - 1]]
    seg_of = {s: np.searchsorted(seg_start, series[s].t, side="right") - 1 for s in series}
    repeated = _repeated_times(t_clock, new, tol)  # clock messages at the time of the one before
    clock_stamp = clock.timestamp or timestamp

    def align(s: Source) -> str:
        return s.alignment or alignment

    if sample_period is None:
        # ---- event mode: the clock's messages are the readings
        seg_r = np.cumsum(new) - 1
        at = t_clock
        n = np.flatnonzero(seg_r[1:] == seg_r[:-1])  # transition n: reading n -> n + 1
        ok = np.ones(n.size, bool)
        if repeated.any():  # a reading at a repeated time has no time step of its own
            stuck = repeated[n] | repeated[n + 1]
            ok &= ~stuck
            _warn_repeated(path, clock, clock_stamp, t_clock, repeated,
                           "a transition needs a positive time step, so each of these readings was "
                           f"dropped with the transitions into and out of it ({int(stuck.sum())} "
                           "transitions) and its episode split there")
        obs_parts = []
        for s in obs_src:
            if s.topic == clock.topic and s.timestamp == clock.timestamp and s.offset == 0:
                v, good = series[s].values, np.ones(at.size, bool)
            else:
                v, good = _sample(series[s], at, seg_r, seg_of[s], align(s), tol)
            obs_parts.append(v)
            ok &= good[n] & good[n + 1]
        y_all = np.concatenate(obs_parts, axis=1)
        t0, t1, seg = at[n], at[n + 1], seg_r[n]
        acts = []
        for s in act_src:
            v, good, _ = _window(series[s], t0, t1, seg, seg_of[s], hold=True)
            acts.append(v)
            ok &= good
        j = np.zeros(n.size)
        k_cost = None
        for s in cost_src:
            v, good, k = _window(series[s], t0, t1, seg, seg_of[s], hold=False)
            j = j + v.sum(axis=1)
            ok &= good
            k_cost = k if k_cost is None else k_cost
        if term_src:
            f, good = _sample(series[term_src[0]], at, seg_r, seg_of[term_src[0]], "zoh", tol)
            f = (f[:, 0] != 0) & good
            terminated, ok = f[n + 1] & ~f[n], ok & ~f[n]
        elif "terminated" in legacy:
            terminated = series[legacy["terminated"]].values[k_cost, 0] != 0
        else:
            terminated = np.zeros(n.size, bool)
        time = None  # without a time field: the seconds since the first reading of the episode
        if "time" in legacy:
            time_all = series[legacy["time"]].values[:, 0]
            _check_time_field(path, legacy["time"], clock_stamp, time_all, t_clock, new, tol)
            time = time_all[n]
        steps = series[legacy["step"]].values[n, 0] if "step" in legacy else None
        truncated = series[legacy["truncated"]].values[k_cost, 0] != 0 if "truncated" in legacy else None
        y, y_next, u = y_all[n], y_all[n + 1], np.concatenate(acts, axis=1)
        return _finish(path, n, seg, ok, y, u, j, y_next, terminated, time=time, dt=None,
                       ids=ids, at=at[n], steps=steps, truncated=truncated)

    # ---- grid mode: every source read at t_0 + k * sample_period of each segment
    dt_ns = sample_period * 1e9
    grid_t, grid_seg, grid_k = [], [], []
    for e in range(seg_start.size):
        t0, t_end = seg_start[e], seg_end[e]
        for s in main:
            m = seg_of[s] == e
            if not m.any():
                t0 = None
                break
            off = int(round(s.offset * 1e9))
            t0 = max(t0, int(series[s].t[m][0]) - off)
            if align(s) == "linear":
                t_end = min(t_end, int(series[s].t[m][-1]) - off)
        if t0 is None or t_end < t0:
            continue
        count = int(math.floor((t_end - t0 + tol) / dt_ns)) + 1
        k = np.arange(count, dtype=np.int64)
        grid_t.append(t0 + np.round(k * dt_ns).astype(np.int64))
        grid_seg.append(np.full(count, e))
        grid_k.append(k)
    if not grid_t:
        raise McapImportError(f"{path}: no time at which every source has a value; fix: check the "
                              "topics and their times (data.mcap.observation, action, cost)")
    at, seg_g = np.concatenate(grid_t), np.concatenate(grid_seg)
    if repeated.any():
        _warn_repeated(path, clock, clock_stamp, t_clock, repeated,
                       "on the sample-period grid the last message at a repeated time is the one "
                       "read at it, the others are ignored")

    def read(sources: list[Source]):
        vals, good = [], np.ones(at.size, bool)
        for s in sources:
            v, g = _sample(series[s], at, seg_g, seg_of[s], align(s), tol)
            vals.append(v)
            good &= g
        return np.concatenate(vals, axis=1), good

    y_all, ok_y = read(obs_src)
    u_all, ok_u = read(act_src)
    j_all, ok_j = read(cost_src)
    n = np.flatnonzero(seg_g[1:] == seg_g[:-1])
    ok = ok_y[n] & ok_y[n + 1] & ok_u[n] & ok_j[n]
    if term_src:
        f, good = _sample(series[term_src[0]], at, seg_g, seg_of[term_src[0]], "zoh", tol)
        f = (f[:, 0] != 0) & good
        terminated, ok = f[n + 1] & ~f[n], ok & ~f[n]
    elif "terminated" in legacy:
        s = legacy["terminated"]
        f, good = _sample(series[s], at, seg_g, seg_of[s], "zoh", tol)
        terminated = (f[n, 0] != 0) & good[n]
    else:
        terminated = np.zeros(n.size, bool)
    return _finish(path, n, seg_g[n], ok, y_all[n], u_all[n], j_all[n].sum(axis=1), y_all[n + 1],
                   terminated, time=None, dt=sample_period, ids=ids, at=at[n])


def _finish(path, n, seg, ok, y, u, j, y_next, terminated, *, time, dt, ids=None,
            at=None, steps=None, truncated=None) -> Transitions:
    """Keeps the rows `ok`; a new episode starts at a new segment, after a dropped row and
    after a terminal one. Steps count within the episode, unless `steps` (a file of
    write_mcap: the step of each row) holds integers that increase within every episode;
    time = step * dt if dt is given, else `time` (the file's time field), else the seconds
    since the episode's first row (`at`: the time of each row, ns). The last row of each
    episode is truncated unless terminal, unless `truncated` gives the flags (a file of
    write_mcap). Episodes are numbered 0, 1, ... in log order, or by the log's own ids when
    `ids` (the label of each segment, where it comes from) holds them (see `_episode_ids`)."""
    if not ok.any():
        raise McapImportError(f"{path}: no transition has an observation, a command and a cost "
                              "(each needs a message in the same episode); fix: check the topics, "
                              "offsets and data.mcap.sample_period")
    keep = np.flatnonzero(ok)
    n, seg, terminated = n[keep], seg[keep], np.asarray(terminated, bool)[keep]
    starts = np.r_[True, (seg[1:] != seg[:-1]) | (n[1:] != n[:-1] + 1) | terminated[:-1]]
    episode = np.cumsum(starts) - 1
    if ids is not None:
        episode = _episode_ids(path, episode, seg[starts], ids, np.asarray(at)[keep][starts])
    first = np.maximum.accumulate(np.where(starts, np.arange(n.size), 0))
    step = np.arange(n.size) - first
    if steps is not None:
        given = np.asarray(steps, dtype=np.float64)[keep]
        whole = np.all((given == np.round(given)) & (given >= 0) & (given <= ID_LIMIT))
        if whole and np.all(np.diff(given)[~starts[1:]] > 0):
            step = given.astype(np.int64)
    last = np.r_[starts[1:], True]
    if dt is not None:
        time = step * float(dt)
    elif time is not None:
        time = np.asarray(time, dtype=np.float64)[keep]
    else:
        t_ns = np.asarray(at, dtype=np.int64)[keep]
        time = (t_ns - t_ns[first]) / 1e9
    flags = last & ~terminated if truncated is None else np.asarray(truncated, bool)[keep]
    width = np.empty((n.size, 0))
    return Transitions(
        episode=episode.astype(np.int64), step=step.astype(np.int64), time=time, state=width,
        observation=y[keep], action=u[keep], cost=np.asarray(j, dtype=np.float64)[keep],
        next_state=width.copy(), next_observation=y_next[keep], terminated=terminated,
        truncated=flags,
    )


def _written_by_us(channels, clock: Source, cost: Source) -> bool:
    """Whether the clock and the cost topics are those of a file of `write_mcap` (schemas
    lwlspi.Observation and lwlspi.Cost), whose step and truncated fields are read back."""
    def schema(topic: str) -> str:
        return (channels.get(topic) or {}).get("schema", "")

    return schema(clock.topic) == OBSERVATION_SCHEMA["title"] and schema(cost.topic) == COST_SCHEMA["title"]


ID_LIMIT = 2**53  # fields are read as float64, which holds every integer up to this exactly


def _episode_ids(path, number: np.ndarray, ep_seg: np.ndarray, ids, t_first: np.ndarray) -> np.ndarray:
    """The episode of each row by the log's own ids (an episode field or TOPIC:FIELD).

    number : the episode of each row numbered 0, 1, ...; ep_seg : the segment of each episode;
    ids : (the label of each segment, where it comes from); t_first : the time (ns) of each
    episode's first row. An episode that is a segment of the log, or the first part of one,
    keeps the segment's label when that is an integer within +-ID_LIMIT not kept by an
    earlier segment. Every other episode (a later part of a segment the import split, a
    segment without such an id) is numbered from the largest id kept + 1 on, in log order,
    with a DatasetWarning. When no segment has such an id (labels that are not integers),
    the numbering 0, 1, ... stays.
    """
    label, what = ids
    lab = label[ep_seg]
    integral = np.isfinite(lab) & (np.abs(lab) <= ID_LIMIT)
    integral[integral] = lab[integral] == np.round(lab[integral])
    first_part = np.r_[True, ep_seg[1:] != ep_seg[:-1]]
    out = np.zeros(ep_seg.size, np.int64)
    kept = np.zeros(ep_seg.size, bool)
    used: set[int] = set()
    for k in np.flatnonzero(integral & first_part):
        if int(lab[k]) not in used:
            used.add(int(lab[k]))
            out[k], kept[k] = int(lab[k]), True
    if not used:
        return number
    fresh = np.flatnonzero(~kept)
    if fresh.size:
        start = max(used) + 1
        out[fresh] = start + np.arange(fresh.size)
        k = int(fresh[0])
        if math.isinf(lab[k]) and lab[k] < 0:
            why = "starts before the first message of the episode topic"
        elif not integral[k]:
            why = f"has the label {lab[k]:g}, not an integer within +-2**53"
        elif not first_part[k]:
            why = (f"is a later part of episode {int(lab[k])}, which the import split (after a dropped "
                   "or a terminal transition, or at a repeated time)")
        else:
            why = f"has the id {int(lab[k])} of an earlier episode"
        warnings.warn(
            f"{path}: {fresh.size} of the {ep_seg.size} imported episodes cannot keep their id from "
            f"the {what} and are numbered from {start} on, in log order (the first, at "
            f"{_seconds(int(t_first[k]))}, {why}); the others keep their ids",
            DatasetWarning, stacklevel=4)
    return out[number]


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


def main(argv: list[str] | None = None) -> int:
    """``lwlspi-mcap`` / ``python -m pipeline.data.mcap_io``: 0 on success; 2 and one line
    ``error: <problem>; fix: <fix>`` on stderr for a bad input or output path (nothing written)."""
    from pipeline.errors import one_line_warnings

    one_line_warnings()
    parser = argparse.ArgumentParser(prog="python -m pipeline.data.mcap_io", description=__doc__.split("\n")[0])
    parser.add_argument("--sample", metavar="PATH", help="write the pendulum sample MCAP file")
    parser.add_argument("--dataset", metavar="PARQUET", help="export a dataset's episodes ...")
    parser.add_argument("--out", metavar="MCAP", help="... to this MCAP file")
    args = parser.parse_args(argv)
    if not (args.sample or (args.dataset and args.out)):
        parser.error("give --sample PATH, or --dataset PARQUET --out MCAP")
    out = args.sample or args.out
    try:
        print(write_sample(out) if args.sample else export_dataset(args.dataset, out))
    except DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the output path: a missing permission, a folder in the way, a full disk
        print(f"error: {out}: cannot write the MCAP file ({exc.strerror or exc}); fix: pass a "
              "writable file path", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    # the importable module, not __main__, so errors and classes are the same everywhere
    from pipeline.data import mcap_io

    raise SystemExit(mcap_io.main())
