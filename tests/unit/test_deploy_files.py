"""The deployment files hold together: the compose topology, its commands, its settings.

No Docker engine runs here, so the compose file is checked structurally: the services and
their health checks, the volumes and secrets they name, every command of the exotune image
exists in the installed package, and every EXOTUNE_* variable of the env example is a field
of Settings (a misspelt variable would be silently ignored in production).
"""

from __future__ import annotations

import importlib
import importlib.util
import ipaddress
import sys
from pathlib import Path
from typing import Any

import click
import pytest
import typer.main
import yaml

from exotune.cli import app as cli_app
from exotune.server.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
COMPOSE_FILE = ROOT / "docker-compose.yml"  # at the top level; its Dockerfile under deploy/
DEPLOY_DIR = ROOT / "deploy"
EXOTUNE_SERVICES = {"migrate", "api", "worker"}


def _compose() -> dict[str, Any]:
    document: dict[str, Any] = yaml.safe_load(COMPOSE_FILE.read_text())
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
    assert set(services) == EXOTUNE_SERVICES | {"proxy", "postgres", "redis", "mosquitto"}
    for name, service in services.items():
        if name != "migrate":  # a one-shot job
            assert "healthcheck" in service, name
    api = services["api"]
    workers = [w for w in api["command"] if w.startswith("--workers=")]
    assert workers
    assert int(workers[0].split("=")[1]) >= 2
    assert api["depends_on"]["migrate"]["condition"] == "service_completed_successfully"


def test_the_api_is_reached_only_through_the_proxy_it_trusts() -> None:
    """Issue 17 #7: no published API port, and forwarded addresses from the proxy alone."""
    document = _compose()
    services = document["services"]
    api, proxy = services["api"], services["proxy"]
    assert "ports" not in api  # a published port lets anyone forge X-Forwarded-For
    assert "--no-proxy-headers" in api["command"]
    assert not [w for w in api["command"] if w.startswith("--forwarded-allow-ips")]
    trusted = api["environment"]["EXOTUNE_TRUSTED_PROXIES"]
    assert Settings(trusted_proxies=trusted).trusted_proxy_list == [proxy_address := trusted]
    assert proxy["networks"]["edge"]["ipv4_address"] == proxy_address
    (subnet,) = (c["subnet"] for c in document["networks"]["edge"]["ipam"]["config"])
    assert ipaddress.ip_address(proxy_address) in ipaddress.ip_network(subnet)
    assert "edge" in api["networks"]
    assert "reverse_proxy api:8000" in (DEPLOY_DIR / "Caddyfile").read_text()


def test_named_volumes_secrets_and_mounted_files_exist() -> None:
    document = _compose()
    volumes, secrets = set(document["volumes"]), set(document["secrets"])
    for name, service in document["services"].items():
        for mount in service.get("volumes", []):
            source = mount.split(":")[0]
            if source.startswith("."):
                if source.endswith(("/exotune.passwd", "/certs")):
                    continue  # the operator's own secrets (passwd file, certificates)
                assert (ROOT / source).exists(), f"{name}: {source}"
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
        for line in (DEPLOY_DIR / "exotune.env.example").read_text().splitlines()
        if line.startswith("EXOTUNE_")
    ]
    fields = {f"EXOTUNE_{field.upper()}" for field in Settings.model_fields}
    assert names
    assert set(names) <= fields, sorted(set(names) - fields)


def _topology_runner() -> Any:
    """scripts/topology.py as a module (it is a script, not part of the package)."""
    spec = importlib.util.spec_from_file_location("topology", ROOT / "scripts" / "topology.py")
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("topology", module)  # its dataclass looks itself up there
    spec.loader.exec_module(module)
    return module


def test_the_procfile_runs_the_compose_services_commands() -> None:
    runner = _topology_runner()
    entries = runner.read_procfile(ROOT / "deploy" / "Procfile")
    assert set(entries) == {"release", "api", "worker"}
    env = runner.DEFAULTS | {"METRICS_DIR": "/tmp/m"}
    services = _compose()["services"]
    for line, service in (("release", "migrate"), ("api", "api"), ("worker", "worker")):
        words = runner.command_words(entries[line], env)
        while words[0] == "env" or "=" in words[0]:  # `env NAME=value … program`
            words = words[1:]
        compose = services[service]["command"]
        assert words[:2] == compose[:2], (line, words, compose)  # program and command/app
        if words[0] == "exotune":
            assert _has_command(words[1:]), line
    api = runner.command_words(entries["api"], env)
    assert "PROMETHEUS_MULTIPROC_DIR=/tmp/m" in api  # as the compose api's environment
    assert "--factory" in api
    assert api[api.index("--workers") + 1] == "2"
    assert "--no-proxy-headers" in api  # forwarded addresses: EXOTUNE_TRUSTED_PROXIES only


def test_the_runner_reads_env_files_as_compose_does(tmp_path: Path) -> None:
    runner = _topology_runner()
    env_file = tmp_path / "exotune.env"
    env_file.write_text("# comment\n\nEXOTUNE_A=1\nEXOTUNE_B='two words'\nEXOTUNE_C=\"x=y\"\n")
    assert runner.read_env_file(env_file) == {
        "EXOTUNE_A": "1",
        "EXOTUNE_B": "two words",
        "EXOTUNE_C": "x=y",
    }
    example = runner.read_env_file(DEPLOY_DIR / "exotune.env.example")
    assert example["EXOTUNE_JOB_BACKEND"] == "celery"
    env_file.write_text("not a pair\n")
    with pytest.raises(SystemExit, match="not a KEY=VALUE line"):
        runner.read_env_file(env_file)


def test_the_image_is_built_from_what_the_package_is_made_of() -> None:
    document = _compose()
    build = document["x-exotune"]["build"]
    assert (ROOT / build["context"]).resolve() == ROOT
    dockerfile = (ROOT / build["dockerfile"]).read_text()
    copied = {line.split()[1] for line in dockerfile.splitlines() if line.startswith("COPY ")}
    # setup.py and the two top-level folders are part of the package (pyproject.toml, package-dir)
    assert {"backend", "frontend", "migrations"} <= copied
    assert any("setup.py" in line for line in dockerfile.splitlines() if line.startswith("COPY "))
