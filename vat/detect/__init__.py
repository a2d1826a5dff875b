"""The detect stage (``vat detect``): :mod:`.detector` (the ONNX model and its pre- and
post-processing), :mod:`.decoders` (one function per model output layout), :mod:`.stage`
(the stage over a workspace or a folder of images)."""
from .decoders import DECODERS, decoder  # noqa: F401
from .detector import MAX_CANDIDATES, MAX_DETECTIONS, PAD_VALUE, SHIPPED_MODEL, Detector, model_path, nms  # noqa: F401
from .stage import DEFAULT_IMAGE_MODE, IMAGE_MODES, detect_images, detect_workspace  # noqa: F401
