"""Publisher lookup by name through the ``vststream.publishers`` entry-point group.

Built-ins (``websocket``, ``udp``, ``record``) are registered there like any third-party
publisher; the table below is the fallback when the package metadata is not installed.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from vststream.errors import PublisherError
from vststream.publishers.base import Publisher

GROUP = "vststream.publishers"
BUILTIN = {
    "websocket": "vststream.publishers.websocket:WebSocketPublisher",
    "udp": "vststream.publishers.udp:UdpPublisher",
    "record": "vststream.publishers.recorder:RecordPublisher",
}


def available() -> dict[str, str]:
    """Name → ``module:Class`` of every known publisher."""
    out = dict(BUILTIN)
    for ep in entry_points(group=GROUP):
        out[ep.name] = ep.value
    return out


def publisher_class(name: str) -> type[Publisher]:
    target = available().get(name)
    if target is None:
        raise PublisherError(f"unknown publisher {name!r} (known: {', '.join(sorted(available()))})")
    mod_name, _, attr = target.partition(":")
    try:
        cls = getattr(importlib.import_module(mod_name), attr)
    except (ImportError, AttributeError) as exc:
        raise PublisherError(f"publisher {name!r} ({target}) cannot be loaded: {exc}") from exc
    if not (isinstance(cls, type) and issubclass(cls, Publisher)):
        raise PublisherError(f"publisher {name!r} ({target}) is not a Publisher")
    return cls
