"""Our dataset format, defined once for every layer: its layout, label codes and depth encoding,
the check every reading command runs before it reads (:func:`dataset_problem`), and the
reader (:func:`open_dataset`). ``synthetic`` writes with these definitions; ``vision``,
``evaluation`` and the CLI read through them (never importing ``synthetic``).

Layout (``NNNNNN`` is the global frame index, :func:`frame_name`)::

    images/<split>/NNNNNN.png        RGB, 8-bit
    depth/<split>/NNNNNN.png         sensor depth, uint16 millimetres, 0 = no reading
    depth_clean/<split>/NNNNNN.png   noise-free depth (liquid surface included), uint16 mm
    masks/<split>/NNNNNN.png         uint16 visible instance ids (0 none, SHAFT_ID tool shaft,
                                     CLOT_ID clot, LIQUID_ID liquid)
    labels/<split>/NNNNNN.txt        YOLO: class cx cy w h (normalised), visible boxes
    poses/<split>/NNNNNN.json        camera K, T_world_cam, every object's pose and fractions
    annotations/<split>.json         COCO instances, RLE masks (visible and amodal)
    mot/<sequence>/gt/gt.txt         MOTChallenge ground truth (sequence mode), seqinfo.ini
    camera.json  data.yaml  meta.json  [preview.png]

``asap generate`` writes ``meta.json`` last, with ``"format": FORMAT_NAME`` and ``"complete":
true``, and only then gives the folder its final name; a folder without such a meta.json is
not a dataset (a user's folder, or the leftovers of an interrupted run), and reading it would
give numbers that look real but are not.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from common.files import read_json

FORMAT_NAME = "asap-peg-dataset"
FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")
LIQUID_ID, CLOT_ID, SHAFT_ID = 65535, 65534, 65533     # codes in masks/ beside the instance ids
DEPTH_PNG_PER_M = 1000.0                               # depth PNGs count millimetres


class DatasetError(ValueError):
    """A folder is not a complete dataset of ours, lacks a split, or a file of it is unreadable."""


def frame_name(index: int) -> str:
    """The file stem of global frame ``index``: ``000042``."""
    return f"{index:06d}"


def depth_to_png16(depth: np.ndarray) -> np.ndarray:
    """float32 metres (H, W) to uint16 millimetres, 0 stays 0 (invalid); clipped at 65.5 m."""
    return np.clip(np.round(depth * DEPTH_PNG_PER_M), 0, 65535).astype(np.uint16)


def png16_to_depth(png: np.ndarray) -> np.ndarray:
    """uint16 millimetres (H, W) to float32 metres (0 = no reading)."""
    return png.astype(np.float32) / DEPTH_PNG_PER_M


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


def open_dataset(path: str | Path, *, split: str | None = None) -> "Dataset":
    """The dataset at ``path`` (with a ``split``, if given); :class:`DatasetError` with
    :func:`dataset_problem`'s message if it is not one."""
    problem = dataset_problem(path, split=split)
    if problem is not None:
        raise DatasetError(problem)
    return Dataset(Path(path))


@dataclass(frozen=True)
class Frame:
    """One frame of a split. Pixel data is read on demand (nothing is cached).

    Attributes:
        image_id: its COCO id (global frame index + 1).
        name: the file stem (``000042``).
        sequence, frame_in_sequence: its sequence and 0-based place in it (None outside
            sequence mode).
        turbulence: the blood's turbulence level in [0, 1].
    """

    root: Path
    split: str
    image_id: int
    name: str
    width: int
    height: int
    sequence: int | None
    frame_in_sequence: int | None
    turbulence: float
    image_file: str                 # relative to root, as the COCO file names it

    @property
    def image_path(self) -> Path:
        return self.root / self.image_file

    @property
    def pose_path(self) -> Path:
        return self._path("poses", ".json")

    def _path(self, layer: str, suffix: str = ".png") -> Path:
        return self.root / layer / self.split / f"{self.name}{suffix}"

    def rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB; :class:`~common.images.ImageError` if missing or corrupt."""
        from common.images import read_rgb

        return read_rgb(self.image_path)

    def _png16(self, layer: str) -> np.ndarray:
        import cv2

        path = self._path(layer)
        im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if im is None:
            raise DatasetError(f"cannot read {path}")
        return im

    def depth(self, *, clean: bool = False) -> np.ndarray:
        """(H, W) float32 metres, 0 = no reading; ``clean``: the noise-free depth."""
        return png16_to_depth(self._png16("depth_clean" if clean else "depth"))

    def instance_ids(self) -> np.ndarray:
        """(H, W) uint16 visible instance ids (0 none; SHAFT_ID, CLOT_ID, LIQUID_ID)."""
        return self._png16("masks")

    def poses(self) -> dict:
        """The frame's ``poses/<split>/NNNNNN.json`` (camera, T_world_cam, objects)."""
        path = self.pose_path
        try:
            return read_json(path)
        except (OSError, ValueError) as exc:
            raise DatasetError(f"bad pose file {path}: {exc}") from exc


class Dataset:
    """A complete dataset folder (open it with :func:`open_dataset`).

    Attributes:
        root: the folder.
        meta: ``meta.json`` (seed, config, versions, turbulence range, sequences, ...).
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.meta: dict = read_json(self.root / "meta.json")
        self._coco: dict[str, dict] = {}

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, splits={self.splits})"

    @cached_property
    def splits(self) -> tuple[str, ...]:
        """The splits with annotations, in train/val/test order."""
        return tuple(s for s in SPLITS if self.annotations_path(s).is_file())

    @property
    def camera(self) -> dict:
        """``camera.json`` (the generator's nominal camera; per-frame cameras are in :meth:`Frame.poses`)."""
        return read_json(self.root / "camera.json")

    def annotations_path(self, split: str) -> Path:
        return self.root / "annotations" / f"{split}.json"

    def coco(self, split: str) -> dict:
        """The split's COCO instances dict (read once)."""
        if split not in self._coco:
            path = self.annotations_path(split)
            if not path.is_file():
                raise DatasetError(f"dataset {self.root} has no {split!r} split (it has {', '.join(self.splits) or 'none'})")
            try:
                self._coco[split] = read_json(path)
            except (OSError, ValueError) as exc:
                raise DatasetError(f"{exc}: the dataset is damaged") from exc
        return self._coco[split]

    def frames(self, split: str) -> list[Frame]:
        """The split's frames in the order of its COCO file (frame index order)."""
        return [Frame(root=self.root, split=split, image_id=int(im["id"]), name=Path(im["file_name"]).stem,
                      width=int(im["width"]), height=int(im["height"]), sequence=im.get("sequence"),
                      frame_in_sequence=im.get("frame_in_sequence"), turbulence=float(im.get("turbulence", 0.0)),
                      image_file=im["file_name"])
                for im in self.coco(split)["images"]]

    def sequences(self, split: str) -> dict[int, list[Frame]]:
        """The split's frames by sequence (0 for frames outside sequence mode), each in frame order."""
        out: dict[int, list[Frame]] = {}
        key = lambda f: (f.sequence or 0, f.frame_in_sequence or 0, f.image_id)  # noqa: E731
        for f in sorted(self.frames(split), key=key):
            out.setdefault(f.sequence or 0, []).append(f)
        return out

    def annotations_by_image(self, split: str) -> dict[int, list[dict]]:
        """COCO annotations of the split keyed by image id, in file order."""
        by: dict[int, list[dict]] = {}
        for a in self.coco(split)["annotations"]:
            by.setdefault(a["image_id"], []).append(a)
        return by

    def mot_gt_path(self, sequence: int) -> Path:
        """MOTChallenge ``gt.txt`` of ``sequence``."""
        return self.root / "mot" / f"seq{sequence:04d}" / "gt" / "gt.txt"
