"""LaserNet runtime: numpy pre- and post-processing around an ONNX network.

This package never imports torch. The training stage (``model_export``) imports the geometry
defined here, so serving and training share one definition of the range image, of the box
convention and of the post-processing.
"""

__version__ = "0.1.0"

__all__ = ["Detection", "Detector", "DetectorSettings", "ModelError", "__version__"]


# The detector is exported lazily: importing ``service`` (the CLI, the range image tools) must not pay
# for onnxruntime, and a numpy-only install must still import the package.
def __getattr__(name: str) -> object:
    if name in ("Detector", "DetectorSettings"):
        from service import detector

        return getattr(detector, name)
    if name == "ModelError":
        from service.errors import ModelError

        return ModelError
    if name == "Detection":
        from service.detection import Detection

        return Detection
    raise AttributeError(f"module 'service' has no attribute {name!r}")
