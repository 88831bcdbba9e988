"""JSON encoding of recorder payloads and the JSON Schema derived from a topic's first payload.

Foxglove needs a ``jsonschema`` schema of ``"type": "object"`` for a ``json`` channel; deriving it from the
first payload means callers never write schemas by hand. Values are made JSON-safe here (numpy scalars and
arrays, bytes, tuples); non-finite floats become ``null`` because JSON has no NaN and Foxglove rejects it.
"""

from __future__ import annotations

import json
import re
from typing import Any

import numpy as np


def _default(obj: Any) -> Any:
    """json.dumps fallback for the non-JSON types the control loop naturally produces."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, bytes | bytearray | memoryview):
        return list(bytes(obj))
    if isinstance(obj, set | frozenset):
        return sorted(obj)
    raise TypeError(f"value of type {type(obj).__name__} is not JSON-serialisable")


# The stdlib path: one encoder for every payload (json.dumps with these options builds a new JSONEncoder per
# call). It writes a non-finite float as the bare token NaN / Infinity / -Infinity, which the pattern below
# finds outside strings.
_ENCODER = json.JSONEncoder(default=_default, separators=(",", ":"))
_NONFINITE = re.compile(r'"(?:[^"\\]|\\.)*"|-?Infinity|NaN')


def _null_if_token(m: re.Match) -> str:
    text = m.group()
    return text if text[0] == '"' else "null"


def _encode_stdlib(payload: dict) -> bytes:
    text = _ENCODER.encode(payload)
    if "NaN" in text or "Infinity" in text:
        # a non-finite float (or those letters inside a string): its tokens become null, strings stay as they are
        text = _NONFINITE.sub(_null_if_token, text)
    return text.encode("utf-8")


try:  # orjson: the same JSON values ~15x faster (the writer process encodes ~7 payloads a tick)
    import orjson

    # numpy values go through _default as with the stdlib (orjson's own numpy path writes a float32 as its
    # float32 text, 0.1, where float() gives 0.10000000149011612)
    _orjson_dumps = orjson.dumps
except ImportError:  # pragma: no cover - orjson is a dependency; the stdlib path gives the same values
    _orjson_dumps = None


def encode_json(payload: dict) -> bytes:
    """Serialise one payload to compact UTF-8 JSON (strict: NaN/inf written as null).

    With orjson (a dependency) numbers are written as its shortest text that reads back as the same float
    (``0.00001`` where the stdlib writes ``1e-05``); what orjson does not take (an integer beyond 64 bits, a
    non-string key, a numpy array of an unsupported dtype) goes through the stdlib encoder, which reads back
    to the same values."""
    if _orjson_dumps is not None:
        try:
            return _orjson_dumps(payload, default=_default)
        except TypeError:  # orjson.JSONEncodeError: the stdlib encoder decides (and raises what it raises)
            pass
    return _encode_stdlib(payload)


def _type_of(value: Any) -> dict:
    # bool before int: bool is a subclass of int in Python.
    if isinstance(value, bool | np.bool_):
        return {"type": "boolean"}
    if isinstance(value, int | np.integer):
        return {"type": "integer"}
    if isinstance(value, float | np.floating):
        # Non-finite floats are written as null, so the field is "number or null".
        return {"type": ["number", "null"]}
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, dict):
        return object_schema(value)
    if isinstance(value, list | tuple | np.ndarray | bytes | bytearray):
        seq = list(value) if not isinstance(value, np.ndarray) else value.tolist()
        out: dict = {"type": "array"}
        if seq:
            out["items"] = _type_of(seq[0])
        return out
    # None or anything else: leave the type open rather than guess wrongly.
    return {}


def object_schema(payload: dict, title: str | None = None) -> dict:
    """A JSON Schema (``"type": "object"``) describing the keys and value types of ``payload``."""
    schema: dict = {"type": "object", "properties": {str(k): _type_of(v) for k, v in payload.items()}}
    if title:
        schema["title"] = title
    return schema


def schema_bytes(payload: dict, title: str) -> bytes:
    return json.dumps(object_schema(payload, title), separators=(",", ":"), sort_keys=True).encode("utf-8")
