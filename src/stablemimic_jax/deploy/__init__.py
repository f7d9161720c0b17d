"""The deployable actor: ONNX export."""
