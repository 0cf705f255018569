"""deploy/: the checked-in compose file is `fdi deploy compose`'s output for N = 10, every
service's command is accepted by the real CLI parser, and the Zenoh configs load. The
compose file really running on a Docker engine is tests/test_compose.py."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import typer.main
import zenoh
from typer.testing import CliRunner

import fdi.cli
from fdi import deploy, secure
from fdi.deploy import ComposeSpec
from fdi.zenoh_util import ZenohOptions, make_config

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
COMPOSE = DEPLOY / "docker-compose.yml"
CONFIGS = {"zenoh-client.json5": "client", "zenoh-router.json5": "router",
           "zenoh-router-a.json5": "router", "zenoh-router-b.json5": "router"}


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
    assert deploy.render() == committed, "run: fdi deploy compose --n 10"
    out = tmp_path / "compose.yml"
    res = CliRunner().invoke(fdi.cli.app, ["deploy", "compose", "--n", "10", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.read_text() == committed


def test_compose_layout() -> None:
    text = COMPOSE.read_text()
    cmds = compose_commands(text)
    assert list(cmds) == ["router", "world", "netem", "recorder",
                          *(f"agent-{i}" for i in range(10))]
    assert cmds == ComposeSpec().service_commands()
    assert cmds["router"] == ["router", "--run-id", "default", "--listen", "tcp/0.0.0.0:7447",
                              "--until-done"]
    assert cmds["world"][:3] == ["world", "--n", "10"]
    assert cmds["recorder"][:3] == ["record", "--out", "/runs/default"]
    for name, cmd in cmds.items():
        if name != "router":
            assert cmd[cmd.index("--connect") + 1] == "tcp/router:7447"
            assert cmd[cmd.index("--mode") + 1] == "client"
    n_services = len(cmds)
    assert text.count("    stop_signal: SIGINT\n") == n_services
    assert text.count("    init: true\n") == n_services
    assert text.count('    user: "${FDI_UID:-1000}:${FDI_GID:-1000}"\n') == n_services
    assert text.count("    depends_on:\n      - router\n") == n_services - 1
    assert text.count("    networks:\n      - fdi\n") == n_services
    assert '    volumes:\n      - "./runs:/runs"\n' in text
    assert "\nnetworks:\n  fdi:\n    driver: bridge\n" in text
    assert "\t" not in text


def test_compose_is_yaml() -> None:
    import yaml  # PyYAML: in the test extra, only for this check

    doc = yaml.safe_load(COMPOSE.read_text())
    assert doc["networks"] == {"fdi": {"driver": "bridge"}}
    services = doc["services"]
    assert {k: v["command"] for k, v in services.items()} == compose_commands(
        COMPOSE.read_text())
    assert services["router"]["build"] == {
        "context": "..", "dockerfile": "deploy/Dockerfile",
        "args": {"BASE_IMAGE": "${FDI_BASE_IMAGE:-python:3.11-slim}"}}
    for name, svc in services.items():
        assert svc["image"] == "fdi:latest" and svc["init"] is True
        assert svc["user"] == "${FDI_UID:-1000}:${FDI_GID:-1000}"
        assert svc["stop_signal"] == "SIGINT" and svc["stop_grace_period"] == "3s"
        assert svc["networks"] == ["fdi"]
        if name != "router":
            assert svc["depends_on"] == ["router"]
    assert services["recorder"]["volumes"] == ["./runs:/runs"]


def test_generator_options(tmp_path: Path) -> None:
    spec = ComposeSpec(3, "demo_1", ("--duration", "5", "--loss", "bernoulli:0.5"),
                       runs_dir="/data/runs", host_port=0)
    text = deploy.render(spec)
    cmds = compose_commands(text)
    assert list(cmds) == ["router", "world", "netem", "recorder", "agent-0", "agent-1",
                          "agent-2"]
    assert cmds["world"][-4:] == ["--duration", "5", "--loss", "bernoulli:0.5"]
    assert cmds["recorder"][2] == "/runs/demo_1"
    assert all(c[c.index("--run-id") + 1] == "demo_1" for c in cmds.values())
    assert "--run-id demo_1 --runs-dir /data/runs --host-port 0 -- --duration 5" in \
        text.splitlines()[0]
    assert "ports:" not in text and '"/data/runs:/runs"' in text
    for bad in (dict(n=0), dict(run_id="bad/id"), dict(world_args=("--n", "4")),
                dict(world_args=("--connect=tcp/x:1",)), dict(host_port=70000)):
        with pytest.raises(deploy.DeployError):
            deploy.render(ComposeSpec(**bad))
    # paths given on the command line are written relative to the compose file
    assert deploy.relative_to(Path("runs"), Path("deploy")) == "../runs"
    assert deploy.relative_to(Path("deploy/runs"), Path("deploy")) == "./runs"


def test_generator_secure(tmp_path: Path) -> None:
    sdir = tmp_path / "sec"
    secure.init(sdir, 2, tls=True)
    out = tmp_path / "c.yml"
    res = CliRunner().invoke(fdi.cli.app, [
        "deploy", "compose", "--n", "2", "--secure", str(sdir), "--out", str(out), "--",
        "--duration", "3"])
    assert res.exit_code == 0, res.output
    text = out.read_text()
    cmds = compose_commands(text)
    assert cmds["router"][cmds["router"].index("--listen") + 1] == "tls/0.0.0.0:7447"
    for name, cmd in cmds.items():
        if name == "router":
            assert cmd[-2:] == ["--zenoh-config", "/secure/router.json5"]
            continue
        assert cmd[cmd.index("--connect") + 1] == "tls/router:7447"
        assert cmd[cmd.index("--zenoh-config") + 1] == f"/secure/{name}.json5"
        # each service mounts its own config only
        assert text.count(f'"{sdir}/{name}.json5:/secure/{name}.json5:ro"') == 1
    assert f'"{sdir}/users.txt:/secure/users.txt:ro"' in text
    res = CliRunner().invoke(fdi.cli.app, [
        "deploy", "compose", "--n", "3", "--secure", str(sdir), "--out", str(out)])
    assert res.exit_code != 0 and "credentials for 2 robots" in res.output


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
    if cmd[0] == "record":
        assert ctx.params["out"] == Path("/runs/default")
    if cmd[0] == "router":
        assert ctx.params["until_done"] is True


def test_passthrough_world_options_parse() -> None:
    scenario = ROOT / "examples" / "two-stops.toml"
    extra = ["--duration", "5", "--seed", "3", "--fault", "3:stop@0.75",
             "--loss", "bernoulli:0.5@2", "--realtime", "--no-relay"]
    if scenario.exists():
        extra += ["--scenario", str(scenario)]
    ctx = parse_fdi(ComposeSpec(4, "demo", tuple(extra)).service_commands()["world"])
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


# ------------------------------------------------------------------ the image

@pytest.mark.slow
def test_dockerfile() -> None:
    text = (DEPLOY / "Dockerfile").read_text()
    assert re.search(r"^ARG BASE_IMAGE=python:3\.11-slim$", text, re.M)
    assert re.search(r"^FROM \$\{BASE_IMAGE\}$", text, re.M)
    assert re.search(r"^RUN pip install \.( |$)", text, re.M)
    assert re.search(r"^USER fdi$", text, re.M)  # not root
    assert "[test]" not in text
    assert re.search(r'^ENTRYPOINT \["fdi"\]', text, re.M)
