"""onnx/: onnxruntime sessions and the CPU QDQ rewrite. Rooms and what each may import:
docs/architecture.md.
"""
