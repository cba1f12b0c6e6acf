"""Where tests find the reference data: ``$MGSLAM_DATA``, else the checkout's sibling shared/data.

Tests that need it skip, naming the folder, when it is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

SHARED_DATA = Path(
    os.environ.get("MGSLAM_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data"
)
