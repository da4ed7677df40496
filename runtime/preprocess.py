"""Frame preprocessing for the CNN: resize, scale, normalise, HWC -> NCHW (numpy + OpenCV).

x = (resize(rgb, (input_width, input_height), INTER_LINEAR) / 255 - mean) / std, as [1, 3, H, W] float32.
"""

from __future__ import annotations

import cv2
import numpy as np


def preprocess_frame(rgb: np.ndarray, input_height: int, input_width: int, mean, std) -> np.ndarray:
    """RGB uint8 [H, W, 3] -> normalised float32 [1, 3, input_height, input_width]."""
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB image [H, W, 3], got shape {rgb.shape}")
    img = cv2.resize(rgb, (input_width, input_height), interpolation=cv2.INTER_LINEAR)
    x = img.astype(np.float32) / 255.0
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])
