"""Procedural product packaging: boxes, cans, jars, bottles and pouches covered in printed labels,
and open containers (cups, bowls, tubs) whose inside shows over the rim.

Real tabletop objects are mostly products whose printed labels have edges as strong as the
object's own boundary (text, logos, photos, colour blocks, barcodes). Flat colours teach a
segmenter that every strong colour edge is an object boundary; these meshes teach the opposite.

Each package is one mesh with one texture atlas (PyBullet's TinyRenderer draws one texture per
visual shape): a box's six panels, a can's wrap-around label and its two lids, a bottle's
lathe strip (body label, bare plastic, cap), a pouch's front and back, an open container's lathe strip
(outside, rim, inside wall, inner floor). An open container is one object whose inside, seen over the
front rim, lies behind a depth step, as two touching objects do: scenes meant to teach a judge that a
step alone does not make two objects (a mug cut at its rim by the classical segmenter). Everything is drawn with
PIL from a ``numpy.random.Generator``, so a package is a pure function of its seed and of the
``LabelResources`` (fonts, clip art, photos) it draws from.

Units are metres; a mesh is centred on its bounding-box centre with z up. UVs follow the OBJ
convention (v = 0 at the bottom row of the image). ``PackageMesh.write_obj`` writes OBJ + MTL +
PNG; ``PackageMesh.soup`` gives the arrays ``createVisualShape`` takes.
"""

from __future__ import annotations

import functools
import glob
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np
from PIL import Image, ImageDraw, ImageFont

KINDS = ("box", "can", "jar", "bottle", "pouch", "cup", "bowl")
OPEN_KINDS = ("cup", "bowl")  # open containers: not in DEFAULT_KIND_WEIGHTS, drawn by the generators' own share
DEFAULT_KIND_WEIGHTS = {"box": 0.38, "can": 0.22, "jar": 0.08, "bottle": 0.17, "pouch": 0.15}
SYSTEM_FONT_GLOBS = ("/usr/share/fonts/**/*.ttf", "/usr/share/fonts/**/*.otf")
# scikit-image's sample images: the terms each one's docstring states; the package itself is BSD-3-Clause
# ("Files: *" in its LICENSE.txt), which is all that covers the images whose origin it does not state
_SK_CC0, _SK_PD = "CC0 (scikit-image sample image)", "public domain (scikit-image sample image)"
SKIMAGE_LICENCES = {
    "astronaut": _SK_PD, "camera": _SK_CC0, "coffee": _SK_CC0, "chelsea": _SK_CC0, "cat": _SK_CC0,
    "rocket": _SK_PD, "hubble_deep_field": _SK_PD, "text": _SK_PD, "retina": _SK_CC0, "brick": _SK_CC0,
    "grass": _SK_CC0, "gravel": _SK_CC0,
    "coins": "no known copyright restrictions (scikit-image sample image)",
    "immunohistochemistry": "no known copyright restrictions (scikit-image sample image)",
}
SKIMAGE_UNSTATED = "BSD-3-Clause (scikit-image's package licence; the sample image's own origin is not stated)"
SKIMAGE_PHOTOS = ("coffee", "chelsea", "astronaut", "rocket", "coins", "immunohistochemistry", "colorwheel",
                  "hubble_deep_field", "cat", "retina", "brick", "grass", "gravel")


# --------------------------------------------------------------------------- resources
@dataclass
class LabelResources:
    """What labels are printed with: font files, clip-art PNGs (alpha used) and photo files or names.

    A photo is a path to an image file or the name of a ``skimage.data`` function.
    """

    fonts: list[str] = field(default_factory=list)
    clipart: list[str] = field(default_factory=list)
    photos: list[str] = field(default_factory=list)
    licences: dict[str, str] = field(default_factory=dict)  # file path → its licence (from the asset manifest)

    @classmethod
    def default(cls) -> "LabelResources":
        """Installed system fonts and scikit-image's photos; no clip art (procedural logos instead)."""
        return cls(fonts=list(system_fonts()), clipart=[], photos=list(SKIMAGE_PHOTOS))

    def provenance(self) -> list[dict]:
        """The sources labels may be printed from, grouped by licence (a frame's ``meta["assets"]`` form)."""
        seen: dict[tuple[str, str], dict] = {}

        def add(source: str, licence: str, item: str) -> None:
            e = seen.setdefault((source, licence), {"source": source, "licence": licence, "items": []})
            if item not in e["items"]:
                e["items"].append(item)

        for f in self.fonts:
            add("fonts", self.licences.get(f) or system_font_licence(f), "label fonts")
        for f in self.clipart:
            add("clipart", self.licences.get(f, "unknown (clip art without a recorded licence)"), "label clip art")
        for f in self.photos:
            if "/" in f or "." in f:
                add("textures", self.licences.get(f, "unknown (photo without a recorded licence)"), "label photos")
            else:
                add("scikit-image", SKIMAGE_LICENCES.get(f, SKIMAGE_UNSTATED), f)
        return list(seen.values())


def skimage_sources(names: Sequence[str]) -> list[dict]:
    """``meta["assets"]`` entries for scikit-image sample images, grouped by the terms each one states."""
    seen: dict[str, dict] = {}
    for n in names:
        lic = SKIMAGE_LICENCES.get(n, SKIMAGE_UNSTATED)
        seen.setdefault(lic, {"source": "scikit-image", "licence": lic, "items": []})["items"].append(n)
    return list(seen.values())


@functools.lru_cache(maxsize=1)
def system_fonts() -> tuple[str, ...]:
    """The machine's TTF/OTF font files (found once per process)."""
    return tuple(sorted({f for g in SYSTEM_FONT_GLOBS for f in glob.glob(g, recursive=True)}))


@functools.lru_cache(maxsize=1)
def _font_packages() -> dict[str, str]:
    """Font file → the Debian package that installed it (empty without dpkg)."""
    import shutil
    import subprocess

    fonts = system_fonts()
    if not fonts or not shutil.which("dpkg-query"):
        return {}
    out = subprocess.run(["dpkg-query", "-S", *fonts], capture_output=True, text=True, timeout=60).stdout
    owners = {}
    for line in out.splitlines():
        pkg, _, path = line.partition(": ")
        owners[path.strip()] = pkg.split(":")[0].strip()
    return owners


def system_font_licence(path: str) -> str:
    """What is known of a machine font's terms: free when Debian's main archive installed it (a
    ``fonts-*`` package that is not marked non-free), unknown otherwise."""
    pkg = _font_packages().get(path, "")
    if pkg.startswith("fonts-") and "nonfree" not in pkg and "non-free" not in pkg:
        return f"free font licence (Debian package {pkg})"
    return "unknown (a font no Debian font package installed)"


@functools.lru_cache(maxsize=256)
def _font(path: Optional[str], size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    size = max(6, int(size))
    if path:
        try:
            return ImageFont.truetype(path, size)
        except OSError:
            pass
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()


@functools.lru_cache(maxsize=128)
def _image_file(path: str, rgba: bool) -> Optional[np.ndarray]:
    """uint8 RGB(A) of an image file or a skimage.data name; None if unreadable."""
    try:
        if "/" not in path and "." not in path:
            import skimage.data as skd

            a = getattr(skd, path)()
            if a.ndim == 2:
                a = np.repeat(a[..., None], 3, axis=2)
            a = a[..., :3].astype(np.uint8)
        else:
            with Image.open(path) as im:
                a = np.asarray(im.convert("RGBA" if rgba else "RGB"))
    except Exception:
        return None
    if rgba and a.shape[2] == 3:
        a = np.concatenate([a, np.full(a.shape[:2] + (1,), 255, np.uint8)], axis=2)
    return np.ascontiguousarray(a)


# --------------------------------------------------------------------------- colours and words
def _rgb(c: np.ndarray) -> tuple[int, int, int]:
    return tuple(int(round(float(x) * 255)) for x in np.clip(c, 0, 1))  # type: ignore[return-value]


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    px = np.array([[[h % 180.0, s * 255, v * 255]]], np.float32).astype(np.uint8)
    return cv2.cvtColor(px, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255.0


def palette(rng: np.random.Generator, k: int = 5) -> list[np.ndarray]:
    """A product palette: a dominant hue, its complement or neighbours, plus white and a dark ink."""
    h = rng.uniform(0, 180)
    scheme = rng.choice(["complement", "analogous", "triad", "mono"])
    offs = {"complement": [0, 90, 0, 90], "analogous": [0, 15, -15, 30], "triad": [0, 60, 120, 0],
            "mono": [0, 0, 0, 0]}[str(scheme)]
    cols = []
    for i in range(max(k - 2, 1)):
        s = rng.uniform(0.45, 1.0) if i % 2 == 0 else rng.uniform(0.2, 0.9)
        v = rng.uniform(0.35, 1.0)
        cols.append(_hsv(h + offs[i % len(offs)] + rng.normal(0, 4), s, v))
    cols.append(np.array([1.0, 1.0, 1.0]) * rng.uniform(0.9, 1.0))
    cols.append(np.array([1.0, 1.0, 1.0]) * rng.uniform(0.03, 0.2))
    return cols


_SYLL = ("ka", "lo", "mi", "re", "sun", "ber", "to", "na", "vi", "qu", "ex", "tra", "crisp", "mo", "zen", "pa", "ri",
         "do", "fe", "li", "xo", "gra", "nu", "ta", "bel", "cor", "vel", "mar", "sol", "ny")
_WORDS = ("ORGANIC", "CLASSIC", "ORIGINAL", "NEW", "LIGHT", "FAMILY SIZE", "NET WT", "WHOLE GRAIN", "NATURAL",
          "EXTRA", "FRESH", "PREMIUM", "FLAVOUR", "RECIPE", "SINCE 1921", "LOW FAT", "VITAMIN C", "100%",
          "GLUTEN FREE", "SERVING", "INGREDIENTS", "KEEP DRY", "BEST BEFORE", "Made with", "per 100 g",
          "Energy", "Protein", "Sugars", "Salt", "Fibre", "recycle", "Shake well", "Net 500 ml")


def _word(rng: np.random.Generator, lo: int = 2, hi: int = 4) -> str:
    return "".join(rng.choice(_SYLL, size=int(rng.integers(lo, hi + 1))))


def _brand(rng: np.random.Generator) -> str:
    w = _word(rng).capitalize()
    if rng.random() < 0.3:
        w += " " + _word(rng, 1, 3).capitalize()
    return w.upper() if rng.random() < 0.5 else w


def _phrase(rng: np.random.Generator) -> str:
    n = int(rng.integers(1, 4))
    parts = [str(rng.choice(_WORDS)) if rng.random() < 0.5 else _word(rng) for _ in range(n)]
    return " ".join(parts)


# --------------------------------------------------------------------------- label drawing
class _Canvas:
    """A PIL canvas with the drawing primitives labels are made of."""

    def __init__(self, rng: np.random.Generator, w: int, h: int, res: LabelResources, pal: list[np.ndarray],
                 fonts: list[Optional[str]]):
        self.rng, self.w, self.h, self.res, self.pal, self.fonts = rng, w, h, res, pal, fonts
        self.img = Image.new("RGB", (w, h), _rgb(pal[0]))
        self.draw = ImageDraw.Draw(self.img)

    def col(self, exclude: Optional[np.ndarray] = None) -> tuple[int, int, int]:
        for _ in range(8):
            c = self.pal[int(self.rng.integers(len(self.pal)))]
            if exclude is None or np.abs(c - exclude).sum() > 0.4:
                return _rgb(c)
        return _rgb(1 - (exclude if exclude is not None else self.pal[0]))

    def ink_for(self, bg: tuple[int, int, int]) -> tuple[int, int, int]:
        """A palette colour that contrasts with ``bg`` (luma difference > 90)."""
        lum = lambda c: 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]  # noqa: E731
        cands = [_rgb(c) for c in self.pal if abs(lum(_rgb(c)) - lum(bg)) > 90]
        if not cands:
            return (255, 255, 255) if lum(bg) < 128 else (15, 15, 15)
        return cands[int(self.rng.integers(len(cands)))]

    def font(self, px: float) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
        return _font(self.fonts[int(self.rng.integers(len(self.fonts)))], int(px))

    # -- backgrounds
    def background(self) -> None:
        r = self.rng.random()
        w, h = self.w, self.h
        if r < 0.25:  # vertical gradient between two palette colours
            a, b = np.array(self.col()), np.array(self.col())
            t = np.linspace(0, 1, h)[:, None, None]
            arr = (a * (1 - t) + b * t).repeat(w, axis=1).astype(np.uint8)
            self.img.paste(Image.fromarray(arr))
        elif r < 0.45:  # two-tone split
            c = self.col()
            if self.rng.random() < 0.5:
                y = int(self.rng.uniform(0.3, 0.7) * h)
                self.draw.rectangle([0, y, w, h], fill=c)
            else:
                x = int(self.rng.uniform(0.3, 0.7) * w)
                self.draw.rectangle([x, 0, w, h], fill=c)

    def blocks(self) -> None:
        w, h = self.w, self.h
        for _ in range(int(self.rng.integers(1, 4))):
            kind = self.rng.random()
            c = self.col()
            if kind < 0.4:  # a horizontal band
                y0 = int(self.rng.uniform(0, 0.85) * h)
                self.draw.rectangle([0, y0, w, y0 + int(self.rng.uniform(0.05, 0.3) * h)], fill=c)
            elif kind < 0.65:  # a diagonal swoosh
                y0, y1 = self.rng.uniform(0, 1, 2) * h
                t = self.rng.uniform(0.05, 0.25) * h
                self.draw.polygon([(0, y0), (w, y1), (w, y1 + t), (0, y0 + t)], fill=c)
            elif kind < 0.85:  # a disc or ellipse
                cx, cy = self.rng.uniform(0, 1) * w, self.rng.uniform(0, 1) * h
                rx = self.rng.uniform(0.08, 0.35) * min(w, h) * (1 + self.rng.random())
                self.draw.ellipse([cx - rx, cy - rx * self.rng.uniform(0.6, 1.0), cx + rx, cy + rx], fill=c)
            else:  # a rounded panel
                x0, y0 = self.rng.uniform(0, 0.5) * w, self.rng.uniform(0, 0.6) * h
                self.draw.rounded_rectangle([x0, y0, x0 + self.rng.uniform(0.3, 0.6) * w, y0 + self.rng.uniform(0.15, 0.4) * h],
                                            radius=int(0.03 * min(w, h)) + 1, fill=c)

    def stripes(self) -> None:
        w, h = self.w, self.h
        y0 = int(self.rng.uniform(0, 0.8) * h)
        band = int(self.rng.uniform(0.08, 0.25) * h)
        period = max(4, int(self.rng.uniform(0.02, 0.08) * w))
        c1, c2 = self.col(), self.col()
        ang = self.rng.choice([0.0, 0.0, 1.0, -1.0])
        for x in range(-band, w + band, period):
            self.draw.polygon([(x, y0), (x + period // 2, y0), (x + period // 2 + ang * band, y0 + band),
                               (x + ang * band, y0 + band)], fill=c1)
        self.draw.line([(0, y0), (w, y0)], fill=c2, width=max(1, band // 12))
        self.draw.line([(0, y0 + band), (w, y0 + band)], fill=c2, width=max(1, band // 12))

    # -- pictures
    def photo(self, box: tuple[int, int, int, int]) -> None:
        if not self.res.photos:
            return
        src = _image_file(self.res.photos[int(self.rng.integers(len(self.res.photos)))], False)
        x0, y0, x1, y1 = box
        bw, bh = max(4, x1 - x0), max(4, y1 - y0)
        if src is None:
            return
        sh, sw = src.shape[:2]
        scale = self.rng.uniform(0.3, 1.0)
        cw, ch = max(4, int(sw * scale)), max(4, int(sw * scale * bh / bw))
        if ch > sh:
            ch, cw = sh, max(4, int(sh * bw / bh))
        ox, oy = int(self.rng.integers(0, sw - cw + 1)), int(self.rng.integers(0, sh - ch + 1))
        crop = cv2.resize(src[oy:oy + ch, ox:ox + cw], (bw, bh), interpolation=cv2.INTER_AREA)
        patch = Image.fromarray(crop)
        mask = Image.new("L", (bw, bh), 0)
        md = ImageDraw.Draw(mask)
        shape = self.rng.random()
        if shape < 0.35:
            md.ellipse([0, 0, bw - 1, bh - 1], fill=255)
        elif shape < 0.6:
            md.rounded_rectangle([0, 0, bw - 1, bh - 1], radius=int(0.15 * min(bw, bh)), fill=255)
        else:
            md.rectangle([0, 0, bw, bh], fill=255)
        self.img.paste(patch, (x0, y0), mask)
        if self.rng.random() < 0.5:
            self.draw.rectangle([x0, y0, x0 + bw, y0 + bh], outline=self.col(), width=max(1, int(0.02 * min(bw, bh))))

    def clipart(self, box: tuple[int, int, int, int]) -> None:
        x0, y0, x1, y1 = box
        bw, bh = max(4, x1 - x0), max(4, y1 - y0)
        art = None
        if self.res.clipart and self.rng.random() < 0.85:
            art = _image_file(self.res.clipart[int(self.rng.integers(len(self.res.clipart)))], True)
        if art is None:  # a procedural logo: a star, a polygon or rings
            c = self.col()
            cx, cy, r = x0 + bw / 2, y0 + bh / 2, min(bw, bh) / 2
            k = int(self.rng.integers(3, 9))
            if self.rng.random() < 0.5:
                pts = [(cx + (r if i % 2 == 0 else r * 0.45) * math.cos(math.pi * i / k), cy + (r if i % 2 == 0 else r * 0.45) * math.sin(math.pi * i / k)) for i in range(2 * k)]
                self.draw.polygon(pts, fill=c, outline=self.col())
            else:
                for j in range(int(self.rng.integers(1, 4))):
                    rr = r * (1 - 0.3 * j)
                    self.draw.ellipse([cx - rr, cy - rr, cx + rr, cy + rr], fill=self.col(), outline=c)
            return
        ah, aw = art.shape[:2]
        s = min(bw / aw, bh / ah)
        nw, nh = max(2, int(aw * s)), max(2, int(ah * s))
        im = Image.fromarray(art).resize((nw, nh), Image.BILINEAR)
        self.img.paste(im.convert("RGB"), (x0 + (bw - nw) // 2, y0 + (bh - nh) // 2), im.getchannel("A"))

    # -- print
    def text(self, txt: str, x: float, y: float, px: float, fill: tuple[int, int, int], max_w: float,
             outline: Optional[tuple[int, int, int]] = None) -> float:
        """Draw ``txt`` at (x, y) shrunk to fit ``max_w``; returns the height used."""
        f = self.font(px)
        bb = self.draw.textbbox((0, 0), txt, font=f)
        tw = bb[2] - bb[0]
        if tw > max_w and tw > 0:
            f = _font(getattr(f, "path", None), int(px * max_w / tw))
            bb = self.draw.textbbox((0, 0), txt, font=f)
        stroke = max(1, int(px / 14)) if outline is not None else 0
        self.draw.text((x - bb[0], y - bb[1]), txt, font=f, fill=fill, stroke_width=stroke, stroke_fill=outline)
        return float(bb[3] - bb[1])

    def bg_at(self, x: float, y: float) -> tuple[int, int, int]:
        x = int(np.clip(x, 0, self.w - 1))
        y = int(np.clip(y, 0, self.h - 1))
        return self.img.getpixel((x, y))  # type: ignore[return-value]

    def small_text_block(self, box: tuple[int, int, int, int]) -> None:
        x0, y0, x1, y1 = box
        px = max(7.0, self.rng.uniform(0.025, 0.06) * self.h)
        y = y0
        ink = self.ink_for(self.bg_at((x0 + x1) / 2, (y0 + y1) / 2))
        while y + px < y1:
            y += self.text(_phrase(self.rng) + " " + _phrase(self.rng).lower(), x0, y, px, ink, x1 - x0) + px * 0.35

    def nutrition(self, box: tuple[int, int, int, int]) -> None:
        x0, y0, x1, y1 = box
        self.draw.rectangle(box, fill=(250, 250, 245), outline=(10, 10, 10), width=max(1, (x1 - x0) // 90))
        rows = int(self.rng.integers(4, 9))
        rh = (y1 - y0) / (rows + 1)
        self.text("Nutrition", x0 + 3, y0 + 2, rh * 0.8, (10, 10, 10), (x1 - x0) * 0.9)
        for i in range(1, rows + 1):
            y = y0 + i * rh
            self.draw.line([(x0, y), (x1, y)], fill=(10, 10, 10), width=1)
            self.text(str(self.rng.choice(_WORDS)), x0 + 3, y + 2, rh * 0.6, (10, 10, 10), (x1 - x0) * 0.6)
            self.text(f"{self.rng.integers(0, 400)} g", x0 + (x1 - x0) * 0.72, y + 2, rh * 0.6, (10, 10, 10), (x1 - x0) * 0.25)

    def barcode(self, box: tuple[int, int, int, int]) -> None:
        x0, y0, x1, y1 = box
        bw, bh = max(8, x1 - x0), max(8, y1 - y0)
        digits = "".join(str(d) for d in self.rng.integers(0, 10, 12))
        im = None
        if self.rng.random() < 0.2:
            try:
                import qrcode

                q = qrcode.QRCode(box_size=4, border=2)
                q.add_data(_brand(self.rng) + digits)
                q.make()
                im = q.make_image().get_image().convert("RGB")
                side = min(bw, bh)
                im = im.resize((side, side), Image.NEAREST)
            except ImportError:
                im = None
        if im is None:
            try:
                import barcode
                from barcode.writer import ImageWriter

                code = barcode.get(str(self.rng.choice(["ean13", "upca", "code128"])), digits, writer=ImageWriter())
                im = code.render({"module_height": 10.0, "quiet_zone": 2.0, "font_size": 7, "text_distance": 3.0,
                                  "dpi": 120}).convert("RGB")
                im = im.resize((bw, bh), Image.BILINEAR)
            except Exception:  # python-barcode missing: plain bars
                arr = np.full((bh, bw, 3), 255, np.uint8)
                x = 3
                while x < bw - 3:
                    t = int(self.rng.integers(1, 4))
                    if self.rng.random() < 0.5:
                        arr[2:int(bh * 0.85), x:x + t] = 0
                    x += t
                im = Image.fromarray(arr)
        self.img.paste(im, (x0, y0))


def _designs(c: _Canvas, role: str, brand: str, product: str) -> None:
    """Fill the canvas as one panel of a package; ``role`` is front | back | side | top | wrap."""
    rng, w, h = c.rng, c.w, c.h
    c.background()
    if role == "top":
        c.blocks() if rng.random() < 0.5 else None
        if rng.random() < 0.6:
            c.text(brand, 0.05 * w, rng.uniform(0.1, 0.6) * h, 0.3 * h, c.ink_for(c.bg_at(w / 2, h / 2)), 0.9 * w)
        return
    c.blocks()
    if rng.random() < 0.35:
        c.stripes()
    if role in ("front", "wrap"):
        pw = rng.uniform(0.35, 0.7) * (w if role == "front" else min(w, 1.5 * h))
        px0 = int(rng.uniform(0.02, 0.98) * max(1.0, w - pw))
        py0 = int(rng.uniform(0.3, 0.55) * h)
        c.photo((px0, py0, int(px0 + pw), int(min(h - 2, py0 + rng.uniform(0.3, 0.55) * h))))
        for _ in range(int(rng.integers(1, 3))):
            s = rng.uniform(0.12, 0.3) * min(w, h)
            cx0, cy0 = int(rng.uniform(0, max(1, w - s))), int(rng.uniform(0, max(1, h - s)))
            c.clipart((cx0, cy0, int(cx0 + s), int(cy0 + s)))
        y = rng.uniform(0.03, 0.12) * h
        bx = rng.uniform(0.03, 0.2) * w
        bg = c.bg_at(bx + 5, y + 5)
        outline = c.col() if rng.random() < 0.4 else None
        y += c.text(brand, bx, y, rng.uniform(0.1, 0.2) * h * (1.0 if role == "front" else 1.2), c.ink_for(bg),
                    0.9 * w - bx, outline) + 0.02 * h
        c.text(product, bx, y, rng.uniform(0.05, 0.1) * h, c.ink_for(c.bg_at(bx + 5, y + 5)), 0.9 * w - bx)
        c.text(_phrase(rng), rng.uniform(0.05, 0.5) * w, rng.uniform(0.82, 0.9) * h, rng.uniform(0.04, 0.07) * h,
               c.ink_for(c.bg_at(w / 2, 0.86 * h)), 0.45 * w)
        if role == "wrap":  # the back half of a can's wrap: small print and a barcode
            x0 = int(rng.uniform(0.55, 0.65) * w)
            c.small_text_block((x0, int(0.1 * h), int(x0 + 0.22 * w), int(0.7 * h)))
            bw = int(min(0.16 * w, 0.5 * h))
            c.barcode((int(0.8 * w), int(0.65 * h), int(0.8 * w) + bw, int(0.65 * h + 0.3 * bw)))
    elif role == "back":
        c.text(brand, 0.05 * w, 0.04 * h, 0.08 * h, c.ink_for(c.bg_at(0.1 * w, 0.06 * h)), 0.6 * w)
        if rng.random() < 0.7:
            c.nutrition((int(0.05 * w), int(0.2 * h), int(0.5 * w), int(rng.uniform(0.6, 0.8) * h)))
        c.small_text_block((int(0.55 * w), int(0.2 * h), int(0.95 * w), int(0.7 * h)))
        bw = int(min(0.35 * w, 0.6 * h))
        c.barcode((int(rng.uniform(0.05, 0.6) * w), int(0.78 * h), int(rng.uniform(0.05, 0.6) * w) + bw,
                   int(min(h - 2, 0.78 * h + 0.4 * bw))))
        if rng.random() < 0.5:
            s = 0.15 * min(w, h)
            c.clipart((int(0.75 * w), int(0.78 * h), int(0.75 * w + s), int(0.78 * h + s)))
    else:  # side
        c.text(brand, 0.05 * w, rng.uniform(0.05, 0.3) * h, rng.uniform(0.06, 0.14) * h,
               c.ink_for(c.bg_at(0.1 * w, 0.2 * h)), 0.9 * w)
        c.small_text_block((int(0.05 * w), int(0.45 * h), int(0.95 * w), int(0.8 * h)))
        if rng.random() < 0.4:
            bw = int(0.7 * w)
            c.barcode((int(0.15 * w), int(0.82 * h), int(0.15 * w) + bw, int(min(h - 2, 0.82 * h + 0.3 * bw))))


def label_texture(rng: np.random.Generator, width: int, height: int, res: Optional[LabelResources] = None,
                  role: str = "front", pal: Optional[list[np.ndarray]] = None, brand: Optional[str] = None) -> np.ndarray:
    """uint8 height×width×3 RGB: one printed label panel (text in several fonts and sizes, clip art,
    barcodes, photo patches, colour blocks, stripes)."""
    res = res if res is not None else LabelResources.default()
    pal = pal if pal is not None else palette(rng)
    fonts: list[Optional[str]] = list(rng.choice(res.fonts, size=min(3, len(res.fonts)), replace=False)) if res.fonts else [None]
    c = _Canvas(rng, int(width), int(height), res, pal, fonts)
    _designs(c, role, brand or _brand(rng), _phrase(rng))
    return np.asarray(c.img, dtype=np.uint8).copy()


# --------------------------------------------------------------------------- meshes
@dataclass
class PackageMesh:
    """A textured package: triangles over shared vertices with per-corner UVs."""

    kind: str
    vertices: np.ndarray  # V×3 float64 metres, centred on the bounding box, z up
    faces: np.ndarray  # F×3 int64
    uvs: np.ndarray  # F×3×2 float64 per-corner texture coordinates (v = 0 at the image bottom)
    texture: np.ndarray  # uint8 H×W×3 RGB atlas
    shiny: bool = False  # metal or glossy: depth sensors drop pixels on it
    name: str = "package"

    @property
    def extent(self) -> np.ndarray:
        return self.vertices.max(axis=0) - self.vertices.min(axis=0)

    def volume(self) -> float:
        """Enclosed volume (m³; the mesh is closed and outward-oriented)."""
        t = self.vertices[self.faces]
        return float(abs(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum()) / 6.0)

    def soup(self, smooth_deg: float = 40.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(vertices 3F×3, indices 3F, uvs 3F×2, normals 3F×3) for ``createVisualShape``.

        Normals are smoothed over corners at the same position unless they bend more than
        ``smooth_deg`` from the face normal (crisp box edges and lids, smooth can sides, seams hidden).
        """
        v, f = self.vertices, self.faces
        tri = v[f]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fu = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-15)
        key = np.unique(np.round(v, 7), axis=0, return_inverse=True)[1].reshape(-1)
        acc = np.zeros((int(key.max()) + 1, 3))
        for k in range(3):
            np.add.at(acc, key[f[:, k]], fu)
        acc /= np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-15)
        cn = acc[key[f]]
        bent = np.einsum("fkc,fc->fk", cn, fu) < math.cos(math.radians(smooth_deg))
        cn = np.where(bent[..., None], fu[:, None, :], cn)
        n = len(f) * 3
        return tri.reshape(n, 3), np.arange(n, dtype=np.int64), self.uvs.reshape(n, 2), cn.reshape(n, 3)

    def write_obj(self, folder: Path, stem: Optional[str] = None) -> Path:
        """Write ``stem.obj``, ``stem.mtl`` and ``stem.png`` into ``folder``; returns the OBJ path."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        stem = stem or self.name
        cv2.imwrite(str(folder / f"{stem}.png"), cv2.cvtColor(self.texture, cv2.COLOR_RGB2BGR))
        (folder / f"{stem}.mtl").write_text(f"newmtl {stem}\nKa 1 1 1\nKd 1 1 1\nKs 0.2 0.2 0.2\nNs 20\nmap_Kd {stem}.png\n")
        verts, _, uvs, normals = self.soup()
        lines = [f"# {self.kind} generated by rice_engine.data.packaging", f"mtllib {stem}.mtl", f"o {stem}"]
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts]
        lines += [f"vt {u:.6f} {w:.6f}" for u, w in uvs]
        lines += [f"vn {x:.5f} {y:.5f} {z:.5f}" for x, y, z in normals]
        lines.append(f"usemtl {stem}")
        lines += [f"f {i}/{i}/{i} {i + 1}/{i + 1}/{i + 1} {i + 2}/{i + 2}/{i + 2}" for i in range(1, len(verts) + 1, 3)]
        path = folder / f"{stem}.obj"
        path.write_text("\n".join(lines) + "\n")
        return path


def _uv_rect(px: tuple[float, float, float, float], tw: int, th: int) -> tuple[float, float, float, float]:
    """Pixel rectangle (x0, y0, x1, y1) in the atlas → (u0, v0, u1, v1) with v up (v0 = bottom)."""
    x0, y0, x1, y1 = px
    return x0 / tw, 1 - y1 / th, x1 / tw, 1 - y0 / th


def _centre(v: np.ndarray) -> np.ndarray:
    return v - (v.max(axis=0) + v.min(axis=0)) / 2


def _build_box(rng: np.random.Generator, res: LabelResources, tex_px: int, dims: Optional[Sequence[float]] = None) -> PackageMesh:
    if dims is None:
        kind = rng.random()
        if kind < 0.45:  # cereal / cracker box: tall, thin
            w, d, h = rng.uniform(0.12, 0.22), rng.uniform(0.04, 0.08), rng.uniform(0.16, 0.30)
        elif kind < 0.8:  # small carton (tea, medicine, pudding-like)
            w, d, h = rng.uniform(0.06, 0.14), rng.uniform(0.03, 0.08), rng.uniform(0.06, 0.14)
        else:  # flat box lying down
            w, d, h = rng.uniform(0.10, 0.22), rng.uniform(0.08, 0.16), rng.uniform(0.025, 0.06)
        dims = (w, d, h)
    w, d, h = (float(x) for x in dims)
    ppm = tex_px / max(2 * (w + d), h + d)
    W, D, H = max(8, int(w * ppm)), max(8, int(d * ppm)), max(8, int(h * ppm))
    tw, th = 2 * (W + D), H + D
    pal = palette(rng)
    brand = _brand(rng)
    atlas = np.zeros((th, tw, 3), np.uint8)
    panels = [("front", 0, 0, W, H), ("side", W, 0, D, H), ("back", W + D, 0, W, H), ("side", 2 * W + D, 0, D, H),
              ("top", 0, H, W, D), ("top", W, H, W, D)]
    for role, x, y, pw, ph in panels:
        atlas[y:y + ph, x:x + pw] = label_texture(rng, pw, ph, res, role, pal, brand)
    hw, hd, hh = w / 2, d / 2, h / 2
    # faces: (corners bottom-left, bottom-right, top-right, top-left as seen from outside, panel index)
    quads = [
        ([(-hw, -hd, -hh), (hw, -hd, -hh), (hw, -hd, hh), (-hw, -hd, hh)], 0),  # front, normal -y
        ([(hw, -hd, -hh), (hw, hd, -hh), (hw, hd, hh), (hw, -hd, hh)], 1),  # right, +x
        ([(hw, hd, -hh), (-hw, hd, -hh), (-hw, hd, hh), (hw, hd, hh)], 2),  # back, +y
        ([(-hw, hd, -hh), (-hw, -hd, -hh), (-hw, -hd, hh), (-hw, hd, hh)], 3),  # left, -x
        ([(-hw, -hd, hh), (hw, -hd, hh), (hw, hd, hh), (-hw, hd, hh)], 4),  # top, +z
        ([(-hw, hd, -hh), (hw, hd, -hh), (hw, -hd, -hh), (-hw, -hd, -hh)], 5),  # bottom, -z
    ]
    verts, faces, uvs = [], [], []
    for corners, pi in quads:
        _, x, y, pw, ph = panels[pi]
        u0, v0, u1, v1 = _uv_rect((x + 0.5, y + 0.5, x + pw - 0.5, y + ph - 0.5), tw, th)
        cuv = [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]
        b = len(verts)
        verts += corners
        faces += [(b, b + 1, b + 2), (b, b + 2, b + 3)]
        uvs += [(cuv[0], cuv[1], cuv[2]), (cuv[0], cuv[2], cuv[3])]
    return PackageMesh("box", np.asarray(verts, float), np.asarray(faces, np.int64), np.asarray(uvs, float), atlas,
                       shiny=bool(rng.random() < 0.1), name="box")


def _lathe(profile: np.ndarray, vrange: np.ndarray, n: int, urange: tuple[float, float] = (0.0, 1.0)
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface of revolution about z: profile P×2 (radius, z), v per profile point → (V×3, F×3, F×3×2).

    Columns 0 and n are separate vertices (the texture seam); rings of radius 0 still get n quads.
    """
    ang = np.linspace(0, 2 * np.pi, n + 1)
    P = len(profile)
    verts = np.zeros((P, n + 1, 3))
    verts[..., 0] = profile[:, :1] * np.cos(ang)[None]
    verts[..., 1] = profile[:, :1] * np.sin(ang)[None]
    verts[..., 2] = profile[:, 1:2]
    u = urange[0] + (urange[1] - urange[0]) * ang / (2 * np.pi)
    uv = np.stack([np.broadcast_to(u[None], (P, n + 1)), np.broadcast_to(vrange[:, None], (P, n + 1))], -1)
    idx = np.arange(P * (n + 1)).reshape(P, n + 1)
    faces = []
    for i in range(P - 1):
        for j in range(n):
            a, b, c, d = idx[i, j], idx[i, j + 1], idx[i + 1, j + 1], idx[i + 1, j]
            # the profile runs bottom → top, angle counter-clockwise: (a, b, c) faces outward
            if profile[i, 0] > 1e-9 or profile[i + 1, 0] > 1e-9:
                if profile[i, 0] > 1e-9:
                    faces.append((a, b, c))
                if profile[i + 1, 0] > 1e-9:
                    faces.append((a, c, d))
    faces_a = np.asarray(faces, np.int64)
    flat_uv = uv.reshape(-1, 2)
    return verts.reshape(-1, 3), faces_a, flat_uv[faces_a]


def _disc(radius: float, z: float, n: int, up: bool, uv_centre: tuple[float, float], uv_r: tuple[float, float]
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    verts = np.concatenate([[[0.0, 0.0, z]], np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n, z)], 1)])
    uv = np.concatenate([[uv_centre], np.stack([uv_centre[0] + uv_r[0] * np.cos(ang), uv_centre[1] + uv_r[1] * np.sin(ang)], 1)])
    faces = np.array([(0, 1 + k, 1 + (k + 1) % n) if up else (0, 1 + (k + 1) % n, 1 + k) for k in range(n)], np.int64)
    return verts, faces, uv[faces]


def _merge(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    vs, fs, us, off = [], [], [], 0
    for v, f, u in parts:
        vs.append(v)
        fs.append(f + off)
        us.append(u)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs), np.concatenate(us)


def _lid_tile(rng: np.random.Generator, s: int, metal: bool, colour: np.ndarray) -> np.ndarray:
    """A round lid seen from above: brushed metal with rings, or a coloured plastic cap."""
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32)
    r = np.hypot(xx - s / 2, yy - s / 2) / (s / 2)
    if metal:
        base = rng.uniform(0.55, 0.85)
        shade = base + 0.08 * np.sin(r * rng.uniform(20, 40)) + 0.05 * rng.standard_normal((s, s)) * 0.3
        shade = np.where((r > 0.82) & (r < 0.9), base * 0.6, shade)
        tile = np.clip(shade, 0, 1)[..., None] * np.array([1.0, 0.98, 0.95])
    else:
        tile = np.broadcast_to(colour, (s, s, 3)) * (0.9 + 0.1 * np.cos(r * 9))[..., None]
    return (np.clip(tile, 0, 1) * 255).astype(np.uint8)


def _build_can(rng: np.random.Generator, res: LabelResources, tex_px: int, jar: bool = False) -> PackageMesh:
    if jar:
        r, h = rng.uniform(0.035, 0.06), rng.uniform(0.06, 0.12)
    else:
        r, h = rng.uniform(0.026, 0.05), rng.uniform(0.05, 0.16)
    n = 40
    ppm = tex_px / max(2 * np.pi * r, h + 2 * r)
    SW, SH, L = max(16, int(2 * np.pi * r * ppm)), max(8, int(h * ppm)), max(8, int(2 * r * ppm))
    tw, th = SW, SH + L
    pal = palette(rng)
    atlas = np.zeros((th, tw, 3), np.uint8)
    atlas[:SH] = label_texture(rng, SW, SH, res, "wrap", pal)
    metal = not jar or rng.random() < 0.3
    cap_col = pal[int(rng.integers(len(pal)))]
    atlas[SH:SH + L, :L] = _lid_tile(rng, L, metal, cap_col)
    if 2 * L <= tw:
        atlas[SH:SH + L, L:2 * L] = _lid_tile(rng, L, True, cap_col)
    bottom_x = L if 2 * L <= tw else 0
    # profile: a slight bevel at both rims; jars get a lid band of the cap colour
    bev = min(0.004, r * 0.1)
    lid_h = h * (rng.uniform(0.12, 0.2) if jar else 0.0)
    prof = np.array([(r - bev, 0.0), (r, bev), (r, h - bev), (r - bev, h)])
    v_side = np.array([0.0, 0.02, 0.98, 1.0]) * (SH / th) + (L / th)
    side = _lathe(prof, v_side, n)
    topc = ((0.5 * L) / tw, (L - 0.5 * L) / th)
    top = _disc(r - bev, h, n, True, topc, (0.45 * L / tw, 0.45 * L / th))
    botc = ((bottom_x + 0.5 * L) / tw, (0.5 * L) / th)
    bot = _disc(r - bev, 0.0, n, False, botc, (0.45 * L / tw, 0.45 * L / th))
    verts, faces, uvs = _merge([side, top, bot])
    if jar:  # recolour the top band of the label as the lid (simple: paint it in the atlas)
        band = int(SH * lid_h / h)
        atlas[:band] = (np.clip(cap_col * (0.85 + 0.15 * np.linspace(0, 1, band)[:, None, None]), 0, 1) * 255).astype(np.uint8)
    return PackageMesh("jar" if jar else "can", _centre(verts), faces, uvs, atlas, shiny=bool(metal and rng.random() < 0.6),
                       name="jar" if jar else "can")


def _strip(prof: np.ndarray, radius: float, tex_px: int):
    """A lathe profile's texture strip: (arc length at each profile point, the total, atlas width, height, row),
    the atlas ``2π · radius`` wide and as long as the profile at ``tex_px`` over the larger; ``row(s)`` is the atlas
    row of arc length ``s`` (rows from the top of the image = the end of the profile, v = 1)."""
    seg = np.r_[0, np.cumsum(np.linalg.norm(np.diff(prof, axis=0), axis=1))]
    total = float(seg[-1])
    ppm = tex_px / max(2 * np.pi * radius, total)
    tw, th = max(16, int(2 * np.pi * radius * ppm)), max(16, int(total * ppm))
    return seg, total, tw, th, lambda s: int(round((1 - s / total) * (th - 1)))


def _build_bottle(rng: np.random.Generator, res: LabelResources, tex_px: int) -> PackageMesh:
    rb = rng.uniform(0.025, 0.045)
    hb = rng.uniform(0.08, 0.18)
    hs = rng.uniform(0.02, 0.05)
    rn = rng.uniform(0.010, 0.016)
    hn = rng.uniform(0.01, 0.03)
    rc = rn + rng.uniform(0.001, 0.004)
    hc = rng.uniform(0.012, 0.025)
    sq = np.linspace(0, 1, 7)[1:]
    shoulder = [(rn + (rb - rn) * math.cos(t * math.pi / 2), hb + hs * t) for t in sq]
    top = hb + hs + hn + hc
    prof = ([(0.0, 0.0), (rb * 0.92, 0.0), (rb, 0.006), (rb, hb)] + shoulder
            + [(rn, hb + hs + hn), (rc, hb + hs + hn), (rc, top), (rc * 0.9, top + 0.002), (0.0, top + 0.002)])
    prof = np.asarray(prof, float)
    seg, total, TW, TH, row = _strip(prof, rb, tex_px)
    pal = palette(rng)
    plastic = pal[int(rng.integers(len(pal)))] if rng.random() < 0.7 else np.array([0.9, 0.92, 0.95])
    cap = pal[int(rng.integers(len(pal)))]
    atlas = np.empty((TH, TW, 3), np.uint8)
    atlas[:] = _rgb(plastic)
    cap_s = seg[len(prof) - 4]
    atlas[:row(cap_s) + 1] = _rgb(cap)
    lab_lo, lab_hi = seg[2] + rng.uniform(0.1, 0.3) * (hb - 0.006), seg[3] - rng.uniform(0.0, 0.15) * (hb - 0.006)
    r0, r1 = row(lab_hi), row(lab_lo)
    if r1 - r0 > 8:
        atlas[r0:r1] = label_texture(rng, TW, r1 - r0, res, "wrap", pal)
    vert, faces, uv = _lathe(prof, seg / total, 40)
    return PackageMesh("bottle", _centre(vert), faces, uv, atlas, shiny=bool(rng.random() < 0.3), name="bottle")


def _build_pouch(rng: np.random.Generator, res: LabelResources, tex_px: int) -> PackageMesh:
    w, h = rng.uniform(0.10, 0.20), rng.uniform(0.12, 0.25)
    t = rng.uniform(0.008, 0.025)
    seal = rng.uniform(0.05, 0.1)
    nx, nz = 14, 18
    xs, zs = np.linspace(-w / 2, w / 2, nx), np.linspace(-h / 2, h / 2, nz)
    X, Z = np.meshgrid(xs, zs)
    ex = np.clip(1 - np.abs(2 * X / w) ** 3, 0, 1)
    ez = np.clip(1 - (np.abs(2 * Z / h) / (1 - seal)) ** 4, 0, 1)
    T = t * ex * ez
    ppm = tex_px / max(2 * w, h)
    PW, PH = max(8, int(w * ppm)), max(8, int(h * ppm))
    pal = palette(rng)
    brand = _brand(rng)
    atlas = np.concatenate([label_texture(rng, PW, PH, res, "front", pal, brand),
                            label_texture(rng, PW, PH, res, "back", pal, brand)], axis=1)
    U = (X / w + 0.5)
    V = (Z / h + 0.5)
    idx = np.arange(nx * nz).reshape(nz, nx)
    parts = []
    for side in (-1, 1):  # front (−y, left half of the atlas), back (+y, right half, mirrored)
        verts = np.stack([X, side * T, Z], -1).reshape(-1, 3)
        uu = (U * 0.5) if side < 0 else (0.5 + (1 - U) * 0.5)
        uv = np.stack([uu, V], -1).reshape(-1, 2)
        f = []
        for i in range(nz - 1):
            for j in range(nx - 1):
                a, b, c, d = idx[i, j], idx[i, j + 1], idx[i + 1, j + 1], idx[i + 1, j]
                f += [(a, b, c), (a, c, d)] if side < 0 else [(a, c, b), (a, d, c)]
        fa = np.asarray(f, np.int64)
        parts.append((verts, fa, uv[fa]))
    verts, faces, uvs = _merge(parts)
    # give the flat seams a little thickness so the hull is not degenerate
    verts[:, 1] += np.where(verts[:, 1] >= 0, 0.0005, -0.0005)
    return PackageMesh("pouch", _centre(verts), faces, uvs, atlas, shiny=bool(rng.random() < 0.25), name="pouch")


def _build_open(rng: np.random.Generator, res: LabelResources, tex_px: int, bowl: bool) -> PackageMesh:
    """An open container: a cup or tub (straight or slightly flared wall) or a bowl (wide, shallow, flared),
    with a wall of thickness and a bevelled rim. The outside is the glaze colour or a printed wrap; the
    inside is the glaze or white, as real mugs, bowls and food tubs are, darkening towards the floor."""
    if bowl:
        rt = rng.uniform(0.06, 0.11)
        rb, h = rt * rng.uniform(0.45, 0.7), rt * rng.uniform(0.45, 0.8)
    else:
        rb = rng.uniform(0.03, 0.05)
        rt, h = rb * rng.uniform(1.0, 1.25), rng.uniform(0.07, 0.13)
    t = rng.uniform(0.003, 0.007)  # wall
    floor = t * rng.uniform(1.0, 2.0)
    lip = t / 2
    # profile bottom → outside → rim → inside → inner floor: each face of the lathe then faces outwards
    prof = np.array([(0.0, 0.0), (rb * 0.95, 0.0), (rb, 0.003), (rt, h - lip), (rt - lip, h), (rt - t + lip * 0.2, h - lip),
                     (rb - t, floor + lip), (rb - t - lip, floor), (0.0, floor)], float)
    seg, total, TW, TH, row = _strip(prof, rt, tex_px)
    pal = palette(rng)
    glaze = pal[int(rng.integers(len(pal)))] if rng.random() < 0.75 else np.array([0.93, 0.93, 0.9])
    inside = glaze if rng.random() < 0.6 else np.array([0.95, 0.95, 0.93])
    atlas = np.empty((TH, TW, 3), np.uint8)
    atlas[:] = _rgb(inside)
    # the inside in its own shade (baked ambient occlusion: the renderer lights an inside wall as brightly as an
    # outside one, a real cup's inside is darker towards its floor, a deep cup's more than a bowl's)
    dark = rng.uniform(0.55, 0.85) if bowl else rng.uniform(0.3, 0.7)
    for r in range(row(seg[4]) + 1):
        s_r = (1 - r / max(TH - 1, 1)) * total  # arc length at this row
        depth = min(max((s_r - seg[4]) / max(seg[7] - seg[4], 1e-9), 0.0), 1.0) ** 0.7
        atlas[r] = (atlas[r].astype(np.float32) * (1.0 - (1.0 - dark) * depth)).astype(np.uint8)
    atlas[row(seg[4]):] = _rgb(glaze)  # the outside and the rim's outer half
    r0, r1 = row(seg[3] - rng.uniform(0.05, 0.25) * (seg[3] - seg[2])), row(seg[2] + rng.uniform(0.0, 0.2) * (seg[3] - seg[2]))
    if rng.random() < 0.5 and r1 - r0 > 8:  # a printed wrap (a food tub, a souvenir mug)
        atlas[r0:r1] = label_texture(rng, TW, r1 - r0, res, "wrap", pal)
    vert, faces, uv = _lathe(prof, seg / total, 40)
    kind = "bowl" if bowl else "cup"
    return PackageMesh(kind, _centre(vert), faces, uv, atlas, shiny=bool(rng.random() < 0.2), name=kind)


def make_package(rng: np.random.Generator, kind: Optional[str] = None, res: Optional[LabelResources] = None,
                 tex_px: int = 768, kind_weights: Optional[dict[str, float]] = None) -> PackageMesh:
    """One package of ``kind`` (drawn from ``kind_weights`` when None), deterministic from ``rng``."""
    res = res if res is not None else LabelResources.default()
    if kind is None:
        weights = kind_weights or DEFAULT_KIND_WEIGHTS
        names = list(weights)
        p = np.array([weights[k] for k in names], float)
        kind = names[int(rng.choice(len(names), p=p / p.sum()))]
    if kind == "box":
        return _build_box(rng, res, tex_px)
    if kind in ("can", "jar"):
        return _build_can(rng, res, tex_px, jar=kind == "jar")
    if kind == "bottle":
        return _build_bottle(rng, res, tex_px)
    if kind == "pouch":
        return _build_pouch(rng, res, tex_px)
    if kind in OPEN_KINDS:
        return _build_open(rng, res, tex_px, bowl=kind == "bowl")
    raise ValueError(f"unknown package kind {kind!r}; choose from {KINDS}")


def edge_density(img: np.ndarray, threshold: float = 60.0) -> float:
    """Fraction of pixels of uint8 H×W×3 ``img`` on a strong colour edge (Sobel magnitude of any channel
    above ``threshold``; a flat colour gives 0)."""
    f = img.astype(np.float32)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt(gx * gx + gy * gy).max(axis=2) / 4.0
    return float((mag > threshold).mean())
