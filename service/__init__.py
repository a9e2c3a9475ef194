"""LaserNet runtime: numpy pre- and post-processing around an ONNX network.

This package never imports torch. The training stage (``model_export``) imports the geometry
defined here, so serving and training share one definition of the range image, of the box
convention and of the post-processing.
"""

__version__ = "0.1.0"
