"""The link's messages: one surgeme vocabulary for the whole project, and a compact binary codec.

Commands travel operator -> robot (reliable, ordered): :class:`Surgeme` and :class:`Reset`.
The robot answers on the same connection with :class:`Ack`; both ends send :class:`Heartbeat`.
State travels robot -> operator (best effort, latest wins): :class:`Feedback`.

Every message validates its fields when it is built, so a message that decodes is a message
that could have been built: finite numbers, known labels, bounded counts, positions inside
:data:`MAX_COORD_M`. The codec is plain little-endian ``struct`` (a surgeme is 43 bytes, a
feedback with 12 objects 359: see ``asap link bench``); msgpack measured 2.5x larger and 2x
slower for the same surgeme, and JSON 10x slower. Encryption, sequence numbers of records and
the transmission time are the record layer's (``pipeline/link/records.py``), not the message's.

Units: metres (robot base frame), seconds (the sender's clock), radians.
"""

from __future__ import annotations

import enum
import functools
import math
import struct
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping, Union

from common.classes import CATEGORIES

# Positions beyond this are not a surgical workspace: a decoder that meets one is reading junk.
MAX_COORD_M = 10.0
MAX_OBJECTS = 64         # a peg board has 6 pegs + 12 poles + 2 tools; 64 leaves room for clutter
MAX_TOOLS = 4
MAX_SEQ = 2**32 - 1      # u32 on the wire; 4e9 surgemes is more than any session sends
MAX_TRACK_ID = 2**31 - 1
SHAPES = ("", "hex", "tri")   # a peg's ring shape in feedback ("" unknown); codes 0-2


class MessageError(ValueError):
    """A message (built or decoded) has an invalid field; the message names it."""


class SurgemeLabel(enum.IntEnum):
    """The paper's seven peg-transfer surgemes (codes 1-7 on the wire; 16+ reserved for debridement)."""

    APPROACH_PEG = 1     # S1: move the tool above the peg
    ALIGN_GRASP = 2      # S2: align the jaws with the peg wall and close
    LIFT = 3             # S3: lift the peg off its pole
    BRING_TOGETHER = 4   # S4: the two tools meet in mid-air
    TRANSFER = 5         # S5: hand-over: the second tool grasps, the first releases
    APPROACH_POLE = 6    # S6: carry the peg above the target pole
    DROP = 7             # S7: align over the pole and release

    @property
    def short(self) -> str:
        """``"S1"`` ... ``"S7"``, as the paper names them."""
        return f"S{int(self)}"


# The paper's tau: a surgeme is sent once its recognition confidence first reaches its threshold,
# and the executor refuses one below it. One table, read by sender and executor alike.
SURGEME_THRESHOLDS: Mapping[SurgemeLabel, float] = MappingProxyType({label: 0.7 for label in SurgemeLabel})


class ResetReason(enum.IntEnum):
    """Why the operator resets the robot's task state (codes on the wire)."""

    NEW_TRIAL = 1        # start a new task: forget held pegs, outcomes and targets
    RESYNC = 2           # the operator re-synchronised the replica to the remote scene
    ABORT = 3            # stop the current surgeme now


class ExecutorState(enum.IntEnum):
    """What the executor is doing (codes on the wire)."""

    IDLE = 0
    EXECUTING = 1
    RECOVERING = 2       # retrying within a surgeme
    STOPPED = 3          # halted after a FAILED surgeme: drops surgemes until a reset


class Outcome(enum.IntEnum):
    """The last finished surgeme's result, as the executor reports it."""

    NONE = 0
    SUCCESS = 1
    FAILED = 2
    REFUSED = 3


# The checks below run on every decoded field, thousands of times a second: chained comparisons
# (False for NaN and for out-of-range infinities) and dict lookups keep a 12-object feedback's
# decode near 40 us instead of 130.
def _check_finite(name: str, *values: float) -> None:
    for v in values:
        if not math.isfinite(v):
            raise MessageError(f"{name} must be finite, got {v!r}")


def _check_position(name: str, xyz: tuple[float, ...]) -> tuple[float, float, float]:
    if len(xyz) != 3:
        raise MessageError(f"{name} must have 3 coordinates, got {len(xyz)}")
    x, y, z = float(xyz[0]), float(xyz[1]), float(xyz[2])
    lim = MAX_COORD_M
    if not (-lim <= x <= lim and -lim <= y <= lim and -lim <= z <= lim):
        raise MessageError(f"{name} {(x, y, z)} must be finite and within {lim} m of the base")
    return x, y, z


def _check_seq(name: str, seq: int, lowest: int = 1) -> None:
    if type(seq) is not int or not lowest <= seq <= MAX_SEQ:
        raise MessageError(f"{name} must be an integer in [{lowest}, {MAX_SEQ}], got {seq!r}")


def _check_unit(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise MessageError(f"{name} must be in [0, 1], got {value!r}")


_MEMBERS: dict[type, dict[int, enum.IntEnum]] = {}


def _enum(cls: type[enum.IntEnum], value: int, name: str) -> enum.IntEnum:
    members = _MEMBERS.get(cls)
    if members is None:
        members = _MEMBERS[cls] = {int(v): v for v in cls}
    member = members.get(value) if type(value) is int or isinstance(value, enum.IntEnum) else None
    if member is None:
        raise MessageError(f"unknown {name} code {value!r}")
    return member


@dataclass(frozen=True)
class SurgemeParams:
    """What the operator's side says about a surgeme's target.

    Attributes:
        target: (x, y, z) metres in the robot base frame: a point near the object meant (the
            robot's own vision says where that object is at execution time).
        object_class: "peg", "pole" or "tool", or None (no hint).
        object_id: the feedback track id of the object meant, or None.
        gripper: jaw opening in radians, or None (the executor's default).
        arm: which tool executes it: 0 or 1.
    """

    target: tuple[float, float, float]
    object_class: str | None = None
    object_id: int | None = None
    gripper: float | None = None
    arm: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "target", _check_position("params.target", tuple(self.target)))
        if self.object_class is not None and self.object_class not in CATEGORIES:
            raise MessageError(f"params.object_class must be one of {CATEGORIES} or None, got {self.object_class!r}")
        if self.object_id is not None and (isinstance(self.object_id, bool) or not isinstance(self.object_id, int)
                                           or not 0 <= self.object_id <= MAX_TRACK_ID):
            raise MessageError(f"params.object_id must be an integer in [0, {MAX_TRACK_ID}] or None, got {self.object_id!r}")
        if self.gripper is not None:
            _check_finite("params.gripper", self.gripper)
            if not 0.0 <= self.gripper <= math.pi:
                raise MessageError(f"params.gripper must be in [0, pi] rad, got {self.gripper!r}")
        if self.arm not in (0, 1):
            raise MessageError(f"params.arm must be 0 or 1, got {self.arm!r}")


@dataclass(frozen=True)
class Surgeme:
    """One recognised surgical step, operator -> robot.

    Attributes:
        seq: command sequence number (1, 2, ...; shared with :class:`Reset`), per command stream.
        label: a :class:`SurgemeLabel`.
        confidence: the recogniser's confidence in [0, 1] when the surgeme was sent.
        params: :class:`SurgemeParams`.
        sent_at: seconds on the operator's clock when it was first sent (kept on resends: the
            executor decides whether a late surgeme is still worth executing).
    """

    seq: int
    label: SurgemeLabel
    confidence: float
    params: SurgemeParams
    sent_at: float

    def __post_init__(self) -> None:
        _check_seq("surgeme.seq", self.seq)
        object.__setattr__(self, "label", _enum(SurgemeLabel, int(self.label), "surgeme label"))
        _check_unit("surgeme.confidence", self.confidence)
        _check_finite("surgeme.sent_at", self.sent_at)
        if not isinstance(self.params, SurgemeParams):
            raise MessageError(f"surgeme.params must be SurgemeParams, got {type(self.params).__name__}")

    @property
    def threshold(self) -> float:
        return SURGEME_THRESHOLDS[self.label]


@dataclass(frozen=True)
class Reset:
    """Reset the robot's task state (operator -> robot); ordered with the surgemes."""

    seq: int
    reason: ResetReason
    sent_at: float

    def __post_init__(self) -> None:
        _check_seq("reset.seq", self.seq)
        object.__setattr__(self, "reason", _enum(ResetReason, int(self.reason), "reset reason"))
        _check_finite("reset.sent_at", self.sent_at)


@dataclass(frozen=True)
class Ack:
    """Every command with ``seq <= upto`` of the current stream has been delivered (robot -> operator)."""

    upto: int

    def __post_init__(self) -> None:
        _check_seq("ack.upto", self.upto, lowest=0)


@dataclass(frozen=True)
class Heartbeat:
    """Liveness and round-trip time, both directions.

    Attributes:
        stamp: the sender's clock when sent (s).
        echo: the ``stamp`` of the last heartbeat the sender received, or 0 if none.
        echo_hold: seconds between receiving that heartbeat and sending this one, so the peer's
            round-trip estimate is ``now - echo - echo_hold``.
    """

    stamp: float
    echo: float = 0.0
    echo_hold: float = 0.0

    def __post_init__(self) -> None:
        _check_finite("heartbeat", self.stamp, self.echo, self.echo_hold)
        if self.echo_hold < 0:
            raise MessageError(f"heartbeat.echo_hold must be >= 0, got {self.echo_hold!r}")


@dataclass(frozen=True)
class FeedbackObject:
    """One tracked object as the robot sees it: track id, class, position (m, base), yaw (rad),
    confidence, and a peg's ring shape (``"hex"``/``"tri"``; ``""`` unknown or not a peg), which
    the operator's replica needs to build the ring. On the wire the shape shares the class byte
    (low nibble class, high nibble shape), so the record stays 21 bytes."""

    track_id: int
    category: str
    position: tuple[float, float, float]
    yaw: float = math.nan        # NaN: not applicable (tools) or unknown
    confidence: float = 1.0
    shape: str = ""

    def __post_init__(self) -> None:
        if type(self.track_id) is not int or not 0 <= self.track_id <= MAX_TRACK_ID:
            raise MessageError(f"object.track_id must be an integer in [0, {MAX_TRACK_ID}], got {self.track_id!r}")
        if self.category not in CATEGORIES:
            raise MessageError(f"object.category must be one of {CATEGORIES}, got {self.category!r}")
        object.__setattr__(self, "position", _check_position("object.position", tuple(self.position)))
        if not (-_YAW_LIMIT <= self.yaw <= _YAW_LIMIT or math.isnan(self.yaw)):
            raise MessageError(f"object.yaw must be within +-4 pi rad or NaN, got {self.yaw!r}")
        _check_unit("object.confidence", self.confidence)
        if self.shape not in SHAPES:
            raise MessageError(f"object.shape must be one of {SHAPES}, got {self.shape!r}")


@dataclass(frozen=True)
class ToolState:
    """One tool: jaw tip position (m, base frame) and jaw opening (rad)."""

    tip: tuple[float, float, float]
    jaw: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "tip", _check_position("tool.tip", tuple(self.tip)))
        _check_finite("tool.jaw", self.jaw)
        if not 0.0 <= self.jaw <= math.pi:
            raise MessageError(f"tool.jaw must be in [0, pi] rad, got {self.jaw!r}")


#: how many commands before the last one an :class:`ExecutorStatus` reports the outcome of
EARLIER_OUTCOMES = 8


@dataclass(frozen=True)
class ExecutorStatus:
    """The executor's state: what it is doing, how the last command ended, and how the
    :data:`EARLIER_OUTCOMES` before it ended.

    ``earlier[k]`` is the outcome of command ``last_seq - 1 - k`` (NONE: not executed, dropped,
    or before the first). A feedback is best effort and the latest wins, so without them an
    outcome that another followed within one feedback period never reached the operator (world
    39854 at 1 s: an S1 refused after looking for its ring, the S2-S4 queued behind it refused at
    once; the view that arrived named only the S4)."""

    state: ExecutorState = ExecutorState.IDLE
    current_seq: int = 0                  # 0: none
    current_label: SurgemeLabel | None = None
    last_seq: int = 0
    last_outcome: Outcome = Outcome.NONE
    earlier: tuple[Outcome, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "state", _enum(ExecutorState, int(self.state), "executor state"))
        _check_seq("executor.current_seq", self.current_seq, lowest=0)
        _check_seq("executor.last_seq", self.last_seq, lowest=0)
        if self.current_label is not None:
            object.__setattr__(self, "current_label", _enum(SurgemeLabel, int(self.current_label), "surgeme label"))
        object.__setattr__(self, "last_outcome", _enum(Outcome, int(self.last_outcome), "outcome"))
        object.__setattr__(self, "earlier", _normal_earlier(self.earlier))

    def outcomes(self) -> dict[int, Outcome]:
        """{seq: outcome} of every command this status reports finished (the last and the earlier ones)."""
        out = {self.last_seq - 1 - k: o for k, o in enumerate(self.earlier)
               if o is not Outcome.NONE and self.last_seq - 1 - k >= 1}
        if self.last_seq >= 1 and self.last_outcome is not Outcome.NONE:
            out[self.last_seq] = self.last_outcome
        return out

    def packed_earlier(self) -> int:
        """:attr:`earlier` as the wire's u16, two bits per command (bits 2k, 2k + 1: ``last_seq - 1 - k``)."""
        return sum(int(o) << (2 * k) for k, o in enumerate(self.earlier))

    @staticmethod
    @functools.lru_cache(maxsize=4096)       # the decoder's hot path: a trial shows a few hundred patterns
    def unpack_earlier(bits: int) -> tuple[Outcome, ...]:
        """The wire's u16 as :attr:`earlier` (every 2-bit code is an Outcome: any u16 is valid)."""
        return _normal_earlier(Outcome((bits >> (2 * k)) & 3) for k in range(EARLIER_OUTCOMES))

    @staticmethod
    def earlier_of(finished, last_seq: int) -> tuple[Outcome, ...]:
        """:attr:`earlier` from ``finished`` ({seq: outcome} of the commands executed so far)."""
        return tuple(finished.get(last_seq - 1 - k, Outcome.NONE) for k in range(EARLIER_OUTCOMES))


def _normal_earlier(earlier) -> tuple[Outcome, ...]:
    """``earlier`` checked, as a tuple of Outcomes, trailing NONEs left off (one form per
    status: the wire cannot tell them apart)."""
    try:
        out = tuple(earlier)
    except TypeError:
        raise MessageError(f"executor.earlier must be a sequence of outcomes, got {earlier!r}") from None
    if len(out) > EARLIER_OUTCOMES:
        raise MessageError(f"executor.earlier holds {len(out)} outcomes, at most {EARLIER_OUTCOMES}")
    out = tuple(_enum(Outcome, o, "earlier outcome") for o in out)
    while out and out[-1] is Outcome.NONE:
        out = out[:-1]
    return out


# two bits a command on the wire (ExecutorStatus.packed_earlier): a fifth outcome would not fit
assert max(Outcome) < 4, "Outcome codes must fit two bits"


@dataclass(frozen=True)
class Feedback:
    """The robot's view, robot -> operator, instead of a video stream.

    Attributes:
        seq: feedback sequence number (1, 2, ...), per sender.
        stamp: seconds on the robot's clock of the newest camera frame this view comes from.
        objects: up to :data:`MAX_OBJECTS` :class:`FeedbackObject`.
        tools: up to :data:`MAX_TOOLS` :class:`ToolState`.
        executor: :class:`ExecutorStatus`.
    """

    seq: int
    stamp: float
    objects: tuple[FeedbackObject, ...] = ()
    tools: tuple[ToolState, ...] = ()
    executor: ExecutorStatus = field(default_factory=ExecutorStatus)

    def __post_init__(self) -> None:
        _check_seq("feedback.seq", self.seq)
        _check_finite("feedback.stamp", self.stamp)
        object.__setattr__(self, "objects", tuple(self.objects))
        object.__setattr__(self, "tools", tuple(self.tools))
        if len(self.objects) > MAX_OBJECTS:
            raise MessageError(f"feedback holds {len(self.objects)} objects, at most {MAX_OBJECTS}")
        if len(self.tools) > MAX_TOOLS:
            raise MessageError(f"feedback holds {len(self.tools)} tools, at most {MAX_TOOLS}")
        if not all(isinstance(o, FeedbackObject) for o in self.objects):
            raise MessageError("feedback.objects must be FeedbackObject records")
        if not all(isinstance(t, ToolState) for t in self.tools):
            raise MessageError("feedback.tools must be ToolState records")


Message = Union[Surgeme, Reset, Ack, Heartbeat, Feedback]
Command = Union[Surgeme, Reset]


class MessageType(enum.IntEnum):
    SURGEME = 1
    RESET = 2
    ACK = 3
    HEARTBEAT = 4
    FEEDBACK = 5


# ---- codec ------------------------------------------------------------------------------------
# confidence travels as f64: as f32, a confidence of exactly tau (0.7) would arrive just below it
_SURGEME = struct.Struct("<IBBBidd3ff")      # seq, label, arm, class, object id, conf, sent_at, xyz, gripper
_RESET = struct.Struct("<IBd")
_ACK = struct.Struct("<I")
_HEARTBEAT = struct.Struct("<ddd")
_FEEDBACK_HEAD = struct.Struct("<Id BIBIBH BB")  # seq, stamp, executor (6 fields), n_tools, n_objects
_TOOL = struct.Struct("<3ff")
_OBJECT = struct.Struct("<IB3fff")
_NONE_U8 = 255
_NONE_I32 = -1


def message_type(msg: Message) -> MessageType:
    """The wire type of ``msg``."""
    return _TYPE_OF[type(msg)]


def encode(msg: Message) -> bytes:
    """The payload bytes of ``msg`` (no type byte: the record layer carries the type)."""
    if isinstance(msg, Surgeme):
        p = msg.params
        return _SURGEME.pack(
            msg.seq, int(msg.label), p.arm,
            _NONE_U8 if p.object_class is None else CATEGORIES.index(p.object_class),
            _NONE_I32 if p.object_id is None else p.object_id,
            msg.confidence, msg.sent_at, *p.target, math.nan if p.gripper is None else p.gripper)
    if isinstance(msg, Reset):
        return _RESET.pack(msg.seq, int(msg.reason), msg.sent_at)
    if isinstance(msg, Ack):
        return _ACK.pack(msg.upto)
    if isinstance(msg, Heartbeat):
        return _HEARTBEAT.pack(msg.stamp, msg.echo, msg.echo_hold)
    if isinstance(msg, Feedback):
        e = msg.executor
        parts = [_FEEDBACK_HEAD.pack(msg.seq, msg.stamp, int(e.state), e.current_seq,
                                     0 if e.current_label is None else int(e.current_label),
                                     e.last_seq, int(e.last_outcome), e.packed_earlier(), len(msg.tools),
                                     len(msg.objects))]
        parts += [_TOOL.pack(*t.tip, t.jaw) for t in msg.tools]
        parts += [_OBJECT.pack(o.track_id, CATEGORIES.index(o.category) | SHAPES.index(o.shape) << 4, *o.position,
                               o.yaw, o.confidence)
                  for o in msg.objects]
        return b"".join(parts)
    raise MessageError(f"cannot encode {type(msg).__name__}")


def _category(code: int) -> str:
    if code >= len(CATEGORIES):
        raise MessageError(f"unknown object class code {code}")
    return CATEGORIES[code]


def _shape(code: int) -> str:
    if code >= len(SHAPES):
        raise MessageError(f"unknown ring shape code {code}")
    return SHAPES[code]


def _exact(payload: bytes, size: int, what: str) -> None:
    if len(payload) != size:
        raise MessageError(f"{what} payload is {len(payload)} bytes, expected {size}")


def decode(kind: int, payload: bytes) -> Message:
    """Parse and validate one payload of wire type ``kind``.

    Raises:
        MessageError: unknown type, wrong length, or any invalid field (never another exception).
    """
    try:
        mtype = MessageType(kind)
    except ValueError:
        raise MessageError(f"unknown message type {kind}") from None
    try:
        if mtype is MessageType.SURGEME:
            _exact(payload, _SURGEME.size, "surgeme")
            seq, label, arm, cls, oid, conf, sent_at, x, y, z, grip = _SURGEME.unpack(payload)
            params = SurgemeParams(target=(x, y, z), object_class=None if cls == _NONE_U8 else _category(cls),
                                   object_id=None if oid == _NONE_I32 else oid,
                                   gripper=None if math.isnan(grip) else grip, arm=arm)
            return Surgeme(seq=seq, label=label, confidence=conf, params=params, sent_at=sent_at)
        if mtype is MessageType.RESET:
            _exact(payload, _RESET.size, "reset")
            seq, reason, sent_at = _RESET.unpack(payload)
            return Reset(seq=seq, reason=reason, sent_at=sent_at)
        if mtype is MessageType.ACK:
            _exact(payload, _ACK.size, "ack")
            return Ack(upto=_ACK.unpack(payload)[0])
        if mtype is MessageType.HEARTBEAT:
            _exact(payload, _HEARTBEAT.size, "heartbeat")
            return Heartbeat(*_HEARTBEAT.unpack(payload))
        return _decode_feedback(payload)
    except struct.error as exc:  # unreachable after the length checks; kept so nothing else escapes
        raise MessageError(f"malformed {mtype.name.lower()}: {exc}") from None


def _decode_feedback(payload: bytes) -> Feedback:
    if len(payload) < _FEEDBACK_HEAD.size:
        raise MessageError(f"feedback payload is {len(payload)} bytes, shorter than its header")
    seq, stamp, state, cur_seq, cur_label, last_seq, outcome, earlier, n_tools, n_obj = _FEEDBACK_HEAD.unpack_from(payload)
    if n_tools > MAX_TOOLS or n_obj > MAX_OBJECTS:
        raise MessageError(f"feedback claims {n_tools} tools / {n_obj} objects, at most {MAX_TOOLS} / {MAX_OBJECTS}")
    _exact(payload, _FEEDBACK_HEAD.size + n_tools * _TOOL.size + n_obj * _OBJECT.size, "feedback")
    off = _FEEDBACK_HEAD.size
    tools = []
    for x, y, z, jaw in _TOOL.iter_unpack(payload[off:off + n_tools * _TOOL.size]) if n_tools else ():
        if not (-MAX_COORD_M <= x <= MAX_COORD_M and -MAX_COORD_M <= y <= MAX_COORD_M
                and -MAX_COORD_M <= z <= MAX_COORD_M and 0.0 <= jaw <= math.pi):
            ToolState(tip=(x, y, z), jaw=jaw)           # raises, naming the field
        tools.append(_trusted(ToolState, tip=(x, y, z), jaw=jaw))
    off += n_tools * _TOOL.size
    objects = []
    block = payload[off:off + n_obj * _OBJECT.size]
    for tid, cls, x, y, z, yaw, conf in _OBJECT.iter_unpack(block) if n_obj else ():
        # The same conditions as FeedbackObject.__post_init__, in one expression (this is the hot
        # path: 12 objects at 100 Hz); the checked constructor runs only to word the error.
        if not (tid <= MAX_TRACK_ID and cls & 15 < _N_CATEGORIES and cls >> 4 < _N_SHAPES and -MAX_COORD_M <= x <= MAX_COORD_M
                and -MAX_COORD_M <= y <= MAX_COORD_M and -MAX_COORD_M <= z <= MAX_COORD_M
                and (-_YAW_LIMIT <= yaw <= _YAW_LIMIT or yaw != yaw) and 0.0 <= conf <= 1.0):
            FeedbackObject(track_id=tid, category=_category(cls & 15), position=(x, y, z), yaw=yaw, confidence=conf,
                           shape=_shape(cls >> 4))
            raise MessageError(f"invalid feedback object {tid}")  # pragma: no cover (the constructor raised)
        objects.append(_trusted(FeedbackObject, track_id=tid, category=CATEGORIES[cls & 15], position=(x, y, z),
                                yaw=yaw, confidence=conf, shape=SHAPES[cls >> 4]))
    executor = ExecutorStatus(state=state, current_seq=cur_seq, current_label=cur_label or None,
                              last_seq=last_seq, last_outcome=outcome)
    if earlier:     # already normal (unpack_earlier): set as is, not checked again on the hot path
        object.__setattr__(executor, "earlier", ExecutorStatus.unpack_earlier(earlier))
    _check_seq("feedback.seq", seq)
    _check_finite("feedback.stamp", stamp)
    return _trusted(Feedback, seq=seq, stamp=stamp, objects=tuple(objects), tools=tuple(tools), executor=executor)


_N_CATEGORIES = len(CATEGORIES)
_N_SHAPES = len(SHAPES)
_YAW_LIMIT = 4 * math.pi


def _trusted(cls: type, **fields):
    """An instance of the frozen dataclass ``cls`` whose fields the caller has already validated
    with the same conditions as its ``__post_init__`` (the decoder's hot path; no second check)."""
    obj = object.__new__(cls)
    obj.__dict__.update(fields)
    return obj


_TYPE_OF = {Surgeme: MessageType.SURGEME, Reset: MessageType.RESET, Ack: MessageType.ACK,
            Heartbeat: MessageType.HEARTBEAT, Feedback: MessageType.FEEDBACK}
