"""Detection hosts that carry MonoCD's complementary branch (``model.host``).

``HOSTS`` maps each ``model.host`` value to its host class (the contract: :mod:`monocd.models.hosts.base`).
A host whose module is not part of this build is a placeholder that raises a clear error when built.
"""

from __future__ import annotations

from monocd.errors import MonocdError
from monocd.models.hosts.base import Host
from monocd.models.hosts.monocon import MonoConHost
from monocd.models.hosts.monoflex import MonoFlexHost


class _Unavailable:
    """Placeholder for a host whose implementation has not landed in this build."""

    def __init__(self, name: str) -> None:
        self.name = name

    def _fail(self):
        raise MonocdError(f"host {self.name!r} is not available in this build (known: {', '.join(available_hosts())})")

    def __call__(self, *args, **kwargs):
        self._fail()

    def __getattr__(self, item: str):
        if item.startswith("__"):
            raise AttributeError(item)
        self._fail()


HOSTS: dict[str, type] = {
    "monoflex": MonoFlexHost,
    "monodle": _Unavailable("monodle"),  # type: ignore[dict-item]
    "monocon": MonoConHost,
}


def available_hosts() -> tuple[str, ...]:
    return tuple(k for k, v in HOSTS.items() if not isinstance(v, _Unavailable))


def host_class(name: str) -> type:
    """The host class registered as ``name`` (a :class:`MonocdError` for an unknown or unavailable host)."""
    if name not in HOSTS:
        raise MonocdError(f"model.host must be one of {', '.join(HOSTS)}, got {name!r}")
    cls = HOSTS[name]
    if isinstance(cls, _Unavailable):
        cls()
    return cls


__all__ = ["HOSTS", "Host", "MonoConHost", "MonoFlexHost", "available_hosts", "host_class"]
