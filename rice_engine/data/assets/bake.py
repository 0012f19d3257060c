"""Mesh baking: every visual OBJ of an object folder merged into one mesh in metres, z up (the sources'
stable resting pose), centred on its bounding box, with all its materials baked into one texture atlas
(PyBullet's TinyRenderer draws one texture per visual shape), written as ``mesh.obj`` + ``mesh.mtl`` +
``texture.png`` with a convex ``collision.obj``; and texture images brought to a bounded size."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import cv2
import numpy as np

MAX_TEXTURE_PX = 1024
MAX_CLIPART_PX = 256


@dataclass
class _Material:
    texture: Optional[Path] = None
    colour: tuple[float, float, float] = (0.8, 0.8, 0.8)


def _parse_mtl(path: Path) -> dict[str, _Material]:
    mats: dict[str, _Material] = {}
    cur: Optional[_Material] = None
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return mats
    for line in text.splitlines():
        parts = line.strip().split(None, 1)
        if not parts:
            continue
        key, rest = parts[0], (parts[1] if len(parts) > 1 else "")
        if key == "newmtl":
            cur = mats.setdefault(rest.strip(), _Material())
        elif cur is not None and key == "Kd":
            try:
                cur.colour = tuple(float(x) for x in rest.split()[:3])  # type: ignore[assignment]
            except ValueError:
                pass
        elif cur is not None and key == "map_Kd":
            name = rest.split()[-1] if rest.split() else ""
            cand = (path.parent / name)
            if not cand.is_file():  # same stem with another suffix (jpg named, png shipped), or any case
                alts = [p for p in path.parent.iterdir() if p.stem.lower() == Path(name).stem.lower()
                        and p.suffix.lower() in (".png", ".jpg", ".jpeg")]
                cand = alts[0] if alts else cand
            cur.texture = cand if cand.is_file() else None
    return mats


def read_textured_obj(paths: list[Path]) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], list[_Material]]:
    """Merge OBJ files → (vertices V×3, faces F×3, per-corner uvs F×3×2 (NaN where absent), material per face F)
    and the material list; polygons are fanned."""
    verts: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    fuv: list[tuple[tuple[float, float], ...]] = []
    fmat: list[int] = []
    materials: list[_Material] = []
    mat_index: dict[tuple[str, str], int] = {}
    nan = (math.nan, math.nan)
    for path in paths:
        base = len(verts)
        vts: list[tuple[float, float]] = []
        lib: dict[str, _Material] = {}
        cur = -1
        nv_here = 0
        for line in path.read_text(errors="replace").splitlines():
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
                nv_here += 1
            elif line.startswith("vt "):
                xs = line.split()[1:3]
                vts.append((float(xs[0]), float(xs[1]) if len(xs) > 1 else 0.0))
            elif line.startswith("mtllib"):
                name = line.split(None, 1)[1].strip()
                mtl = path.parent / name
                if not mtl.is_file():  # e.g. popcorn.obj names textured.mtl but ships popcorn.mtl
                    alts = sorted(path.parent.glob(path.stem + ".mtl")) or sorted(path.parent.glob("*.mtl"))
                    mtl = alts[0] if alts else mtl
                lib.update(_parse_mtl(mtl))
            elif line.startswith("usemtl"):
                name = line.split(None, 1)[1].strip() if len(line.split()) > 1 else ""
                key = (str(path), name)
                if key not in mat_index:
                    mat_index[key] = len(materials)
                    materials.append(lib.get(name) or (next(iter(lib.values())) if len(lib) == 1 else _Material()))
                cur = mat_index[key]
            elif line.startswith("f "):
                vi, ti = [], []
                for tok in line.split()[1:]:
                    bits = tok.split("/")
                    i = int(bits[0])
                    vi.append(base + (i - 1 if i > 0 else nv_here + i))
                    t = int(bits[1]) if len(bits) > 1 and bits[1] else 0
                    ti.append(vts[t - 1 if t > 0 else len(vts) + t] if t else nan)
                if cur < 0:
                    if not lib:
                        mat_index.setdefault((str(path), ""), len(materials))
                        if len(materials) <= mat_index[(str(path), "")]:
                            materials.append(_Material())
                        cur = mat_index[(str(path), "")]
                    else:
                        key = (str(path), next(iter(lib)))
                        if key not in mat_index:
                            mat_index[key] = len(materials)
                            materials.append(next(iter(lib.values())))
                        cur = mat_index[key]
                for k in range(1, len(vi) - 1):
                    faces.append((vi[0], vi[k], vi[k + 1]))
                    fuv.append((ti[0], ti[k], ti[k + 1]))
                    fmat.append(cur)
    return (np.asarray(verts, float).reshape(-1, 3), np.asarray(faces, np.int64).reshape(-1, 3),
            np.asarray(fuv, float).reshape(-1, 3, 2), np.asarray(fmat, np.int64)), materials


def bake_atlas(uvs: np.ndarray, fmat: np.ndarray, materials: list[_Material], max_px: int = MAX_TEXTURE_PX
               ) -> tuple[np.ndarray, np.ndarray]:
    """One texture for all materials: (atlas uint8 H×W×3 RGB, uvs F×3×2 into it).

    Each distinct texture (or plain colour) gets a tile of a square grid; a face's UVs are shifted by
    whole repeats to start in [0, 1), clamped to the tile and inset half a pixel.
    """
    keys: list[Any] = []
    tile_of = []
    for m in materials:
        k = str(m.texture) if m.texture is not None else tuple(round(c, 3) for c in m.colour)
        if k not in keys:
            keys.append(k)
        tile_of.append(keys.index(k))
    used = sorted({tile_of[i] for i in np.unique(fmat)}) if len(fmat) else [0]
    remap = {t: j for j, t in enumerate(used)}
    n = max(1, len(used))
    grid = int(math.ceil(math.sqrt(n)))
    tile = max(16, max_px // grid)
    atlas = np.zeros((grid * tile, grid * tile, 3), np.uint8)
    for t in used:
        j = remap[t]
        y0, x0 = (j // grid) * tile, (j % grid) * tile
        k = keys[t] if keys else (0.8, 0.8, 0.8)
        img = None
        if isinstance(k, str):
            img = cv2.imread(k, cv2.IMREAD_COLOR)
        if img is None:
            col = np.array(k if isinstance(k, tuple) else (0.8, 0.8, 0.8))
            atlas[y0:y0 + tile, x0:x0 + tile] = (np.clip(col, 0, 1) * 255).astype(np.uint8)
        else:
            atlas[y0:y0 + tile, x0:x0 + tile] = cv2.cvtColor(cv2.resize(img, (tile, tile), interpolation=cv2.INTER_AREA),
                                                               cv2.COLOR_BGR2RGB)
    out = np.empty_like(uvs)
    uv = np.where(np.isnan(uvs), 0.5, uvs)
    uv = uv - np.floor(uv.min(axis=1, keepdims=True))
    uv = np.clip(uv, 0.0, 1.0)
    inset = 0.5 / tile
    for f_mat in np.unique(fmat):
        sel = fmat == f_mat
        j = remap[tile_of[int(f_mat)]]
        col, row = j % grid, j // grid
        u = (col + inset + uv[sel, :, 0] * (1 - 2 * inset)) / grid
        # OBJ v = 0 is the image bottom: tile row ``row`` from the top spans v in [1-(row+1)/grid, 1-row/grid]
        v = (grid - row - 1 + inset + uv[sel, :, 1] * (1 - 2 * inset)) / grid
        out[sel, :, 0], out[sel, :, 1] = u, v
    return atlas, out


def _convex_hull_obj(vertices: np.ndarray, path: Path) -> None:
    from scipy.spatial import ConvexHull

    pts = np.unique(np.round(vertices, 5), axis=0)
    try:
        hull = ConvexHull(pts)
        used = np.unique(hull.simplices)
        idx = {int(v): i + 1 for i, v in enumerate(used)}
        lines = [f"v {x:.5f} {y:.5f} {z:.5f}" for x, y, z in pts[used]]
        lines += [f"f {idx[int(a)]} {idx[int(b)]} {idx[int(c)]}" for a, b, c in hull.simplices]
    except Exception:  # flat or degenerate: its bounding box
        lo, hi = vertices.min(0), vertices.max(0)
        lines = [f"v {(lo, hi)[i & 1][0]:.5f} {(lo, hi)[(i >> 1) & 1][1]:.5f} {(lo, hi)[i >> 2][2]:.5f}" for i in range(8)]
        lines += ["f 1 2 4", "f 1 4 3", "f 5 7 8", "f 5 8 6", "f 1 5 6", "f 1 6 2", "f 3 4 8", "f 3 8 7",
                  "f 1 3 7", "f 1 7 5", "f 2 6 8", "f 2 8 4"]
    path.write_text("\n".join(lines) + "\n")


def write_normalised_obj(folder: Path, vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray, atlas: np.ndarray) -> None:
    """mesh.obj (shared v, deduplicated vt, smooth vn per position) + mesh.mtl + texture.png + collision.obj."""
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / "texture.png"), cv2.cvtColor(atlas, cv2.COLOR_RGB2BGR))
    (folder / "mesh.mtl").write_text("newmtl baked\nKa 1 1 1\nKd 1 1 1\nKs 0.1 0.1 0.1\nNs 10\nmap_Kd texture.png\n")
    key, inv = np.unique(np.round(vertices, 6), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    f = inv[faces]
    tri = key[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(key)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-15)
    vt, vt_inv = np.unique(np.round(uvs.reshape(-1, 2), 5), axis=0, return_inverse=True)
    vt_inv = vt_inv.reshape(-1, 3)
    lines = ["# normalised by rice_engine.data.assets: metres, z up, centred", "mtllib mesh.mtl", "o mesh"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in key]
    lines += [f"vt {u:.5f} {v:.5f}" for u, v in vt]
    lines += [f"vn {x:.4f} {y:.4f} {z:.4f}" for x, y, z in vn]
    lines.append("usemtl baked")
    for (a, b, c), (ta, tb, tc) in zip(f + 1, vt_inv + 1):
        lines.append(f"f {a}/{ta}/{a} {b}/{tb}/{b} {c}/{tc}/{c}")
    (folder / "mesh.obj").write_text("\n".join(lines) + "\n")
    _convex_hull_obj(key, folder / "collision.obj")


def normalise_object(objs: list[Path], out: Path, scale: float, target_size: Optional[float] = None,
                     max_px: int = MAX_TEXTURE_PX) -> dict[str, Any]:
    """Merge, scale to metres (``scale``, or to a largest extent of ``target_size`` m), centre and bake one
    object into ``out``; returns its geometry summary. A finished ``out`` (its ``object.json`` written
    last, for the same inputs) is reused."""
    key = {"sources": [[p.name, p.stat().st_size] for p in objs], "scale": scale, "target_size": target_size,
           "max_px": max_px}
    done = out / "object.json"
    if done.is_file():
        try:
            d = json.loads(done.read_text())
            if d.get("key") == key and (out / "mesh.obj").is_file():
                return d["summary"]
        except (OSError, ValueError):
            pass
    (verts, faces, uvs, fmat), mats = read_textured_obj(objs)
    if len(faces) == 0:
        raise ValueError("no faces")
    verts = verts * scale
    if target_size is not None:
        verts *= target_size / max(float(np.ptp(verts, axis=0).max()), 1e-9)
    lo, hi = verts.min(0), verts.max(0)
    verts = verts - (lo + hi) / 2
    atlas, uv2 = bake_atlas(uvs, fmat, mats, max_px)
    write_normalised_obj(out, verts, faces, uv2, atlas)
    textured = sum(m.texture is not None for m in mats)
    summary = {"extent_m": [round(float(x), 4) for x in (hi - lo)], "faces": int(len(faces)),
               "materials": len(mats), "textured_materials": int(textured)}
    done.write_text(json.dumps({"key": key, "summary": summary}) + "\n")
    return summary


def save_texture(src: Path, dest: Path, max_px: int = MAX_TEXTURE_PX, min_px: int = 0) -> Optional[tuple[int, int]]:
    img = cv2.imread(str(src), cv2.IMREAD_COLOR)
    if img is None:
        return None
    h, w = img.shape[:2]
    if max(h, w) > max_px:
        s = max_px / max(h, w)
        img = cv2.resize(img, (max(1, int(w * s)), max(1, int(h * s))), interpolation=cv2.INTER_AREA)
    elif min_px and max(h, w) < min_px:  # small tileable pattern: repeat it
        reps = int(math.ceil(min_px / max(h, w)))
        img = np.tile(img, (reps, reps, 1))
    dest.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(dest), img)
    return img.shape[1], img.shape[0]
