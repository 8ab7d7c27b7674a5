"""docker-compose.yml cannot run here (no Docker engine); keep it true to the code instead.

Every command, option, environment variable, published port, queue and probe URL in it is checked
against the code, so renaming a setting, a CLI option, a queue or a route fails here first.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import click
import yaml

from backend.core.celery_app import make_celery
from backend.core.config import Settings
from backend.openapi_dump import openapi_document
from crowdgrasp.cli import main

ROOT = Path(__file__).resolve().parents[1]
API_SERVICE = "api"


def _services() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]


def _uvicorn() -> click.Command:
    import importlib

    importlib.import_module("uvicorn.main")
    return sys.modules["uvicorn.main"].main  # the package's `main` attribute is the function, not the module


def _resolve(command: list[str]) -> tuple[click.Command, list[str]]:
    """The click command a service runs, and the arguments left for it."""
    root = main if command[0] == "crowdgrasp" else _uvicorn() if command[0] == "uvicorn" else None
    assert root is not None, f"{command[0]} is neither crowdgrasp nor uvicorn"
    cmd, args = root, list(command[1:])
    while isinstance(cmd, click.Group) and args and not args[0].startswith("-"):
        sub = cmd.get_command(click.Context(cmd), args.pop(0))
        assert sub is not None, f"unknown command in {command}"
        cmd = sub
    return cmd, args


def _options(command: list[str]) -> dict[str, str | bool]:
    """``--option value`` pairs (flags: True) of a command line, each checked to exist on its command."""
    cmd, args = _resolve(command)
    # a boolean flag's "off" spelling (uvicorn's --no-proxy-headers) is one of its secondary_opts
    params = {opt: param for param in cmd.params
              for opt in [*getattr(param, "opts", []), *getattr(param, "secondary_opts", [])]}
    found: dict[str, str | bool] = {}
    rest = list(args)
    while rest:
        arg = rest.pop(0)
        if not arg.startswith("--"):
            continue  # an argument (the uvicorn app) or a value already taken
        assert arg in params, f"{cmd.name} has no option {arg} (in {command})"
        param = params[arg]
        found[arg] = True if getattr(param, "is_flag", False) else rest.pop(0)
    return found


def _commands() -> dict[str, list[str]]:
    return {name: s["command"] for name, s in _services().items() if s.get("command", [""])[0] in ("crowdgrasp", "uvicorn")}


def test_compose_has_the_parts_of_the_design() -> None:
    services = _services()
    assert {"postgres", "redis", "migrate", API_SERVICE, "worker", "recognition-worker", "sim-bridge"} <= set(services)
    for name, service in services.items():
        for needed in service.get("depends_on") or {}:
            assert needed in services, f"service {name} depends on {needed}, which compose does not define"


def test_every_command_and_option_in_compose_exists() -> None:
    for name, command in _commands().items():
        try:
            _options(command)
        except AssertionError as exc:
            raise AssertionError(f"service {name}: {exc}") from None


def test_the_api_runs_the_asgi_app_that_the_image_runs() -> None:
    import importlib

    command = _services()[API_SERVICE]["command"]
    assert command[:2] == ["uvicorn", "backend.asgi:app"]
    assert importlib.util.find_spec("backend.asgi") is not None
    assert (ROOT / "Dockerfile").read_text().count("backend.asgi:app") == 1
    assert "postgresql-client" in (ROOT / "Dockerfile").read_text(), "crowdgrasp backup needs pg_dump in the image"


def _environment_names_the_code_reads() -> set[str]:
    """CROWDGRASP_* names read straight from the environment (beside Settings and click's envvars)."""
    pattern = re.compile(r"""(?:os\.environ(?:\.get)?[\[(]|os\.getenv\()\s*["'](CROWDGRASP_[A-Z0-9_]+)["']""")
    names: set[str] = set()
    for folder in ("backend", "worker", "robot_bridge", "crowdgrasp"):
        for path in (ROOT / folder).rglob("*.py"):
            names |= set(pattern.findall(path.read_text()))
    return names


def test_compose_environment_names_are_read_by_the_code() -> None:
    settings = {f"CROWDGRASP_{name.upper()}" for name in Settings.model_fields}
    read_directly = _environment_names_the_code_reads()
    for name, service in _services().items():
        command = service.get("command") or []
        envvars: set[str] = set()
        if command and command[0] in ("crowdgrasp", "uvicorn"):
            cmd, _ = _resolve(command)
            envvars = {p.envvar for p in cmd.params if isinstance(getattr(p, "envvar", None), str)}
        for key in (service.get("environment") or {}):
            if key.startswith("CROWDGRASP_"):
                assert key in settings | envvars | read_directly, (
                    f"service {name}: {key} is neither a setting, nor an option's envvar of its command, "
                    "nor read by the code")


def test_published_ports_are_the_ones_the_commands_listen_on() -> None:
    for name, command in _commands().items():
        ports = _services()[name].get("ports") or []
        if not ports:
            continue
        listens = _options(command).get("--port")
        assert listens, f"service {name} publishes {ports} but sets no --port"
        assert [str(p).rsplit(":", 1)[-1] for p in ports] == [listens], f"service {name}: {ports} vs --port {listens}"
        host = _options(command).get("--host")
        assert host == "0.0.0.0", f"service {name} listens on {host}: unreachable from outside its container"


def test_bridges_post_to_the_api_service_and_its_port() -> None:
    api_port = _options(_services()[API_SERVICE]["command"])["--port"]
    bridges = {name: command for name, command in _commands().items() if command[:2] == ["crowdgrasp", "bridge"]}
    assert bridges
    for name, command in bridges.items():
        target = urlsplit(str(_options(command)["--backend-url"]))
        assert (target.hostname, str(target.port)) == (API_SERVICE, api_port), f"service {name}: {target.geturl()}"
        secrets = set(_services()[name].get("environment") or {})
        assert {"CROWDGRASP_ROBOT_TOKEN", "CROWDGRASP_ROBOT_SECRET"} <= secrets, f"service {name} lacks its credentials"


def test_workers_consume_every_queue_the_platform_sends_to(tmp_path: Path) -> None:
    celery = make_celery(Settings(data_dir=tmp_path))
    routed = {route["queue"] for route in celery.conf.task_routes.values()} | {celery.conf.task_default_queue}
    consumed: set[str] = set()
    for name, command in _commands().items():
        if command[:2] == ["crowdgrasp", "worker"]:
            queues = set(str(_options(command)["--queues"]).split(","))
            assert queues <= routed, f"service {name} consumes {queues - routed}, to which nothing is sent"
            consumed |= queues
    assert consumed == routed, f"no worker consumes {routed - consumed}"


def test_healthcheck_probes_a_real_route_with_real_parameters() -> None:
    service = API_SERVICE
    probe = " ".join(_services()[service]["healthcheck"]["test"])
    [url] = re.findall(r"https?://[^'\" ]+", probe)
    parts = urlsplit(url)
    assert str(parts.port) == _options(_services()[service]["command"])["--port"]
    operation = openapi_document()["paths"].get(parts.path, {}).get("get")
    assert operation, f"{parts.path} is no GET route of the API"
    known = {p["name"] for p in operation.get("parameters", [])}
    assert set(parse_qs(parts.query)) <= known, f"{url}: {set(parse_qs(parts.query)) - known} are no parameters"
