"""Property-based fuzzing of the link (hypothesis): every forged, bit-flipped, replayed,
reordered or expired input is rejected, nothing is delivered that was not sent, and no exception
escapes the decoder or the sessions.

Used by the tests (a few hundred inputs per target) and by ``asap link bench --fuzz N`` (the
100,000-input run). ``hypothesis`` is imported when a target runs, not at import.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from pipeline.link import messages as m
from pipeline.link.keys import LinkKey
from pipeline.link.session import (CommandDelivered, FeedbackReceived, LinkConfig, OperatorSession, RobotSession)

NOW = 1000.0                      # the fixed clock of the fuzz (s)
_KEY = LinkKey(bytes(range(32)))  # a fixed key: the fuzz must be reproducible
_OTHER_KEY = LinkKey(bytes(range(1, 33)))


def _counter_random(seed: int) -> Callable[[int], bytes]:
    state = [seed]

    def rnd(n: int) -> bytes:
        state[0] += 1
        return (state[0].to_bytes(8, "little") * ((n + 7) // 8))[:n]
    return rnd


def connected_pair(key: LinkKey = _KEY, *, seed: int = 0) -> tuple[OperatorSession, RobotSession]:
    """An operator and a robot session with one established, authenticated connection (id 1)."""
    op = OperatorSession(key, random_bytes=_counter_random(seed))
    rb = RobotSession(key, random_bytes=_counter_random(seed + 10_000))
    rb.connection_made(1, NOW)
    op.connection_made(NOW)
    for _ in range(3):
        rb.receive_stream(1, op.data_to_send(), NOW)
        op.receive_stream(rb.data_to_send(1), NOW)
    assert op.connected and rb.connected
    return op, rb


def genuine_surgeme_bytes(op: OperatorSession, seq_hint: int = 0) -> bytes:
    """The framed stream record of one new surgeme from ``op``."""
    op.send_surgeme(m.SurgemeLabel(1 + seq_hint % 7), 0.9, m.SurgemeParams(target=(0.125, -0.25, 0.0625)), NOW)
    return op.data_to_send()


def feedback_datagram(rb: RobotSession, *, now: float = NOW) -> bytes:
    return rb.feedback_datagram(now, stamp=now, objects=(m.FeedbackObject(3, "peg", (0.125, 0.0, 0.03125), 0.5, 0.875),),
                                tools=(m.ToolState((0.0, 0.0, 0.125), 0.25),))[1]


@dataclass
class FuzzReport:
    """Inputs tried and rejected per target; ``escaped`` lists any exception that got out."""

    inputs: dict = field(default_factory=dict)
    rejected: dict = field(default_factory=dict)
    escaped: list = field(default_factory=list)

    @property
    def all_rejected(self) -> bool:
        return not self.escaped and all(self.rejected[k] == v for k, v in self.inputs.items())


def _delivered(events) -> int:
    return sum(isinstance(e, (CommandDelivered, FeedbackReceived)) for e in events)


TARGETS = ("decoder", "stream_garbage", "stream_bitflip", "stream_replay", "stream_reorder", "stream_wrong_key",
           "datagram_garbage", "datagram_bitflip", "datagram_replay", "datagram_expired")


def run_fuzz(examples: int, *, targets: tuple[str, ...] | None = None) -> FuzzReport:
    """Run each target for up to ``examples`` hypothesis inputs (derandomised: the same inputs
    each run; a target whose input space is smaller stops when hypothesis has exhausted it)."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    report = FuzzReport()
    cfg = settings(max_examples=examples, deadline=None, database=None, derandomize=True,
                   suppress_health_check=list(HealthCheck))

    def count(name: str, rejected: bool) -> None:
        report.inputs[name] = report.inputs.get(name, 0) + 1
        report.rejected[name] = report.rejected.get(name, 0) + int(rejected)

    def guarded(name: str, fn: Callable[..., bool]) -> Callable[[tuple], None]:
        def wrapper(args: tuple) -> None:
            try:
                count(name, fn(*args))
            except Exception as exc:  # the property: nothing escapes
                report.inputs[name] = report.inputs.get(name, 0) + 1
                report.escaped.append(f"{name}: {type(exc).__name__}: {exc}")
        return wrapper

    def decoder(kind: int, payload: bytes) -> bool:
        try:
            m.decode(kind, payload)
        except m.MessageError:
            return True
        return True   # random bytes may form a valid message; the property is only "nothing else escapes"

    def stream_garbage(data: bytes, fresh: bool) -> bool:
        op, rb = connected_pair()
        if fresh:
            rb.connection_made(2, NOW)
            ev = rb.receive_stream(2, data, NOW)
            return _delivered(ev) == 0
        ev = rb.receive_stream(1, data, NOW)
        return _delivered(ev) == 0

    def flip(data: bytes, positions: list[int]) -> tuple[bytes, bool]:
        """``data`` with the bits at ``positions`` flipped, and whether the flips cancel out."""
        out = bytearray(data)
        for p in positions:
            out[p % len(out)] ^= 1 << (p // len(out) % 8)
        return bytes(out), _is_identity(positions, len(out))

    def stream_bitflip(positions: list[int]) -> bool:
        op, rb = connected_pair()
        rec, unchanged = flip(genuine_surgeme_bytes(op), positions)
        return _delivered(rb.receive_stream(1, rec, NOW)) == int(unchanged)

    def stream_replay(n_before: int, replay_index: int, new_connection: bool) -> bool:
        op, rb = connected_pair()
        recs = [genuine_surgeme_bytes(op, i) for i in range(n_before + 1)]
        for rec in recs:
            rb.receive_stream(1, rec, NOW)
        target = recs[replay_index % len(recs)]
        if new_connection:   # a recorded record offered on another connection (after its handshake)
            rb.connection_made(2, NOW)
            op2 = OperatorSession(_KEY, random_bytes=_counter_random(77))
            op2.connection_made(NOW)
            rb.receive_stream(2, op2.data_to_send(), NOW)
            ev = rb.receive_stream(2, target, NOW)
        else:
            ev = rb.receive_stream(1, target, NOW)
        return _delivered(ev) == 0

    def stream_reorder(n: int, swap: int) -> bool:
        op, rb = connected_pair()
        recs = [genuine_surgeme_bytes(op, i) for i in range(n)]
        i = swap % (n - 1)
        recs[i], recs[i + 1] = recs[i + 1], recs[i]
        got = []
        for rec in recs:
            got += [e.command.seq for e in rb.receive_stream(1, rec, NOW) if isinstance(e, CommandDelivered)]
        return got == list(range(1, i + 1))   # delivered up to the swap, nothing out of order

    def stream_wrong_key(seed: int) -> bool:
        op, _ = connected_pair(_OTHER_KEY, seed=seed)
        _, rb = connected_pair(seed=seed)
        ev = rb.receive_stream(1, genuine_surgeme_bytes(op), NOW)
        return _delivered(ev) == 0

    def datagram_garbage(data: bytes) -> bool:
        op, _ = connected_pair()
        return _delivered(op.receive_datagram(data, NOW)) == 0

    def datagram_bitflip(positions: list[int]) -> bool:
        op, rb = connected_pair()
        dg, unchanged = flip(feedback_datagram(rb), positions)
        return _delivered(op.receive_datagram(dg, NOW)) == int(unchanged)

    def datagram_replay(n_before: int, replay_index: int) -> bool:
        op, rb = connected_pair()
        dgs = [feedback_datagram(rb, now=NOW + 0.01 * i) for i in range(n_before + 1)]
        for i, dg in enumerate(dgs):
            op.receive_datagram(dg, NOW + 0.01 * i)
        return _delivered(op.receive_datagram(dgs[replay_index % len(dgs)], NOW + 0.5)) == 0

    def datagram_expired(extra_s: float) -> bool:
        op, rb = connected_pair()
        dg = feedback_datagram(rb, now=NOW)
        return _delivered(op.receive_datagram(dg, NOW + LinkConfig().max_age_s + extra_s)) == 0

    positions = st.lists(st.integers(0, 10_000), min_size=1, max_size=4)
    plan = {
        "decoder": (decoder, (st.integers(0, 255), st.binary(max_size=700))),
        "stream_garbage": (stream_garbage, (st.binary(max_size=1400), st.booleans())),
        "stream_bitflip": (stream_bitflip, (positions,)),
        "stream_replay": (stream_replay, (st.integers(0, 12), st.integers(0, 10_000), st.booleans())),
        "stream_reorder": (stream_reorder, (st.integers(2, 12), st.integers(0, 10_000))),
        "stream_wrong_key": (stream_wrong_key, (st.integers(0, 2**16),)),
        "datagram_garbage": (datagram_garbage, (st.binary(max_size=1400),)),
        "datagram_bitflip": (datagram_bitflip, (positions,)),
        "datagram_replay": (datagram_replay, (st.integers(0, 12), st.integers(0, 10_000))),
        "datagram_expired": (datagram_expired, (st.floats(0.001, 1e6, allow_nan=False),)),
    }
    assert tuple(plan) == TARGETS
    for name, (fn, strategies) in plan.items():
        if targets is not None and name not in targets:
            continue
        cfg(given(st.tuples(*strategies))(guarded(name, fn)))()
    return report


def _is_identity(positions: list[int], length: int) -> bool:
    """True when the flips cancel out (the same bit flipped an even number of times)."""
    from collections import Counter

    flips = Counter(((p % length), (p // length) % 8) for p in positions)
    return all(c % 2 == 0 for c in flips.values())
