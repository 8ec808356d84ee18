from __future__ import annotations

import sys

from vststream.cli import main

sys.exit(main())
