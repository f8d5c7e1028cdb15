"""Dataset generation: plan units of work, render them in shards (in-process, a process pool,
or any cluster that can call :func:`render_shard`), then assemble the dataset files.

A *unit* is one frame (``FRAME``) or one sequence (``SEQUENCE``); its randomness comes from
``unit_rng(seed, kind, index)`` only, so the bytes written do not depend on the worker count
or on which machine rendered which shard. Shards are plain picklable dataclasses and
:func:`render_shard` is a top-level function that writes its frames under ``shard.root`` and
returns small :class:`FrameRecord` objects; the parent then writes COCO, MOT, ``data.yaml``
and, last, ``meta.json``. A Ray backend runs ``ray.get([ray.remote(render_shard).remote(s)
for s in shards])`` on a shared filesystem and calls :func:`assemble` the same way.
"""

from __future__ import annotations

import importlib.metadata
import math
import os
import platform
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.config import to_dict
from common.dataset_format import FORMAT_NAME, FORMAT_VERSION, SPLITS, dataset_problem
from common.files import atomic_write_json, output_folder_problem, remove_stale_partials
from common.parallel import BACKENDS, run_tasks
from common.classes import TASK_CATEGORIES, dataset_categories
from synthetic.config import GeneratorConfig
from synthetic.dataset import FrameRecord, make_dirs, write_coco, write_data_yaml, write_frame, write_mot
from synthetic.randomization import FRAME, SEQUENCE, SPLIT, unit_rng

MIN_SIZE, MAX_SIZE = 16, 4096


class GenerateError(ValueError):
    """Bad generation request (size, counts, turbulence, output folder); the message says which."""


MAX_FRAMES = 1_000_000     # per run


@dataclass(frozen=True)
class GenerateRequest:
    """What to generate. ``frames`` is the total count, or the length of each sequence.

    ``task`` picks the scene: "peg" (the peg board in blood; ``config`` a GeneratorConfig) or
    "skin" (burned skin; ``config`` a SkinConfig, and ``turbulence`` is the amount of blood on
    the skin in [0, 1] instead of the liquid's turbulence).
    """

    out: Path
    frames: int
    seed: int = 0
    turbulence: tuple[float, float] = (0.0, 1.0)   # fixed value when low == high
    size: tuple[int, int] = (640, 480)             # width, height
    split: str | None = None                       # every frame in this split; None = by ratio
    sequence: bool = False
    sequences: int = 1
    workers: int = 1                               # local processes, or Ray CPUs when starting a local Ray
    backend: str = "local"                         # "local" or "ray" (common.parallel)
    ray_address: str | None = None                 # a running Ray cluster (shared filesystem for out)
    preview: bool = False
    overwrite: bool = False
    progress: bool = True
    config: object = field(default_factory=GeneratorConfig)   # GeneratorConfig, or SkinConfig for task "skin"
    task: str = "peg"


@dataclass(frozen=True)
class Unit:
    kind: int          # FRAME or SEQUENCE
    index: int         # frame index, or sequence index
    split: str


@dataclass(frozen=True)
class Shard:
    """A batch of units for one worker call. Everything a remote worker needs is here."""

    root: str
    units: tuple[Unit, ...]
    seed: int
    turbulence: tuple[float, float]
    size: tuple[int, int]
    frames_per_sequence: int
    config: object
    task: str = "peg"


# ---------------------------------------------------------------------------- validation
def validate(req: GenerateRequest) -> None:
    """Raise :class:`GenerateError` naming the first problem with ``req``."""
    w, h = req.size
    if not (MIN_SIZE <= w <= MAX_SIZE and MIN_SIZE <= h <= MAX_SIZE):
        raise GenerateError(f"impossible image size --size {w}x{h}: width and height must lie in [{MIN_SIZE}, {MAX_SIZE}]")
    if req.frames < 1:
        raise GenerateError(f"--frames must be at least 1, got {req.frames}")
    if req.sequences < 1:
        raise GenerateError(f"--sequences must be at least 1, got {req.sequences}")
    if req.sequences > 1 and not req.sequence:
        raise GenerateError(f"--sequences {req.sequences} needs --sequence (without it --frames counts independent frames)")
    total = req.frames * (req.sequences if req.sequence else 1)
    if total > MAX_FRAMES:
        raise GenerateError(f"--frames {req.frames}" + (f" x --sequences {req.sequences}" if req.sequence else "")
                            + f" = {total} frames in one run; at most {MAX_FRAMES} (~28 h at 10 frames/s): "
                            "split the work into runs with different --seed")
    if req.sequence and req.frames < 2:
        raise GenerateError("a sequence needs at least 2 frames")
    if req.task not in TASK_CATEGORIES:
        raise GenerateError(f"unknown task {req.task!r}; one of {', '.join(TASK_CATEGORIES)}")
    from synthetic.skin_config import SkinConfig

    want = SkinConfig if req.task == "skin" else GeneratorConfig
    if not isinstance(req.config, want):
        raise GenerateError(f"task {req.task!r} needs a {want.__name__}, got {type(req.config).__name__}")
    if req.task == "peg" and req.sequence and req.config.board.n_pegs > 11:
        raise GenerateError("a pick-and-place sequence needs a free pole: board.n_pegs must be at most 11")
    lo, hi = req.turbulence
    amount = "--blood" if req.task == "skin" else "turbulence"
    if not (0.0 <= lo <= 1.0 and 0.0 <= hi <= 1.0 and math.isfinite(lo) and math.isfinite(hi)):
        raise GenerateError(f"{amount} must lie in [0, 1], got {lo:g}..{hi:g}")
    if lo > hi:
        raise GenerateError(f"{amount} range is reversed: {lo:g}..{hi:g}")
    if req.task == "skin":
        from synthetic.skin_randomization import sample_mesh

        try:   # burns that cannot be placed would otherwise fail in every worker
            sample_mesh(unit_rng(req.seed, SPLIT, 1), req.config)
        except ValueError as exc:
            raise GenerateError(f"skin config: {exc}") from None
    if req.workers < 1:
        raise GenerateError(f"--workers must be at least 1, got {req.workers}")
    if req.backend not in BACKENDS:
        raise GenerateError(f"--backend must be one of {', '.join(BACKENDS)}, got {req.backend!r}")
    if req.ray_address and req.backend != "ray":
        raise GenerateError("--ray-address needs --backend ray")
    if req.split is not None and req.split not in SPLITS:
        raise GenerateError(f"--split must be one of {', '.join(SPLITS)}, got {req.split!r}")
    if req.seed < 0:
        raise GenerateError(f"--seed must be non-negative, got {req.seed}")
    bad = output_folder_problem(req.out, overwrite=req.overwrite, marker="meta.json", what="dataset",
                                is_ours=lambda d: dataset_problem(d) is None)
    if bad:
        raise GenerateError(bad)
    out = Path(req.out)
    parent = out.resolve().parent
    existing = next((p for p in (parent, *parent.parents) if p.exists()), None)
    if existing is None or not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise GenerateError(f"cannot create or write the output folder {out} (no write access to {existing})")


# ---------------------------------------------------------------------------- planning
def assign_splits(n: int, seed: int, ratios: tuple[float, float, float]) -> list[str]:
    """Split of each of ``n`` units: a seeded permutation cut by ``ratios`` (train, val, test).

    A unit's content depends only on (seed, index); which split it lands in depends on ``n``
    too (exact proportions need the whole permutation). ``--split`` fixes it for held-out sets.
    """
    exact = np.asarray(ratios, float) * n
    counts = np.floor(exact).astype(int)
    # largest remainder: the frames left over go to the splits that lost most to the floor
    for i in np.argsort(-(exact - counts), kind="stable")[: n - counts.sum()]:
        counts[i] += 1
    n_train, n_val = int(counts[0]), int(counts[1])
    order = unit_rng(seed, SPLIT).permutation(n)
    split = ["test"] * n
    for rank, i in enumerate(order):
        split[i] = "train" if rank < n_train else ("val" if rank < n_train + n_val else "test")
    return split


def plan_units(req: GenerateRequest) -> list[Unit]:
    kind = SEQUENCE if req.sequence else FRAME
    n = req.sequences if req.sequence else req.frames
    splits = [req.split] * n if req.split else assign_splits(n, req.seed, req.config.dataset.split_ratios)
    return [Unit(kind, i, splits[i]) for i in range(n)]


def plan_shards(req: GenerateRequest, root: Path, units: list[Unit]) -> list[Shard]:
    # Frames: a few shards per worker, for balance and a lively progress bar; sequences: one each.
    per = 1 if req.sequence else max(1, min(16, math.ceil(len(units) / (4 * req.workers))))
    return [Shard(root=str(root), units=tuple(units[i:i + per]), seed=req.seed, turbulence=req.turbulence,
                  size=req.size, frames_per_sequence=req.frames, config=req.config, task=req.task)
            for i in range(0, len(units), per)]


# ---------------------------------------------------------------------------- rendering
_WORKER_CACHE: dict = {}   # per process: (config, size) -> (scene, renderer)


def _scene_for(config: GeneratorConfig, size: tuple[int, int]):
    from synthetic.peg_scene import PegBoardScene
    from synthetic.render import SceneRenderer

    key = (config, size)
    if key not in _WORKER_CACHE:
        for _, old in _WORKER_CACHE.values():
            old.close()
        _WORKER_CACHE.clear()
        scene = PegBoardScene(config, *size)
        _WORKER_CACHE[key] = (scene, SceneRenderer(scene))
    return _WORKER_CACHE[key]


def _skin_scene_for(config, size: tuple[int, int], mesh):
    """A SkinScene of ``mesh`` and this process's renderer, rebound to it (one GL context per
    process serves every mesh: the skin models share their assets)."""
    from synthetic.render import SceneRenderer
    from synthetic.skin_scene import SkinScene

    scene = SkinScene(config, mesh, *size)
    key = ("skin", config, size)
    if key not in _WORKER_CACHE:
        for _, old in _WORKER_CACHE.values():
            old.close()
        _WORKER_CACHE.clear()
        _WORKER_CACHE[key] = (None, SceneRenderer(scene))
    renderer = _WORKER_CACHE[key][1]
    renderer.rebind(scene)
    return scene, renderer


def _turbulence(rng: np.random.Generator, rng_range: tuple[float, float]) -> float:
    lo, hi = rng_range
    return float(lo) if lo == hi else float(rng.uniform(lo, hi))


def _render_one(shard: Shard, scene, renderer, state, turbulence: float, rng: np.random.Generator,
                record: FrameRecord) -> FrameRecord:
    from synthetic.depth_sensor import simulate_depth
    from synthetic.ground_truth import annotate
    from synthetic.peg_scene import CLOT, LIQUID

    cfg = shard.config
    if state is not None:
        scene.apply(state)
    layers = renderer.render()
    if shard.task == "skin":
        from synthetic.skin_truth import annotate_skin

        truths = annotate_skin(scene, layers)
        turbulence_of_liquid = 0.0    # no liquid surface; the blood is painted on the skin
    else:
        truths = annotate(scene, layers)
        turbulence_of_liquid = turbulence
    rgb = add_sensor_noise(layers.rgb, cfg.render.rgb_noise, rng)
    liquid = (layers.labels == LIQUID) | (layers.labels == CLOT)
    depth = simulate_depth(layers.depth, layers.rgb, liquid, turbulence_of_liquid, cfg.sensor, rng,
                           image_width=shard.size[0])
    state = scene.state
    camera = scene.camera_model(state.fovy_deg)
    write_frame(Path(shard.root), record, rgb=rgb, depth=depth, depth_clean=layers.depth, labels=layers.labels,
                truths=truths, camera_dict=camera.to_dict(), T_world_cam=state.T_world_cam,
                min_visible_pixels=cfg.dataset.min_visible_pixels, seed=shard.seed)
    return record


def add_sensor_noise(rgb: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Colour-camera noise: Gaussian, ``sigma`` in 8-bit units, drawn at half resolution and
    upsampled (demosaicing correlates neighbouring pixels; it is also 4x fewer draws)."""
    if sigma <= 0:
        return rgb
    import cv2

    h, w = rgb.shape[:2]
    small = rng.standard_normal(((h + 1) // 2, (w + 1) // 2, 3), dtype=np.float32)
    noise = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    noise *= np.float32(sigma * 1.4)   # linear upsampling lowers the std by about 1.4x
    noise += rgb
    return np.clip(noise, 0, 255, out=noise).astype(np.uint8)


def render_shard(shard: Shard) -> list[FrameRecord]:
    """Render and write every frame of ``shard``; returns one record per frame.

    Pure in its inputs: the same shard always writes the same bytes, wherever it runs.
    """
    if shard.task == "skin":
        return _render_skin_shard(shard)
    from synthetic.randomization import sample_frame_state
    from synthetic.sequence import PickAndPlace

    scene, renderer = _scene_for(shard.config, shard.size)
    W, H = shard.size
    records = []
    for unit in shard.units:
        if unit.kind == FRAME:
            rng = unit_rng(shard.seed, FRAME, unit.index)
            turb = _turbulence(rng, shard.turbulence)
            state, _ = sample_frame_state(rng, shard.config, turb, scene.pole_xy)
            rec = FrameRecord(unit.index, unit.split, W, H, turb, None, None)
            records.append(_render_one(shard, scene, renderer, state, turb, rng, rec))
        else:
            rng = unit_rng(shard.seed, SEQUENCE, unit.index)
            turb = _turbulence(rng, shard.turbulence)
            n = shard.frames_per_sequence
            task = PickAndPlace(rng, shard.config, turb, n, shard.config.dataset.sequence_fps, scene.pole_xy)
            for k in range(n):
                frame_rng = unit_rng(shard.seed, SEQUENCE, unit.index, k + 1)
                rec = FrameRecord(unit.index * n + k, unit.split, W, H, turb, unit.index, k)
                records.append(_render_one(shard, scene, renderer, task.state(k), turb, frame_rng, rec))
    return records


def _render_skin_shard(shard: Shard) -> list[FrameRecord]:
    """:func:`render_shard` for the skin task: a mesh (and model) per frame or per sequence."""
    from synthetic.skin_randomization import sample_mesh, sample_skin_frame
    from synthetic.skin_sequence import Debridement

    W, H = shard.size
    records = []
    for unit in shard.units:
        if unit.kind == FRAME:
            rng = unit_rng(shard.seed, FRAME, unit.index)
            blood = _turbulence(rng, shard.turbulence)
            mesh = sample_mesh(rng, shard.config)
            scene, renderer = _skin_scene_for(shard.config, shard.size, mesh)
            state = sample_skin_frame(rng, shard.config, mesh, blood)
            rec = FrameRecord(unit.index, unit.split, W, H, blood, None, None)
            records.append(_render_one(shard, scene, renderer, state, blood, rng, rec))
        else:
            rng = unit_rng(shard.seed, SEQUENCE, unit.index)
            blood = _turbulence(rng, shard.turbulence)
            mesh = sample_mesh(rng, shard.config)
            scene, renderer = _skin_scene_for(shard.config, shard.size, mesh)
            n = shard.frames_per_sequence
            task = Debridement(rng, shard.config, mesh, blood, n, shard.config.dataset.sequence_fps)
            for k, _state in enumerate(task.frames(scene)):
                frame_rng = unit_rng(shard.seed, SEQUENCE, unit.index, k + 1)
                rec = FrameRecord(unit.index * n + k, unit.split, W, H, blood, unit.index, k)
                # the scene already holds frame k (physics); nothing to apply
                records.append(_render_one(shard, scene, renderer, None, blood, frame_rng, rec))
    return records


def check_gl() -> None:
    """Fail early, in the parent, if no headless GL backend works (GLBackendError)."""
    from synthetic.gl import make_gl_context

    make_gl_context(16, 16).free()


# ---------------------------------------------------------------------------- assembly
def _versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("numpy", "mujoco", "opencv-python-headless", "pycocotools", "asap-vision"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def assemble(req: GenerateRequest, root: Path, records: list[FrameRecord]) -> dict:
    """Write the dataset-level files (COCO, MOT, camera, data.yaml, preview) and meta.json last."""
    from calibration.camera import PinholeCamera

    records = sorted(records, key=lambda r: r.index)
    present = [s for s in SPLITS if any(r.split == s for r in records)]
    categories = dataset_categories(req.task)
    counts = {}
    for split in present:
        recs = [r for r in records if r.split == split]
        write_coco(root, split, recs, req.seed, req.task)
        per_cat = {c: 0 for c in TASK_CATEGORIES[req.task]}
        for r in recs:
            for a in r.annotations:
                per_cat[categories[a["category_id"] - 1]] += 1
        counts[split] = {"images": len(recs), "annotations": per_cat}
    if req.sequence:
        for s in sorted({r.sequence for r in records}):
            write_mot(root, s, [r for r in records if r.sequence == s], req.config.dataset.sequence_fps)
    W, H = req.size
    PinholeCamera.from_fovy(req.config.camera.fovy_deg, W, H).save_json(root / "camera.json")
    write_data_yaml(root, present, categories)
    if req.preview:
        from synthetic.preview import write_preview

        write_preview(root, root / "preview.png")
    meta = {
        "format": FORMAT_NAME, "format_version": FORMAT_VERSION, "complete": True, "task": req.task,
        "seed": req.seed, "frames": len(records), "size": [W, H],
        "turbulence": list(req.turbulence), "split": req.split, "sequence": req.sequence,
        "sequences": req.sequences if req.sequence else 0,
        "frames_per_sequence": req.frames if req.sequence else 0,
        "splits": counts, "categories": {i: c for i, c in enumerate(categories)},
        **({"blood": list(req.turbulence)} if req.task == "skin" else {}),
        "config": to_dict(req.config), "versions": _versions(),
    }
    atomic_write_json(root / "meta.json", meta)
    return meta


def _publish(tmp: Path, out: Path) -> None:
    """Move the finished temp folder to ``out``, replacing an old one only at the very end."""
    if out.exists():
        if not any(out.iterdir()):
            out.rmdir()
        else:
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.rename(out, old)
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
            return
    os.rename(tmp, out)


def generate(req: GenerateRequest) -> dict:
    """Generate the dataset described by ``req``; returns the meta.json content.

    Raises:
        GenerateError: bad request. GLBackendError: no headless OpenGL.
    """
    from tqdm import tqdm

    validate(req)
    check_gl()
    out = Path(req.out).resolve()
    for stale in remove_stale_partials(out):
        print(f"removed {stale.name}, left by an earlier run that did not finish", file=sys.stderr)
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    units = plan_units(req)
    try:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            make_dirs(tmp, sorted({u.split for u in units}))
        except OSError as exc:
            raise GenerateError(f"cannot create the output folder next to {out}: {exc}") from exc
        shards = plan_shards(req, tmp, units)
        total = len(units) * (req.frames if req.sequence else 1)
        records: list[FrameRecord] = []
        # worker processes and Ray tasks get one llvmpipe thread each (measured: 1.6x instead of
        # 1.4x speed-up on 2 cores); one worker in this process keeps llvmpipe's own threads
        with tqdm(total=total, unit="frame", desc="generate", disable=not req.progress) as bar:
            for _, got in run_tasks(render_shard, shards, backend=req.backend, workers=min(req.workers, len(shards)),
                                    ray_address=req.ray_address, threads=1):
                records += got
                bar.update(len(got))
        meta = assemble(req, tmp, records)
        _publish(tmp, out)
        return meta
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
