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

The tool refiner (``cls`` TOOL) is trained the same way on the tool tips, with three
differences: its samples are every one of the detector's best tool boxes a frame (not only the
best one on each tip: at run time it judges them all, and NMS keeps one), down to a score of
0.001 (the tips at rings score that low); the network reads the detector's score; and its
probability is the box's new score.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from common.boxes import iou_matrix, xywh_to_xyxy
from vision.box_refiner import CLASS_NAMES, POLE, REFINER_FILES, CropSpec, best_rows, build_network, crops, \
    save_refiner, score_feature, to_window


def collect_samples(ds, split: str, detector, spec: CropSpec, rng: np.random.Generator, *, cls: int = POLE,
                    min_iou: float = 0.25, jitters: int = 1, jitter_sigma: float = 0.2, negatives: bool = False,
                    every_box: bool = False, max_candidates: int = 0, progress: bool = True) -> dict:
    """{"x": uint8 (N, 4, S, S), "target": float32 (N, 4) window coordinates (the input box where
    there is none), "input": float32 (N, 4) window coordinates of the input box, "frame": int
    (N,), "from_detector": bool (N,), "has_target": bool (N,), "positive": float32 (N,) 1/0 (the
    box lies on an object of class ``cls``), "score": float32 (N,) the detector's score (NaN for
    jittered boxes)}; ``negatives``: also the detector's boxes on no annotated object (module
    docstring, (c)); ``every_box``: every detector box at IoU >= ``min_iou`` with an object is a
    sample with that object's box as target (else only the best one on each object);
    ``max_candidates``: only the class's best-scored detector boxes of a frame (0: all)."""
    import torch
    from tqdm import tqdm

    from common.images import read_rgb

    anns = ds.annotations_by_image(split)
    parts = {k: [] for k in ("x", "target", "input", "frame", "from_detector", "has_target", "positive", "score")}
    frames = ds.frames(split)
    for k, f in enumerate(tqdm(frames, desc="refiner samples", unit="frame", disable=not progress, mininterval=5)):
        gt = xywh_to_xyxy([a["bbox"] for a in anns.get(f.image_id, []) if a["category_id"] - 1 == cls]).reshape(-1, 4)
        if not len(gt) and not negatives:
            continue
        rgb = read_rgb(f.image_path)
        dets = detector.predict(rgb)
        mine = best_rows(dets, cls, max_candidates) if max_candidates else np.flatnonzero(dets.classes == cls)
        d, d_score = dets.boxes[mine].astype(np.float64), dets.scores[mine].astype(np.float64)
        iou = iou_matrix(d, gt) if len(d) and len(gt) else np.zeros((len(d), len(gt)))
        boxes, truths, scores, kind = [], [], [], []       # kind: 0 detector on an object, 1 detector off, 2 jitter
        if len(d) and len(gt):
            if every_box:
                pairs = [(i, iou[i].argmax()) for i in np.flatnonzero(iou.max(axis=1) >= min_iou)]
            else:
                best = iou.argmax(axis=0)
                pairs = [(best[j], j) for j in np.flatnonzero(iou.max(axis=0) >= min_iou)]
            for i, j in pairs:
                boxes.append(d[i]), truths.append(gt[j]), scores.append(d_score[i]), kind.append(0)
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
        # jittered boxes that slid off their object are not on it either
        positive = (kind == 0) | ((kind == 2) & (_iou_rows(torch.from_numpy(boxes), torch.from_numpy(truths)).numpy() >= min_iou))
        x, windows = crops(rgb, boxes, spec)
        for name, value in (("x", x), ("target", to_window(truths, windows)), ("input", to_window(boxes, windows)),
                            ("frame", np.full(len(boxes), k)), ("from_detector", kind < 2),
                            ("has_target", kind != 1), ("positive", positive), ("score", scores)):
            parts[name].append(np.asarray(value))
    if not parts["x"] or not np.concatenate(parts["has_target"]).any():
        raise ValueError(f"{ds.root} split {split!r} has no annotated {CLASS_NAMES[cls]}s")
    out = {k: np.concatenate(v) for k, v in parts.items()}
    for name in ("target", "input", "positive", "score"):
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
          val_fraction: float = 0.15, verify: bool = False, score_input: bool = False, cls: int = POLE,
          progress: bool = True):
    """(network, report dict). Frames in the last ``val_fraction`` are the held-out set;
    ``verify``: train the verification logit too (``samples`` from ``collect_samples(...,
    negatives=True)``); ``score_input``: the network reads the detector's score (jittered boxes,
    which have none, get one drawn log-uniform in [0.001, 1], so that the image has to decide);
    ``cls``: the class the samples are of (the report's score filter)."""
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    score_in = None
    if score_input:
        filled = samples["score"].copy()
        blank = np.isnan(filled)
        filled[blank] = 10.0 ** rng.uniform(-3, 0, int(blank.sum()))
        score_in = torch.from_numpy(score_feature(filled))
    n_frames = int(samples["frame"].max()) + 1
    val = samples["frame"] >= int(round(n_frames * (1 - val_fraction)))
    tr = np.flatnonzero(~val)
    x = torch.from_numpy(samples["x"])
    y = torch.from_numpy(samples["target"])
    b = torch.from_numpy(samples["input"])
    has_target = torch.from_numpy(samples.get("has_target", np.ones(len(y), bool)))
    positive = torch.from_numpy(samples.get("positive", np.ones(len(y), np.float32)))
    net = build_network(samples["x"].shape[-1], verify, score_input)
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
            pred, logits = net(xb, bb, *(() if score_in is None else (score_in[idx],)))
            t = has_target[idx]
            loss = (torch.nn.functional.smooth_l1_loss(pred[t], yb[t], beta=0.02) * 10
                    + (1 - _iou_rows(pred[t], yb[t])).mean()) if t.any() else pred.sum() * 0
            if logits is not None:
                loss = loss + torch.nn.functional.binary_cross_entropy_with_logits(logits, positive[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
        report = evaluate(net, samples, val, cls=cls)
        history.append({"epoch": epoch + 1, "loss": total / len(tr), **report, "seconds": time.perf_counter() - t0})
        if progress:
            name = CLASS_NAMES[cls]
            kept = (f"; score filter keeps on {name}s {report[f'on_{name}_kept_before']:.3f} -> "
                    f"{report[f'on_{name}_kept_after']:.3f}, off {name}s {report[f'off_{name}_kept_before']:.3f} -> "
                    f"{report[f'off_{name}_kept_after']:.3f}" if verify else "")
            print(f"epoch {epoch + 1}/{epochs} loss {total / len(tr):.4f} held-out detector boxes at IoU>=0.5: "
                  f"{report['det_hit_before']:.3f} -> {report['det_hit_after']:.3f} (mean IoU "
                  f"{report['det_iou_before']:.3f} -> {report['det_iou_after']:.3f}){kept}", flush=True)
    return net, {"history": history, "train_samples": int(len(tr)), "val_samples": int(val.sum())}


def evaluate(net, samples: dict, which: np.ndarray, *, cls: int = POLE) -> dict:
    """On ``which`` samples that came from the detector: share at IoU >= 0.5 and mean IoU with
    the truth, of the input box and of the refined one; with a verifying network, also the share
    of the boxes on objects of ``cls`` and of those off them whose score passes the class's score
    filter (``min_score`` of the default vision/filters.yaml): the detector's score alone (before)
    and the new score (after: times the probability, or the probability when the network reads
    the scores). Keys ``on_<class>_*`` and ``off_<class>_*`` (``on_pole_kept_after``...)."""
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
                    torch.from_numpy(samples["input"][sel[s:s + 1024]]),
                    *((torch.from_numpy(score_feature(samples["score"][sel[s:s + 1024]])),) if net.score_input else ()))
                for s in range(0, len(sel), 1024)]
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

        min_score = FilterConfig.load().limits(cls).min_score
        p = torch.sigmoid(torch.cat([o[1] for o in outs])).numpy()
        score, on = samples["score"][sel], samples["positive"][sel] > 0.5
        new = p if net.score_input else score * p
        for name, rows in ((f"on_{CLASS_NAMES[cls]}", on), (f"off_{CLASS_NAMES[cls]}", ~on)):
            n = max(int(rows.sum()), 1)
            report |= {f"{name}_samples": int(rows.sum()),
                       f"{name}_kept_before": float((score[rows] >= min_score).sum() / n),
                       f"{name}_kept_after": float((new[rows] >= min_score).sum() / n)}
    return report


#: the tool refiner's candidates: the detector's tool boxes down to this score, the best of them a frame
TOOL_CANDIDATE_CONF = 0.001
TOOL_MAX_CANDIDATES = 16
#: ... and its NMS on the refined boxes (0.4 against the detector's 0.6 halved the full stack's tool
#: false positives on the development seed 9808: refined duplicates of one tip; README, "Tool tip second stage")
TOOL_NMS_IOU = 0.4


def train_refiner(data: str | Path | list, out: str | Path, *, split: str = "train", seed: int = 0, epochs: int = 8,
                  lr: float = 2e-3, spec: CropSpec = CropSpec(), detector_weights: str | Path | None = None,
                  verify: bool = True, cls: int = POLE, command: str = "", progress: bool = True) -> dict:
    """Collect samples from ``data`` (one dataset folder or a list of them, in order: the held-out
    frames are the last ones) with the detector (the shipped one by default), train (with the
    verification logit unless ``verify`` is false), and write ``out``/<class>_refiner.pt (weights
    with their meta) and ``out``/train.json; returns the meta.

    ``cls`` POLE: the detector's boxes at conf 0.1, the best one on each pole, the score
    multiplied. TOOL: its :data:`TOOL_MAX_CANDIDATES` best tool boxes a frame down to
    :data:`TOOL_CANDIDATE_CONF`, every one a sample, the network reading their scores and its
    probability replacing them (``rescore`` "replace"; needs ``verify``)."""
    from common.dataset_format import open_dataset
    from common.files import atomic_write_json
    from vision.detector import Detector
    from vision.onnx_backend import sha256

    if cls not in CLASS_NAMES:
        raise ValueError(f"a refiner is for class {' or '.join(f'{k} ({v})' for k, v in CLASS_NAMES.items())}, got {cls}")
    tool = cls != POLE
    if tool and not verify:
        raise ValueError("the tool refiner rescores its candidates: it needs verification (drop --no-verify)")
    folders = [data] if isinstance(data, (str, Path)) else list(data)
    datasets = [open_dataset(d, split=split) for d in folders]        # every folder checked before any work
    # it learns to correct the raw boxes
    detector = Detector(detector_weights, conf=TOOL_CANDIDATE_CONF if tool else 0.1, refiner=None)
    rng = np.random.default_rng(seed)
    parts = [collect_samples(ds, split, detector, spec, rng, cls=cls, negatives=verify, every_box=tool,
                             max_candidates=TOOL_MAX_CANDIDATES if tool else 0, progress=progress)
             for ds in datasets]
    samples = _joined(parts)
    net, report = train(samples, epochs=epochs, lr=lr, seed=seed, verify=verify, score_input=tool, cls=cls,
                        progress=progress)
    one = len(folders) == 1              # one dataset: the record's form before several were possible
    meta = {"crop": dict(spec.__dict__), "class": cls, "verify": verify, "seed": seed, "epochs": epochs, "lr": lr,
            "data": str(folders[0]) if one else [str(d) for d in folders], "split": split,
            "data_seed": datasets[0].meta.get("seed") if one else [ds.meta.get("seed") for ds in datasets],
            "frames": samples["frames"],
            "detector": str(detector.weights), "detector_sha256": sha256(Path(detector.weights)),
            "detector_backend": detector.backend_in_use, "command": command, **report}
    if tool:
        meta |= {"rescore": "replace", "candidate_conf": TOOL_CANDIDATE_CONF, "max_candidates": TOOL_MAX_CANDIDATES,
                 "nms_iou": TOOL_NMS_IOU}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_refiner(net, meta, out / REFINER_FILES[cls])
    atomic_write_json(out / "train.json", meta)
    return meta
