"""The one error tree of vststream.

Every error a user can cause (a bad file, a bad config, a bad URL) is a ``VstStreamError``
whose message says what and where. Third-party errors are wrapped with ``raise ... from``.
Remote garbage (a corrupt datagram, a CRC failure) is *not* an exception: decoders count it.
"""

from __future__ import annotations


class VstStreamError(Exception):
    """Base of every error vststream raises on purpose."""


class TemplateError(VstStreamError):
    """A skeleton template / subject file that cannot be used.

    The message names the file, the line and the element: ``Test.vsk line 212: marker 'LASI'
    refers to unknown segment 'Pelvs'``.
    """

    def __init__(self, message: str, *, path: str | None = None, line: int | None = None) -> None:
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f" line {line}"
            where += ": "
        super().__init__(where + message)
        self.path = path
        self.line = line
        self.detail = message


class ExpressionError(TemplateError):
    """A parameter expression that does not parse, names an unknown parameter or is cyclic."""


class ConfigError(VstStreamError):
    """Bad configuration; carries every problem found, each with its key path."""

    def __init__(self, problems: list[str]) -> None:
        self.problems = list(problems)
        super().__init__("; ".join(self.problems) if self.problems else "invalid configuration")


class SourceError(VstStreamError):
    """A source that cannot be opened or configured (bad URL, missing device, missing extra)."""


class PublisherError(VstStreamError):
    """A publisher that cannot be opened or configured."""


class CalibrationError(VstStreamError):
    """A calibration that cannot run (missing required markers, no usable frames)."""


class MissingExtraError(VstStreamError):
    """An optional dependency is not installed: the message says which extra to install."""

    def __init__(self, extra: str, module: str) -> None:
        super().__init__(f"{module} is not installed: install vststream[{extra}]")
        self.extra = extra
        self.module = module
