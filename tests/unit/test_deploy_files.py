"""The deployment files hold together: the compose topology, its commands, its settings.

No Docker engine runs here, so the compose file is checked structurally: the services and
their health checks, the volumes and secrets they name, every command of the exotune image
exists in the installed package, and every EXOTUNE_* variable of the env example is a field
of Settings (a misspelt variable would be silently ignored in production).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

import click
import typer.main
import yaml

from exotune.cli import app as cli_app
from exotune.server.settings import Settings

COMPOSE_DIR = Path(__file__).resolve().parents[2] / "deploy" / "compose"
EXOTUNE_SERVICES = {"migrate", "api", "worker"}


def _compose() -> dict[str, Any]:
    document: dict[str, Any] = yaml.safe_load((COMPOSE_DIR / "docker-compose.yml").read_text())
    return document


def _has_command(words: list[str]) -> bool:
    """True when ``exotune words…`` names a command of the CLI (options aside)."""
    command: click.Command = typer.main.get_command(cli_app)
    for word in words:
        if word.startswith("-"):
            break
        if not isinstance(command, click.Group):
            return True  # an argument of a leaf command
        found = command.commands.get(word)
        if found is None:
            return False
        command = found
    return not isinstance(command, click.Group)


def test_the_topology_has_its_services_with_health_checks() -> None:
    services = _compose()["services"]
    assert set(services) == EXOTUNE_SERVICES | {"postgres", "redis", "mosquitto"}
    for name, service in services.items():
        if name != "migrate":  # a one-shot job
            assert "healthcheck" in service, name
    api = services["api"]
    workers = [w for w in api["command"] if w.startswith("--workers=")]
    assert workers
    assert int(workers[0].split("=")[1]) >= 2
    assert api["depends_on"]["migrate"]["condition"] == "service_completed_successfully"


def test_named_volumes_secrets_and_mounted_files_exist() -> None:
    document = _compose()
    volumes, secrets = set(document["volumes"]), set(document["secrets"])
    for name, service in document["services"].items():
        for mount in service.get("volumes", []):
            source = mount.split(":")[0]
            if source.startswith("."):
                if "/mosquitto/" in source and not source.startswith("../"):
                    continue  # the operator's own secrets (passwd file, certificates)
                assert (COMPOSE_DIR / source).exists(), f"{name}: {source}"
            else:
                assert source in volumes, f"{name}: {source}"
        assert set(service.get("secrets", [])) <= secrets, name


def test_every_command_of_the_exotune_image_exists() -> None:
    services = _compose()["services"]
    for name in EXOTUNE_SERVICES:
        command = services[name]["command"]
        if command[0] == "exotune":
            assert _has_command(command[1:]), f"{name}: {' '.join(command)}"
        else:
            assert command[0] == "uvicorn", name
            module, _, attribute = command[1].partition(":")
            assert callable(getattr(importlib.import_module(module), attribute)), name
            assert "--factory" in command  # create_app builds the app from the environment


def test_every_setting_of_the_env_example_is_a_settings_field() -> None:
    names = [
        line.split("=", 1)[0]
        for line in (COMPOSE_DIR / "exotune.env.example").read_text().splitlines()
        if line.startswith("EXOTUNE_")
    ]
    fields = {f"EXOTUNE_{field.upper()}" for field in Settings.model_fields}
    assert names
    assert set(names) <= fields, sorted(set(names) - fields)
