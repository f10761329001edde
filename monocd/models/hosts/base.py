"""The host contract: what a center-based detector must provide to run in :class:`~monocd.models.detector.MonoCD`
and to carry MonoCD's complementary branch (:mod:`monocd.models.complementary`).

A host is "its own heads, losses, targets and decode" on the neck's stride-4 feature map (the backbone and
neck are built by ``MonoCD``). It is an ``nn.Module`` class with:

Class attributes
    ``name`` (the ``model.host`` value), ``num_comp_depths`` (``G``: complementary depths it supports, e.g.
    3 for MonoFlex's keypoint groups, 1 for a host that gives only its projected 3D centre),
    ``fuses_complementary_stems`` (True: the host puts the branch's 3x3 stems into its own fused stem and
    passes them on; False: ``ComplementaryBranch(own_stems=True)``), ``branch_names`` (names of its ``D``
    own depth branches, for ``analyze``; the first is ``direct``), ``comp_branch_names`` (names of its ``G``
    complementary depths; ``comp_center`` for the one at the box centre), ``target_keys`` (the Batch keys
    its losses read).

Constructor (keyword-only)
    ``in_channels`` (neck channels), ``num_classes``, ``head_conv``, ``complementary`` (a
    :class:`~monocd.models.complementary.ComplementaryBranch` with ``num_depths = num_comp_depths``, or
    ``None``), plus explicit host-specific keywords (MonoFlex: ``edge_fusion``). ``MonoCD`` passes the
    host-specific ones from ``host_options``.

Methods (``losses``, ``host_objects``, ``decode`` and ``encode_targets`` are static: pure functions of
tensors, callable on the class without a built network, e.g. by ``monocd.engine.build.build_loss``)
    ``forward(features, edge_indices=None, edge_len=None) -> dict[str, Tensor]``: raw maps ``[B, ch, Ho, Wo]``
        (pre-activation); with a branch also ``horizon [B, 1, Ho, Wo]`` and ``comp_log_sigma [B, G, Ho, Wo]``.
        Hosts without edge fusion ignore the two extra arguments.
    ``losses(outputs, batch, **kw) -> dict[str, Tensor]``: named weighted terms whose sum is the objective;
        keywords those of :func:`monocd.models.losses.compute_losses`; ``monocd.engine.build.build_loss``
        passes exactly ``weights`` (:class:`~monocd.models.losses.LossWeights`), ``dim_mean``,
        ``complementary``, ``camera_height``, ``down_ratio``, ``num_positive_reducer``, ``num_replicas``,
        ``comp_gradient``, ``horizon_fit``, ``y_source`` (``horizon`` | ``fixed`` | ``plane`` | ``local``),
        ``comp_form``, ``horizon_only``, ``y_glo_doubled_center``, ``comp_loss_sum``. A host uses the
        complementary fields of ``weights`` (``compensated_depth``, ``horizon_hm``) and may keep its own
        weights for its own terms. It computes the complementary terms with the functions of
        :mod:`monocd.models.complementary` on its :class:`HostObjects` (training ``y_glo``:
        :func:`monocd.models.losses.training_y_glo`, ``bottom_uv=`` for its own ground-truth bottom centre;
        ``local``: :func:`~monocd.models.complementary.local_ground_height`).
    ``host_objects(outputs, *, index, cls, pad, dim_mean, down_ratio, P2, image_size=None,
        depth_range=(0.1, 100.0), uncertainty_range=None) -> HostObjects``: the contract record of the objects at the flat output pixels
        ``index [B, N]`` (classes ``cls [B, N]``), batched ``[B, N]``.
    ``decode(outputs, **kw) -> dict[str, Tensor]``: the "Decoded detections" dict of ``docs/interfaces.md``;
        keywords those of :func:`monocd.models.decode.decode` (``P2``, ``pad``, ``image_size``, ``dim_mean``,
        ``complementary``, ``down_ratio``, ``max_detections``, ``score_threshold``, ``camera_height``,
        ``horizon_fit``, ``mask_invalid_groups``, ``y_source``, ``plane``, ``comp_form``, ``indices``,
        ``index_cls``, ``uncertainty_as_confidence``, ``released_semantics``, ...); a host ignores those
        without meaning for it (e.g. ``mask_invalid_groups`` with one segment) but accepts them; one that
        cannot honour a switch (``released_semantics=True`` reproduces the MonoCD release, a MonoFlex host)
        raises a :class:`~monocd.errors.MonocdError`. ``depths`` / ``sigmas`` list the
        host's D branches, then the G complementary ones; ``keypoints`` may be ``[B, K, 0, 2]``.
    ``encode_targets(objects, P2, ground_plane, image_size, **target_kwargs) -> dict[str, np.ndarray]``
        (static): one image's targets, called by :class:`~monocd.data.dataset.KittiDataset`; a host that
        needs more than MonoFlex's Batch keys calls :func:`monocd.data.targets.encode_targets` and adds its
        own (documented in its module).
"""

from __future__ import annotations

from typing import ClassVar, Protocol, runtime_checkable

import numpy as np
from torch import Tensor

from monocd.models.complementary import HostObjects


@runtime_checkable
class Host(Protocol):
    """Structural type of a host module (see the module docstring for the full contract)."""

    name: ClassVar[str]
    num_comp_depths: ClassVar[int]
    fuses_complementary_stems: ClassVar[bool]
    branch_names: ClassVar[tuple[str, ...]]
    comp_branch_names: ClassVar[tuple[str, ...]]
    target_keys: ClassVar[tuple[str, ...]]

    def forward(self, features: Tensor, edge_indices: Tensor | None = None,
                edge_len: Tensor | None = None) -> dict[str, Tensor]: ...

    @staticmethod
    def losses(outputs: dict[str, Tensor], batch: dict, **kwargs) -> dict[str, Tensor]: ...

    @staticmethod
    def host_objects(outputs: dict[str, Tensor], *, index: Tensor, cls: Tensor, pad: Tensor,
                     dim_mean: Tensor, down_ratio: int, **kwargs) -> HostObjects: ...

    @staticmethod
    def decode(outputs: dict[str, Tensor], **kwargs) -> dict[str, Tensor]: ...

    @staticmethod
    def encode_targets(objects, P2, ground_plane, image_size: tuple[int, int], **kwargs) -> dict[str, np.ndarray]: ...
