"""The host-neutral readout helpers (monocd.models.peaks) against hand computations: reading maps at flat
output pixels and the real image's region of the output map."""

from __future__ import annotations

import pytest
import torch

from monocd.models.peaks import readout, valid_region_mask


@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.int16])
def test_readout_gives_int64_pixels_their_xy_and_the_maps_there_for_any_integer_index(dtype):
    """Flat pixel p = y Wo + x on a 3 x 4 map: p = 6 is (2, 1), p = 11 is (3, 2); ``at`` reads every channel
    there as float32 ``[B, N, ch]`` (``torch.gather`` refuses an int16 index, so the cast to int64 matters)."""
    depth = torch.arange(24, dtype=torch.float64).reshape(1, 2, 3, 4)  # channel c, pixel p: 12 c + p
    outputs = {"heatmap": torch.zeros(1, 1, 3, 4), "depth": depth}
    pix, peak, at = readout(outputs, torch.tensor([[6, 11, 0]], dtype=dtype))
    assert pix.dtype == torch.int64 and pix.tolist() == [[6, 11, 0]]
    assert peak.dtype == torch.float32 and peak.tolist() == [[[2.0, 1.0], [3.0, 2.0], [0.0, 0.0]]]
    got = at("depth")
    assert got.dtype == torch.float32 and got.tolist() == [[[6.0, 18.0], [11.0, 23.0], [0.0, 12.0]]]


def test_valid_region_mask_is_the_output_cells_of_the_real_image():
    """Down ratio 4, pad (5, 2), image 9 x 6 px: x from ceil(5 / 4) = 2 to floor((5 + 9 - 1) / 4) = 3, y from
    ceil(2 / 4) = 1 to floor((2 + 6 - 1) / 4) = 1; the second image unpadded, 8 x 4: x 0 .. 1, y 0 .. 0."""
    mask = valid_region_mask(pad=torch.tensor([[5.0, 2.0], [0.0, 0.0]]), image_size=torch.tensor([[9, 6], [8, 4]]),
                             down_ratio=4, out_size=(5, 3))
    assert mask.shape == (2, 3, 5) and mask.dtype == torch.bool
    assert mask[0].nonzero().tolist() == [[1, 2], [1, 3]]  # (y, x)
    assert mask[1].nonzero().tolist() == [[0, 0], [0, 1]]
