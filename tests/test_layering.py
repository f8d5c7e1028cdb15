"""Imports only point down the layers (README, "Layout"; docs/ARCHITECTURE.md): a module may
import its own package and the packages listed for it here, nothing above. ``vision`` never
imports ``synthetic`` (a real camera can replace the renderer); nothing but the command line
imports ``pipeline.cli``."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BELOW = {
    "common": set(),
    "calibration": {"common"},
    "tracking": {"common"},
    "synthetic": {"common", "calibration"},
    "vision": {"common", "calibration", "tracking"},
    "pipeline": {"common", "calibration", "tracking", "vision", "synthetic"},
    "evaluation": {"common", "calibration", "tracking", "vision", "synthetic", "pipeline"},
    "pipeline.cli": {"common", "calibration", "tracking", "vision", "synthetic", "pipeline", "evaluation"},
}


def _layer(module: str) -> str:
    return "pipeline.cli" if module == "pipeline.cli" or module.startswith("pipeline.cli.") else module.split(".")[0]


def test_imports_only_point_down():
    wrong = []
    packages = sorted({layer.split(".")[0] for layer in BELOW})
    for path in sorted(p for pkg in packages for p in (ROOT / pkg).rglob("*.py")):
        rel = path.relative_to(ROOT)
        here = _layer(".".join(rel.with_suffix("").parts))
        for node in ast.walk(ast.parse(path.read_text(), str(rel))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else []
            for name in names:
                there = _layer(name)
                if there in BELOW and there != here and there not in BELOW[here]:
                    wrong.append(f"{rel}:{node.lineno} ({here}) imports {name} ({there})")
    assert not wrong, "\n".join(wrong)


def test_training_code_is_imported_only_by_the_command_line_and_the_tests():
    """Inference and the loop never load training code (issue 11): ``vision.training`` is
    imported by ``pipeline.cli`` (``asap train ...``) and by itself only."""
    wrong = []
    for pkg in sorted({layer.split(".")[0] for layer in BELOW}):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT)
            module = ".".join(rel.with_suffix("").parts)
            if module.startswith(("vision.training", "pipeline.cli")):
                continue
            for node in ast.walk(ast.parse(path.read_text(), str(rel))):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module] if isinstance(node, ast.ImportFrom) and node.module else []
                wrong += [f"{rel}:{node.lineno} imports {n}" for n in names if n.startswith("vision.training")]
    assert (ROOT / "vision" / "training" / "detector.py").is_file()
    assert not wrong, "\n".join(wrong)
