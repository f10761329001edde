"""Deployment: ONNX export of the network with its peak stage (:mod:`monocd.deploy.export`) and an
onnxruntime runner followed by the torch decoder (:mod:`monocd.deploy.onnx_runner`).

Both need the optional ``deploy`` extra (``pip install -e '.[deploy]'``: onnx, onnxruntime, onnxscript);
they import it lazily, and nothing of the torch training / inference path imports this package. This
file holds only constants, so that ``monocd --help`` does not import torch for them.
"""

#: Export routes for the deformable convolutions: ONNX ``DeformConv`` or ``GridSample`` + standard ops.
ROUTES: tuple[str, ...] = ("native", "standard")
#: Lowest opset per route: DeformConv is opset 19; the dynamo exporter writes opset-18 ops (GridSample is 16).
MIN_OPSET: dict[str, int] = {"native": 19, "standard": 18}
DEFAULT_OPSET = 19
