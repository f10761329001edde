"""monocd: MonoCD (CVPR 2024) monocular 3D object detection with complementary depths, in plain PyTorch."""

__version__ = "0.1.0"
