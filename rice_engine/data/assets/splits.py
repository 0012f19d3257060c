"""Which split an asset belongs to, and which assets no split may hold.

The 21 YCB-Video objects are the test objects: any asset whose name matches one of them (``is_ycb_name``)
is dropped and listed under ``excluded``. Assets are split deterministically into ``train`` and
``heldout`` (test + validation): objects by shape family (recoloured copies of one scan share a family,
so they land in the same split), textures, fonts and clip art by a hash of their name (``assign_splits``).
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Any

HELDOUT_FRACTION = 0.3


# --------------------------------------------------------------------------- YCB-Video filter
# The 21 YCB-Video objects (002_master_chef_can … 061_foam_brick) and the words their names are made
# of; an asset whose name contains any of these (as whole tokens, plurals included) is excluded.
YCB_VIDEO_OBJECTS = (
    "002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle",
    "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box", "010_potted_meat_can", "011_banana",
    "019_pitcher_base", "021_bleach_cleanser", "024_bowl", "025_mug", "035_power_drill", "036_wood_block",
    "037_scissors", "040_large_marker", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick",
)
YCB_PATTERNS = (
    "master chef", "chef can", "coffee can", "cracker", "sugar", "tomato soup", "mustard", "tuna", "pudding",
    "gelatin", "jello", "jell o", "potted meat", "spam", "banana", "pitcher", "bleach", "cleanser", "bowl", "mug",
    "drill", "wood block", "scissors", "marker", "clamp", "foam brick",
)


def name_tokens(name: str) -> list[str]:
    s = re.sub(r"([a-z])([A-Z])", r"\1 \2", Path(name).stem if "/" in name else name)
    toks = [t for t in re.split(r"[^a-z0-9]+", s.lower()) if t]
    # plurals → singular ("mugs", "bowls", "clamps"), except words that end in s anyway
    return [t[:-1] if t.endswith("s") and len(t) > 3 and not t.endswith("ss") and t != "scissors" else t for t in toks]


def is_ycb_name(name: str) -> bool:
    """True if ``name`` (a file or folder name or path) names one of the 21 YCB-Video objects."""
    parts = [p for p in re.split(r"[/\\]", name) if p]
    for part in parts or [name]:
        toks = name_tokens(part)
        joined = " " + " ".join(toks) + " "
        if re.match(r"^0\d\d_", part) and any(part.startswith(o[:4]) for o in YCB_VIDEO_OBJECTS):
            return True
        glued = "".join(toks)
        for pat in YCB_PATTERNS:
            if f" {pat} " in joined or (" " in pat and pat.replace(" ", "") in glued):
                return True
    return False


# --------------------------------------------------------------------------- splits
def stable_fraction(key: str) -> float:
    """A number in [0, 1) fixed by ``key`` (sha256), for deterministic splits."""
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big") / 2.0**64


def split_of(key: str, heldout: float = HELDOUT_FRACTION) -> str:
    return "heldout" if stable_fraction(key) < heldout else "train"


def split_families(families: dict[str, list[str]], heldout: float = HELDOUT_FRACTION) -> dict[str, str]:
    """family → split, holding out ``round(heldout · n)`` families (at least one when n ≥ 2), by hash order."""
    names = sorted(families, key=lambda f: (stable_fraction(f), f))
    k = int(round(heldout * len(names)))
    if len(names) >= 2:
        k = min(max(k, 1), len(names) - 1)
    return {f: ("heldout" if i < k else "train") for i, f in enumerate(names)}


def assign_splits(entries: list[dict[str, Any]], by_family: bool) -> None:
    if by_family:
        fams: dict[str, list[str]] = {}
        for e in entries:
            fams.setdefault(e["family"], []).append(e["id"])
        # split each source separately so every source has held-out families
        by_source: dict[str, dict[str, list[str]]] = {}
        for fam, ids in fams.items():
            by_source.setdefault(fam.split(":", 1)[0], {})[fam] = ids
        split: dict[str, str] = {}
        for group in by_source.values():
            split.update(split_families(group))
        for e in entries:
            e["split"] = split[e["family"]]
    else:
        for e in entries:
            e["split"] = split_of(e["id"])
