"""Command-line pieces the benchmarks share: seed lists and config variants."""

from __future__ import annotations

import dataclasses


def seeds(text: str) -> list[int]:
    """``"A-B"`` (inclusive), ``"A"``, or several of them joined by commas -> the seeds in order."""
    out = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def config_variant(base, text: str):
    """``base`` (a dataclass config) with the ``key=value,...`` of ``text`` (``default``: as it
    is); each value takes the type of the field's current value (bools from 1/0/true/false)."""
    if text == "default":
        return base
    changes = {}
    for item in text.split(","):
        key, _, value = item.partition("=")
        old = getattr(base, key)        # AttributeError names an unknown key
        changes[key] = type(old)(value) if not isinstance(old, bool) else value.lower() in ("1", "true")
    return dataclasses.replace(base, **changes)
