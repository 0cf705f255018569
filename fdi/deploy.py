"""``fdi deploy compose``: a Docker compose file for one run.

Services: a Zenoh ``router`` (it leaves once the world and the recorder are done, so the
whole project ends by itself), the ``world`` (it owns the run's options: everything after
``--``), the ``netem`` relay, a ``recorder`` writing the run directory to
``<runs dir>/<run-id>/`` through a bind mount, and ``agent-0 .. agent-<N-1>``; each one
``init: true`` (signals reach the node, zombies are reaped), running as
``${FDI_UID:-1000}:${FDI_GID:-1000}`` (not root), on one bridge network. With a secure
directory (``fdi secure init``) every service mounts, read-only, only its own Zenoh
config (and the router the users file) and joins with its own credentials.

The YAML is written by hand (no PyYAML); every command is a JSON array, which is also a
YAML flow sequence. ``deploy/docker-compose.yml`` is this module's output for N = 10.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from fdi.wire import WireError, check_run_id

DEFAULT_N = 10
DEFAULT_RUN_ID = "default"
IMAGE = "fdi:latest"
ROUTER_PORT = 7447
NETWORK = "fdi"
RUNS_MOUNT = "/runs"
SECURE_MOUNT = "/secure"
# Options of `fdi world` that the generator sets itself.
RESERVED_WORLD_OPTIONS = ("--n", "--run-id", "--connect", "--mode", "--listen",
                          "--zenoh-config")


class DeployError(ValueError):
    """Options that cannot make a compose file (the message says which)."""


@dataclass(frozen=True)
class ComposeSpec:
    """What one compose file runs.

    ``runs_dir``: the host directory mounted at /runs for the recorder, as written in the
    file (relative paths are relative to the compose file). ``secure``: an ``fdi secure
    init`` directory, written relative to the compose file too, or None. ``host_port``:
    the host port the router is published on (0: not published).
    """

    n: int = DEFAULT_N
    run_id: str = DEFAULT_RUN_ID
    world_args: tuple[str, ...] = ()
    runs_dir: str = "./runs"
    secure: str | None = None
    secure_tls: bool = False
    host_port: int = ROUTER_PORT
    image: str = IMAGE

    def check(self) -> None:
        if self.n < 1:
            raise DeployError(f"--n must be >= 1, got {self.n}")
        try:
            check_run_id(self.run_id)
        except WireError:
            raise DeployError(f"bad run id {self.run_id!r}: 1-64 characters of "
                              "A-Z a-z 0-9 _ -") from None
        for a in self.world_args:
            opt = a.split("=", 1)[0]
            if opt in RESERVED_WORLD_OPTIONS:
                raise DeployError(f"{opt} is set by fdi deploy compose; use its own options")
        if not 0 <= self.host_port < 65536:
            raise DeployError(f"--host-port must be in [0, 65535], got {self.host_port}")

    def command_line(self) -> str:
        """The ``fdi deploy compose`` command that writes this file (for its header)."""
        argv = ["fdi", "deploy", "compose", "--n", str(self.n)]
        if self.run_id != DEFAULT_RUN_ID:
            argv += ["--run-id", self.run_id]
        if self.runs_dir != "./runs":
            argv += ["--runs-dir", self.runs_dir]
        if self.secure is not None:
            argv += ["--secure", self.secure]
        if self.host_port != ROUTER_PORT:
            argv += ["--host-port", str(self.host_port)]
        if self.image != IMAGE:
            argv += ["--image", self.image]
        if self.world_args:
            argv += ["--", *self.world_args]
        return " ".join(argv)

    @property
    def scheme(self) -> str:
        return "tls" if self.secure_tls else "tcp"

    def client_args(self, node: str) -> list[str]:
        args = ["--run-id", self.run_id, "--connect", f"{self.scheme}/router:{ROUTER_PORT}",
                "--mode", "client"]
        if self.secure is not None:
            args += ["--zenoh-config", f"{SECURE_MOUNT}/{node}.json5"]
        return args

    def service_commands(self) -> dict[str, list[str]]:
        """Service name -> the ``fdi`` arguments it runs (the image's entrypoint)."""
        self.check()
        router = ["router", "--run-id", self.run_id, "--listen",
                  f"{self.scheme}/0.0.0.0:{ROUTER_PORT}", "--until-done"]
        if self.secure is not None:
            router += ["--zenoh-config", f"{SECURE_MOUNT}/router.json5"]
        cmds: dict[str, list[str]] = {
            "router": router,
            "world": ["world", "--n", str(self.n), *self.client_args("world"),
                      *self.world_args],
            "netem": ["netem", *self.client_args("netem")],
            "recorder": ["record", "--out", f"{RUNS_MOUNT}/{self.run_id}",
                         *self.client_args("recorder")],
        }
        for i in range(self.n):
            cmds[f"agent-{i}"] = ["agent", "--id", str(i), *self.client_args(f"agent-{i}")]
        return cmds

    def volumes(self, service: str) -> list[str]:
        """Bind mounts of ``service`` (``host:container[:ro]``)."""
        out = []
        if service == "recorder":
            out.append(f"{self.runs_dir}:{RUNS_MOUNT}")
        if self.secure is not None:
            files = ["router.json5", "users.txt"] if service == "router" else [
                f"{service}.json5"]
            out += [f"{self.secure}/{f}:{SECURE_MOUNT}/{f}:ro" for f in files]
        return out


def _q(s: str) -> str:
    """A YAML double-quoted scalar (JSON strings are valid YAML)."""
    return json.dumps(s)


def render(spec: ComposeSpec | None = None) -> str:
    """The compose file's text."""
    spec = spec or ComposeSpec()
    cmds = spec.service_commands()
    user = _q("${FDI_UID:-1000}:${FDI_GID:-1000}")
    lines = [
        f"# Generated by: {spec.command_line()}",
        "# Do not edit by hand; tests/test_deploy.py checks the committed N=10 file.",
        "# Build the image first: docker build -f deploy/Dockerfile -t fdi .",
        f"# Run: mkdir -p {spec.runs_dir} && docker compose -f FILE up   (FDI_UID/FDI_GID:"
        " the host user the",
        "#   containers run as; it must be able to write the runs directory)",
        f"name: fdi-{spec.run_id.lower()}",
        "",
        "services:",
    ]
    for name, cmd in cmds.items():
        lines += [f"  {name}:", f"    image: {_q(spec.image)}"]
        if name == "router":
            # Only one service builds; the others use the same image tag.
            lines += ["    build:", "      context: ..", "      dockerfile: deploy/Dockerfile",
                      "      args:",
                      f"        BASE_IMAGE: {_q('${FDI_BASE_IMAGE:-python:3.11-slim}')}"]
            if spec.host_port:
                lines += ["    ports:", f"      - {_q(f'{spec.host_port}:{ROUTER_PORT}')}"]
        lines += [f"    command: {json.dumps(cmd)}", "    init: true", f"    user: {user}"]
        vols = spec.volumes(name)
        if vols:
            lines += ["    volumes:", *(f"      - {_q(v)}" for v in vols)]
        if name != "router":
            lines += ["    depends_on:", "      - router"]
        lines += [
            "    networks:", f"      - {NETWORK}",
            "    stop_signal: SIGINT",
            "    stop_grace_period: 3s",
            "",
        ]
    lines += ["networks:", f"  {NETWORK}:", "    driver: bridge", ""]
    return "\n".join(lines)


def relative_to(path: Path, base: Path) -> str:
    """``path`` (relative to the working directory, or absolute) as written in a file
    that lives in ``base``: absolute stays absolute, relative becomes ``./...`` from
    ``base``."""
    if path.is_absolute():
        return str(path)
    rel = os.path.relpath(path.resolve(), base.resolve())
    return rel if rel.startswith("..") else f"./{rel}"
