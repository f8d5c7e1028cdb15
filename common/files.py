"""Atomic file writes: a reader never sees a half-written file under its final name."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# read once: os.umask can only be read by setting it, which is not safe to do while other
# threads create files
_FILE_MODE = 0o666 & ~_umask()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to a temporary file beside ``path``, then rename it into place.

    The file gets the permissions a plain ``open(path, "w")`` would (0666 less the umask), not
    the temporary file's 0600: a dataset's annotations must be as readable as its images."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def first_line(exc: BaseException) -> str:
    """The first line of ``exc``'s message, or its type's name if it has none (library errors
    such as torch's unpickling ones run to many lines of advice)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class JsonFileError(ValueError):
    """A JSON input file that cannot be parsed; the message names the file and the place."""


def read_json(path: str | Path) -> Any:
    """The parsed content of the JSON file ``path``; :class:`JsonFileError` (a ValueError)
    naming the file, line and column if it is not valid JSON (e.g. truncated)."""
    path = Path(path)
    text = path.read_text()
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise JsonFileError(f"{path} is not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno}"
                            f"{': the file ends early' if exc.pos >= len(text.rstrip()) else ''})") from None


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, inf) replaced by None, which JSON can hold."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def atomic_write_json(path: str | Path, obj: Any, *, indent: int | None = 2) -> None:
    """JSON with sorted keys, so the same object always gives the same bytes."""
    atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=True) + "\n")


def install_file(src: str | Path, dst: str | Path) -> None:
    """Copy ``src`` to ``dst`` through a temporary name, so ``dst`` is never half-written."""
    import shutil

    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.tmp")
    shutil.copyfile(src, tmp)
    os.chmod(tmp, _FILE_MODE)
    os.replace(tmp, dst)


def output_folder_problem(out: str | Path, *, overwrite: bool, marker: str, what: str,
                          is_ours=None) -> str | None:
    """Why ``out`` may not be used as the output folder of a ``what`` (None if it may).

    A command overwrites only what it wrote: an empty or missing folder is fine; a folder
    holding ``marker`` (the file the command writes last) is an earlier ``what``, replaced only
    with ``overwrite``; anything else is refused, so that ``--out .`` or an unset
    ``--out "$DIR"`` never deletes a user's files. ``is_ours(folder)``, where given, decides
    instead of the marker's presence (a stricter test of the marker's content, or a command
    whose interrupted run leaves its own files but no marker)."""
    text = str(out)
    if not text.strip():
        return "--out is empty (an unset variable?): name an output folder"
    out = Path(out)
    if out.exists() and not out.is_dir():
        return f"--out {out} is a file, not a folder"
    if not out.exists() or not any(out.iterdir()):
        return None
    if out.resolve() == Path.cwd().resolve() or out.resolve() == Path.home().resolve():
        return f"--out {out} is the current or home folder: name a folder of its own"
    if not (is_ours(out) if is_ours is not None else (out / marker).exists()):
        return f"{out} is not empty and is not a {what} (no {marker} of ours): pick another --out"
    if not overwrite:
        return f"{out} holds an earlier {what} ({marker}): pass --overwrite or pick another --out"
    return None


def output_file_problem(path: str | Path | None, flag: str) -> str | None:
    """Why ``path`` cannot take an output file given by ``flag`` (None if it can, or if no
    path was given): it is a folder, or its folder does not exist."""
    if path is None:
        return None
    path = Path(path)
    if not str(path).strip() or path.is_dir():
        return f"{flag} {path} is a folder: name a file"
    if not path.resolve().parent.is_dir():
        return f"{flag} {path}: the folder {path.parent} does not exist"
    return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:          # another user's process: alive
        return True
    return True


def remove_stale_partials(out: str | Path) -> list[Path]:
    """Remove ``.NAME.partial-PID`` / ``.NAME.old-PID`` folders beside ``out`` whose process is
    gone (a run killed with SIGKILL, or a machine that lost power, leaves them); the removed
    paths. A running process's partial folder is left alone."""
    import shutil

    out = Path(out).resolve()
    removed = []
    for kind in ("partial", "old"):
        for p in out.parent.glob(f".{out.name}.{kind}-*"):
            pid = p.name.rsplit("-", 1)[-1]
            if pid.isdigit() and p.is_dir() and not _alive(int(pid)):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
    return removed


def cache_dir(name: str) -> Path:
    """The project's cache folder ``name`` under ``$ASAP_CACHE`` (default ~/.cache/asap-vision):
    what is derived once and kept (ultralytics' settings, the detector's ONNX twins)."""
    base = Path(os.environ.get("ASAP_CACHE", Path.home() / ".cache" / "asap-vision"))
    return base / name
