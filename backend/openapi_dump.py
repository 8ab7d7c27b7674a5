"""Print the REST API's OpenAPI document (JSON) to stdout, for the frontend's generated client.

`npm --prefix frontend run gen:api` runs this and feeds the result to openapi-typescript. The app is
built over a throwaway data dir so that dumping the spec never touches a real install's database.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any


def openapi_document() -> dict[str, Any]:
    """The OpenAPI document of the app as `crowdgrasp serve` builds it."""
    from backend.core.config import Settings
    from backend.main import create_app

    with tempfile.TemporaryDirectory(prefix="crowdgrasp-openapi-") as tmp:
        settings = Settings(data_dir=Path(tmp), database_url=None)
        return create_app(settings, run_reaper=False).openapi()


def main() -> None:
    json.dump(openapi_document(), sys.stdout, indent=2)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
