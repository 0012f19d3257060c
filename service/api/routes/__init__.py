"""One module per resource; ``ROUTERS`` is what the app includes, in order."""

from . import health, metrics, models, refine, score

ROUTERS = [refine.router, score.router, health.router, metrics.router, models.router]
