"""Response models and request-body descriptions (they document the API; handlers build plain dicts)."""

from __future__ import annotations

import json
from typing import Any, Optional

from pydantic import BaseModel, Field

from ..pipeline import operations
from .deps import PROTOBUF


TIMINGS_DOC = ("seconds: the engine's stages (its total as engine = search + post_search) and the server's, "
               "read, decode, queue_wait, transfer_to_worker, worker_other, transfer_back, encode and front_end, "
               "which with search and post_search add up to total (docs/performance.md)")


class ImageOut(BaseModel):
    encoding: str = Field(description="png, or raw (little-endian float32)", examples=["png"])
    data: str = Field(description="base64 of the PNG / raw bytes")
    dtype: Optional[str] = Field(None, description="raw only", examples=["float32"])
    shape: Optional[list[int]] = Field(None, description="raw only: [H, W]")


class ObjectOut(BaseModel):
    id: int
    area: int
    bbox: list[int] = Field(description="x0, y0, x1, y1 (exclusive)")
    confidence: float = Field(description="weighted share of the graphs the search weighed that hold this mask "
                                          "(see the model card)")
    op: str = Field(description="initial, split, merge or add")
    uncertain: bool = Field(False, description="on the \"look here\" list: confidence below the checkpoint's "
                                               "threshold")
    doubts: dict[str, float] = Field(default_factory=dict, description="the SO-Nets' doubts about this mask, each "
                                     "the probability that the op would fix it: delete (not an object), split (two "
                                     "objects or more), merge (part of a touching mask)",
                                     examples=[{"delete": 0.02, "split": 0.41, "merge": 0.05}])


class RefineResponseJSON(BaseModel):
    request_id: str
    model_version: str
    width: int
    height: int
    num_objects: int
    labels: Optional[ImageOut] = Field(None, description="uint16 PNG, ids 1..N")
    uncertainty: Optional[ImageOut] = Field(None, description="uint8 PNG (× 255) or raw float32")
    contour_mean: Optional[ImageOut] = None
    objects: list[ObjectOut]
    score: float
    stats: dict[str, Any]
    timings: dict[str, float] = Field(description=TIMINGS_DOC)
    partial: bool = Field(description="the deadline ended the search; the best graph so far")
    notes: list[str] = Field(description="e.g. budgets clamped to server limits")


class ScoredObjectOut(BaseModel):
    id: int = Field(description="the id in the request's labels")
    area: int
    bbox: list[int] = Field(description="x0, y0, x1, y1 (exclusive)")
    keep: Optional[float] = Field(description="1 − DeleteNet's delete probability; null: under min_size, not scored")


class MissedOut(BaseModel):
    id: int = Field(description="its value in missed_labels")
    area: int
    bbox: list[int] = Field(description="x0, y0, x1, y1 (exclusive)")
    keep: float = Field(description="DeleteNet's probability that this uncovered foreground region is an object")


class ScoreResponseJSON(BaseModel):
    request_id: str
    model_version: str
    width: int
    height: int
    score: float = Field(description="SGS-Net's estimate of the labels' quality against the unknown truth, in [0, 1] "
                               "(its training target: 0.5·Fn + 0.5·Fn@.75 for the shipped weights, "
                               "0.8·F + 0.2·F@.75 for the paper's), less the checkpoint's seam and outline terms "
                               "(the score the search compares)")
    num_objects: int
    objects: list[ScoredObjectOut] = Field(description="every id of the labels, in increasing order")
    missed: list[MissedOut] = Field(description="foreground no mask covers (the Add operation's candidates: "
                                    "at least 11 px wide, with depth on 10 % of their pixels)")
    missed_labels: ImageOut = Field(description="uint16 PNG: missed region i painted i, 0 elsewhere")
    timings: dict[str, float] = Field(description=TIMINGS_DOC)
    notes: list[str]


def _multipart(labels: str, labels_doc: str, required: list[str], example: dict, options: str) -> dict:
    return {
        "schema": {
            "type": "object",
            "required": required,
            "properties": {
                "rgb": {"type": "string", "format": "binary", "description": "PNG/JPEG, or .npy uint8 H×W×3"},
                "depth": {"type": "string", "format": "binary",
                          "description": "uint16 PNG (× params.depth_scale metres) or .npy float32 metres"},
                "xyz": {"type": "string", "format": "binary", "description": ".npy float32 H×W×3 metres"},
                labels: {"type": "string", "format": "binary", "description": labels_doc},
                "foreground": {"type": "string", "format": "binary", "description": "mask PNG (non-zero)"},
                "params": {"type": "string", "description": f"JSON object, see {options}",
                           "example": json.dumps(example)},
            },
        },
        "encoding": {"params": {"contentType": "application/json"}},
    }


REFINE_OPENAPI = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": _multipart("initial", "uint8/uint16 label PNG; without it the server's classical "
                                              "segmenter makes one", ["rgb"],
                                              operations.PARAMS_EXAMPLE, "RefineOptions"),
            PROTOBUF: {"schema": {"type": "string", "format": "binary",
                                  "description": "a serialized rice.v1.RefineRequest"}},
        },
    },
}

SCORE_OPENAPI = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": _multipart("labels", "uint8/uint16 label PNG: the segmentation to score",
                                              ["rgb", "labels"], operations.SCORE_PARAMS_EXAMPLE,
                                              "ScoreOptions (intrinsics, depth_scale, min_size, deadline_ms, "
                                              "request_id)"),
            PROTOBUF: {"schema": {"type": "string", "format": "binary",
                                  "description": "a serialized rice.v1.ScoreRequest"}},
        },
    },
}
