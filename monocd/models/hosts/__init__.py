"""Detection hosts that carry MonoCD's complementary branch (``model.host``).

``HOSTS`` maps each ``model.host`` value to its host class (the contract: :mod:`monocd.models.hosts.base`).
"""

from __future__ import annotations

from monocd.errors import MonocdError
from monocd.models.hosts.base import Host
from monocd.models.hosts.monocon import MonoConHost
from monocd.models.hosts.monodle import MonoDLEHost
from monocd.models.hosts.monoflex import MonoFlexHost
from monocd.models.hosts.smoke import SMOKEHost

HOSTS: dict[str, type] = {
    "monoflex": MonoFlexHost,
    "monodle": MonoDLEHost,
    "monocon": MonoConHost,
    "smoke": SMOKEHost,
}


def available_hosts() -> tuple[str, ...]:
    return tuple(HOSTS)


def host_class(name: str) -> type:
    """The host class registered as ``name`` (a :class:`MonocdError` for an unknown host)."""
    if name not in HOSTS:
        raise MonocdError(f"model.host must be one of {', '.join(HOSTS)}, got {name!r}")
    return HOSTS[name]


__all__ = ["HOSTS", "Host", "MonoConHost", "MonoDLEHost", "MonoFlexHost", "available_hosts", "host_class"]
