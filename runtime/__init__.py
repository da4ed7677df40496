"""Runtime: numpy + onnxruntime execution of a bundle. Never imports torch."""
