"""nerf-onnx export side: checkpoint -> ONNX (torch) and the torch-free runtime loader."""
