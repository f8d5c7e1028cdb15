"""The ``asap`` command line: one entry point, one module per command group.

Each command module exposes ``register(subparsers)``, which adds its parser and sets
``func`` to a callable ``(args) -> int`` (the exit code). Exit code 2 means bad input, with a
message on stderr naming the problem. This is the only module that imports every layer.
"""

from __future__ import annotations

import argparse
import re
import signal
import sys

from pipeline.cli import calibrate, evaluate, generate, link, run, track, vision
from vision.torch_env import passive_openmp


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


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--size -160x120`` as ``--size=-160x120``: argparse takes a value that starts with
    "-" (and is not a plain number) for an option and says only "expected one argument";
    joined, the value reaches the option's own check, whose message names what is valid."""
    out: list[str] = []
    for tok in argv:
        if out and out[-1].startswith("--") and "=" not in out[-1] and re.match(r"-\.?\d", tok):
            out[-1] = f"{out[-1]}={tok}"
        else:
            out.append(tok)
    return out


def main(argv: list[str] | None = None) -> int:
    passive_openmp()        # before any command imports torch (vision/torch_env.py says why)
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        return int(args.func(args) or 0)
    except (IsADirectoryError, NotADirectoryError, FileNotFoundError, PermissionError) as exc:
        # a path the user gave that cannot be used, met where no command checked it first
        print(f"asap {args.command}: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        what = "terminated" if isinstance(exc, Terminated) else "interrupted"
        print(f"asap: {what}; the outputs of this command are incomplete", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
