"""Test helpers for the model stages: a hand-made scene as a "Batch" dict and the converter that turns
targets into the network outputs a perfect network would produce (``docs/reference/interfaces.md``).

``targets_to_outputs`` works on any Batch (the hand-made one here or ``monocd.data`` encoded targets), so
the loss, decode and network tests can share it.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from monocd.geometry import (
    DEPTH_GROUPS,
    Calibration,
    alpha_from_ry,
    box_center,
    box_corners,
    box_keypoints,
    plane_to_horizon,
    plane_y,
    project_boxes_2d,
    wrap_angle,
)

#: Car mean (h, w, l) of the release, plus two more classes for multi-class tests.
DIM_MEAN = torch.tensor([[1.5261, 1.6286, 3.8840], [1.7635, 0.6707, 0.8423], [1.7372, 0.5968, 1.7606]])
ORI_CENTERS = torch.tensor([0.0, math.pi / 2, math.pi, -math.pi / 2])

KITTI_P2 = torch.tensor([[7.070493e02, 0.0, 6.040814e02, 4.575831e01],
                         [0.0, 7.070493e02, 1.805066e02, -3.454157e-01],
                         [0.0, 0.0, 1.0, 4.981016e-03]])


def eq14_by_hand(v_b: float, v_t: float, H: float, y_glo: float, P2: Tensor = KITTI_P2) -> float:
    """Paper Eq. 14 written out in Python floats (the tests' hand value): at the segment's midpoint row
    ``v_m = (v_b + v_t) / 2``, ``z = (fy (y_glo - H/2) + ty - v_m tz) / (v_m - cy)``."""
    fy, cy, ty, tz = float(P2[1, 1]), float(P2[1, 2]), float(P2[1, 3]), float(P2[2, 3])
    v_m = (v_b + v_t) / 2
    return (fy * (y_glo - H / 2) + ty - v_m * tz) / (v_m - cy)


def unproject_by_hand(P, u: float, v: float, z: float):
    """The camera point ``(x, y, z)`` (numpy float64) of pixel (u, v) at depth z, solved from
    ``P[:, :3] (x, y, z) + P[:, 3] = w (u, v, 1)`` for (x, y, w) with numpy: the tests' hand unprojection."""
    A = np.array([[P[0, 0], P[0, 1], -u], [P[1, 0], P[1, 1], -v], [P[2, 0], P[2, 1], -1.0]])
    x, y, _ = np.linalg.solve(A, -(P[:, 2] * z + P[:, 3]))
    return np.array([x, y, z])


def tilted_plane(a: float = 0.012, c: float = 0.025, d: float = 1.65) -> Tensor:
    """A unit-normal road plane ``[4]`` with b < 0, slightly rolled (a) and pitched (c)."""
    n = torch.tensor([a, -1.0, c])
    n = n / n.norm()
    return torch.cat((n, torch.tensor([d])))


def gaussian_rows(centers_v: Tensor, height: int, radius: int = 2) -> Tensor:
    """A horizon-style ``[H, W]`` map: per column ``u`` a CenterNet Gaussian (``sigma = (2r+1)/6``) around
    row ``centers_v[u]`` (int), max-merged with the neighbouring columns' Gaussians (spec §4.3)."""
    W = centers_v.shape[0]
    sigma = (2 * radius + 1) / 6
    rows = torch.arange(height, dtype=torch.float32)[:, None]  # [H, 1]
    out = torch.zeros(height, W)
    cols = torch.arange(W)
    for du in range(-radius, radius + 1):
        src = cols - du
        ok = (src >= 0) & (src < W)
        vc = centers_v[src.clamp(0, W - 1)].to(torch.float32)[None, :]
        g = torch.exp(-(du * du + (rows - vc) ** 2) / (2 * sigma * sigma))
        g = torch.where(((rows - vc).abs() <= radius) & ok[None, :], g, torch.zeros_like(g))
        out = torch.maximum(out, g)
    return out


def make_scene(
    boxes: list[list[tuple[float, float, float, float, float, float, int]]],
    *,
    P2: Tensor | list[Tensor] = KITTI_P2,
    planes: Tensor | list[Tensor] | None = None,
    image_size: tuple[int, int] = (1242, 375),
    canvas: tuple[int, int] = (1280, 384),
    down_ratio: int = 4,
    max_objects: int = 8,
    num_classes: int = 1,
) -> dict:
    """A Batch dict for hand-made scenes, built from :mod:`monocd.geometry` alone.

    ``boxes[b]`` lists ``(x, z, h, w, l, ry, cls)`` per object of image ``b``; the object stands on the
    image's plane (its bottom centre at ``plane_y``). All objects must project inside the image (no
    truncated objects here). Only the keys the losses and the decoder read are filled.
    """
    B = len(boxes)
    P2s = torch.stack(P2 if isinstance(P2, list) else [P2] * B).to(torch.float32)  # [B, 3, 4]
    if planes is None:
        planes = tilted_plane()
    plane = torch.stack(planes if isinstance(planes, list) else [planes] * B).to(torch.float32)  # [B, 4]
    W, H = image_size
    Wc, Hc = canvas
    Ho, Wo = Hc // down_ratio, Wc // down_ratio
    pad = torch.tensor([(Wc - W) // 2, (Hc - H) // 2])
    M = max_objects
    calib = Calibration(P2s[:, None])  # [B, 1]

    mask = torch.zeros(B, M, dtype=torch.bool)
    raw = torch.zeros(B, M, 7)
    for b, objs in enumerate(boxes):
        for m, o in enumerate(objs):
            mask[b, m] = True
            raw[b, m] = torch.tensor(o, dtype=torch.float32)
    x, z, h, w, l, ry = raw[..., :6].unbind(-1)
    cls = raw[..., 6].long()
    y = plane_y(plane[:, None, :], x, z)
    location = torch.stack((x, y, z), dim=-1)  # [B, M, 3]
    dims = torch.stack((h, w, l), dim=-1)
    z_safe = torch.where(mask, z, torch.full_like(z, 10.0))
    location = torch.where(mask[..., None], location, torch.stack((x, y, z_safe), -1))
    dims = torch.where(mask[..., None], dims, torch.ones_like(dims))

    centre_uv, _ = calib.project(box_center(location, dims))  # [B, M, 2] img px
    centre_out = (centre_uv + pad) / down_ratio
    center = centre_out.round().long()
    center = torch.where(mask[..., None], center, torch.zeros_like(center))
    offset = torch.where(mask[..., None], centre_out - center, torch.zeros_like(centre_out))

    kp_uv, kp_depth = calib.unsqueeze(-1).project(box_keypoints(location, dims, ry))  # [B, M, 10, 2]
    kp_out = (kp_uv + pad) / down_ratio - center[..., None, :]
    raw_vis = ((kp_uv[..., 0] >= 0) & (kp_uv[..., 0] <= W - 1) & (kp_uv[..., 1] >= 0)
               & (kp_uv[..., 1] <= H - 1) & (kp_depth > 0))
    vis = raw_vis.clone()
    for k in range(4):
        vis[..., k] = vis[..., k + 4] = raw_vis[..., k] | raw_vis[..., k + 4]
    vis[..., 8] = vis[..., 9] = raw_vis[..., 8] | raw_vis[..., 9]
    vis &= mask[..., None]
    depth_valid = torch.stack([torch.stack([vis[..., b] & vis[..., t] for b, t in g], -1).all(-1)
                               for g in DEPTH_GROUPS], dim=-1)

    corners_uv, _ = calib.unsqueeze(-1).project(box_corners(location, dims, ry))
    box2d = project_boxes_2d(corners_uv)
    box2d = torch.stack((box2d[..., 0].clamp(0, W - 1), box2d[..., 1].clamp(0, H - 1),
                         box2d[..., 2].clamp(0, W - 1), box2d[..., 3].clamp(0, H - 1)), -1)
    box_out = (box2d + pad.repeat(2)) / down_ratio
    cf = center.to(torch.float32)
    ltrb = torch.cat((cf - box_out[..., :2], box_out[..., 2:] - cf), -1)
    box2d_valid = mask & (ltrb > 0).all(-1)
    ltrb = torch.where(box2d_valid[..., None], ltrb, torch.zeros_like(ltrb))

    alpha = alpha_from_ry(ry, x, z_safe)
    off = wrap_angle(alpha[..., None] - ORI_CENTERS)  # [B, M, 4]
    ori_bin = (off.abs() < math.pi / 3) & mask[..., None]
    ori_offset = torch.where(ori_bin, off, torch.zeros_like(off))

    heatmap = torch.zeros(B, num_classes, Ho, Wo)
    r = 2
    sigma = (2 * r + 1) / 6
    yy, xx = torch.meshgrid(torch.arange(Ho), torch.arange(Wo), indexing="ij")
    for b in range(B):
        for m in range(M):
            if mask[b, m]:
                cx, cy = center[b, m].tolist()
                g = torch.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sigma * sigma))
                g = torch.where(((xx - cx).abs() <= r) & ((yy - cy).abs() <= r), g, torch.zeros_like(g))
                heatmap[b, cls[b, m]] = torch.maximum(heatmap[b, cls[b, m]], g)

    k, b_h = plane_to_horizon(plane, Calibration(P2s))  # [B] img px
    B_out = (b_h + pad[1] - k * pad[0]) / down_ratio
    cols = torch.arange(Wo, dtype=torch.float32)
    horizon = torch.stack([gaussian_rows((k[i] * cols + B_out[i]).round().long(), Ho) for i in range(B)])

    return {
        "P2": P2s, "pad": pad.expand(B, 2).clone(), "image_size": torch.tensor([W, H]).expand(B, 2).clone(),
        "ground_plane": plane, "horizon_line": torch.stack((k, b_h), -1),
        "heatmap": heatmap, "horizon_heatmap": horizon[:, None],
        "mask": mask, "cls": torch.where(mask, cls, torch.zeros_like(cls)), "center": center,
        "offset_3d": offset, "trunc": torch.zeros(B, M, dtype=torch.bool), "box2d_ltrb": ltrb,
        "box2d_valid": box2d_valid, "box2d": box2d, "keypoints": torch.where(mask[..., None, None], kp_out, 0.0),
        "keypoint_vis": vis, "depth_valid": depth_valid, "dims": dims, "location": location,
        "depth": location[..., 2], "ry": torch.where(mask, ry, 0.0), "alpha": torch.where(mask, alpha, 0.0),
        "ori_bin": ori_bin, "ori_offset": ori_offset, "n_dropped": torch.zeros(B, dtype=torch.long),
        "frame_id": [f"scene{i}" for i in range(B)],
    }


def _logit(p: Tensor, eps: float = 1e-6) -> Tensor:
    p = p.clamp(eps, 1 - eps)
    return torch.log(p) - torch.log1p(-p)


def targets_to_outputs(
    batch: dict,
    *,
    dim_mean: Tensor = DIM_MEAN,
    complementary: bool = True,
    log_sigma: float = -5.0,
    comp_log_sigma: float | None = None,
    heat: str = "peaks",
    logit_scale: float = 15.0,
) -> dict[str, Tensor]:
    """The raw network output that decodes exactly to the batch's ground truth.

    Each regression map holds, at every object's integer centre, the inverse of its activation applied to
    the target: ``dims = log(dims / mean)``, ``depth = -log z`` (the inverse of ``1/sigmoid(o) - 1``), the
    offsets and keypoints as they are, the 2D box distances, orientation logits ``+-logit_scale`` and the
    (sin, cos) of ``alpha - bin centre`` for every bin; every log-sigma is ``log_sigma``
    (``comp_log_sigma`` for the complementary ones). ``heat='peaks'`` puts ``+logit_scale`` at the target
    peaks (value 1) and ``-logit_scale`` elsewhere (the focal-loss optimum); ``heat='target'`` the logit
    of the target maps themselves. Other pixels of the regression maps are 0.
    """
    heat_t = batch["heatmap"].float()
    B, C, Ho, Wo = heat_t.shape
    mask = batch["mask"]
    M = mask.shape[1]

    def heat_logits(target: Tensor) -> Tensor:
        if heat == "peaks":
            return torch.where(target >= 1, torch.tensor(logit_scale), torch.tensor(-logit_scale))
        return _logit(target)

    cls = batch["cls"].long()
    alpha = batch["alpha"].float()
    mean = dim_mean[cls.clamp(0, dim_mean.shape[0] - 1)]
    off = alpha[..., None] - ORI_CENTERS  # [B, M, 4]
    bins = batch["ori_bin"].bool()
    ori_cls = torch.stack((torch.where(bins, -logit_scale, logit_scale),
                           torch.where(bins, logit_scale, -logit_scale)), dim=-1).reshape(B, M, 8)
    ori_offset = torch.stack((torch.sin(off), torch.cos(off)), dim=-1).reshape(B, M, 8)
    depth = batch["depth"].float().clamp(min=1e-3)
    values = {
        "box2d": batch["box2d_ltrb"].float(),
        "offset_3d": batch["offset_3d"].float(),
        "keypoints": batch["keypoints"].float().reshape(B, M, 20),
        "keypoint_log_sigma": torch.full((B, M, 3), log_sigma),
        "dims": torch.log(batch["dims"].float().clamp(min=1e-3) / mean),
        "ori_cls": ori_cls,
        "ori_offset": ori_offset,
        "depth": -torch.log(depth)[..., None],
        "depth_log_sigma": torch.full((B, M, 1), log_sigma),
    }
    if complementary:
        values["comp_log_sigma"] = torch.full((B, M, 3), log_sigma if comp_log_sigma is None else comp_log_sigma)
    b_idx, m_idx = mask.nonzero(as_tuple=True)
    xs, ys = batch["center"][b_idx, m_idx].long().unbind(-1)
    out = {"heatmap": heat_logits(heat_t)}
    if complementary:
        out["horizon"] = heat_logits(batch["horizon_heatmap"].float())
    for key, val in values.items():
        maps = torch.zeros(B, val.shape[-1], Ho, Wo)
        maps[b_idx, :, ys, xs] = val[b_idx, m_idx].float()
        out[key] = maps
    return out


#: A hand-made frame: cars left / right, near / far, every yaw quadrant; all inside a 1242 x 375 image.
SCENE_BOXES = [
    (-4.0, 15.0, 1.50, 1.60, 3.90, 0.3, 0),
    (3.0, 25.0, 1.40, 1.70, 4.20, -1.2, 0),
    (-8.0, 40.0, 1.60, 1.70, 4.00, 2.5, 0),
    (1.0, 8.0, 1.50, 1.60, 3.80, -2.9, 0),
]
SCENE_BOXES_2 = [(2.0, 12.0, 1.55, 1.65, 3.70, 1.3, 0), (-2.5, 30.0, 1.45, 1.60, 4.10, -0.4, 0)]


def encoded_fixture_batch(root, ids=("000000", "000001", "000002"), *, classes=("Car", "Pedestrian", "Cyclist"),
                          lenient: bool = True) -> dict:
    """The real KITTI fixtures encoded by :func:`monocd.data.targets.encode_targets` and collated (no images)."""
    from monocd.data.dataset import collate
    from monocd.data.kitti import objects_to_arrays, read_label, read_p2, read_plane
    from monocd.data.targets import FilterConfig, encode_targets

    base = root / "training"
    samples = []
    for frame in ids:
        import cv2

        H, W = cv2.imread(str(base / "image_2" / f"{frame}.png"), cv2.IMREAD_UNCHANGED).shape[:2]
        labels = objects_to_arrays(read_label(base / "label_2" / f"{frame}.txt"))
        targets = encode_targets(labels, read_p2(base / "calib" / f"{frame}.txt"),
                                 read_plane(base / "planes" / f"{frame}.txt"), (W, H), classes=classes,
                                 filters=FilterConfig.lenient() if lenient else None)
        targets["frame_id"] = frame
        samples.append(targets)
    return collate(samples)


def encoded_scene(frames, *, P2=KITTI_P2, plane=None, image_size=(1242, 375), canvas=(1280, 384),
                  classes=("Car", "Pedestrian", "Cyclist")) -> dict:
    """Hand-made frames encoded by the real :func:`monocd.data.targets.encode_targets` and collated.

    ``frames[b]`` lists ``(x, z, h, w, l, ry, type)``; objects stand on ``plane`` (default
    :func:`tilted_plane`). The label 2D box is the projected box clipped to the image, so objects may be
    cut by the border (truncated ones included).
    """
    from monocd.data.dataset import collate
    from monocd.data.kitti import KittiObject, objects_to_arrays
    from monocd.data.targets import FilterConfig, encode_targets

    plane = tilted_plane() if plane is None else plane
    calib = Calibration(P2.double())
    W, H = image_size
    samples = []
    for i, objs in enumerate(frames):
        labels = []
        for x, z, h, w, l, ry, typ in objs:
            y = float(plane_y(plane.double(), torch.tensor(x, dtype=torch.float64), torch.tensor(z, dtype=torch.float64)))
            loc = torch.tensor([x, y, z], dtype=torch.float64)
            dims = torch.tensor([h, w, l], dtype=torch.float64)
            uv, _ = calib.project(box_corners(loc, dims, torch.tensor(ry, dtype=torch.float64)))
            x1, y1, x2, y2 = project_boxes_2d(uv).tolist()
            box = (min(max(x1, 0), W - 1), min(max(y1, 0), H - 1), min(max(x2, 0), W - 1), min(max(y2, 0), H - 1))
            labels.append(KittiObject(typ, 0.0, 0, 0.0, box, (h, w, l), (x, y, z), ry))
        t = encode_targets(objects_to_arrays(labels), P2.double(), plane.double(), image_size, classes=classes,
                           canvas=canvas, filters=FilterConfig.lenient())
        t["frame_id"] = f"synthetic{i}"
        samples.append(t)
    return collate(samples)


# ------------------------------------------------------------------------------------------------------------
# the RANSAC horizon fit by hand (tests of monocd.models.horizon_fit and of decode)
# ------------------------------------------------------------------------------------------------------------
def first_pair(weight_row, B, row, S, seed):
    """Indices of the two points of the first non-degenerate RANSAC hypothesis of ``row``: the draws are
    ``torch.rand((B, S, 2))`` of a generator seeded with ``seed``; draw d picks the floor(d n)-th valid
    point (weight > 0) in column order."""
    draws = torch.rand((B, S, 2), generator=torch.Generator().manual_seed(seed))[row]
    cols = (weight_row > 0).nonzero()[:, 0]
    j = (draws * len(cols)).floor().long()
    for a, b in j.tolist():
        if a != b:
            return int(cols[a]), int(cols[b])
    raise AssertionError("no distinct pair drawn")


def line_through(u, v, a, b):
    """Slope and intercept of the line through points a and b (float64)."""
    k = (float(v[b]) - float(v[a])) / (float(u[b]) - float(u[a]))
    return k, float(v[a]) - k * float(u[a])


def max_pair_score(u, v, weight, thr):
    """Largest number of valid points within orthogonal distance thr of a line through two distinct valid
    points (brute force, float64)."""
    ok = weight > 0
    pu, pv = u[ok].double(), v[ok].double()
    du = pu[None, :] - pu[:, None]
    dv = pv[None, :] - pv[:, None]
    norm = torch.sqrt(du * du + dv * dv)
    # distance of point m to line (i, j): |dv_ij (u_m - u_i) - du_ij (v_m - v_i)| / norm_ij
    dist = (dv[:, :, None] * (pu[None, None, :] - pu[:, None, None])
            - du[:, :, None] * (pv[None, None, :] - pv[:, None, None])).abs() / norm[:, :, None]
    score = (dist <= thr).sum(dim=2)
    score[norm == 0] = 0
    return int(score.max())

