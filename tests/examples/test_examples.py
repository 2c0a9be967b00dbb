"""The scripts of ``examples/`` against a live simulated rig, each checked by its effect.

One rig for the module (``lfh up`` on a free port, its own robot id): the
haptic loop, the analytic simulator with its own constraint rows switched
off (``[sim] constraints_hz = 0``: the examples' perception source is the
only one) and the scripted stylus. Each example runs as a subprocess with
this interpreter, as a user would run it; the test watches the bus with the
project's own decoders (``bridge.messages``), which the examples never
import:

* ``plot_force`` (its live loop, on matplotlib's file backend): its CSV
  holds the force and every sample the loop published meanwhile, and each
  sample's force equals the force message of the same stamp;
* ``publish_constraints``: with no rows the force is zero; with its wall the
  samples carry the wall's row at the drone's position and the force equals
  the closed-form single-row CBF-QP force for the sample's inputs (along the
  wall's normal), under the nominal gains and again after ``push_gains``
  changed that group's gains;
* ``push_gains``: the samples show the pushed gains and source; an unknown
  group is refused naming the loop's groups;
* ``record_keys``: rosbags' reader and the project's own reader open its
  rosbag2 folder, with the chosen keys only;
* no rig at the endpoint: every example says which endpoint and how to start
  a rig (exit code 2).
"""

from __future__ import annotations

import ast
import csv
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("rosbags")

from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from lfh_casadi.cli.rig import sim_rig_path  # noqa: E402
from lfh_casadi.qp.status import Status  # noqa: E402
from tests.support import REPO_ROOT  # noqa: E402
from tests.support.net import free_tcp_port, loopback_endpoint, wait_until  # noqa: E402

EXAMPLES = REPO_ROOT / "examples"
SCRIPTS = ("plot_force", "publish_constraints", "push_gains", "record_keys")
ROBOT = "extest"
#: what an example may import besides the standard library
ALLOWED_IMPORTS = {"zenoh", "rosbags", "numpy", "matplotlib", "common"}


def example(name: str, *args: str, timeout_s: float = 60,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """Run ``examples/<name>.py args`` with this interpreter, outside the repository root."""
    return subprocess.run([sys.executable, str(EXAMPLES / f"{name}.py"), *args],
                          cwd=EXAMPLES, capture_output=True, text=True, timeout=timeout_s,
                          env=None if env is None else {**os.environ, **env})


def start_example(name: str, *args: str) -> subprocess.Popen:
    """Start ``examples/<name>.py args`` (text output captured)."""
    return subprocess.Popen([sys.executable, str(EXAMPLES / f"{name}.py"), *args],
                            cwd=EXAMPLES, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


class Watcher:
    """Every ``sample`` of the rig, as raw payloads with their receive times; the states."""

    def __init__(self, session, robot: str) -> None:
        self._lock = threading.Lock()
        self._raw: list[tuple[float, bytes]] = []
        self._states: list[bytes] = []
        self._subs = [session.declare_subscriber(f"lfh/{robot}/sample", self._on),
                      session.declare_subscriber(f"lfh/{robot}/state", self._on_state)]

    def _on_state(self, sample) -> None:
        with self._lock:
            self._states.append(sample.payload.to_bytes())
            if len(self._states) > 6_000:
                del self._states[:1_000]

    def positions(self) -> dict[int, np.ndarray]:
        """The drone's position [m] by state stamp [ns]."""
        with self._lock:
            raw = list(self._states)
        return {st.stamp_ns: st.pos_m for st in map(M.decode_state, raw)}

    def _on(self, sample) -> None:
        item = (time.monotonic(), sample.payload.to_bytes())
        with self._lock:
            self._raw.append(item)
            if len(self._raw) > 60_000:  # about a minute at 1 kHz
                del self._raw[:10_000]

    def count(self) -> int:
        with self._lock:
            return len(self._raw)

    def between(self, t0: float, t1: float = float("inf"), every: int = 1) -> list[M.Sample]:
        """Every ``every``-th sample received in ``[t0, t1]`` (monotonic time), decoded."""
        return [M.decode_sample(b) for b in self.payloads(t0, t1)[::every]]

    def payloads(self, t0: float, t1: float = float("inf")) -> list[bytes]:
        """The raw payloads received in ``[t0, t1]``."""
        with self._lock:
            return [b for t, b in self._raw if t0 <= t <= t1]

    def latest(self) -> M.Sample:
        with self._lock:
            return M.decode_sample(self._raw[-1][1])


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """The bundled simulated rig without its recorder and its own rows; a sample watcher."""
    tmp = tmp_path_factory.mktemp("examples-rig")
    endpoint = loopback_endpoint(free_tcp_port())
    text = sim_rig_path().read_text()
    for old, new in (('robot = "sim1"', f'robot = "{ROBOT}"'),
                     ('endpoint = "tcp/127.0.0.1:7448"', f'endpoint = "{endpoint}"'),
                     ("constraints_hz = 30.0", "constraints_hz = 0.0")):
        assert old in text, old
        text = text.replace(old, new)
    rig_file = tmp / "rig.toml"
    rig_file.write_text(text)
    up = subprocess.Popen([sys.executable, "-m", "lfh_casadi.cli.main", "up", str(rig_file),
                           "--no-record"], cwd=tmp, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    log: list[str] = []
    reader = threading.Thread(target=lambda: log.extend(up.stdout), daemon=True)
    reader.start()
    try:
        time.sleep(1.0)
        t_end = time.monotonic() + 30
        session = None
        while session is None:
            try:
                cm = open_session(BusSettings(connect=[endpoint]))
                session = cm.__enter__()
            except Exception:  # noqa: BLE001 - not listening yet
                if time.monotonic() > t_end or up.poll() is not None:
                    raise AssertionError("the rig did not start:\n" + "".join(log)) from None
                time.sleep(0.3)
        watcher = Watcher(session, ROBOT)
        assert wait_until(lambda: watcher.count() > 200, 30, 0.05), "".join(log)
        # the drone flies: the simulator hears the stylus (their Zenoh link comes by gossip)
        assert wait_until(lambda: np.linalg.norm(watcher.latest().x_v) > 0.2, 30, 0.1), \
            "".join(log)
        yield {"endpoint": endpoint, "watcher": watcher, "tmp": tmp, "log": log,
               "bus": ["--connect", endpoint, "--robot", ROBOT]}
        cm.__exit__(None, None, None)
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGINT)
            try:
                up.wait(20)
            except subprocess.TimeoutExpired:
                up.kill()
                up.wait(5)
        reader.join(5)


def single_row_force(s: M.Sample, f_max: float) -> np.ndarray:
    """The CBF-QP force of a sample with one row, in closed form (projection on a half-space).

    ``min ½‖u − u_ref‖²`` s.t. ``g·u + b ≥ 0``, ``b = x_vᵀHx_v + k2 g·x_v + k1 h``:
    ``u = u_ref + max(0, −(g·u_ref + b)) / ‖g‖² g``, ``F = k_f (u − u_ref)``, ``‖F‖ ≤ f_max``.
    """
    c = s.constraints.constraints
    g, H, h = c.grad[0], c.hess[0], c.h[0]
    k1 = s.gains.k1[c.group[0]]
    k2 = s.gains.k2[c.group[0]]
    b = s.x_v @ H @ s.x_v + k2 * (g @ s.x_v) + k1 * h
    lam = max(0.0, -(g @ s.u_ref + b)) / (g @ g)
    f = s.k_f * lam * g
    n = np.linalg.norm(f)
    return f * (f_max / n) if n > f_max else f


# ------------------------------------------------------------------ the examples


def test_no_example_imports_the_project_only_zenoh_rosbags_numpy_matplotlib() -> None:
    for name in (*SCRIPTS, "common"):
        tree = ast.parse((EXAMPLES / f"{name}.py").read_text())
        roots = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
                 for a in n.names}
        roots |= {n.module.split(".")[0] for n in ast.walk(tree)
                  if isinstance(n, ast.ImportFrom) and n.module and n.level == 0}
        foreign = roots - ALLOWED_IMPORTS - set(sys.stdlib_module_names)
        assert not foreign, (name, foreign)
        main = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "main"
                    ) if name != "common" else None
        if main is not None:  # typed main(argv: list[str] | None = None) -> int
            assert ast.unparse(main.returns) == "int", name
            assert [ast.unparse(a.annotation) for a in main.args.args] == ["list[str] | None"]


def test_every_example_lists_it_with_its_command_line_in_the_readme() -> None:
    readme = (EXAMPLES / "README.md").read_text()
    for name in SCRIPTS:
        assert f"python examples/{name}.py" in readme, name


@pytest.mark.timeout(120)
def test_plot_force_collects_the_force_and_samples_the_loop_publishes(rig, tmp_path) -> None:
    out, png = tmp_path / "force.csv", tmp_path / "force.png"
    # the live loop (redraws at --fps) on matplotlib's file backend: no window here
    r = example("plot_force", *rig["bus"], "--seconds", "1.5", "--out", str(out), "--png",
                str(png), env={"MPLBACKEND": "Agg"})
    assert r.returncode == 0, r.stderr
    with open(out, newline="") as fh:
        rows = list(csv.DictReader(fh))
    force = {int(x["stamp_ns"]): x for x in rows if x["key"] == "force"}
    samples = [x for x in rows if x["key"] == "sample"]
    assert len(force) > 50 and len(samples) > 50, (len(force), len(samples), r.stderr)
    # none lost between the first and the last: the loop numbers its steps
    seq = [int(x["seq"]) for x in samples]
    assert seq == sorted(seq) and len(set(seq)) == len(seq)
    assert len(seq) >= 0.95 * (seq[-1] - seq[0] + 1), (len(seq), seq[0], seq[-1])
    # a step publishes its force and its sample with the same stamp and the same numbers
    pairs = [(force[int(s["stamp_ns"])], s) for s in samples if int(s["stamp_ns"]) in force]
    assert len(pairs) > 0.8 * len(samples)
    for f, s in pairs:
        assert [float(f[c]) for c in ("fx", "fy", "fz")] == \
               [float(s[c]) for c in ("fx", "fy", "fz")]
    assert png.stat().st_size > 10_000


@pytest.mark.timeout(120)
def test_publish_constraints_rows_give_the_closed_form_force_and_pushed_gains_change_it(
        rig) -> None:
    w: Watcher = rig["watcher"]
    t0 = time.monotonic()
    time.sleep(0.3)
    before = w.between(t0)
    # no source of rows: the loop's rows are empty and its force is zero (stale rows)
    assert before and all(s.constraints.constraints.m == 0 for s in before)
    assert all(np.all(s.force_n == 0) for s in before)
    names = list(before[-1].gains.group_names)
    group = names.index("building")
    z_floor = float(before[-1].x_p[2]) + 0.3  # a floor above the drone: the row is active
    pub = start_example("publish_constraints", *rig["bus"], "--wall", "0", "0",
                        f"{z_floor}", "0", "0", "1", "--group", "building")
    try:
        t_pub = time.monotonic()
        # condition-based: the example needs a sample and a state (gossip) before it publishes
        if not wait_until(lambda: w.latest().constraints.constraints.m == 1, 30, 0.1):
            pub.send_signal(signal.SIGINT)
            raise AssertionError(f"no rows within 30 s: {pub.communicate(timeout=30)}")
        t_rows = time.monotonic()
        # samples under the rig's gains: 600 steps (about 0.6 s on a quiet machine)
        assert wait_until(lambda: len(w.payloads(t_rows)) > 600, 30, 0.1)
        g = example("push_gains", *rig["bus"], "--set", "building=3.5,1.5", "--source",
                    "test-wall")
        assert g.returncode == 0, g.stderr
        t_pushed = time.monotonic()
        assert wait_until(lambda: len(w.payloads(t_pushed)) > 600, 30, 0.1)
        pub.send_signal(signal.SIGINT)  # Ctrl-C, its normal stop
        out, err = pub.communicate(timeout=30)
    finally:
        if pub.poll() is None:
            pub.kill()
            pub.wait(5)
    assert pub.returncode == 0, err
    assert "warning: another source" not in err and "; 0 from another source" in err, err
    during = w.between(t_pub, every=3)  # decoding all of them takes seconds here
    walled = [s for s in during if s.constraints.constraints.m == 1]
    positions = w.positions()
    assert len(walled) > 300, (len(during), err)
    f_max = 10.0  # the bundled rig's [haptic] f_max
    checked = {"nominal": 0, "test-wall": 0}
    active = dict(checked)
    n_located = 0
    for s in walled:
        c = s.constraints.constraints
        assert c.group[0] == group
        np.testing.assert_allclose(c.grad[0], [0, 0, 1])
        np.testing.assert_allclose(c.hess[0], 0)
        # the example sent h = z - z_floor at the state the perception saw (the rows carry
        # its stamp); the loop propagates h to each tick with the latest state, so the QP's
        # row is the floor's clearance at the tick's position (the sample's x_p), up to the
        # servo's estimate of where the rows were computed (a state it saw, extrapolated:
        # 4 mm off once on a machine running two suites at once)
        if s.constraints.stamp_ns in positions:
            assert abs(c.h[0] - (s.x_p[2] - z_floor)) < 1e-2, (c.h[0], s.x_p, z_floor)
            n_located += 1
        if s.status & Status.WATCHDOG:
            continue  # the stale-input ramp scales the force
        src = s.gains.source.split(" ")[0]
        if src not in checked:
            continue
        expected = single_row_force(s, f_max)
        assert np.abs(s.force_n - expected).max() < 1e-6, (s, expected)
        checked[src] += 1
        active[src] += np.linalg.norm(s.force_n) > 1e-3
    assert n_located > 0.9 * len(walled)  # the watcher heard (nearly) every state
    # before the push the building gains are the rig's (1, 2); after, the pushed ones
    assert all(n > 60 for n in checked.values()), checked
    assert all(n > 20 for n in active.values()), (active, checked)
    late = [s for s in walled if s.gains.source == "test-wall"]
    i = names.index("building")
    assert late and all((s.gains.k1[i], s.gains.k2[i]) == (3.5, 1.5) for s in late)
    early = [s for s in walled if s.gains.source == "nominal"]
    assert all((s.gains.k1[i], s.gains.k2[i]) == (1.0, 2.0) for s in early)


@pytest.mark.timeout(120)
def test_push_gains_is_applied_by_the_loop_and_an_unknown_group_is_refused(rig) -> None:
    w: Watcher = rig["watcher"]
    r = example("push_gains", *rig["bus"], "--set", "person=2.75,3.25", "--set", "tree=0.6,1.1",
                "--source", "test-push")
    assert r.returncode == 0, r.stderr
    assert "applied" in r.stdout
    t0 = time.monotonic()
    assert wait_until(lambda: len(w.between(t0)) > 50, 5, 0.05)
    names = list(w.latest().gains.group_names)
    for s in w.between(t0):
        gains = {n: (a, b) for n, a, b in zip(s.gains.group_names, s.gains.k1, s.gains.k2,
                                              strict=True)}
        assert gains["person"] == (2.75, 3.25) and gains["tree"] == (0.6, 1.1), gains
        assert s.gains.source == "test-push"
    bad = example("push_gains", *rig["bus"], "--set", "lamppost=1,1")
    assert bad.returncode == 2
    assert "lamppost" in bad.stderr and all(n in bad.stderr for n in names), bad.stderr
    assert "Traceback" not in bad.stderr


@pytest.mark.timeout(120)
def test_record_keys_writes_a_rosbag2_folder_both_readers_open(rig, tmp_path) -> None:
    from rosbags.highlevel import AnyReader

    from bridge.recording import read_messages

    w: Watcher = rig["watcher"]
    bag = tmp_path / "bag"
    t0 = time.monotonic()
    r = example("record_keys", *rig["bus"], "--key", "force", "--key", "sample", "--key",
                "state", "--seconds", "1.5", "--out", str(bag))
    assert r.returncode == 0, r.stderr
    topics = {f"/lfh/{ROBOT}/force": "geometry_msgs/msg/WrenchStamped",
              f"/lfh/{ROBOT}/sample": "lfh_msgs/msg/Sample",
              f"/lfh/{ROBOT}/state": "nav_msgs/msg/Odometry"}
    by_rosbags: dict[str, list[tuple[int, bytes]]] = {t: [] for t in topics}
    with AnyReader([bag]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == topics
        seq = []
        for conn, t_ns, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            assert msg.header.stamp.sec > 0
            by_rosbags[conn.topic].append((t_ns, bytes(raw)))
            if conn.topic.endswith("/sample"):
                seq.append(int(msg.seq))
    counts = {t: len(v) for t, v in by_rosbags.items()}
    assert counts[f"/lfh/{ROBOT}/force"] > 50 and counts[f"/lfh/{ROBOT}/sample"] > 50, counts
    assert counts[f"/lfh/{ROBOT}/state"] > 5, counts
    # the project's own MCAP reader reads the same messages, and its decoders take them
    by_lfh: dict[str, list[tuple[int, bytes]]] = {t: [] for t in topics}
    for m in read_messages(bag):
        by_lfh[m.topic].append((m.log_time_ns, m.data))
        assert m.ros_type == topics[m.topic]
    assert {t: sorted(v) for t, v in by_lfh.items()} == \
           {t: sorted(v) for t, v in by_rosbags.items()}
    for t, items in by_lfh.items():
        for _, data in items[::50]:
            M.decode(topics[t], data)
    # unchanged payloads: every recorded sample is one the loop published, and none is lost
    recorded = [data for _, data in by_lfh[f"/lfh/{ROBOT}/sample"]]
    published = set(w.payloads(t0))
    assert all(data in published for data in recorded)
    seq.sort()
    assert len(seq) >= 0.95 * (seq[-1] - seq[0] + 1), (len(seq), seq[0], seq[-1])


@pytest.mark.timeout(120)
def test_without_a_rig_each_example_names_the_endpoint_and_how_to_start_one(tmp_path) -> None:
    endpoint = loopback_endpoint(free_tcp_port())  # nobody listens there
    args = {"plot_force": ["--headless", "--seconds", "1"],
            "publish_constraints": ["--wall", "0", "0", "0", "0", "0", "1"],
            "push_gains": ["--set", "person=1,1"],
            "record_keys": ["--key", "force", "--out", str(tmp_path / "bag")]}
    procs = {n: start_example(n, "--connect", endpoint, *a) for n, a in args.items()}
    # no .msg files there: said before any connection is tried
    no_msgs = start_example("push_gains", "--connect", endpoint, "--msg-dir",
                            str(tmp_path / "nowhere"), "--set", "person=1,2")
    for name, p in procs.items():
        out, err = p.communicate(timeout=30)
        assert p.returncode == 2, (name, err)
        assert endpoint in err and "lfh up" in err and "Traceback" not in err, (name, err)
    _, err = no_msgs.communicate(timeout=30)
    assert no_msgs.returncode == 2 and "--msg-dir" in err, err
    assert "nowhere" in err and "Traceback" not in err, err


@pytest.mark.timeout(120)
def test_a_wrong_robot_id_is_reported_with_the_key_that_stayed_silent(rig) -> None:
    r = example("plot_force", "--connect", rig["endpoint"], "--robot", "nobody", "--headless",
                "--seconds", "10", "--wait", "1.5")
    assert r.returncode == 2
    assert "lfh/nobody/force" in r.stderr and "--robot" in r.stderr, r.stderr


@pytest.mark.timeout(120)
def test_msg_files_that_differ_from_the_rigs_are_reported_not_mistaken_for_silence(
        rig, tmp_path) -> None:
    # a Sample.msg of another version: its last field dropped
    msg_dir = tmp_path / "msg"
    msg_dir.mkdir()
    for f in (EXAMPLES.parent / "bridge" / "msg" / "lfh_msgs" / "msg").glob("*.msg"):
        (msg_dir / f.name).write_text(f.read_text())
    lines = (msg_dir / "Sample.msg").read_text().splitlines()
    last = max(i for i, x in enumerate(lines) if x.strip() and not x.startswith("#"))
    (msg_dir / "Sample.msg").write_text("\n".join(lines[:last]) + "\n")
    r = example("push_gains", *rig["bus"], "--msg-dir", str(msg_dir), "--set", "person=1,2",
                "--timeout", "3")
    assert r.returncode == 2
    assert "did not decode as lfh_msgs/msg/Sample" in r.stderr and "--msg-dir" in r.stderr, \
        r.stderr
