"""What a training run learned from, and what that means for the licence of its weights.

Every synthetic frame's ``meta.json`` lists the sources of what is in it (``assets``: source, licence,
items; written by ``rice data synth``). ``data_licences`` counts them over a run's frames and
``weights_licence`` turns that, and the licence of the weights a run starts from, into the
checkpoint's ``meta["licence"]`` (see ``rice_engine.licences``):

- every source permits commercial use → ``commercial_use: True``;
- any source forbids it (CC BY-NC-SA HOPE scans, TurboSquid models, whose licence forbids passing
  them on) → ``False``;
- otherwise (a frame without an asset record, a licence this table does not know, initial weights
  that state none) → ``None``: unknown, never a guess.

The table of licences (``rice_engine.licences.LICENCE_RULES``) follows issue #25 item 6: generated
objects, GSO (CC BY), public-domain clip art, the free fonts and the texture packages may be learned
from by weights a company ships.
"""

from __future__ import annotations

import collections
import json
from pathlib import Path
from typing import Any, Iterable, Optional

from ..licences import classify, combine, licence_of


def frame_metas(folders: Iterable[Path | str]) -> Iterable[dict[str, Any]]:
    """The meta.json of every frame folder under ``folders`` (as ``rice train`` finds them)."""
    from ..data.frame_format import list_frames

    for root in folders:
        for f in list_frames(Path(root)):
            try:
                yield json.loads((Path(f) / "meta.json").read_text())
            except (OSError, ValueError):
                yield {}


def data_licences(folders: Iterable[Path | str]) -> dict[str, Any]:
    """Sources and licences over the frames: ``{"frames", "sources": [{source, licence, frames,
    commercial_use}], "commercial_use"}``, the sources most frequent first."""
    frames = 0
    seen: collections.Counter = collections.Counter()
    for meta in frame_metas(folders):
        frames += 1
        entries = meta.get("assets")
        if not entries:
            seen[("unrecorded", "frame without an asset record")] += 1
            continue
        for key in {(str(e.get("source", "?")), str(e.get("licence", "?"))) for e in entries}:
            seen[key] += 1
    sources = [{"source": s, "licence": lic, "frames": n, "commercial_use": classify(lic)}
               for (s, lic), n in seen.most_common()]
    return {"frames": frames, "sources": sources, "commercial_use": combine(r["commercial_use"] for r in sources)}


def weights_licence(data: dict[str, Any], init_meta: Optional[dict[str, Any]] = None,
                    init_name: str = "") -> dict[str, Any]:
    """``meta["licence"]`` for weights trained on ``data`` (``data_licences``) from ``init_meta``'s weights
    (None: from scratch)."""
    uses = [data["commercial_use"]]
    parts = ["training frames: " + "; ".join(f"{r['source']} ({r['licence']}, {r['frames']} frames)"
                                             for r in data["sources"])]
    if init_meta is not None:
        lic = licence_of(init_meta)
        uses.append(lic["commercial_use"])
        parts.append(f"initial weights {init_name or init_meta.get('name', '?')}: {lic['terms']}")
    use = combine(uses)
    head = {True: "commercial use permitted by every recorded source",
            False: "non-commercial: a source forbids commercial use",
            None: "unknown: a source's terms are not recorded or not known"}[use]
    return {"commercial_use": use, "terms": f"{head}. " + ". ".join(parts)}
