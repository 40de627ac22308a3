// The optics picture, to scale in {C}: the plane of sharp focus, its wedge and hinge, the
// lens and the sensor, the capture volume to drag over its coverage heat map.

import { $, SVG_NS, state, api, say, fmt } from './api.js';

// A view draws {C} on the plane of two of its coordinates: z across (light left to right) and
// `v` (1: y, down; 0: x) up the page.
export const VIEWS = [
  { id: 'view-yz', v: 1, name: 'y' },
  { id: 'view-xz', v: 0, name: 'x' },
];

export function el(name, attrs, parent) {
  const e = document.createElementNS(SVG_NS, name);
  for (const [k, val] of Object.entries(attrs)) e.setAttribute(k, val);
  if (parent) parent.appendChild(e);
  return e;
}

// The world window of a view: [z0, z1] across, [v0, v1] down, at one scale both ways.
export function windowOf(svg, v, mode) {
  const [w, h] = svg.getAttribute('viewBox').split(' ').slice(2).map(Number);
  const c = state.volume.center;
  const s = state.volume.size;
  let z0, z1, vc, vspan;
  if (mode === 'camera') {
    const zs = state.current && state.current.pose ? state.current.pose.sensor_distance_mm : 160;
    z0 = -70; z1 = zs + 50; vc = 0; vspan = 0;
  } else if (mode === 'rig') {
    const zs = state.current && state.current.pose ? state.current.pose.sensor_distance_mm : 160;
    z0 = c[2] - s[2] / 2 - 150; z1 = zs + 100; vc = c[v]; vspan = s[v];
  } else {
    z0 = c[2] - s[2] * 0.9 - 40; z1 = c[2] + s[2] * 0.9 + 40; vc = c[v]; vspan = s[v] * 2.2 + 40;
  }
  let scale = w / (z1 - z0);
  if (vspan * scale > h) scale = h / vspan;
  const zc = (z0 + z1) / 2;
  return {
    w, h, scale,
    x: (z) => w / 2 + (z - zc) * scale,
    y: (val) => h / 2 + (val - vc) * scale,
    z: (px) => zc + (px - w / 2) / scale,
    val: (py) => vc + (py - h / 2) / scale,
  };
}

// The line where a plane (point, normal) cuts the view's plane (the other coordinate at the
// volume centre's), clipped to the window: two points in px, or null.
export function planeCut(plane, v, win) {
  if (!plane) return null;
  const n = plane.normal;
  const p = plane.point_mm;
  const other = 1 - v;
  const o = state.volume.center[other];
  // n_v * val + n_z * z = n . p - n_other * o
  const c = n[0] * p[0] + n[1] * p[1] + n[2] * p[2] - n[other] * o;
  const a = n[2];
  const b = n[v];
  const zA = win.z(0);
  const zB = win.z(win.w);
  const vA = win.val(0);
  const vB = win.val(win.h);
  const pts = [];
  if (Math.abs(b) > 1e-12) {
    for (const z of [zA, zB]) {
      const val = (c - a * z) / b;
      if (val >= Math.min(vA, vB) && val <= Math.max(vA, vB)) pts.push([z, val]);
    }
  }
  if (Math.abs(a) > 1e-12) {
    for (const val of [vA, vB]) {
      const z = (c - b * val) / a;
      if (z >= Math.min(zA, zB) && z <= Math.max(zA, zB)) pts.push([z, val]);
    }
  }
  if (pts.length < 2) return null;
  return [pts[0], pts[pts.length - 1]].map(([z, val]) => [win.x(z), win.y(val)]);
}

// A plane's trace, labelled at its upper end (or, `low`, its lower one).
export function drawPlane(g, plane, v, win, cls, label, low = false) {
  const cut = planeCut(plane, v, win);
  if (!cut) return;
  el('line', { x1: cut[0][0], y1: cut[0][1], x2: cut[1][0], y2: cut[1][1], class: cls }, g);
  if (label) {
    const upper = cut[0][1] < cut[1][1] ? cut[0] : cut[1];
    const lower = upper === cut[0] ? cut[1] : cut[0];
    const [x, y] = low ? lower : upper;
    const ty = low ? Math.min(win.h - 16, y - 4) : Math.max(12, y + 12);
    el('text', { x: x + 4, y: ty, class: 'label' }, g).textContent = label;
  }
}

export function drawRigParts(g, v, win) {
  const cur = state.current;
  if (!cur || !cur.lens) return;
  const L = cur.lens;
  const ax = [L.axis[2], L.axis[v]];
  const perp = [-ax[1], ax[0]];
  for (const [pupil, d] of [[L.entrance_pupil_mm, L.entrance_pupil_diameter_mm],
                            [L.exit_pupil_mm, L.exit_pupil_diameter_mm]]) {
    const cz = pupil[2];
    const cv = pupil[v];
    el('line', {
      x1: win.x(cz + perp[0] * d / 2), y1: win.y(cv + perp[1] * d / 2),
      x2: win.x(cz - perp[0] * d / 2), y2: win.y(cv - perp[1] * d / 2), class: 'lens',
    }, g);
  }
  el('line', {
    x1: win.x(-ax[0] * 60), y1: win.y(-ax[1] * 60),
    x2: win.x(ax[0] * 200), y2: win.y(ax[1] * 200), class: 'axis-line',
  }, g);
  const s = cur.sensor_corners_mm;
  if (s) {
    // The two corners farthest apart in this view.
    let best = [s[0], s[2]];
    let far = -1;
    for (const a of s) for (const b of s) {
      const d = (a[2] - b[2]) ** 2 + (a[v] - b[v]) ** 2;
      if (d > far) { far = d; best = [a, b]; }
    }
    el('line', {
      x1: win.x(best[0][2]), y1: win.y(best[0][v]),
      x2: win.x(best[1][2]), y2: win.y(best[1][v]), class: 'sensor',
    }, g);
  }
}

export function drawHeat(g, v, win) {
  const plan = state.plan;
  if (!plan || !plan.samples) return;
  const cells = new Map();
  for (const s of plan.samples) {
    const key = `${s.at_mm[2].toFixed(3)},${s.at_mm[v].toFixed(3)}`;
    const c = cells.get(key) || { z: s.at_mm[2], val: s.at_mm[v], sharp: 0, seen: 0, n: 0, irisMin: Infinity, irisMax: 0 };
    c.n += 1;
    c.irisMin = Math.min(c.irisMin, s.iris_px);
    c.irisMax = Math.max(c.irisMax, s.iris_px);
    if (s.in_frame) c.seen += 1;
    if (s.sharp) c.sharp += 1;
    cells.set(key, c);
  }
  const zs = [...new Set([...cells.values()].map((c) => c.z))].sort((a, b) => a - b);
  const vs = [...new Set([...cells.values()].map((c) => c.val))].sort((a, b) => a - b);
  const dz = zs.length > 1 ? (zs[zs.length - 1] - zs[0]) / (zs.length - 1) : state.volume.size[2] || 4;
  const dv = vs.length > 1 ? (vs[vs.length - 1] - vs[0]) / (vs.length - 1) : state.volume.size[v] || 4;
  const wpx = Math.max(2, dz * win.scale * 0.9);
  const hpx = Math.max(2, dv * win.scale * 0.9);
  for (const c of cells.values()) {
    const cls = c.seen === 0 ? 'unseen' : c.sharp > 0 ? 'sharp' : 'blurred';
    const opacity = c.seen === 0 ? 0.5 : c.sharp > 0 ? 0.35 + 0.55 * (c.sharp / c.n) : 0.45;
    const cell = el('rect', {
      x: win.x(c.z) - wpx / 2, y: win.y(c.val) - hpx / 2, width: wpx, height: hpx,
      class: cls, 'fill-opacity': opacity.toFixed(2),
    }, g);
    el('title', {}, cell).textContent =
      `z ${c.z.toFixed(1)} mm, ${v ? 'y' : 'x'} ${c.val.toFixed(1)} mm: ${c.sharp} of ${c.n} sharp, ` +
      `iris ${c.irisMin.toFixed(0)} to ${c.irisMax.toFixed(0)} px`;
  }
}

export function drawVolume(g, v, win, svg) {
  const c = state.volume.center;
  const s = state.volume.size;
  const x0 = win.x(c[2] - s[2] / 2);
  const x1 = win.x(c[2] + s[2] / 2);
  const y0 = win.y(c[v] - s[v] / 2);
  const y1 = win.y(c[v] + s[v] / 2);
  const box = el('rect', { x: x0, y: y0, width: x1 - x0, height: Math.max(1, y1 - y0), class: 'volume', 'data-drag': 'move' }, g);
  const H = 7;
  el('rect', { x: x0 - H / 2, y: y0, width: H, height: Math.max(1, y1 - y0), class: 'handle ew', 'data-drag': 'far' }, g);
  el('rect', { x: x1 - H / 2, y: y0, width: H, height: Math.max(1, y1 - y0), class: 'handle ew', 'data-drag': 'near' }, g);
  el('rect', { x: x0, y: y0 - H / 2, width: x1 - x0, height: H, class: 'handle ns', 'data-drag': 'top' }, g);
  el('rect', { x: x0, y: y1 - H / 2, width: x1 - x0, height: H, class: 'handle ns', 'data-drag': 'bottom' }, g);
  box.dataset.view = v;
  svg.dataset.v = v;
}

export function drawScale(g, win) {
  // A bar of a round length, bottom left.
  const target = win.w / 5 / win.scale;
  const p = 10 ** Math.floor(Math.log10(target));
  const len = [1, 2, 5, 10].map((k) => k * p).find((k) => k >= target) || p;
  const x = 10;
  const y = win.h - 10;
  el('line', { x1: x, y1: y, x2: x + len * win.scale, y2: y, class: 'scale' }, g);
  el('text', { x, y: y - 4, class: 'label' }, g).textContent = `${len} mm`;
}

export function drawOptics() {
  const cur = state.current;
  for (const view of VIEWS) {
    const svg = $(view.id);
    // While a drag runs the windows stay where it started: the box moves, not the picture.
    const win = (state.frozen && state.frozen[view.id]) || windowOf(svg, view.v, state.viewMode);
    svg.textContent = '';
    const g = el('g', {}, svg);
    drawHeat(g, view.v, win);
    drawVolume(g, view.v, win, svg);
    if (cur) {
      drawPlane(g, cur.plane_of_sharp_focus, view.v, win, 'posf', 'plane of sharp focus');
      if (cur.depth_of_field) {
        drawPlane(g, cur.depth_of_field.near, view.v, win, 'dof', 'near', true);
        drawPlane(g, cur.depth_of_field.far, view.v, win, 'dof', 'far', true);
      }
      const hinge = cur.hinge_line;
      if (hinge) {
        // Where the hinge line crosses the view's plane (it runs along x for a tilt).
        const other = 1 - view.v;
        const d = hinge.direction;
        if (Math.abs(d[other]) > 1e-9) {
          const t = (state.volume.center[other] - hinge.point_mm[other]) / d[other];
          const z = hinge.point_mm[2] + t * d[2];
          const val = hinge.point_mm[view.v] + t * d[view.v];
          const x = win.x(z);
          const y = win.y(val);
          if (x > -1e5 && x < 1e5 && y > -1e5 && y < 1e5) {
            el('circle', { cx: x, cy: y, r: 4, class: 'hinge' }, g);
            el('text', { x: x + 6, y: y - 6, class: 'label' }, g).textContent = 'hinge line';
          }
        }
      }
      drawRigParts(g, view.v, win);
    }
    drawScale(g, win);
    el('text', { x: 8, y: 14, class: 'label' }, g).textContent = `z across, ${view.name} ${view.v ? 'down' : 'up the page'}`;
  }
  // The camera alone, larger: its own scale.
  const svg = $('view-camera');
  const win = windowOf(svg, 1, 'camera');
  svg.textContent = '';
  const g = el('g', {}, svg);
  drawRigParts(g, 1, win);
  if (cur && cur.pose) {
    el('text', { x: 8, y: 14, class: 'label' }, g).textContent =
      `lens tilt ${fmt(cur.pose.lens_tilt_deg, 2)} deg, sensor tilt ${fmt(cur.pose.sensor_tilt_deg, 2)} deg`;
    el('text', { x: 8, y: 28, class: 'label' }, g).textContent =
      `sensor at ${fmt(cur.pose.sensor_distance_mm, 2)} mm`;
  }
  drawScale(g, win);
}

// Dragging the volume: the body moves it, the edges resize it.
export function setupDrag() {
  for (const view of VIEWS) {
    const svg = $(view.id);
    let drag = null;
    const toWorld = (ev) => {
      const r = svg.getBoundingClientRect();
      const win = windowOf(svg, view.v, state.viewMode);
      const px = ((ev.clientX - r.left) / r.width) * win.w;
      const py = ((ev.clientY - r.top) / r.height) * win.h;
      return { z: win.z(px), val: win.val(py), win };
    };
    svg.addEventListener('pointerdown', (ev) => {
      const kind = ev.target.getAttribute && ev.target.getAttribute('data-drag');
      if (!kind) return;
      ev.preventDefault();
      svg.setPointerCapture(ev.pointerId);
      const at = toWorld(ev);
      drag = { kind, at, center: [...state.volume.center], size: [...state.volume.size],
               win: at.win };
      state.dragging = true;
      state.frozen = Object.fromEntries(VIEWS.map((w) => [w.id, windowOf($(w.id), w.v, state.viewMode)]));
    });
    svg.addEventListener('pointermove', (ev) => {
      if (!drag) return;
      // The window the drag started in: the picture does not rescale under the pointer.
      const r = svg.getBoundingClientRect();
      const px = ((ev.clientX - r.left) / r.width) * drag.win.w;
      const py = ((ev.clientY - r.top) / r.height) * drag.win.h;
      const dz = drag.win.z(px) - drag.at.z;
      const dv = drag.win.val(py) - drag.at.val;
      const c = [...drag.center];
      const s = [...drag.size];
      const v = view.v;
      if (drag.kind === 'move') { c[2] += dz; c[v] += dv; }
      if (drag.kind === 'near') { s[2] = Math.max(1, s[2] + dz); c[2] = drag.center[2] + (s[2] - drag.size[2]) / 2; }
      if (drag.kind === 'far') { s[2] = Math.max(1, s[2] - dz); c[2] = drag.center[2] - (s[2] - drag.size[2]) / 2; }
      if (drag.kind === 'bottom') { s[v] = Math.max(1, s[v] + dv); c[v] = drag.center[v] + (s[v] - drag.size[v]) / 2; }
      if (drag.kind === 'top') { s[v] = Math.max(1, s[v] - dv); c[v] = drag.center[v] - (s[v] - drag.size[v]) / 2; }
      // Not behind the lens.
      if (c[2] + s[2] / 2 >= -1) c[2] = -1 - s[2] / 2;
      state.volume = { center: c.map(round1), size: s.map(round1) };
      showVolumeInputs();
      drawOptics();
      requestCoverage(false);
    });
    const end = () => {
      if (!drag) return;
      drag = null;
      state.dragging = false;
      state.frozen = null;
      drawOptics();
      requestCoverage(true);
    };
    svg.addEventListener('pointerup', end);
    svg.addEventListener('pointercancel', end);
  }
}

export function round1(x) { return Math.round(x * 10) / 10; }

export function showVolumeInputs() {
  const [cx, cy, cz] = state.volume.center;
  const [sx, sy, sz] = state.volume.size;
  Object.entries({ 'vol-cx': cx, 'vol-cy': cy, 'vol-cz': cz, 'vol-sx': sx, 'vol-sy': sy, 'vol-sz': sz })
    .forEach(([id, v]) => { if (document.activeElement !== $(id)) $(id).value = v; });
  $('coc').value = state.cocUm;
}

export function readVolumeInputs() {
  const n = (id) => parseFloat($(id).value);
  state.volume = { center: [n('vol-cx'), n('vol-cy'), n('vol-cz')], size: [n('vol-sx'), n('vol-sy'), n('vol-sz')] };
  state.cocUm = n('coc');
  drawOptics();
  requestCoverage(true);
}

export function volumeRequest(sweeps) {
  return {
    volume: { center_mm: state.volume.center, size_mm: state.volume.size },
    coc_um: state.cocUm,
    axes: ['lens_tilt', 'sensor_distance'],
    sweeps,
    samples: true,
  };
}

// Coverage follows the drag: the single pose's coverage (a few ms) on every move, with one
// request in flight and the newest volume sent next; the sweeps too once the drag ends.
export function requestCoverage(withSweeps) {
  state.again = withSweeps;
  if (!state.inFlight) sendCoverage();
}

export async function sendCoverage() {
  if (state.again === null) return;
  const withSweeps = state.again;
  state.again = null;
  state.inFlight = true;
  const started = performance.now();
  try {
    const plan = await api('POST', '/v1/optics/volume', volumeRequest(withSweeps));
    const ms = performance.now() - started;
    state.plan = plan;
    state.planSweeps = withSweeps;
    if (withSweeps) state.planMs = ms;
    showCoverage(ms);
    drawOptics();
  } catch (e) {
    state.plan = null;
    $('coverage').textContent = `coverage: ${e.message}`;
    drawOptics();
  } finally {
    state.inFlight = false;
    if (state.again !== null) sendCoverage();
  }
}

export function showCoverage(ms) {
  const p = state.plan;
  const c = p.coverage;
  const pct = (x) => `${(100 * x).toFixed(1)} %`;
  let text = `single pose: ${pct(c.covered_fraction)} of the volume sharp, iris ${fmt(c.iris_px_min, 0)} to ${fmt(c.iris_px_max, 0)} px`;
  for (const s of [p.focal_sweep, p.tilt_sweep]) {
    if (s) text += `; ${s.kind} sweep: ${s.frame_count} frames, ${pct(s.covered_fraction)}`;
  }
  if (state.planSweeps) text += `; shorter: ${p.shorter_sweep}`;
  $('coverage').textContent = text;
  $('coverage').dataset.center = state.volume.center.join(',');
  $('coverage-mode').textContent = state.planSweeps
    ? `full plan (pose and both sweeps) in ${ms.toFixed(0)} ms; while dragging, the single pose's coverage alone follows the pointer and the sweeps are planned on release`
    : `single pose's coverage while dragging (${ms.toFixed(0)} ms); the sweeps follow on release`;
}

export async function focusHere() {
  const body = { ...volumeRequest(false), apply: true };
  const r = await api('POST', '/v1/optics/volume', body, { motion: true });
  say(`moving to the planned pose: operation ${r.applied.id}`);
}
