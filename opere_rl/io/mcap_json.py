"""The two JSON channels of the MCAP files: planner decisions and detections.

Their JSON Schemas and the encoders/decoders between :class:`~opere_rl.messages.Decision` /
:class:`~opere_rl.messages.Detections` and JSON payloads (NaN as null). Part of :mod:`opere_rl.io.mcap`.
"""

from __future__ import annotations

import json
import math

import numpy as np

from opere_rl.keys import NUM_CANDIDATE_FEATURES
from opere_rl.messages import Decision, Detection, Detections


# The schema names of the two JSON channels.
DECISION_SCHEMA = "opere_rl/Decision"
DETECTIONS_SCHEMA = "opere_rl/Detections"
_NUMBERS = {"type": "array", "items": {"type": ["number", "null"]}}
#: Schema name -> the JSON Schema registered for that channel.
JSON_SCHEMAS = {
    DECISION_SCHEMA: {
        "title": DECISION_SCHEMA,
        "description": "A global-planner decision: candidate viewpoints (robot frame), validity, choice, "
        "behaviour probabilities (null: NaN)",
        "type": "object",
        "properties": {
            "candidates": {"type": "array", "items": _NUMBERS},
            "mask": {"type": "array", "items": {"type": "boolean"}},
            "action": {"type": "integer"},
            "probs": _NUMBERS,
            "end": {"type": ["string", "null"], "enum": ["terminated", "truncated", None]},
        },
        "required": ["candidates", "mask", "action", "probs"],
    },
    DETECTIONS_SCHEMA: {
        "title": DETECTIONS_SCHEMA,
        "description": "Objects detected at this time, world positions (null: unknown)",
        "type": "object",
        "properties": {
            "objects": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "object_id": {"type": "integer"},
                        "label": {"type": "string"},
                        "x": {"type": ["number", "null"]},
                        "y": {"type": ["number", "null"]},
                    },
                    "required": ["object_id", "label", "x", "y"],
                },
            }
        },
        "required": ["objects"],
    },
}


def _json_numbers(array: np.ndarray) -> list:
    """Nested lists of Python floats, NaN as None (JSON has no NaN)."""
    array = np.asarray(array)
    return np.where(np.isnan(array), None, array.astype(object)).tolist()


def _json_float(value: float | None) -> float:
    return math.nan if value is None else float(value)


def encode_decision(decision: Decision, stamp_ns: int) -> bytes:
    """``decision`` as the JSON payload of a Decision channel message (NaN as null)."""
    record = {
        "candidates": _json_numbers(np.asarray(decision.candidates, dtype=np.float32)),
        "mask": np.asarray(decision.mask, dtype=bool).tolist(),
        "action": int(decision.action),
        "probs": _json_numbers(np.asarray(decision.probs, dtype=np.float32)),
    }
    if decision.end is not None:
        record["end"] = decision.end
    return json.dumps(record, allow_nan=False).encode()


def decode_decision(payload: bytes, stamp: float) -> Decision:
    """Candidates float32 [K, F] (F = NUM_CANDIDATE_FEATURES when K = 0), mask bool [K], probs float32 [K']."""
    record = json.loads(payload)
    mask = np.array(record["mask"], dtype=bool).reshape(-1)
    candidates = np.array(record["candidates"], dtype=np.float32)
    candidates = candidates.reshape(len(mask), -1) if len(mask) else candidates.reshape(0, NUM_CANDIDATE_FEATURES)
    probs = np.array(record["probs"], dtype=np.float32).reshape(-1)
    return Decision(stamp, candidates, mask, int(record["action"]), probs, record.get("end"))


def encode_detections(detections: Detections, stamp_ns: int) -> bytes:
    """``detections`` as the JSON payload of a Detections channel message (NaN as null)."""
    objects = [
        {"object_id": int(o.object_id), "label": o.label, "x": _json_numbers(o.x), "y": _json_numbers(o.y)}
        for o in detections.objects
    ]
    return json.dumps({"objects": objects}, allow_nan=False).encode()


def decode_detections(payload: bytes, stamp: float) -> Detections:
    """The Detections of a Detections channel payload (null positions as NaN)."""
    objects = json.loads(payload)["objects"]
    return Detections(
        stamp,
        tuple(
            Detection(int(o["object_id"]), str(o["label"]), _json_float(o["x"]), _json_float(o["y"])) for o in objects
        ),
    )
