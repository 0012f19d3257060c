"""The runtime library: where the cache is, what its manifest is called, and ``AssetLibrary``, the cached
assets of one split as scene generators read them (paths resolved)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Optional

import numpy as np

from .splits import HELDOUT_FRACTION

MANIFEST = "manifest.json"
ASSET_KINDS = ("objects", "textures", "fonts", "clipart")  # the manifest's lists of entries (each with a licence)
ASSETS_VERSION = 1
DEFAULT_CACHE = Path("~/.cache/rice/assets")


def default_cache() -> Path:
    """``$RICE_ASSETS`` or ``~/.cache/rice/assets``."""
    return Path(os.environ.get("RICE_ASSETS", str(DEFAULT_CACHE))).expanduser()


@dataclass
class AssetLibrary:
    """The cached assets of one manifest, with paths resolved."""

    root: Path
    manifest: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def load(cls, root: Optional[Path | str] = None, commercial_only: bool = False) -> Optional["AssetLibrary"]:
        """The library under ``root`` (default cache), or None if it has no manifest. ``commercial_only``:
        only the entries whose licence lets weights trained on them be used commercially
        (``rice_engine.licences.classify``; no HOPE scan, no TurboSquid model, nothing of unknown terms)."""
        root = Path(root).expanduser() if root else default_cache()
        p = root / MANIFEST
        if not p.is_file():
            return None
        manifest = json.loads(p.read_text())
        if commercial_only:
            from ...licences import classify

            for kind in ASSET_KINDS:
                manifest[kind] = [e for e in manifest.get(kind, []) if classify(str(e.get("licence", ""))) is True]
        return cls(root, manifest)

    def _path(self, rel: str) -> str:
        return rel if os.path.isabs(rel) else str(self.root / rel)

    def _select(self, kind: str, split: str) -> list[dict[str, Any]]:
        split = "heldout" if split in ("test", "val", "validation", "heldout") else "train"
        return [e for e in self.manifest.get(kind, []) if e.get("split") == split]

    def objects(self, split: str) -> list[dict[str, Any]]:
        return [{**e, "mesh": self._path(e["mesh"]), "collision": self._path(e["collision"]),
                 "texture": self._path(e["texture"])} for e in self._select("objects", split)]

    def textures(self, split: str, categories: Optional[Iterable[str]] = None) -> list[dict[str, Any]]:
        cats = set(categories) if categories else None
        return [{**e, "path": self._path(e["path"])} for e in self._select("textures", split)
                if cats is None or e.get("category") in cats]

    def fonts(self, split: str) -> list[str]:
        return [self._path(e["path"]) for e in self._select("fonts", split)]

    def clipart(self, split: str) -> list[str]:
        return [self._path(e["path"]) for e in self._select("clipart", split)]

    def label_resources(self, split: str, max_clipart: int = 400):
        """LabelResources for packaging labels of ``split``: its fonts (system fonts if none), clip art and
        photos (photo-like textures of the split plus scikit-image's photos)."""
        from ..packaging import SKIMAGE_PHOTOS, LabelResources

        fonts = self.fonts(split) or LabelResources.default().fonts
        clip = self.clipart(split)
        if len(clip) > max_clipart:  # a fixed, spread-out subset keeps the per-scene choice cheap
            idx = np.linspace(0, len(clip) - 1, max_clipart).round().astype(int)
            clip = [clip[i] for i in idx]
        photos = [t["path"] for t in self.textures(split) if t.get("category") not in ("sky",)]
        sk = list(SKIMAGE_PHOTOS)
        k = int(round(len(sk) * (1 - HELDOUT_FRACTION)))
        photos += sk[:k] if split == "train" else sk[k:]
        licences = {self._path(e["path"]): e["licence"] for kind in ("fonts", "clipart", "textures")
                    for e in self._select(kind, split) if e.get("licence")}
        return LabelResources(fonts=fonts, clipart=clip, photos=photos, licences=licences)
