"""Peaks in the padding of the canvas are no detections (a small image on a large canvas)."""

from __future__ import annotations

import torch

from monocd.data.targets import valid_region
from monocd.models.decode import decode, in_valid_region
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
    expect = [[False, True, True, False, False, False], [False, True, True]]
    out = outputs_with_peaks(peaks)
    pad = torch.tensor([[30, 23], [2, 2]])
    size = torch.tensor([[100, 50], [156, 92]])
    P2 = torch.tensor([[150.0, 0, 50.0, 0], [0, 150.0, 25.0, 0], [0, 0, 1, 0]]).expand(2, 3, 4)
    dec = decode(out, P2=P2, pad=pad, image_size=size, dim_mean=DIM_MEAN[:1], complementary=True,
                 max_detections=6, score_threshold=0.5)
    for b, cells in enumerate(peaks):
        got = {tuple(int(v) for v in p): bool(ok) for p, ok in zip(dec["peak"][b], dec["valid"][b])}
        for cell, ok in zip(cells, expect[b]):
            assert got[cell] == ok, (b, cell)
    assert int(dec["valid"].sum()) == 4  # the filler entries below the threshold stay invalid
    # the same region as the targets' (spec §1.4), cell by cell
    for b in range(2):
        x0, y0, x1, y1 = valid_region(tuple(size[b].tolist()), tuple(pad[b].tolist()), 4)
        ys, xs = torch.meshgrid(torch.arange(24), torch.arange(40), indexing="ij")
        cells = torch.stack((xs, ys), -1).reshape(1, -1, 2)
        inside = in_valid_region(cells, pad=pad[b:b + 1], image_size=size[b:b + 1], down_ratio=4)[0]
        ref = ((xs >= x0) & (xs <= x1) & (ys >= y0) & (ys <= y1)).reshape(-1)
        assert torch.equal(inside, ref)


def test_reading_at_given_indices_is_unchanged():
    # the read-out at given pixels (ground-truth centres, for the analysis) keeps its own rule: the threshold
    out = outputs_with_peaks([[(2, 3)]])
    dec = decode(out, P2=torch.tensor([[[150.0, 0, 50.0, 0], [0, 150.0, 25.0, 0], [0, 0, 1, 0]]]),
                 pad=torch.tensor([[30, 23]]), image_size=torch.tensor([[100, 50]]), dim_mean=DIM_MEAN[:1],
                 complementary=True, indices=torch.tensor([[3 * 40 + 2]]), score_threshold=0.5)
    assert dec["valid"].tolist() == [[True]]
