"""Training the Mask R-CNN segmenter (torchvision, on the detector's frozen features or from
scratch) and installing a run's weights as the shipped default. Inference
(:class:`vision.segmenter.Segmenter`) never imports this module."""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.boxes import xywh_to_xyxy
from common.files import install_file
from common.classes import dataset_categories
from vision.detector import default_weights, provenance
from vision.segmenter import DEFAULT_WEIGHTS, build_maskrcnn


def install_segmenter(weights: Path, target: Path = DEFAULT_WEIGHTS) -> None:
    """Copy a run's weights (RUN/segmenter.pt) and its provenance (RUN/train.json) to the shipped
    default location (atomic)."""
    weights = Path(weights)
    install_file(weights, target)
    install_file(weights.with_name("train.json"), target.with_suffix(".json"))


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
    task = dataset.meta.get("task", "peg")
    classes = dataset_categories(task)
    # the frozen backbone: the given detector, else the shipped one of the dataset's task
    det_weights = Path(req.detector_weights or default_weights(task)) if req.backbone == "detector" else None
    model = build_maskrcnn(backbone=req.backbone, min_size=min(w, h), max_size=max(w, h),
                           detector_weights=det_weights, num_classes=len(classes) + 1)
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
        meta = {"backbone": req.backbone, "task": task, "classes": list(classes),
                "min_size": min(w, h), "max_size": max(w, h),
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
