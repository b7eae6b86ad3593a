"""MCAP flight logs with Foxglove's JSON schemas, so a rollout opens and plays in Foxglove.

Poses go out as `foxglove.PoseInFrame`, camera frames as `foxglove.CompressedImage` (JPEG,
base64 in JSON as Foxglove's JSON encoding expects for bytes), and per-step scalars as a
small `singer.StepInfo` schema. Log times are simulated time, never wall time, so the same
rollout gives the same bytes.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np

_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}

POSE_IN_FRAME_SCHEMA = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}},
    },
}
COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}
STEP_INFO_SCHEMA = {
    "title": "singer.StepInfo",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "command": {"type": "array", "items": {"type": "number"}},
        "values": {"type": "object", "additionalProperties": {"type": "number"}},
    },
}


def _stamp(t_s: float) -> dict:
    ns = int(round(t_s * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def encode_jpeg(rgb: np.ndarray, quality: int = 85) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


class FlightLog:
    """Writes one MCAP file; episodes are separated by topic prefix (`/<episode>/pose`...)."""

    def __init__(self, path: str | Path):
        from mcap.writer import Writer

        self._file = open(path, "wb")
        self._writer = Writer(self._file)
        # A fixed library string keeps the bytes independent of the mcap package version.
        self._writer.start(profile="", library="singer")
        self._schemas = {
            name: self._writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema, sort_keys=True).encode())
            for name, schema in (
                ("foxglove.PoseInFrame", POSE_IN_FRAME_SCHEMA),
                ("foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA),
                ("singer.StepInfo", STEP_INFO_SCHEMA),
            )
        }
        self._channels: dict[str, int] = {}
        self._sequence = 0

    def _channel(self, topic: str, schema: str) -> int:
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schemas[schema])
        return self._channels[topic]

    def _write(self, topic: str, schema: str, t_s: float, message: dict) -> None:
        ns = int(round(t_s * 1e9))
        self._sequence += 1
        self._writer.add_message(self._channel(topic, schema), log_time=ns, publish_time=ns,
                                 data=json.dumps(message, sort_keys=True).encode(), sequence=self._sequence)

    def pose(self, topic: str, t_s: float, position, quat_wxyz, frame_id: str = "world") -> None:
        p = [float(v) for v in position]
        w, x, y, z = (float(v) for v in quat_wxyz)
        self._write(topic, "foxglove.PoseInFrame", t_s, {
            "timestamp": _stamp(t_s), "frame_id": frame_id,
            "pose": {"position": {"x": p[0], "y": p[1], "z": p[2]},
                     "orientation": {"x": x, "y": y, "z": z, "w": w}},
        })

    def image(self, topic: str, t_s: float, rgb: np.ndarray, frame_id: str = "camera") -> None:
        self._write(topic, "foxglove.CompressedImage", t_s, {
            "timestamp": _stamp(t_s), "frame_id": frame_id, "format": "jpeg",
            "data": base64.b64encode(encode_jpeg(rgb)).decode("ascii"),
        })

    def step_info(self, topic: str, t_s: float, command, **values: float) -> None:
        self._write(topic, "singer.StepInfo", t_s, {
            "timestamp": _stamp(t_s), "command": [float(c) for c in command],
            "values": {k: float(v) for k, v in sorted(values.items())},
        })

    def close(self) -> None:
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> "FlightLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def summarize(path: str | Path) -> dict:
    """Channels with their schema and message count: what `singer show` prints for MCAP."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = summary.statistics.channel_message_counts if summary and summary.statistics else {}
        return {
            "channels": [
                {"topic": ch.topic, "schema": summary.schemas[ch.schema_id].name, "messages": int(counts.get(cid, 0))}
                for cid, ch in sorted(summary.channels.items())
            ]
        }
