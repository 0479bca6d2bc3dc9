"""Image augmentation of training batches: DrQ's random shift (Kostrikov et al. 2021, "Image augmentation is
all you need"), the regulariser image-based value learning uses when data are few."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from opere_rl.keys import MAP_IMAGE, NEXT, PIXELS

#: The image keys a batch is shifted at where it holds them: the camera and the map, at s and at s′.
IMAGE_KEYS: tuple[NestedKey, ...] = (PIXELS, MAP_IMAGE, (NEXT, PIXELS), (NEXT, MAP_IMAGE))


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """Each image of ``images`` [..., C, H, W] (any dtype) translated by its own offset (dy, dx), each drawn
    uniformly from {−pad, …, pad} under ``generator`` (CPU), the border pixels repeated into the gap: DrQ's
    pad-by-replication then random crop back to H × W. ``pad`` 0 returns ``images`` itself."""
    if pad < 0:
        raise ValueError(f"pad must be >= 0, got {pad}")
    if pad == 0:
        return images
    *batch, c, h, w = images.shape
    flat = images.reshape(-1, c, h, w)
    n = flat.shape[0]
    dy, dx = torch.randint(-pad, pad + 1, (2, n), generator=generator)
    rows = (torch.arange(h) + dy[:, None]).clamp(0, h - 1)  # [n, H]: source row of each output row
    cols = (torch.arange(w) + dx[:, None]).clamp(0, w - 1)  # [n, W]
    index = [t.to(images.device) for t in (torch.arange(n)[:, None, None, None], torch.arange(c)[None, :, None, None],
                                           rows[:, None, :, None], cols[:, None, None, :])]
    return flat[tuple(index)].reshape(*batch, c, h, w)


def shift_images(batch: TensorDictBase, pad: int, generator: torch.Generator) -> TensorDictBase:
    """A shallow copy of ``batch`` [B] with every :data:`IMAGE_KEYS` entry it holds randomly shifted by up to
    ``pad`` pixels (:func:`random_shift`, each image and each key its own offset); other entries shared."""
    out = batch.copy()
    if NEXT in batch.keys():
        out.set(NEXT, batch.get(NEXT).copy())
    for key in IMAGE_KEYS:
        if key in batch.keys(include_nested=True):
            out.set(key, random_shift(batch.get(key), pad, generator))
    return out
