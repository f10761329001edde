"""Output paths checked before any work starts (kept for its importers; the implementation, with the probe
file and the free-disk check, is :func:`monocd.engine.rundir.check_output`)."""

from __future__ import annotations

from monocd.engine.rundir import check_output

__all__ = ["check_output"]
