"""Second-stage box refinement for the pole class: a small CNN that looks at the image around a
detector box, at the image's full resolution, and regresses the object's visible box.

Why: the full stack's pole false positives are mostly boxes on real poles that miss IoU 0.5
(``loose``, IoU 0.3-0.5, and ``partial``), on poles 6-10 px wide with a peg on them or a tool's
jaws at them, where a 2 px offset halves the IoU. The detector predicts those boxes from stride-8
maps of a 608 px letterbox; this stage sees each box's neighbourhood resampled so that the box
spans ~half of a 48 px crop, the same idea as the second stage of a two-stage detector
(Faster R-CNN's box head, Cascade R-CNN's refinement), on pixels instead of pooled features.

Crop geometry (:func:`crop_windows`): a square window centred on the box, of side
``context * max(w, h)`` but at least ``min_side`` px, resampled to ``size`` x ``size``; a fourth
input channel marks the input box. The network predicts a correction of the input box in the
window's normalised coordinates [0, 1] (the input box plus 0.1 x its output; the output layer
starts at zero).

Verification (weights trained with it, meta ``verify``: true): the same network also gives a
logit that the box lies on an annotated pole (IoU >= 0.25 with one, the boxes it can move onto
the pole); :meth:`BoxRefiner.refine` multiplies each pole's score by its probability, so the
score filter and the tracker's presence evidence see the second stage's opinion (Cascade R-CNN
rescores its boxes the same way). Why: after refinement most of the pole false positives left
are boxes where no annotated pole is: a pole guessed inside a peg's hole where blood or the peg
hides it, a tool's jaws read as a pole (README, "Pole box verification").

Tool tips (meta ``class`` 2, ``rescore`` "replace"): the detector scores a grasper's jaws at a
ring next to nothing (median ~0.1, down to 0.001) although it often has a box on them, so
multiplying its score cannot lift them. The tool refiner reads the detector's score as one more
input, looks at the ``max_candidates`` best tool boxes down to ``candidate_conf``, moves each
onto the tip and gives the probability that it is one as the box's new score (the second stage
of a two-stage detector scores its proposals afresh); NMS then drops the refined boxes that
landed on the same tip (README, "Tool tip second stage").
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.files import atomic_write_bytes, first_line
from vision.detections import Detections

#: class ids a refiner is trained for and applied to
POLE, TOOL = 1, 2
CLASS_NAMES = {POLE: "pole", TOOL: "tool"}
REFINER_FILES = {POLE: "pole_refiner.pt", TOOL: "tool_refiner.pt"}
REFINER_FILE = REFINER_FILES[POLE]
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_REFINER = WEIGHTS_DIR / REFINER_FILE
DEFAULT_TOOL_REFINER = WEIGHTS_DIR / REFINER_FILES[TOOL]
RESCORE_MODES = ("multiply", "replace")
TRAIN_HINT = ("train it with `asap train refiner --data DATASET --out RUN --install` "
              "(results/pole_refiner_s53/run.sh has the shipped one's commands)")


def score_feature(scores: np.ndarray) -> np.ndarray:
    """float32 (N, 1): the detector's scores (N,) in (0, 1] as the network's score input, their
    log-odds over 4 (scores clipped to [1e-4, 1 - 1e-4]; ~[-2.3, 2.3])."""
    s = np.clip(np.asarray(scores, np.float64).reshape(-1), 1e-4, 1 - 1e-4)
    return (np.log(s / (1 - s)) / 4).astype(np.float32)[:, None]


def best_rows(dets: Detections, cls: int, k: int = 0) -> np.ndarray:
    """int (M,): the rows of ``dets`` of class ``cls``, best score first, at most ``k`` of them
    (0: all); the candidates a score-reading refiner looks at, in training and at run time."""
    rows = np.flatnonzero(dets.classes == cls)
    rows = rows[np.argsort(-dets.scores[rows], kind="stable")]
    return rows[:k] if k else rows


@dataclass(frozen=True)
class CropSpec:
    """Where a box's crop lies. size: crop side (px of the network input); context: window side
    as a multiple of the box's larger side; min_side: smallest window side (image px)."""

    size: int = 48
    context: float = 2.5
    min_side: float = 32.0


def crop_windows(boxes: np.ndarray, spec: CropSpec) -> np.ndarray:
    """float64 (N, 4) square windows x0, y0, x1, y1 (image px) around ``boxes`` (N, 4) xyxy."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2
    side = np.maximum(spec.context * np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]), spec.min_side)
    half = side[:, None] / 2
    return np.hstack([centre - half, centre + half])


def crops(rgb: np.ndarray, boxes: np.ndarray, spec: CropSpec) -> tuple[np.ndarray, np.ndarray]:
    """(uint8 (N, 4, S, S) crops: RGB and a 255/0 channel marking the box, float64 (N, 4)
    windows). Pixels outside the image are black (cv2.BORDER_CONSTANT)."""
    import cv2

    windows = crop_windows(boxes, spec)
    s = spec.size
    out = np.zeros((len(windows), 4, s, s), np.uint8)
    for k, (w, b) in enumerate(zip(windows, np.asarray(boxes, np.float64).reshape(-1, 4))):
        scale = s / (w[2] - w[0])
        m = np.array([[scale, 0, -w[0] * scale], [0, scale, -w[1] * scale]])
        out[k, :3] = cv2.warpAffine(rgb, m, (s, s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT).transpose(2, 0, 1)
        x0, y0, x1, y1 = np.clip(np.round((b - np.tile(w[:2], 2)) * scale), 0, s).astype(int)
        out[k, 3, y0:max(y1, y0 + 1), x0:max(x1, x0 + 1)] = 255
    return out, windows


def to_window(boxes: np.ndarray, windows: np.ndarray) -> np.ndarray:
    """float64 (N, 4): image boxes in their windows' normalised coordinates."""
    side = (windows[:, 2] - windows[:, 0])[:, None]
    return (np.asarray(boxes, np.float64) - np.tile(windows[:, :2], 2)) / side


def from_window(norm: np.ndarray, windows: np.ndarray) -> np.ndarray:
    """float64 (N, 4): :func:`to_window`'s inverse."""
    side = (windows[:, 2] - windows[:, 0])[:, None]
    return np.asarray(norm, np.float64) * side + np.tile(windows[:, :2], 2)


def build_network(size: int = 48, verify: bool = False, score_input: bool = False):
    """The refiner, a torch module: (float32 (N, 4, ``size``, ``size``) crops in [0, 1], float32
    (N, 4) input boxes in window coordinates[, float32 (N, 1) :func:`score_feature` of the
    detector's scores, with ``score_input``]) -> (float32 (N, 4) refined boxes, the same units;
    float32 (N,) logits that the box lies on an object of its class, or None without ``verify``)."""
    return _refiner_class()(size, verify, score_input)


def _refiner_class():
    import torch.nn as nn   # here, not at the top: importing vision.box_refiner needs no torch

    class Refiner(nn.Module):
        """A correction of the input box, not a box from scratch (the deltas of Faster R-CNN's
        box head): the last layer starts at zero, so the untrained network returns the
        detector's box, and training only has to learn where it is wrong."""

        def __init__(self, size: int, verify: bool, score_input: bool):
            super().__init__()
            self.score_input = score_input

            def block(cin, cout, stride):
                return [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]

            # no global pooling: a box's coordinates are where things are, so the head reads
            # the final (size / 8)^2 map whole
            self.features = nn.Sequential(*block(4, 24, 1), *block(24, 32, 2), *block(32, 48, 1), *block(48, 64, 2),
                                          *block(64, 64, 1), *block(64, 64, 2), nn.Flatten())
            self.head = nn.Sequential(nn.Linear(64 * (size // 8) ** 2 + 4 + score_input, 128), nn.ReLU(inplace=True), nn.Linear(128, 4))
            nn.init.zeros_(self.head[-1].weight)
            nn.init.zeros_(self.head[-1].bias)
            # reads the head's hidden layer: the features that place the box also judge it
            self.verify = nn.Linear(128, 1) if verify else None

        def forward(self, x, boxes, scores=None):
            import torch

            inputs = [self.features(x), boxes] + ([scores] if self.score_input else [])
            hidden = self.head[:2](torch.cat(inputs, dim=1))
            logits = None if self.verify is None else self.verify(hidden)[:, 0]
            return boxes + 0.1 * self.head[2](hidden), logits

    return Refiner


class BoxRefiner:
    """Refines the boxes of one class (:attr:`cls`, the pole unless its weights say otherwise) in
    a frame's detections (:meth:`refine`), and rescores them when its weights verify
    (:attr:`verifies`); other classes pass.

    Attributes from the weights' meta: ``cls``; ``rescore``: "multiply" (the score times the
    probability) or "replace" (the probability is the score; the network reads the detector's
    score); ``candidate_conf``: with "replace", the raw detector's score floor for this class
    (:class:`vision.detector.Detector` runs its network that low); ``max_candidates``: with
    "replace", at most this many of the class's best boxes a frame are looked at, the rest dropped;
    ``nms_iou``: with "replace", its own NMS threshold on the refined boxes (None: the detector's)."""

    def __init__(self, weights: str | Path | None = None):
        import torch

        from vision.detector import WeightsError

        path = Path(weights) if weights is not None else DEFAULT_REFINER
        if not path.is_file():
            raise WeightsError(f"no box refiner weights at {path}; {TRAIN_HINT}")
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)   # tensors and plain meta only
            self.meta = blob["meta"]
            self.spec = CropSpec(**self.meta["crop"])
            self.verifies = bool(self.meta.get("verify", False))
            self.cls = int(self.meta.get("class", POLE))
            self.rescore = self.meta.get("rescore", "multiply")
            if self.rescore not in RESCORE_MODES or (self.rescore == "replace" and not self.verifies):
                raise ValueError(f"rescore {self.rescore!r} (verify {self.verifies}) is not one of "
                                 f"{', '.join(RESCORE_MODES)} with verification")
            self.candidate_conf = float(self.meta.get("candidate_conf", 0.0))
            self.max_candidates = int(self.meta.get("max_candidates", 0))
            self.nms_iou = self.meta.get("nms_iou")
            self.net = build_network(self.spec.size, self.verifies, self.reads_scores)
            self.net.load_state_dict(blob["state"])
        except Exception as exc:        # a damaged or foreign file: say which and why
            raise WeightsError(f"{path} is not box refiner weights ({type(exc).__name__}: {first_line(exc)}); "
                               f"{TRAIN_HINT}") from exc
        self.net.eval()
        self.weights = path

    @property
    def reads_scores(self) -> bool:
        """Whether the network takes the detector's scores (``rescore`` "replace")."""
        return self.rescore == "replace"

    def predict(self, rgb: np.ndarray, boxes: np.ndarray, scores: np.ndarray | None = None) -> np.ndarray:
        """float64 (N, 4) refined boxes (image px, inside the image as the detector's are, at least
        1 px wide and tall) for ``boxes`` (N, 4) xyxy in ``rgb`` (uint8 (H, W, 3)); ``scores``
        (N,): the detector's, needed when :attr:`reads_scores`."""
        return self.assess(rgb, boxes, scores)[0]

    def assess(self, rgb: np.ndarray, boxes: np.ndarray,
               scores: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """(:meth:`predict`'s boxes, float64 (N,) probabilities in [0, 1] that each box lies on an
        object of :attr:`cls`, or None when the weights do not verify)."""
        import torch

        if len(boxes) == 0:
            return np.zeros((0, 4)), (np.zeros(0) if self.verifies else None)
        if self.reads_scores and (scores is None or len(scores) != len(boxes)):
            raise ValueError(f"this refiner reads the detector's scores: {len(boxes)} boxes need as many scores")
        x, windows = crops(rgb, boxes, self.spec)
        with torch.inference_mode():
            inputs = torch.from_numpy(to_window(boxes, windows)).float()
            extra = (torch.from_numpy(score_feature(scores)),) if self.reads_scores else ()
            norm, logits = self.net(torch.from_numpy(x).float().div_(255.0), inputs, *extra)
        h, w = rgb.shape[:2]
        out = np.clip(from_window(norm.double().numpy(), windows), 0.0, [w, h, w, h])
        out[:, :2] = np.minimum(out[:, :2], out[:, 2:] - 1.0)
        return out, (None if logits is None else torch.sigmoid(logits).double().numpy())

    def refine(self, rgb: np.ndarray, dets: Detections, *, nms_iou: float = 0.6) -> Detections:
        """``dets`` with each box of :attr:`cls` replaced by the refined one and, when the weights
        verify, its score multiplied by (``rescore`` "multiply") or replaced with ("replace") the
        probability that it lies on such an object; other classes kept. "replace" looks at the
        class's ``max_candidates`` best boxes only (the others are dropped) and then keeps, of
        refined boxes overlapping by IoU > ``nms_iou`` (or the weights' own :attr:`nms_iou`), the one
        with the highest new score."""
        rows = np.flatnonzero(dets.classes == self.cls)
        if not len(rows):
            return dets
        if self.reads_scores and self.max_candidates and len(rows) > self.max_candidates:
            dets = dets.select(self._others_and(dets, best_rows(dets, self.cls, self.max_candidates)))
            rows = np.flatnonzero(dets.classes == self.cls)
        boxes, scores = dets.boxes.copy(), dets.scores.copy()
        refined, p = self.assess(rgb, dets.boxes[rows], dets.scores[rows])
        boxes[rows] = refined.astype(boxes.dtype)
        if p is not None:
            scores[rows] = (p if self.reads_scores else scores[rows] * p).astype(scores.dtype)
        out = Detections(boxes, scores, dets.classes, dets.masks)
        if not self.reads_scores:
            return out
        import torch
        from torchvision.ops import nms

        iou = nms_iou if self.nms_iou is None else float(self.nms_iou)
        kept = rows[nms(torch.from_numpy(refined).float(), torch.from_numpy(p).float(), iou).numpy()]
        return out.select(self._others_and(out, kept))

    def _others_and(self, dets: Detections, rows: np.ndarray) -> np.ndarray:
        """bool (N,): the rows of ``dets`` not of :attr:`cls`, and ``rows`` (indices)."""
        keep = dets.classes != self.cls
        keep[rows] = True
        return keep


def save_refiner(net, meta: dict, path: str | Path) -> None:
    """Write the network's state and ``meta`` (crop spec, training command, seed) atomically."""
    import io

    import torch

    buf = io.BytesIO()
    torch.save({"state": net.state_dict(), "meta": meta}, buf)
    atomic_write_bytes(Path(path), buf.getvalue())
