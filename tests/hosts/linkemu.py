"""A user-space link emulator for the multi-host tests: delay, loss and partitions without netem.

Some kernels (a minimal VM's) have no ``sch_netem``, so ``tc netem`` cannot
delay or drop packets. This process joins the test hosts instead of a
bridge: it opens one TUN device (``lfhtun0``, layer 3, no packet
information) inside each host's network namespace and holds the file
descriptors; each host gives its address to that device (HostNet does),
so every IPv4 packet a host sends to another host is read here and
written, by its destination address, into the destination's device. Both
ends are the real kernel stacks of their namespaces: TCP retransmission,
Zenoh's leases and reconnects behave as on a real link. The devices go
with this process (they are not persistent).

Per host, for the packets *leaving* it (as ``tc netem`` on its interface):
a delay [ms] with an optional uniform jitter (``delay ± jitter``, never
reordering a pair's packets), a loss [%] (independent, seeded), and a
partition (every packet from or to the host dropped, as a cable pulled at
a switch: the host's own interface stays up).

Run as root, from the repository root::

    python -m tests.hosts.linkemu NS=ADDR [NS=ADDR ...] [--seed N]

It prints ``ready`` once the devices exist, then takes one command per line
on stdin and answers each with one line (``ok``, or a JSON object for
``stats``)::

    set ADDR DELAY_MS JITTER_MS LOSS_PCT
    partition ADDR
    heal ADDR
    stats        # {"forwarded", "lost", "cut", "unroutable", "bytes_from", "cpu_s",
                 #  "late_us", "realtime"}; bytes_from: IP bytes forwarded per sender

``late_us`` is how long after its due time (read time + the host's delay)
each packet was written, the emulator's own added latency (p50, p99 over
the last 100 000 packets). The process asks for real-time scheduling
(``SCHED_FIFO`` priority 1; ``realtime`` says whether it got it), as a
switch does not wait for a core behind the hosts' processes; it sleeps
in ``select`` between packets. It ends when stdin closes.

``python -m tests.hosts.linkemu echo PORT`` and ``python -m tests.hosts.linkemu
ping ADDR PORT COUNT RATE_HZ`` are a UDP echo server and client (run in the
hosts' namespaces) that print the round trips [ms] as one JSON object
(``rtt_ms``, ``sent``, ``received``): an independent look at what the link
does.
"""

from __future__ import annotations

import ctypes
import fcntl
import heapq
import json
import os
import random
import select
import socket
import struct
import sys
import time
from collections import deque

#: the TUN device each host gets
TUN_NAME = "lfhtun0"
_TUNSETIFF = 0x400454CA
_IFF_TUN = 0x0001
_IFF_NO_PI = 0x1000
_CLONE_NEWNET = 0x40000000
_MTU = 65535


def _setns(path: str) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(path, os.O_RDONLY)
    try:
        if libc.setns(fd, _CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns({path}): {os.strerror(err)}")
    finally:
        os.close(fd)


def open_tun(netns: str, name: str = TUN_NAME) -> int:
    """Create TUN device ``name`` inside network namespace ``netns``; its file descriptor.

    The calling thread enters the namespace to open ``/dev/net/tun`` (a TUN
    device lives in the namespace of the task that opened it) and returns to
    its own; call it before any other thread starts.
    """
    home = os.open("/proc/self/ns/net", os.O_RDONLY)
    try:
        _setns(f"/var/run/netns/{netns}")
        try:
            fd = os.open("/dev/net/tun", os.O_RDWR)
            fcntl.ioctl(fd, _TUNSETIFF, struct.pack("16sH", name.encode(), _IFF_TUN | _IFF_NO_PI))
        finally:
            _setns(f"/proc/self/fd/{home}")
    finally:
        os.close(home)
    os.set_blocking(fd, False)
    return fd


class Link:
    """The forwarding state: devices by address, per-host impairments, the delay queue."""

    def __init__(self, fds: dict[str, int], seed: int = 0) -> None:
        self.fds = fds
        self.addr_of_fd = {fd: a for a, fd in fds.items()}
        self.by_ip = {socket.inet_aton(a): fd for a, fd in fds.items()}
        self.delay_s = {a: 0.0 for a in fds}
        self.jitter_s = {a: 0.0 for a in fds}
        self.loss = {a: 0.0 for a in fds}
        self.cut: set[str] = set()
        self.rng = random.Random(seed)
        self.queue: list[tuple[float, int, int, bytes]] = []
        self.last_due: dict[tuple[int, int], float] = {}
        self.seq = 0
        self.counts = {"forwarded": 0, "lost": 0, "cut": 0, "unroutable": 0}
        #: IP bytes forwarded, by the (packed) address of the host that sent them
        self.bytes_from = {socket.inet_aton(a): 0 for a in fds}
        self.late_us: deque[float] = deque(maxlen=100_000)
        self.realtime = False

    def receive(self, fd: int, now: float) -> None:
        """Take every packet waiting on ``fd``: drop, queue or write each."""
        src = self.addr_of_fd[fd]
        for _ in range(256):
            try:
                pkt = os.read(fd, _MTU)
            except BlockingIOError:
                return
            if len(pkt) < 20 or pkt[0] >> 4 != 4:
                self.counts["unroutable"] += 1      # IPv6 and the like: not on this link
                continue
            out = self.by_ip.get(pkt[16:20])
            if out is None:
                self.counts["unroutable"] += 1
                continue
            if src in self.cut or self.addr_of_fd[out] in self.cut:
                self.counts["cut"] += 1
                continue
            if self.loss[src] > 0.0 and self.rng.random() < self.loss[src]:
                self.counts["lost"] += 1
                continue
            delay = self.delay_s[src]
            if self.jitter_s[src] > 0.0:
                delay = max(0.0, delay + self.rng.uniform(-self.jitter_s[src],
                                                          self.jitter_s[src]))
            due = now + delay
            if delay <= 0.0 and not self.queue:
                self._write(out, pkt, due)
                continue
            due = max(due, self.last_due.get((fd, out), 0.0))   # no reordering
            self.last_due[(fd, out)] = due
            self.seq += 1
            heapq.heappush(self.queue, (due, self.seq, out, pkt))

    def _write(self, fd: int, pkt: bytes, due: float) -> None:
        try:
            os.write(fd, pkt)
        except OSError:          # the device is down (the host set it so): dropped
            self.counts["unroutable"] += 1
            return
        self.counts["forwarded"] += 1
        src = pkt[12:16]
        if src in self.bytes_from:
            self.bytes_from[src] += len(pkt)
        self.late_us.append((time.monotonic() - due) * 1e6)

    def flush(self, now: float) -> float | None:
        """Write the queued packets that are due; seconds to the next one (``None``: none)."""
        while self.queue and self.queue[0][0] <= now:
            due, _, fd, pkt = heapq.heappop(self.queue)
            self._write(fd, pkt, due)
        return (self.queue[0][0] - now) if self.queue else None

    def command(self, line: str) -> str:
        """Apply one control line (see the module docstring); the answer line."""
        words = line.split()
        if not words:
            return "ok"
        op, args = words[0], words[1:]
        try:
            if op == "set":
                addr = self._addr(args[0])
                delay, jitter, loss = (float(x) for x in args[1:4])
                if delay < 0 or jitter < 0 or not 0 <= loss <= 100:
                    raise ValueError("expected delay_ms >= 0, jitter_ms >= 0, 0 <= loss_pct "
                                     "<= 100")
                self.delay_s[addr], self.jitter_s[addr] = delay * 1e-3, jitter * 1e-3
                self.loss[addr] = loss / 100.0
            elif op == "partition":
                self.cut.add(self._addr(args[0]))
            elif op == "heal":
                self.cut.discard(self._addr(args[0]))
            elif op == "stats":
                late = sorted(self.late_us)
                pct = [late[min(len(late) - 1, int(q * len(late)))] if late else float("nan")
                       for q in (0.5, 0.99)]
                sent = {socket.inet_ntoa(a): n for a, n in self.bytes_from.items()}
                return json.dumps({**self.counts, "bytes_from": sent,
                                   "cpu_s": time.process_time(),
                                   "late_us": pct, "realtime": self.realtime})
            else:
                raise ValueError(f"unknown command {op!r} (set, partition, heal, stats)")
        except (IndexError, ValueError) as exc:
            return f"error: {line.strip()!r}: {exc}"
        return "ok"

    def _addr(self, addr: str) -> str:
        if addr not in self.fds:
            raise ValueError(f"no host has address {addr!r} (hosts: {sorted(self.fds)})")
        return addr


def serve(pairs: list[tuple[str, str]], seed: int = 0) -> int:
    """Open the devices of ``(netns, address)`` pairs and forward until stdin closes."""
    fds = {addr: open_tun(ns) for ns, addr in pairs}
    link = Link(fds, seed)
    try:   # a switch does not wait for a core: wake before the hosts' processes do
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        link.realtime = True
    except (OSError, AttributeError):
        pass
    print("ready", flush=True)
    stdin = sys.stdin.fileno()
    buf = b""
    watch = [stdin, *fds.values()]
    timeout: float | None = None
    while True:
        ready, _, _ = select.select(watch, [], [], timeout)
        now = time.monotonic()
        for fd in ready:
            if fd != stdin:
                link.receive(fd, now)
                continue
            chunk = os.read(stdin, 4096)
            if not chunk:
                return 0
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                print(link.command(line.decode()), flush=True)
        timeout = link.flush(time.monotonic())


def echo(port: int) -> int:
    """Answer every UDP datagram on ``port`` with itself until stdin closes."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("0.0.0.0", port))
    print("ready", flush=True)
    while True:
        ready, _, _ = select.select([s, sys.stdin], [], [])
        if sys.stdin in ready and not sys.stdin.readline():
            return 0
        if s in ready:
            data, peer = s.recvfrom(2048)
            s.sendto(data, peer)


def ping(addr: str, port: int, count: int, rate_hz: float) -> int:
    """Send ``count`` datagrams at ``rate_hz`` to an echo server; print the round trips."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.connect((addr, port))
    s.setblocking(False)
    sent: dict[int, int] = {}
    rtt: list[float] = []
    t_next = time.monotonic()
    i = 0
    end = None
    while True:
        now = time.monotonic()
        if i < count and now >= t_next:
            sent[i] = time.perf_counter_ns()
            s.send(struct.pack("!Q", i))
            i += 1
            t_next += 1.0 / rate_hz
            if i == count:
                end = now + 1.0          # the last answers' grace
        if end is not None and now >= end:
            break
        wait = max(0.0, min(t_next, end or t_next) - time.monotonic())
        ready, _, _ = select.select([s], [], [], wait)
        while ready:
            try:
                (k,) = struct.unpack("!Q", s.recv(64))
            except BlockingIOError:
                break
            if k in sent:
                rtt.append((time.perf_counter_ns() - sent.pop(k)) * 1e-6)
    print(json.dumps({"rtt_ms": rtt, "sent": count, "received": len(rtt)}), flush=True)
    return 0


def main(argv: list[str]) -> int:
    """Run the emulator, or the echo server or client (see the module docstring)."""
    if argv and argv[0] == "echo":
        return echo(int(argv[1]))
    if argv and argv[0] == "ping":
        return ping(argv[1], int(argv[2]), int(argv[3]), float(argv[4]))
    seed = 0
    if "--seed" in argv:
        i = argv.index("--seed")
        seed = int(argv[i + 1])
        argv = argv[:i] + argv[i + 2:]
    pairs = []
    for arg in argv:
        ns, sep, addr = arg.partition("=")
        if not sep:
            raise SystemExit(f"expected NS=ADDR, got {arg!r}")
        pairs.append((ns, addr))
    if not pairs:
        raise SystemExit("usage: python -m tests.hosts.linkemu NS=ADDR [NS=ADDR ...] [--seed N]")
    return serve(pairs, seed)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
