"""``GET /v1/models``: model version and licence, the shipped weights, devices, limits and defaults."""

from __future__ import annotations

from fastapi import APIRouter

from rice_engine.types import RefineParams

from ..deps import PoolDep, SettingsDep

router = APIRouter(tags=["models"])

LIMITS = ("max_payload_bytes", "max_image_pixels", "max_objects", "max_nodes", "max_edges", "max_iterations",
          "max_branch", "max_perturbations", "max_deadline_ms", "default_deadline_ms", "queue_size")


@router.get("/v1/models", summary="Model version, devices and limits")
async def models(settings: SettingsDep, pool: PoolDep):
    snap = pool.snapshot()
    return {
        "model_version": snap["model_version"],
        "engine": settings.engine,
        "weights": settings.weights or "shipped",
        # what the served weights' licence allows, and every shipped checkpoint with its own
        # (``--weights NAME`` picks one; model card: rice_engine/weights/README.md)
        "licence": snap.get("model_licence"),
        "shipped_weights": snap.get("shipped_weights", []),
        "devices": [{"slot": w["slot"], "device": w["device"], "state": w["state"]} for w in snap["workers"]],
        "limits": {k: getattr(settings, k) for k in LIMITS},
        "limits_policy": {"clamped": ["budget.max_nodes", "budget.max_edges", "budget.deadline_ms",
                                      "tree.iterations", "tree.branch", "tree.perturbations"],
                          "rejected": ["max_payload_bytes (413)", "max_image_pixels (413)",
                                       "max_objects (422)"]},
        "defaults": RefineParams().to_dict(),
    }
