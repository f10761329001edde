"""What the trainer reports during training: evaluation on val, its table, TensorBoard pictures.

Above :mod:`monocd.engine.inference` and :mod:`monocd.engine.pictures` in the engine's layers, so that
:mod:`monocd.engine.build` stays below them (no import circle).
"""

from __future__ import annotations

import cv2
import torch

from monocd.data.dataset import read_image
from monocd.engine import build, inference
from monocd.engine.config import Config
from monocd.engine.pictures import horizon_heatmap_picture, prediction_view
from monocd.models.decode import to_kitti_objects


def evaluate_model(cfg: Config, model: torch.nn.Module, device: torch.device, *, split: str) -> dict:
    return inference.evaluate_split(cfg, model, device, split=split)


def format_metrics(metrics: dict, title: str = "") -> str:
    return inference.format_metrics(metrics, title)


def log_images(writer, cfg: Config, model: torch.nn.Module, device: torch.device, step: int) -> None:
    """TensorBoard pictures of the first val frame: detections (front view + BEV) and the predicted horizon
    heatmap over the image."""
    dataset = build.build_dataset(cfg, split=cfg.data.val_split, train=False)
    if not len(dataset):
        return
    sample = build.collate([dataset[0]])
    was = model.training
    model.eval()
    with torch.no_grad():
        out = model(sample["image"].to(device), sample["edge_indices"].to(device), sample["edge_len"].to(device))
        options = build.decode_options(cfg, device)
        plane = sample["ground_plane"].to(device) if options.y_source == "plane" else None
        det = build.host_decode(cfg)(out, P2=sample["P2"].to(device), pad=sample["pad"].to(device),
                                     image_size=sample["image_size"].to(device), plane=plane, options=options)
    model.train(was)
    fid = sample["frame_id"][0]

    bgr = cv2.cvtColor(read_image(dataset.path(dataset.image_dir, fid, "png")), cv2.COLOR_RGB2BGR)
    P2 = sample["P2"][0].double().numpy()
    plane = det["ground_plane"][0].double().cpu().numpy()
    view = prediction_view(bgr, P2, to_kitti_objects(det, 0, cfg.data.classes),
                           gt=dataset.load_labels(fid), plane=plane if (plane == plane).all() else None)
    writer.add_image("val/detections", cv2.cvtColor(view, cv2.COLOR_BGR2RGB), step, dataformats="HWC")
    if "horizon" in out:
        heat = torch.sigmoid(out["horizon"][0, 0]).cpu().numpy()
        over = horizon_heatmap_picture(bgr, None, heat, pad=tuple(int(v) for v in sample["pad"][0]),
                                       down_ratio=cfg.data.down_ratio, frame=f"val {fid}")
        writer.add_image("val/horizon_heatmap", cv2.cvtColor(over, cv2.COLOR_BGR2RGB), step, dataformats="HWC")
