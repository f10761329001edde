"""Peaks in the padding of the canvas are no detections (a small image on a large canvas); the integer bounds
of ``valid_region_mask`` by hand."""

from __future__ import annotations

import torch

from monocd.data.targets import valid_region
from monocd.models.decode import decode, valid_region_mask
from tests.models.helpers import DIM_MEAN


def outputs_with_peaks(peaks: list[list[tuple[int, int]]], Ho: int = 24, Wo: int = 40) -> dict[str, torch.Tensor]:
    ch = {"heatmap": 1, "box2d": 4, "offset_3d": 2, "keypoints": 20, "keypoint_log_sigma": 3, "dims": 3,
          "ori_cls": 8, "ori_offset": 8, "depth": 1, "depth_log_sigma": 1, "horizon": 1, "comp_log_sigma": 3}
    out = {k: torch.zeros(len(peaks), c, Ho, Wo) for k, c in ch.items()}
    out["heatmap"] -= 10
    for b, cells in enumerate(peaks):
        for i, (x, y) in enumerate(cells):
            out["heatmap"][b, 0, y, x] = 5.0 - 0.1 * i  # distinct heights: the order is known
    return out


def test_peaks_in_the_padding_are_invalid_batched():
    # canvas 160 x 96, down ratio 4. Image 0 is 100 x 50, centred: pad (30, 23); its output cells run
    # x = ceil(30/4) = 8 .. floor(129/4) = 32 and y = ceil(23/4) = 6 .. floor(72/4) = 18 (cell 7 starts at
    # image column 7*4 - 30 = -2, cell 33 at 102 > 99; row 5 at -3, row 19 at 53 > 49).
    # Image 1 is 156 x 92: pad (2, 2), cells x 1..39, y 1..23.
    peaks = [[(7, 10), (8, 13), (32, 18), (33, 10), (20, 5), (20, 19)], [(0, 5), (39, 23), (1, 1)]]
    inside = [{(8, 13), (32, 18)}, {(39, 23), (1, 1)}]
    out = outputs_with_peaks(peaks)
    pad = torch.tensor([[30, 23], [2, 2]])
    size = torch.tensor([[100, 50], [156, 92]])
    P2 = torch.tensor([[150.0, 0, 50.0, 0], [0, 150.0, 25.0, 0], [0, 0, 1, 0]]).expand(2, 3, 4)
    kw = dict(P2=P2, pad=pad, image_size=size, dim_mean=DIM_MEAN[:1], complementary=True, max_detections=6)
    dec = decode(out, **kw, score_threshold=0.5)
    for b in range(2):
        got = {tuple(int(v) for v in p) for p, ok in zip(dec["peak"][b], dec["valid"][b]) if ok}
        assert got == inside[b], b
    # with no threshold every detection is valid (the heat is >= 1e-4), but none in the padding
    dec = decode(out, **kw, score_threshold=0.0)
    for b in range(2):
        x0, y0, x1, y1 = valid_region(tuple(size[b].tolist()), tuple(pad[b].tolist()), 4)
        for (x, y), ok in zip(dec["peak"][b].long().tolist(), dec["valid"][b]):
            assert bool(ok) == (x0 <= x <= x1 and y0 <= y <= y1), (b, x, y)
        assert inside[b] <= {tuple(p) for p in dec["peak"][b].long().tolist()}
    # the same region as the targets' (spec §1.4), cell by cell
    mask = valid_region_mask(pad=pad, image_size=size, down_ratio=4, out_size=(40, 24))
    for b in range(2):
        x0, y0, x1, y1 = valid_region(tuple(size[b].tolist()), tuple(pad[b].tolist()), 4)
        ys, xs = torch.meshgrid(torch.arange(24), torch.arange(40), indexing="ij")
        assert torch.equal(mask[b], (xs >= x0) & (xs <= x1) & (ys >= y0) & (ys <= y1))


def test_padding_peaks_neither_crowd_out_nor_suppress_image_peaks():
    # image 0 of the test above; the strongest peaks lie in the padding. With K = 2 both detections must be
    # the image's, including (8, 10), the neighbour of a stronger padding peak at (7, 10).
    out = outputs_with_peaks([[(7, 10), (2, 2), (5, 20), (8, 10), (20, 12)]])
    dec = decode(out, P2=torch.tensor([[[150.0, 0, 50.0, 0], [0, 150.0, 25.0, 0], [0, 0, 1, 0]]]),
                 pad=torch.tensor([[30, 23]]), image_size=torch.tensor([[100, 50]]), dim_mean=DIM_MEAN[:1],
                 complementary=True, max_detections=2, score_threshold=0.5)
    assert dec["peak"][0].tolist() == [[8.0, 10.0], [20.0, 12.0]] and dec["valid"][0].all()
    torch.testing.assert_close(dec["heat"][0], torch.sigmoid(torch.tensor([5.0 - 0.3, 5.0 - 0.4])))


def test_reading_at_given_indices_is_unchanged():
    # the read-out at given pixels (ground-truth centres, for the analysis) keeps its own rule: the threshold
    out = outputs_with_peaks([[(2, 3)]])
    dec = decode(out, P2=torch.tensor([[[150.0, 0, 50.0, 0], [0, 150.0, 25.0, 0], [0, 0, 1, 0]]]),
                 pad=torch.tensor([[30, 23]]), image_size=torch.tensor([[100, 50]]), dim_mean=DIM_MEAN[:1],
                 complementary=True, indices=torch.tensor([[3 * 40 + 2]]), score_threshold=0.5)
    assert dec["valid"].tolist() == [[True]]


# ------------------------------------------------------------------------------------------------------------
# valid_region_mask: the integer bounds of the real image on the output map
# ------------------------------------------------------------------------------------------------------------
def test_valid_region_mask_upper_bound_small():
    """x from ceil(pad_x/r) to floor((pad_x+W-1)/r): pad 0, W 8, r 4 -> x 0..1 (floor(7/4) = 1)."""
    # y: pad 0, H 4 -> 0 .. floor(3/4) = 0
    mask = valid_region_mask(pad=torch.tensor([[0.0, 0.0]]), image_size=torch.tensor([[8, 4]]), down_ratio=4,
                             out_size=(4, 2))
    expected = torch.tensor([[[True, True, False, False], [False, False, False, False]]])
    assert torch.equal(mask, expected)


def test_valid_region_mask_integer_bounds_at_float32_limit():
    """Bounds are integer ceil/floor, not float32 quotients (which round at 2**24)."""
    wo = 2**24 + 1  # x = 0 .. 16777216
    # pad 0, W 2**25: hi = floor((2**25 - 1)/2) = 16777215 -> 16777216 cells (float32 gives 16777216 -> one more)
    m = valid_region_mask(pad=torch.tensor([[0.0, 0.0]]), image_size=torch.tensor([[2**25, 1]]), down_ratio=2,
                          out_size=(wo, 1))
    assert int(m.sum()) == 2**24
    # pad 2**25 + 1, W 1: lo = ceil(16777216.5) = 16777217 > hi = floor(16777216.5) = 16777216 -> empty
    m = valid_region_mask(pad=torch.tensor([[float(2**25 + 1), 0.0]], dtype=torch.float64),
                          image_size=torch.tensor([[1, 1]]), down_ratio=2, out_size=(wo, 1))
    assert int(m.sum()) == 0
