"""Rig files that span hosts: [hosts], router, [security], [supervise]; restart budgets; clocks."""

from __future__ import annotations

from pathlib import Path

import pytest
import tomllib

from lfh_casadi.cli.rig import DEFAULT_RESTART, load_rig, parse_rig
from lfh_casadi.cli.status import clock_offset
from lfh_casadi.cli.up import Restarts, local_endpoint, restart_folder, router_settings
from lfh_casadi.errors import ValidationError

EXAMPLE = Path(__file__).resolve().parents[3] / "lfh_casadi" / "data" / "two-host-sim-rig.toml"

HOSTS = """
robot = "r1"
router = "drone"
[hosts.operator]
endpoint = "tcp/10.0.0.1:7448"
nodes = ["stylus", "record"]
[hosts.drone]
endpoint = "tcp/10.0.0.2:7447"
nodes = ["sim", "record"]
[gains]
person = { k1 = 1.0, k2 = 2.0 }
"""


def rig_of(text: str, path: Path | None = None):
    return parse_rig(tomllib.loads(text), path)


def field_of(text: str) -> str:
    with pytest.raises(ValidationError) as exc:
        rig_of(text)
    return exc.value.field


def test_the_example_two_host_rig_parses_with_every_table() -> None:
    rig = load_rig(EXAMPLE)
    assert rig.router == "drone" and set(rig.hosts) == {"operator", "drone"}
    assert rig.endpoint == rig.hosts["drone"].endpoint          # the router host's
    assert rig.hosts_of("record") == ("operator", "drone")
    assert rig.hosts_of("sim") == ("drone",)
    assert rig.security.ca == EXAMPLE.parent / "certs" / "ca.pem"   # relative to the file
    assert rig.security.cert("drone") == EXAMPLE.parent / "certs" / "drone.pem"
    assert rig.security.key("operator") == EXAMPLE.parent / "certs" / "operator.key"
    assert rig.security.audit is True                                # the default
    quiet = rig_of(HOSTS + '[security]\nca = "ca.pem"\ncerts = "c"\naudit = false\n')
    assert quiet.security.audit is False
    assert rig.supervise.policy("record") == "restart" and rig.supervise.policy("sim") == "stop"


def test_a_hosts_recorder_records_its_scope_and_lfh_up_tells_it_its_host() -> None:
    from lfh_casadi.cli.up import host_node_command

    rig = rig_of(HOSTS, EXAMPLE)
    assert rig.record.scope == "host"                                  # the default
    drone = rig.recorded_keys("drone")
    assert "lfh/r1/state" in drone and "lfh/r1/sample" not in drone   # the sim's, not the loop's
    assert "lfh/r1/sample" in rig.recorded_keys("operator")
    assert rig.recorded_keys(None) is None                             # no host: everything
    assert rig_of(HOSTS + '[record]\nscope = "rig"\n').recorded_keys("drone") is None
    assert rig_of(HOSTS.replace('router = "drone"\n', "").split("[hosts.operator]")[0]
                  + "[gains]\nperson = { k1 = 1.0, k2 = 2.0 }\n").recorded_keys("drone") is None
    with pytest.raises(ValidationError, match="laptop"):
        rig.recorded_keys("laptop")
    assert field_of(HOSTS + '[record]\nscope = "all"\n') == "scope"
    cmd = host_node_command("record", rig, "drone")
    assert cmd[cmd.index("--host") + 1] == "drone"


def test_hosts_give_every_node_one_host_and_a_union_of_nodes() -> None:
    rig = rig_of(HOSTS)
    assert rig.nodes == ("stylus", "record", "sim")
    assert rig.host("drone").nodes == ("sim", "record")


def test_a_rig_without_hosts_is_one_host_as_before() -> None:
    rig = rig_of(HOSTS.split("router")[0] + "[gains]\nperson = { k1 = 1.0, k2 = 2.0 }\n")
    assert rig.hosts == {} and rig.router is None and rig.security is None
    assert rig.endpoint == "tcp/127.0.0.1:7448"
    with pytest.raises(ValidationError, match="no \\[hosts\\]"):
        rig.host("drone")


@pytest.mark.parametrize("edit, field", [
    (("nodes = [\"sim\", \"record\"]", "nodes = [\"sim\", \"stylus\"]"), "hosts.drone.nodes"),
    (("nodes = [\"sim\", \"record\"]", "nodes = [\"simm\"]"), "hosts.drone.nodes"),
    (("router = \"drone\"", "router = \"ground\""), "router"),
    (("router = \"drone\"\n", ""), "router"),
    (("endpoint = \"tcp/10.0.0.2:7447\"", "endpoint = \"10.0.0.2\""), "hosts.drone.endpoint"),
    (("endpoint = \"tcp/10.0.0.2:7447\"", "endpoint = \"tcp/10.0.0.1:7448\""), "hosts"),
    (("endpoint = \"tcp/10.0.0.2:7447\"\n", ""), "hosts.drone.endpoint"),
    (("[hosts.drone]", "[hosts.drone]\nport = 1"), "hosts.drone.port"),
    (("robot = \"r1\"", "robot = \"r1\"\nnodes = [\"sim\"]"), "nodes"),
    (("robot = \"r1\"", "robot = \"r1\"\nendpoint = \"tcp/127.0.0.1:1\""), "endpoint"),
    (("[hosts.drone]", "[hosts.\"dr one\"]"), "hosts.dr one"),
])
def test_bad_hosts_are_errors_naming_the_field(edit, field) -> None:
    old, new = edit
    assert old in HOSTS
    assert field_of(HOSTS.replace(old, new, 1)) == field


def test_router_without_hosts_is_an_error() -> None:
    assert field_of('router = "drone"\n[gains]\nperson = { k1 = 1.0, k2 = 2.0 }\n') == "router"


@pytest.mark.parametrize("table, field", [
    ('[security]\nca = "ca.pem"\n', "security.certs"),
    ('[security]\nca = 1\ncerts = "c"\n', "security.ca"),
    ('[security]\nca = "ca.pem"\ncerts = "c"\nkey = "k"\n', "security.key"),
    ('[security]\nca = "ca.pem"\ncerts = "c"\naudit = "yes"\n', "security.audit"),
    ('[supervise]\nsim = "again"\n', "supervise.sim"),
    ('[supervise]\nhaptic = "stop"\n', "supervise.haptic"),        # not a node of the rig
    ('[supervise]\nmax_restarts = 0\n', "supervise.max_restarts"),
    ('[supervise]\nmax_restarts = 1.5\n', "supervise.max_restarts"),
    ('[supervise]\nrestart_window_s = -1\n', "supervise.restart_window_s"),
])
def test_bad_security_and_supervise_tables_name_the_key(table, field) -> None:
    assert field_of(HOSTS + table) == field


def test_supervision_defaults_restart_only_the_recorder_the_view_and_routers() -> None:
    rig = rig_of(HOSTS + '[supervise]\nrecord = "stop"\nsim = "restart"\nrouter = "stop"\n')
    assert rig.supervise.policy("record") == "stop"
    assert rig.supervise.policy("sim") == "restart"
    assert rig.supervise.policy("router") == "stop"
    plain = rig_of(HOSTS).supervise
    for node in ("sim", "stylus", "haptic", "mavlink", "tello", "touch", "mock", "sdf"):
        assert plain.policy(node) == "stop", node
    for node in DEFAULT_RESTART:
        assert plain.policy(node) == "restart", node


def test_restarts_are_allowed_up_to_the_budget_within_the_window() -> None:
    r = Restarts(3, 10.0)
    assert [r.allow("record", t) for t in (0.0, 1.0, 2.0, 3.0)] == [True, True, True, False]
    assert r.allow("record", 10.5)          # the restart at t = 0 left the window
    assert not r.allow("record", 10.6)      # t = 1, 2 and 10.5 are inside it
    assert r.allow("foxglove", 3.0)         # budgets are per node
    assert r.count == {"record": 4, "foxglove": 1}


def test_a_restarted_recorder_gets_a_new_folder_next_to_the_first() -> None:
    assert restart_folder(Path("/d/flight"), 2) == Path("/d/flight-r2")


def test_each_hosts_router_listens_on_its_endpoint_and_the_others_connect_to_the_router_host(
) -> None:
    rig = rig_of(HOSTS.replace("10.0.0.1", "127.0.0.1").replace("10.0.0.2", "127.0.0.1"))
    drone = router_settings(rig, "drone")
    op = router_settings(rig, "operator")
    assert drone.mode == op.mode == "router"
    # and on the host's Unix socket, for its own nodes
    assert drone.listen == ("tcp/127.0.0.1:7447", local_endpoint(rig, "drone"))
    assert drone.connect == ()
    assert op.listen == ("tcp/127.0.0.1:7448", local_endpoint(rig, "operator"))
    assert op.connect == ("tcp/127.0.0.1:7447",)
    with pytest.raises(ValidationError, match="unknown host"):
        router_settings(rig, "ground")


def test_a_hosts_nodes_reach_its_router_through_a_socket_only_this_user_opens(
        tmp_path, monkeypatch, capsys) -> None:
    import os
    import socket

    from lfh_casadi.cli.up import host_node_command, host_socket, prepare_socket
    from lfh_casadi.cli.up import main as up_main

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    rig = rig_of(HOSTS, EXAMPLE)
    path = host_socket(rig, "operator")
    assert path == tmp_path / "lfh" / "r1-operator.sock" != host_socket(rig, "drone")
    cmd = host_node_command("stylus", rig, "operator")
    assert cmd[cmd.index("--connect") + 1] == f"unixsock-stream/{path}"
    prepare_socket(path)
    assert (path.parent.stat().st_mode & 0o777) == 0o700
    stale = socket.socket(socket.AF_UNIX)
    stale.bind(str(path))        # a dead router's socket file: nothing listens on it
    stale.close()
    prepare_socket(path)
    assert not path.exists()
    live = socket.socket(socket.AF_UNIX)
    live.bind(str(path))
    live.listen(1)
    try:
        with pytest.raises(ValidationError, match="already listens"):
            prepare_socket(path)
    finally:
        live.close()
    path.unlink()
    live = socket.socket(socket.AF_UNIX)
    live.bind(str(path))
    live.listen(1)
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(HOSTS.replace("10.0.0.", "127.0.0."), encoding="utf-8")
    try:    # the router process says so and ends, before it opens anything
        assert up_main(["--router", str(rig_file), "operator"]) == 2
    finally:
        live.close()
    assert "already listens" in capsys.readouterr().err
    os.chmod(path.parent, 0o755)
    with pytest.raises(ValidationError, match="0700"):
        prepare_socket(path)
    monkeypatch.setenv("XDG_RUNTIME_DIR", "/" + "x" * 120)
    with pytest.raises(ValidationError, match="longer than 107"):
        host_socket(rig, "drone")


def test_a_router_beyond_loopback_needs_the_rigs_security_table(tmp_path) -> None:
    with pytest.raises(ValidationError, match=r"\[security\]") as exc:
        router_settings(rig_of(HOSTS), "drone")
    assert exc.value.field == "listen"
    from bridge.security import write_rig_certs

    write_rig_certs({"operator": "tcp/10.0.0.1:7448", "drone": "tcp/10.0.0.2:7447"},
                    tmp_path / "certs")
    rig = rig_of(HOSTS + '[security]\nca = "certs/ca.pem"\ncerts = "certs"\n',
                 tmp_path / "rig.toml")
    op = router_settings(rig, "operator")
    assert op.listen == ("tls/10.0.0.1:7448", local_endpoint(rig, "operator"))
    assert op.connect == ("tls/10.0.0.2:7447",)
    assert op.security.tls.cert == tmp_path / "certs" / "operator.pem"
    assert op.security.router == "drone"
    assert dict(op.security.hosts) == {"operator": ("stylus", "record"),
                                       "drone": ("sim", "record")}


def test_a_host_node_gets_the_hosts_certificate_and_the_rigs_policy(tmp_path) -> None:
    from bridge.security import write_rig_certs
    from lfh_casadi.cli.up import host_node_command

    write_rig_certs({"operator": "tcp/10.0.0.1:7448", "drone": "tcp/10.0.0.2:7447"},
                    tmp_path / "certs")
    rig = rig_of(HOSTS + '[security]\nca = "certs/ca.pem"\ncerts = "certs"\n',
                 tmp_path / "rig.toml")
    cmd = host_node_command("sim", rig, "drone")
    assert cmd[cmd.index("--connect") + 1] == local_endpoint(rig, "drone")  # its socket
    assert cmd[cmd.index("--robot") + 1] == "r1"
    assert cmd[cmd.index("--tls-cert") + 1] == str(tmp_path / "certs" / "drone.pem")
    assert cmd[cmd.index("--acl-router") + 1] == "drone"
    assert "--listen" not in cmd and cmd[cmd.index("--mode") + 1] == "client"


@pytest.mark.parametrize("true_offset_ns, up_ns, down_ns", [
    (0, 1000, 1000), (5_000_000, 200_000, 200_000), (-3_000_000, 50_000, 450_000)])
def test_the_clock_offset_is_exact_on_symmetric_paths_and_within_half_the_round_trip(
        true_offset_ns, up_ns, down_ns) -> None:
    t0 = 1_700_000_000_000_000_000
    t_host = t0 + up_ns + true_offset_ns          # the host's clock when it answers
    t1 = t0 + up_ns + down_ns
    offset, rtt = clock_offset(t0, t_host, t1)
    assert rtt == up_ns + down_ns
    assert abs(offset - true_offset_ns) == abs(up_ns - down_ns) // 2
    assert abs(offset - true_offset_ns) <= rtt / 2


def _up_args(rig, **kw):
    import argparse

    base = dict(rig=rig, only=None, no_record=False, out=None, seconds=0.0, grace=5.0,
                check=False, host=None)
    return argparse.Namespace(**{**base, **kw})


def test_lfh_up_asks_for_host_on_a_rig_with_hosts_and_refuses_it_on_one_without(
        tmp_path, capsys) -> None:
    from lfh_casadi.cli.rig import sim_rig_path
    from lfh_casadi.cli.up import run

    assert run(_up_args(EXAMPLE)) == 2
    assert "--host NAME" in capsys.readouterr().err
    assert run(_up_args(EXAMPLE, host="ground")) == 2
    assert "unknown host 'ground'" in capsys.readouterr().err
    assert run(_up_args(sim_rig_path(), host="drone")) == 2
    assert "names no [hosts]" in capsys.readouterr().err


def test_lfh_status_shows_each_hosts_recorder_under_its_host(capsys) -> None:
    import json

    from bridge import messages as M
    from lfh_casadi.cli.status import print_hosts

    rig = rig_of(HOSTS)
    latest = {f"recorder-{h}": (M.Status(f"recorder-{h}", {"messages": r}, {}, 0, f"to {h}"),
                                10.0) for h, r in (("operator", 3000.0), ("drone", 110.0))}
    print_hosts(rig, latest, {}, 10.5, as_json=True)
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    hosts = {r["host"]: r["nodes"] for r in rows if "endpoint" in r}
    assert hosts == {"operator": ["stylus", "recorder-operator"],
                     "drone": ["sim", "recorder-drone"]}
    nodes = {r["node"]: (r["host"], r["rates_hz"]["messages"]) for r in rows if "node" in r}
    assert nodes == {"recorder-operator": ("operator", 3000.0),
                     "recorder-drone": ("drone", 110.0)}
    print_hosts(rig, latest, {}, 10.5, as_json=False)
    text = capsys.readouterr().out
    assert text.index("recorder-operator") < text.index("== host drone") < text.index(
        "recorder-drone"), text
