// The RICE viewer: sends a frame to POST /v1/refine (multipart, the same request any client makes,
// with the X-API-Key header when a key is given) and draws initial | refined | uncertainty overlays,
// the per-object table and the tree's stats. No framework, no build step, nothing from outside.
"use strict";

(function () {
  const $ = (sel, root = document) => root.querySelector(sel);
  const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));
  const form = $("#form");
  const PARTS = ["rgb", "depth", "initial", "foreground", "meta"];
  const files = {};           // part name → File (chosen, dropped or the demo's)
  let abort = null;           // AbortController of the request in flight
  let view = null;            // what is drawn: {rgb: ImageData, initial, refined, uncertainty, objects, w, h}
  let selected = 0;           // the highlighted object id in the refined labels (0 = none)

  // ------------------------------------------------------------------ files
  function setFile(part, file) {
    files[part] = file;
    const zone = $(`.drop[data-part="${part}"]`);
    zone.classList.toggle("has", !!file);
    zone.removeAttribute("aria-invalid");
    $(".file", zone).textContent = file ? `${file.name} (${fmtBytes(file.size)})` : "none";
    if (part === "meta" && file) readMeta(file);
  }

  function fmtBytes(n) {
    return n < 1024 ? `${n} B` : n < 1 << 20 ? `${(n / 1024).toFixed(1)} KiB` : `${(n / (1 << 20)).toFixed(1)} MiB`;
  }

  async function readMeta(file) {
    try {
      const meta = JSON.parse(await file.text());
      const k = meta.intrinsics || {};
      for (const f of ["fx", "fy", "cx", "cy"]) if (k[f] !== undefined) form.elements[f].value = k[f];
      if (meta.depth_scale !== undefined) form.elements.depth_scale.value = meta.depth_scale;
    } catch (e) {
      showError(`meta.json: not valid JSON (${e.message})`);
    }
  }

  // a file dropped on several-file drop: match rgb / depth / initial / foreground / meta by its name
  function partFor(name) {
    const n = name.toLowerCase();
    if (n.endsWith(".json")) return "meta";
    for (const p of ["rgb", "depth", "initial", "foreground"]) if (n.includes(p)) return p;
    if (n.includes("color") || n.includes("colour")) return "rgb";
    if (n.includes("label") || n.includes("seg") || n.includes("mask")) return "initial";
    return null;
  }

  for (const zone of $$(".drop")) {
    const part = zone.dataset.part;
    const input = $("input", zone);
    input.addEventListener("change", () => { if (input.files.length) setFile(part, input.files[0]); });
    zone.addEventListener("dragover", (e) => { e.preventDefault(); zone.classList.add("over"); });
    zone.addEventListener("dragleave", () => zone.classList.remove("over"));
    zone.addEventListener("drop", (e) => {
      e.preventDefault();
      e.stopPropagation();
      zone.classList.remove("over");
      const dropped = Array.from(e.dataTransfer.files);
      if (dropped.length === 1) setFile(part, dropped[0]);
      else dropMany(dropped);
    });
  }
  // anywhere else on the panel: files are assigned by name
  const panel = $("#panel");
  panel.addEventListener("dragover", (e) => e.preventDefault());
  panel.addEventListener("drop", (e) => { e.preventDefault(); dropMany(Array.from(e.dataTransfer.files)); });

  function dropMany(list) {
    const unknown = [];
    for (const f of list) {
      const p = partFor(f.name);
      if (p) setFile(p, f); else unknown.push(f.name);
    }
    if (unknown.length) showError(`could not tell which part ${unknown.join(", ")} is: drop it on its box`);
  }

  $("#demo").addEventListener("click", async () => {
    hideError();
    try {
      for (const name of ["rgb.png", "depth.png", "initial.png", "meta.json"]) {
        const r = await fetch(`ui/demo/${name}`);
        if (!r.ok) throw await problem(r);
        setFile(name === "meta.json" ? "meta" : name.replace(".png", ""), new File([await r.blob()], name));
      }
      setFile("foreground", null);
      $(`.drop[data-part="foreground"] input`).value = "";
    } catch (e) {
      showError(e);
    }
  });

  // ------------------------------------------------------------------ the request
  function num(name) {
    const el = form.elements[name];
    const v = el.value.trim();
    if (v === "") return undefined;
    const x = Number(v);
    if (!Number.isFinite(x)) {
      el.setAttribute("aria-invalid", "true");
      throw new Error(`${name}: not a number (${v})`);
    }
    el.removeAttribute("aria-invalid");
    return x;
  }

  function params() {
    const p = { outputs: ["labels", "uncertainty"] };
    const intr = {};
    for (const f of ["fx", "fy", "cx", "cy"]) { const v = num(f); if (v !== undefined) intr[f] = v; }
    if (Object.keys(intr).length) p.intrinsics = intr;  // partial intrinsics: the server names what is missing
    const scale = num("depth_scale");
    if (scale !== undefined) p.depth_scale = scale;
    const seed = num("seed");
    if (seed !== undefined) p.seed = seed;
    const tree = {}, budget = {};
    for (const el of form.elements) {
      if (!el.name || el.type === "checkbox") continue;
      const [group, key] = el.name.split(".");
      if (!key) continue;
      if (el.dataset.kind === "bool") {  // a control the server added (service/api/routes/ui.py): "" = default
        if (el.value !== "") (group === "tree" ? tree : budget)[key] = el.value === "true";
        continue;
      }
      const v = num(el.name);
      if (v !== undefined) (group === "tree" ? tree : budget)[key] = v;
    }
    const ops = $$('input[name="op"]').filter((c) => c.checked).map((c) => c.value);
    if (ops.length < 4) tree.ops = ops;  // none checked: the server says ops needs one
    if (!form.elements["tree.use_sgs"].checked) tree.use_sgs = false;
    if (Object.keys(tree).length) p.tree = tree;
    if (Object.keys(budget).length) p.budget = budget;
    return p;
  }

  function headers() {
    const key = form.elements.api_key.value;
    sessionStorage.setItem("rice-api-key", key);
    return key ? { "X-API-Key": key } : {};
  }

  async function problem(r) {
    let body = null;
    try { body = await r.json(); } catch (_) { /* not JSON */ }
    const err = new Error(body && body.detail ? body.detail : `${r.status} ${r.statusText}`);
    err.problem = body || { status: r.status, title: r.statusText };
    return err;
  }

  form.addEventListener("submit", (e) => { e.preventDefault(); refine(); });
  $("#cancel").addEventListener("click", () => abort && abort.abort());

  async function refine() {
    if (abort) return;
    hideError();
    for (const part of ["rgb", "depth", "initial"]) {
      if (!files[part]) {
        $(`.drop[data-part="${part}"]`).setAttribute("aria-invalid", "true");
        return showError(`choose the ${part} file first (or use the demo frame)`);
      }
    }
    let body;
    try {
      body = new FormData();
      for (const part of ["rgb", "depth", "initial", "foreground"]) if (files[part]) body.append(part, files[part]);
      body.append("params", JSON.stringify(params()));
    } catch (e) {
      return showError(e);
    }
    abort = new AbortController();
    setBusy(true);
    const t0 = performance.now();
    const tick = setInterval(() => { $("#busy").textContent = `refining… ${((performance.now() - t0) / 1000).toFixed(1)} s`; }, 100);
    $("#result").dataset.state = "busy";
    try {
      const r = await fetch("v1/refine", { method: "POST", body, headers: headers(), signal: abort.signal });
      if (!r.ok) throw await problem(r);
      const d = await r.json();
      await show(d, (performance.now() - t0) / 1000);
    } catch (e) {
      $("#result").dataset.state = view ? "done" : "empty";
      if (e.name === "AbortError") showError("cancelled");
      else showError(e);
    } finally {
      clearInterval(tick);
      abort = null;
      setBusy(false);
    }
  }

  function setBusy(on) {
    $("#refine").disabled = on;
    $("#cancel").hidden = !on;
    if (!on) $("#busy").textContent = "";
  }

  // ------------------------------------------------------------------ drawing
  function b64bytes(s) {
    const bin = atob(s);
    const out = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
    return out;
  }

  async function rgbImage(file) {
    const bmp = await createImageBitmap(file);
    const c = new OffscreenCanvas(bmp.width, bmp.height);
    const g = c.getContext("2d");
    g.drawImage(bmp, 0, 0);
    return g.getImageData(0, 0, bmp.width, bmp.height);
  }

  // labels as one id per pixel (multi-channel label images: the channels packed into one id)
  function labelArray(png) {
    const n = png.width * png.height;
    if (png.channels === 1) return png.data;
    const out = new Uint32Array(n);
    for (let i = 0; i < n; i++) {
      let v = 0;
      for (let c = 0; c < Math.min(3, png.channels); c++) v = v * 65536 + png.data[i * png.channels + c];
      out[i] = v;
    }
    return out;
  }

  function color(id) {
    // distinct, stable colours: golden-angle hues, two lightness levels
    const h = (id * 137.508) % 360, l = id % 2 ? 55 : 42;
    const s = 0.75, ll = l / 100, a = s * Math.min(ll, 1 - ll);
    const f = (k) => { const t = (k + h / 30) % 12; return 255 * (ll - a * Math.max(-1, Math.min(t - 3, 9 - t, 1))); };
    return [f(0), f(8), f(4)];
  }

  function overlay(rgb, labels, w, h, highlight) {
    const out = new ImageData(w, h);
    const src = rgb.data, dst = out.data;
    const cache = new Map();
    for (let y = 0, i = 0; y < h; y++) {
      for (let x = 0; x < w; x++, i++) {
        const id = labels[i], p = 4 * i;
        const edge = id !== 0 && ((x + 1 < w && labels[i + 1] !== id) || (y + 1 < h && labels[i + w] !== id) ||
                                  (x > 0 && labels[i - 1] !== id) || (y > 0 && labels[i - w] !== id));
        let r = src[p], g = src[p + 1], b = src[p + 2];
        if (id === 0) {
          r *= 0.55; g *= 0.55; b *= 0.55;
        } else {
          let c = cache.get(id);
          if (!c) { c = color(id); cache.set(id, c); }
          const dim = highlight && id !== highlight;
          const a = edge ? 0.95 : dim ? 0.15 : 0.5;
          const keep = dim ? 0.5 : 1;
          r = r * keep * (1 - a) + c[0] * a; g = g * keep * (1 - a) + c[1] * a; b = b * keep * (1 - a) + c[2] * a;
          if (edge && highlight && id === highlight) { r = 255; g = 255; b = 255; }
        }
        dst[p] = r; dst[p + 1] = g; dst[p + 2] = b; dst[p + 3] = 255;
      }
    }
    return out;
  }

  const HEAT = [[0, 0, 4], [87, 16, 110], [188, 55, 84], [249, 142, 9], [252, 255, 164]];  // inferno-like
  function heat(u) {
    const t = Math.max(0, Math.min(1, u)) * (HEAT.length - 1), i = Math.min(HEAT.length - 2, Math.floor(t)), f = t - i;
    return [0, 1, 2].map((c) => HEAT[i][c] * (1 - f) + HEAT[i + 1][c] * f);
  }

  function uncertaintyOverlay(rgb, unc, w, h) {
    const out = new ImageData(w, h);
    const src = rgb.data, dst = out.data;
    for (let i = 0; i < w * h; i++) {
      const p = 4 * i, u = unc[i] / 255;
      const gray = 0.3 * (0.299 * src[p] + 0.587 * src[p + 1] + 0.114 * src[p + 2]);
      const c = heat(u), a = Math.min(1, u * 1.5);
      dst[p] = gray * (1 - a) + c[0] * a; dst[p + 1] = gray * (1 - a) + c[1] * a;
      dst[p + 2] = gray * (1 - a) + c[2] * a; dst[p + 3] = 255;
    }
    return out;
  }

  function paint(id, img) {
    const c = $(id);
    c.width = img.width;
    c.height = img.height;
    c.getContext("2d").putImageData(img, 0, 0);
  }

  function redraw() {
    if (!view) return;
    const { rgb, w, h } = view;
    if (view.initial) paint("#cv-initial", overlay(rgb, view.initial, w, h, 0));
    else paint("#cv-initial", rgb);
    paint("#cv-refined", overlay(rgb, view.refined, w, h, selected));
    if (view.uncertainty) paint("#cv-uncertainty", uncertaintyOverlay(rgb, view.uncertainty, w, h));
  }

  async function show(d, seconds) {
    const rgb = await rgbImage(files.rgb);
    const w = d.width, h = d.height;
    const refinedPng = await decodePNG(b64bytes(d.labels.data).buffer);
    const next = { rgb, w, h, refined: labelArray(refinedPng), objects: d.objects, initial: null, uncertainty: null };
    let initialNote = "";
    try {
      const ini = await decodePNG(await files.initial.arrayBuffer());
      if (ini.width === w && ini.height === h) {
        next.initial = labelArray(ini);
        initialNote = `${new Set(next.initial).size - (next.initial.includes(0) ? 1 : 0)} objects`;
      }
    } catch (e) {
      initialNote = `(no preview: ${e.message})`;
    }
    if (d.uncertainty && d.uncertainty.encoding === "png") {
      next.uncertainty = (await decodePNG(b64bytes(d.uncertainty.data).buffer)).data;
    }
    view = next;
    selected = 0;
    redraw();
    $("#cap-initial").textContent = initialNote;
    $("#cap-refined").textContent = `${d.num_objects} objects · score ${d.score.toFixed(3)}${d.partial ? " · partial" : ""}`;
    $("#cap-uncertainty").textContent = next.uncertainty ? `max ${(arrayMax(next.uncertainty) / 255).toFixed(2)}` : "";
    table(d.objects);
    stats(d, seconds);
    $("#placeholder").hidden = true;
    $("#result").dataset.state = "done";
  }

  function arrayMax(a) {
    let m = 0;
    for (let i = 0; i < a.length; i++) if (a[i] > m) m = a[i];
    return m;
  }

  function table(objects) {
    const tb = $("#objects tbody");
    tb.replaceChildren();
    for (const o of objects) {
      const tr = document.createElement("tr");
      tr.tabIndex = 0;
      tr.dataset.id = o.id;
      const c = color(o.id);
      tr.innerHTML = `<td><span class="swatch" style="background:rgb(${c.map(Math.round).join(",")})"></span>${o.id}</td>` +
        `<td>${o.area}</td><td>${(o.confidence ?? 0).toFixed(2)}</td><td>${escapeHtml(o.op || "")}</td>`;
      tr.addEventListener("mouseenter", () => select(o.id, false));
      tr.addEventListener("focus", () => select(o.id, false));
      tr.addEventListener("click", () => select(o.id, true));
      tr.addEventListener("keydown", (e) => {
        if (e.key === "ArrowDown" || e.key === "ArrowUp") {
          e.preventDefault();
          const to = e.key === "ArrowDown" ? tr.nextElementSibling : tr.previousElementSibling;
          if (to) to.focus();
        }
      });
      tb.appendChild(tr);
    }
    $("#objcount").textContent = `(${objects.length})`;
  }

  $("#objects tbody").addEventListener("mouseleave", () => {
    if (!document.activeElement || !document.activeElement.closest("#objects")) select(0, false);
  });

  function select(id, scroll) {
    if (id === selected) return;
    selected = id;
    for (const tr of $$("#objects tbody tr")) tr.classList.toggle("sel", Number(tr.dataset.id) === id);
    if (scroll && id) { const tr = $(`#objects tbody tr[data-id="${id}"]`); if (tr) tr.scrollIntoView({ block: "nearest" }); }
    if (view) paint("#cv-refined", overlay(view.rgb, view.refined, view.w, view.h, selected));
  }

  function escapeHtml(s) {
    return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
  }

  const COUNTS = new Set(["attempts"]);

  function stats(d, seconds) {
    const rows = [["score", d.score.toFixed(4)], ["objects", d.num_objects], ["partial", d.partial],
                  ["size", `${d.width} × ${d.height}`], ["model", d.model_version], ["request id", d.request_id],
                  ["round trip", `${seconds.toFixed(2)} s`]];
    const st = d.stats || {};
    const tree = Object.entries(st).map(([k, v]) => [k.replace(/_/g, " "), v]);
    // timings are seconds, but for counts such as the pool's "attempts"
    const tm = Object.entries(d.timings || {}).map(([k, v]) => [k.replace(/_/g, " "),
      COUNTS.has(k) ? String(v) : `${(1000 * v).toFixed(1)} ms`]);
    const dl = (title, items) => `<h2>${title}</h2><dl>${items.map(([k, v]) =>
      `<dt>${escapeHtml(k)}</dt><dd>${escapeHtml(v)}</dd>`).join("")}</dl>`;
    let html = dl("Result", rows) + dl("Tree", tree) + dl("Timings", tm);
    if (d.notes && d.notes.length) html += `<h2>Notes</h2><ul>${d.notes.map((n) => `<li>${escapeHtml(n)}</li>`).join("")}</ul>`;
    $("#stats").innerHTML = html;
  }

  // ------------------------------------------------------------------ mouse over the views
  for (const c of $$("#views canvas")) {
    c.addEventListener("mousemove", (e) => {
      if (!view) return;
      const r = c.getBoundingClientRect();
      const x = Math.floor(((e.clientX - r.left) / r.width) * view.w), y = Math.floor(((e.clientY - r.top) / r.height) * view.h);
      if (x < 0 || y < 0 || x >= view.w || y >= view.h) return;
      const i = y * view.w + x, id = view.refined[i];
      const o = view.objects.find((ob) => ob.id === id);
      let text = `x ${x}, y ${y}: ` + (o ? `object ${id}, ${o.area} px, confidence ${o.confidence.toFixed(2)}, ${o.op}` : "background");
      if (o && o.doubts && Object.keys(o.doubts).length) {
        text += " (doubts: " + Object.entries(o.doubts).map(([k, v]) => `${k} ${v.toFixed(2)}`).join(", ") + ")";
      }
      if (view.uncertainty) text += ` · uncertainty ${(view.uncertainty[i] / 255).toFixed(2)}`;
      $("#hover").textContent = text;
    });
    c.addEventListener("click", (e) => {
      if (!view) return;
      const r = c.getBoundingClientRect();
      const x = Math.floor(((e.clientX - r.left) / r.width) * view.w), y = Math.floor(((e.clientY - r.top) / r.height) * view.h);
      const id = view.refined[y * view.w + x] || 0;
      select(id === selected ? 0 : id, true);
    });
    c.addEventListener("dblclick", () => focusView(c.closest("figure").dataset.view));
  }

  function focusView(n) {
    const v = $("#views");
    v.dataset.focus = v.dataset.focus === String(n) ? "0" : String(n);
  }

  // ------------------------------------------------------------------ keyboard
  document.addEventListener("keydown", (e) => {
    if ((e.ctrlKey || e.metaKey) && e.key === "Enter") { e.preventDefault(); refine(); return; }
    if (e.key === "Escape") {
      if (abort) abort.abort(); else select(0, false);
      return;
    }
    const typing = e.target.closest("input, textarea, select");
    if (typing || e.ctrlKey || e.metaKey || e.altKey) return;
    if (["0", "1", "2", "3"].includes(e.key)) $("#views").dataset.focus = e.key;
  });

  // ------------------------------------------------------------------ errors and the server
  function showError(e) {
    const box = $("#error");
    let text;
    if (typeof e === "string") text = e;
    else if (e.problem) {
      const p = e.problem;
      text = `${p.status || ""} ${p.title || "Error"}: ${p.detail || e.message}`;
      if (p.retry_after_s) text += ` (retry after ${p.retry_after_s} s)`;
      if (p.field) {
        const part = p.field.split(".")[0];
        const zone = $(`.drop[data-part="${part}"]`);
        if (zone) zone.setAttribute("aria-invalid", "true");
      }
      box.dataset.status = p.status || "";
      box.dataset.field = p.field || "";
    } else text = e.message || String(e);
    box.textContent = text;
    box.hidden = false;
  }

  function hideError() {
    const box = $("#error");
    box.hidden = true;
    box.textContent = "";
    delete box.dataset.status;
    delete box.dataset.field;
    for (const z of $$('.drop[aria-invalid]')) z.removeAttribute("aria-invalid");
  }

  async function models() {
    const el = $("#server");
    try {
      const r = await fetch("v1/models", { headers: headers() });
      if (r.status === 401) { el.textContent = "this server needs an API key"; return; }
      if (!r.ok) throw await problem(r);
      const m = await r.json();
      const dev = (m.devices || []).map((x) => x.device).join(", ");
      const lim = m.limits || {};
      el.textContent = `model ${m.model_version} on ${dev || "no device"}; limits: ${lim.max_nodes} nodes, ` +
        `${lim.max_edges} edges` + (lim.max_deadline_ms ? `, ${lim.max_deadline_ms} ms` : "");
      const dft = m.defaults || {};
      for (const el2 of form.elements) {
        if (!el2.name || el2.type === "checkbox") continue;
        const key = el2.name.split(".").pop();
        if (dft[key] !== undefined && dft[key] !== null && typeof dft[key] !== "object") el2.placeholder = dft[key];
      }
    } catch (e) {
      el.textContent = `server: ${e.message}`;
    }
  }

  form.elements.api_key.value = sessionStorage.getItem("rice-api-key") || "";
  form.elements.api_key.addEventListener("change", models);
  models();
})();
