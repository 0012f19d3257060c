"""``GET /ui``: a viewer page for the REST API, and ``GET /ui/demo/{name}``: the bundled demo frame.

The page (``service/ui/``: HTML, JS and CSS, no build step) runs in the browser and calls the
public API (``POST /v1/refine``, ``GET /v1/models``) with the API key the user types, as any
client does; nothing it loads comes from outside this server.
"""

from __future__ import annotations

import html
import re
from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, HTMLResponse
from starlette.staticfiles import StaticFiles

import rice_engine
from rice_engine.types import ParamSpec, param_specs

router = APIRouter(include_in_schema=False)

UI_DIR = Path(__file__).resolve().parents[2] / "ui"
ASSETS_URL = "/ui/assets"
DEMO_DIR = Path(rice_engine.__file__).resolve().parent / "assets" / "demo"
DEMO_FILES = {"rgb.png": "image/png", "depth.png": "image/png", "initial.png": "image/png",
              "meta.json": "application/json"}
NO_CACHE = {"Cache-Control": "no-cache"}


# where page_html() puts the controls index.html lacks, per request group (tree.*, budget.*)
_SLOTS = {"tree": '<div class="grid3" id="more-params">', "budget": '<div class="grid3" id="more-budget">'}


def _control(spec: ParamSpec) -> str:
    """A form control for one RefineParams field (what the page's hand-laid ones look like)."""
    name, title = f"{spec.wire}.{spec.name}", html.escape(spec.describe(), quote=True)
    label = spec.name.replace("_", " ") + (f" ({spec.unit})" if spec.unit else "")
    if spec.kind == "bool":
        return (f'<label title="{title}">{label} <select name="{name}" data-kind="bool"><option value="">default'
                f'</option><option value="true">true</option><option value="false">false</option></select></label>')
    bounds = f' min="{spec.lo:g}"' if spec.lo is not None and not spec.lo_open else ""
    bounds += "" if spec.hi is None else f' max="{spec.hi:g}"'
    step = "1" if spec.kind == "int" else "any"
    return f'<label title="{title}">{label} <input name="{name}" type="number"{bounds} step="{step}"></label>'


def page_html() -> str:
    """index.html with a control for every tree / budget field of ``RefineParams`` it does not lay out itself,
    so that a new parameter appears in the viewer's form without an edit to the page."""
    page = (UI_DIR / "index.html").read_text()
    present = set(re.findall(r'name="((?:tree|budget)\.\w+)"', page))
    if re.search(r'name="op"', page):
        present.add("tree.ops")  # one checkbox per operation
    for group, slot in _SLOTS.items():
        extra = [_control(s) for s in param_specs() if s.wire == group and f"{group}.{s.name}" not in present
                 and s.kind != "ops"]
        if extra:
            page = page.replace(slot, slot + "".join(extra), 1)
    return page


@router.get("/ui")
async def ui_page() -> HTMLResponse:
    return HTMLResponse(page_html(), headers=NO_CACHE)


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
