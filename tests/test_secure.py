"""A bus that admits only who belongs (docs/design.md §2.7): `fdi secure init` writes
usrpwd + ACL (and mutual TLS) configs that Zenoh accepts; a secured run's record equals
the unsecured one's; a client holding robot 4's credentials that puts on cmd/3, tx/3,
truth and sense/3 reaches nobody (while what it may put, on its own key, does arrive); a
wrong password and an anonymous client cannot connect, and the node says it was refused.

Loopback only, free ports; every process started here is stopped in a finally block.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import stat
import subprocess
import sys
import threading
from pathlib import Path

import msgpack
import pytest
import zenoh
from test_emulator import EVENTFUL, BackgroundClient, assert_same_record, launch

from fdi import secure, wire
from fdi.sim import Simulator
from fdi.zenoh_util import ZenohOptions, config_get, free_tcp_endpoint, make_config, open_session

N = EVENTFUL.n


# ------------------------------------------------------------------ the files


def test_init_writes_private_configs_zenoh_accepts(tmp_path: Path) -> None:
    made = secure.init(tmp_path / "s", 3, run_id="r1")
    d = tmp_path / "s"
    names = {p.name for p in made}
    assert names == {"users.txt", "router.json5", "world.json5", "netem.json5",
                     "recorder.json5", "agent-0.json5", "agent-1.json5", "agent-2.json5",
                     "secure.json"}
    for p in made:
        if p.name != "secure.json":
            assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    users = dict(line.split(":", 1) for line in (d / "users.txt").read_text().splitlines())
    assert set(users) == {"router", "world", "netem", "recorder", "agent-0", "agent-1",
                          "agent-2"}
    assert len(set(users.values())) == len(users)  # every node its own password
    for node in secure.node_names(3):
        cfg = make_config(ZenohOptions(config_file=str(d / f"{node}.json5")))
        assert config_get(cfg, "mode") == "client"
        assert config_get(cfg, "transport/auth/usrpwd/user") == node
        assert config_get(cfg, "transport/auth/usrpwd/password") == users[node]
        assert config_get(cfg, "scouting/multicast/enabled") is False
        assert config_get(cfg, "scouting/gossip/enabled") is False
    rcfg = make_config(ZenohOptions(config_file=str(d / "router.json5")))
    # the users file is found beside the config, wherever the directory is
    assert config_get(rcfg, "transport/auth/usrpwd/dictionary_file") == str(d / "users.txt")
    acl = config_get(rcfg, "access_control")
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == {*secure.node_names(3), "router"}
    with pytest.raises(secure.SecureError, match="already holds"):
        secure.init(d, 3)


def test_policy_gives_robot_i_only_its_own_keys() -> None:
    rules = {r["id"]: r for r in secure.node_rules("agent-3", "*")}
    assert rules["agent-3.put"]["key_exprs"] == ["fdi/*/tx/3", "fdi/*/cmd/3", "fdi/*/diag/3"]
    assert rules["agent-3.put"]["flows"] == ["ingress"]
    assert rules["agent-3.sub"]["key_exprs"] == ["fdi/*/sense/3", "fdi/*/rx/3", "fdi/*/ctl/*"]
    assert rules["agent-3.token"]["key_exprs"] == ["fdi/*/alive/agent/3"]
    everything = json.dumps(list(rules.values()))
    for other in ("/sense/4", "/tx/4", "/cmd/4", "truth", "/rx/*", "/sense/*"):
        assert other not in everything, other
    recorder = secure.node_rules("recorder", "r")
    assert not [r for r in recorder if "put" in r["messages"] and "ingress" in r["flows"]]
    world_puts = {k for r in secure.node_rules("world", "r") if r["id"] == "world.put"
                  for k in r["key_exprs"]}
    assert world_puts == {"fdi/r/truth", "fdi/r/sense/*", "fdi/r/ctl/*"}


def test_tls_set_has_a_ca_and_one_certificate_per_node(tmp_path: Path) -> None:
    from cryptography import x509

    secure.init(tmp_path, 2, tls=True, hosts=("hostA", "10.1.2.3"))
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    for node in secure.node_names(2):
        cfg = json.loads((tmp_path / f"{node}.json5").read_text().split("\n", 1)[1])
        tls = cfg["transport"]["link"]["tls"]
        assert cfg["transport"]["link"]["protocols"] == ["tls"]  # plain TCP off
        assert cfg["connect"]["endpoints"][0].startswith("tls/")
        cert = x509.load_pem_x509_certificate(base64.b64decode(tls["connect_certificate_base64"]))
        cn = cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value
        assert cn == node and cert.issuer == ca.subject
    router = json.loads((tmp_path / "router.json5").read_text().split("\n", 1)[1])
    acl = router["access_control"]
    assert all("cert_common_names" in s for s in acl["subjects"])
    rc = router["transport"]["link"]["tls"]
    cert = x509.load_pem_x509_certificate(base64.b64decode(rc["listen_certificate_base64"]))
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"localhost", "router", "hostA"} <= set(sans.get_values_for_type(x509.DNSName))
    assert {str(a) for a in sans.get_values_for_type(x509.IPAddress)} == {"127.0.0.1",
                                                                        "10.1.2.3"}


# ------------------------------------------------------------------ the bus


class Intruder(BackgroundClient):
    """Holds robot 4's credentials; puts what robot 4 may not (cmd/3, tx/3, truth,
    sense/3: well-formed messages for a tick far away, which every node would count as a
    wrong tick if they reached it) and, as the control, garbage on its own cmd/4 (which
    the world counts as undecodable msgpack)."""

    name = "intruder"

    def __init__(self, endpoint: str, run_id: str, config_file: Path) -> None:
        super().__init__(endpoint, run_id)
        self.config_file = config_file
        self.connected = threading.Event()
        self.sent = 0
        self.thread.start()

    def _open(self) -> zenoh.Session:
        return open_session(ZenohOptions(connect=[self.endpoint], mode="client",
                                         config_file=str(self.config_file)))

    def _run(self, session: zenoh.Session) -> None:
        self.connected.set()
        r, far = self.run, 10**6
        forbidden = {
            wire.key_cmd(r, 3): wire.encode_cmd(3, far, [9.0, 9.0]),
            wire.key_tx(r, 3): wire.encode_tx(3, 7, far, [1.0, 2.0], [0.0, 0.0], [], [],
                                              [], []),
            wire.key_truth(r): wire.encode_truth(far, 1.0, [[0.0, 0.0]] * N,
                                                 [[0.0, 0.0]] * N, [[0.0, 0.0]] * N,
                                                 [0.0, 0.0], [0.0, 0.0]),
            wire.key_sense(r, 3): wire.encode_sense(3, far, 1.0, [0.0, 0.0], [0.0, 0.0],
                                                    [], [], [], [0.0, 0.0], [0.0, 0.0]),
            wire.key_rx(r, 3): wire.encode_rx(3, far, []),
            wire.key_diag(r, 3): msgpack.packb({"v": 1, "type": "diag"}),
        }
        pubs = {k: session.declare_publisher(k) for k in forbidden}
        own = session.declare_publisher(wire.key_cmd(r, 4))
        while not self.stop.is_set():
            for k, pub in pubs.items():
                pub.put(forbidden[k])
                session.put(k, forbidden[k])  # undeclared puts too
            own.put(b"\xc1 not msgpack")
            self.sent += 1
            self.stop.wait(0.01)
        for pub in (*pubs.values(), own):
            pub.undeclare()


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "sim"
    Simulator(EVENTFUL).run(out)
    return out


@pytest.mark.slow
def test_intruder_with_robot_4_credentials_reaches_nobody(tmp_path: Path,
                                                          sim_dir: Path) -> None:
    sdir = tmp_path / "secure"
    secure.init(sdir, N)
    ep = free_tcp_endpoint()
    bad = Intruder(ep, "intrude", sdir / "agent-4.json5")
    try:
        s = launch(EVENTFUL, tmp_path / "emu", "intrude", listen=ep, secure=str(sdir))
    finally:
        bad.close()
    assert bad.connected.is_set() and bad.sent > 50, "the intruder never got on the bus"
    assert s["completed"]
    rej = s["wire_rejected"]
    print("rejected:", rej, "intruder rounds:", bad.sent)
    # What robot 4 may put arrives (the world counts the garbage on cmd/4) ...
    assert rej["world"].get("msgpack", 0) > 0, rej
    # ... and nothing of what it may not: no wrong tick, no stray kind, anywhere.
    assert set(rej["world"]) == {"msgpack"}, rej
    assert rej["agents"] == {} and rej["netem"] == {} and rej["recorder"] == {}, rej
    assert_same_record(tmp_path / "emu", sim_dir)


@pytest.mark.slow
def test_intruder_is_heard_without_security(tmp_path: Path) -> None:
    """The control: the same intruder on an open bus reaches the world, robot 3 and the
    recorder (so the test above can fail)."""
    ep = free_tcp_endpoint()
    cfg = tmp_path / "anon.json5"
    cfg.write_text('{ mode: "client", scouting: { multicast: { enabled: false } } }')
    bad = Intruder(ep, "open", cfg)
    short = dataclasses.replace(EVENTFUL, duration=1.0)
    try:
        s = launch(short, tmp_path / "emu", "open", listen=ep)
    finally:
        bad.close()
    rej = s["wire_rejected"]
    assert rej["world"].get("wrong_tick", 0) > 0, rej
    assert rej["recorder"].get("wrong_tick", 0) > 0, rej
    assert sum(rej["agents"].values()) > 0, rej


@pytest.mark.slow
@pytest.mark.parametrize("tls", [False, True], ids=["usrpwd", "tls"])
def test_secured_run_equals_unsecured(tmp_path: Path, sim_dir: Path, tls: bool) -> None:
    sdir = tmp_path / "secure"
    secure.init(sdir, N, tls=tls)
    s = launch(EVENTFUL, tmp_path / "emu", f"sec{int(tls)}", secure=str(sdir))
    assert s["completed"]
    assert not any(s["wire_rejected"].values()), s["wire_rejected"]
    assert_same_record(tmp_path / "emu", sim_dir)


# ------------------------------------------------------------------ refused


def _fdi(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "fdi.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.slow
@pytest.mark.parametrize("tls", [False, True], ids=["usrpwd", "tls"])
def test_wrong_password_and_anonymous_are_refused(tmp_path: Path, tls: bool) -> None:
    sdir = tmp_path / "secure"
    secure.init(sdir, 2, tls=tls)
    ep = free_tcp_endpoint()
    if tls:
        ep = "tls/" + ep.split("/", 1)[1]
    router = subprocess.Popen([sys.executable, "-m", "fdi.cli", "router", "--zenoh-config",
                               str(sdir / "router.json5"), "--listen", ep],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = router.stdout.readline() if router.stdout else ""
        assert "listening" in line, line
        good = (sdir / "agent-0.json5").read_text()
        bad = tmp_path / "bad.json5"
        user = json.loads(good.split("\n", 1)[1])["transport"]["auth"]["usrpwd"]
        bad.write_text(good.replace(user["password"], "not-the-password"))
        res = _fdi("agent", "--id", "0", "--zenoh-config", str(bad), "--connect", ep)
        assert res.returncode != 0
        assert "refused the credentials of user 'agent-0'" in res.stderr, res.stderr
        res = _fdi("agent", "--id", "0", "--connect", ep)
        assert res.returncode != 0
        assert "refused this node, which has no credentials" in res.stderr, res.stderr
        # and the right credentials do get in (the world is missing, so it waits: a
        # short --join-timeout ends it with the world's absence, not a refusal)
        res = _fdi("agent", "--id", "0", "--zenoh-config", str(sdir / "agent-0.json5"),
                   "--connect", ep, "--join-timeout", "1")
        assert "no world answered" in res.stderr and "refused" not in res.stderr, res.stderr
    finally:
        router.terminate()
        try:
            router.wait(10)
        except subprocess.TimeoutExpired:
            os.kill(router.pid, 9)
            router.wait(5)
        if router.stdout:
            router.stdout.close()
