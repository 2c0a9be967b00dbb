"""A secured host router counts what it refuses, and ``lfh status`` reads the counts.

The router is the real one ``lfh up --host`` starts (``python -m
lfh_casadi.cli.up --router RIG HOST``, mutual TLS and the rig's access policy
on 127.0.0.1). Intruders as in ``test_security``: sessions without a
certificate and with another CA's (refused handshakes), one with the rig
CA's certificate of a host the policy does not name (a link whose every
message is dropped), and the operator host's certificate publishing the
drone host's ``state`` and ``constraints`` (denied messages; the router
host's own certificate may publish everything, its router forwards the
rig). Its clock reply must
count each of them, and nothing for what the policy allows.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from bridge import messages as M
from bridge.audit import AccessAudit, refusal
from bridge.keys import Keys
from bridge.security import BusSecurity, TlsFiles
from tests.bridge.test_security import intruder_tls, lfh_certs, raw_config, rig_text
from tests.support import REPO_ROOT
from tests.support.net import free_tcp_port, wait_until

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("cryptography")

KEYS = Keys("sim1")    # the robot of the bundled two-host rig


def loopback_rig(tmp_path, port: int):
    """The bundled two-host sim rig on 127.0.0.1, its certificates, and a guest's.

    ``lfh certs`` of a rig text that also names ``guest`` gives a certificate of
    the rig's CA to a host the rig file itself (hence its access policy) omits.
    """
    (tmp_path / "certs.toml").write_text(rig_text(port, "guest"), encoding="utf-8")
    lfh_certs(tmp_path / "certs.toml", tmp_path / "certs")
    (tmp_path / "other.toml").write_text(rig_text(port), encoding="utf-8")
    lfh_certs(tmp_path / "other.toml", tmp_path / "other")
    text = (REPO_ROOT / "lfh_casadi" / "data" / "two-host-sim-rig.toml").read_text()
    text = (text.replace("tcp/10.0.0.1:7448", "tcp/127.0.0.1:7448")
            .replace("tcp/10.0.0.2:7447", f"tcp/127.0.0.1:{port}"))
    assert f"127.0.0.1:{port}" in text
    (tmp_path / "rig.toml").write_text(text, encoding="utf-8")
    return tmp_path / "rig.toml", {"certs": tmp_path / "certs", "other": tmp_path / "other"}


def host_security(certs, host: str) -> BusSecurity:
    return BusSecurity(TlsFiles.for_host(certs / "ca.pem", certs, host), KEYS.robot,
                       {"operator": ("stylus", "record"), "drone": ("sim", "record")},
                       router="drone")

# lines as Zenoh 1.10 writes them (colours and all)
DENIED = ("\x1b[2m2026-12-17T18:39:46.133117Z\x1b[0m \x1b[35mTRACE\x1b[0m rx-0 ThreadId(09) "
          "\x1b[2mzenoh::net::routing::interceptor::access_control\x1b[0m\x1b[2m:\x1b[0m "
          "aaab on Interface(lo)+Transport(Tcp)+aaab is unauthorized to Put (ingress) on "
          "lfh/r1/cmd_vel\n")
ALLOWED = DENIED.replace("is unauthorized", "is authorized")
TLS = ("2026-12-17T18:36:26.458484Z  WARN acc-0 ThreadId(05) zenoh_link_tls::unicast: "
       "received fatal alert: BadCertificate. Hint: increase the system open file limit.\n")


def test_refusals_are_told_from_the_rest_of_zenohs_log(tmp_path) -> None:
    out = (tmp_path / "forwarded.txt").open("w")
    seen: list[tuple[str, str]] = []
    audit = AccessAudit(forward=out, on_refusal=lambda c, d: seen.append((c, d)))
    for line in (DENIED, DENIED, ALLOWED, TLS,
                 DENIED.replace("Put (ingress)", "Declare Subscriber (egress)"),
                 "2026-12-17T18:36:26Z  WARN ThreadId(01) zenoh::net::runtime: link lost\n",
                 "2026-12-17T18:36:26Z DEBUG ThreadId(01) zenoh_link_tls::utils: Loading.\n"):
        audit.feed(line)
    out.close()
    audit.feed("2026-12-17T18:42:52Z  INFO acc-0 ThreadId(05) zenoh::net::routing::interceptor"
               "::access_control: 8f21 did not match any configured ACL subject. Default "
               "permission `Deny` will be applied on all messages\n")
    assert audit.counters() == {"acl/denied": 3, "acl/denied/put": 2,
                                "acl/denied/declare_subscriber": 1, "tls/refused": 1,
                                "acl/unknown_subject": 1}
    assert seen[0] == ("acl/denied/put", "lfh/r1/cmd_vel")
    assert seen[2] == ("tls/refused", "received fatal alert: BadCertificate")
    # warnings that are not refusals reach stderr; the trace of allowed messages does not
    assert (tmp_path / "forwarded.txt").read_text().splitlines() == [
        "2026-12-17T18:36:26Z  WARN ThreadId(01) zenoh::net::runtime: link lost"]
    assert refusal(ALLOWED) is None


@pytest.mark.parametrize("cut", [1, 7, 40, 333])
def test_chunks_cut_anywhere_count_as_whole_lines(tmp_path, cut) -> None:
    # the reader thread gets the pipe in chunks that end anywhere, colours and all
    warn = "\x1b[33m WARN\x1b[0m ThreadId(01) \x1b[2mzenoh::net::runtime\x1b[0m: link lost\n"
    log = (ALLOWED * 50 + DENIED + ALLOWED * 3 + TLS + warn + DENIED).encode()
    out = (tmp_path / "forwarded.txt").open("w")
    audit = AccessAudit(forward=out)
    rest = b""
    for i in range(0, len(log), cut):
        rest = audit.feed_bytes(rest + log[i:i + cut])
    out.close()
    assert rest == b""
    assert audit.counters() == {"acl/denied": 2, "acl/denied/put": 2, "tls/refused": 1,
                                "acl/unknown_subject": 0}
    forwarded = (tmp_path / "forwarded.txt").read_text()
    assert forwarded == " WARN ThreadId(01) zenoh::net::runtime: link lost\n"


def test_poll_period_is_checked() -> None:
    with pytest.raises(ValueError, match="poll_s"):
        AccessAudit(poll_s=-1.0)


def open_retrying(config, timeout_s: float = 30.0):
    """``zenoh.open`` until it links (a client fails at once while the router starts up)."""
    t_end = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(config)
        except zenoh.ZError:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.3)


def clock_counters(session, host: str) -> dict[str, int]:
    """The refusal counts in ``host``'s clock reply."""
    for reply in session.get(KEYS.clock(host), timeout=2.0):
        if getattr(reply, "ok", None) is not None:
            return M.decode_status(reply.ok.payload.to_bytes()).counters
    return {}


@pytest.mark.timeout(120)
def test_the_hosts_router_counts_refused_handshakes_and_denied_messages(tmp_path) -> None:
    port = free_tcp_port()
    rig_file, rig = loopback_rig(tmp_path, port)
    router = subprocess.Popen([sys.executable, "-m", "lfh_casadi.cli.up", "--router",
                               str(rig_file), "drone"], cwd=REPO_ROOT,
                              stderr=subprocess.PIPE, text=True)
    endpoint = f"tls/127.0.0.1:{port}"
    try:
        from bridge.config import BusSettings
        from lfh_casadi.cli.up import wait_for_port

        assert wait_for_port(endpoint, 30.0), "the router does not listen"

        drone = open_retrying(BusSettings(mode="client", router=f"127.0.0.1:{port}",
                                          security=host_security(rig["certs"],
                                                                 "drone")).to_zenoh())
        operator = open_retrying(BusSettings(
            mode="client", router=f"127.0.0.1:{port}",
            security=host_security(rig["certs"], "operator")).to_zenoh())
        try:
            assert wait_until(lambda: clock_counters(drone, "drone") != {}, 30.0, 0.2)
            # counts from here on (a session of an earlier test still retrying this port
            # would be refused too)
            base = clock_counters(drone, "drone")
            # what the policy allows is not counted: each host's own keys
            for _ in range(50):
                drone.put(KEYS.state.key, b"state")
                operator.put(KEYS.cmd_vel.key, b"fly")
            # handshakes without a certificate, or with another CA's
            for kind in ("no certificate", "another CA"):
                intruder = zenoh.open(raw_config(intruder_tls(rig, kind), endpoint))
                time.sleep(0.5)
                assert not list(intruder.info.routers_zid()) + list(intruder.info.peers_zid())
                intruder.close()
            # a certificate of the rig's CA for a host the policy does not name
            guest = zenoh.open(raw_config(intruder_tls(rig, "unnamed host"), endpoint))
            try:
                assert wait_until(lambda: bool(list(guest.info.routers_zid())), 10.0)
                guest.put(KEYS.cmd_vel.key, b"fly")
            finally:
                guest.close()
            # the operator host's certificate, publishing the drone host's keys
            n = 40
            for _ in range(n):
                operator.put(KEYS.state.key, b"state")
                operator.put(KEYS.constraints.key, b"rows")
                time.sleep(0.005)
            assert wait_until(lambda: clock_counters(drone, "drone").get(
                "acl/denied/put", 0) >= base.get("acl/denied/put", 0) + 2 * n, 15.0, 0.2), \
                clock_counters(drone, "drone")
            now = clock_counters(drone, "drone")
            got = {k: v - base.get(k, 0) for k, v in now.items()}
        finally:
            drone.close()
            operator.close()
    finally:
        router.terminate()
        _, err = router.communicate(timeout=20)
    assert got["tls/refused"] >= 2, got
    assert got["acl/unknown_subject"] >= 1, got
    assert got["acl/denied/put"] == 2 * n, got          # not the hosts' own keys
    assert now["acl/denied"] == sum(v for k, v in now.items() if k.startswith("acl/denied/"))
    # the router said so on stderr, once per kind of refusal
    said = [line for line in err.splitlines() if "refused:" in line]
    assert any("tls/refused" in line for line in said), err[-2000:]
    assert sum("acl/denied/put" in line for line in said) == 1, err[-2000:]


def test_lfh_status_prints_a_routers_refusals() -> None:
    from lfh_casadi.cli.status import format_refusals

    line = format_refusals({"acl/denied": 5, "acl/denied/put": 4,
                            "acl/denied/declare_subscriber": 1, "tls/refused": 2})
    assert line is not None
    assert "2 TLS handshake(s)" in line and "5 message(s)" in line
    assert "declare_subscriber 1, put 4" in line
    assert format_refusals({}) is None        # a router without security counts nothing
    assert json.loads(json.dumps({"refused": {"tls/refused": 2}}))  # JSON-able as printed
