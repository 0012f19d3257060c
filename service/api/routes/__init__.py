"""One module per resource; ``ROUTERS`` is what the app includes, in order, and ``MOUNTS`` the
static folders it mounts (the docs' and the viewer's assets)."""

from . import docs, health, metrics, models, refine, score, ui

ROUTERS = [refine.router, score.router, health.router, metrics.router, models.router, docs.router, ui.router]
MOUNTS = [docs.mount, ui.mount]
