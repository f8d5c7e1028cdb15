"""Our trained detector's features as a frozen backbone for torchvision's Mask R-CNN.

Mask R-CNN from scratch does not converge on two CPU cores in any useful time (one epoch of a
MobileNetV3 backbone: 42 min for peg mask AP50 0.19). The YOLO detector, though, has already
learned what pegs, poles and tool tips look like under blood on this data. ``DetectorBackbone``
runs the detector's layers up to its Detect head (Conv+BN fused, frozen, always in eval mode)
and hands the three neck outputs it feeds to Detect (strides 8, 16, 32) to a trainable
torchvision ``FeaturePyramidNetwork``; Mask R-CNN's RPN and RoI heads train on top. Nothing of
the detector is updated, so a training step costs one detector forward pass plus the heads.

The segmenter's checkpoint keeps the detector layers' weights (so it does not depend on which
detector is installed later); ``detector_layers(config=...)`` rebuilds their structure from the
model config kept in the checkpoint's meta.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path


def _import_nn():
    from vision.torch_env import import_torch

    torch = import_torch()
    return torch, torch.nn


def detector_layers(weights: str | Path | None = None, *, config: dict | None = None):
    """The fused layers of a detector, from its weights or (structure only) from its model
    config (the parsed model YAML that ``DetectorBackbone.config`` keeps).

    Returns ``(layers, taps, config)``: an ``nn.ModuleList`` of every layer before the Detect
    head, the indices of the layers Detect reads (e.g. ``[23, 19, 15]``: strides 8, 16, 32), and
    the model config."""
    from vision.ultralytics_env import import_ultralytics

    _, nn = _import_nn()
    import_ultralytics()
    if weights is not None:
        from vision.detector import load_yolo

        model = load_yolo(Path(weights)).model.float()
    else:
        from ultralytics.nn.tasks import DetectionModel

        from vision.detector import CLASS_NAMES

        if config is None:
            raise ValueError("detector_layers needs the detector's weights or its model config")
        # the class count the detector was trained with (its config records it; peg's 3 else)
        model = DetectionModel(cfg=dict(config), nc=int(config.get("nc") or len(CLASS_NAMES)), verbose=False)
    model.fuse(verbose=False)  # Conv+BN -> Conv: no batch statistics to keep frozen
    head = model.model[-1]
    return nn.ModuleList(list(model.model)[:-1]), [int(i) for i in head.f], dict(model.yaml)


def _make_backbone_class():
    """The ``DetectorBackbone`` class; built on first use, because its base class is torch's
    ``nn.Module`` and importing torch (with :func:`vision.torch_env.import_torch`'s triton
    guard) must not happen when this module is merely imported."""
    _, nn = _import_nn()

    class DetectorBackbone(nn.Module):
        """Frozen detector layers + a trainable FPN; the interface torchvision's detection models want.

        ``forward(x)`` takes a float batch (B, 3, H, W) in 0..1 (RGB, as the detector was trained;
        H and W multiples of 32) and returns an ``OrderedDict`` of feature maps "0" (stride 8),
        "1" (16), "2" (32) and "pool" (64), each with ``out_channels`` channels.
        """

        def __init__(self, layers, taps: list[int], config: dict, *, out_channels: int = 128) -> None:
            torch, nn = _import_nn()
            from torchvision.ops import FeaturePyramidNetwork
            from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

            super().__init__()
            self.layers = layers
            self.froms = [m.f for m in layers]     # each layer's input: -1 (previous) or layer indices
            self.taps = list(taps)
            self.config = config                   # the detector's model YAML, to rebuild this structure
            for p in self.layers.parameters():
                p.requires_grad_(False)
            self.layers.eval()
            with torch.no_grad():
                shapes = [f.shape for f in self._detector_features(torch.zeros(1, 3, 64, 64))]
            # finest map first, as the FPN and the RoI pools expect
            self.order = sorted(range(len(shapes)), key=lambda k: -shapes[k][-1])
            self.fpn = FeaturePyramidNetwork([shapes[k][1] for k in self.order], out_channels,
                                             extra_blocks=LastLevelMaxPool())
            self.out_channels = out_channels

        def _detector_features(self, x):
            outputs = []
            for layer, src in zip(self.layers, self.froms):
                if src != -1:
                    x = outputs[src] if isinstance(src, int) else [x if j == -1 else outputs[j] for j in src]
                x = layer(x)
                outputs.append(x)
            return [outputs[i] for i in self.taps]

        def train(self, mode: bool = True):
            super().train(mode)
            self.layers.eval()     # frozen: never in training mode
            return self

        def detector_maps(self, x):
            """The frozen detector layers' feature maps of ``x`` (B, 3, H, W) in 0..1, in its
            Detect head's order (what the FPN reads, ``self.order`` sorting them)."""
            torch, _ = _import_nn()
            with torch.no_grad():
                return self._detector_features(x)

        def forward(self, x):
            feats = self.detector_maps(x)
            return self.fpn(OrderedDict((str(n), feats[k]) for n, k in enumerate(self.order)))

    return DetectorBackbone


def __getattr__(name: str):
    # PEP 562: ``from vision.detector_backbone import DetectorBackbone`` builds the class then
    if name == "DetectorBackbone":
        cls = _make_backbone_class()
        globals()[name] = cls
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
