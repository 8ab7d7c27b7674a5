"""Where the shared data lies: real sensor clouds (``realdata/``) and scanned objects (``objects/``).

One rule for every part (tests, benchmarks, renderer, simulated robot): ``$CROWDGRASP_SHARED_DIR``;
else ``shared/`` beside the checkout; else ``/work/shared``, where a checkout cloned somewhere else
(a CI runner's temporary folder) still finds it.
"""

from __future__ import annotations

import os
from pathlib import Path

_BESIDE_CHECKOUT = Path(__file__).resolve().parents[1].parent / "shared"
_WORKPLACE = Path("/work/shared")


def shared_dir() -> Path:
    """The shared data folder (it may be missing: callers that need it say so or skip)."""
    env = os.environ.get("CROWDGRASP_SHARED_DIR")
    if env:
        return Path(env)
    return _BESIDE_CHECKOUT if _BESIDE_CHECKOUT.exists() or not _WORKPLACE.exists() else _WORKPLACE
