"""Quantize: int8 variants of a bundle (`eventad quantize`, docs/quantize.md).

Modules: ``options`` (QuantOptions), ``calibration`` (real clips through the runtime loop,
calibration readers), ``onnx_int8`` (QDQ static quantization), ``head_int8`` (the head's matrix
products), ``graph_int8`` (int8 LUTs / kernels and activation ranges), ``builder`` (candidate
bundles, comparisons, sensitivity, timings), ``accuracy`` (metrics deltas and the float
fallback), ``trt_check`` (TensorRT readiness, trtexec lines), ``report`` (quant_report.json/.md),
``quantizer`` (`quantize_bundle`, the whole command).
"""
