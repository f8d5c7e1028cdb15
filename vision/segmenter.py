"""Mask R-CNN instance segmentation of pegs, poles and tool tips, or of skin, burns and tools
(torchvision, no downloads; the class list is the weights' task's, ids global).

``build_maskrcnn`` makes the model with ``weights=None``. Backbones: ``detector`` (default: the
frozen layers of our trained YOLO detector, ``vision/detector_backbone.py``, under a trainable
FPN with RPN/box/mask heads 128 channels wide), ``mobilenet_v3`` and ``resnet50`` (FPN, from
scratch, for a GPU). The input size is the frame's (no upscaling to 800) and the proposal and
RoI budgets (``PROPOSALS``) are sized to a frame of ~30 instances; the measurements behind
these choices are in docs/segmenter.md. Training lives in ``vision/training/segmenter.py``.

The service runs it on demand (``--masks``, pose estimation), not on every frame: the detector
is the per-frame model; ``masks_for_boxes`` gives each detector box a mask, by default from the
mask head run on the detector's boxes (``masks_in_boxes``), or (``source="instances"``) that of
its best-IoU Mask R-CNN instance.

``masks_in_boxes`` runs the mask head (and, on the detector backbone, the FPN) in bfloat16 where
the CPU computes it natively (``precision="auto"``: AVX512-BF16 or AMX; the mask stage 1.4-1.8x
faster on an EPYC with AVX512-BF16, masks at median IoU 1.00 with float32's, docs/segmenter.md),
else in float32. RoIAlign and the mask logits' sigmoid stay in float32.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.files import first_line
from common.rle import encode_rle
from vision.detections import Detections
from common.classes import TASK_CATEGORIES, dataset_categories
from vision.detector import CLASS_NAMES, WEIGHTS_DIR, WeightsError, task_of_classes
from common.images import check_rgb

DEFAULT_WEIGHTS = WEIGHTS_DIR / "segmenter.pt"
PRECISIONS = ("auto", "float32", "bfloat16")


def native_bfloat16() -> bool:
    """Whether torch's CPU kernels (oneDNN) compute bfloat16 natively here (AVX512-BF16, AMX);
    elsewhere bfloat16 is emulated and slower than float32."""
    import torch

    # not torch.ops.mkldnn._is_mkldnn_bf16_supported: that is true on any AVX-512 CPU, where
    # oneDNN emulates bfloat16 without the instructions (Skylake-X, Cascade Lake)
    try:
        return bool(torch.backends.mkldnn.is_available()
                    and (torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()))
    except (AttributeError, RuntimeError):      # private torch hooks: absent means no
        return False


def default_segmenter_weights(task: str = "peg") -> Path:
    """The shipped segmenter weights of ``task``: ``segmenter.pt`` (peg), ``<task>_segmenter.pt``."""
    if task not in TASK_CATEGORIES:
        raise ValueError(f"unknown task {task!r}; one of {', '.join(TASK_CATEGORIES)}")
    return DEFAULT_WEIGHTS if task == "peg" else WEIGHTS_DIR / f"{task}_segmenter.pt"
BACKBONES = ("detector", "mobilenet_v3", "resnet50")
MASK_SOURCES = ("boxes", "instances")      # where a detector box's mask comes from (masks_for_boxes)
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


# cells kept around a box on each FPN level: RoIAlign's bilinear samples reach one cell past
# the box's own cells, and the 'pool' level subsamples the last map by 2
_REGION_MARGIN_CELLS = 3
# a level smaller than this (cells), or needing more crops than this after merging, is run whole:
# a convolution call on a few cells costs about as much as on a few hundred
_REGION_MIN_CELLS = 2000
_REGION_MAX_CROPS = 8


def _merged(rects: np.ndarray) -> np.ndarray:
    """(K, 4) int [y0, y1, x0, x1) rectangles with every two whose bounding rectangle is no
    larger than their two areas together merged into it, until none are (K <= R)."""
    rects = [list(map(int, q)) for q in rects]

    def area(q):
        return (q[1] - q[0]) * (q[3] - q[2])

    merged = True
    while merged:
        merged = False
        for i in range(len(rects)):
            for j in range(i + 1, len(rects)):
                a, b = rects[i], rects[j]
                u = [min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])]
                if area(u) <= area(a) + area(b):
                    rects[i] = u
                    del rects[j]
                    merged = True
                    break
            if merged:
                break
    return np.array(rects, int).reshape(-1, 4)


def _conv_in_regions(block, inner, regions: np.ndarray, input_hw: tuple[int, int]):
    """``block(inner)`` (an FPN level's 3x3, stride 1, padding 1 output convolution on its
    (1, C, H, W) inner map) at the cells within ``_REGION_MARGIN_CELLS`` of the ``regions``
    (R, 4) xyxy boxes on the network input of size ``input_hw`` (h, w), zero elsewhere: one
    convolution per rectangle after overlapping ones merge (:func:`_merged`). The whole map for a
    level under ``_REGION_MIN_CELLS``, more than ``_REGION_MAX_CROPS`` rectangles, or rectangles
    covering more than half of it. Each cell computed is exact: its input crop reaches one cell
    further, or the map's edge (the same zero padding)."""
    import torch

    conv = block[0] if isinstance(block, torch.nn.Sequential) else block
    h, w = inner.shape[-2:]
    if (len(regions) == 0 or not isinstance(conv, torch.nn.Conv2d) or conv.kernel_size != (3, 3)
            or conv.padding != (1, 1) or conv.stride != (1, 1) or inner.shape[0] != 1):
        return block(inner)
    if h * w < _REGION_MIN_CELLS:
        return block(inner)
    sy, sx = h / float(input_hw[0]), w / float(input_hw[1])
    m = _REGION_MARGIN_CELLS
    r = np.asarray(regions, np.float64)
    rects = np.stack([np.clip(np.floor(r[:, 1] * sy).astype(int) - m, 0, h),
                      np.clip(np.ceil(r[:, 3] * sy).astype(int) + m, 0, h),
                      np.clip(np.floor(r[:, 0] * sx).astype(int) - m, 0, w),
                      np.clip(np.ceil(r[:, 2] * sx).astype(int) + m, 0, w)], axis=1)
    rects = _merged(rects[(rects[:, 1] > rects[:, 0]) & (rects[:, 3] > rects[:, 2])])
    if len(rects) > _REGION_MAX_CROPS or int(((rects[:, 1] - rects[:, 0]) * (rects[:, 3] - rects[:, 2])).sum()) * 2 > h * w:
        return block(inner)
    out = inner.new_zeros((1, conv.out_channels, h, w))
    for a0, a1, b0, b1 in rects.tolist():
        c0, c1, d0, d1 = max(a0 - 1, 0), min(a1 + 1, h), max(b0 - 1, 0), min(b1 + 1, w)
        part = block(inner[:, :, c0:c1, d0:d1])
        out[:, :, a0:a1, b0:b1] = part[:, :, a0 - c0:a1 - c0, b0 - d0:b1 - d0]
    return out


def _paste_binary(probs, boxes, image_size: tuple[int, int], threshold: float) -> np.ndarray:
    """bool (N, H, W) masks: each (1, M, M) mask probability of ``probs`` (N, 1, M, M) pasted
    into its box (``boxes`` (N, 4) xyxy px, float tensor) of an ``image_size`` (H, W) image and
    thresholded. The same pixels as torchvision's ``paste_masks_in_image`` followed by
    ``>= threshold`` (its padding, box expansion, integer box and bilinear resize), without a
    full-image float tensor per mask: that took ~10 % of the robot's vision step."""
    import torch
    import torch.nn.functional as F
    from torchvision.models.detection.roi_heads import expand_boxes, expand_masks

    H, W = image_size
    masks, scale = expand_masks(probs, padding=1)
    boxes = expand_boxes(boxes, scale).to(dtype=torch.int64)
    out = np.zeros((len(masks), H, W), bool)
    for k, (mask, box) in enumerate(zip(masks, boxes.tolist())):
        x0b, y0b, x1b, y1b = box
        w, h = max(x1b - x0b + 1, 1), max(y1b - y0b + 1, 1)
        resized = F.interpolate(mask[None], size=(h, w), mode="bilinear", align_corners=False)[0, 0]
        x0, x1, y0, y1 = max(x0b, 0), min(x1b + 1, W), max(y0b, 0), min(y1b + 1, H)
        if x1 > x0 and y1 > y0:
            out[k, y0:y1, x0:x1] = (resized[y0 - y0b:y1 - y0b, x0 - x0b:x1 - x0b] >= threshold).numpy()
    return out


class Segmenter:
    """A trained Mask R-CNN."""

    def __init__(self, weights: str | Path | None = None, *, score_threshold: float = 0.3,
                 mask_threshold: float = 0.5, precision: str = "auto") -> None:
        """``precision``: what :meth:`masks_in_boxes` runs the FPN and mask head in; "auto" is
        bfloat16 where :func:`native_bfloat16`, else float32 (``self.precision`` says which)."""
        from vision.torch_env import import_torch

        torch = import_torch()
        if precision not in PRECISIONS:
            raise ValueError(f"unknown segmenter precision {precision!r}; choose one of {', '.join(PRECISIONS)}")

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
        self.class_names = tuple(meta.get("classes", ()))
        self.task = task_of_classes(self.class_names)
        if self.task is None:
            known = "; ".join(f"{t}: {list(dataset_categories(t))}" for t in TASK_CATEGORIES)
            raise WeightsError(f"segmenter weights {self.weights} are for classes {meta.get('classes')}, "
                               f"not one of our tasks' ({known}); {TRAIN_HINT}")
        if meta.get("backbone") == "detector" and not meta.get("detector_config"):
            raise WeightsError(f"segmenter weights {self.weights} lack the detector model config of their "
                               f"backbone; {TRAIN_HINT}")
        self.meta = meta
        self.model = build_maskrcnn(backbone=meta["backbone"], min_size=meta["min_size"], max_size=meta["max_size"],
                                    detector_config=meta.get("detector_config"),
                                    num_classes=len(self.class_names) + 1)
        self.model.load_state_dict({k: v.float() for k, v in ckpt["state_dict"].items()})
        self.model.eval()
        self.score_threshold, self.mask_threshold = score_threshold, mask_threshold
        self.precision = ("bfloat16" if native_bfloat16() else "float32") if precision == "auto" else precision
        self._mask_layers = self._layers_in_precision()

    def _layers_in_precision(self) -> dict:
        """The FPN (detector backbone only; None otherwise), mask head and mask predictor that
        :meth:`masks_in_boxes` runs, in ``self.precision``: copies in bfloat16, so that
        :meth:`predict` keeps the float32 model."""
        import copy

        import torch

        roi = self.model.roi_heads
        fpn = getattr(self.model.backbone, "fpn", None) if self.meta.get("backbone") == "detector" else None
        layers = {"fpn": fpn, "head": roi.mask_head, "predictor": roi.mask_predictor}
        if self.precision == "float32":
            return layers
        return {k: None if v is None else copy.deepcopy(v).to(torch.bfloat16) for k, v in layers.items()}

    @classmethod
    def load_default(cls) -> "Segmenter":
        return cls()

    def predict(self, image: np.ndarray) -> Detections:
        """Instances in one RGB uint8 (H, W, 3) image, scores >= ``score_threshold``."""
        import torch

        rgb = check_rgb(image)
        x = torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)
        with torch.inference_mode():
            out = self.model([x])[0]
        keep = out["scores"].numpy() >= self.score_threshold
        masks = (out["masks"][:, 0].numpy() >= self.mask_threshold)[keep]
        return Detections(boxes=out["boxes"].numpy()[keep], scores=out["scores"].numpy()[keep],
                          classes=out["labels"].numpy()[keep] - 1, masks=masks)

    def shares_layers_with(self, detector_weights: str | Path) -> bool:
        """True when this segmenter's frozen backbone is the detector ``detector_weights``'s
        layers (the same tensors, to the fp16 the checkpoint keeps them in): the detector's own
        feature maps (:class:`vision.onnx_backend.Features`) may then stand in for the
        segmenter's backbone pass (:meth:`masks_in_boxes`)."""
        import torch

        from vision.detector_backbone import detector_layers

        if self.meta.get("backbone") != "detector":
            return False
        layers, taps, _ = detector_layers(detector_weights)
        mine, theirs = self.model.backbone.layers.state_dict(), layers.state_dict()
        return (list(taps) == list(self.model.backbone.taps) and mine.keys() == theirs.keys()
                and all(torch.equal(theirs[k].half().float(), mine[k].float()) for k in mine))

    def masks_in_boxes(self, image: np.ndarray, dets: Detections, *, features=None) -> list[np.ndarray]:
        """bool (H, W) mask of each detection of ``dets`` (boxes xyxy in pixels, our class ids)
        from the mask head alone, the boxes standing in for the proposals (Mask R-CNN's own
        inference feeds its box head's detections to the mask head the same way).

        Skips the RPN and the box head, and gives every box a mask (the pairing of
        :meth:`predict`'s instances with the detector's boxes leaves some without one).

        ``features`` (:class:`vision.onnx_backend.Features`, from the detector that made
        ``dets``, whose layers this segmenter's backbone must be: :meth:`shares_layers_with`)
        replace the backbone's pass over the image: its FPN and mask head run on the
        detector's letterboxed maps (at 608 px for a 640 px frame: 0.95x the scale the heads
        were trained at; mask IoU with the truth 0.757 vs 0.761 on 741 detections of 40 fresh
        frames, pegs 0.760 vs 0.759: docs/robot.md)."""
        import torch
        from torchvision.models.detection.roi_heads import maskrcnn_inference
        from torchvision.models.detection.transform import resize_boxes

        rgb = check_rgb(image)
        n = len(dets.boxes)
        if n == 0:
            return []
        model, heads = self.model, self.model.roi_heads
        layers = self._mask_layers
        dtype = torch.bfloat16 if self.precision == "bfloat16" else torch.float32
        labels = torch.as_tensor(np.asarray(dets.classes, np.int64) + 1)
        h0, w0 = rgb.shape[:2]
        with torch.inference_mode():
            if features is not None:
                if layers["fpn"] is None:
                    raise ValueError("features= needs a segmenter on the detector backbone "
                                     f"(this one's is {self.meta.get('backbone')!r}): shares_layers_with says which")
                maps = [torch.from_numpy(np.asarray(m, np.float32)) for m in features.maps]
                on_input = torch.from_numpy(features.to_input(dets.boxes))
                pyramid = self._pyramid(maps, dtype, regions=on_input.numpy(), input_hw=features.input_hw)
                input_sizes = [features.input_hw]
                boxes = torch.as_tensor(np.asarray(dets.boxes, np.float32))
            else:
                x = torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)
                images, _ = model.transform([x])
                if layers["fpn"] is not None:
                    pyramid = self._pyramid(model.backbone.detector_maps(images.tensors), dtype)
                else:
                    pyramid = model.backbone(images.tensors)
                h1, w1 = images.image_sizes[0]
                scale = torch.tensor([w1 / w0, h1 / h0, w1 / w0, h1 / h0])
                on_input = torch.as_tensor(np.asarray(dets.boxes, np.float32)) * scale
                input_sizes = images.image_sizes
                boxes = resize_boxes(on_input, images.image_sizes[0], (h0, w0))
            # RoIAlign has no bfloat16 kernel on CPU: it pools float32 maps
            pooled = heads.mask_roi_pool(pyramid, [on_input], input_sizes).to(dtype)
            logits = layers["predictor"](layers["head"](pooled)).float()
            probs = maskrcnn_inference(logits, [labels])[0]
            return list(_paste_binary(probs, boxes, (h0, w0), self.mask_threshold))

    def _pyramid(self, maps: list, dtype, *, regions: np.ndarray | None = None,
                 input_hw: tuple[int, int] | None = None) -> dict:
        """float32 FPN maps {"0", "1", ...} from the detector's float32 feature maps ``maps``
        (in its head's order), the FPN run in ``dtype``.

        ``regions`` (R, 4), xyxy boxes on the network input of size ``input_hw`` (h, w): the
        boxes the mask head will pool. Each level's 3x3 output convolution is then run only on
        the cells around them (:func:`_conv_in_regions`) and the rest of the map is zero: what
        RoIAlign reads of those boxes is the same (to float rounding), and with a handful of
        boxes that convolution, most of the FPN's work on the finest map, is a few percent of
        the cells (the mask stage on 6 boxes 29 -> 23 ms, on 1 box 18 -> 11 ms: docs/segmenter.md)."""
        from collections import OrderedDict

        import torch.nn.functional as F

        fpn = self._mask_layers["fpn"]
        order = self.model.backbone.order
        x = [maps[j].to(dtype) for j in order]
        if regions is None:
            pyramid = fpn(OrderedDict((str(k), v) for k, v in enumerate(x)))
            return OrderedDict((k, v.float()) for k, v in pyramid.items())
        last_inner = fpn.get_result_from_inner_blocks(x[-1], -1)
        results = [_conv_in_regions(fpn.layer_blocks[-1], last_inner, regions, input_hw)]
        for idx in range(len(x) - 2, -1, -1):
            lateral = fpn.get_result_from_inner_blocks(x[idx], idx)
            last_inner = lateral + F.interpolate(last_inner, size=lateral.shape[-2:], mode="nearest")
            results.insert(0, _conv_in_regions(fpn.layer_blocks[idx], last_inner, regions, input_hw))
        names = [str(k) for k in range(len(x))]
        if fpn.extra_blocks is not None:
            results, names = fpn.extra_blocks(results, x, names)
        return OrderedDict((k, v.float()) for k, v in zip(names, results))

    def masks_for_boxes(self, image: np.ndarray, dets: Detections, *, source: str = "boxes",
                        min_iou: float = 0.3) -> list[dict]:
        """COCO RLE mask for each detection of ``dets`` (the detector's).

        ``source="boxes"``: the mask head on the detection's box (:meth:`masks_in_boxes`).
        ``source="instances"``: its same-class Mask R-CNN instance; detections and instances are
        paired one to one, best box IoU first, and a detection left without an instance of IoU
        >= ``min_iou`` gets an empty mask.
        """
        if source not in MASK_SOURCES:
            raise ValueError(f"mask source must be one of {', '.join(MASK_SOURCES)}, got {source!r}")
        if source == "boxes":
            return [encode_rle(m) for m in self.masks_in_boxes(image, dets)]
        seg = self.predict(image)
        empty = np.zeros(image.shape[:2], bool)
        return [encode_rle(seg.masks[j] if j >= 0 else empty) for j in seg.owners(dets, min_iou)]
