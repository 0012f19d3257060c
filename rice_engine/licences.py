"""What a checkpoint's licence allows, and the shipped checkpoints with theirs.

A checkpoint's ``meta["licence"]`` is ``{"commercial_use": bool, "terms": str}``: whether a company may
use the weights in a product, and why (the licences of what they learned from). Checkpoints written
before the field existed, or by ``rice train`` without one, say nothing: ``commercial_use`` is then
``None`` ("unknown"), never a guess. An older string form ("non-commercial (...)") is read too.

``classify`` says whether weights may be used commercially when they learned from an asset under a
given licence string (the ones ``rice data assets`` and the generators record); ``rice train`` combines
them (``rice_engine.train.provenance``) and ``rice data synth --commercial-only`` draws only on assets
it says yes to. The model card (``rice_engine/weights/README.md``) explains each shipped checkpoint's
terms; the service reports the loaded one's and the list in ``GET /v1/models``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Iterable, Optional

UNKNOWN = {"commercial_use": None, "terms": "unknown: the checkpoint does not state its licence"}

# (pattern in a licence string, commercial use of weights trained on it); the first match wins
LICENCE_RULES: tuple[tuple[str, Optional[bool]], ...] = (
    (r"\bnc\b|-nc-|non-?commercial", False),
    (r"turbosquid", False),  # royalty-free use, but the models may not be passed on: kept out, conservatively
    (r"upstream .*terms apply", None),  # LIBERO's textures: the package is MIT, the images' own terms unknown
    (r"generated \(rice_engine\)", True), (r"\bzlib\b", True), (r"\bcc by 4\.0\b", True), (r"\bmit\b", True),
    (r"public domain", True), (r"^free font licences?\b", True),
    (r"gpl-3\+ / cc-by-sa / cc0", True), (r"\bcc0\b", True), (r"no known copyright restrictions", True),
    (r"\bbsd-3-clause\b", True),
)


def classify(licence: str) -> Optional[bool]:
    """Whether weights trained on an asset under ``licence`` may be used commercially (None: unknown)."""
    low = licence.lower()
    for pattern, use in LICENCE_RULES:
        if re.search(pattern, low):
            return use
    return None


def combine(uses: Iterable[Optional[bool]]) -> Optional[bool]:
    """False if any is False, True if all are True (and there is at least one), else None."""
    uses = list(uses)
    if any(u is False for u in uses):
        return False
    return True if uses and all(u is True for u in uses) else None


def licence_of(meta: Optional[dict[str, Any]]) -> dict[str, Any]:
    """``{"commercial_use": True | False | None, "terms": str}`` from a checkpoint's meta."""
    lic = (meta or {}).get("licence")
    if isinstance(lic, dict) and isinstance(lic.get("terms"), str):
        use = lic.get("commercial_use")
        return {"commercial_use": use if isinstance(use, bool) else None, "terms": lic["terms"]}
    if isinstance(lic, str) and lic.strip():  # the older free-text form: only a "no" is taken from it
        return {"commercial_use": False if classify(lic) is False else None, "terms": lic.strip()}
    return dict(UNKNOWN)


def read_meta(path: Path | str) -> dict[str, Any]:
    """A checkpoint's meta without reading its tensors (memory-mapped load: milliseconds)."""
    import torch

    ck = torch.load(Path(path), map_location="cpu", weights_only=True, mmap=True)
    return dict(ck.get("meta", {})) if isinstance(ck, dict) else {}


def shipped_checkpoints(folder: Path, default: Path) -> list[dict[str, Any]]:
    """Every ``*.pt`` in ``folder``: its name (what ``--weights`` takes), whether it is the default, the
    networks' name in its meta, and its licence. A file that does not load is listed with its error."""
    out = []
    for p in sorted(folder.glob("*.pt")):
        row: dict[str, Any] = {"name": p.stem, "default": p.resolve() == default.resolve()}
        try:
            meta = read_meta(p)
        except Exception as e:  # noqa: BLE001 - listed, not fatal: the server still serves its own
            row.update(error=f"{type(e).__name__}: {e}", licence=dict(UNKNOWN))
        else:
            row.update(networks=str(meta.get("name", p.stem)), licence=licence_of(meta))
        out.append(row)
    return out
