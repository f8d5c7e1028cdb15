"""The link's impairments, emulated in user space (this machine's kernel has no netem).

One model, two uses: :class:`Impairment` draws the fate of each packet or stream chunk from one
seeded ``numpy.random.Generator``; the in-process simulated link (``simlink.py``) and the live
relay (:class:`Relay`, ``asap link relay``) both use it (:func:`impairments` splits the
generator the same way in both). What is emulated, per direction:

- **delay**: constant, normal (``delay + N(0, jitter)``, clipped at 0), or a recorded trace of
  one-way delays replayed in order (cycled);
- **loss** and **duplication** of datagrams (independent per datagram; duplicates get their
  own delay, so jitter also reorders);
- **stream (TCP) chunks** are never lost or reordered (TCP's job): a chunk "lost" with the
  stream-loss probability arrives one retransmission timeout later (2 x delay + 0.2 s, TCP's RTO
  floor), and no chunk overtakes an earlier one;
- **outages** ``(start, duration)`` in seconds from the run's start: at the start every
  stream connection is reset (both ends see it close), connects are refused and datagrams are
  dropped until the end.

Not modelled: bandwidth limits, the TCP three-way handshake's round trip (the relay accepts
connections locally; the link's own key handshake still costs one round trip).
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

TCP_RTO_FLOOR_S = 0.2    # Linux's minimum TCP retransmission timeout


@dataclass(frozen=True)
class PathModel:
    """One direction's impairments.

    Attributes:
        delay_s: mean one-way delay (s).
        jitter_s: standard deviation of a normal jitter added to the delay (s); 0 = constant.
        trace_s: recorded one-way delays (s) replayed in order instead of delay/jitter.
        loss: probability a datagram is lost.
        duplicate: probability a datagram is delivered twice.
        stream_loss: probability a stream chunk's first transmission is lost (TCP then delivers
            it one retransmission timeout later, holding back everything behind it). Separate
            from ``loss`` so that a lossy feedback path can be studied with a clean command path.
    """

    delay_s: float = 0.0
    jitter_s: float = 0.0
    trace_s: tuple[float, ...] = ()
    loss: float = 0.0
    duplicate: float = 0.0
    stream_loss: float = 0.0

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0 <= v <= 3600):
                raise ValueError(f"{name} must be in [0, 3600] s, got {v!r}")
        for name in ("loss", "duplicate", "stream_loss"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0 <= v < 1):
                raise ValueError(f"{name} must be a probability in [0, 1), got {v!r}")
        if any(not (np.isfinite(d) and 0 <= d <= 3600) for d in self.trace_s):
            raise ValueError("a delay trace holds one-way delays in [0, 3600] s")


@dataclass(frozen=True)
class Outage:
    start_s: float
    duration_s: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.start_s) and self.start_s >= 0 and np.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"an outage needs start >= 0 and duration > 0 s, got {self.start_s}:{self.duration_s}")


@dataclass(frozen=True)
class LinkModel:
    """Both directions and the outages. ``up`` is operator -> robot, ``down`` robot -> operator."""

    up: PathModel = field(default_factory=PathModel)
    down: PathModel = field(default_factory=PathModel)
    outages: tuple[Outage, ...] = ()

    @classmethod
    def symmetric(cls, *, delay_s: float = 0.0, jitter_s: float = 0.0, loss: float = 0.0, duplicate: float = 0.0,
                  stream_loss: float = 0.0, trace_s: tuple[float, ...] = (),
                  outages: tuple[Outage, ...] = ()) -> "LinkModel":
        path = PathModel(delay_s=delay_s, jitter_s=jitter_s, trace_s=tuple(trace_s), loss=loss, duplicate=duplicate,
                         stream_loss=stream_loss)
        return cls(up=path, down=path, outages=tuple(outages))

    def in_outage(self, t: float) -> bool:
        """True while ``t`` (s from the run's start) lies inside an outage."""
        return any(o.start_s <= t < o.start_s + o.duration_s for o in self.outages)

    def describe(self) -> str:
        def path(p: PathModel) -> str:
            d = f"trace of {len(p.trace_s)} delays" if p.trace_s else f"delay {p.delay_s:g} s"
            if p.jitter_s and not p.trace_s:
                d += f" +- {p.jitter_s:g} s (normal)"
            return f"{d}, datagram loss {p.loss:.0%}, duplicates {p.duplicate:.0%}, stream loss {p.stream_loss:.0%}"
        outs = ", ".join(f"{o.start_s:g}s+{o.duration_s:g}s" for o in self.outages) or "none"
        return f"up: {path(self.up)}; down: {path(self.down)}; outages: {outs}"


def parse_outage(text: str) -> Outage:
    """``"T:D"`` (start and duration in seconds) -> :class:`Outage`."""
    try:
        start, dur = (float(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"an outage is START:DURATION in seconds (e.g. 10:3), got {text!r}") from None
    return Outage(start, dur)


def read_delay_trace(path: str | Path) -> tuple[float, ...]:
    """One-way delays in seconds, one per line (``#`` comments allowed)."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise ValueError(f"cannot read delay trace {path}: {exc.strerror}") from None
    out = []
    for i, line in enumerate(lines, 1):
        line = line.split("#")[0].strip()
        if line:
            try:
                out.append(float(line))
            except ValueError:
                raise ValueError(f"{path}:{i}: not a delay in seconds: {line!r}") from None
    if not out:
        raise ValueError(f"delay trace {path} holds no delays")
    return tuple(out)


class Impairment:
    """Draws each packet's fate for one direction, from its own ``rng``.

    Every call draws the same number of variates whatever the parameters, so changing the loss
    does not shift the delays of later packets.
    """

    def __init__(self, path: PathModel, rng: np.random.Generator) -> None:
        self.path = path
        self._rng = rng
        self._trace_i = 0
        self._last_stream_release = -np.inf

    def _delay(self, z: float) -> float:
        p = self.path
        if p.trace_s:
            d = p.trace_s[self._trace_i % len(p.trace_s)]
            self._trace_i += 1
            return float(d)
        return float(max(0.0, p.delay_s + p.jitter_s * z))

    def datagram(self, now: float, *, blocked: bool = False) -> list[float]:
        """Arrival times of a datagram sent at ``now``: [] lost, one, or two (duplicated).
        ``blocked`` (an outage) loses it too, after the same draws: an outage does not shift
        later packets' fates."""
        u_loss, u_dup, z1, z2 = self._rng.random(), self._rng.random(), self._rng.standard_normal(), self._rng.standard_normal()
        d1, d2 = self._delay(z1), self._delay(z2) if u_dup < self.path.duplicate else None
        if blocked or u_loss < self.path.loss:
            return []
        return [now + d1] if d2 is None else [now + d1, now + d2]

    def stream(self, now: float) -> float:
        """Arrival time of a stream chunk sent at ``now`` (in order; loss costs a retransmission)."""
        u_loss, z = self._rng.random(), self._rng.standard_normal()
        d = self._delay(z)
        if u_loss < self.path.stream_loss:
            d += 2 * d + TCP_RTO_FLOOR_S
        release = max(self._last_stream_release, now + d)
        self._last_stream_release = release
        return release

    def reset_stream(self) -> None:
        """A new connection: in-order release starts afresh."""
        self._last_stream_release = -np.inf


def impairments(model: LinkModel, rng: np.random.Generator) -> tuple[Impairment, Impairment, Impairment]:
    """(stream up, stream down, datagrams down): one independent child generator each."""
    up, down, dg = rng.spawn(3)
    return Impairment(model.up, up), Impairment(model.down, down), Impairment(model.down, dg)


# ---- the live relay -----------------------------------------------------------------------------
class _Scheduler:
    """Runs callbacks at release times on the event loop.

    asyncio's timers fire up to ~1 ms late (epoll waits in whole milliseconds), which alone
    would break "measured delay within 1 ms of the injected one"; so each timer is set
    EARLY_S early and the last stretch is slept/spun precisely (at most ~1 ms of the
    loop per packet, fine at the link's packet rates).
    """

    EARLY_S = 0.0012

    def __init__(self, clock: Callable[[], float]) -> None:
        self._clock = clock

    def at(self, t: float, fn: Callable[[], None]) -> None:
        loop = asyncio.get_running_loop()
        loop.call_at(loop.time() + (t - self._clock()) - self.EARLY_S, self._fire, t, fn)

    def _fire(self, t: float, fn: Callable[[], None]) -> None:
        remaining = t - self._clock()
        if remaining > 0.0005:
            time.sleep(remaining - 0.0005)   # time.sleep overshoots by up to ~0.3 ms here: spin the rest
        while self._clock() < t:
            pass
        fn()


@dataclass
class RelayStats:
    connections: int = 0
    refused: int = 0
    resets: int = 0
    stream_bytes: dict = field(default_factory=lambda: {"up": 0, "down": 0})
    datagrams_in: int = 0
    datagrams_out: int = 0
    datagrams_lost: int = 0


class Relay:
    """A user-space impairing relay: TCP ``listen -> target`` (commands, operator -> robot) and
    UDP ``udp_listen -> udp_target`` (feedback, robot -> operator), with :class:`LinkModel`.

    Args:
        model: the impairments; outage times count from :meth:`start` (or :meth:`restart_clock`).
        rng: the one generator; split into one stream per direction and channel.
        listen, target: (host, port) of the TCP side (None: no TCP relay).
        udp_listen, udp_target: (host, port) of the UDP side (None: no UDP relay).
    """

    def __init__(self, model: LinkModel, rng: np.random.Generator, *, listen: tuple[str, int] | None = None,
                 target: tuple[str, int] | None = None, udp_listen: tuple[str, int] | None = None,
                 udp_target: tuple[str, int] | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.model = model
        self._up, self._down, self._dg = impairments(model, rng)
        self._listen, self._target = listen, target
        self._udp_listen, self._udp_target = udp_listen, udp_target
        self._clock = clock
        self._sched = _Scheduler(clock)
        self._pairs: set[tuple[asyncio.Transport, asyncio.Transport]] = set()
        self._queues: dict[asyncio.Transport, deque] = {}
        self._tasks: list[asyncio.Task] = []
        self._server: asyncio.base_events.Server | None = None
        self._udp: asyncio.DatagramTransport | None = None
        self.stats = RelayStats()
        self.t0 = 0.0
        self.tcp_port: int | None = None
        self.udp_port: int | None = None

    def elapsed(self) -> float:
        return self._clock() - self.t0

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self.t0 = self._clock()
        self._tasks.append(asyncio.create_task(self._outages()))
        if self._listen is not None:
            self._server = await loop.create_server(lambda: _Downstream(self), *self._listen)
            self.tcp_port = self._server.sockets[0].getsockname()[1]
        if self._udp_listen is not None:
            self._udp, _ = await loop.create_datagram_endpoint(lambda: _UdpIn(self), local_addr=self._udp_listen)
            self.udp_port = self._udp.get_extra_info("sockname")[1]

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for a, b in list(self._pairs):
            a.abort()
            b.abort()
        if self._server is not None:
            self._server.close()
        if self._udp is not None:
            self._udp.close()

    def set_target(self, target: tuple[str, int]) -> None:
        """Where new TCP connections go (when the robot's port is known only after start)."""
        self._target = target

    def set_udp_target(self, target: tuple[str, int]) -> None:
        """Where feedback datagrams go from now on (when the operator binds its port after start)."""
        self._udp_target = target

    def restart_clock(self) -> None:
        """Outage times count from now (e.g. once both ends are up)."""
        self.t0 = self._clock()

    async def _outages(self) -> None:
        for o in sorted(self.model.outages, key=lambda o: o.start_s):
            while (wait := o.start_s - self.elapsed()) > 0:   # re-read: restart_clock may move t0
                await asyncio.sleep(min(wait, 0.05))
            for a, b in list(self._pairs):   # a reset: both ends see the connection die
                a.abort()
                b.abort()
                self.stats.resets += 1
            self._pairs.clear()

    # -- TCP ----------------------------------------------------------------------------------
    def _forward(self, imp: Impairment, dst: asyncio.Transport, data: bytes | None, key: str) -> None:
        """Send ``data`` (None: close) to ``dst`` at the stream's next release time, in order.

        Release times of a direction never decrease, but asyncio may fire equal-time timers in
        any order; so every timer releases the *oldest* pending chunk of its queue.
        """
        if data is not None:
            self.stats.stream_bytes[key] += len(data)
        queue = self._queues.setdefault(dst, deque())
        queue.append(data)
        self._sched.at(imp.stream(self._clock()), lambda: self._release(dst))

    def _release(self, dst: asyncio.Transport) -> None:
        queue = self._queues.get(dst)
        if not queue:
            return
        data = queue.popleft()
        if not queue:
            del self._queues[dst]
        if dst.is_closing():
            return
        if data is None:
            dst.close()
        else:
            dst.write(data)

    # -- UDP ----------------------------------------------------------------------------------
    def _datagram(self, data: bytes) -> None:
        self.stats.datagrams_in += 1
        now = self._clock()
        times = self._dg.datagram(now, blocked=self.model.in_outage(now - self.t0))
        if not times:
            self.stats.datagrams_lost += 1
        for t in times:
            self._sched.at(t, lambda: self._send_datagram(data))

    def _send_datagram(self, data: bytes) -> None:
        # datagrams still in flight when the relay closes are dropped (their timers outlive it)
        if (self._udp is not None and not self._udp.is_closing() and self._udp_target is not None
                and not self.model.in_outage(self.elapsed())):
            self._udp.sendto(data, self._udp_target)
            self.stats.datagrams_out += 1


class _Downstream(asyncio.Protocol):
    """The operator's connection to the relay; opens the relay's own connection to the robot."""

    def __init__(self, relay: Relay) -> None:
        self.relay = relay
        self.transport: asyncio.Transport | None = None
        self.upstream: _Upstream | None = None
        self._early: list[bytes] = []

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        if self.relay.model.in_outage(self.relay.elapsed()):
            self.relay.stats.refused += 1
            transport.abort()        # type: ignore[attr-defined]
            return
        self.relay._up.reset_stream()
        self.relay._down.reset_stream()
        asyncio.ensure_future(self._connect())

    async def _connect(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            _, up = await loop.create_connection(lambda: _Upstream(self), *self.relay._target)
        except OSError:
            self.relay.stats.refused += 1
            self.transport.abort()
            return
        self.upstream = up
        self.relay.stats.connections += 1
        self.relay._pairs.add((self.transport, up.transport))
        for data in self._early:
            self.relay._forward(self.relay._up, up.transport, data, "up")
        self._early.clear()

    def data_received(self, data: bytes) -> None:
        if self.upstream is None:
            self._early.append(data)
        else:
            self.relay._forward(self.relay._up, self.upstream.transport, data, "up")

    def connection_lost(self, exc: Exception | None) -> None:
        if self.upstream is not None and self.upstream.transport is not None:
            self.relay._pairs.discard((self.transport, self.upstream.transport))
            self.relay._forward(self.relay._up, self.upstream.transport, None, "up")


class _Upstream(asyncio.Protocol):
    def __init__(self, down: _Downstream) -> None:
        self.down = down
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def data_received(self, data: bytes) -> None:
        self.down.relay._forward(self.down.relay._down, self.down.transport, data, "down")

    def connection_lost(self, exc: Exception | None) -> None:
        relay = self.down.relay
        relay._pairs.discard((self.down.transport, self.transport))
        relay._forward(relay._down, self.down.transport, None, "down")


class _UdpIn(asyncio.DatagramProtocol):
    def __init__(self, relay: Relay) -> None:
        self.relay = relay

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self.relay._datagram(data)
