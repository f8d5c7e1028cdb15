"""Train the pole box refiner (:mod:`vision.box_refiner`) on a generated dataset.

Samples: every annotated pole of the dataset's frames, seen through (a) the detector's own pole
box on it (the best same-class box at IoU >= ``min_iou``: the errors the refiner must undo) and
(b) ``jitters`` copies of its true box shifted and scaled at random (more of the hard cases:
offsets of up to ~half the box). Target: the true visible box. Loss: smooth L1 on the window's
normalised coordinates plus 1 - IoU. The last ``val_fraction`` of the frames are held out and
the report gives, on their detector boxes, the share at IoU >= 0.5 with the truth before and
after refinement.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from common.boxes import iou_matrix, xywh_to_xyxy
from vision.box_refiner import POLE, REFINER_FILE, CropSpec, build_network, crops, save_refiner, to_window


def collect_samples(ds, split: str, detector, spec: CropSpec, rng: np.random.Generator, *,
                    min_iou: float = 0.25, jitters: int = 1, jitter_sigma: float = 0.2,
                    progress: bool = True) -> dict:
    """{"x": uint8 (N, 4, S, S), "target": float32 (N, 4) window coordinates, "input": float32
    (N, 4) window coordinates of the input box, "frame": int (N,), "from_detector": bool (N,)}."""
    from tqdm import tqdm

    from common.images import read_rgb

    anns = ds.annotations_by_image(split)
    xs, tg, inp, fr, src = [], [], [], [], []
    frames = ds.frames(split)
    for k, f in enumerate(tqdm(frames, desc="refiner samples", unit="frame", disable=not progress, mininterval=5)):
        gt = xywh_to_xyxy([a["bbox"] for a in anns.get(f.image_id, []) if a["category_id"] - 1 == POLE])
        if not len(gt):
            continue
        rgb = read_rgb(f.image_path)
        dets = detector.predict(rgb)
        boxes, truths = [], []
        d = dets.boxes[dets.classes == POLE].astype(np.float64)
        if len(d):
            iou = iou_matrix(d, gt)
            best = iou.argmax(axis=0)
            for j in np.flatnonzero(iou.max(axis=0) >= min_iou):
                boxes.append(d[best[j]]), truths.append(gt[j])
        n_det = len(boxes)
        wh = gt[:, 2:] - gt[:, :2]
        for _ in range(jitters):
            centre = (gt[:, :2] + gt[:, 2:]) / 2 + rng.normal(0, jitter_sigma, (len(gt), 2)) * wh
            size = wh * np.exp(rng.normal(0, jitter_sigma, (len(gt), 2)))
            boxes.extend(np.hstack([centre - size / 2, centre + size / 2])), truths.extend(gt)
        boxes, truths = np.asarray(boxes), np.asarray(truths)
        x, windows = crops(rgb, boxes, spec)
        xs.append(x), tg.append(to_window(truths, windows)), inp.append(to_window(boxes, windows))
        fr.append(np.full(len(boxes), k)), src.append(np.arange(len(boxes)) < n_det)
    if not xs:
        raise ValueError(f"{ds.root} split {split!r} has no annotated poles")
    return {"x": np.concatenate(xs), "target": np.concatenate(tg).astype(np.float32),
            "input": np.concatenate(inp).astype(np.float32), "frame": np.concatenate(fr),
            "from_detector": np.concatenate(src), "frames": len(frames)}


def _mirrored(boxes):
    """(N, 4) torch boxes in window coordinates, the window flipped left-right."""
    import torch

    return boxes[:, [2, 1, 0, 3]] * torch.tensor([-1.0, 1, -1, 1]) + torch.tensor([1.0, 0, 1, 0])


def _iou_rows(a, b):
    """IoU of row pairs of two (N, 4) torch tensors."""
    import torch

    lt, rb = torch.maximum(a[:, :2], b[:, :2]), torch.minimum(a[:, 2:], b[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(1)
    area = lambda t: (t[:, 2:] - t[:, :2]).clamp(min=0).prod(1)  # noqa: E731
    return inter / (area(a) + area(b) - inter + 1e-9)


def train(samples: dict, *, epochs: int = 12, batch: int = 256, lr: float = 2e-3, seed: int = 0,
          val_fraction: float = 0.15, progress: bool = True):
    """(network, report dict). Frames in the last ``val_fraction`` are the held-out set."""
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    n_frames = int(samples["frame"].max()) + 1
    val = samples["frame"] >= int(round(n_frames * (1 - val_fraction)))
    tr = np.flatnonzero(~val)
    x = torch.from_numpy(samples["x"])
    y = torch.from_numpy(samples["target"])
    b = torch.from_numpy(samples["input"])
    net = build_network(samples["x"].shape[-1])
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    steps = epochs * int(np.ceil(len(tr) / batch))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.15)
    history = []
    t0 = time.perf_counter()
    for epoch in range(epochs):
        net.train()
        order = rng.permutation(tr)
        total = 0.0
        for s in range(0, len(order), batch):
            idx = torch.from_numpy(order[s:s + batch])
            xb = x[idx].float().div_(255.0)
            if rng.random() < 0.5:                      # left-right flip: boxes mirror
                xb = xb.flip(-1)
                yb, bb = _mirrored(y[idx]), _mirrored(b[idx])
            else:
                yb, bb = y[idx], b[idx]
            pred = net(xb, bb)
            loss = torch.nn.functional.smooth_l1_loss(pred, yb, beta=0.02) * 10 + (1 - _iou_rows(pred, yb)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
        report = evaluate(net, samples, val)
        history.append({"epoch": epoch + 1, "loss": total / len(tr), **report, "seconds": time.perf_counter() - t0})
        if progress:
            print(f"epoch {epoch + 1}/{epochs} loss {total / len(tr):.4f} held-out detector boxes at IoU>=0.5: "
                  f"{report['det_hit_before']:.3f} -> {report['det_hit_after']:.3f} (mean IoU "
                  f"{report['det_iou_before']:.3f} -> {report['det_iou_after']:.3f})", flush=True)
    return net, {"history": history, "train_samples": int(len(tr)), "val_samples": int(val.sum())}


def evaluate(net, samples: dict, which: np.ndarray) -> dict:
    """On ``which`` samples that came from the detector: share at IoU >= 0.5 and mean IoU with
    the truth, of the input box and of the refined one."""
    import torch

    sel = np.flatnonzero(which & samples["from_detector"])
    if not len(sel):
        return {"det_samples": 0, "det_hit_before": 0.0, "det_hit_after": 0.0, "det_iou_before": 0.0,
                "det_iou_after": 0.0}
    net.eval()
    with torch.inference_mode():
        pred = torch.cat([net(torch.from_numpy(samples["x"][sel[s:s + 1024]]).float().div_(255.0),
                              torch.from_numpy(samples["input"][sel[s:s + 1024]]))
                          for s in range(0, len(sel), 1024)])
    y = torch.from_numpy(samples["target"][sel])
    before = _iou_rows(torch.from_numpy(samples["input"][sel]), y)
    after = _iou_rows(pred, y)
    return {"det_samples": int(len(sel)), "det_hit_before": float((before >= 0.5).float().mean()),
            "det_hit_after": float((after >= 0.5).float().mean()),
            "det_iou_before": float(before.mean()), "det_iou_after": float(after.mean())}


def train_refiner(data: str | Path, out: str | Path, *, split: str = "train", seed: int = 0, epochs: int = 8,
                  lr: float = 2e-3, spec: CropSpec = CropSpec(), detector_weights: str | Path | None = None,
                  command: str = "", progress: bool = True) -> dict:
    """Collect samples from ``data`` with the detector (the shipped one by default), train, and
    write ``out``/pole_refiner.pt (weights with their meta) and ``out``/train.json; returns the meta."""
    from common.dataset_format import open_dataset
    from common.files import atomic_write_json
    from vision.detector import Detector
    from vision.onnx_backend import sha256

    ds = open_dataset(data, split=split)
    detector = Detector(detector_weights, conf=0.1, refiner=None)      # it learns to correct the raw boxes
    samples = collect_samples(ds, split, detector, spec, np.random.default_rng(seed), progress=progress)
    net, report = train(samples, epochs=epochs, lr=lr, seed=seed, progress=progress)
    meta = {"crop": dict(spec.__dict__), "class": POLE, "seed": seed, "epochs": epochs, "lr": lr,
            "data": str(data), "split": split, "data_seed": ds.meta.get("seed"), "frames": samples["frames"],
            "detector": str(detector.weights), "detector_sha256": sha256(Path(detector.weights)),
            "detector_backend": detector.backend_in_use, "command": command, **report}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_refiner(net, meta, out / REFINER_FILE)
    atomic_write_json(out / "train.json", meta)
    return meta
