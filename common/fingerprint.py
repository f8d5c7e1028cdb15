"""A fingerprint of the code and weights a run's results depend on.

A sweep resumed on other code would mix trials of two systems in one table, so a resumable run
records this fingerprint when it starts and a resume compares it. It hashes file contents, not
a git commit: it works in a clean clone, an installed copy or a working tree with edits alike,
and a change to the docs, tests or evaluation code (which a resume recomputes anyway) leaves it
alone.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# what runs inside a trial: the world, the robot and its vision, the link, the operator
PACKAGES = ("calibration", "common", "pipeline", "synthetic", "tracking", "vision")
SUFFIXES = (".py", ".yaml", ".json", ".pt", ".xml")


def code_fingerprint(root: Path = ROOT, packages: tuple[str, ...] = PACKAGES) -> str:
    """SHA-256 (first 16 hex digits) over the relative path and bytes of every source, config
    and weights file (``SUFFIXES``) under ``packages`` of ``root``, in sorted path order."""
    h = hashlib.sha256()
    files = sorted(p for pkg in packages for p in (root / pkg).rglob("*")
                   if p.is_file() and p.suffix in SUFFIXES and "__pycache__" not in p.parts)
    for p in files:
        rel = p.relative_to(root).as_posix().encode()
        h.update(len(rel).to_bytes(4, "little") + rel)
        data = p.read_bytes()
        h.update(len(data).to_bytes(8, "little") + data)
    return h.hexdigest()[:16]
