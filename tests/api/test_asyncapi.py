"""The AsyncAPI document of the MQTT channel: valid by the official parser, true to the server.

The parser is ``@asyncapi/parser`` (the AsyncAPI JSON Schema of 3.0.0, reference resolution
and AsyncAPI's Spectral rules) under node, installed by the Makefile into
clients/asyncapi/node_modules. Without node or the parser the test skips, and fails under
EXOTUNE_REQUIRE_NODE=1 (.ci/run). Its channels are the topics the server publishes and
subscribes with (push/mqtt.py, push/mqtt_chunks.py); the real messages on them are checked
against its payloads in test_contract_schemas.py.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest
from paho.mqtt.client import topic_matches_sub

from exotune.server import contract
from exotune.server.push import mqtt as desired_push
from exotune.server.push import mqtt_chunks

ROOT = Path(__file__).resolve().parents[2]
TOOLS = ROOT / "clients" / "asyncapi"
REQUIRE_NODE = os.environ.get("EXOTUNE_REQUIRE_NODE") == "1"
ERROR, WARNING = 0, 1


def _document() -> dict[str, Any]:
    return dict(json.loads(contract.published_bytes(contract.ASYNCAPI_FILE)))


@pytest.fixture(scope="module")
def node() -> str:
    """The node binary, with the parser installed (skip, or fail under EXOTUNE_REQUIRE_NODE=1)."""
    found = shutil.which("node")
    problem = None
    if found is None:
        problem = "node is not installed"
    elif not (TOOLS / "node_modules" / "@asyncapi" / "parser").is_dir():
        problem = (
            "@asyncapi/parser is not installed (make clients/asyncapi/node_modules/.installed)"
        )
    if problem is not None:
        if REQUIRE_NODE:
            pytest.fail(problem + " and EXOTUNE_REQUIRE_NODE=1")
        pytest.skip(problem)
    assert found is not None
    return found


def _parse(node: str, document: dict[str, Any], tmp_path: Path) -> dict[str, Any]:
    path = tmp_path / "asyncapi.json"
    path.write_text(json.dumps(document))
    done = subprocess.run(
        [node, str(TOOLS / "validate.mjs"), str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
        cwd=TOOLS,
    )
    return dict(json.loads(done.stdout))


def _serious(result: dict[str, Any]) -> list[dict[str, Any]]:
    return [d for d in result["diagnostics"] if d["severity"] in (ERROR, WARNING)]


def test_the_official_parser_finds_no_error_or_warning(node: str, tmp_path: Path) -> None:
    result = _parse(node, _document(), tmp_path)
    assert result["parsed"]
    assert _serious(result) == []
    # what it says beside: only that 3.1.0 exists (the issue asks for 3.0)
    assert {d["code"] for d in result["diagnostics"]} <= {"asyncapi-latest-version"}


def test_the_parser_refuses_a_broken_document(node: str, tmp_path: Path) -> None:
    """The check can fail: each of these breaks is an error of the parser."""
    breaks = {
        "QoS 3": lambda d: d["operations"]["publishDesired"]["bindings"]["mqtt"].update(qos=3),
        "a payload schema that is not there": lambda d: d["components"]["messages"]["ack"].update(
            payload={"$ref": "#/components/schemas/Missing"}
        ),
        "an operation on no channel": lambda d: d["operations"]["sendAck"].update(
            channel={"$ref": "#/channels/nowhere"}
        ),
        "an action that is neither": lambda d: d["operations"]["sendAck"].update(action="push"),
    }
    for label, breaking in breaks.items():
        broken = copy.deepcopy(_document())
        breaking(broken)
        result = _parse(node, broken, tmp_path)
        errors = [d for d in result["diagnostics"] if d["severity"] == ERROR]
        assert errors, f"{label}: the parser found no error"


def _address(document: dict[str, Any], channel: str, **values: object) -> str:
    return str(document["channels"][channel]["address"]).format(**values)


def test_the_channels_are_the_topics_the_server_uses() -> None:
    document = _document()
    channels = document["channels"]
    for name, channel in channels.items():  # every {parameter} of an address is documented
        named = {part[1:-1] for part in channel["address"].split("/") if part.startswith("{")}
        assert named == set(channel["parameters"]), name
    assert channels["desired"]["address"] == desired_push.DESIRED_TOPIC
    assert channels["acks"]["address"] == mqtt_chunks.ACK_TOPIC
    reported = _address(document, "reported", serial="EXO-1")
    assert topic_matches_sub(desired_push.REPORTED_TOPICS, reported)
    chunk = _address(document, "chunk", serial="EXO-1", trial_id=21, seq=7)
    assert topic_matches_sub(mqtt_chunks.CHUNK_TOPICS, chunk)
    assert mqtt_chunks.parse_topic(chunk) == ("EXO-1", 21, 7)
    shared = document["operations"]["receiveChunk"]["x-exotune-shared-subscription"]
    assert shared.format(group="exotune") == f"$share/exotune/{mqtt_chunks.CHUNK_TOPICS}"
    headers = document["components"]["messages"]["binaryChunk"]["headers"]["properties"]
    assert set(headers) == {mqtt_chunks.IN_FORCE_PROPERTY}


def test_the_operations_say_who_publishes_with_which_qos() -> None:
    operations = _document()["operations"]
    found = {
        name: (
            op["action"],
            op["channel"]["$ref"].removeprefix("#/channels/"),
            op["bindings"]["mqtt"]["qos"],
            op["bindings"]["mqtt"]["retain"],
        )
        for name, op in operations.items()
    }
    assert found == {  # the server's side: send is what it publishes
        "publishDesired": ("send", "desired", 1, True),
        "receiveReported": ("receive", "reported", 1, False),
        "receiveChunk": ("receive", "chunk", 1, False),
        "sendAck": ("send", "acks", 1, False),
    }
    assert operations["receiveChunk"]["reply"]["channel"] == {"$ref": "#/channels/acks"}
