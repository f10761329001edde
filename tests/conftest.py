from pathlib import Path

import pytest
import torch

FIXTURES = Path(__file__).parent / "fixtures"
KITTI_FIXTURE = FIXTURES / "kitti"
FIXTURE_IDS = ("000000", "000001", "000002")

torch.set_num_threads(1)


@pytest.fixture
def kitti_root() -> Path:
    return KITTI_FIXTURE


def fixture_camera_and_plane(frame: str):
    """``(Calibration, plane [4] float64)`` of a real fixture frame."""
    from monocd.data.kitti import read_p2, read_plane
    from monocd.geometry import Calibration

    calib = Calibration(torch.from_numpy(read_p2(KITTI_FIXTURE / "training" / "calib" / f"{frame}.txt")))
    plane = torch.from_numpy(read_plane(KITTI_FIXTURE / "training" / "planes" / f"{frame}.txt"))
    return calib, plane
