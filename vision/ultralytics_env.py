"""Run ultralytics fully offline, arranged by our code rather than by the user.

Ultralytics reads its environment when first imported: it checks whether it is online, may
pip-install missing requirements, and fetches Arial.ttf when it draws training plots. Before the
first import we set ``YOLO_OFFLINE=1``, ``YOLO_AUTOINSTALL=False`` and a private
``YOLO_CONFIG_DIR`` holding a local font (matplotlib's DejaVuSans), so train/val/predict make
no network call. Nothing happens at import of this module; call :func:`import_ultralytics`.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from types import ModuleType

from common.files import cache_dir


def config_dir() -> Path:
    """The private ultralytics settings folder (``$ASAP_CACHE/ultralytics``, common.files.cache_dir)."""
    return cache_dir("ultralytics")


def _prepare_font(cfg: Path) -> None:
    target = cfg / "Ultralytics" / "Arial.ttf"
    if target.exists():
        return
    import matplotlib

    font = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_suffix(".tmp")
    shutil.copyfile(font, tmp)
    os.replace(tmp, target)
    # ultralytics also looks for the font beside its settings file
    for extra in (cfg / "Arial.ttf",):
        if not extra.exists():
            shutil.copyfile(font, extra)


def import_ultralytics() -> ModuleType:
    """Import ultralytics with the offline settings above; returns the module."""
    cfg = config_dir()
    cfg.mkdir(parents=True, exist_ok=True)
    os.environ["YOLO_OFFLINE"] = "1"
    os.environ["YOLO_AUTOINSTALL"] = "False"
    os.environ.setdefault("YOLO_CONFIG_DIR", str(cfg))
    os.environ.setdefault("YOLO_VERBOSE", "False")
    _prepare_font(Path(os.environ["YOLO_CONFIG_DIR"]))
    from vision.torch_env import import_torch

    import_torch()
    import ultralytics

    settings = ultralytics.utils.SETTINGS
    # no analytics, no logger integrations (each may try the network)
    quiet = {k: False for k in ("sync", "hub", "wandb", "mlflow", "comet", "clearml", "tensorboard",
                                "dvc", "neptune", "raytune") if k in settings}
    if any(settings.get(k) for k in quiet):
        settings.update(quiet)
    return ultralytics
