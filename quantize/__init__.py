"""Quantize: int8 variants of a bundle."""
