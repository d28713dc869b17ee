"""The arrays the networks take: images resized to a network's input size, RGB-D stacked and scaled."""

from __future__ import annotations

import cv2
import numpy as np

from services.nav_types import DEPTH_MAX_M


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """size = (W, H)."""
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    return cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)


def rgbd_tensor_array(rgb: np.ndarray, depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(4, H, W) float32: RGB in [0, 1], depth / DEPTH_MAX_M."""
    r = resize_rgb(rgb, size).astype(np.float32) / 255.0
    d = resize_depth(depth, size).astype(np.float32) / DEPTH_MAX_M
    return np.concatenate([r.transpose(2, 0, 1), d[None]], axis=0)
