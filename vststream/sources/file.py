"""``file://`` URLs: dispatch by extension to the C3D replay (``.c3d``) or the recording replay (``.vstm``)."""

from __future__ import annotations

from typing import ClassVar

from vststream.errors import SourceError
from vststream.frames import MarkerFrame
from vststream.sources.base import Source, SourceInfo, SourceUrl
from vststream.sources.c3d import C3DSource, url_path
from vststream.sources.vstm_file import VstmFileSource

_BY_EXTENSION: dict[str, type[Source]] = {".c3d": C3DSource, ".vstm": VstmFileSource}


class FileSource(Source):
    """A thin wrapper that forwards to the source for the file's extension (shares its counters)."""

    URL_FORMS: ClassVar[tuple[str, ...]] = C3DSource.URL_FORMS + VstmFileSource.URL_FORMS
    DESCRIPTION: ClassVar[str] = "replay a file: C3D trial (.c3d) or vststream recording (.vstm)"

    def __init__(self, url: SourceUrl) -> None:
        super().__init__(url)
        path = url_path(url)
        ext = "." + path.rsplit(".", 1)[-1].lower() if "." in path else ""
        cls = _BY_EXTENSION.get(ext)
        if cls is None:
            known = ", ".join(sorted(_BY_EXTENSION))
            raise SourceError(
                f"source URL {url.raw!r}: unknown file type {ext or '(none)'!r}; known: {known}"
            )
        self.inner: Source = cls.from_url(url)
        self.counters = self.inner.counters

    @property
    def info(self) -> SourceInfo:
        return self.inner.info

    async def open(self) -> None:
        await self.inner.open()

    async def read(self) -> MarkerFrame | None:
        return await self.inner.read()

    async def close(self) -> None:
        await self.inner.aclose()
