"""Export (torch): reference model, checkpoints, ONNX export, LUT baking, bundle writing."""
