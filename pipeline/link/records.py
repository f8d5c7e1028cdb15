"""The record layer: framing, the key handshake and authenticated encryption (ChaCha20-Poly1305).

Two kinds of channel, two record formats (all integers little-endian):

**Stream (TCP, commands).** Each record is length-prefixed (u16). A connection starts with a
handshake that gives it keys of its own, derived from the pre-shared key and a random value
from *each* end, so no (key, nonce) pair ever repeats across connections, reconnects or
restarts, and a recorded connection replayed later does not decrypt under the new keys::

    client -> server   CLIENT_HELLO  version u8 | kind u8 | client_random[32] | stream_id u64
    server -> client   SERVER_HELLO  version u8 | kind u8 | server_random[32]
    both ways          SEALED        version u8 | kind u8 | counter u64 | AEAD(tx_time f64 | type u8 | payload)

    keys = HKDF-SHA256(psk, salt = client_random | server_random,
                       info = "asap-link/1 stream" | CLIENT_HELLO | SERVER_HELLO) -> k_c2s | k_s2c

The hellos are bound into the keys, so a tampered hello yields keys under which the first
sealed record fails. ``counter`` (the nonce, with a direction tag) counts the records of a
direction from 0 and must arrive exactly in order; the header is authenticated as associated
data, and ``tx_time`` (the sender's clock at this transmission) inside the ciphertext.

**Datagram (UDP, feedback).** One record per datagram, no handshake (feedback must flow while
the command connection is down)::

    DATAGRAM  version u8 | kind u8 | epoch[16] | counter u64 | AEAD(tx_time f64 | type u8 | payload)
    key = HKDF-SHA256(psk, salt = epoch, info = "asap-link/1 datagram")

The sender draws a fresh random 128-bit ``epoch`` each time it starts, so nonces never repeat
under a key; replays are stopped above this layer (freshness bound on ``tx_time`` and "newer
than the newest accepted", see ``pipeline/link/session.py``).
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from pipeline.link.keys import LinkKey

VERSION = 1
MAX_RECORD = 1200          # bytes: one datagram below a typical 1280-byte IPv6 minimum MTU
RANDOM_BYTES = 32
EPOCH_BYTES = 16
TAG_BYTES = 16


class RecordKind(enum.IntEnum):
    CLIENT_HELLO = 1
    SERVER_HELLO = 2
    SEALED = 3
    DATAGRAM = 4


class Direction(enum.IntEnum):
    """The nonce's direction tag: one key never seals both ways (belt and braces: keys differ too)."""

    CLIENT_TO_SERVER = 1
    SERVER_TO_CLIENT = 2
    DATAGRAM = 3


class RecordError(ValueError):
    """A record was rejected. ``reason`` is one of ``malformed``, ``version``, ``auth``, ``replay``."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


_LEN = struct.Struct("<H")
_CLIENT_HELLO = struct.Struct(f"<BB{RANDOM_BYTES}sQ")
_SERVER_HELLO = struct.Struct(f"<BB{RANDOM_BYTES}s")
_SEALED_HEAD = struct.Struct("<BBQ")
_DATAGRAM_HEAD = struct.Struct(f"<BB{EPOCH_BYTES}sQ")
_INNER = struct.Struct("<dB")
MAX_COUNTER = 2**64 - 1


def frame(record: bytes) -> bytes:
    """``record`` with its u16 length prefix, for a stream."""
    if not 0 < len(record) <= MAX_RECORD:
        raise RecordError("malformed", f"record of {len(record)} bytes (1..{MAX_RECORD})")
    return _LEN.pack(len(record)) + record


class StreamDeframer:
    """Splits a byte stream into records. Holds at most one partial record (<= MAX_RECORD + 2 bytes).

    Raises ``RecordError("malformed")`` on a length of 0 or above :data:`MAX_RECORD`; the stream
    cannot be resynchronised after that, so the caller closes the connection.
    """

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        out = []
        while len(self._buf) >= _LEN.size:
            (n,) = _LEN.unpack_from(self._buf)
            if not 0 < n <= MAX_RECORD:
                self._buf.clear()
                raise RecordError("malformed", f"stream record length {n} (1..{MAX_RECORD})")
            if len(self._buf) < _LEN.size + n:
                break
            out.append(bytes(self._buf[_LEN.size:_LEN.size + n]))
            del self._buf[:_LEN.size + n]
        return out


def record_kind(record: bytes) -> RecordKind:
    """The kind of ``record``, after checking its version byte."""
    if len(record) < 2:
        raise RecordError("malformed", f"record of {len(record)} bytes")
    if record[0] != VERSION:
        raise RecordError("version", f"record version {record[0]}, this end speaks {VERSION}")
    try:
        return RecordKind(record[1])
    except ValueError:
        raise RecordError("malformed", f"unknown record kind {record[1]}") from None


# ---- handshake ------------------------------------------------------------------------------------
def client_hello(client_random: bytes, stream_id: int) -> bytes:
    return _CLIENT_HELLO.pack(VERSION, RecordKind.CLIENT_HELLO, client_random, stream_id)


def parse_client_hello(record: bytes) -> tuple[bytes, int]:
    """(client_random, stream_id) of a CLIENT_HELLO record."""
    if len(record) != _CLIENT_HELLO.size or record_kind(record) is not RecordKind.CLIENT_HELLO:
        raise RecordError("malformed", "expected a client hello")
    _, _, rnd, stream_id = _CLIENT_HELLO.unpack(record)
    return rnd, stream_id


def server_hello(server_random: bytes) -> bytes:
    return _SERVER_HELLO.pack(VERSION, RecordKind.SERVER_HELLO, server_random)


def parse_server_hello(record: bytes) -> bytes:
    if len(record) != _SERVER_HELLO.size or record_kind(record) is not RecordKind.SERVER_HELLO:
        raise RecordError("malformed", "expected a server hello")
    return _SERVER_HELLO.unpack(record)[2]


def _hkdf(key: LinkKey, salt: bytes, info: bytes, length: int) -> bytes:
    return HKDF(algorithm=hashes.SHA256(), length=length, salt=salt, info=info).derive(key.secret)


def stream_keys(key: LinkKey, hello_c: bytes, hello_s: bytes) -> tuple[bytes, bytes]:
    """(client->server key, server->client key) of one connection, from both hellos."""
    salt = parse_client_hello(hello_c)[0] + parse_server_hello(hello_s)
    okm = _hkdf(key, salt, b"asap-link/1 stream" + hello_c + hello_s, 64)
    return okm[:32], okm[32:]


def datagram_key(key: LinkKey, epoch: bytes) -> bytes:
    return _hkdf(key, epoch, b"asap-link/1 datagram", 32)


# ---- sealing --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Opened:
    """A record that authenticated: its counter, the sender's transmission time, type and payload."""

    counter: int
    tx_time: float
    kind: int
    payload: bytes
    epoch: bytes = b""


def _nonce(direction: Direction, counter: int) -> bytes:
    return bytes((direction, 0, 0, 0)) + counter.to_bytes(8, "little")


def _inner(tx_time: float, kind: int, payload: bytes) -> bytes:
    if not math.isfinite(tx_time):
        raise RecordError("malformed", f"transmission time {tx_time!r}")
    return _INNER.pack(tx_time, kind) + payload


def _open_inner(aead: ChaCha20Poly1305, nonce: bytes, body: bytes, aad: bytes) -> tuple[float, int, bytes]:
    try:
        plain = aead.decrypt(nonce, body, aad)
    except InvalidTag:
        raise RecordError("auth", "authentication tag does not match (forged, modified or wrong key)") from None
    if len(plain) < _INNER.size:  # only a peer holding the key could send this: still never trusted
        raise RecordError("malformed", "sealed body shorter than its inner header")
    tx_time, kind = _INNER.unpack_from(plain)
    if not math.isfinite(tx_time):
        raise RecordError("malformed", "non-finite transmission time")
    return tx_time, kind, plain[_INNER.size:]


def _seal(aead: ChaCha20Poly1305, direction: Direction, counter: int, head: bytes, tx_time: float, kind: int,
          payload: bytes, what: str) -> bytes:
    """``head`` + the sealed inner record under nonce (direction, counter), within MAX_RECORD."""
    body = aead.encrypt(_nonce(direction, counter), _inner(tx_time, kind, payload), head)
    if len(head) + len(body) > MAX_RECORD:
        raise RecordError("malformed", f"{what} of {len(head) + len(body)} bytes > {MAX_RECORD}")
    return head + body


class StreamSealer:
    """Seals the records of one direction of one connection; the counter starts at 0."""

    def __init__(self, key: bytes, direction: Direction) -> None:
        self._aead = ChaCha20Poly1305(key)
        self._direction = direction
        self.counter = 0

    def seal(self, tx_time: float, kind: int, payload: bytes) -> bytes:
        if self.counter > MAX_COUNTER:
            raise RecordError("replay", "stream counter exhausted: reconnect")
        head = _SEALED_HEAD.pack(VERSION, RecordKind.SEALED, self.counter)
        self.counter += 1      # consumed even if the record is refused: a nonce is never reused
        return _seal(self._aead, self._direction, self.counter - 1, head, tx_time, kind, payload, "sealed record")


class StreamOpener:
    """Opens the records of one direction of one connection, in order: counter 0, 1, 2, ..."""

    def __init__(self, key: bytes, direction: Direction) -> None:
        self._aead = ChaCha20Poly1305(key)
        self._direction = direction
        self.expected = 0

    def open(self, record: bytes) -> Opened:
        if record_kind(record) is not RecordKind.SEALED or len(record) < _SEALED_HEAD.size + TAG_BYTES:
            raise RecordError("malformed", "expected a sealed record")
        _, _, counter = _SEALED_HEAD.unpack_from(record)
        if counter != self.expected:
            raise RecordError("replay", f"record counter {counter}, expected {self.expected}")
        tx_time, kind, payload = _open_inner(self._aead, _nonce(self._direction, counter),
                                             record[_SEALED_HEAD.size:], record[:_SEALED_HEAD.size])
        self.expected += 1
        return Opened(counter=counter, tx_time=tx_time, kind=kind, payload=payload)


class DatagramSealer:
    """Seals datagrams under a fresh epoch (pass a random 16-byte ``epoch`` per sender start)."""

    def __init__(self, key: LinkKey, epoch: bytes) -> None:
        if len(epoch) != EPOCH_BYTES:
            raise ValueError(f"epoch must be {EPOCH_BYTES} bytes")
        self.epoch = bytes(epoch)
        self._aead = ChaCha20Poly1305(datagram_key(key, self.epoch))
        self.counter = 0

    #: the largest payload a datagram carries within MAX_RECORD (head, inner header and tag around it)
    MAX_PAYLOAD = MAX_RECORD - _DATAGRAM_HEAD.size - _INNER.size - TAG_BYTES

    def seal(self, tx_time: float, kind: int, payload: bytes) -> bytes:
        head = _DATAGRAM_HEAD.pack(VERSION, RecordKind.DATAGRAM, self.epoch, self.counter)
        self.counter += 1      # consumed even if the datagram is refused: a nonce is never reused
        return _seal(self._aead, Direction.DATAGRAM, self.counter - 1, head, tx_time, kind, payload, "datagram")


class DatagramOpener:
    """Opens datagrams of any epoch (keys of the last few epochs are cached)."""

    CACHE = 4

    def __init__(self, key: LinkKey) -> None:
        self._key = key
        self._aeads: dict[bytes, ChaCha20Poly1305] = {}

    def open(self, datagram: bytes) -> Opened:
        if len(datagram) > MAX_RECORD:
            raise RecordError("malformed", f"datagram of {len(datagram)} bytes > {MAX_RECORD}")
        if record_kind(datagram) is not RecordKind.DATAGRAM or len(datagram) < _DATAGRAM_HEAD.size + TAG_BYTES:
            raise RecordError("malformed", "expected a datagram record")
        _, _, epoch, counter = _DATAGRAM_HEAD.unpack_from(datagram)
        aead = self._aeads.get(epoch)
        if aead is None:
            aead = ChaCha20Poly1305(datagram_key(self._key, epoch))
        head = datagram[:_DATAGRAM_HEAD.size]
        tx_time, kind, payload = _open_inner(aead, _nonce(Direction.DATAGRAM, counter), datagram[len(head):], head)
        if epoch not in self._aeads:  # cache only keys that authenticated something: forged epochs cost one HKDF
            if len(self._aeads) >= self.CACHE:
                self._aeads.pop(next(iter(self._aeads)))
            self._aeads[epoch] = aead
        return Opened(counter=counter, tx_time=tx_time, kind=kind, payload=payload, epoch=epoch)
