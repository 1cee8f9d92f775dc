"""The AsyncAPI 3.0 document of the device channel's MQTT side, written from the code.

It describes the **exotune server** as an application on the broker (AsyncAPI's point of
view: ``send`` is what the server publishes, ``receive`` what it subscribes to). The topics
are the constants the server publishes and subscribes with (push/mqtt.py,
push/mqtt_chunks.py), with MQTT's ``+`` / ``#`` written as the channel's parameters; the
payloads are the JSON Schemas of schemas.py, embedded under ``components/schemas`` (their
``$defs`` lifted beside them, ``#/$defs/X`` rewritten to ``#/components/schemas/X``), so
AsyncAPI tools resolve every reference inside the one document. AsyncAPI's default schema
format is a superset of JSON Schema draft-07; the schemas use only keywords that mean the
same there and in 2020-12 (schemas.py says which).

MQTT bindings (version 0.2.0): ``bindings.mqtt.qos`` and ``retain`` on each operation, the
content type of a chunk on its message.
"""

from __future__ import annotations

import copy
from typing import Any

from ... import __version__
from ..api.ingest import BINARY_TYPE, JSON_TYPE
from ..push import mqtt as desired_push
from ..push import mqtt_chunks
from . import schemas

BINDING_VERSION = "0.2.0"
Document = dict[str, Any]

_DEVICE_SERIAL = {
    "description": "The device's serial: the broker's user name of the device, whose ACL "
    "lets it read only its own desired and acks topics and write only its own reported and "
    "chunks topics (deploy/mosquitto/exotune.acl)."
}
_TRIAL_ID = {"description": "The recording trial's id (the twin's active_trial.id)."}
_SEQ = {"description": "The chunk's number within the trial, from 0, as in the PUT's path."}


def _components_schemas() -> dict[str, Any]:
    """Every published schema and its parts, as AsyncAPI components (refs rewritten)."""
    found: dict[str, Any] = {}
    for name, build in schemas.BUILDERS.items():
        published = build()
        defs = published.pop("$defs", {})
        published.pop("$schema", None)
        for part, schema in [(published["title"], published), *defs.items()]:
            rewritten = _rewrite_refs(schema)
            if found.setdefault(part, rewritten) != rewritten:
                raise RuntimeError(f"two schemas named {part!r} (in {name})")
    return dict(sorted(found.items()))


def _rewrite_refs(value: Any) -> Any:
    if isinstance(value, dict):
        return {
            key: (
                item.replace("#/$defs/", "#/components/schemas/")
                if key == "$ref" and isinstance(item, str)
                else _rewrite_refs(item)
            )
            for key, item in value.items()
        }
    if isinstance(value, list):
        return [_rewrite_refs(item) for item in value]
    return copy.deepcopy(value)


def _ref(path: str) -> dict[str, str]:
    return {"$ref": path}


def _mqtt(qos: int, *, retain: bool) -> dict[str, Any]:
    return {"mqtt": {"qos": qos, "retain": retain, "bindingVersion": BINDING_VERSION}}


def _channels() -> dict[str, Any]:
    serial = {"serial": _DEVICE_SERIAL}
    return {
        "desired": {
            "address": desired_push.DESIRED_TOPIC,
            "title": "Desired state",
            "description": "The twin's desired state and its ETag, retained: a device that "
            "subscribes gets the last one at once. Published on every change of the device's "
            "ETag, on every (re)connection of the server, and re-checked every "
            f"{desired_push.RESYNC_S:g} s. A device verifies the threshold document in it as "
            "one from GET /device/state; it takes the active trial and any single-trial "
            "document from the authenticated long-poll only.",
            "parameters": serial,
            "messages": {"desired": _ref("#/components/messages/desired")},
        },
        "reported": {
            "address": desired_push.REPORTED_TOPICS.replace("+", "{serial}"),
            "title": "Reported state",
            "description": "The device's report, the body of POST /device/state/reported; "
            "stored under the serial of the topic, only when the server runs with "
            "EXOTUNE_MQTT_ACCEPT_REPORTS=true.",
            "parameters": serial,
            "messages": {"reported": _ref("#/components/messages/reported")},
        },
        "chunk": {
            "address": mqtt_chunks.CHUNK_TOPICS.replace("+", "{serial}").replace(
                "#", "{trial_id}/{seq}"
            ),
            "title": "Sample chunk",
            "description": "One chunk of samples, the body of PUT /device/trials/{trial_id}/"
            "chunks/{seq}: binary EXO1 (docs/api.md) or JSON, named by the MQTT 5 content "
            "type (without one, a payload starting with EXO1 is binary). Never retained. "
            "Taken only when the server runs with EXOTUNE_MQTT_ACCEPT_CHUNKS=true.",
            "parameters": serial | {"trial_id": _TRIAL_ID, "seq": _SEQ},
            "messages": {
                "binaryChunk": _ref("#/components/messages/binaryChunk"),
                "jsonChunk": _ref("#/components/messages/jsonChunk"),
            },
        },
        "acks": {
            "address": mqtt_chunks.ACK_TOPIC,
            "title": "Chunk acknowledgements",
            "description": "One acknowledgement per chunk taken, after its commit. A device "
            "deletes a chunk from its spool only on a 201 or 200 acknowledgement, never on "
            "the broker's PUBACK.",
            "parameters": serial,
            "messages": {"ack": _ref("#/components/messages/ack")},
        },
    }


def _operations() -> dict[str, Any]:
    return {
        "publishDesired": {
            "action": "send",
            "channel": _ref("#/channels/desired"),
            "summary": "The server publishes each device's desired state, retained.",
            "messages": [_ref("#/channels/desired/messages/desired")],
            "bindings": _mqtt(1, retain=True),
        },
        "receiveReported": {
            "action": "receive",
            "channel": _ref("#/channels/reported"),
            "summary": "The server stores the reports devices publish (when accepted).",
            "description": "Subscribed as " + desired_push.REPORTED_TOPICS + ", QoS 1.",
            "messages": [_ref("#/channels/reported/messages/reported")],
            "bindings": _mqtt(1, retain=False),
        },
        "receiveChunk": {
            "action": "receive",
            "channel": _ref("#/channels/chunk"),
            "summary": "The server stores the chunks devices publish and acknowledges each.",
            "description": "A shared subscription, "
            + "$share/{EXOTUNE_MQTT_SHARE_GROUP}/"
            + mqtt_chunks.CHUNK_TOPICS
            + " (group exotune by default): each chunk goes to one of the server's processes. "
            "Stored with the PUT's rules by the PUT's code; a re-send is answered 200 by its "
            "content hash, so delivery at least once stores each chunk once. A chunk on the "
            "topic of an unknown serial is logged and not acknowledged.",
            "x-exotune-shared-subscription": "$share/{group}/" + mqtt_chunks.CHUNK_TOPICS,
            "messages": [
                _ref("#/channels/chunk/messages/binaryChunk"),
                _ref("#/channels/chunk/messages/jsonChunk"),
            ],
            "bindings": _mqtt(1, retain=False),
            "reply": {
                "channel": _ref("#/channels/acks"),
                "messages": [_ref("#/channels/acks/messages/ack")],
            },
        },
        "sendAck": {
            "action": "send",
            "channel": _ref("#/channels/acks"),
            "summary": "The server acknowledges each chunk it took, after the commit.",
            "messages": [_ref("#/channels/acks/messages/ack")],
            "bindings": _mqtt(1, retain=False),
        },
    }


def _chunk_binding(content_type: str) -> dict[str, Any]:
    return {"mqtt": {"contentType": content_type, "bindingVersion": BINDING_VERSION}}


def _messages() -> dict[str, Any]:
    in_force = {
        "type": "object",
        "properties": {
            mqtt_chunks.IN_FORCE_PROPERTY: {
                "type": "string",
                "description": "MQTT 5 user property: the JSON of InForceIn (which set judged "
                "these samples), as the PUT's X-Exotune-Thresholds-In-Force header.",
            }
        },
    }
    return {
        "desired": {
            "name": "desired",
            "title": "Desired state",
            "contentType": "application/json",
            "payload": _ref("#/components/schemas/MqttDesired"),
        },
        "reported": {
            "name": "reported",
            "title": "Reported state",
            "contentType": "application/json",
            "payload": _ref("#/components/schemas/ReportIn"),
        },
        "binaryChunk": {
            "name": "binaryChunk",
            "title": "Chunk, binary EXO1",
            "contentType": BINARY_TYPE,
            "headers": in_force,
            "payload": {
                "type": "string",
                "format": "binary",
                "description": "The EXO1 layout, byte for byte (docs/api.md, the byte table).",
            },
            "bindings": _chunk_binding(BINARY_TYPE),
        },
        "jsonChunk": {
            "name": "jsonChunk",
            "title": "Chunk, JSON",
            "contentType": JSON_TYPE,
            "payload": _ref("#/components/schemas/ChunkIn"),
            "bindings": _chunk_binding(JSON_TYPE),
        },
        "ack": {
            "name": "ack",
            "title": "Chunk acknowledgement",
            "contentType": "application/json",
            "payload": _ref("#/components/schemas/MqttAck"),
        },
    }


def document() -> Document:
    """The AsyncAPI 3.0 document of the MQTT channel."""
    return {
        "asyncapi": "3.0.0",
        "id": "urn:exotune:device-channel:mqtt",
        "info": {
            "title": "exotune device channel over MQTT",
            "version": __version__,
            "description": "The MQTT side of the device channel (docs/device-channel.md, "
            "section 2, and section 6 for a device of one's own): the retained desired state, "
            "reports, chunks and their acknowledgements. Optional beside the HTTP API "
            "(/openapi.json), which a device needs anyway: the long-poll is the only source "
            "of the active trial and of single-trial documents.",
        },
        "defaultContentType": "application/json",
        "servers": {
            "broker": {
                "host": "{host}:{port}",
                "protocol": "mqtt",
                "protocolVersion": "5.0",
                "description": "The deployment's broker (EXOTUNE_MQTT_URL; deploy/mosquitto/). "
                "Chunks need MQTT 5 (content type, user property); desired and reported "
                "work with 3.1.1 too.",
                "variables": {
                    "host": {"default": "localhost", "description": "The broker's host."},
                    "port": {"default": "1883", "description": "1883 (mqtt) or 8883 (mqtts)."},
                },
                "security": [_ref("#/components/securitySchemes/brokerLogin")],
            }
        },
        "channels": _channels(),
        "operations": _operations(),
        "components": {
            "schemas": _components_schemas(),
            "messages": _messages(),
            "securitySchemes": {
                "brokerLogin": {
                    "type": "userPassword",
                    "description": "The broker's user name and password: a device logs in as "
                    "its serial (deploy/mosquitto/).",
                }
            },
        },
    }
