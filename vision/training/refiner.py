"""Train the pole box refiner (:mod:`vision.box_refiner`) on a generated dataset.

Samples: every annotated pole of the dataset's frames, seen through (a) the detector's own pole
box on it (the best same-class box at IoU >= ``min_iou``: the errors the refiner must undo) and
(b) ``jitters`` copies of its true box shifted and scaled at random (more of the hard cases:
offsets of up to ~half the box). Target: the true visible box. Loss: smooth L1 on the window's
normalised coordinates plus 1 - IoU. With verification (``verify``), also (c) every detector
pole box under ``min_iou`` with every annotated pole (where no pole is seen: inside a peg's hole,
on a tool's jaws, a ghost), with no box target; every sample is labelled "on a pole" when its box
has IoU >= ``min_iou`` with an annotated pole, and a binary cross-entropy on the verification
logit joins the loss. The last ``val_fraction`` of the frames are held out and the report gives,
on their detector boxes, the share at IoU >= 0.5 with the truth before and after refinement and,
with verification, the share of the boxes on poles and of those off them that the score filter
(``min_score`` 0.25 on the detector's score times the probability) keeps.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from common.boxes import iou_matrix, xywh_to_xyxy
from vision.box_refiner import POLE, REFINER_FILE, CropSpec, build_network, crops, save_refiner, to_window


def collect_samples(ds, split: str, detector, spec: CropSpec, rng: np.random.Generator, *,
                    min_iou: float = 0.25, jitters: int = 1, jitter_sigma: float = 0.2,
                    negatives: bool = False, progress: bool = True) -> dict:
    """{"x": uint8 (N, 4, S, S), "target": float32 (N, 4) window coordinates (the input box where
    there is none), "input": float32 (N, 4) window coordinates of the input box, "frame": int
    (N,), "from_detector": bool (N,), "has_target": bool (N,), "on_pole": float32 (N,) 1/0,
    "score": float32 (N,) the detector's score (NaN for jittered boxes)}; ``negatives``: also the
    detector's pole boxes on no annotated pole (module docstring, (c))."""
    import torch
    from tqdm import tqdm

    from common.images import read_rgb

    anns = ds.annotations_by_image(split)
    parts = {k: [] for k in ("x", "target", "input", "frame", "from_detector", "has_target", "on_pole", "score")}
    frames = ds.frames(split)
    for k, f in enumerate(tqdm(frames, desc="refiner samples", unit="frame", disable=not progress, mininterval=5)):
        gt = xywh_to_xyxy([a["bbox"] for a in anns.get(f.image_id, []) if a["category_id"] - 1 == POLE]).reshape(-1, 4)
        if not len(gt) and not negatives:
            continue
        rgb = read_rgb(f.image_path)
        dets = detector.predict(rgb)
        pole = dets.classes == POLE
        d, d_score = dets.boxes[pole].astype(np.float64), dets.scores[pole].astype(np.float64)
        iou = iou_matrix(d, gt) if len(d) and len(gt) else np.zeros((len(d), len(gt)))
        boxes, truths, scores, kind = [], [], [], []       # kind: 0 detector on a pole, 1 detector off, 2 jitter
        if len(d) and len(gt):
            best = iou.argmax(axis=0)
            for j in np.flatnonzero(iou.max(axis=0) >= min_iou):
                boxes.append(d[best[j]]), truths.append(gt[j]), scores.append(d_score[best[j]]), kind.append(0)
        if negatives:
            for i in np.flatnonzero(iou.max(axis=1, initial=0.0) < min_iou):
                boxes.append(d[i]), truths.append(d[i]), scores.append(d_score[i]), kind.append(1)
        wh = gt[:, 2:] - gt[:, :2]
        for _ in range(jitters if len(gt) else 0):
            centre = (gt[:, :2] + gt[:, 2:]) / 2 + rng.normal(0, jitter_sigma, (len(gt), 2)) * wh
            size = wh * np.exp(rng.normal(0, jitter_sigma, (len(gt), 2)))
            boxes.extend(np.hstack([centre - size / 2, centre + size / 2])), truths.extend(gt)
            scores.extend([np.nan] * len(gt)), kind.extend([2] * len(gt))
        if not boxes:
            continue
        boxes, truths, kind = np.asarray(boxes), np.asarray(truths), np.asarray(kind)
        # jittered boxes that slid off their pole are not on it either
        on_pole = (kind == 0) | ((kind == 2) & (_iou_rows(torch.from_numpy(boxes), torch.from_numpy(truths)).numpy() >= min_iou))
        x, windows = crops(rgb, boxes, spec)
        for name, value in (("x", x), ("target", to_window(truths, windows)), ("input", to_window(boxes, windows)),
                            ("frame", np.full(len(boxes), k)), ("from_detector", kind < 2),
                            ("has_target", kind != 1), ("on_pole", on_pole), ("score", scores)):
            parts[name].append(np.asarray(value))
    if not parts["x"] or not np.concatenate(parts["has_target"]).any():
        raise ValueError(f"{ds.root} split {split!r} has no annotated poles")
    out = {k: np.concatenate(v) for k, v in parts.items()}
    for name in ("target", "input", "on_pole", "score"):
        out[name] = out[name].astype(np.float32)
    return out | {"frames": len(frames)}


def _joined(parts: list[dict]) -> dict:
    """:func:`collect_samples`' dicts of several datasets as one, their frames numbered on."""
    if len(parts) == 1:
        return parts[0]
    offsets = np.cumsum([0] + [p["frames"] for p in parts[:-1]])
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k not in ("frame", "frames")}
    out["frame"] = np.concatenate([p["frame"] + o for p, o in zip(parts, offsets)])
    return out | {"frames": int(sum(p["frames"] for p in parts))}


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
          val_fraction: float = 0.15, verify: bool = False, progress: bool = True):
    """(network, report dict). Frames in the last ``val_fraction`` are the held-out set;
    ``verify``: train the verification logit too (``samples`` from ``collect_samples(...,
    negatives=True)``)."""
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    n_frames = int(samples["frame"].max()) + 1
    val = samples["frame"] >= int(round(n_frames * (1 - val_fraction)))
    tr = np.flatnonzero(~val)
    x = torch.from_numpy(samples["x"])
    y = torch.from_numpy(samples["target"])
    b = torch.from_numpy(samples["input"])
    has_target = torch.from_numpy(samples.get("has_target", np.ones(len(y), bool)))
    on_pole = torch.from_numpy(samples.get("on_pole", np.ones(len(y), np.float32)))
    net = build_network(samples["x"].shape[-1], verify)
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
            pred, logits = net(xb, bb)
            t = has_target[idx]
            loss = (torch.nn.functional.smooth_l1_loss(pred[t], yb[t], beta=0.02) * 10
                    + (1 - _iou_rows(pred[t], yb[t])).mean()) if t.any() else pred.sum() * 0
            if logits is not None:
                loss = loss + torch.nn.functional.binary_cross_entropy_with_logits(logits, on_pole[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
        report = evaluate(net, samples, val)
        history.append({"epoch": epoch + 1, "loss": total / len(tr), **report, "seconds": time.perf_counter() - t0})
        if progress:
            kept = (f"; score filter keeps on poles {report['on_pole_kept_before']:.3f} -> {report['on_pole_kept_after']:.3f}, "
                    f"off poles {report['off_pole_kept_before']:.3f} -> {report['off_pole_kept_after']:.3f}"
                    if verify else "")
            print(f"epoch {epoch + 1}/{epochs} loss {total / len(tr):.4f} held-out detector boxes at IoU>=0.5: "
                  f"{report['det_hit_before']:.3f} -> {report['det_hit_after']:.3f} (mean IoU "
                  f"{report['det_iou_before']:.3f} -> {report['det_iou_after']:.3f}){kept}", flush=True)
    return net, {"history": history, "train_samples": int(len(tr)), "val_samples": int(val.sum())}


def evaluate(net, samples: dict, which: np.ndarray) -> dict:
    """On ``which`` samples that came from the detector: share at IoU >= 0.5 and mean IoU with
    the truth, of the input box and of the refined one; with a verifying network, also the share
    of the boxes on poles and of those off them whose score passes the pole class's score filter
    (``min_score`` of the default vision/filters.yaml), the detector's score alone (before) and
    times the probability (after)."""
    import torch

    det = which & samples["from_detector"]
    with_target = det & samples.get("has_target", np.ones(len(det), bool))
    sel = np.flatnonzero(det)
    report = {"det_samples": int(with_target.sum()), "det_hit_before": 0.0, "det_hit_after": 0.0,
              "det_iou_before": 0.0, "det_iou_after": 0.0}
    if not len(sel):
        return report
    net.eval()
    with torch.inference_mode():
        outs = [net(torch.from_numpy(samples["x"][sel[s:s + 1024]]).float().div_(255.0),
                    torch.from_numpy(samples["input"][sel[s:s + 1024]])) for s in range(0, len(sel), 1024)]
    pred = torch.cat([o[0] for o in outs])
    t = torch.from_numpy(with_target[sel])
    if t.any():
        y = torch.from_numpy(samples["target"][sel][t.numpy()])
        before = _iou_rows(torch.from_numpy(samples["input"][sel][t.numpy()]), y)
        after = _iou_rows(pred[t], y)
        report |= {"det_hit_before": float((before >= 0.5).float().mean()),
                   "det_hit_after": float((after >= 0.5).float().mean()),
                   "det_iou_before": float(before.mean()), "det_iou_after": float(after.mean())}
    if outs[0][1] is not None:
        from vision.filters import FilterConfig

        min_score = FilterConfig.load().limits(POLE).min_score
        p = torch.sigmoid(torch.cat([o[1] for o in outs])).numpy()
        score, on = samples["score"][sel], samples["on_pole"][sel] > 0.5
        for name, rows in (("on_pole", on), ("off_pole", ~on)):
            n = max(int(rows.sum()), 1)
            report |= {f"{name}_samples": int(rows.sum()),
                       f"{name}_kept_before": float((score[rows] >= min_score).sum() / n),
                       f"{name}_kept_after": float((score[rows] * p[rows] >= min_score).sum() / n)}
    return report


def train_refiner(data: str | Path | list, out: str | Path, *, split: str = "train", seed: int = 0, epochs: int = 8,
                  lr: float = 2e-3, spec: CropSpec = CropSpec(), detector_weights: str | Path | None = None,
                  verify: bool = True, command: str = "", progress: bool = True) -> dict:
    """Collect samples from ``data`` (one dataset folder or a list of them, in order: the held-out
    frames are the last ones) with the detector (the shipped one by default), train (with the
    verification logit unless ``verify`` is false), and write ``out``/pole_refiner.pt (weights
    with their meta) and ``out``/train.json; returns the meta."""
    from common.dataset_format import open_dataset
    from common.files import atomic_write_json
    from vision.detector import Detector
    from vision.onnx_backend import sha256

    folders = [data] if isinstance(data, (str, Path)) else list(data)
    datasets = [open_dataset(d, split=split) for d in folders]        # every folder checked before any work
    detector = Detector(detector_weights, conf=0.1, refiner=None)      # it learns to correct the raw boxes
    rng = np.random.default_rng(seed)
    parts = [collect_samples(ds, split, detector, spec, rng, negatives=verify, progress=progress) for ds in datasets]
    samples = _joined(parts)
    net, report = train(samples, epochs=epochs, lr=lr, seed=seed, verify=verify, progress=progress)
    one = len(folders) == 1              # one dataset: the record's form before several were possible
    meta = {"crop": dict(spec.__dict__), "class": POLE, "verify": verify, "seed": seed, "epochs": epochs, "lr": lr,
            "data": str(folders[0]) if one else [str(d) for d in folders], "split": split,
            "data_seed": datasets[0].meta.get("seed") if one else [ds.meta.get("seed") for ds in datasets],
            "frames": samples["frames"],
            "detector": str(detector.weights), "detector_sha256": sha256(Path(detector.weights)),
            "detector_backend": detector.backend_in_use, "command": command, **report}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_refiner(net, meta, out / REFINER_FILE)
    atomic_write_json(out / "train.json", meta)
    return meta
