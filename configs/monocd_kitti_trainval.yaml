# For a KITTI test-server submission: train on train+val (7481 frames), then
#   monocd eval configs/monocd_kitti_trainval.yaml --ckpt runs/trainval/last.pth --split test
base: monocd_kitti.yaml
data:
  train_split: trainval
eval:
  interval: 0                # no held-out val; the last epoch is the submitted model
