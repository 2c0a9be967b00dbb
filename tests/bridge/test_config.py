"""Bus keys and session configuration, and a real Zenoh pub/sub on loopback."""

from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path

import numpy as np
import pytest

from bridge import config as C
from bridge import keys as K
from lfh_casadi.errors import ValidationError
from tests.support import REPO_ROOT
from tests.support.net import free_tcp_port as free_port
from tests.support.net import wait_until

zenoh = pytest.importorskip("zenoh")

ROOT = REPO_ROOT


def cfg_json(cfg, path: str):
    return json.loads(cfg.get_json(path))


# ------------------------------------------------------------------ keys


def test_keys_live_under_one_robot_prefix_and_match_its_wildcard() -> None:
    keys = K.Keys("tello_1")
    concrete = [keys.cmd_vel, keys.state, keys.constraints, keys.force, keys.sample, keys.gains,
                keys.image("fpv"), keys.pose("tree_3"), keys.status("haptic_loop")]
    everything = zenoh.KeyExpr(keys.all)
    assert keys.all == "lfh/tello_1/**"
    for spec in concrete:
        assert spec.key.startswith("lfh/tello_1/")
        assert everything.includes(zenoh.KeyExpr(spec.key))
        assert keys.spec_for(spec.key) == spec
    assert keys.image("fpv").key == "lfh/tello_1/image/fpv"
    assert zenoh.KeyExpr(keys.family("image")).includes(zenoh.KeyExpr(keys.image("depth").key))
    assert not zenoh.KeyExpr(K.Keys("other").all).intersects(zenoh.KeyExpr(keys.cmd_vel.key))


@pytest.mark.parametrize("robot", ["", "a/b", "a*", "r 1", "drone.1", "x$", 3])
def test_robot_ids_outside_the_allowed_alphabet_are_rejected(robot) -> None:
    with pytest.raises(ValidationError) as err:
        K.Keys(robot)
    assert err.value.field == "robot"


def test_sub_names_are_validated_like_robot_ids() -> None:
    keys = K.Keys("r1")
    for method, field in ((keys.image, "camera"), (keys.pose, "body"), (keys.status, "node")):
        with pytest.raises(ValidationError) as err:
            method("a/**")
        assert err.value.field == field


def test_spec_for_rejects_keys_that_are_not_ours() -> None:
    keys = K.Keys("r1")
    for key in ("lfh/r1", "lfh/r1/nope", "lfh/r1/image", "lfh/r1/image/a/b", "lfh/r2/cmd_vel",
                "lfh/r1/cmd_vel/x", "other/r1/cmd_vel"):
        assert keys.spec_for(key) is None, key


def test_key_specs_carry_ros2_names_and_rmw_zenoh_keys() -> None:
    spec = K.Keys("r1").cmd_vel
    assert (spec.ros_type, spec.ros_topic) == ("geometry_msgs/msg/TwistStamped", "/lfh/r1/cmd_vel")
    assert spec.dds_type == "geometry_msgs::msg::dds_::TwistStamped_"
    rmw = spec.rmw_zenoh_key(domain_id=7)
    assert rmw.startswith("7/lfh/r1/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/RIHS01_")
    assert len(rmw.rsplit("_", 1)[1]) == 64
    with pytest.raises(ValidationError):
        spec.rmw_zenoh_key(domain_id=300)
    assert K.Keys("r1").ros_compatible and not K.Keys("tello-1").ros_compatible
    assert not K.Keys("1st").ros_compatible


def test_key_table_has_one_row_per_key_with_type_and_rate() -> None:
    table = K.Keys("r1").table()
    names = [row["name"] for row in table]
    assert names == ["cmd_vel", "state", "constraints", "force", "sample", "gains", "replay",
                     "clock_offsets", "image", "pose", "status"]
    for row in table:
        assert str(row["ros_type"]).count("/msg/") == 1
        assert float(row["rate_hz"]) >= 0 and int(row["max_bytes"]) > 0


def test_docs_bus_md_holds_the_current_key_table() -> None:
    text = (ROOT / "docs" / "bus.md").read_text(encoding="utf-8")
    assert K.markdown_table() in text, "regenerate with bridge.keys.markdown_table()"


# ------------------------------------------------------------------ config


def test_default_config_is_a_loopback_peer_without_multicast_scouting() -> None:
    cfg = C.bus_config()
    assert cfg_json(cfg, "mode") == "peer"
    assert cfg_json(cfg, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert cfg_json(cfg, "connect/endpoints") == []
    assert cfg_json(cfg, "scouting/multicast/enabled") is False


def test_a_port_a_router_and_connect_endpoints_are_one_option_each() -> None:
    cfg = C.bus_config(listen=7455, connect=["tcp/127.0.0.1:7456"], router="127.0.0.2:7447")
    assert cfg_json(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7455"]
    assert cfg_json(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7456", "tcp/127.0.0.2:7447"]
    client = C.bus_config(mode="client", router="tcp/127.0.0.2:7447")
    assert cfg_json(client, "mode") == "client"
    assert cfg_json(client, "listen/endpoints") == []
    router = C.bus_config(mode="router")
    assert cfg_json(router, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert cfg_json(C.bus_config(scouting_multicast=True), "scouting/multicast/enabled") is True


@pytest.mark.parametrize("kwargs, field", [
    ({"mode": "broker"}, "mode"),
    ({"listen": 70000}, "listen"),
    ({"listen": ["127.0.0.1"]}, "listen"),
    ({"connect": ["not an endpoint"]}, "connect"),
    ({"router": ""}, "router"),
    ({"mode": "client"}, "connect"),
    ({"mode": "client", "router": "h:1", "listen": ["tcp/127.0.0.1:0"]}, "listen"),
    ({"scouting_multicast": "no"}, "scouting_multicast"),
])
def test_bad_settings_raise_validation_error_naming_the_field(kwargs, field) -> None:
    with pytest.raises(ValidationError) as err:
        C.BusSettings(**kwargs)
    assert err.value.field == field


def test_command_line_flags_build_the_same_settings() -> None:
    parser = argparse.ArgumentParser()
    C.add_bus_arguments(parser)
    assert C.settings_from_args(parser.parse_args([])) == C.BusSettings()
    args = parser.parse_args(["--router", "127.0.0.5:7447", "--listen", "tcp/127.0.0.1:7460"])
    s = C.settings_from_args(args)
    assert s.connect == ("tcp/127.0.0.5:7447",) and s.listen == ("tcp/127.0.0.1:7460",)
    assert s.security is None


# ------------------------------------------------------------------ a real bus


def loopback_listeners(port: int) -> list[str]:
    """Local addresses of listening TCP sockets on ``port`` (Linux /proc)."""
    out = []
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, port_hex = local.rsplit(":", 1)
            if state == "0A" and int(port_hex, 16) == port:  # 0A = LISTEN
                out.append(addr)
    return out


@pytest.mark.timeout(30)
def test_two_sessions_exchange_cdr_messages_over_loopback() -> None:
    from bridge import decoding as D
    from bridge import messages as M

    keys = K.Keys("r1")
    port = free_port()
    with C.open_session(C.bus_config(listen=port)) as pub_session, \
            C.open_session(C.bus_config(connect=[f"tcp/127.0.0.1:{port}"])) as sub_session:
        if Path("/proc/net/tcp").exists():
            assert loopback_listeners(port) == ["0100007F"]  # 127.0.0.1 only
        decoder = D.Decoder(keys)
        got: dict[str, object] = {}
        lock = threading.Lock()

        def on_sample(s) -> None:
            msg = decoder.decode(s.key_expr, s.payload)
            if msg is not None:
                with lock:
                    got[str(s.key_expr)] = msg

        sub = sub_session.declare_subscriber(keys.all, on_sample)
        force = M.Force(np.array([0.5, -1.0, 2.0]), stamp_ns=123)
        gains = M.Gains(("people",), [2.0], [3.0], "nominal")
        payloads = {keys.force.key: M.encode(force), keys.gains.key: M.encode(gains)}

        def publish() -> None:
            for key, data in payloads.items():
                pub_session.put(key, data)
            pub_session.put(keys.cmd_vel.key, b"\x00\x01\x00\x00not a twist")

        assert wait_until(lambda: len(got) == 2 and decoder.dropped(keys.cmd_vel.key) > 0,
                          10.0, 0.02, each=publish), f"received {sorted(got)}"
        sub.undeclare()
        np.testing.assert_array_equal(got[keys.force.key].force_n, force.force_n)
        assert got[keys.gains.key].as_dict() == {"people": (2.0, 3.0)}
        assert decoder.counts()[keys.cmd_vel.key].malformed >= 1


@pytest.mark.timeout(30)
def test_a_peer_with_default_listen_picks_a_loopback_port() -> None:
    port = free_port()
    with C.open_session(C.bus_config(listen=port)) as a, C.open_session(C.BusSettings(
            connect=(f"tcp/127.0.0.1:{port}",))) as b:
        assert wait_until(lambda: len(list(b.info.peers_zid())) >= 1, 10.0, 0.02)
        links = [str(link) for link in a.info.links()]
        assert links and all("127.0.0.1" in link for link in links)
