"""RICE: refine instance masks of unseen objects in cluttered RGB-D scenes (CoRL 2021).

The engine is numpy in, numpy out. ``Refiner`` (which imports torch) is loaded
lazily so that light users of the types (the API process) stay light; so is
``io``, the image I/O module (``rice_engine.image_io``) under its old name.
"""

from .types import (ALL_OPS, Frame, InputError, Intrinsics, MissedRegion, ObjectInfo, RefineParams, RefineResult,
                    ScoredObject, ScoreResult, TreeStats)

__version__ = "0.1.0"

__all__ = ["Frame", "Intrinsics", "InputError", "MissedRegion", "ObjectInfo", "Refiner", "RefineParams",
           "RefineResult", "ScoredObject", "ScoreResult", "TreeStats", "ALL_OPS", "__version__"]


def __getattr__(name: str):
    if name == "Refiner":
        from .refiner import Refiner

        return Refiner
    if name == "io":  # the image I/O module's old name (rice_engine/image_io.py; not named like the stdlib's io)
        from . import image_io

        return image_io
    raise AttributeError(f"module 'rice_engine' has no attribute {name!r}")
