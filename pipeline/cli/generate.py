"""``asap generate peg|skin``: the synthetic RGB-D dataset generators' command line."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from pipeline.cli import recognition
from pipeline.cli.backend import add_backend_arguments, backend_problems


def _size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(-?\d+)\s*[xX]\s*(-?\d+)\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"size must look like 640x480, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _turbulence(text: str) -> tuple[float, float]:
    try:
        parts = [float(p) for p in text.split(":")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"turbulence must be a number or LOW:HIGH, got {text!r}") from None
    if len(parts) not in (1, 2):
        raise argparse.ArgumentTypeError(f"turbulence must be a number or LOW:HIGH, got {text!r}")
    return (parts[0], parts[-1])


def _add_common(p, *, sequence_help: str) -> None:
    """The flags every scene shares."""
    p.add_argument("--frames", type=int, required=True, help="number of frames (per sequence with --sequence)")
    p.add_argument("--out", type=Path, required=True, help="output dataset folder (must be empty or absent)")
    p.add_argument("--seed", type=int, default=0, help="seed of the run; frame i depends only on (seed, i)")
    p.add_argument("--size", type=_size, default=(640, 480), help="image size WxH")
    p.add_argument("--split", choices=("train", "val", "test"), default=None,
                   help="put every frame in this split (held-out sets); default: split by ratio")
    p.add_argument("--sequence", action="store_true", help=sequence_help)
    p.add_argument("--sequences", type=int, default=1, help="number of sequences with --sequence")
    p.add_argument("--workers", type=int, default=1, help="worker processes (output bytes do not depend on it)")
    add_backend_arguments(p, what="shards of frames")
    p.add_argument("--preview", action="store_true", help="write preview.png, a contact sheet to look at")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def register(sub) -> None:
    gen = sub.add_parser("generate", help="generate synthetic RGB-D datasets",
                         description="Generate synthetic RGB-D datasets with exact ground truth.")
    scenes = gen.add_subparsers(dest="scene", metavar="SCENE")
    scenes.required = True
    p = scenes.add_parser(
        "peg", help="peg-transfer board partly submerged in turbulent artificial blood",
        description="Render a peg-transfer board (12 poles, pegs, tool tips) in turbulent artificial "
        "blood with a RealSense-like depth model. Writes images, depth (uint16 mm), masks, YOLO "
        "labels, COCO annotations (RLE), per-frame poses, camera.json, data.yaml and meta.json.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    _add_common(p, sequence_help="render pick-and-place sequences (with MOTChallenge gt.txt) instead of independent frames")
    p.add_argument("--turbulence", type=_turbulence, default=(0.0, 1.0),
                   help="blood turbulence in [0, 1]: a value, or LOW:HIGH drawn per frame/sequence")
    p.add_argument("--config", type=Path, default=None, help="generator YAML (default synthetic/peg.yaml); keys left out keep the built-in defaults")
    p.set_defaults(func=run, task="peg")
    p = scenes.add_parser(
        "skin", help="a skin pad with three burns (eschar, inflamed rim) on a tissue bed, as a MuJoCo flex",
        description="Render a deformable skin sheet (a MuJoCo 2D flex) with three burned patches, a "
        "grasper and a blade, with the same depth model and writers as `generate peg` (classes tool, "
        "skin, burn; global ids 2-4). Independent frames pose the sheet kinematically (a lifted fold); "
        "--sequence simulates a debridement: grasp a burn, lift it, cut along its outline joint by "
        "joint, carry it away. poses/ also hold each burn's 3D centroid and boundary, and the sheet's vertices.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    _add_common(p, sequence_help="render simulated debridement sequences (with MOTChallenge gt.txt) instead of independent frames")
    p.add_argument("--blood", dest="turbulence", type=_turbulence, default=(0.0, 1.0),
                   help="amount of blood on the skin in [0, 1] (smears, pooling in cut wounds): a value, or LOW:HIGH")
    p.add_argument("--config", type=Path, default=None, help="skin generator YAML (default synthetic/skin.yaml); keys left out keep the built-in defaults")
    p.set_defaults(func=run, task="skin")
    recognition.register_generate(scenes)


def run(args: argparse.Namespace) -> int:
    from common.config import ConfigError, load_yaml
    from synthetic.config import DEFAULT_CONFIG, GeneratorConfig
    from synthetic.skin_config import DEFAULT_SKIN_CONFIG, SkinConfig
    from synthetic.generate import GenerateError, GenerateRequest, generate
    from common.parallel import BackendUnavailable, TaskFailed
    from synthetic.gl import GLBackendError

    problems = backend_problems(args)
    if problems:
        print(f"asap generate: error: {problems[0]}", file=sys.stderr)
        return 2
    try:
        if args.task == "skin":
            config = load_yaml(SkinConfig, args.config or DEFAULT_SKIN_CONFIG)
        else:
            config = load_yaml(GeneratorConfig, args.config or DEFAULT_CONFIG)
        req = GenerateRequest(out=args.out, frames=args.frames, seed=args.seed, turbulence=args.turbulence,
                              size=args.size, split=args.split, sequence=args.sequence,
                              sequences=args.sequences, workers=args.workers, backend=args.backend,
                              ray_address=args.ray_address, preview=args.preview, overwrite=args.overwrite,
                              progress=not args.quiet, config=config, task=args.task)
        meta = generate(req)
    except (GenerateError, ConfigError, GLBackendError, BackendUnavailable) as exc:
        print(f"asap generate: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. the disk filled up; the partial folder was removed
        print(f"asap generate: error while writing: {exc}", file=sys.stderr)
        return 1
    except TaskFailed as exc:  # a worker's shard failed for good; the partial folder was removed
        print(f"asap generate: error: {exc.with_traceback_text()}\n(nothing was written to {args.out})",
              file=sys.stderr)
        return 1
    splits = ", ".join(f"{k} {v['images']}" for k, v in meta["splits"].items())
    print(f"wrote {meta['frames']} frames to {args.out} ({splits}); seed {meta['seed']}")
    if args.preview:
        print(f"preview: {args.out / 'preview.png'}")
    return 0
