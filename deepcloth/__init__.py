"""deepcloth: a 3D scan of a clothed person → editable, animated garments (DeepCloth, TPAMI 2022)."""

from __future__ import annotations

import os as _os

# Warp prints a banner and CUDA warnings on import; keep them out of the user's way.
_os.environ.setdefault("WARP_QUIET", "1")

__version__ = "0.1.0"
