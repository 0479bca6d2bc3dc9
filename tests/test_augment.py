"""DrQ's random shift: each image is its replicate-padded self cropped at an offset in [−pad, pad]² (checked
against torch's own replicate padding); the offsets vary per image and per key; train_offline shifts the images
of the batches its loss sees and nothing else, and keeps the seed's batch order."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from opere_rl.data.augment import random_shift, shift_images
from opere_rl.keys import MAP_IMAGE, MC_RETURN, NEXT, PIXELS
from opere_rl.objectives import MCValueLoss
from opere_rl.modules import MinEnsembleValue
from opere_rl.training import OfflineTraining, train_offline


def offset_of(shifted: torch.Tensor, image: torch.Tensor, pad: int) -> tuple[int, int] | None:
    """The (dy, dx) in [−pad, pad]² at which ``image`` [C, H, W], replicate-padded by torch and cropped, is
    ``shifted``; None where no offset gives it."""
    h, w = image.shape[-2:]
    padded = F.pad(image[None].double(), (pad, pad, pad, pad), mode="replicate")[0]
    found = [(dy, dx) for dy in range(-pad, pad + 1) for dx in range(-pad, pad + 1)
             if torch.equal(padded[:, pad + dy : pad + dy + h, pad + dx : pad + dx + w], shifted.double())]
    return found[0] if len(found) == 1 else None


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
def test_random_shift_is_a_replicate_padded_crop_at_an_offset_of_its_own(dtype) -> None:
    pad = 2
    images = torch.randint(0, 256, (4, 8, 3, 9, 7), generator=torch.Generator().manual_seed(0)).to(dtype)
    shifted = random_shift(images, pad, torch.Generator().manual_seed(1))
    assert shifted.shape == images.shape and shifted.dtype == dtype
    offsets = [offset_of(s, i, pad) for s, i in zip(shifted.reshape(-1, 3, 9, 7), images.reshape(-1, 3, 9, 7))]
    assert None not in offsets
    assert len(set(offsets)) > 10  # 32 images, 25 possible offsets: drawn per image
    assert {dy for dy, _ in offsets} == {dx for _, dx in offsets} == set(range(-pad, pad + 1))


def test_random_shift_by_zero_is_the_identity_and_a_negative_pad_an_error() -> None:
    images = torch.rand(3, 3, 5, 5)
    assert random_shift(images, 0, torch.Generator()) is images
    with pytest.raises(ValueError, match="pad"):
        random_shift(images, -1, torch.Generator())


def image_batch(n: int = 6) -> TensorDict:
    g = torch.Generator().manual_seed(2)
    images = lambda: torch.randint(0, 256, (n, 3, 8, 8), dtype=torch.uint8, generator=g)
    return TensorDict({PIXELS: images(), MAP_IMAGE: images(), MC_RETURN: torch.randn(n, 1, generator=g),
                       NEXT: TensorDict({PIXELS: images(), MAP_IMAGE: images()}, [n])}, [n])


def test_shift_images_shifts_every_image_key_at_s_and_next_and_shares_the_rest() -> None:
    batch = image_batch()
    before = batch.clone()
    out = shift_images(batch, 2, torch.Generator().manual_seed(0))
    assert (batch == before).all()  # the input is untouched
    assert out.get(MC_RETURN) is batch.get(MC_RETURN)
    offsets = {}
    for key in (PIXELS, MAP_IMAGE, (NEXT, PIXELS), (NEXT, MAP_IMAGE)):
        offsets[key] = [offset_of(s, i, 2) for s, i in zip(out.get(key), batch.get(key))]
        assert None not in offsets[key]
    assert len({tuple(v) for v in offsets.values()}) == 4  # each key its own offsets


class RecordingLoss(MCValueLoss):
    """MCValueLoss that keeps each batch it is given."""

    def __init__(self, value):
        super().__init__(value)
        self.seen = []

    def forward(self, tensordict):
        self.seen.append(tensordict.clone())
        return super().forward(tensordict)


class MeanColour(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.linear = torch.nn.Linear(6, 1)

    def forward(self, pixels, map_image):
        return self.linear(torch.cat([pixels.float().mean((-2, -1)), map_image.float().mean((-2, -1))], -1) / 255)


def test_train_offline_shifts_the_images_its_loss_sees_and_keeps_the_batch_order() -> None:
    data = image_batch(40)
    data.set("row", torch.arange(40))
    runs = {}
    for shift in (0, 3):
        value = MinEnsembleValue(MeanColour(), num_members=1, in_keys=(PIXELS, MAP_IMAGE), seed=0)
        loss = RecordingLoss(value)
        train_offline(loss, data, OfflineTraining(epochs=2, batch_size=8, lr=1e-3, image_shift=shift), seed=4, progress=False)
        runs[shift] = loss.seen
    assert [b["row"].tolist() for b in runs[0]] == [b["row"].tolist() for b in runs[3]]  # same order
    moved = 0
    for plain, shifted in zip(runs[0], runs[3]):
        rows = plain["row"]
        assert torch.equal(plain[PIXELS], data[PIXELS][rows])  # no shift: the data as stored
        assert torch.equal(shifted[MC_RETURN], data[MC_RETURN][rows])
        for key in (PIXELS, MAP_IMAGE, (NEXT, PIXELS)):
            offsets = [offset_of(s, i, 3) for s, i in zip(shifted.get(key), data.get(key)[rows])]
            assert None not in offsets
            moved += sum(o != (0, 0) for o in offsets)
    assert moved > 0.8 * 3 * 80  # 1 in 49 offsets is (0, 0)


def test_offline_training_refuses_a_negative_shift_or_weight_decay() -> None:
    for bad in ({"image_shift": -1}, {"weight_decay": -1e-3}):
        with pytest.raises(ValueError, match="image_shift >= 0"):
            OfflineTraining(**bad)
