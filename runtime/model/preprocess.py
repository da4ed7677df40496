"""Frame preprocessing for the CNN (numpy + OpenCV): the one place it is defined.

The published loader (EventAD dsec_data.py + buffers.format_data) feeds the ResNet
``cv2.resize(bgr, (W, H), INTER_CUBIC)`` as CHW ``float / 255`` with no mean/std. Our readers give
RGB frames, so with ``channel_order = "bgr"`` the channels are reversed first:

    x = (resize(order(rgb), (input_width, input_height), interp) / 255 - mean) / std  -> [1,3,H,W]

``interp`` is INTER_CUBIC (``resize = "cubic"``) or INTER_LINEAR (``"linear"``); the division and
the normalisation are float32, so with mean 0 / std 1 the result equals the published tensor
bit for bit. The ONNX image model takes this tensor as its input (it bakes no normalisation).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from eventad.runtime.core.config import ImageConfig
from eventad.runtime.core.errors import InputError

INTERPOLATION = {"cubic": cv2.INTER_CUBIC, "linear": cv2.INTER_LINEAR}
CHANNEL_ORDERS = ("bgr", "rgb")


def preprocess_frame(
    rgb: np.ndarray,
    input_height: int,
    input_width: int,
    mean: Sequence[float],
    std: Sequence[float],
    *,
    resize: str = "cubic",
    channel_order: str = "bgr",
    source: str = "frame",
) -> np.ndarray:
    """RGB uint8 [H, W, 3] -> float32 [1, 3, input_height, input_width] (module docstring).

    Defaults are the published ones (INTER_CUBIC, BGR). A frame that is not [H, W, 3] uint8, or
    an unknown ``resize`` / ``channel_order``, raises `InputError` naming ``source``.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError(
            source,
            "",
            field="frame",
            expected="uint8 RGB [H, W, 3]",
            got=f"{rgb.dtype} {rgb.shape}",
        )
    if resize not in INTERPOLATION:
        raise InputError(
            source, "", field="image.resize", expected="'cubic' or 'linear'", got=resize
        )
    if channel_order not in CHANNEL_ORDERS:
        raise InputError(
            source, "", field="image.channel_order", expected="'bgr' or 'rgb'", got=channel_order
        )
    img = np.ascontiguousarray(rgb[..., ::-1]) if channel_order == "bgr" else rgb
    img = cv2.resize(img, (input_width, input_height), interpolation=INTERPOLATION[resize])
    x = img.astype(np.float32) / np.float32(255.0)
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def preprocess_image(rgb: np.ndarray, image: ImageConfig, source: str = "frame") -> np.ndarray:
    """`preprocess_frame` with every setting from the config's ``[image]`` table."""
    return preprocess_frame(
        rgb,
        image.input_height,
        image.input_width,
        image.mean,
        image.std,
        resize=image.resize,
        channel_order=image.channel_order,
        source=source,
    )
