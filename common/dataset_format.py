"""What makes a folder one of our datasets: its format name and version, and the check every
reading command runs before it reads (``dataset_problem``).

``asap generate`` writes ``meta.json`` last, with ``"format": FORMAT_NAME`` and ``"complete":
true``, and only then gives the folder its final name; a folder without such a meta.json is
not a dataset (a user's folder, or the leftovers of an interrupted run), and reading it would
give numbers that look real but are not. Vision and evaluation may import this module (never
``synthetic``)."""

from __future__ import annotations

from pathlib import Path

from common.files import read_json

FORMAT_NAME = "asap-peg-dataset"
FORMAT_VERSION = 1


def dataset_problem(path: str | Path, *, split: str | None = None) -> str | None:
    """Why ``path`` is not a complete dataset of ours (with annotations for ``split``, if
    given), or None if it is."""
    path = Path(path)
    if not path.exists():
        return f"dataset folder {path} does not exist"
    if not path.is_dir():
        return f"{path} is a file, not a dataset folder"
    meta_path = path / "meta.json"
    try:
        meta = read_json(meta_path)
    except FileNotFoundError:
        return f"{path} is not a dataset (no meta.json): pass a folder written by `asap generate peg`"
    except (OSError, ValueError) as exc:
        return f"{exc}: the dataset is damaged"
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        return f"{path} is not a dataset of ours ({meta_path.name} does not say format {FORMAT_NAME!r})"
    if not meta.get("complete"):
        return f"dataset {path} is incomplete (meta.json has no complete: true): generate it again"
    if split is not None and not (path / "annotations" / f"{split}.json").is_file():
        have = sorted(p.stem for p in (path / "annotations").glob("*.json"))
        return f"dataset {path} has no {split!r} split (it has {', '.join(have) or 'none'})"
    return None
