"""deploy/: the generated compose file is current, every service's command is accepted by
the real CLI parser, and the Zenoh configs load (docker itself only if it is available)."""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import typer.main
import zenoh

import fdi.cli
from fdi.zenoh_util import ZenohOptions, make_config

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
COMPOSE = DEPLOY / "docker-compose.yml"
CONFIGS = {"zenoh-client.json5": "client", "zenoh-router.json5": "router"}


def _load_make_compose():
    spec = importlib.util.spec_from_file_location("make_compose", DEPLOY / "make_compose.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


mc = _load_make_compose()


def compose_commands(text: str) -> dict[str, list[str]]:
    """Service name -> command, read from the compose text (each command is one line
    holding a JSON array, which is a YAML flow sequence)."""
    body = text.split("\nservices:\n", 1)[1].split("\nnetworks:\n", 1)[0]
    cmds: dict[str, list[str]] = {}
    service = None
    for line in body.splitlines():
        if m := re.fullmatch(r"  ([A-Za-z0-9_.-]+):", line):
            service = m.group(1)
        elif m := re.fullmatch(r"    command: (\[.*\])", line):
            assert service is not None and service not in cmds
            cmds[service] = json.loads(m.group(1))
    return cmds


def _usage_error() -> type[Exception]:
    """click's UsageError as typer uses it (recent typer vendors its own click)."""
    return next(c for c in typer.BadParameter.__mro__ if c.__name__ == "UsageError")


UsageError = _usage_error()


def parse_fdi(args: list[str]):
    """Parse and validate ``fdi ARGS`` with the real click command, without running it:
    ``make_context`` converts and checks every option (types, ranges, files, required)
    and never calls the command."""
    group = typer.main.get_command(fdi.cli.app)
    assert hasattr(group, "commands"), "fdi.cli.app is not a command group"
    name, *rest = args
    assert name in group.commands, f"fdi has no subcommand {name!r}"
    return group.commands[name].make_context(name, list(rest), resilient_parsing=False)


# ------------------------------------------------------------------ (a) never stale

def test_committed_compose_is_current(tmp_path: Path) -> None:
    committed = COMPOSE.read_text()
    assert mc.render() == committed, "run: python deploy/make_compose.py"
    out = tmp_path / "compose.yml"
    assert mc.main(["--out", str(out)]) == 0
    assert out.read_text() == committed


def test_compose_layout() -> None:
    text = COMPOSE.read_text()
    cmds = compose_commands(text)
    assert list(cmds) == ["router", "world", "netem", *(f"agent-{i}" for i in range(10))]
    assert cmds == mc.service_commands()
    assert cmds["router"] == ["router", "--run-id", "default", "--listen", "tcp/0.0.0.0:7447"]
    assert cmds["world"][:3] == ["world", "--n", "10"]
    for name, cmd in cmds.items():
        if name != "router":
            assert cmd[cmd.index("--connect") + 1] == "tcp/router:7447"
            assert cmd[cmd.index("--mode") + 1] == "client"
    n_services = len(cmds)
    assert text.count("    stop_signal: SIGINT\n") == n_services
    assert text.count("    stop_grace_period: 3s\n") == n_services
    assert text.count("    depends_on:\n      - router\n") == n_services - 1
    assert text.count("    networks:\n      - fdi\n") == n_services
    assert "\nnetworks:\n  fdi:\n    driver: bridge\n" in text
    assert "\t" not in text


def test_compose_is_yaml() -> None:
    import yaml  # PyYAML: in the test extra, only for this check

    doc = yaml.safe_load(COMPOSE.read_text())
    assert doc["networks"] == {"fdi": {"driver": "bridge"}}
    services = doc["services"]
    assert {k: v["command"] for k, v in services.items()} == compose_commands(
        COMPOSE.read_text())
    assert services["router"]["build"] == {"context": "..", "dockerfile": "deploy/Dockerfile"}
    for name, svc in services.items():
        assert svc["image"] == "fdi:latest"
        assert svc["stop_signal"] == "SIGINT" and svc["stop_grace_period"] == "3s"
        assert svc["networks"] == ["fdi"]
        if name != "router":
            assert svc["depends_on"] == ["router"]


def test_generator_options() -> None:
    text = mc.render(3, "demo_1", ["--duration", "5", "--loss", "bernoulli:0.5"])
    cmds = compose_commands(text)
    assert list(cmds) == ["router", "world", "netem", "agent-0", "agent-1", "agent-2"]
    assert cmds["world"][-4:] == ["--duration", "5", "--loss", "bernoulli:0.5"]
    assert all(c[c.index("--run-id") + 1] == "demo_1" for c in cmds.values())
    assert "--run-id demo_1 -- --duration 5" in text.splitlines()[0]
    for bad in (dict(n=0), dict(run_id="bad/id"), dict(world_args=["--n", "4"]),
                dict(world_args=["--connect=tcp/x:1"])):
        with pytest.raises(ValueError):
            mc.render(**bad)


# ------------------------------------------------------------------ (b) the CLI accepts them

@pytest.mark.parametrize("name", list(compose_commands(COMPOSE.read_text())))
def test_compose_command_parses(name: str) -> None:
    cmd = compose_commands(COMPOSE.read_text())[name]
    ctx = parse_fdi(cmd)
    assert ctx.command.name == cmd[0]
    if cmd[0] != "router":
        assert ctx.params["connect"] == ["tcp/router:7447"]
        assert ctx.params["mode"] == "client"
        assert ctx.params["run_id"] == "default"
    if cmd[0] == "agent":
        assert ctx.params["robot"] == int(name.split("-")[1])
    if cmd[0] == "world":
        assert ctx.params["n"] == 10


def test_passthrough_world_options_parse() -> None:
    scenario = ROOT / "examples" / "two-stops.toml"
    extra = ["--duration", "5", "--seed", "3", "--fault", "3:stop@0.75",
             "--loss", "bernoulli:0.5@2", "--realtime", "--no-relay"]
    if scenario.exists():
        extra += ["--scenario", str(scenario)]
    ctx = parse_fdi(mc.service_commands(4, "demo", extra)["world"])
    assert ctx.params["duration"] == 5.0 and ctx.params["realtime"] is True


def test_parser_check_is_real() -> None:
    """The check above would catch a command the CLI refuses."""
    for bad in (["agent", "--id", "-1"], ["agent", "--mode", "client"],
                ["netem", "--no-such-option"], ["world", "--n", "0"],
                ["router", "--mode", "client"]):
        with pytest.raises(UsageError):
            parse_fdi(bad)


# ------------------------------------------------------------------ (c) Zenoh configs

@pytest.mark.parametrize("fname", list(CONFIGS))
def test_zenoh_config_loads(fname: str) -> None:
    path = DEPLOY / fname
    cfg = zenoh.Config.from_file(str(path))
    assert json.loads(cfg.get_json("mode")) == CONFIGS[fname]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    key = "connect/endpoints" if CONFIGS[fname] == "client" else "listen/endpoints"
    endpoints = json.loads(cfg.get_json(key))
    assert endpoints and all(e.startswith("tcp/") and e.endswith(":7447") for e in endpoints)
    # What the CLI does with --zenoh-config, and that the CLI accepts the file.
    make_config(ZenohOptions(config_file=str(path)))
    role = "agent" if CONFIGS[fname] == "client" else "router"
    args = [role, "--zenoh-config", str(path)] + (["--id", "0"] if role == "agent" else [])
    assert parse_fdi(args).params["zenoh_config"] == path


def test_zenoh_config_typo_is_refused(tmp_path: Path) -> None:
    """Config.from_file checks key names, so the test above means something."""
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "client", conect: { endpoints: ["tcp/127.0.0.1:7447"] } }')
    with pytest.raises(zenoh.ZError):
        zenoh.Config.from_file(str(bad))


# ------------------------------------------------------------------ docker, if present

def _docker_works() -> bool:
    if shutil.which("docker") is None:
        return False
    try:
        return subprocess.run(["docker", "info"], capture_output=True,
                              timeout=20).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@pytest.mark.slow
def test_docker_compose_config() -> None:
    if not _docker_works():
        pytest.skip("docker is unavailable here (`docker info` fails or no docker CLI)")
    res = subprocess.run(["docker", "compose", "-f", str(COMPOSE), "config", "-q"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr


@pytest.mark.slow
def test_dockerfile() -> None:
    text = (DEPLOY / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim\b", text, re.M)
    assert re.search(r"^RUN pip install \.( |$)", text, re.M)
    assert "[test]" not in text
    assert re.search(r'^ENTRYPOINT \["fdi"\]', text, re.M)
