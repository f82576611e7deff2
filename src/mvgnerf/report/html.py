"""One self-contained HTML report: the table, the figures and a 3-D mesh viewer.

Nothing is fetched when the page opens: figures are inline PNG data URIs and the
meshes are inline base64 arrays drawn by a small WebGL viewer (drag to orbit, wheel
to zoom, a menu to switch mesh). Meshes are simplified by vertex clustering to at most
``max_faces`` faces each so the page stays a few MB.

The viewer reports its state for people and for tests: ``body[data-viewer]`` is
``ready`` after the first frame (``no-webgl`` or ``error`` otherwise) and
``body[data-drawn-pixels]`` counts the pixels of that frame that are not background.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import numpy as np
import trimesh

from mvgnerf.data.atomic import atomic_write_text
from mvgnerf.report import tables


def cluster_vertices(vertices: np.ndarray, faces: np.ndarray, cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex clustering on a ``cells``-per-side grid over the bounding box: vertices
    in one cell merge into their mean, faces that collapse are dropped.

    Returns ``(vertices [V', 3], faces [F', 3], inverse [V])``, ``inverse`` mapping old
    vertex ids to new ones.
    """
    lo, hi = vertices.min(0), vertices.max(0)
    size = max(float((hi - lo).max()), 1e-12)
    key = np.floor((vertices - lo) / size * cells).clip(0, cells - 1).astype(np.int64)
    flat = (key[:, 0] * cells + key[:, 1]) * cells + key[:, 2]
    _, inverse = np.unique(flat, return_inverse=True)
    count = np.bincount(inverse)
    merged = np.stack([np.bincount(inverse, weights=vertices[:, k]) for k in range(3)], axis=1) / count[:, None]
    f = inverse[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    return merged, f[keep], inverse


def simplify(mesh: trimesh.Trimesh, max_faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(vertices, faces, colors uint8 [V, 3] or None)`` with at most ``max_faces`` faces."""
    v0, f0 = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
    v, f = v0, f0
    c0 = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.float64) if mesh.visual.kind == "vertex" else None
    colors = c0
    cells = 512
    while len(f) > max_faces and cells >= 8:
        v, f, inv = cluster_vertices(v0, f0, cells)  # always from the original mesh
        if c0 is not None:
            cnt = np.bincount(inv)
            colors = np.stack([np.bincount(inv, weights=c0[:, k]) for k in range(3)], axis=1) / cnt[:, None]
        cells = int(cells * 0.75)
    if colors is not None:
        colors = np.clip(np.round(colors), 0, 255).astype(np.uint8)
    return v, f, colors


def _b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")


def mesh_payload(name: str, mesh: trimesh.Trimesh, max_faces: int) -> dict:
    v, f, c = simplify(mesh, max_faces)
    tm = trimesh.Trimesh(v, f, process=False)
    n = np.asarray(tm.vertex_normals, dtype=np.float32) if len(f) else np.zeros_like(v, dtype=np.float32)
    out = {
        "name": name,
        "positions": _b64(v.astype(np.float32)),
        "normals": _b64(n),
        "indices": _b64(f.astype(np.uint32)),
        "num_vertices": int(len(v)),
        "num_faces": int(len(f)),
        "original_faces": int(len(mesh.faces)),
    }
    if c is not None:
        out["colors"] = _b64(c)
    return out


def png_data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode("ascii")


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px auto;max-width:1200px;color:#222;padding:0 16px}
h1{font-size:1.6em}h2{margin-top:1.6em;border-bottom:1px solid #ddd;padding-bottom:4px}
table{border-collapse:collapse;font-variant-numeric:tabular-nums}th,td{border:1px solid #ccc;padding:4px 8px;text-align:right}
th:first-child,td:first-child{text-align:left}thead th{background:#f3f3f3}
img{max-width:100%;image-rendering:auto}figure{margin:12px 0}figcaption{color:#555;font-size:.9em}
.ok{color:#176d17}.fail{color:#a31515}.note{color:#555;font-size:.92em}
#viewer-box{display:flex;gap:12px;align-items:flex-start;flex-wrap:wrap}
canvas{border:1px solid #ccc;background:#fff;cursor:grab;touch-action:none}
code{background:#f4f4f4;padding:1px 4px;border-radius:3px}
"""

_VIEWER_JS = r"""
(function(){
  const body = document.body;
  const status = document.getElementById('viewer-status');
  const canvas = document.getElementById('viewer');
  const menu = document.getElementById('viewer-mesh');
  const meshes = JSON.parse(document.getElementById('mesh-data').textContent);
  function fail(state, text){ body.dataset.viewer = state; status.textContent = text; }
  if (!meshes.length) { fail('empty', 'No mesh to show.'); return; }
  let gl = null;
  try { gl = canvas.getContext('webgl', {preserveDrawingBuffer: true, antialias: true}); } catch (e) {}
  if (!gl) { fail('no-webgl', 'This browser offers no WebGL: the meshes are shown in the figure above.'); return; }
  try {
    const uint = gl.getExtension('OES_element_index_uint');
    function decode(b64, Type){ const s = atob(b64); const u = new Uint8Array(s.length);
      for (let i = 0; i < s.length; i++) u[i] = s.charCodeAt(i); return new Type(u.buffer); }
    function shader(type, src){ const s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s)); return s; }
    const prog = gl.createProgram();
    gl.attachShader(prog, shader(gl.VERTEX_SHADER,
      'attribute vec3 p; attribute vec3 n; attribute vec3 c; uniform mat4 mv; uniform mat4 pr;' +
      'varying vec3 vn; varying vec3 vc; void main(){ vn = mat3(mv) * n; vc = c; gl_Position = pr * mv * vec4(p, 1.0); }'));
    gl.attachShader(prog, shader(gl.FRAGMENT_SHADER,
      'precision mediump float; varying vec3 vn; varying vec3 vc; void main(){' +
      ' vec3 l = normalize(vec3(0.3, 0.5, 1.0)); float d = abs(dot(normalize(vn), l));' +
      ' gl_FragColor = vec4(vc * (0.25 + 0.75 * d), 1.0); }'));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
    gl.useProgram(prog);
    const loc = {p: gl.getAttribLocation(prog, 'p'), n: gl.getAttribLocation(prog, 'n'), c: gl.getAttribLocation(prog, 'c'),
                 mv: gl.getUniformLocation(prog, 'mv'), pr: gl.getUniformLocation(prog, 'pr')};
    let lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    const gpu = meshes.map(function(m){
      const pos = decode(m.positions, Float32Array), nor = decode(m.normals, Float32Array);
      let idx = decode(m.indices, Uint32Array);
      for (let i = 0; i < pos.length; i++) { const k = i % 3; lo[k] = Math.min(lo[k], pos[i]); hi[k] = Math.max(hi[k], pos[i]); }
      const col = new Float32Array(pos.length);
      if (m.colors) { const c8 = decode(m.colors, Uint8Array); for (let i = 0; i < c8.length; i++) col[i] = c8[i] / 255; }
      else col.fill(0.8);
      if (!uint && pos.length / 3 > 65535) throw new Error('mesh too large without OES_element_index_uint');
      if (!uint) idx = new Uint16Array(idx);
      function buf(target, data){ const b = gl.createBuffer(); gl.bindBuffer(target, b); gl.bufferData(target, data, gl.STATIC_DRAW); return b; }
      return {p: buf(gl.ARRAY_BUFFER, pos), n: buf(gl.ARRAY_BUFFER, nor), c: buf(gl.ARRAY_BUFFER, col),
              i: buf(gl.ELEMENT_ARRAY_BUFFER, idx), count: idx.length, type: uint ? gl.UNSIGNED_INT : gl.UNSIGNED_SHORT};
    });
    meshes.forEach(function(m, k){ const o = document.createElement('option'); o.value = k;
      o.textContent = m.name + ' (' + m.num_faces + ' faces)'; menu.appendChild(o); });
    const start = JSON.parse(document.getElementById('viewer-start').textContent);
    let centre, dist, base;
    if (start) { centre = start.pivot; dist = start.distance; base = new Float32Array(start.gl_from_world); }
    else {  // no camera given: look at the box centre from +z
      centre = [0, 1, 2].map(function(k){ return (lo[k] + hi[k]) / 2; });
      dist = 1.3 * Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) || 1;
      base = new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]);
    }
    let yaw = 0, pitch = 0, current = 0;
    function mul(a, b){ const r = new Float32Array(16); for (let i = 0; i < 4; i++) for (let j = 0; j < 4; j++) {
      let s = 0; for (let k = 0; k < 4; k++) s += a[k * 4 + j] * b[i * 4 + k]; r[i * 4 + j] = s; } return r; }
    function draw(){
      const w = canvas.width, h = canvas.height;
      gl.viewport(0, 0, w, h); gl.clearColor(1, 1, 1, 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.enable(gl.DEPTH_TEST);
      const f = 1 / Math.tan(0.5 * 0.8), near = dist / 100, far = dist * 10;
      const pr = new Float32Array([f * h / w, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1, 0, 0, 2 * far * near / (near - far), 0]);
      const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
      // the start camera's rotation (OpenCV axes flipped to GL's), then the user's orbit
      const ry = new Float32Array([cy, 0, -sy, 0, 0, 1, 0, 0, sy, 0, cy, 0, 0, 0, 0, 1]);
      const rx = new Float32Array([1, 0, 0, 0, 0, cp, sp, 0, 0, -sp, cp, 0, 0, 0, 0, 1]);
      const tr = new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, -centre[0], -centre[1], -centre[2], 1]);
      const back = new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, -dist, 1]);
      const mv = mul(back, mul(rx, mul(ry, mul(base, tr))));
      gl.uniformMatrix4fv(loc.mv, false, mv); gl.uniformMatrix4fv(loc.pr, false, pr);
      const g = gpu[current];
      [['p', g.p], ['n', g.n], ['c', g.c]].forEach(function(a){ gl.bindBuffer(gl.ARRAY_BUFFER, a[1]);
        gl.enableVertexAttribArray(loc[a[0]]); gl.vertexAttribPointer(loc[a[0]], 3, gl.FLOAT, false, 0, 0); });
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, g.i);
      gl.drawElements(gl.TRIANGLES, g.count, g.type, 0);
    }
    function countDrawn(){
      const w = canvas.width, h = canvas.height, px = new Uint8Array(w * h * 4);
      gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
      let n = 0; for (let i = 0; i < px.length; i += 4) if (px[i] < 250 || px[i + 1] < 250 || px[i + 2] < 250) n++;
      return n;
    }
    let dragging = false, lx = 0, ly = 0;
    canvas.addEventListener('pointerdown', function(e){ dragging = true; lx = e.clientX; ly = e.clientY; canvas.setPointerCapture(e.pointerId); });
    canvas.addEventListener('pointerup', function(){ dragging = false; });
    canvas.addEventListener('pointermove', function(e){ if (!dragging) return;
      yaw += (e.clientX - lx) * 0.01; pitch = Math.max(-1.5, Math.min(1.5, pitch + (e.clientY - ly) * 0.01));
      lx = e.clientX; ly = e.clientY; draw(); });
    canvas.addEventListener('wheel', function(e){ e.preventDefault(); dist *= Math.exp(e.deltaY * 0.001); draw(); }, {passive: false});
    menu.addEventListener('change', function(){ current = +menu.value; draw(); body.dataset.drawnPixels = countDrawn(); });
    draw();
    body.dataset.drawnPixels = countDrawn();
    body.dataset.viewer = 'ready';
    status.textContent = 'Drag to orbit, scroll to zoom.';
  } catch (e) { fail('error', 'The 3-D viewer failed: ' + e.message); }
})();
"""


def viewer_start(view) -> dict | None:
    """The viewer's first camera: ``view``'s rotation, orbiting the point of its optical
    axis nearest to ``target`` (the scene centre)."""
    if view is None:
        return None
    cam_from_world, target = view
    R = np.asarray(cam_from_world, dtype=np.float64)[:3, :3]
    t = np.asarray(cam_from_world, dtype=np.float64)[:3, 3]
    centre = -R.T @ t
    axis = R[2]
    dist = float(np.dot(np.asarray(target) - centre, axis))
    if not dist > 0:
        return None
    pivot = centre + axis * dist
    gl = np.eye(4)
    gl[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ R  # OpenCV camera axes -> GL's (y up, looking down -z)
    return {"pivot": pivot.tolist(), "distance": dist, "gl_from_world": gl.T.ravel().tolist()}  # column-major


def _claim_html(claim: dict | None) -> str:
    if not claim:
        return "<p class='note'>No ground-truth geometry in this workspace: the geometric claim is not checked.</p>"
    items = []
    for c in claim.get("checks", []):
        cls = "ok" if c["holds"] else "fail"
        items.append(f"<li class='{cls}'>{'holds' if c['holds'] else 'does not hold'}: {html.escape(c['text'])}</li>")
    return "<ul>" + "".join(items) + "</ul>"


def _figures_html(figures: list[tuple[str, Path, str]]) -> str:
    return "".join(
        f"<figure><h3>{html.escape(title)}</h3><img alt='{html.escape(title)}' src='{png_data_uri(png)}'>"
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        for title, png, caption in figures if Path(png).is_file()
    )


def html_table(head: list[str], rows: list[list[str]], table_id: str = "") -> str:
    trs = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in rows)
    ident = f" id='{table_id}'" if table_id else ""
    return (f"<table{ident}><thead><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head)
            + f"</tr></thead><tbody>{trs}</tbody></table>")


def write_page(
    path: Path,
    title: str,
    subtitle: str,
    body: str,
    meshes: list[tuple[str, trimesh.Trimesh]],
    settings: dict,
    max_faces: int = 30000,
    view: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """One self-contained page: ``body`` (HTML), then the mesh viewer and the settings;
    written atomically. ``view`` is ``(cam_from_world [3, 4], target [3])``, the viewer's first camera."""
    payload = json.dumps([mesh_payload(name, m, max_faces) for name, m in meshes]).replace("</", "<\\/")
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<meta name="viewport" content="width=device-width, initial-scale=1"><style>{_CSS}</style></head>
<body data-viewer="loading" data-drawn-pixels="0">
<h1>{html.escape(title)}</h1>
<p class="note">{html.escape(subtitle)}</p>
{body}
<h2>Meshes in 3-D</h2>
<div id="viewer-box"><canvas id="viewer" width="720" height="540"></canvas>
<div><label>mesh <select id="viewer-mesh"></select></label><p id="viewer-status" class="note">Loading the viewer...</p></div></div>
<script type="application/json" id="mesh-data">{payload}</script>
<script type="application/json" id="viewer-start">{json.dumps(viewer_start(view))}</script>
<h2>Settings</h2>
<pre>{html.escape(json.dumps(settings, indent=1))}</pre>
<script>{_VIEWER_JS}</script>
</body></html>
"""
    atomic_write_text(path, page)


def _classes_html(results: dict) -> str:
    if not tables.class_names(results):
        return ""
    return f"""<h2>By object class</h2>
{html_table(tables.class_header(results), tables.class_rows(results), "classes")}
<p class="note">Precision / recall at the F-score's tau per object class of the scene's tags (* best recall of the
column): recall over the ground-truth points on objects of the class, precision over the mesh samples whose nearest
ground-truth point lies on one.</p>""" + _error_shares_html(results)


def _error_shares_html(results: dict) -> str:
    rows = tables.error_share_rows(results)
    if not rows:
        return ""
    return f"""
{html_table(tables.error_share_header(results), rows, "error-shares")}
<p class="note">Where the errors are: each class's share of the mesh samples off the ground truth (farther than tau)
and of the ground-truth points missed (no mesh sample within tau).</p>"""


def _plan_html(plan: dict | None) -> str:
    """The time of each stage, as the plan estimated it before and as it took."""
    if not plan:
        return ""
    est = {e["stage"]: e["seconds"] for e in plan.get("estimates", [])}
    act = plan.get("actual_seconds", {})
    fmt = (lambda x: "-" if x is None else f"{x:.0f} s")
    rows = [[s, fmt(est.get(s)), fmt(act.get(s)), f"{act[s] / est[s]:.2f}" if est.get(s) and s in act else "-"]
            for s in dict.fromkeys([*est, *act])]
    return f"""
<h2>Time per stage</h2>
{html_table(["stage", "estimated", "actual", "actual / estimated"], rows, "timings")}
<p class="note">Estimated before the stages ran, from rates measured on this machine (the plan printed at the start).</p>"""


def write_report(
    path: Path,
    results: dict,
    figures: list[tuple[str, Path, str]],
    meshes: list[tuple[str, trimesh.Trimesh]],
    max_faces: int = 30000,
    view: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """The comparison's page (``mvgnerf compare``): Table 1, the claim, ``figures``
    ``(title, png, caption)`` and ``meshes``; see :func:`write_page`."""
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in results.get("notes", []))
    body = f"""<h2>Table 1</h2>
{html_table(tables.header(), tables.rows(results), "results")}
<p class="caption" id="protocol">{html.escape(results.get('protocol', ''))}</p>
<p class="note">* best of the column. CD: the paper's Chamfer distance, its equation: the sum of the two mean squared
nearest-neighbour distances, ground-truth points against mesh vertices (world units squared; results.json keeps their
mean as chamfer_mean); F-score at tau = {html.escape(str(results.get('fscore_tau', '-')))} world units. Image metrics on the
held-out test views; depth MAE (world units) and normal error on their ground-truth surface pixels.</p>
{_classes_html(results)}
<h2>The claim</h2>
{_claim_html(results.get('claim'))}
<ul class="note">{notes}</ul>
<h2>Figures</h2>
{_figures_html(figures)}{_plan_html(results.get("plan"))}"""
    write_page(path, f"mvgnerf comparison: {results.get('title', '')}", results.get("subtitle", ""), body, meshes,
               results.get("settings", {}), max_faces, view)


def write_run_report(
    path: Path,
    summary: dict,
    figures: list[tuple[str, Path, str]],
    meshes: list[tuple[str, trimesh.Trimesh]],
    view: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """The page of ``mvgnerf run``: what was made from the photos, the held-out views'
    scores, the time of each stage, ``figures`` and the mesh. ``summary`` holds
    ``title``, ``subtitle``, ``facts`` [(name, value)], ``views`` [(view, PSNR, SSIM)],
    ``timings`` [(stage, estimated, actual)], ``notes`` and ``settings``."""
    facts = html_table(["", ""], [list(map(str, f)) for f in summary.get("facts", [])], "facts")
    views = html_table(["test view", "PSNR (dB)", "SSIM"], [list(map(str, v)) for v in summary.get("views", [])], "views")
    timing = html_table(["stage", "estimated", "actual"], [list(map(str, t)) for t in summary.get("timings", [])],
                        "timings")
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in summary.get("notes", []))
    body = f"""<h2>Summary</h2>
{facts}
<ul class="note">{notes}</ul>
<h2>Held-out views</h2>
{views}
<h2>Time per stage</h2>
{timing}
<h2>Figures</h2>
{_figures_html(figures)}"""
    write_page(path, f"mvgnerf run: {summary.get('title', '')}", summary.get("subtitle", ""), body, meshes,
               summary.get("settings", {}), view=view)
