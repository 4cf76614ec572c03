"""Topics, schemas and part names of a sepa MCAP log (stdlib only: the writer process imports it)."""

from __future__ import annotations

import json
from pathlib import Path

CYCLE_TOPIC = "/sepa/cycle"
EVENT_TOPIC = "/sepa/events"
STATUS_TOPIC = "/sepa/status"

#: metadata record names
META_SEPA = "sepa"
META_CONFIG = "sepa.config"
#: written by `sepa log salvage` into the file it writes: what the source had lost or damaged
META_SALVAGE = "sepa.salvage"

EVENT_SCHEMA_NAME = "sepa.Event"
STATUS_SCHEMA_NAME = "sepa.Status"

#: JSON Schema of one `/sepa/events` message.
EVENT_JSON_SCHEMA = json.dumps(
    {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": EVENT_SCHEMA_NAME,
        "description": "A rare occurrence: state change, guard trip with its reason, command with "
        "its sender, warning. Kinds starting with 'recorder.' are written by the recorder itself.",
        "type": "object",
        "properties": {
            "t_s": {"type": "number", "description": "cycle time of the event since the loop started, s"},
            "kind": {"type": "string", "description": "what happened, e.g. 'state', 'trip', 'command'"},
            "truncated": {"type": "boolean", "description": "true when the fields were shortened to fit"},
        },
        "required": ["t_s", "kind"],
        "additionalProperties": True,
    },
    indent=1,
)

#: JSON Schema of one `/sepa/status` message.
STATUS_JSON_SCHEMA = json.dumps(
    {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": STATUS_SCHEMA_NAME,
        "description": "Periodic (about 1 Hz) summary of the daemon's state; fields are free-form.",
        "type": "object",
        "properties": {
            "t_s": {"type": "number", "description": "cycle time of the status since the loop started, s"},
            "truncated": {"type": "boolean", "description": "true when the fields were shortened to fit"},
        },
        "required": ["t_s"],
        "additionalProperties": True,
    },
    indent=1,
)


def part_path(first: Path, index: int) -> Path:
    """Path of part ``index`` of the run whose first part is ``first`` (``<stem>.mcap``).

    Part 0 is ``<stem>.mcap``, then ``<stem>.001.mcap``, ``<stem>.002.mcap`` ...
    """
    if index == 0:
        return first
    return first.with_name(f"{first.name[: -len('.mcap')]}.{index:03d}.mcap")
