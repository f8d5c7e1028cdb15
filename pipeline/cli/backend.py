"""The ``--backend local|ray`` and ``--ray-address`` flags that every scale-out command shares."""

from __future__ import annotations

import argparse


def add_backend_arguments(p: argparse.ArgumentParser, *, what: str) -> None:
    """``--backend`` and ``--ray-address`` on ``p``; ``what`` names the tasks (e.g. "shards of frames")."""
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help=f"where the {what} run: local worker processes (--workers) or Ray tasks, on a local "
                        "Ray instance with --workers CPUs or on the cluster at --ray-address (the output "
                        "does not depend on it; needs the [ray] extra)")
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="with --backend ray: a running cluster (`auto`, or HEAD_IP:6379 from `ray start --head`); "
                        "the output folder must be on a filesystem every node shares")


def backend_problems(args) -> list[str]:
    """What is wrong with the backend flags (empty when nothing), checked before any work."""
    problems = []
    if args.ray_address and args.backend != "ray":
        problems.append("--ray-address needs --backend ray")
    if args.backend == "ray":
        from common.parallel import BackendUnavailable, import_ray

        try:
            import_ray()
        except BackendUnavailable as exc:
            problems.append(str(exc))
    return problems
