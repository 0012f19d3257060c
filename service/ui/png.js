// A small PNG decoder that keeps 16-bit samples: the browser's own decoder (img, canvas) turns a
// uint16 label image into 8 bits and so loses the ids. Non-interlaced PNGs of any colour type and
// bit depth; inflating uses the browser's DecompressionStream.
"use strict";

(function (global) {
  const SIGNATURE = [137, 80, 78, 71, 13, 10, 26, 10];
  const CHANNELS = { 0: 1, 2: 3, 3: 1, 4: 2, 6: 4 };

  async function inflate(bytes) {
    const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("deflate"));
    return new Uint8Array(await new Response(stream).arrayBuffer());
  }

  function paeth(a, b, c) {
    const p = a + b - c, pa = Math.abs(p - a), pb = Math.abs(p - b), pc = Math.abs(p - c);
    return pa <= pb && pa <= pc ? a : pb <= pc ? b : c;
  }

  // Returns {width, height, channels, bitDepth, colorType, data}: data holds width × height × channels
  // samples (Uint16Array for 16-bit images, else Uint8Array; palette images give palette indices).
  async function decodePNG(buffer) {
    const b = new Uint8Array(buffer);
    if (b.length < 8 || SIGNATURE.some((v, i) => b[i] !== v)) throw new Error("not a PNG file");
    const dv = new DataView(b.buffer, b.byteOffset, b.byteLength);
    let pos = 8, ihdr = null;
    const idat = [];
    while (pos + 8 <= b.length) {
      const len = dv.getUint32(pos);
      const type = String.fromCharCode(b[pos + 4], b[pos + 5], b[pos + 6], b[pos + 7]);
      const body = b.subarray(pos + 8, pos + 8 + len);
      pos += 12 + len;
      if (type === "IHDR") {
        ihdr = { width: dv.getUint32(16), height: dv.getUint32(20), bitDepth: b[24], colorType: b[25],
                 interlace: b[28] };
      } else if (type === "IDAT") {
        idat.push(body);
      } else if (type === "IEND") {
        break;
      }
    }
    if (!ihdr) throw new Error("PNG without a header");
    if (ihdr.interlace) throw new Error("interlaced PNGs are not previewed");
    const channels = CHANNELS[ihdr.colorType];
    if (!channels) throw new Error("unknown PNG colour type " + ihdr.colorType);
    const { width, height, bitDepth } = ihdr;
    let total = 0;
    for (const c of idat) total += c.length;
    const packed = new Uint8Array(total);
    let off = 0;
    for (const c of idat) { packed.set(c, off); off += c.length; }
    const raw = await inflate(packed);

    const bitsPerPixel = channels * bitDepth;
    const stride = Math.ceil((width * bitsPerPixel) / 8);
    const bpp = Math.max(1, bitsPerPixel >> 3);
    if (raw.length < height * (stride + 1)) throw new Error("truncated PNG data");
    const rows = new Uint8Array(height * stride);
    for (let y = 0; y < height; y++) {
      const filter = raw[y * (stride + 1)];
      const src = y * (stride + 1) + 1, dst = y * stride, prev = dst - stride;
      for (let x = 0; x < stride; x++) {
        const a = x >= bpp ? rows[dst + x - bpp] : 0;
        const up = y > 0 ? rows[prev + x] : 0;
        const c = x >= bpp && y > 0 ? rows[prev + x - bpp] : 0;
        let v = raw[src + x];
        if (filter === 1) v += a;
        else if (filter === 2) v += up;
        else if (filter === 3) v += (a + up) >> 1;
        else if (filter === 4) v += paeth(a, up, c);
        else if (filter !== 0) throw new Error("bad PNG filter " + filter);
        rows[dst + x] = v & 255;
      }
    }

    const n = width * height * channels;
    let data;
    if (bitDepth === 16) {
      data = new Uint16Array(n);
      for (let y = 0, i = 0; y < height; y++) {
        for (let x = 0; x < width * channels; x++, i++) {
          const p = y * stride + 2 * x;
          data[i] = (rows[p] << 8) | rows[p + 1];
        }
      }
    } else if (bitDepth === 8) {
      data = rows;
    } else {
      data = new Uint8Array(n);
      const mask = (1 << bitDepth) - 1;
      for (let y = 0, i = 0; y < height; y++) {
        for (let x = 0; x < width * channels; x++, i++) {
          const bit = x * bitDepth;
          data[i] = (rows[y * stride + (bit >> 3)] >> (8 - bitDepth - (bit & 7))) & mask;
        }
      }
    }
    return { width, height, channels, bitDepth, colorType: ihdr.colorType, data };
  }

  global.decodePNG = decodePNG;
})(window);
