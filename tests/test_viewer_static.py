"""The viewer's static files: what ``static_response`` serves and what it refuses."""

from __future__ import annotations

import re

import pytest

from vststream.publishers.viewer import VIEWER_DIR, static_response


def test_root_and_index_give_the_page() -> None:
    for path in ("/", "", "/index.html", "/?mode=file", "/index.html?token=abc#x"):
        found = static_response(path)
        assert found is not None, path
        status, ctype, body = found
        assert status == 200
        assert ctype.startswith("text/html")
        assert b'<canvas id="view"' in body


def test_script_and_style_have_their_types() -> None:
    js = static_response("/viewer.js")
    css = static_response("/viewer.css")
    assert js is not None and js[1].startswith("text/javascript") and b"requestAnimationFrame" in js[2]
    assert css is not None and css[1].startswith("text/css") and b"#view" in css[2]


@pytest.mark.parametrize("path", [
    "/../commands/view.py", "/..%2fcommands%2fview.py", "/%2e%2e/errors.py", "/__init__.py",
    "//etc/passwd", "/etc/passwd", "/sub/index.html", "/.hidden.js", "/missing.js", "/index.htm",
    "/viewer.js/..", "/..", "/%00.js", "/C:\\windows.js",
])
def test_refuses_anything_else(path: str) -> None:
    assert static_response(path) is None


def test_page_loads_nothing_from_elsewhere() -> None:
    """No CDN: every src/href in the page is a local file that static_response serves (or data:)."""
    html = (VIEWER_DIR / "index.html").read_text()
    refs = re.findall(r'(?:src|href)="([^"]+)"', html)
    assert refs
    for ref in refs:
        if ref.startswith("data:"):
            continue
        assert "//" not in ref and ":" not in ref, ref
        assert static_response("/" + ref) is not None, ref
    for name in ("viewer.js", "viewer.css"):
        text = (VIEWER_DIR / name).read_text()
        assert "http://" not in text and "https://" not in text, name
        assert "import(" not in text and "importScripts" not in text, name
