"""Camera images as the steps hold them: a centre square crop, area-resized to uint8 [3, size, size]."""

from __future__ import annotations

import numpy as np
import torch


def square_image(image: np.ndarray, size: int) -> np.ndarray:
    """Centre square crop of an [H, W, 3] uint8 image, area-resized to uint8 [3, size, size]."""
    height, width = image.shape[:2]
    side = min(height, width)
    top, left = (height - side) // 2, (width - side) // 2
    crop = np.ascontiguousarray(image[top : top + side, left : left + side].transpose(2, 0, 1))
    if side == size:
        return crop
    chw = torch.from_numpy(crop).unsqueeze(0).to(torch.float32)
    chw = torch.nn.functional.interpolate(chw, size=(size, size), mode="area")
    return chw.squeeze(0).round().clamp(0, 255).to(torch.uint8).numpy()
