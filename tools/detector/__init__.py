"""LiteDet: vat's container detector fine-tuned from ImageNet weights (issue 16).

One idea per module:

* :mod:`.backbone`    EfficientNet-Lite0 with the packaged ImageNet weights, three feature taps
* :mod:`.net`         the neck (FPN to stride 8; a stride-4 level with ``--stride 4``) and TTFNet-style heads
* :mod:`.photometric` strong photometric augmentation
* :mod:`.fisheye`     real photos warped through the Spot CAM+ fisheye model
* :mod:`.paste`       copy-paste between real photos and simulated views
* :mod:`.data`        the sample mix and the held-out split it honours
* :mod:`.train`       the training loop (seeded, time-budgeted, periodic checkpoints)
* :mod:`.export`      ONNX export with the same output contract as ContainerNet
* :mod:`.compare`     several models scored side by side (surveys with truth, held-out photos)

``python -m tools.detector train|export|compare ...`` (``tools/train_detector.py render`` makes the
simulated views).  Targets, losses, the decoding and the render code are shared with
``tools/train_detector.py``, imported here as :data:`td`.
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _load_td():
    if "train_detector" in sys.modules:
        return sys.modules["train_detector"]
    spec = importlib.util.spec_from_file_location("train_detector", ROOT / "tools" / "train_detector.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["train_detector"] = mod
    spec.loader.exec_module(mod)
    return mod


td = _load_td()
