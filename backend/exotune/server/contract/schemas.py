"""The JSON Schemas (draft 2020-12) of the device channel's messages, written from the code.

Two kinds, by what defines the message in the server:

* **Built as a dict, written here by hand** — the signed threshold document
  (``services/set_documents.py``, signed by ``device/document.py``), the twin's answer and the
  retained ``…/desired`` message (``services/twin.py``, ``push/mqtt.py``) and the chunk
  acknowledgement (``push/mqtt_chunks.py``). No pydantic model describes them; the server
  builds each as a dict. The numbers that bound them are not copied: Ω
  (``core.types.SEARCH_SPACE``), the detector envelope (``core.types.ENVELOPE``), the detector's
  settings (the fields of ``DetectorConfig``) and the Table I defaults of a version-0 document
  are read from the core, so a change there changes the schema (and the published file, which
  the test then finds stale).
* **Validated by a pydantic model, generated from it** — the report (``schemas.twin.ReportIn``)
  and the JSON chunk (``schemas.trials.ChunkIn``): the schema is pydantic's, the one the server
  validates with, so it says what the server accepts, not what we remember it accepts.

Each file is self-contained (its parts under ``$defs``, referred to as ``#/$defs/…``), and
uses only keywords that mean the same in JSON Schema draft-07, which the AsyncAPI document
embeds them as (asyncapi.py), and in 2020-12: no ``prefixItems``, no ``$ref`` beside other
keywords, no ``dependentRequired``.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

from pydantic import BaseModel

from ...core.types import ENVELOPE, EXO_MODELS, TRANSITIONS, DetectorConfig, ThresholdSet
from ...device import document as documents
from ..schemas.common import CODE_PATTERN
from ..schemas.trials import ChunkIn
from ..schemas.twin import ReportIn

DRAFT = "https://json-schema.org/draft/2020-12/schema"
Schema = dict[str, Any]

SHA256_HEX = {"type": "string", "pattern": "^[0-9a-f]{64}$"}
UTC_TIME = {"type": "string", "format": "date-time"}
#: 64 bytes in base64: 86 characters and the padding ``==``.
SIGNATURE = {
    "type": "string",
    "pattern": "^[A-Za-z0-9+/]{86}==$",
    "contentEncoding": "base64",
    "description": "Base64 of the 64-byte Ed25519 signature of the canonical bytes "
    "(the document without this key: sorted keys, no spaces, ASCII).",
}
ETAG = {
    "type": "string",
    "pattern": '^"[0-9a-f]{32}"$',
    "description": "The twin's ETag: a quoted hash of desired (32 hex digits).",
}
#: Every status an acknowledgement carries (the PUT's answers, docs/device-channel.md §2).
ACK_STATUSES = (200, 201, 403, 404, 409, 413, 415, 422, 429, 500, 503, 507)


def _nullable(schema: Schema) -> Schema:
    """``schema`` or null (a type list: the same in draft-07 and 2020-12)."""
    kind = schema["type"]
    return schema | {"type": [kind, "null"]}


def _thresholds() -> Schema:
    """Exactly the six thresholds, each inside its pair's Ω."""
    properties = {}
    for transition in TRANSITIONS:
        low, high = transition.pair.bounds_deg
        properties[transition.value] = {
            "type": "number",
            "minimum": low,
            "maximum": high,
            "description": f"Ω of pair {transition.pair.value}: [{low:g}, {high:g}].",
        }
    return {
        "type": "object",
        "properties": properties,
        "required": [t.value for t in TRANSITIONS],
        "additionalProperties": False,
        "description": "ICF-1 and ICF-2 thresholds in degrees, ICF-3 (W-S, S-W) in deg/s.",
    }


def _thr_band() -> Schema:
    low, width = ENVELOPE["thr_band_low_deg"], ENVELOPE["thr_band_width_deg"]
    return {
        "type": "array",
        "items": {"type": "number", "minimum": low.low, "maximum": low.high + width.high},
        "minItems": 2,
        "maxItems": 2,
        "description": f"[low, high] in degrees: low < high, low in [{low.low:g}, {low.high:g}], "
        f"high - low in [{width.low:g}, {width.high:g}]. This schema bounds each angle only "
        "(it cannot compare the two): a device checks the order, the low bound and the width.",
    }


def _detector() -> Schema:
    """Every setting of ``DetectorConfig``, with its type and envelope."""
    hints = typing.get_type_hints(DetectorConfig)
    properties: dict[str, Schema] = {}
    for field in dataclasses.fields(DetectorConfig):
        hint = hints[field.name]
        if hint is bool:
            properties[field.name] = {"type": "boolean"}
            continue
        bound = ENVELOPE[field.name]
        schema: Schema = {
            "type": "number",
            "minimum": bound.low,
            "maximum": bound.high,
            "description": bound.reason,
        }
        if field.name in _EXCLUSIVE_HIGH:  # DetectorConfig refuses the bound itself
            schema["exclusiveMaximum"] = schema.pop("maximum")
        optional = type(None) in typing.get_args(hint)
        properties[field.name] = _nullable(schema) if optional else schema
    return {
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
        "description": "Every field of DetectorConfig, inside its envelope (core.types.ENVELOPE). "
        "DetectorConfig also needs what this schema cannot compare, which a device checks: "
        "hs_release_fraction < hs_threshold_fraction, "
        "mhf_velocity_band_deg_s <= mhf_max_band_deg_s.",
    }


#: Settings whose envelope's upper bound DetectorConfig itself refuses (``mhf_lead_s < 0.2``).
_EXCLUSIVE_HIGH = frozenset({"mhf_lead_s"})


def _version_zero_is_the_defaults() -> list[Schema]:
    """A version-0 document holds no set, no approver, and its model's Table I defaults."""
    rules: list[Schema] = [
        {
            "if": {"properties": {"version": {"const": 0}}},
            "then": {
                "properties": {
                    "threshold_set_id": {"type": "null"},
                    "approved_by": {"type": "null"},
                    "approved_at": {"type": "null"},
                }
            },
            "else": {
                "properties": {
                    "threshold_set_id": {"type": "integer"},
                    "approved_by": {"type": "string"},
                    "approved_at": {"type": "string"},
                }
            },
        }
    ]
    for model in EXO_MODELS:
        defaults = ThresholdSet.default(model).to_dict()
        rules.append(
            {
                "if": {
                    "properties": {"version": {"const": 0}, "exo_model": {"const": model}},
                    "required": ["version", "exo_model"],
                },
                "then": {
                    "properties": {
                        key: {"const": defaults[key]}
                        for key in ("thresholds", "thr_band_deg", "detector")
                    }
                },
            }
        )
    return rules


def _document_properties() -> dict[str, Schema]:
    return {
        "format": {"const": documents.FORMAT},
        "subject_code": {"type": "string", "pattern": CODE_PATTERN},
        "subject_id": {
            "type": "integer",
            "minimum": 1,
            "description": "The subject's database id: a device orders documents by it.",
        },
        "device_serial": {"type": "string", "pattern": CODE_PATTERN},
        "exo_model": {"enum": list(EXO_MODELS)},
        "version": {
            "type": "integer",
            "minimum": documents.DEFAULTS_VERSION,
            "description": "The subject's threshold-set version; 0: the Table I defaults.",
        },
        "threshold_set_id": {"type": ["integer", "null"], "minimum": 1},
        "thresholds": _thresholds(),
        "thr_band_deg": _thr_band(),
        "detector": _detector(),
        "approved_by": {"type": ["string", "null"], "minLength": 1},
        "approved_at": _nullable(UTC_TIME),
        "meaning": {"type": "string"},
        "issued_at": UTC_TIME,
        "key_id": {
            "type": "string",
            "pattern": "^[0-9a-f]{16}$",
            "description": "First 16 hex digits of the SHA-256 of the raw 32-byte public key.",
        },
        "signature": SIGNATURE,
    }


def threshold_document() -> Schema:
    """``exotune.threshold-document/1`` as the twin's ``threshold_set`` (no ``scope``)."""
    properties = _document_properties()
    return {
        "title": "ThresholdDocument",
        "description": "The signed threshold document (docs/device-channel.md, section 1). "
        "Valid by this schema is necessary, not sufficient: a device also verifies the "
        "signature with its pinned key, its serial and model, and the version order.",
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
        "allOf": _version_zero_is_the_defaults(),
    }


def _scope() -> Schema:
    low, high = documents.MAX_DURATION_RANGE_S
    positive = {"type": "integer", "minimum": 1}
    single = {
        "type": "object",
        "properties": {
            "grant_id": positive,
            "trial_id": positive,
            "session_id": positive,
            "not_after": UTC_TIME,
            "max_duration_s": {"type": "integer", "minimum": low, "maximum": high},
        },
        "required": ["grant_id", "trial_id", "session_id", "not_after", "max_duration_s"],
        "additionalProperties": False,
    }
    return {
        "type": "object",
        "properties": {documents.SINGLE_TRIAL: single},
        "required": [documents.SINGLE_TRIAL],
        "additionalProperties": False,
    }


def single_trial_document() -> Schema:
    """The same document signed for one exploration trial: a proposed set and a ``scope``."""
    properties = _document_properties()
    properties["version"] = {"type": "integer", "minimum": 1}
    properties["threshold_set_id"] = {"type": "integer", "minimum": 1}
    properties["approved_by"] = {"type": ["string", "null"], "minLength": 1}
    properties[documents.SCOPE] = _scope()
    return {
        "title": "SingleTrialDocument",
        "description": "A threshold document for one exploration trial only "
        "(docs/device-channel.md, section 4): never the device's threshold set.",
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
    }


def _model_schema(model: type[BaseModel]) -> Schema:
    """Pydantic's validation schema of ``model``: what the server accepts."""
    return model.model_json_schema(mode="validation")


def _lift(schema: Schema, defs: dict[str, Schema]) -> Schema:
    """``schema`` without its ``$defs``, which join ``defs`` (one schema per name)."""
    schema = dict(schema)
    for name, part in schema.pop("$defs", {}).items():
        if defs.setdefault(name, part) != part:
            raise RuntimeError(f"two schemas named {name!r}")
    return schema


#: ReportIn's model validator, which its pydantic schema cannot say: the applied version and
#: the applied document's hash come together or not at all.
VERSION_WITH_HASH = {
    "if": {"properties": {"applied_version": {"type": "null"}}},
    "then": {"properties": {"applied_document_hash": {"type": "null"}}},
    "else": {
        "properties": {"applied_document_hash": {"type": "string"}},
        "required": ["applied_document_hash"],
    },
}


def _report(defs: dict[str, Schema]) -> Schema:
    """ReportIn's pydantic schema, with the rule its model validator adds."""
    return _lift(_model_schema(ReportIn), defs) | {"allOf": [VERSION_WITH_HASH]}


def _stored_report(defs: dict[str, Schema]) -> Schema:
    """The report as stored and served in the twin: every field of ReportIn, and received_at."""
    report = _report(defs)
    properties = dict(report["properties"]) | {"received_at": UTC_TIME}
    return report | {
        "title": "StoredReport",
        "description": "The device's last report as the server stored it, with its "
        "received_at. This server writes every field out; a report stored by an older one "
        "lacks the fields added since (dead_letter_chunks, exploration), so only firmware "
        "and received_at are required.",
        "properties": properties,
        "required": ["firmware", "received_at"],
    }


def _active_trial() -> Schema:
    positive = {"type": "integer", "minimum": 1}
    return {
        "title": "ActiveTrial",
        "type": "object",
        "properties": {"id": positive, "session_id": positive, "number": positive},
        "required": ["id", "session_id", "number"],
        "additionalProperties": False,
    }


def _desired(defs: dict[str, Schema]) -> Schema:
    defs.setdefault("ThresholdDocument", threshold_document())
    defs.setdefault("SingleTrialDocument", single_trial_document())
    defs.setdefault("ActiveTrial", _active_trial())
    return {
        "title": "Desired",
        "description": "What the server wants the device to run. exploration is present only "
        "while an exploration trial records (absent, never null).",
        "type": "object",
        "properties": {
            "threshold_set": {"anyOf": [{"$ref": "#/$defs/ThresholdDocument"}, {"type": "null"}]},
            "session_id": {"type": ["integer", "null"], "minimum": 1},
            "active_trial": {"anyOf": [{"$ref": "#/$defs/ActiveTrial"}, {"type": "null"}]},
            "exploration": {"$ref": "#/$defs/SingleTrialDocument"},
        },
        "required": ["threshold_set", "session_id", "active_trial"],
        "additionalProperties": False,
    }


def _published(title: str, description: str, schema: Schema, defs: dict[str, Schema]) -> Schema:
    """A file's schema: the dialect, a title and description, the parts under ``$defs``."""
    head = {"$schema": DRAFT, "title": title, "description": description}
    return (
        head
        | {k: v for k, v in schema.items() if k not in head}
        | ({"$defs": dict(sorted(defs.items()))} if defs else {})
    )


def device_state() -> Schema:
    """``GET /api/v1/device/state``'s 200 body."""
    defs: dict[str, Schema] = {}
    defs["Desired"] = _desired(defs)
    defs["StoredReport"] = _stored_report(defs)
    body = {
        "type": "object",
        "properties": {
            "device_serial": {"type": "string", "pattern": CODE_PATTERN},
            "desired": {"$ref": "#/$defs/Desired"},
            "reported": {"anyOf": [{"$ref": "#/$defs/StoredReport"}, {"type": "null"}]},
            "server_time": UTC_TIME,
        },
        "required": ["device_serial", "desired", "reported", "server_time"],
        "additionalProperties": False,
    }
    return _published(
        "DeviceState",
        "The device twin (GET /api/v1/device/state, 200; docs/device-channel.md, section 2).",
        body,
        defs,
    )


def mqtt_desired() -> Schema:
    """The retained message on ``exotune/devices/{serial}/desired``: desired plus its ETag."""
    defs: dict[str, Schema] = {}
    desired = _desired(defs)
    body = desired | {
        "properties": desired["properties"] | {"etag": ETAG},
        "required": [*desired["required"], "etag"],
    }
    return _published(
        "MqttDesired",
        "The retained MQTT message on exotune/devices/{serial}/desired: the twin's desired "
        "state and its ETag.",
        body,
        defs,
    )


def mqtt_ack() -> Schema:
    """The acknowledgement on ``exotune/devices/{serial}/acks`` (push/mqtt_chunks.py)."""
    body = {
        "type": "object",
        "properties": {
            "trial_id": {"type": "integer", "minimum": 0},
            "seq": {"type": "integer", "minimum": 0},
            "status": {"enum": list(ACK_STATUSES)},
            "message": {"type": "string", "minLength": 1},
            "retry_after_s": {"type": "integer", "minimum": 0},
            "content_hash": SHA256_HEX,
        },
        "required": ["trial_id", "seq", "status"],
        "additionalProperties": False,
        "allOf": [
            {
                "if": {"properties": {"status": {"enum": [200, 201]}}},
                "then": {"required": ["content_hash"], "not": {"required": ["message"]}},
                "else": {"required": ["message"], "not": {"required": ["content_hash"]}},
            },
            {
                "if": {"properties": {"status": {"enum": [429, 503, 507]}}},
                "then": {"required": ["retry_after_s"]},
            },
        ],
    }
    return _published(
        "MqttAck",
        "The acknowledgement of a chunk sent over MQTT: the status the PUT would have answered "
        "(201 new, 200 an identical re-send), the PUT's detail as message, retry_after_s.",
        body,
        {},
    )


def reported_state() -> Schema:
    """``POST /api/v1/device/state/reported``'s body (and ``…/reported`` over MQTT)."""
    defs: dict[str, Schema] = {}
    body = _report(defs)
    return _published(
        "ReportIn",
        "The device's report of itself (POST /api/v1/device/state/reported; the MQTT topic "
        "exotune/devices/{serial}/reported). applied_version and applied_document_hash go "
        "together: both or neither.",
        body,
        defs,
    )


def chunk() -> Schema:
    """The JSON body of a chunk (``PUT …/chunks/{seq}``, an MQTT chunk as application/json)."""
    defs: dict[str, Schema] = {}
    body = _lift(_model_schema(ChunkIn), defs)
    return _published(
        "ChunkIn",
        "One chunk of samples as JSON (the binary form is the EXO1 layout of docs/api.md).",
        body,
        defs,
    )


def _document_file(schema: Schema) -> Schema:
    return _published(schema["title"], schema["description"], schema, {})


#: Each published schema by its served name (contract.SCHEMA_FILES).
BUILDERS: dict[str, typing.Callable[[], Schema]] = {
    "threshold-document": lambda: _document_file(threshold_document()),
    "single-trial-document": lambda: _document_file(single_trial_document()),
    "device-state": device_state,
    "reported-state": reported_state,
    "chunk": chunk,
    "mqtt-desired": mqtt_desired,
    "mqtt-ack": mqtt_ack,
}
