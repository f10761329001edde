"""Drawing: the front view (3D boxes, keypoints, horizon), the bird's-eye view and their composition.

All functions take numpy arrays / :class:`monocd.data.kitti.LabelArrays` (or lists of ``KittiObject``) and
BGR uint8 images, and return new images; geometry comes from :mod:`monocd.geometry`.
"""

from monocd.viz.bev import draw_bev
from monocd.viz.common import CLASS_COLOURS, as_label_arrays, class_colour, side_by_side
from monocd.viz.front import draw_front, draw_horizon, horizon_from_plane
from monocd.viz.heatmap import heatmap_to_image, overlay_heatmap
from monocd.viz.scene import frame_view

__all__ = [
    "CLASS_COLOURS", "as_label_arrays", "class_colour", "draw_bev", "draw_front", "draw_horizon", "frame_view",
    "heatmap_to_image", "horizon_from_plane", "overlay_heatmap", "side_by_side",
]
