"""The link's pre-shared key: loaded from a file only its owner can read, or from an environment
variable; never printed (its ``repr`` is redacted)."""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path

KEY_BYTES = 32
KEY_ENV = "ASAP_LINK_KEY"


class LinkKeyError(ValueError):
    """The key is missing, malformed or exposed; the message says which (never the key)."""


class LinkKey:
    """A 32-byte pre-shared key. ``repr`` and ``str`` never show it."""

    __slots__ = ("_secret",)

    def __init__(self, secret: bytes) -> None:
        if not isinstance(secret, (bytes, bytearray)) or len(secret) != KEY_BYTES:
            raise LinkKeyError(f"a link key is {KEY_BYTES} bytes")
        self._secret = bytes(secret)

    @property
    def secret(self) -> bytes:
        return self._secret

    @classmethod
    def generate(cls) -> "LinkKey":
        """A fresh random key from the OS's CSPRNG."""
        return cls(secrets.token_bytes(KEY_BYTES))

    def hex(self) -> str:
        """The key as 64 hex digits, for writing to a key file or the environment."""
        return self._secret.hex()

    def __repr__(self) -> str:
        return "LinkKey(<redacted>)"

    __str__ = __repr__


def _parse(text: str, where: str) -> LinkKey:
    text = text.strip()
    try:
        raw = bytes.fromhex(text)
    except ValueError:
        raise LinkKeyError(f"{where}: a link key is {2 * KEY_BYTES} hex digits") from None
    if len(raw) != KEY_BYTES:
        raise LinkKeyError(f"{where}: a link key is {2 * KEY_BYTES} hex digits, got {len(text)} characters")
    return LinkKey(raw)


def load_key(path: str | Path | None = None, *, env: str = KEY_ENV) -> LinkKey:
    """The pre-shared key from ``path`` (hex text), else from the environment variable ``env``.

    Raises:
        LinkKeyError: no key given, a file that group or others may read or write (``chmod 600``
            it), or text that is not 64 hex digits.
    """
    if path is not None:
        path = Path(path)
        try:
            st = path.stat()
        except OSError as exc:
            raise LinkKeyError(f"cannot read link key file {path}: {exc.strerror}") from None
        if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise LinkKeyError(f"link key file {path} is accessible by group or others "
                            f"(mode {stat.filemode(st.st_mode)}): run chmod 600 {path}")
        return _parse(path.read_text(), str(path))
    value = os.environ.get(env)
    if not value:
        raise LinkKeyError(f"no link key: pass --key FILE or set {env} (make one with `asap link keygen`)")
    return _parse(value, f"${env}")


def write_key(path: str | Path, key: LinkKey) -> None:
    """Write ``key`` as hex to a new file created with mode 600 (refuses to overwrite)."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(key.hex() + "\n")
