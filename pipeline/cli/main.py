"""The ``asap`` command line: one entry point, one module per command group.

Each command module exposes ``register(subparsers)``, which adds its parser and sets
``func`` to a callable ``(args) -> int`` (the exit code). Exit code 2 means bad input, with a
message on stderr naming the problem. This is the only module that imports every layer.
"""

from __future__ import annotations

import argparse
import signal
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


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process is so that it unwinds like Ctrl-C: every command's
    clean-up of its partial outputs runs (``except BaseException`` / ``finally``)."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt as exc:
        what = "terminated" if isinstance(exc, Terminated) else "interrupted"
        print(f"asap: {what}; the outputs of this command are incomplete", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
