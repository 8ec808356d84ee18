"""The browser viewer: a static page (HTML, JS, CSS in this package directory) served over HTTP.

``static_response(path)`` is what an HTTP server calls for a GET that is not its WebSocket
upgrade: it returns ``(status, content_type, body)`` for a file of the page, or ``None`` when the
path is not one of them (the caller answers 404). Only plain file names directly in this
directory with a known suffix are served, so ``..``, absolute paths, encoded separators and
Python sources are refused. The page itself has no build step and fetches nothing from the
internet: it connects back to the WebSocket API of the host that served it.
"""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

VIEWER_DIR = Path(__file__).resolve().parent

CONTENT_TYPES: dict[str, str] = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
}

# A served name: one path component, letters/digits/._-, not starting with a dot.
_NAME_RE = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9._-]*$")

# Page files are small; anything bigger is not ours (bounds the read).
MAX_STATIC_BYTES = 2 * 1024 * 1024


def static_response(path: str) -> tuple[int, str, bytes] | None:
    """The viewer file for an HTTP request path (query and fragment ignored), or ``None``.

    ``/`` and ``/index.html`` give the page; ``/viewer.js`` and ``/viewer.css`` its parts.
    """
    clean = path.split("?", 1)[0].split("#", 1)[0]
    name = unquote(clean)
    if name.startswith("/"):
        name = name[1:]
    if name in ("", "index.html"):
        name = "index.html"
    if not _NAME_RE.match(name) or ".." in name:
        return None
    suffix = Path(name).suffix
    content_type = CONTENT_TYPES.get(suffix)
    if content_type is None:
        return None
    file = VIEWER_DIR / name
    try:
        if file.parent != VIEWER_DIR or not file.is_file() or file.stat().st_size > MAX_STATIC_BYTES:
            return None
        body = file.read_bytes()
    except OSError:
        return None
    return 200, content_type, body
