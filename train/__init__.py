"""nerf-onnx training side: the torch reference implementation of every formula."""

__version__ = "0.1.0"
