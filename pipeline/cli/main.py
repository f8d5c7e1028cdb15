"""The ``asap`` command line: one entry point, one module per command group.

Each command module exposes ``register(subparsers)``, which adds its parser and sets
``func`` to a callable ``(args) -> int`` (the exit code). Exit code 2 means bad input, with a
message on stderr naming the problem. This is the only module that imports every layer.
"""

from __future__ import annotations

import argparse
import sys

from pipeline.cli import calibrate, evaluate, generate, link, run, track, vision


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="asap",
        description="Perception-first vision for occluded surgical scenes (ASAP): synthetic "
        "RGB-D data, detection, tracking, pose and the delayed telesurgery loop.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    generate.register(sub)
    track.register(sub)
    evaluate.register(sub)
    vision.register(sub)
    calibrate.register(sub)
    link.register(sub)
    run.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("asap: interrupted; the outputs of this command are incomplete", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
