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
