"""Evaluation: KITTI average precision equal to the official devkit, exact box overlaps, and the paper's
complementarity metrics.

* :mod:`.kitti` - :func:`evaluate` (in-memory frames), :func:`evaluate_folders` (``label_2`` + result
  files), :class:`KittiEvalResult` (APs, curves, table, JSON).
* :mod:`.iou` - rotated BEV / 3D / 2D overlaps, float64, vectorised over pairs.
* :mod:`.complementarity` - branch MAE, ESOP, CS, y_glo MAE, distance bins, robustness table, flips.
"""

from monocd.eval.complementarity import (
    branch_maes,
    complementarity_score,
    depth_mae,
    esop,
    esop_table,
    flip_depths,
    mae_by_distance,
    robustness_table,
    y_glo_mae,
)
from monocd.eval.iou import (
    bev_and_3d_iou_pairs,
    bev_iou,
    bev_iou_pairs,
    iou2d,
    iou2d_pairs,
    iou3d,
    iou3d_pairs,
)
from monocd.eval.kitti import (
    CLASSES,
    DIFFICULTIES,
    METRICS,
    OVERLAPS,
    OVERLAPS_2D_STRICT,
    SETTINGS,
    KittiEvalResult,
    ap_summary,
    evaluate,
    evaluate_folders,
)

__all__ = [
    "CLASSES", "DIFFICULTIES", "METRICS", "OVERLAPS", "OVERLAPS_2D_STRICT", "SETTINGS", "KittiEvalResult",
    "ap_summary", "bev_and_3d_iou_pairs", "bev_iou", "bev_iou_pairs", "branch_maes",
    "complementarity_score", "depth_mae", "esop", "esop_table", "evaluate", "evaluate_folders", "flip_depths",
    "iou2d", "iou2d_pairs", "iou3d", "iou3d_pairs", "mae_by_distance", "robustness_table", "y_glo_mae",
]
