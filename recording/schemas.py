"""JSON schemas of the project's messages, derived from their dataclasses.

Two uses: the schema of each raw channel (``message_encoding`` ``msgpack``:
the payload exactly as it went over Zenoh) and of each JSON channel (the
same fields as JSON, for Foxglove's plots and raw-message panels). Bytes
fields exist only in msgpack (a Frame's ``data``); JSON channels never carry
them.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, get_type_hints

from common.messages import Message

SCHEMA_PREFIX = "aav."  # schema names: aav.Frame, aav.VehicleState, ...

_TYPES: dict[Any, dict] = {
    bool: {"type": "boolean"},
    int: {"type": "integer"},
    float: {"type": "number"},
    str: {"type": "string"},
    bytes: {"type": "string", "contentEncoding": "binary", "description": "msgpack bin"},
    list[float]: {"type": "array", "items": {"type": "number"}},
    list[str]: {"type": "array", "items": {"type": "string"}},
    list[list[float]]: {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
    dict[str, float]: {"type": "object", "additionalProperties": {"type": "number"}},
}


@dataclass(frozen=True)
class JsonSchema:
    """A schema record: its name and its JSON Schema text."""

    name: str
    text: str


@lru_cache(maxsize=None)
def message_schema(cls: type[Message]) -> JsonSchema:
    """The JSON Schema of one message type (every field, with its type)."""
    hints = get_type_hints(cls)
    props = {f.name: dict(_TYPES[hints[f.name]]) for f in dataclasses.fields(cls)}
    doc = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": cls.KIND,
           "description": (cls.__doc__ or cls.KIND).strip().splitlines()[0], "type": "object",
           "properties": props}
    return JsonSchema(SCHEMA_PREFIX + cls.KIND, json.dumps(doc, sort_keys=True))


def object_schema(name: str, fields: dict[str, str]) -> JsonSchema:
    """The schema of a small JSON record of our own: ``fields`` name -> JSON type."""
    doc = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": name, "type": "object",
           "properties": {k: {"type": t} for k, t in fields.items()}}
    return JsonSchema(SCHEMA_PREFIX + name, json.dumps(doc, sort_keys=True))


def json_fields(msg: Message) -> dict:
    """A message's fields for a JSON channel (bytes fields left out)."""
    return {k: v for k, v in dataclasses.asdict(msg).items() if not isinstance(v, bytes)}
