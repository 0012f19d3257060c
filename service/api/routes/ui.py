"""``GET /ui``: a viewer page for the REST API, and ``GET /ui/demo/{name}``: the bundled demo frame.

The page (``service/ui/``: HTML, JS and CSS, no build step) runs in the browser and calls the
public API (``POST /v1/refine``, ``GET /v1/models``) with the API key the user types, as any
client does; nothing it loads comes from outside this server.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse
from starlette.staticfiles import StaticFiles

import rice_engine

router = APIRouter(include_in_schema=False)

UI_DIR = Path(__file__).resolve().parents[2] / "ui"
ASSETS_URL = "/ui/assets"
DEMO_DIR = Path(rice_engine.__file__).resolve().parent / "assets" / "demo"
DEMO_FILES = {"rgb.png": "image/png", "depth.png": "image/png", "initial.png": "image/png",
              "meta.json": "application/json"}
NO_CACHE = {"Cache-Control": "no-cache"}


@router.get("/ui")
async def ui_page() -> FileResponse:
    return FileResponse(UI_DIR / "index.html", media_type="text/html", headers=NO_CACHE)


@router.get("/ui/demo/{name}")
async def demo_file(name: str) -> FileResponse:
    """One file of the bundled demo frame (rice_engine/assets/demo): rgb.png, depth.png, initial.png, meta.json."""
    path = DEMO_DIR / name
    if name not in DEMO_FILES or not path.is_file():
        raise HTTPException(404, f"no demo file {name!r}; the demo frame has {', '.join(DEMO_FILES)}")
    return FileResponse(path, media_type=DEMO_FILES[name], headers=NO_CACHE)


def mount(app) -> None:
    """The page's scripts and styles under ``ASSETS_URL``."""
    app.mount(ASSETS_URL, StaticFiles(directory=UI_DIR), name="ui-assets")
