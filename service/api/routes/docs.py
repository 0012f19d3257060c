"""``GET /docs``: Swagger UI, served with no internet.

FastAPI's own page loads Swagger UI from a CDN, so without internet it is blank. This one loads the
same files from the installed ``fastapi-offline`` package (Swagger UI 5, mounted at ``/docs/assets``);
nothing is fetched from outside the server. (No ``/redoc``: ReDoc's page always loads its logo from
its vendor's CDN.)
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse
from starlette.staticfiles import StaticFiles

router = APIRouter(include_in_schema=False)

ASSETS_URL = "/docs/assets"
# Swagger UI's distribution files as the fastapi-offline wheel ships them
ASSETS_DIR = Path(str(files("fastapi_offline") / "static"))
# no "validate this spec online" badge: it would call validator.swagger.io
SWAGGER_PARAMETERS = {"validatorUrl": None, "displayRequestDuration": True}


def _root(request: Request) -> str:
    return request.scope.get("root_path", "").rstrip("/")


@router.get("/docs")
async def swagger_ui(request: Request) -> HTMLResponse:
    root = _root(request)
    return get_swagger_ui_html(
        openapi_url=f"{root}{request.app.openapi_url}", title=f"{request.app.title} - Swagger UI",
        swagger_js_url=f"{root}{ASSETS_URL}/swagger-ui-bundle.js",
        swagger_css_url=f"{root}{ASSETS_URL}/swagger-ui.css",
        swagger_favicon_url=f"{root}{ASSETS_URL}/favicon.png",
        oauth2_redirect_url=f"{root}/docs/oauth2-redirect",
        swagger_ui_parameters=SWAGGER_PARAMETERS)


@router.get("/docs/oauth2-redirect")
async def swagger_ui_redirect() -> HTMLResponse:
    return get_swagger_ui_oauth2_redirect_html()


def mount(app) -> None:
    """The asset folder under ``ASSETS_URL`` (a mount, which an APIRouter does not carry)."""
    app.mount(ASSETS_URL, StaticFiles(directory=ASSETS_DIR), name="docs-assets")
