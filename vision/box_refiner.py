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
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.files import atomic_write_bytes, first_line
from vision.detections import Detections

#: class id the refiner is trained for and applied to (the pole)
POLE = 1
REFINER_FILE = "pole_refiner.pt"
DEFAULT_REFINER = Path(__file__).resolve().parent / "weights" / REFINER_FILE
TRAIN_HINT = ("train it with `asap train refiner --data DATASET --out RUN --install` "
              "(results/pole_refiner_s53/run.sh has the shipped one's commands)")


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


def build_network(size: int = 48, verify: bool = False):
    """The refiner, a torch module: (float32 (N, 4, ``size``, ``size``) crops in [0, 1], float32
    (N, 4) input boxes in window coordinates) -> (float32 (N, 4) refined boxes, the same units;
    float32 (N,) logits that the box lies on a pole, or None without ``verify``)."""
    return _refiner_class()(size, verify)


def _refiner_class():
    import torch.nn as nn   # here, not at the top: importing vision.box_refiner needs no torch

    class Refiner(nn.Module):
        """A correction of the input box, not a box from scratch (the deltas of Faster R-CNN's
        box head): the last layer starts at zero, so the untrained network returns the
        detector's box, and training only has to learn where it is wrong."""

        def __init__(self, size: int, verify: bool):
            super().__init__()

            def block(cin, cout, stride):
                return [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]

            # no global pooling: a box's coordinates are where things are, so the head reads
            # the final (size / 8)^2 map whole
            self.features = nn.Sequential(*block(4, 24, 1), *block(24, 32, 2), *block(32, 48, 1), *block(48, 64, 2),
                                          *block(64, 64, 1), *block(64, 64, 2), nn.Flatten())
            self.head = nn.Sequential(nn.Linear(64 * (size // 8) ** 2 + 4, 128), nn.ReLU(inplace=True), nn.Linear(128, 4))
            nn.init.zeros_(self.head[-1].weight)
            nn.init.zeros_(self.head[-1].bias)
            # reads the head's hidden layer: the features that place the box also judge it
            self.verify = nn.Linear(128, 1) if verify else None

        def forward(self, x, boxes):
            import torch

            hidden = self.head[:2](torch.cat([self.features(x), boxes], dim=1))
            logits = None if self.verify is None else self.verify(hidden)[:, 0]
            return boxes + 0.1 * self.head[2](hidden), logits

    return Refiner


class BoxRefiner:
    """Refines the pole boxes of a frame's detections (:meth:`refine`), and rescores them when
    its weights verify (:attr:`verifies`); other classes pass."""

    def __init__(self, weights: str | Path | None = None):
        import torch

        from vision.detector import WeightsError

        path = Path(weights) if weights is not None else DEFAULT_REFINER
        if not path.is_file():
            raise WeightsError(f"no pole refiner weights at {path}; {TRAIN_HINT}")
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)   # tensors and plain meta only
            self.meta = blob["meta"]
            self.spec = CropSpec(**self.meta["crop"])
            self.verifies = bool(self.meta.get("verify", False))
            self.net = build_network(self.spec.size, self.verifies)
            self.net.load_state_dict(blob["state"])
        except Exception as exc:        # a damaged or foreign file: say which and why
            raise WeightsError(f"{path} is not pole refiner weights ({type(exc).__name__}: {first_line(exc)}); "
                               f"{TRAIN_HINT}") from exc
        self.net.eval()
        self.weights = path

    def predict(self, rgb: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """float64 (N, 4) refined boxes (image px, inside the image as the detector's are, at least
        1 px wide and tall) for ``boxes`` (N, 4) xyxy in ``rgb`` (uint8 (H, W, 3))."""
        return self.assess(rgb, boxes)[0]

    def assess(self, rgb: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(:meth:`predict`'s boxes, float64 (N,) probabilities in [0, 1] that each box lies on a
        pole, or None when the weights do not verify)."""
        import torch

        if len(boxes) == 0:
            return np.zeros((0, 4)), (np.zeros(0) if self.verifies else None)
        x, windows = crops(rgb, boxes, self.spec)
        with torch.inference_mode():
            inputs = torch.from_numpy(to_window(boxes, windows)).float()
            norm, logits = self.net(torch.from_numpy(x).float().div_(255.0), inputs)
        h, w = rgb.shape[:2]
        out = np.clip(from_window(norm.double().numpy(), windows), 0.0, [w, h, w, h])
        out[:, :2] = np.minimum(out[:, :2], out[:, 2:] - 1.0)
        return out, (None if logits is None else torch.sigmoid(logits).double().numpy())

    def refine(self, rgb: np.ndarray, dets: Detections) -> Detections:
        """``dets`` with each pole's box replaced by the refined one and, when the weights verify,
        its score multiplied by the probability that it lies on a pole (classes kept)."""
        poles = np.flatnonzero(dets.classes == POLE)
        if not len(poles):
            return dets
        boxes, scores = dets.boxes.copy(), dets.scores
        refined, on_pole = self.assess(rgb, dets.boxes[poles])
        boxes[poles] = refined.astype(np.float32)
        if on_pole is not None:
            scores = scores.copy()
            scores[poles] = (scores[poles] * on_pole).astype(scores.dtype)
        return Detections(boxes, scores, dets.classes, dets.masks)


def save_refiner(net, meta: dict, path: str | Path) -> None:
    """Write the network's state and ``meta`` (crop spec, training command, seed) atomically."""
    import io

    import torch

    buf = io.BytesIO()
    torch.save({"state": net.state_dict(), "meta": meta}, buf)
    atomic_write_bytes(Path(path), buf.getvalue())
