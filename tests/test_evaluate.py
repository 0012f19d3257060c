"""``rice eval`` and rice_engine.commands.evaluate: file matching, label conventions, table, JSON."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from rice_engine import io
from rice_engine.commands import main
from rice_engine.commands.evaluate import (
    detect_gt_format,
    evaluate_folders,
    format_table,
    match_folders,
    to_our_labels,
)
from rice_engine.metrics import METRIC_KEYS, frame_metrics
from rice_engine.types import InputError

NUM = r"\d+\.\d"


def copy_labels(ycbv_root: Path, dest: Path) -> list[Path]:
    """Copy every ``<video>/<frame>-label.png`` into ``dest`` (same layout); returns the copies."""
    out = []
    for src in sorted(ycbv_root.glob("*/*-label.png")):
        dst = dest / src.parent.name / src.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)
        out.append(dst)
    assert out, "no YCB-Video label files"
    return out


def table_rows(text: str) -> dict[str, list[float]]:
    """Method name → its eight numbers, parsed from format_table's output."""
    rows = {}
    for line in text.splitlines():
        nums = re.findall(NUM, line)
        if len(nums) == 8 and "|" in line:
            rows[line.split("|")[0].strip()] = [float(x) for x in nums]
    return rows


def neighbour_pair(labels: np.ndarray, gap: int = 3) -> tuple[int, int] | None:
    """Two object ids whose masks touch or lie within ``gap`` px of each other."""
    ids = [int(i) for i in np.unique(labels) if i]
    kernel = np.ones((2 * gap + 1, 2 * gap + 1), np.uint8)
    for a in ids:
        near = cv2.dilate((labels == a).astype(np.uint8), kernel).astype(bool)
        for b in ids:
            if b != a and np.any(near & (labels == b)):
                return a, b
    return None


def test_ground_truth_against_itself_scores_100(ycbv_root: Path, tmp_path: Path, capsys) -> None:
    copy_labels(ycbv_root, tmp_path / "gt")
    copy_labels(ycbv_root, tmp_path / "pred")
    # Colour/depth images next to the labels must be ignored, not scored.
    shutil.copyfile(next(ycbv_root.glob("*/*-color.png")), tmp_path / "gt" / "0000" / "000001-color.png")
    out = tmp_path / "res" / "eval.json"
    rc = main(["eval", str(tmp_path / "pred"), str(tmp_path / "gt"), "--json", str(out), "--name", "GT"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert table_rows(printed) == {"GT": [100.0] * 8}
    assert printed.splitlines()[1].split() == ["method", "|", "P_n", "R_n", "F_n", "|", "P_n", "R_n", "F_n", "|",
                                               "F@.75", "F_n@.75"]
    assert printed.index("Overlap") < printed.index("Boundary") < printed.index("F@.75")
    assert "15 frames" in printed and "0 predictions missing" in printed
    res = json.loads(out.read_text())["methods"]["GT"]
    assert res["gt_format"] == "ycbv"
    assert res["counts"] == {"frames": 15, "matched": 15, "missing_predictions": 0, "unmatched_predictions": 0}
    assert res["mean"] == {k: 1.0 for k in METRIC_KEYS}
    assert len(res["frames"]) == 15
    assert {r["frame"] for r in res["frames"]} == {f"{p.parent.name}/{p.name[:-10]}" for p in ycbv_root.glob("*/*-label.png")}
    assert all(r[k] == 1.0 for r in res["frames"] for k in METRIC_KEYS)


def test_merging_neighbouring_objects_lowers_fn75(ycbv_root: Path, tmp_path: Path, capsys) -> None:
    copy_labels(ycbv_root, tmp_path / "gt")
    preds = copy_labels(ycbv_root, tmp_path / "pred")
    corrupted = {}
    for p in preds[::5]:  # one frame per video
        lab = io.read_labels(p)
        pair = neighbour_pair(lab)
        assert pair is not None, f"{p} has no two neighbouring objects"
        a, b = pair
        lab[lab == b] = a  # two neighbours merged into one
        io.write_labels(p, lab)
        corrupted[f"{p.parent.name}/{p.name[:-10]}"] = int(np.count_nonzero(np.unique(lab)))
    out = tmp_path / "eval.json"
    assert main(["eval", str(tmp_path / "pred"), str(tmp_path / "gt"), "--json", str(out)]) == 0
    row = table_rows(capsys.readouterr().out)["pred"]
    res = json.loads(out.read_text())["methods"]["pred"]
    assert res["mean"]["Fn@.75"] < 1.0 and row[7] < 100.0
    assert res["mean"]["boundary_Rn"] < 1.0  # the shared boundary is gone
    for r in res["frames"]:
        if r["frame"] in corrupted:
            m = corrupted[r["frame"]] + 1  # GT objects: one more than the merged prediction
            assert r["Fn@.75"] <= (m - 1) / m
            assert r["overlap_Fn"] < 1.0
        else:
            assert r["Fn@.75"] == 1.0
    assert row[7] == pytest.approx(100 * res["mean"]["Fn@.75"], abs=0.05)


def test_missing_prediction_is_scored_empty_and_reported(ycbv_root: Path, tmp_path: Path, capsys) -> None:
    copy_labels(ycbv_root, tmp_path / "gt")
    preds = copy_labels(ycbv_root, tmp_path / "pred")
    preds[3].unlink()
    key = f"{preds[3].parent.name}/{preds[3].name[:-10]}"
    res = evaluate_folders(tmp_path / "pred", tmp_path / "gt")
    assert res["counts"]["missing_predictions"] == 1 and res["counts"]["matched"] == 14
    assert res["missing"] == [key]
    row = next(r for r in res["frames"] if r["frame"] == key)
    assert row["missing"] and row["pred"] is None
    assert row["overlap_P"] == 1.0 and row["overlap_R"] == 0.0 and row["Fn@.75"] == 0.0
    assert res["mean"]["F@.75"] == pytest.approx(14 / 15)
    assert main(["eval", str(tmp_path / "pred"), str(tmp_path / "gt")]) == 0
    cap = capsys.readouterr()
    assert "1 predictions missing" in cap.out and key in cap.err


def _frame_folder(root: Path, name: str, labels: np.ndarray, initial: np.ndarray | None = None) -> Path:
    d = root / name
    d.mkdir(parents=True)
    io.write_labels(d / "labels.png", labels)
    if initial is not None:
        io.write_labels(d / "initial.png", initial)
    io.write_rgb(d / "rgb.png", np.zeros(labels.shape + (3,), np.uint8))
    (d / "meta.json").write_text('{"intrinsics": {"fx": 1, "fy": 1, "cx": 0, "cy": 0}}')
    return d


def test_frame_folder_matching(tmp_path: Path) -> None:
    gt = np.zeros((20, 20), np.uint16)
    gt[2:8, 2:8] = 3
    gt[10:18, 10:18] = 7
    half = gt.copy()
    half[10:18, 10:18] = 0
    for name in ("scene/a", "scene/b", "c"):
        _frame_folder(tmp_path / "gt", name, gt, initial=half)
    pred = tmp_path / "pred"
    (pred / "scene" / "a").mkdir(parents=True)
    io.write_labels(pred / "scene" / "a" / "labels.png", gt * 2)  # <frame>/labels.png
    io.write_labels(pred / "scene" / "b.png", half)  # <frame>.png
    io.write_labels(pred / "other.png", gt)  # no such frame
    assert detect_gt_format(tmp_path / "gt") == "labels"
    fmt, pairs, extra = match_folders(pred, tmp_path / "gt")
    assert fmt == "labels" and extra == ["other"]
    assert [(p.key, p.pred is not None) for p in pairs] == [("c", False), ("scene/a", True), ("scene/b", True)]
    res = evaluate_folders(pred, tmp_path / "gt")
    by = {r["frame"]: r for r in res["frames"]}
    assert by["scene/a"]["Fn@.75"] == 1.0
    assert by["scene/b"]["Fn@.75"] == pytest.approx(0.5) and by["c"]["Fn@.75"] == 0.0
    assert res["counts"] == {"frames": 3, "matched": 2, "missing_predictions": 1, "unmatched_predictions": 1}
    # The frames' own initial segmentations, from the same folders.
    res = evaluate_folders(tmp_path / "gt", tmp_path / "gt", pred_name="initial.png")
    assert res["counts"]["matched"] == 3 and res["mean"]["Fn@.75"] == pytest.approx(0.5)
    assert res["mean"]["overlap_Pn"] == 1.0


def test_dataset_label_conventions(tmp_path: Path) -> None:
    raw = np.array([[0, 1, 2, 3, 4]], np.uint16)
    assert to_our_labels(raw, "ocid", tmp_path / "ARID20" / "floor" / "seq01" / "label" / "x.png").tolist() == [[0, 0, 2, 3, 4]]
    assert to_our_labels(raw, "ocid", tmp_path / "ARID20" / "table" / "top" / "label" / "x.png").tolist() == [[0, 0, 0, 3, 4]]
    assert to_our_labels(raw, "osd").tolist() == raw.tolist()
    assert to_our_labels(raw, "ycbv").tolist() == raw.tolist()
    with pytest.raises(InputError):
        to_our_labels(raw, "coco")

    # An OCID-like tree: table scene; floor (1) and table (2) are background; objects 3 and 4.
    scene = tmp_path / "ocid" / "YCB10" / "table" / "top" / "seq01"
    (scene / "label").mkdir(parents=True)
    (scene / "rgb").mkdir()
    lab = np.ones((16, 16), np.uint16)
    lab[8:, :] = 2
    lab[1:6, 1:6] = 3
    lab[10:14, 10:14] = 4
    io.write_labels(scene / "label" / "result_01.png", lab)
    io.write_rgb(scene / "rgb" / "result_01.png", np.zeros((16, 16, 3), np.uint8))
    pred = tmp_path / "pred" / "YCB10" / "table" / "top" / "seq01"
    pred.mkdir(parents=True)
    ours = np.where(lab >= 3, lab, 0).astype(np.uint16)
    io.write_labels(pred / "result_01.png", ours)
    assert detect_gt_format(tmp_path / "ocid") == "ocid"
    res = evaluate_folders(tmp_path / "pred", tmp_path / "ocid")
    assert res["gt_format"] == "ocid" and res["counts"]["matched"] == 1
    assert res["frames"][0]["frame"] == "YCB10/table/top/seq01/result_01"
    assert res["mean"] == {k: 1.0 for k in METRIC_KEYS}
    # Read as our own convention, floor and table would be two unmatched objects.
    res = evaluate_folders(tmp_path / "pred", tmp_path / "ocid", gt_format="labels")
    assert res["mean"]["Fn@.75"] < 1.0


def test_format_table_layout() -> None:
    a = dict(zip(METRIC_KEYS, np.linspace(0.05, 0.70, len(METRIC_KEYS))))
    b = dict.fromkeys(METRIC_KEYS, 0.0)
    b["Fn@.75"] = 0.12345
    text = format_table({"UOIS-Net-3D": a, "+ RICE": {"mean": b}})
    rows = table_rows(text)
    order = ["overlap_Pn", "overlap_Rn", "overlap_Fn", "boundary_Pn", "boundary_Rn", "boundary_Fn", "F@.75", "Fn@.75"]
    assert rows["UOIS-Net-3D"] == [round(100 * a[k], 1) for k in order]
    assert rows["+ RICE"] == [0.0] * 7 + [12.3]
    lines = text.splitlines()
    assert "Overlap" in lines[0] and "Boundary" in lines[0]
    assert lines[1].split()[1:] == ["|", "P_n", "R_n", "F_n", "|", "P_n", "R_n", "F_n", "|", "F@.75", "F_n@.75"]
    assert len({len(line) for line in lines[1:]}) == 1  # aligned columns


def test_errors(tmp_path: Path, capsys) -> None:
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    assert main(["eval", str(tmp_path / "pred"), str(tmp_path / "gt")]) == 2
    assert "no ground-truth label PNGs" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "nope"), str(tmp_path / "gt")]) == 2
    io.write_labels(tmp_path / "gt" / "f.png", np.ones((8, 8), np.uint16))
    io.write_labels(tmp_path / "pred" / "f.png", np.ones((8, 9), np.uint16))
    with pytest.raises(InputError, match="shape"):
        evaluate_folders(tmp_path / "pred", tmp_path / "gt")
    (tmp_path / "pred" / "f").mkdir()
    io.write_labels(tmp_path / "pred" / "f" / "labels.png", np.ones((8, 8), np.uint16))
    with pytest.raises(InputError, match="two label images") as e:
        evaluate_folders(tmp_path / "pred", tmp_path / "gt")
    assert e.value.field == "pred_dir"
    with pytest.raises(SystemExit):
        main(["eval", str(tmp_path / "pred"), str(tmp_path / "gt"), "--gt-format", "coco"])


def test_rows_agree_with_frame_metrics(ycbv_root: Path, tmp_path: Path) -> None:
    copy_labels(ycbv_root, tmp_path / "gt")
    preds = copy_labels(ycbv_root, tmp_path / "pred")
    lab = io.read_labels(preds[-1])
    io.write_labels(preds[-1], np.roll(lab, 6, axis=1))  # shifted prediction
    res = evaluate_folders(tmp_path / "pred", tmp_path / "gt", gt_format="ycbv")
    row = res["frames"][-1]
    want = frame_metrics(np.roll(lab, 6, axis=1), lab)
    assert {k: row[k] for k in METRIC_KEYS} == pytest.approx(want)
    assert 0.0 < row["boundary_Fn"] < 1.0


def test_a_candidates_pictures_never_replace_the_documented_ones(tmp_path, capsys):
    """Evaluating other weights writes no figure unless a folder is given (docs/ holds the shipped weights')."""
    from rice_engine.commands.evaluate import figures_dir_for

    assert figures_dir_for(None, None) == "docs"
    assert figures_dir_for(str(tmp_path / "cand.pt"), None) is None
    assert figures_dir_for(str(tmp_path / "cand.pt"), str(tmp_path)) == str(tmp_path)
    rc = main(["eval", "--experiment", "figures", "--data", str(tmp_path), "--weights", str(tmp_path / "cand.pt")])
    assert rc == 2 and "--figures-dir" in capsys.readouterr().err


def test_prefers_truth_options_need_their_experiment(tmp_path, capsys):
    rc = main(["eval", "--experiment", "sota", "--data", str(tmp_path), "--complete-truth"])
    assert rc == 2 and "--complete-truth" in capsys.readouterr().err
    rc = main(["eval", "--experiment", "sota", "--data", str(tmp_path), "--repeats", "3"])
    assert rc == 2 and "--repeats apply to" in capsys.readouterr().err
    rc = main(["eval", "--experiment", "prefers-truth", "--data", str(tmp_path), "--repeats", "0"])
    assert rc == 2 and "--repeats must be at least 1" in capsys.readouterr().err


def test_prefers_truth_options_reach_the_experiment(ycbv_root: Path, tmp_path: Path, monkeypatch):
    """--complete-truth, --repeats and the figures folder arrive as run_prefers_truth's arguments; the
    completion figure's place is <figures>/prefers_truth_completion.jpg, and none without the option."""
    from rice_engine.experiments import judgement

    seen = []

    class Stop(Exception):
        pass

    def fake(refiner, frames, params, **kw):
        seen.append(kw)
        raise Stop

    monkeypatch.setattr(judgement, "run_prefers_truth", fake)
    base = ["eval", "--experiment", "prefers-truth", "--data", str(ycbv_root), "--format", "ycbv", "--limit", "1",
            "--figures-dir", str(tmp_path)]
    with pytest.raises(Stop):
        main(base + ["--complete-truth", "--repeats", "7"])
    with pytest.raises(Stop):
        main(base)
    assert seen[0]["complete"] is True and seen[0]["repeats"] == 7
    assert seen[0]["completion_figure"] == tmp_path / "prefers_truth_completion.jpg"
    assert seen[1]["complete"] is False and seen[1]["repeats"] == 3 and seen[1]["completion_figure"] is None
