"""The web dashboard: the static files built from ``service/web/`` (``npm run build``), served under ``/``.

The API keeps its paths; the dashboard owns ``/`` (its page), ``/assets/...`` (the bundled scripts and
styles) and nothing else, and navigates with the URL fragment (``/#/jobs/{id}``), so no dashboard path
can shadow an API route. The built files live in ``service/dashboard/`` (package data of the Python
package). When they were never built, ``/`` answers 503 with a problem body saying how to build them.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from service.errors import Unavailable

DASHBOARD_DIR = Path(__file__).resolve().parent.parent / "dashboard"
"""Where ``npm run build`` in ``service/web/`` writes the dashboard (``index.html``, ``assets/``)."""

BUILD_HINT = "run `bash scripts/setup.sh` (or `npm ci && npm run build` in service/web/) to build it"


def dashboard_built(folder: Path = DASHBOARD_DIR) -> bool:
    return (folder / "index.html").is_file()


def mount_dashboard(app: FastAPI, folder: Path = DASHBOARD_DIR) -> None:
    """Serve ``folder/index.html`` at ``/`` and ``folder/assets/`` at ``/assets``.

    Call after the API routers are included (the routes here are the last to match).
    """

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        page = folder / "index.html"
        if not page.is_file():
            raise Unavailable(f"the web dashboard is not built ({page} is missing): {BUILD_HINT}")
        # The page names its hashed assets: it must be fetched again after a rebuild.
        return FileResponse(page, media_type="text/html", headers={"Cache-Control": "no-cache"})

    assets = folder / "assets"
    # check_dir=False: a dashboard built after the server started is served without a restart.
    app.mount("/assets", StaticFiles(directory=assets, check_dir=False), name="dashboard-assets")
