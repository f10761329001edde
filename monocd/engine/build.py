"""The one place where the run configuration meets the constructors.

Every function here reads :class:`~monocd.engine.config.Config` and calls a module with explicit keyword
arguments; nothing below the engine sees the config object.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path

import torch

from monocd.data.dataset import KittiDataset
from monocd.data.dataset import collate as _collate
from monocd.engine.config import Config, config_to_dict
from monocd.errors import MonocdError
from monocd.models.detector import MonoCD
from monocd.models.losses import compute_losses

#: KITTI class means (h, w, l) in metres; spec §2.4 gives the Car mean (the release's DIMENSION_MEAN).
CLASS_DIM_MEAN: dict[str, tuple[float, float, float]] = {
    "Car": (1.5261, 1.6286, 3.8840),
    "Pedestrian": (1.7607, 0.6625, 0.8801),
    "Cyclist": (1.7372, 0.5967, 1.7635),
}

collate = _collate


def config_dict(cfg: Config) -> dict:
    return config_to_dict(cfg)


def dim_mean(classes: tuple[str, ...]) -> torch.Tensor:
    """``[C, 3]`` (h, w, l) class means for the configured classes."""
    unknown = [c for c in classes if c not in CLASS_DIM_MEAN]
    if unknown:
        raise MonocdError(f"data.classes: no dimension prior for {unknown}; known: {', '.join(CLASS_DIM_MEAN)}")
    return torch.tensor([CLASS_DIM_MEAN[c] for c in classes], dtype=torch.float32)


def ensure_data(cfg: Config, root: str | Path | None = None) -> Path:
    """The dataset root; generates the synthetic dataset first when ``data.synthetic`` and it is absent."""
    root = Path(root or cfg.data.root)
    if cfg.data.synthetic and not (root / "ImageSets").is_dir():
        from monocd.data.synthetic import generate_dataset

        generate_dataset(root, frames=cfg.data.synthetic_frames, seed=cfg.data.synthetic_seed,
                         size=tuple(cfg.data.synthetic_size), val_fraction=cfg.data.synthetic_val_fraction,
                         classes=cfg.data.synthetic_classes, max_objects=cfg.data.synthetic_max_objects,
                         profile=cfg.data.synthetic_profile,
                         tilt_deg=None if cfg.data.synthetic_tilt_deg is None else tuple(cfg.data.synthetic_tilt_deg))
    if not root.is_dir():
        raise MonocdError(f"dataset root {root} does not exist (set data.root or --data-root)")
    return root


def build_dataset(cfg: Config, *, split: str, train: bool, root: str | Path | None = None) -> KittiDataset:
    d = cfg.data
    return KittiDataset(
        ensure_data(cfg, root), split, classes=d.classes, canvas=d.canvas, down_ratio=d.down_ratio,
        max_objects=d.max_objects, filters=d.filters, horizon_radius=d.horizon_radius,
        horizon_source=d.horizon_source, camera_height=d.camera_height, flip_prob=d.flip_prob, train=train,
        seed=cfg.seed,
    )


def build_model(cfg: Config) -> MonoCD:
    m = cfg.model
    return MonoCD(
        num_classes=len(cfg.data.classes), head_conv=m.head_conv, neck=m.neck, dcn_impl=m.dcn_impl,
        horizon_profile=m.horizon_profile, complementary=m.complementary, edge_fusion=m.edge_fusion,
        pretrained=m.pretrained, pretrained_path=m.pretrained_path, backbone=m.backbone,
    )


def build_loss(cfg: Config, reducer: Callable | None = None, num_replicas: int = 1
               ) -> Callable[[dict, dict], dict]:
    """``loss_fn(outputs, batch) -> dict of named terms`` with the config's weights; under DDP ``reducer``
    sums the normalising counts over the ``num_replicas`` processes."""
    means = dim_mean(cfg.data.classes)

    def loss_fn(outputs: dict, batch: dict) -> dict:
        return compute_losses(outputs, batch, weights=cfg.loss, dim_mean=means.to(batch["image"].device),
                              complementary=cfg.model.complementary, camera_height=cfg.data.camera_height,
                              down_ratio=cfg.data.down_ratio, num_positive_reducer=reducer,
                              num_replicas=num_replicas, comp_gradient=cfg.model.comp_gradient,
                              horizon_fit=cfg.decode.horizon_fit)

    return loss_fn


def decode_kwargs(cfg: Config) -> dict:
    """Keyword arguments of :func:`monocd.models.decode.decode` for this config (all but the per-batch ones)."""
    dc = cfg.decode
    return dict(dim_mean=dim_mean(cfg.data.classes), complementary=cfg.model.complementary,
                down_ratio=cfg.data.down_ratio, max_detections=dc.max_detections,
                score_threshold=dc.score_threshold, camera_height=dc.camera_height, horizon_fit=dc.horizon_fit,
                mask_invalid_groups=dc.mask_invalid_groups,
                uncertainty_as_confidence=dc.uncertainty_as_confidence)


def make_writer(path: Path):
    """A TensorBoard writer (``None`` when tensorboard is not installed)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # pragma: no cover - tensorboard is a declared dependency
        return None
    return SummaryWriter(str(path))


@functools.cache
def _lazy_inference():
    from monocd.engine import inference

    return inference


def evaluate_model(cfg: Config, model: torch.nn.Module, device: torch.device, *, split: str) -> dict:
    return _lazy_inference().evaluate_split(cfg, model, device, split=split)


def select_score(metrics: dict, key: str) -> float:
    """The value at ``Class/setting/metric/R40|R11/difficulty`` of an evaluation's AP table."""
    node = metrics.get("ap", {})
    for part in key.split("/"):
        if not isinstance(node, dict) or part not in node:
            raise MonocdError(f"eval.select_metric {key!r}: no entry {part!r} in the evaluation result")
        node = node[part]
    return float(node)


def log_metrics(writer, metrics: dict, step: int) -> None:
    for cls, per_s in metrics.get("ap", {}).items():
        if not isinstance(per_s, dict):
            continue
        for setting, per_m in per_s.items():
            for metric, per_r in per_m.items():
                for d, v in per_r.get("R40", {}).items():
                    writer.add_scalar(f"val_{cls}_{setting}/{metric}_R40_{d}", v, step)
    for name, v in metrics.get("depth", {}).items():
        if isinstance(v, (int, float)):
            writer.add_scalar(f"val_depth/{name}", v, step)


def log_images(writer, cfg: Config, model: torch.nn.Module, device: torch.device, step: int) -> None:
    """TensorBoard pictures of the first val frame: detections (front view + BEV) and the predicted horizon
    heatmap over the image."""
    import cv2

    from monocd.engine.pictures import prediction_view
    from monocd.models.decode import decode, to_kitti_objects
    from monocd.viz import overlay_heatmap

    dataset = build_dataset(cfg, split=cfg.data.val_split, train=False)
    if not len(dataset):
        return
    sample = collate([dataset[0]])
    was = model.training
    model.eval()
    with torch.no_grad():
        out = model(sample["image"].to(device), sample["edge_indices"].to(device), sample["edge_len"].to(device))
        kw = decode_kwargs(cfg)
        kw["dim_mean"] = kw["dim_mean"].to(device)
        det = decode(out, P2=sample["P2"].to(device), pad=sample["pad"].to(device),
                     image_size=sample["image_size"].to(device), **kw)
    model.train(was)
    fid = sample["frame_id"][0]
    from monocd.data.dataset import read_image

    bgr = cv2.cvtColor(read_image(dataset.path(dataset.image_dir, fid, "png")), cv2.COLOR_RGB2BGR)
    P2 = sample["P2"][0].double().numpy()
    plane = det["ground_plane"][0].double().cpu().numpy()
    view = prediction_view(bgr, P2, to_kitti_objects(det, 0, cfg.data.classes),
                           gt=dataset.load_labels(fid), plane=plane if (plane == plane).all() else None)
    writer.add_image("val/detections", cv2.cvtColor(view, cv2.COLOR_BGR2RGB), step, dataformats="HWC")
    if "horizon" in out:
        heat = torch.sigmoid(out["horizon"][0, 0]).cpu().numpy()
        over = overlay_heatmap(bgr, heat, pad=tuple(int(v) for v in sample["pad"][0]), down_ratio=cfg.data.down_ratio)
        writer.add_image("val/horizon_heatmap", cv2.cvtColor(over, cv2.COLOR_BGR2RGB), step, dataformats="HWC")


def format_metrics(metrics: dict, title: str = "") -> str:
    return _lazy_inference().format_metrics(metrics, title)
