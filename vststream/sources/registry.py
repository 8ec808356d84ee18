"""Source registry: URL scheme -> ``Source`` class, through the ``vststream.sources`` entry points.

A third-party source is a package with one entry point::

    [project.entry-points."vststream.sources"]
    mydevice = "mypkg.source:MyDeviceSource"

Classes are imported only when asked for, so a missing optional extra never breaks the others.
"""

from __future__ import annotations

from importlib.metadata import EntryPoint, entry_points

from vststream.errors import MissingExtraError, SourceError
from vststream.sources.base import Source, SourceUrl

GROUP = "vststream.sources"
#: Which extra provides the library a built-in source needs.
_EXTRA_OF_MODULE = {"can": "can", "serial": "serial", "serial_asyncio_fast": "serial", "ezc3d": "c3d"}


def source_entry_points() -> dict[str, EntryPoint]:
    return {ep.name.lower(): ep for ep in entry_points(group=GROUP)}


def load_source_class(name: str) -> type[Source]:
    eps = source_entry_points()
    ep = eps.get(name.lower())
    if ep is None:
        known = ", ".join(sorted(eps)) or "(none installed)"
        raise SourceError(f"unknown source scheme {name!r}; known: {known}")
    try:
        cls = ep.load()
    except ImportError as exc:
        missing = (exc.name or "").split(".")[0]
        if missing in _EXTRA_OF_MODULE:
            raise MissingExtraError(_EXTRA_OF_MODULE[missing], missing) from exc
        raise SourceError(f"source {name!r} ({ep.value}) cannot be imported: {exc}") from exc
    if not (isinstance(cls, type) and issubclass(cls, Source)):
        raise SourceError(f"entry point {name!r} ({ep.value}) is not a vststream Source class")
    return cls


def open_source(url: str) -> Source:
    """Build the source for ``url`` (not yet opened: use ``async with open_source(url) as src``)."""
    parsed = SourceUrl.parse(url)
    return load_source_class(parsed.scheme).from_url(parsed)


def list_sources() -> list[tuple[str, type[Source]]]:
    """Every registered source that can be imported, sorted by scheme."""
    out: list[tuple[str, type[Source]]] = []
    for name in sorted(source_entry_points()):
        try:
            out.append((name, load_source_class(name)))
        except (SourceError, MissingExtraError):
            continue
    return out


def unavailable_sources() -> dict[str, str]:
    """Registered sources that cannot be imported here, with the reason."""
    out: dict[str, str] = {}
    for name in sorted(source_entry_points()):
        try:
            load_source_class(name)
        except (SourceError, MissingExtraError) as exc:
            out[name] = str(exc)
    return out
