"""The MonoFlex host's training losses in keyword form (spec §5 with the fixes of DESIGN §3).

The terms themselves are :class:`~monocd.models.hosts.monoflex.MonoFlexHost`'s (its ``own_losses``), with the
complementary ones and the empty-batch guard of the host base class (:mod:`monocd.models.hosts.base`).
:func:`compute_losses` builds the typed :class:`~monocd.models.hosts.base.LossOptions` from keywords:
``weights`` (MonoFlex's own term weights), ``comp_weights`` (the complementary ones), and every field of
``LossOptions`` by name (an unknown keyword is a ``TypeError``).

Means are sums divided by ``max(1, count)``. Under DDP ``num_positive_reducer`` sums each count over the
``num_replicas`` processes and every process divides by ``max(1, global count) / num_replicas``: DDP's
gradient average then equals one process on the whole batch, also when a rank has no objects (the clamp
is applied to the global count, never to a rank's share). Values read at empty slots are detached copies,
so degenerate formulas there (e.g. a zero-height keypoint segment) can never send NaN gradients into the
network.
"""

from __future__ import annotations

from monocd.models.complementary import training_y_glo
from monocd.models.hosts.base import COMP_TERMS, ComplementaryWeights
from monocd.models.hosts.monoflex import LOSS_NAMES as _OWN_NAMES
from monocd.models.hosts.monoflex import MonoFlexHost, MonoFlexLossWeights
from monocd.models.terms import focal_loss, giou_loss_ltrb

__all__ = ["LOSS_NAMES", "ComplementaryWeights", "LossWeights", "compute_losses", "focal_loss", "giou_loss_ltrb",
           "training_y_glo"]

#: MonoFlex's own term weights (the complementary ones are :class:`ComplementaryWeights`)
LossWeights = MonoFlexLossWeights
#: Names of the returned terms, in the release's order (the baseline lacks the last two MonoCD terms).
LOSS_NAMES: tuple[str, ...] = (*_OWN_NAMES, *COMP_TERMS)


#: Named, weighted MonoFlex / MonoCD loss terms; the training objective is their sum (``weights``: MonoFlex's
#: own term weights; other keywords: the fields of :class:`~monocd.models.hosts.base.LossOptions`).
compute_losses = MonoFlexHost.losses_kw
