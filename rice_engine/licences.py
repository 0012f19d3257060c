"""What a checkpoint's licence allows, and the shipped checkpoints with theirs.

A checkpoint's ``meta["licence"]`` is ``{"commercial_use": bool, "terms": str}``: whether a company may
use the weights in a product, and why (the licences of what they learned from). Checkpoints written
before the field existed, or by ``rice train`` without one, say nothing: ``commercial_use`` is then
``None`` ("unknown"), never a guess. An older string form ("non-commercial (...)") is read too.

The model card (``rice_engine/weights/README.md``) explains each shipped checkpoint's terms; the
service reports the loaded one's and the list in ``GET /v1/models``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

UNKNOWN = {"commercial_use": None, "terms": "unknown: the checkpoint does not state its licence"}


def licence_of(meta: Optional[dict[str, Any]]) -> dict[str, Any]:
    """``{"commercial_use": True | False | None, "terms": str}`` from a checkpoint's meta."""
    lic = (meta or {}).get("licence")
    if isinstance(lic, dict) and isinstance(lic.get("terms"), str):
        use = lic.get("commercial_use")
        return {"commercial_use": use if isinstance(use, bool) else None, "terms": lic["terms"]}
    if isinstance(lic, str) and lic.strip():
        low = lic.lower()
        use = False if ("non-commercial" in low or "noncommercial" in low or "-nc" in low) else None
        return {"commercial_use": use, "terms": lic.strip()}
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
