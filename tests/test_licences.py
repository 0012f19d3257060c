"""Licences of the weights: what each shipped checkpoint states, and what ``GET /v1/models`` reports."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest

torch = pytest.importorskip("torch")

from rice_engine.licences import UNKNOWN, licence_of, read_meta, shipped_checkpoints  # noqa: E402
from rice_engine.refiner import DEFAULT_WEIGHTS, WEIGHTS_DIR, Refiner  # noqa: E402

CARD = WEIGHTS_DIR / "README.md"


def save(path: Path, meta: dict) -> Path:
    torch.save({"format": "x", "config": {}, "state": {"w": torch.zeros(3)}, "meta": meta}, path)
    return path


def test_licence_forms_and_the_unknown_case() -> None:
    assert licence_of({"licence": {"commercial_use": True, "terms": "CC BY 4.0"}}) == {
        "commercial_use": True, "terms": "CC BY 4.0"}
    # the older string form: "non-commercial" is read as such, anything else is not guessed to be free
    assert licence_of({"licence": "non-commercial (learned from CC BY-NC-SA scans)"})["commercial_use"] is False
    assert licence_of({"licence": "see the card"}) == {"commercial_use": None, "terms": "see the card"}
    assert licence_of({}) == UNKNOWN and licence_of(None) == UNKNOWN
    assert licence_of({"licence": {"commercial_use": "yes", "terms": "?"}})["commercial_use"] is None


def test_catalogue_lists_every_checkpoint_and_survives_a_broken_one(tmp_path: Path) -> None:
    a = save(tmp_path / "a.pt", {"name": "net_a", "licence": {"commercial_use": True, "terms": "t"}})
    save(tmp_path / "b.pt", {"name": "net_b"})
    (tmp_path / "c.pt").write_bytes(b"not a checkpoint")
    rows = {r["name"]: r for r in shipped_checkpoints(tmp_path, a)}
    assert set(rows) == {"a", "b", "c"}
    assert rows["a"]["default"] and not rows["b"]["default"]
    assert rows["a"]["licence"]["commercial_use"] is True and rows["a"]["networks"] == "net_a"
    assert rows["b"]["licence"] == UNKNOWN
    assert "error" in rows["c"] and rows["c"]["licence"]["commercial_use"] is None


def test_every_shipped_checkpoint_states_its_licence_and_the_card_names_it() -> None:
    card = CARD.read_text()
    rows = Refiner.shipped_weights()
    assert {r["name"] for r in rows} == {p.stem for p in WEIGHTS_DIR.glob("*.pt")}
    assert [r["name"] for r in rows if r["default"]] == [DEFAULT_WEIGHTS.stem]
    for r in rows:
        lic = r["licence"]
        assert isinstance(lic["commercial_use"], bool), (r["name"], lic)
        assert f"{r['name']}.pt" in card, r["name"]
    # at least one shipped set of weights is free of the non-commercial training assets (issue #25 item 6)
    assert any(r["licence"]["commercial_use"] for r in rows)
    # a checkpoint whose recorded training sources include a non-commercial one never claims commercial use
    for r in rows:
        meta = read_meta(WEIGHTS_DIR / f"{r['name']}.pt")
        sources = (meta.get("data_licences") or {}).get("sources", [])
        if any(s["commercial_use"] is False for s in sources) or "NC-SA" in r["licence"]["terms"]:
            assert r["licence"]["commercial_use"] is False, r["name"]
        if r["licence"]["commercial_use"]:  # … and one that claims it says what it learned from
            assert sources and all(s["commercial_use"] is True for s in sources), r["name"]


def test_loaded_refiner_reports_its_licence() -> None:
    for r in Refiner.shipped_weights():
        assert Refiner.load(r["name"], device="cpu").licence == r["licence"]


def test_models_endpoint_reports_the_served_licence_and_the_shipped_weights(real_service) -> None:
    m = httpx.get(real_service.url + "/v1/models", timeout=30).json()
    rows = {r["name"]: r for r in m["shipped_weights"]}
    assert rows == {r["name"]: r for r in Refiner.shipped_weights()}
    default = next(r for r in rows.values() if r["default"])
    assert m["licence"] == default["licence"] and m["weights"] == "shipped"
