"""docker-compose.yml cannot run here (no Docker engine); keep it true to the code instead."""

from __future__ import annotations

from pathlib import Path

import click
import yaml

from backend.core.config import Settings
from crowdgrasp.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _services() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]


def test_compose_has_the_parts_of_the_design() -> None:
    assert {"postgres", "redis", "backend", "worker", "sim-bridge", "migrate"} <= set(_services())


def test_every_crowdgrasp_command_in_compose_exists() -> None:
    for name, service in _services().items():
        command = service.get("command")
        if not command or command[0] != "crowdgrasp":
            continue
        ctx = click.Context(main)
        cmd: click.Command = main
        args = list(command[1:])
        while isinstance(cmd, click.Group) and args and not args[0].startswith("-"):
            sub = cmd.get_command(ctx, args.pop(0))
            assert sub is not None, f"service {name}: unknown command in {command}"
            cmd = sub
        options = {opt for param in cmd.params for opt in getattr(param, "opts", [])}
        for arg in args:
            if arg.startswith("--"):
                assert arg in options, f"service {name}: {cmd.name} has no option {arg}"


def test_compose_environment_names_are_settings() -> None:
    fields = {f"CROWDGRASP_{name.upper()}" for name in Settings.model_fields}
    extra_for_bridge = {"CROWDGRASP_ROBOT_TOKEN", "CROWDGRASP_ROBOT_SECRET"}
    for name, service in _services().items():
        for key in (service.get("environment") or {}):
            if key.startswith("CROWDGRASP_"):
                assert key in fields | extra_for_bridge, f"service {name}: {key} is not a setting"


def test_asgi_entry_point_is_importable() -> None:
    import importlib

    assert importlib.util.find_spec("backend.asgi") is not None
    assert (ROOT / "Dockerfile").read_text().count("backend.asgi:app") == 1
