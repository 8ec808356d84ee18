"""vststream: live motion-capture streaming server.

Reads Vicon skeleton templates (.vst) and subject files (.vsk), labels unlabeled 3D marker
clouds against them, solves the skeleton pose and streams segment poses to clients.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
