"""Hand-computed checks of the small decode helpers (gather_at, decode_dims, decode_alpha, valid_region_mask)."""

from __future__ import annotations

import math

import torch

from monocd.models.decode import decode_alpha, decode_dims, extract_peaks, gather_at, valid_region_mask


def test_gather_at_clamps_indices_to_the_map():
    """Indices below 0 read cell 0, indices at or past H*W read the last cell H*W-1."""
    # feature [1, 2, 2, 3]: channel 0 holds flat index i at cell i, channel 1 holds 10 + i (H*W = 6)
    feature = torch.stack([torch.arange(6.0), 10 + torch.arange(6.0)]).reshape(1, 2, 2, 3)
    index = torch.tensor([[-1, 0, 1, 4, 5, 6, 100]])
    # clamp(index, 0, 5) = [0, 0, 1, 4, 5, 5, 5]
    expected = torch.tensor([[[0.0, 10.0], [0.0, 10.0], [1.0, 11.0], [4.0, 14.0], [5.0, 15.0],
                              [5.0, 15.0], [5.0, 15.0]]])
    torch.testing.assert_close(gather_at(feature, index), expected, rtol=0, atol=0)


def test_decode_dims_clamps_class_and_keeps_raw_dtype():
    """dims = exp(raw) * dim_mean[clamp(cls, 0, C-1)], in raw's dtype."""
    dim_mean = torch.tensor([[1.5, 1.6, 3.9], [1.7, 0.6, 0.8]], dtype=torch.float64)  # C = 2
    raw = torch.tensor([[0.0, 0.0, 0.0], [math.log(2.0), 0.0, 0.0], [0.0, 0.0, math.log(0.5)]])
    cls = torch.tensor([-1, 1, 2])  # clamped: 0, 1, 1
    # row 0: exp(0) * mean[0] = (1.5, 1.6, 3.9); row 1: (2 * 1.7, 0.6, 0.8); row 2: (1.7, 0.6, 0.5 * 0.8)
    expected = torch.tensor([[1.5, 1.6, 3.9], [3.4, 0.6, 0.8], [1.7, 0.6, 0.4]])
    out = decode_dims(raw, cls, dim_mean)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, expected)


def test_decode_alpha_rows_and_float64_centres():
    """alpha = wrap(atan2(sin, cos) + centre[argmax(cls[2b+1] - cls[2b])]), exact in float64, shape [N]."""
    ori_cls = torch.zeros(2, 8, dtype=torch.float64)
    ori_offset = torch.zeros(2, 8, dtype=torch.float64)
    # row 0: bin 1 (cls[3] - cls[2] = 2 largest), its pair (sin, cos) = (0, 1): atan2 = 0, alpha = pi/2
    ori_cls[0, 3] = 2.0
    ori_offset[0, 2:4] = torch.tensor([0.0, 1.0])
    # row 1: bin 2 (cls[5] - cls[4] = 3), pair (1, 1): atan2 = pi/4, alpha = pi + pi/4 -> wrapped -3pi/4
    ori_cls[1, 5] = 3.0
    ori_offset[1, 4:6] = torch.tensor([1.0, 1.0])
    expected = torch.tensor([math.pi / 2, -3 * math.pi / 4], dtype=torch.float64)
    out = decode_alpha(ori_cls, ori_offset)
    assert out.shape == (2,)
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-12)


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


def test_extract_peaks_onnx_branch_top_k(monkeypatch):
    """Under ONNX export the top-K path gives the same (heat, cls, pix) as by hand."""
    from monocd.models import decode as decode_mod

    monkeypatch.setattr(decode_mod.torch.onnx, "is_in_onnx_export", lambda: True)
    logits = torch.full((1, 2, 3, 4), -10.0)
    logits[0, 0, 0, 0] = 3.0  # class 0, pix 0*4 + 0 = 0
    logits[0, 1, 2, 3] = 2.0  # class 1, pix 2*4 + 3 = 11
    heat, cls, pix = decode_mod.extract_peaks(logits, 2)
    # heat = sigmoid(3) = 0.952574, sigmoid(2) = 0.880797 (inside the clamp)
    torch.testing.assert_close(heat, torch.tensor([[1 / (1 + math.exp(-3)), 1 / (1 + math.exp(-2))]]))
    assert cls.tolist() == [[0, 1]]
    assert pix.tolist() == [[0, 11]]


def test_extract_peaks_ties_in_increasing_flat_index():
    """1024 equal isolated peaks (every 2nd row and column of 64 x 64) come out as pix = y*64 + x in order."""
    logits = torch.full((1, 1, 64, 64), -10.0)
    logits[0, 0, ::2, ::2] = 1.0
    heat, cls, pix = extract_peaks(logits, 1024)
    # expected order: y = 0, 2, .., 62 outer, x = 0, 2, .., 62 inner -> 0, 2, .., 62, 128, 130, ..
    expected = [y * 64 + x for y in range(0, 64, 2) for x in range(0, 64, 2)]
    assert pix[0].tolist() == expected
    assert cls.eq(0).all()
    torch.testing.assert_close(heat, torch.full((1, 1024), 1 / (1 + math.exp(-1.0))))
