"""Synthetic data: traffic scenes and the v2e video-to-events model (numpy + OpenCV, no torch)."""
