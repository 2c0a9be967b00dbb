"""The bus beyond loopback: mutual TLS, the hosts' access policy, and the refusal without them.

The sessions are real Zenoh sessions on 127.0.0.1: a router with mutual TLS on
a ``tls/`` endpoint and the rig's access policy, clients with the hosts'
certificates (made by ``lfh certs`` itself), and intruders built by hand
(no certificate, a certificate from another CA, a certificate of the right CA
for a host the policy does not name). What an intruder puts carries its own
payload, so the subscriber tells it apart from the legitimate traffic that
flows in the same window (the positive control that the subscriber works).
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge import config as C
from bridge import security as S
from bridge.keys import Keys
from lfh_casadi.errors import ValidationError
from tests.support.net import free_tcp_port, wait_until

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("cryptography")

ROBOT = "r1"
HOSTS = {"operator": ("touch", "record"), "drone": ("tello", "mocap-state", "sdf", "record")}
KEYS = Keys(ROBOT)


def rig_text(port: int, extra_host: str = "") -> str:
    text = (f'router = "drone"\n'
            f'[hosts.operator]\nendpoint = "tcp/127.0.0.1:7448"\nnodes = ["touch", "record"]\n'
            f'[hosts.drone]\nendpoint = "tcp/127.0.0.1:{port}"\n'
            f'nodes = ["tello", "mocap-state", "sdf", "record"]\n')
    if extra_host:
        text += f'[hosts.{extra_host}]\nendpoint = "tcp/127.0.0.1:7449"\nnodes = []\n'
    return text + '[security]\nca = "certs/ca.pem"\ncerts = "certs"\n'


def lfh_certs(rig: Path, out: Path) -> None:
    from lfh_casadi.cli.main import main

    assert main(["certs", str(rig), "--out", str(out)]) == 0


@pytest.fixture(scope="module")
def rig(tmp_path_factory) -> dict:
    """A rig's certificates (by ``lfh certs``), another CA's, and the router's port."""
    root = tmp_path_factory.mktemp("rig")
    port = free_tcp_port()
    # "guest": a certificate of the rig's CA for a host the access policy (HOSTS) omits
    (root / "rig.toml").write_text(rig_text(port, "guest"), encoding="utf-8")
    lfh_certs(root / "rig.toml", root / "certs")
    # the same host names under another CA
    (root / "other.toml").write_text(rig_text(port), encoding="utf-8")
    lfh_certs(root / "other.toml", root / "other")
    return {"root": root, "port": port, "certs": root / "certs", "other": root / "other"}


def security(certs: Path, host: str) -> S.BusSecurity:
    return S.BusSecurity(S.TlsFiles.for_host(certs / "ca.pem", certs, host), ROBOT, HOSTS,
                         router="drone")


class Received:
    """Payloads received per key, thread-safe."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.by_key: dict[str, list[bytes]] = {}

    def __call__(self, sample) -> None:
        with self.lock:
            self.by_key.setdefault(str(sample.key_expr), []).append(bytes(sample.payload))

    def payloads(self, key: str) -> list[bytes]:
        with self.lock:
            return list(self.by_key.get(key, ()))


def raw_config(tls: dict, endpoint: str) -> zenoh.Config:
    """An intruder's config, built by hand (BusSettings would refuse or secure it)."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("peer"))
    cfg.insert_json5("listen/endpoints", json.dumps([]))
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if tls:
        cfg.insert_json5("transport/link/tls", json.dumps(tls))
    return cfg


@pytest.fixture(scope="module")
def bus(rig):
    """The drone host's router (mTLS + policy) and a drone-host subscriber to everything."""
    port = rig["port"]
    router = zenoh.open(C.BusSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"],
                                      security=security(rig["certs"], "drone")).to_zenoh())
    sub_session = zenoh.open(C.BusSettings(mode="client", router=f"127.0.0.1:{port}",
                                           security=security(rig["certs"], "drone")).to_zenoh())
    received = Received()
    sub = sub_session.declare_subscriber(KEYS.all, received)
    yield {"router": router, "session": sub_session, "received": received,
           "endpoint": f"tls/127.0.0.1:{port}"}
    sub.undeclare()
    sub_session.close()
    router.close()


# ------------------------------------------------------------------ pure parts


@pytest.mark.parametrize("endpoint, loopback", [
    ("tcp/127.0.0.1:7447", True), ("tcp/127.3.4.5:1", True), ("tls/[::1]:7447", True),
    ("tcp/localhost:7447", True), ("unixsock-stream//tmp/lfh.sock", True),
    ("tcp/0.0.0.0:7447", False), ("tcp/[::]:7447", False), ("tcp/10.0.0.2:7447", False),
    ("tls/192.168.1.10:7447", False), ("tcp/drone.local:7447", False),
    ("udp/10.0.0.2:7447", False),
])
def test_only_loopback_addresses_count_as_loopback(endpoint, loopback) -> None:
    assert S.is_loopback(endpoint) is loopback


def test_a_host_may_publish_exactly_its_nodes_keys_and_their_status() -> None:
    got = S.host_publications(ROBOT, "operator", HOSTS["operator"])
    assert set(got) == {"lfh/r1/cmd_vel", "lfh/r1/gains", "lfh/r1/status/device",
                        "lfh/r1/status/recorder-operator"}
    drone = S.host_publications(ROBOT, "drone", HOSTS["drone"])
    assert "lfh/r1/state" in drone and "lfh/r1/constraints" in drone
    assert "lfh/r1/cmd_vel" not in drone and "lfh/r1/gains" not in drone
    # the key table names the same publishers: every key granted to a node is one of ours
    for key in (*got, *drone):
        assert KEYS.spec_for(key.replace("*", "x")) is not None, key


_NODES = sorted(S.NODE_PUBLISHES)


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(st.sampled_from(["operator", "drone", "mocap", "vision"]),
                       st.lists(st.sampled_from(_NODES), max_size=4, unique=True),
                       min_size=1, max_size=4))
def test_hosts_recordings_cover_every_key_and_leave_out_only_other_hosts_streams(hosts) -> None:
    from fnmatch import fnmatchcase

    hosts = {h: tuple(dict.fromkeys([*nodes, "record"])) for h, nodes in hosts.items()}
    recorded = {h: S.host_recording(ROBOT, hosts, h) for h in hosts}

    def covered(key: str, exprs) -> bool:
        return any(fnmatchcase(key, e) for e in exprs)

    concrete = [s.key.replace("<", "").replace(">", "") for s in KEYS.specs()]
    for key in concrete:    # every key is in some host's recording
        assert any(covered(key, r) for r in recorded.values()), (key, recorded)
    for h, exprs in recorded.items():
        mine = S.host_publications(ROBOT, h, hosts[h])
        theirs = {k for o in hosts if o != h for k in S.host_publications(ROBOT, o, hosts[o])}
        for key in mine:    # a host records what its own nodes publish
            assert covered(key.replace("*", "x"), exprs), (h, key)
        for key in concrete:
            if not covered(key, exprs):   # left out: only other hosts publish it
                assert any(fnmatchcase(key, t.replace("*", "[!/]*")) or key == t
                           for t in theirs), (h, key)
                assert not any(fnmatchcase(key, m) for m in mine), (h, key)
        assert covered(KEYS.status(f"recorder-{h}").key, exprs)  # the recorder's own markers
        assert covered(KEYS.clock_offsets.key, exprs)


def test_a_host_recording_names_a_host_of_the_rig() -> None:
    with pytest.raises(ValidationError, match="host"):
        S.host_recording(ROBOT, HOSTS, "laptop")


def test_every_rig_node_and_driver_has_an_entry_in_the_access_policy() -> None:
    from drivers.registry import DRIVERS
    from lfh_casadi.cli.rig import NODE_NAMES, OPTIONAL_NODE_NAMES

    missing = set(NODE_NAMES) | set(OPTIONAL_NODE_NAMES) | set(DRIVERS)
    missing -= set(S.NODE_PUBLISHES)
    assert not missing, f"add {sorted(missing)} to bridge.security.NODE_PUBLISHES"


def test_docs_rig_md_holds_the_current_policy_table() -> None:
    from tests.support import REPO_ROOT

    text = (REPO_ROOT / "docs" / "rig.md").read_text(encoding="utf-8")
    assert S.markdown_table() in text, "regenerate with bridge.security.markdown_table()"


def test_the_policy_denies_by_default_and_names_hosts_by_certificate() -> None:
    acl = S.access_control(ROBOT, HOSTS, router="drone")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects == {"host-operator": ["operator"], "host-drone": ["drone"]}
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["publish-operator"]["flows"] == ["ingress"]
    assert set(rules["publish-drone"]["key_exprs"]) == {KEYS.all}  # the router forwards
    with pytest.raises(ValidationError) as err:
        S.access_control(ROBOT, {"operator": ("warp-drive",)})
    assert err.value.field == "hosts.operator.nodes"
    with pytest.raises(ValidationError) as err:
        S.access_control(ROBOT, HOSTS, router="ground")
    assert err.value.field == "router"
    # a session that knows its host trusts links over a Unix socket as that host's own
    # (a node and its router, lfh up's socket in a 0700 folder); one that does not, none
    local = S.access_control(ROBOT, HOSTS, router="drone", local="operator")
    socket_subject = {"id": "local-socket", "link_protocols": list(S.LOCAL_PROTOCOLS)}
    assert socket_subject in local["subjects"] and socket_subject not in acl["subjects"]
    (policy,) = [p for p in local["policies"] if p["subjects"] == ["local-socket"]]
    rules = {r["id"]: r for r in local["rules"]}
    assert {k for r in policy["rules"] for k in rules[r]["key_exprs"]} == {
        KEYS.all, f"{KEYS.prefix}/clock/*"}


@pytest.mark.parametrize("kwargs, field", [
    ({"listen": ["tcp/0.0.0.0:7448"]}, "listen"),
    ({"listen": ["tcp/[::]:7448"]}, "listen"),
    ({"connect": ["tcp/10.0.0.2:7447"]}, "connect"),
    ({"mode": "client", "router": "192.168.1.10:7447"}, "router"),
    ({"listen": ["tls/127.0.0.1:7448"]}, "listen"),
])
def test_the_network_without_security_is_refused_with_what_to_configure(kwargs, field) -> None:
    with pytest.raises(ValidationError) as err:
        C.BusSettings(**kwargs)
    assert err.value.field == field
    msg = str(err.value)
    for needed in ("[security]", "lfh certs", "--tls-ca", "--tls-cert", "--tls-key", "--acl"):
        assert needed in msg, (needed, msg)


def test_with_security_every_tcp_endpoint_becomes_tls_and_the_config_carries_it(rig) -> None:
    sec = security(rig["certs"], "operator")
    s = C.BusSettings(listen=["tcp/0.0.0.0:7448", "tcp/127.0.0.1:7450"],
                      router="10.0.0.2:7447", security=sec)
    assert s.listen == ("tls/0.0.0.0:7448", "tls/127.0.0.1:7450")
    assert s.connect == ("tls/10.0.0.2:7447",)
    cfg = s.to_zenoh()
    tls = json.loads(cfg.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert Path(tls["connect_certificate"]) == rig["certs"] / "operator.pem"
    assert json.loads(cfg.get_json("access_control/default_permission")) == "deny"
    with pytest.raises(ValidationError) as err:
        C.BusSettings(connect=["udp/10.0.0.2:7447"], security=sec)
    assert err.value.field == "connect"
    # loopback without security: exactly the config of before
    assert C.BusSettings().security is None
    assert json.loads(C.bus_config().get_json("access_control/enabled")) is False


def test_missing_tls_files_are_named_with_how_to_make_them(tmp_path) -> None:
    with pytest.raises(ValidationError) as err:
        S.TlsFiles.for_host(tmp_path / "ca.pem", tmp_path, "drone")
    assert err.value.field == "tls.ca" and "lfh certs" in str(err.value)


def test_security_flags_go_together_and_round_trip(rig) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--robot")
    C.add_bus_arguments(parser)
    certs = rig["certs"]
    with pytest.raises(ValidationError) as err:
        C.settings_from_args(parser.parse_args(["--robot", ROBOT,
                                                "--tls-ca", str(certs / "ca.pem")]))
    assert err.value.field == "--tls-cert" and "--tls-key" in str(err.value)
    sec = security(certs, "operator")
    argv = ["--robot", ROBOT, "--router", "10.0.0.2:7447", *C.security_args(sec)]
    s = C.settings_from_args(parser.parse_args(argv))
    assert s.security == sec and s.connect == ("tls/10.0.0.2:7447",)
    with pytest.raises(ValidationError) as err:
        C.settings_from_args(parser.parse_args(["--router", "10.0.0.2:7447"]))
    assert err.value.field == "router"


# ------------------------------------------------------------------ real sessions


def test_router_listens_on_loopback_tls_only(bus) -> None:
    links = [str(link) for link in bus["router"].info.links()]
    assert links and all("tls/127.0.0.1" in link for link in links), links


@pytest.mark.timeout(60)
def test_a_host_with_its_certificate_delivers_its_keys_but_not_another_hosts(rig, bus) -> None:
    received = bus["received"]
    port = rig["port"]
    with C.open_session(C.BusSettings(mode="client", router=f"127.0.0.1:{port}",
                                      security=security(rig["certs"], "operator"))) as op:
        def publish() -> None:
            op.put(KEYS.cmd_vel.key, b"operator cmd_vel")
            op.put(KEYS.state.key, b"operator state")   # the drone's key: dropped
            op.put(KEYS.gains.key, b"operator gains")

        assert wait_until(lambda: len(received.payloads(KEYS.gains.key)) >= 5, 20.0, 0.02,
                          each=publish), "the operator's own keys never arrived"
        for _ in range(20):  # more of the forbidden one after the allowed ones arrived
            publish()
            time.sleep(0.01)
        assert wait_until(lambda: len(received.payloads(KEYS.cmd_vel.key)) >= 25, 5.0, 0.02)
    assert b"operator state" not in received.payloads(KEYS.state.key)
    assert set(received.payloads(KEYS.cmd_vel.key)) == {b"operator cmd_vel"}


@pytest.mark.timeout(60)
def test_the_router_hosts_publications_reach_the_other_host(rig, bus) -> None:
    port = rig["port"]
    got = Received()
    with C.open_session(C.BusSettings(mode="client", router=f"127.0.0.1:{port}",
                                      security=security(rig["certs"], "operator"))) as op:
        sub = op.declare_subscriber(KEYS.all, got)
        assert wait_until(lambda: got.payloads(KEYS.state.key), 20.0, 0.02,
                          each=lambda: bus["session"].put(KEYS.state.key, b"drone state"))
        sub.undeclare()
    assert set(got.payloads(KEYS.state.key)) == {b"drone state"}


@pytest.mark.timeout(90)
def test_a_hosts_own_router_forwards_the_rig_to_its_nodes_and_the_rig_router_filters(
        rig, bus) -> None:
    # the operator host's router connects to the rig's router (on the drone host); the
    # operator's node connects to its own router, so every key reaches it under the
    # operator's own certificate, and what it publishes is checked at the drone's router
    received = bus["received"]
    port, local = rig["port"], free_tcp_port()
    op_router = C.BusSettings(mode="router", listen=[f"tcp/127.0.0.1:{local}"],
                              connect=[f"tcp/127.0.0.1:{port}"],
                              security=security(rig["certs"], "operator"))
    assert op_router.security.host == "operator"  # from the certificate's common name
    got = Received()
    with C.open_session(op_router), \
            C.open_session(C.BusSettings(mode="client", router=f"127.0.0.1:{local}",
                                         security=security(rig["certs"], "operator"))) as node:
        sub = node.declare_subscriber(KEYS.all, got)
        mark = b"operator via its router"

        def publish() -> None:
            bus["session"].put(KEYS.state.key, b"drone state")
            node.put(KEYS.cmd_vel.key, mark)
            node.put(KEYS.state.key, mark)  # not the operator's key: dropped at the rig router

        assert wait_until(lambda: b"drone state" in got.payloads(KEYS.state.key)
                          and mark in received.payloads(KEYS.cmd_vel.key), 30.0, 0.02,
                          each=publish), "no traffic through the operator's router"
        for _ in range(20):
            publish()
            time.sleep(0.01)
        sub.undeclare()
    assert b"drone state" in got.payloads(KEYS.state.key)
    assert mark not in received.payloads(KEYS.state.key)


def intruder_tls(rig, kind: str) -> dict:
    certs, other = rig["certs"], rig["other"]
    if kind == "no certificate":
        return {"root_ca_certificate": str(certs / "ca.pem")}
    # enable_mtls: a connecting session presents its certificate only with it
    if kind == "another CA":
        return {"root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True,
                "connect_certificate": str(other / "operator.pem"),
                "connect_private_key": str(other / "operator.key")}
    if kind == "unnamed host":
        return {"root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True,
                "connect_certificate": str(certs / "guest.pem"),
                "connect_private_key": str(certs / "guest.key")}
    raise AssertionError(kind)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("kind", ["no certificate", "another CA", "plain tcp", "unnamed host"])
def test_an_intruder_never_delivers_anything(rig, bus, kind) -> None:
    received = bus["received"]
    port = rig["port"]
    if kind == "plain tcp":
        cfg = raw_config({}, f"tcp/127.0.0.1:{port}")
    else:
        cfg = raw_config(intruder_tls(rig, kind), f"tls/127.0.0.1:{port}")
    intruder = zenoh.open(cfg)
    stolen = Received()
    try:
        spy = intruder.declare_subscriber(KEYS.all, stolen)
        mark = f"intruder {kind}".encode()
        start = len(received.payloads(KEYS.cmd_vel.key))

        def publish() -> None:
            for key in (KEYS.cmd_vel.key, KEYS.gains.key, KEYS.state.key):
                intruder.put(key, mark)
            bus["session"].put(KEYS.state.key, b"drone state")

        # the legitimate state flows to the drone host's subscriber meanwhile (control)
        before = len(received.payloads(KEYS.state.key))
        assert wait_until(lambda: len(received.payloads(KEYS.state.key)) > before + 20, 10.0,
                          0.02, each=publish)
        for _ in range(50):
            publish()
            time.sleep(0.02)
        spy.undeclare()
        linked = list(intruder.info.routers_zid()) + list(intruder.info.peers_zid())
        # the TLS handshake keeps out all but the one with a certificate of the rig's CA,
        # whose link the access policy then leaves empty
        assert bool(linked) is (kind == "unnamed host"), (kind, linked)
    finally:
        intruder.close()
    for key in (KEYS.cmd_vel.key, KEYS.gains.key, KEYS.state.key):
        assert mark not in received.payloads(key), (kind, key)
    assert len(received.payloads(KEYS.cmd_vel.key)) >= start
    # its own puts reach its own subscriber; nothing of the rig's does
    leaked = {k: v for k, v in stolen.by_key.items() if set(v) - {mark}}
    assert not leaked, f"{kind}: the intruder received {sorted(leaked)}"
