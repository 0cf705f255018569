"""``fdi secure init``: a bus that admits only who belongs.

Writes, for a run of N robots, a Zenoh router config with username/password
authentication (``transport.auth.usrpwd``) and an access-control policy
(``access_control``, default deny), the users file (one ``user:password`` a line), and
one client config per node (``world``, ``netem``, ``recorder``, ``agent-<i>``), each usable
as ``--zenoh-config`` (``--connect`` overrides its endpoint). With ``tls``: mutual TLS
too, a generated CA and one certificate per node (common name = the node's name, the
subject the access rules match), the keys inline in each node's config, plain TCP off.

The policy (every key under ``fdi/<run>/``; ``<run>`` is the run id or ``*``):

- robot i puts only ``tx/i``, ``cmd/i``, ``diag/i``; receives and subscribes to only
  ``sense/i``, ``rx/i`` and ``ctl/*``; declares only the token ``alive/agent/i``;
- only the world puts ``truth``, ``sense/*`` and ``ctl/*`` and serves ``ctl/config``;
- only the relay puts ``rx/*`` and ``netem/stats``;
- the recorder puts nothing;
- every node may ask for ``ctl/config``, watch ``alive/**``, and put and receive
  ``ctl/resync`` (after a router outage, docs/design.md §3.8).

What Zenoh (>= 1.6) needs, beyond the obvious: a publisher's samples reach nobody unless
the publisher may also receive (egress) the subscribers' declarations of those keys, so
each node is allowed egress ``declare_subscriber`` on the keys it puts; and a rule's key
must include the message's key, so each subscription is allowed on exactly its key.
Every node is a client with multicast scouting and gossip off (peers could route around
the router). The router reads the policy once, at its start.
"""

from __future__ import annotations

import base64
import datetime
import ipaddress
import json
import os
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

MANIFEST = "secure.json"
USERS = "users.txt"
FORMAT = "fdi-secure/1"
ALWAYS_HOSTS = ("localhost", "127.0.0.1", "router")
CERT_DAYS = 1825

PUT, SUB, QUERY, REPLY, QUERYABLE = ("put", "declare_subscriber", "query", "reply",
                                     "declare_queryable")
TOKEN, LIVE_SUB, LIVE_QUERY = ("liveliness_token", "declare_liveliness_subscriber",
                               "liveliness_query")


class SecureError(ValueError):
    """A secure directory that cannot be written or used (the message says why)."""


def node_names(n: int) -> list[str]:
    """Every node of a run of ``n`` robots that joins as a client of the router."""
    return ["world", "netem", "recorder", *(f"agent-{i}" for i in range(n))]


# ---------------------------------------------------------------------- the policy


def _rule(rid: str, messages: Iterable[str], flows: Iterable[str], keys: Iterable[str]
          ) -> dict[str, Any]:
    return {"id": rid, "messages": list(messages), "flows": list(flows),
            "permission": "allow", "key_exprs": list(keys)}


def node_rules(node: str, run: str) -> list[dict[str, Any]]:
    """The allow rules of one node (ingress: what it sends the router; egress: what the
    router sends it)."""
    r = f"fdi/{run}"
    ctl = [f"{r}/ctl/*"]
    if node == "world":
        puts = [f"{r}/truth", f"{r}/sense/*", f"{r}/ctl/*"]
        subs = [f"{r}/cmd/*"]
        token = f"{r}/alive/world/0"
    elif node == "netem":
        puts = [f"{r}/rx/*", f"{r}/netem/stats"]
        subs = [f"{r}/tx/*", f"{r}/truth", *ctl]
        token = f"{r}/alive/netem/0"
    elif node == "recorder":
        puts = []
        subs = [f"{r}/truth", f"{r}/diag/*", f"{r}/netem/stats", *ctl]
        token = f"{r}/alive/recorder/0"
    elif node.startswith("agent-"):
        i = int(node.split("-", 1)[1])
        puts = [f"{r}/tx/{i}", f"{r}/cmd/{i}", f"{r}/diag/{i}"]
        subs = [f"{r}/sense/{i}", f"{r}/rx/{i}", *ctl]
        token = f"{r}/alive/agent/{i}"
    else:
        raise SecureError(f"unknown node {node!r}")
    # The subscriptions others declare on what this node puts: a subscriber of
    # "fdi/run/sense/3" is covered by "fdi/*/sense/*", of "fdi/run/tx/*" by "fdi/*/tx/*".
    put_subs = [k.rsplit("/", 1)[0] + "/*" if k.rsplit("/", 1)[1].isdigit() else k
                for k in puts]
    rules = [_rule(f"{node}.sub", [SUB], ["ingress"], subs),
             _rule(f"{node}.recv", [PUT], ["egress"], subs),
             _rule(f"{node}.token", [TOKEN], ["ingress"], [token])]
    if puts:
        rules += [_rule(f"{node}.put", [PUT], ["ingress"], puts),
                  _rule(f"{node}.reach", [SUB], ["egress"], sorted(set(put_subs)))]
    if node == "world":
        rules += [_rule("world.serve", [QUERYABLE, REPLY], ["ingress"], [f"{r}/ctl/config"]),
                  _rule("world.asked", [QUERY], ["egress"], [f"{r}/ctl/config"])]
    return rules


def common_rules(run: str) -> list[dict[str, Any]]:
    """What every node may do: ask the world for the config, watch who is alive, ask
    for and answer a resync."""
    r = f"fdi/{run}"
    resync = [f"{r}/ctl/resync"]
    return [
        _rule("all.resync", [PUT, SUB], ["ingress"], resync),
        _rule("all.resync_seen", [PUT, SUB], ["egress"], resync),
        _rule("all.config", [QUERY], ["ingress"], [f"{r}/ctl/config"]),
        _rule("all.config_reply", [REPLY, QUERYABLE], ["egress"], [f"{r}/ctl/config"]),
        _rule("all.alive", [LIVE_SUB, LIVE_QUERY], ["ingress"], [f"{r}/alive/**"]),
        _rule("all.alive_seen", [TOKEN, REPLY], ["egress"], [f"{r}/alive/**"]),
    ]


def access_control(n: int, run: str, tls: bool) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny, one subject per node (by
    username, or by certificate common name with TLS), one policy per node."""
    by = "cert_common_names" if tls else "usernames"
    rules = common_rules(run)
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for node in node_names(n):
        own = node_rules(node, run)
        rules += own
        subjects.append({"id": node, by: [node]})
        policies.append({"id": node, "subjects": [node],
                         "rules": [x["id"] for x in own] + [x["id"] for x in
                                                             common_rules(run)]})
    # Routers of other hosts (several hosts, one router each) route everything.
    rules.append(_rule("router.all", [PUT, SUB, QUERY, REPLY, QUERYABLE, TOKEN, LIVE_SUB,
                                      LIVE_QUERY], ["ingress", "egress"], ["fdi/**"]))
    subjects.append({"id": "router", by: ["router"]})
    policies.append({"id": "router", "subjects": ["router"], "rules": ["router.all"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# ---------------------------------------------------------------------- certificates


@dataclass(frozen=True)
class Pem:
    """A certificate and its private key, PEM."""

    cert: bytes
    key: bytes


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def make_certs(names: Iterable[str], hosts: Iterable[str]) -> tuple[Pem, dict[str, Pem]]:
    """A CA and one certificate per name (ECDSA P-256, common name = the name). The
    router's carries ``hosts`` as subject alternative names; the others are client
    certificates."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC) - datetime.timedelta(minutes=5)
    until = now + datetime.timedelta(days=CERT_DAYS)

    def pem_key(k: ec.EllipticCurvePrivateKey) -> bytes:
        return k.private_bytes(serialization.Encoding.PEM,
                               serialization.PrivateFormat.PKCS8,
                               serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "fdi run CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(True, False, False, False, False, True, True, False,
                                       False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()),
                         critical=False)
          .sign(ca_key, hashes.SHA256()))
    ca_pem = Pem(ca.public_bytes(serialization.Encoding.PEM), pem_key(ca_key))
    out: dict[str, Pem] = {}
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        b = (x509.CertificateBuilder()
             .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
             .issuer_name(ca_name).public_key(key.public_key())
             .serial_number(x509.random_serial_number())
             .not_valid_before(now).not_valid_after(until)
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                 ca_key.public_key()), critical=False))
        if name == "router":
            sans: list[x509.GeneralName] = []
            for h in dict.fromkeys((*ALWAYS_HOSTS, *hosts)):
                try:
                    sans.append(x509.IPAddress(ipaddress.ip_address(h)))
                except ValueError:
                    sans.append(x509.DNSName(h))
            b = b.add_extension(x509.SubjectAlternativeName(sans), critical=False)
            eku = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        else:
            b = b.add_extension(x509.SubjectAlternativeName([x509.DNSName(name)]),
                                critical=False)
            eku = [ExtendedKeyUsageOID.CLIENT_AUTH]
        b = b.add_extension(x509.ExtendedKeyUsage(eku), critical=False)
        cert = b.sign(ca_key, hashes.SHA256())
        out[name] = Pem(cert.public_bytes(serialization.Encoding.PEM), pem_key(key))
    return ca_pem, out


# ---------------------------------------------------------------------- configs


def _scouting_off() -> dict[str, Any]:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def client_config(node: str, password: str, endpoint: str, ca: Pem | None,
                  pem: Pem | None) -> dict[str, Any]:
    """A node's Zenoh client config: its credentials, the router's endpoint, no scouting
    (and with TLS its certificate, the CA and TLS only)."""
    transport: dict[str, Any] = {"auth": {"usrpwd": {"user": node, "password": password}}}
    if ca is not None and pem is not None:
        transport["link"] = {"protocols": ["tls"], "tls": {
            "root_ca_certificate_base64": _b64(ca.cert),
            "connect_private_key_base64": _b64(pem.key),
            "connect_certificate_base64": _b64(pem.cert),
            "enable_mtls": True}}
    return {"mode": "client", "connect": {"endpoints": [endpoint]},
            "scouting": _scouting_off(), "transport": transport}


def router_config(n: int, run: str, password: str, endpoint: str, ca: Pem | None,
                  pem: Pem | None) -> dict[str, Any]:
    """The router's config: the users file (relative to this file), its own credentials
    (to join other hosts' routers), the access-control policy, no scouting."""
    transport: dict[str, Any] = {"auth": {"usrpwd": {
        "user": "router", "password": password, "dictionary_file": USERS}}}
    if ca is not None and pem is not None:
        transport["link"] = {"protocols": ["tls"], "tls": {
            "root_ca_certificate_base64": _b64(ca.cert),
            "listen_private_key_base64": _b64(pem.key),
            "listen_certificate_base64": _b64(pem.cert),
            "connect_private_key_base64": _b64(pem.key),
            "connect_certificate_base64": _b64(pem.cert),
            "enable_mtls": True}}
    return {"mode": "router", "listen": {"endpoints": [endpoint]},
            "scouting": _scouting_off(), "transport": transport,
            "access_control": access_control(n, run, ca is not None)}


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def _json5(header: str, data: dict[str, Any]) -> str:
    """JSON is json5; a comment line on top says what the file is."""
    return f"// {header}\n" + json.dumps(data, indent=2) + "\n"


def init(directory: str | Path, n: int, *, tls: bool = False, run_id: str | None = None,
         hosts: tuple[str, ...] = (), force: bool = False) -> list[Path]:
    """Write a secure set for ``n`` robots into ``directory``; returns the files."""
    from fdi.wire import WireError, check_run_id

    if n < 1:
        raise SecureError(f"--n must be >= 1, got {n}")
    run = "*"
    if run_id is not None:
        try:
            run = check_run_id(run_id)
        except WireError:
            raise SecureError(f"bad run id {run_id!r}") from None
    d = Path(directory)
    if (d / MANIFEST).exists() and not force:
        raise SecureError(f"{d} already holds a secure set (use --force to replace it)")
    d.mkdir(parents=True, exist_ok=True)
    scheme = "tls" if tls else "tcp"
    nodes = node_names(n)
    passwords = {name: secrets.token_urlsafe(18) for name in ["router", *nodes]}
    ca, pems = make_certs(["router", *nodes], hosts) if tls else (None, {})
    made: list[Path] = []

    def write(name: str, text: str) -> None:
        _write_private(d / name, text)
        made.append(d / name)

    write(USERS, "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    write("router.json5", _json5(
        f"fdi router config ({n} robots, run {run}): fdi router --zenoh-config THIS",
        router_config(n, run, passwords["router"], f"{scheme}/0.0.0.0:7447", ca,
                      pems.get("router"))))
    for node in nodes:
        write(f"{node}.json5", _json5(
            f"fdi {node} client config: --zenoh-config THIS (--connect overrides the "
            "endpoint)",
            client_config(node, passwords[node], f"{scheme}/127.0.0.1:7447", ca,
                          pems.get(node))))
    if ca is not None:
        (d / "ca.pem").write_bytes(ca.cert)  # public: for inspection (openssl x509 ...)
        made.append(d / "ca.pem")
    manifest = {"format": FORMAT, "n": n, "run_id": run_id, "tls": tls,
                "hosts": list(hosts), "nodes": nodes}
    (d / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    made.append(d / MANIFEST)
    return made


class SecureDir:
    """An ``fdi secure init`` directory in use."""

    def __init__(self, directory: str | Path) -> None:
        self.path = Path(directory)
        mf = self.path / MANIFEST
        if not mf.exists():
            raise SecureError(f"{self.path} is not a secure directory (no {MANIFEST}): "
                              f"make one with `fdi secure init --n N {self.path}`")
        try:
            self.manifest = json.loads(mf.read_text())
        except ValueError as exc:
            raise SecureError(f"{mf}: {exc}") from None
        if self.manifest.get("format") != FORMAT:
            raise SecureError(f"{mf}: unknown format {self.manifest.get('format')!r}")
        self.n = int(self.manifest["n"])
        self.tls = bool(self.manifest.get("tls"))
        self.run_id: str | None = self.manifest.get("run_id")

    def check_robots(self, n: int, run_id: str | None = None) -> None:
        if n > self.n:
            raise SecureError(f"{self.path} has credentials for {self.n} robots, the run "
                              f"has {n}: `fdi secure init --n {n} ...`")
        if run_id is not None and self.run_id is not None and run_id != self.run_id:
            raise SecureError(f"{self.path} admits run {self.run_id!r} only, not {run_id!r}")

    def config_path(self, node: str) -> Path:
        """The Zenoh config of ``node`` (``router``, ``world``, ``netem``, ``recorder`` or
        ``agent-<i>``)."""
        p = self.path / f"{node}.json5"
        if not p.exists():
            raise SecureError(f"{self.path} has no config for {node}")
        return p

    def endpoint_scheme(self, endpoint: str) -> str:
        """``endpoint`` with the scheme this set uses (tls/ or tcp/)."""
        rest = endpoint.split("/", 1)[1] if "/" in endpoint else endpoint
        return f"{'tls' if self.tls else 'tcp'}/{rest}"
