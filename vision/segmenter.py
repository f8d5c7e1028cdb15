"""Mask R-CNN instance segmentation of pegs, poles and tool tips (torchvision, no downloads).

``build_maskrcnn`` makes the model with ``weights=None``. Backbones:

- ``detector`` (default): the frozen layers of our trained YOLO detector (see
  vision/detector_backbone.py) under a trainable FPN, with RPN/box/mask heads 128 channels
  wide. Mask R-CNN from scratch does not converge on two CPU cores in useful time (MobileNetV3,
  one epoch, 42 min: peg mask AP50 0.19); on the detector's features only the heads learn, and
  they learn fast.
- ``mobilenet_v3`` (MobileNetV3-Large FPN) and ``resnet50`` (ResNet50-FPN), from scratch, for a
  GPU. Batch norm is trainable there (FrozenBatchNorm only makes sense on pretrained
  backbones); anchors start at 16 px because poles are ~16x18 px at 640x480.

``min_size``/``max_size`` are set to the input size, so 640x480 frames are not upscaled to 800.
A frame holds at most ~30 instances, so the proposal and RoI budgets are far below
torchvision's (1000-2000 proposals, 512 sampled RoIs per image): the box head on 1000 proposals
made CPU inference 1.8 s per frame (0.6 s with 200), and 64 sampled RoIs instead of 512 make a
training step of two 640x480 frames 1.7 s instead of 2.6 s on 2 cores (MobileNetV3). Training
on crops was measured too: per object it is slower (a large share of a step's cost is per
image, not per pixel).

The service runs it on demand (``--masks``, pose estimation), not on every frame: the detector
is the per-frame model; ``masks_for_boxes`` gives each detector box the mask of its best-IoU
Mask R-CNN instance.
"""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.files import first_line, install_file
from common.rle import encode_rle
from common.boxes import iou_matrix, xywh_to_xyxy
from vision.detector import CLASS_NAMES, WEIGHTS_DIR, WeightsError, provenance
from vision.detector import DEFAULT_WEIGHTS as DEFAULT_DETECTOR_WEIGHTS
from common.images import check_rgb

DEFAULT_WEIGHTS = WEIGHTS_DIR / "segmenter.pt"
BACKBONES = ("detector", "mobilenet_v3", "resnet50")
TRAIN_HINT = "train them with `asap train segmenter --data DATASET --out RUN --install`"


# proposal and RoI budgets (they do not change the weights' shapes)
PROPOSALS = dict(rpn_pre_nms_top_n_train=1000, rpn_post_nms_top_n_train=500,
                 rpn_pre_nms_top_n_test=500, rpn_post_nms_top_n_test=200,
                 box_batch_size_per_image=64, box_detections_per_img=60)


def build_maskrcnn(*, backbone: str = "detector", num_classes: int = len(CLASS_NAMES) + 1,
                   min_size: int = 480, max_size: int = 640, detector_weights: str | Path | None = None,
                   detector_config: dict | None = None):
    """A torchvision MaskRCNN with randomly initialised heads (no downloads). Classes: 0
    background, 1.. ours.

    ``min_size``/``max_size`` (px) are the transform's resize bounds: pass the input's own
    short/long side so that nothing is rescaled. ``backbone="detector"`` takes the frozen layers
    of our trained detector: from ``detector_weights`` (training) or, structure only, from its
    model config ``detector_config`` (loading a checkpoint that holds those weights)."""
    from vision.torch_env import import_torch

    torch = import_torch()
    from torchvision.models.detection import MaskRCNN, maskrcnn_resnet50_fpn
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.backbone_utils import mobilenet_backbone
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
    from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
    from torchvision.ops import MultiScaleRoIAlign

    if backbone not in BACKBONES:
        raise ValueError(f"unknown backbone {backbone!r}; choose one of {', '.join(BACKBONES)}")
    if backbone == "resnet50":
        return maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=num_classes,
                                     trainable_backbone_layers=5, min_size=min_size, max_size=max_size,
                                     **PROPOSALS)
    if backbone == "mobilenet_v3":
        body = mobilenet_backbone(backbone_name="mobilenet_v3_large", weights=None, fpn=True,
                                  norm_layer=torch.nn.BatchNorm2d, trainable_layers=6)
        # the FPN returns 3 maps ("0", "1", "pool"): one anchor set per map
        anchors = AnchorGenerator(((16, 32, 64, 128, 256),) * 3, ((0.5, 1.0, 2.0),) * 3)
        return MaskRCNN(body, num_classes=num_classes, min_size=min_size, max_size=max_size,
                        rpn_anchor_generator=anchors,
                        box_roi_pool=MultiScaleRoIAlign(["0", "1"], 7, 2),
                        mask_roi_pool=MultiScaleRoIAlign(["0", "1"], 14, 2), **PROPOSALS)
    from vision.detector_backbone import DetectorBackbone, detector_layers

    body = DetectorBackbone(*detector_layers(detector_weights, config=detector_config))
    c = body.out_channels
    # maps "0" (stride 8), "1", "2", "pool" (64); pole tips are ~8x16 px, pegs ~20-40 px
    anchors = AnchorGenerator(((12, 20), (32, 48), (64, 96), (128, 192)), ((0.5, 1.0, 2.0),) * 4)
    # heads at the FPN's width (128) instead of torchvision's 256/1024: the objects are small and
    # few, and the checkpoint stays ~14 MB in fp16 (detector layers included)
    return MaskRCNN(body, min_size=min_size, max_size=max_size,
                    image_mean=[0.0, 0.0, 0.0], image_std=[1.0, 1.0, 1.0],   # the detector's input: RGB in 0..1
                    rpn_anchor_generator=anchors,
                    box_roi_pool=MultiScaleRoIAlign(["0", "1", "2"], 7, 2),
                    box_head=TwoMLPHead(c * 7 * 7, 512), box_predictor=FastRCNNPredictor(512, num_classes),
                    mask_roi_pool=MultiScaleRoIAlign(["0", "1", "2"], 14, 2),
                    mask_head=MaskRCNNHeads(c, (c, c, c, c), 1), mask_predictor=MaskRCNNPredictor(c, c, num_classes),
                    **PROPOSALS)


@dataclass
class SegmentationResult:
    """boxes float32 (N, 4) xyxy px; scores float32 (N,); classes int64 (N,) 0 peg, 1 pole,
    2 tool; masks bool (N, H, W)."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    masks: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)

    def owners(self, dets: np.ndarray, min_iou: float = 0.3) -> np.ndarray:
        """int (N,): the instance paired with each detector row (N, 6), or -1.

        Same class only, one to one, best box IoU first; pairs under ``min_iou`` are left out.
        """
        dets = np.asarray(dets, dtype=np.float64).reshape(-1, 6)
        owner = np.full(len(dets), -1)
        if len(dets) == 0 or len(self) == 0:
            return owner
        iou = iou_matrix(dets[:, :4], self.boxes)
        iou[dets[:, 5][:, None].astype(int) != self.classes[None, :]] = 0.0
        taken = np.zeros(len(self), bool)
        for flat in np.argsort(-iou, axis=None, kind="stable"):
            i, j = divmod(int(flat), iou.shape[1])
            if iou[i, j] < min_iou:
                break
            if owner[i] < 0 and not taken[j]:
                owner[i], taken[j] = j, True
        return owner


class Segmenter:
    """A trained Mask R-CNN."""

    def __init__(self, weights: str | Path | None = None, *, score_threshold: float = 0.3,
                 mask_threshold: float = 0.5) -> None:
        from vision.torch_env import import_torch

        torch = import_torch()

        self.weights = Path(weights) if weights else DEFAULT_WEIGHTS
        if not self.weights.is_file():
            raise WeightsError(f"no segmenter weights at {self.weights}; {TRAIN_HINT}")
        try:
            ckpt = torch.load(self.weights, map_location="cpu", weights_only=False)
        except Exception as exc:  # noqa: BLE001
            raise WeightsError(f"cannot load segmenter weights {self.weights}: {first_line(exc)}; {TRAIN_HINT}") from exc
        if not isinstance(ckpt, dict) or "meta" not in ckpt or "state_dict" not in ckpt:
            raise WeightsError(f"{self.weights} is not a segmenter checkpoint of ours (no 'meta'/'state_dict': "
                               f"detector weights?); {TRAIN_HINT}")
        meta = ckpt["meta"]
        if tuple(meta.get("classes", ())) != CLASS_NAMES:
            raise WeightsError(f"segmenter weights {self.weights} are for classes {meta.get('classes')}, "
                               f"not {CLASS_NAMES}; {TRAIN_HINT}")
        if meta.get("backbone") == "detector" and not meta.get("detector_config"):
            raise WeightsError(f"segmenter weights {self.weights} lack the detector model config of their "
                               f"backbone; {TRAIN_HINT}")
        self.meta = meta
        self.model = build_maskrcnn(backbone=meta["backbone"], min_size=meta["min_size"], max_size=meta["max_size"],
                                    detector_config=meta.get("detector_config"))
        self.model.load_state_dict({k: v.float() for k, v in ckpt["state_dict"].items()})
        self.model.eval()
        self.score_threshold, self.mask_threshold = score_threshold, mask_threshold

    @classmethod
    def load_default(cls) -> "Segmenter":
        return cls()

    def predict(self, image: np.ndarray) -> SegmentationResult:
        """Instances in one RGB uint8 (H, W, 3) image, scores >= ``score_threshold``."""
        import torch

        rgb = check_rgb(image)
        x = torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)
        with torch.inference_mode():
            out = self.model([x])[0]
        keep = out["scores"].numpy() >= self.score_threshold
        masks = (out["masks"][:, 0].numpy() >= self.mask_threshold)[keep]
        return SegmentationResult(boxes=out["boxes"].numpy()[keep].astype(np.float32),
                                  scores=out["scores"].numpy()[keep].astype(np.float32),
                                  classes=(out["labels"].numpy()[keep] - 1).astype(np.int64), masks=masks)

    def masks_for_boxes(self, image: np.ndarray, dets: np.ndarray, min_iou: float = 0.3) -> list[dict]:
        """COCO RLE mask for each detector row (N, 6): its same-class Mask R-CNN instance.

        Detections and instances are paired one to one, best box IoU first; a detection left
        without an instance of IoU >= ``min_iou`` gets an empty mask.
        """
        seg = self.predict(image)
        empty = np.zeros(image.shape[:2], bool)
        return [encode_rle(seg.masks[j] if j >= 0 else empty) for j in seg.owners(dets, min_iou)]

    def install(self, target: Path = DEFAULT_WEIGHTS) -> None:
        """Copy these weights and their provenance to the shipped default location (atomic)."""
        install_file(self.weights, target)
        install_file(self.weights.with_name("train.json"), target.with_suffix(".json"))


# ------------------------------------------------------------------------------ training
class CocoInstances:
    """A split of our dataset as torchvision detection targets: (image float [3, H, W] in 0..1, target)."""

    def __init__(self, dataset, split: str) -> None:
        self.frames = dataset.frames(split)
        self.by_image = dataset.annotations_by_image(split)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int):
        import torch
        from pycocotools import mask as mask_utils

        f = self.frames[i]
        rgb = f.rgb()
        anns = [a for a in self.by_image.get(f.image_id, []) if a["bbox"][2] >= 1 and a["bbox"][3] >= 1]
        boxes = xywh_to_xyxy([a["bbox"] for a in anns]).astype(np.float32)
        masks = (np.stack([mask_utils.decode(a["segmentation"]) for a in anns]) if anns
                 else np.zeros((0, f.height, f.width), np.uint8))
        target = {"boxes": torch.from_numpy(boxes),
                  "labels": torch.tensor([a["category_id"] for a in anns], dtype=torch.int64),
                  "masks": torch.from_numpy(masks.astype(np.uint8))}
        return torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0), target


@dataclass(frozen=True)
class SegmenterTrainRequest:
    data: Path
    out: Path
    backbone: str = "detector"
    detector_weights: Path | None = None   # backbone "detector": these weights (default: the shipped ones)
    epochs: int = 10
    batch: int = 2
    lr: float = 0.02
    seed: int = 0
    max_images: int | None = None     # cap on the train split (CPU budgets)
    progress: bool = True
    command: str | None = None        # the command line, for the provenance record


def train_segmenter(req: SegmenterTrainRequest) -> dict:
    """SGD with warm-up and cosine decay; horizontal-flip augmentation. Writes RUN/segmenter.pt
    (fp16 state dict + meta) and RUN/train.json after every epoch (atomically; ``complete`` in
    the record says whether all epochs ran); returns the final provenance record."""
    from tqdm import tqdm

    from vision.torch_env import import_torch

    torch = import_torch()
    if req.backbone != "detector" and req.detector_weights is not None:
        raise ValueError("detector weights are only used with the 'detector' backbone")
    if req.epochs < 1 or req.batch < 1:
        raise ValueError(f"need --epochs >= 1 and --batch >= 1, got {req.epochs} and {req.batch}")
    if not req.lr > 0:
        raise ValueError(f"--lr must be > 0, got {req.lr}")
    from common.dataset_format import open_dataset

    dataset = open_dataset(req.data, split="train")      # DatasetError (a ValueError) if it is not one
    data = dataset.root
    ds = CocoInstances(dataset, "train")
    w, h = ds.frames[0].width, ds.frames[0].height
    torch.manual_seed(req.seed)
    gen = torch.Generator().manual_seed(req.seed)
    n = len(ds) if req.max_images is None else min(len(ds), req.max_images)
    order = torch.randperm(len(ds), generator=gen)[:n].tolist()
    det_weights = Path(req.detector_weights or DEFAULT_DETECTOR_WEIGHTS) if req.backbone == "detector" else None
    model = build_maskrcnn(backbone=req.backbone, min_size=min(w, h), max_size=max(w, h),
                           detector_weights=det_weights)
    detector = {}
    if det_weights is not None:
        record = provenance(det_weights) or {}
        detector = {"detector_config": model.backbone.config,
                    "detector": {"weights": str(det_weights), "command": record.get("command"),
                                 "seed": record.get("seed"),
                                 "init_command": (record.get("init_provenance") or {}).get("command")}}
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.SGD(params, lr=req.lr, momentum=0.9, weight_decay=1e-4)
    steps = req.epochs * ((n + req.batch - 1) // req.batch)
    warm = min(200, steps // 5 + 1)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1 + np.cos(np.pi * min(s, steps) / steps)))
    losses = []
    t0 = time.perf_counter()
    out = Path(req.out)
    dmeta = dataset.meta

    def save(epochs_done: int) -> dict:
        # after every epoch, so a long CPU run that is stopped still leaves usable weights;
        # ``complete`` says whether all requested epochs ran
        from common.files import atomic_write_json

        out.mkdir(parents=True, exist_ok=True)
        meta = {"backbone": req.backbone, "classes": list(CLASS_NAMES), "min_size": min(w, h), "max_size": max(w, h),
                "epochs": req.epochs, "epochs_done": epochs_done, "complete": epochs_done == req.epochs,
                "batch": req.batch, "lr": req.lr, "seed": req.seed, "train_images": n, "steps": len(losses),
                "final_loss": float(np.mean(losses[-50:])), "seconds": round(time.perf_counter() - t0, 1),
                "command": req.command, **detector,
                "dataset": {"path": str(data.resolve()), "seed": dmeta.get("seed"), "frames": dmeta.get("frames"),
                            "turbulence": dmeta.get("turbulence"), "config": dmeta.get("config")},
                "versions": {"python": platform.python_version(), "torch": torch.__version__}}
        state = {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}
        tmp = out / "segmenter.pt.tmp"
        torch.save({"state_dict": state, "meta": meta}, tmp)
        tmp.replace(out / "segmenter.pt")
        atomic_write_json(out / "train.json", meta)
        return meta

    bar = tqdm(total=steps, desc="train segmenter", unit="step", disable=not req.progress)
    for epoch in range(req.epochs):
        perm = torch.randperm(n, generator=gen).tolist()
        for b in range(0, n, req.batch):
            images, targets = [], []
            for k in perm[b:b + req.batch]:
                img, tgt = ds[order[k]]
                if torch.rand(1, generator=gen).item() < 0.5:   # horizontal flip
                    img = img.flip(-1)
                    bx = tgt["boxes"].clone()
                    tgt["boxes"] = torch.stack([img.shape[-1] - bx[:, 2], bx[:, 1], img.shape[-1] - bx[:, 0], bx[:, 3]], 1)
                    tgt["masks"] = tgt["masks"].flip(-1)
                images.append(img)
                targets.append(tgt)
            loss_dict = model(images, targets)
            loss = sum(loss_dict.values())
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 10.0)
            opt.step()
            sched.step()
            losses.append(loss.item())
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}", epoch=epoch + 1)
        if epoch + 1 < req.epochs:
            save(epoch + 1)
    bar.close()
    return save(epoch + 1)
