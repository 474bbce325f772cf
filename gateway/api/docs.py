"""`/docs` (Swagger UI) and `/redoc` (ReDoc) from vendored files, so they work offline.

FastAPI's own pages load Swagger UI, ReDoc, a favicon and Google Fonts from the internet; on
a gateway without internet they stay blank. `install_docs(app)` replaces those two routes
with the same pages pointing at copies under gateway/api/static/vendor/ (versions and
licences in its README.md), Swagger UI's online validator off. What it does not do: change
the OpenAPI document (still /openapi.json) or the other routes.
"""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from starlette.routing import Route

VENDOR = "/static/vendor"
SWAGGER_JS = f"{VENDOR}/swagger-ui/swagger-ui-bundle.js"
SWAGGER_CSS = f"{VENDOR}/swagger-ui/swagger-ui.css"
FAVICON = f"{VENDOR}/swagger-ui/favicon-32x32.png"
REDOC_JS = f"{VENDOR}/redoc/redoc.standalone.js"


def install_docs(app: FastAPI) -> None:
    """Serve /docs and /redoc from the vendored assets instead of a CDN."""
    openapi_url = app.openapi_url or "/openapi.json"
    app.router.routes[:] = [
        r for r in app.router.routes if not (isinstance(r, Route) and r.path in ("/docs", "/redoc"))
    ]

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=openapi_url,
            title=f"{app.title} API",
            swagger_js_url=SWAGGER_JS,
            swagger_css_url=SWAGGER_CSS,
            swagger_favicon_url=FAVICON,
            oauth2_redirect_url=app.swagger_ui_oauth2_redirect_url,
            swagger_ui_parameters={"validatorUrl": None},
        )

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url=openapi_url,
            title=f"{app.title} API",
            redoc_js_url=REDOC_JS,
            redoc_favicon_url=FAVICON,
            with_google_fonts=False,
        )
