// The operator's page. It uses only the public REST API and its event stream, as any client
// would: GET /v1/status and /v1/optics/current for the rig, /v1/events for what changes, the
// MJPEG live view, POST /v1/optics/volume for the coverage picture. No framework, no build step:
// the daemon embeds this file as it is.
'use strict';

const $ = (id) => document.getElementById(id);
const SVG_NS = 'http://www.w3.org/2000/svg';

// Axis units at the API: degrees for the angles, mm for the distance.
const UNIT = { lens_tilt: 'deg', lens_swing: 'deg', sensor_tilt: 'deg', sensor_swing: 'deg',
               sensor_distance: 'mm' };
const AXES = Object.keys(UNIT);

const state = {
  token: sessionStorage.getItem('scheimd-token') || '',
  lease: null,             // the lease this page holds: {id, expires (ms)}
  status: null,            // the last GET /v1/status
  current: null,           // the last GET /v1/optics/current
  volume: { center: [0, 0, -2000], size: [60, 40, 300] },
  cocUm: 20,
  plan: null,              // the last POST /v1/optics/volume answer
  planSweeps: false,       // whether `plan` includes the sweeps
  planMs: null,            // round trip of the last full plan (ms)
  inFlight: false,         // a coverage request is under way
  again: null,             // the next coverage request, once the one in flight is answered
  dragging: false,
  sweep: null,             // {id, frames, planned} of the running sweep
  shownSweep: null,        // id of the sweep the gallery shows
  resetsSeen: null,        // device resets at page load
  camera: null,            // camera failing: its error text
  eventsUp: false,
  viewMode: 'volume',
  pageStart: performance.now(),
};

// ---- The API ----------------------------------------------------------------------------

class ApiError extends Error {
  constructor(status, problem) {
    const field = problem && problem.field ? ` (${problem.field})` : '';
    const text = problem ? `${problem.title}: ${problem.detail || ''}${field}` : `HTTP ${status}`;
    super(text);
    this.status = status;
    this.problem = problem;
  }
}

async function api(method, path, body, opts = {}) {
  const headers = {};
  if (body !== undefined) headers['Content-Type'] = 'application/json';
  if (state.token && method !== 'GET') headers.Authorization = `Bearer ${state.token}`;
  if (opts.motion) {
    const lease = await ensureLease();
    if (lease) headers['Motion-Lease'] = lease;
  }
  const r = await fetch(path, {
    method, headers, body: body === undefined ? undefined : JSON.stringify(body),
  });
  const type = r.headers.get('content-type') || '';
  const data = type.includes('json') ? await r.json() : null;
  if (r.status === 401) showTokenForm('This daemon asks for its bearer token for any change.');
  if (!r.ok) throw new ApiError(r.status, data);
  return data;
}

function say(text, isError = false) {
  const m = $('message');
  m.textContent = text;
  m.className = isError ? 'error' : '';
}

// Runs an action from a button, saying what went wrong instead of throwing it away.
function action(fn) {
  return async (ev) => {
    try { await fn(ev); } catch (e) { say(e.message, true); }
  };
}

// ---- The motion lease: taken when the page first moves, renewed as it keeps moving ----------

const LEASE_TTL_S = 120;

async function ensureLease() {
  const now = Date.now();
  if (state.lease && state.lease.expires - now > 30_000) return state.lease.id;
  const headers = { 'Content-Type': 'application/json' };
  if (state.token) headers.Authorization = `Bearer ${state.token}`;
  if (state.lease) {
    const r = await fetch(`/v1/lease/${encodeURIComponent(state.lease.id)}`, {
      method: 'PUT', headers, body: JSON.stringify({ ttl_s: LEASE_TTL_S }),
    });
    if (r.ok) {
      state.lease.expires = now + LEASE_TTL_S * 1000;
      return state.lease.id;
    }
    state.lease = null;
  }
  const r = await fetch('/v1/lease', {
    method: 'POST', headers, body: JSON.stringify({ holder: 'operator page', ttl_s: LEASE_TTL_S }),
  });
  const data = await r.json().catch(() => null);
  if (r.status === 401) showTokenForm('This daemon asks for its bearer token for any change.');
  if (!r.ok) throw new ApiError(r.status, data);
  state.lease = { id: data.id, expires: now + LEASE_TTL_S * 1000 };
  return data.id;
}

async function releaseLease() {
  if (!state.lease) return;
  const headers = state.token ? { Authorization: `Bearer ${state.token}` } : {};
  await fetch(`/v1/lease/${encodeURIComponent(state.lease.id)}`, { method: 'DELETE', headers });
  state.lease = null;
  say('lease given back');
}

function showLease(info) {
  const el = $('lease');
  if (!info) {
    el.textContent = 'lease: free';
    el.className = 'pill';
  } else if (state.lease && info.id === state.lease.id) {
    el.textContent = `lease: this page (${Math.round(info.expires_in_s)} s)`;
    el.className = 'pill ok';
  } else {
    el.textContent = `lease: ${info.holder} (${Math.round(info.expires_in_s)} s)`;
    el.className = 'pill bad';
  }
}

// ---- Token and where the daemon is reached ----------------------------------------------------

function showTokenForm(why) {
  $('token-form').hidden = false;
  if (why) say(why, true);
}

function setupToken() {
  $('token').value = state.token;
  $('token-show').onclick = () => { $('token-form').hidden = !$('token-form').hidden; };
  $('token-form').onsubmit = (ev) => {
    ev.preventDefault();
    state.token = $('token').value.trim();
    sessionStorage.setItem('scheimd-token', state.token);
    $('token-form').hidden = true;
    say(state.token ? 'token kept for this tab' : 'token cleared');
    if (state.token) requestCoverage(true);
  };
}

// ---- Status: the stage table and the fault banners ----------------------------------------

function fmt(v, digits = 3) {
  return v === null || v === undefined || !Number.isFinite(v) ? '-' : v.toFixed(digits);
}

function axisBadge(a) {
  if (a.state === 'faulted') return ['faulted', 'faulted'];
  if (['moving', 'homing', 'accepted'].includes(a.state)) return [a.state, a.state];
  if (a.needs_home) return ['needs home', 'needs_home'];
  if (a.homed) return [['idle', 'settled'].includes(a.state) ? 'homed' : `homed, ${a.state}`, 'homed'];
  return [a.state, ''];
}

function buildAxisRows(axes) {
  const body = $('axes').tBodies[0];
  body.textContent = '';
  for (const a of axes) {
    const tr = document.createElement('tr');
    tr.dataset.axis = a.axis;
    tr.innerHTML = `<td>${a.axis} <small>(${UNIT[a.axis]})</small></td>` +
      '<td class="num setpoint"></td><td class="num measured"></td>' +
      '<td><span class="state"></span></td>' +
      '<td><div class="limits"><div class="mark setpoint"></div><div class="mark now"></div></div>' +
      '<small class="range"></small></td>' +
      '<td><button type="button" class="jog-minus">-</button> ' +
      '<button type="button" class="jog-plus">+</button></td>' +
      '<td><input type="number" step="0.1" class="target"> <button type="button" class="go">go</button></td>';
    tr.querySelector('.jog-minus').onclick = action(() => jog(a.axis, -1));
    tr.querySelector('.jog-plus').onclick = action(() => jog(a.axis, +1));
    tr.querySelector('.go').onclick = action(() => {
      const v = parseFloat(tr.querySelector('.target').value);
      if (!Number.isFinite(v)) throw new Error(`${a.axis}: type a target first`);
      return moveTo({ [a.axis]: v });
    });
    body.appendChild(tr);
  }
  const scan = $('scan-axis');
  scan.textContent = '';
  for (const a of axes) {
    const o = document.createElement('option');
    o.value = a.axis;
    o.textContent = a.axis;
    if (a.axis === 'sensor_distance') o.selected = true;
    scan.appendChild(o);
  }
}

function renderStage(st) {
  const axes = st.stage.axes;
  const body = $('axes').tBodies[0];
  if (body.rows.length !== axes.length) buildAxisRows(axes);
  const limits = state.current ? state.current.soft_limits : {};
  for (const a of axes) {
    const tr = body.querySelector(`tr[data-axis="${a.axis}"]`);
    if (!tr) continue;
    tr.querySelector('.setpoint').textContent = fmt(a.setpoint);
    tr.querySelector('.measured').textContent = fmt(a.measured);
    const [text, cls] = axisBadge(a);
    const badge = tr.querySelector('.state');
    badge.textContent = text;
    badge.className = `state ${cls}`;
    const lim = limits[a.axis];
    if (lim) {
      const at = (v) => `${Math.max(0, Math.min(100, (100 * (v - lim.min)) / (lim.max - lim.min)))}%`;
      tr.querySelector('.mark.now').style.left = at(a.measured);
      tr.querySelector('.mark.setpoint').style.left = at(a.setpoint);
      tr.querySelector('.range').textContent = `${lim.min} to ${lim.max}`;
    }
  }
  showLease(st.lease);
  renderBanners(st);
  const access = st.access;
  const here = ['127.0.0.1', 'localhost', '[::1]', '::1'].includes(location.hostname);
  $('offloop').hidden = access.loopback_only && here;
  $('offloop').textContent = access.token_required
    ? 'this daemon is reachable off loopback: every change needs its bearer token (http.token)'
    : 'this daemon is reachable off loopback';
  if (access.token_required && !state.token && !state.askedToken) {
    state.askedToken = true;
    showTokenForm('This daemon needs its bearer token for any change: type it once, it is kept for this tab.');
  }
  const settings = st.camera_settings;
  if (document.activeElement !== $('exposure')) $('exposure').value = settings.exposure_us;
  if (document.activeElement !== $('gain')) $('gain').value = settings.gain_db;
}

function renderBanners(st) {
  const list = [];
  const s = st.stage;
  if (!state.eventsUp) list.push(['warn', 'The event stream is down: reconnecting by itself.']);
  if (!s.link_up) list.push(['bad', 'Stage link lost: no answer from the controller (cable, power?). The daemon reconnects by itself.']);
  if (state.resetsSeen !== null && s.resets > state.resetsSeen && s.axes.some((a) => a.needs_home)) {
    list.push(['bad', 'The stage controller reset: its axes need homing.']);
  }
  if (s.faults) list.push(['bad', `Device fault latched (0x${s.faults.toString(16)}), e.g. the emergency stop: Clear faults, then Home.`]);
  const unhomed = s.axes.filter((a) => a.needs_home).map((a) => a.axis);
  if (s.link_up && unhomed.length) list.push(['warn', `Needs homing: ${unhomed.join(', ')}.`]);
  if (state.camera) list.push(['bad', `Camera not delivering: ${state.camera}`]);
  const box = $('banners');
  const html = list.map(([cls, text]) => `<div class="banner ${cls}" data-kind="${cls}"></div>`).join('');
  if (box.dataset.last !== JSON.stringify(list)) {
    box.innerHTML = html;
    [...box.children].forEach((el, i) => { el.textContent = list[i][1]; });
    box.dataset.last = JSON.stringify(list);
  }
  const conn = $('conn');
  conn.textContent = s.link_up ? 'stage linked' : 'stage link lost';
  conn.className = s.link_up ? 'pill ok' : 'pill bad';
}

async function pollStatus() {
  try {
    const [st, cur] = await Promise.all([
      api('GET', '/v1/status'),
      api('GET', `/v1/optics/current?coc_um=${state.cocUm}`),
    ]);
    state.status = st;
    state.current = cur;
    if (state.resetsSeen === null) {
      state.resetsSeen = st.stage.resets;
      // The first coverage, once it is known whether a token must come first (planning is a
      // POST, which a daemon with a token refuses without it).
      if (!(st.access.token_required && !state.token)) requestCoverage(true);
    }
    renderStage(st);
    drawOptics();
  } catch (e) {
    const conn = $('conn');
    conn.textContent = 'daemon unreachable';
    conn.className = 'pill bad';
  }
  const moving = state.status && state.status.stage.axes.some((a) => a.state !== 'idle' && a.state !== 'settled');
  setTimeout(pollStatus, moving ? 150 : 500);
}

// ---- Motion --------------------------------------------------------------------------------

function moveBody(targets) {
  const body = {};
  for (const [axis, v] of Object.entries(targets)) body[`${axis}_${UNIT[axis]}`] = v;
  return body;
}

async function moveTo(targets) {
  const r = await api('POST', '/v1/stage/move', moveBody(targets), { motion: true });
  say(`moving: operation ${r.id}`);
}

async function jog(axis, sign) {
  const a = state.status && state.status.stage.axes.find((x) => x.axis === axis);
  if (!a || !Number.isFinite(a.measured)) throw new Error(`${axis}: position unknown`);
  const step = parseFloat($('jog-step').value);
  await moveTo({ [axis]: a.measured + sign * step });
}

// ---- Live view: focus readout, tile overlay and iris circle ---------------------------------

let quality = null; // {focus, iris}

async function pollQuality() {
  const sweeping = state.status && state.status.sweeps_running.length > 0;
  if (!sweeping && !document.hidden) {
    try {
      const r = await fetch('/v1/camera/frame?quality=1&format=tiff', { cache: 'no-store' });
      if (r.ok) {
        const focus = JSON.parse(r.headers.get('frame-focus') || 'null');
        const iris = JSON.parse(r.headers.get('frame-iris') || 'null');
        await r.arrayBuffer();
        quality = { focus, iris };
        showQuality();
      }
    } catch (e) { /* the banner says when the daemon is gone */ }
  }
  setTimeout(pollQuality, 1000);
}

function showQuality() {
  if (!quality || !quality.focus) return;
  $('focus').textContent = quality.focus.focus.toExponential(3);
  const iris = quality.iris;
  $('iris').textContent = iris ? `${iris.iris.diameter_px.toFixed(0)} px (${iris.grade})` : 'none found';
  drawOverlay();
}

function drawOverlay() {
  const img = $('live');
  const c = $('overlay');
  const cam = state.status && state.status.camera;
  if (!cam || !img.clientWidth) return;
  c.width = img.clientWidth;
  c.height = img.clientHeight;
  const g = c.getContext('2d');
  g.clearRect(0, 0, c.width, c.height);
  const sx = c.width / cam.width_px;
  const sy = c.height / cam.height_px;
  const f = quality && quality.focus;
  if (f && $('show-tiles').checked && f.tile_focus.length) {
    const [cols, rows] = f.tiles;
    const max = Math.max(...f.tile_focus);
    const tw = c.width / cols;
    const th = c.height / rows;
    g.font = '10px sans-serif';
    for (let r = 0; r < rows; r += 1) {
      for (let k = 0; k < cols; k += 1) {
        const v = f.tile_focus[r * cols + k] / (max || 1);
        g.fillStyle = `rgba(47, 168, 102, ${0.45 * v})`;
        g.fillRect(k * tw, r * th, tw - 1, th - 1);
        g.fillStyle = 'rgba(255,255,255,.8)';
        g.fillText(v.toFixed(2), k * tw + 3, r * th + 12);
      }
    }
  }
  const iris = quality && quality.iris;
  if (iris) {
    g.strokeStyle = '#ffd23f';
    g.lineWidth = 2;
    for (const circle of [iris.iris, iris.pupil]) {
      g.beginPath();
      g.ellipse(circle.center_px[0] * sx, circle.center_px[1] * sy,
        (circle.diameter_px / 2) * sx, (circle.diameter_px / 2) * sy, 0, 0, 2 * Math.PI);
      g.stroke();
    }
    g.fillStyle = '#ffd23f';
    g.font = '13px sans-serif';
    g.fillText(`${iris.iris.diameter_px.toFixed(0)} px`, iris.iris.center_px[0] * sx + 6,
      (iris.iris.center_px[1] - iris.iris.diameter_px / 2) * sy - 6);
  }
}

async function applyCamera() {
  const settings = { ...state.status.camera_settings };
  settings.exposure_us = parseFloat($('exposure').value);
  settings.gain_db = parseFloat($('gain').value);
  await api('PUT', '/v1/camera/settings', settings);
  say('camera settings applied');
}

// ---- The optics picture -----------------------------------------------------------------

// A view draws {C} on the plane of two of its coordinates: z across (light left to right) and
// `v` (1: y, down; 0: x) up the page.
const VIEWS = [
  { id: 'view-yz', v: 1, name: 'y' },
  { id: 'view-xz', v: 0, name: 'x' },
];

function el(name, attrs, parent) {
  const e = document.createElementNS(SVG_NS, name);
  for (const [k, val] of Object.entries(attrs)) e.setAttribute(k, val);
  if (parent) parent.appendChild(e);
  return e;
}

// The world window of a view: [z0, z1] across, [v0, v1] down, at one scale both ways.
function windowOf(svg, v, mode) {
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
function planeCut(plane, v, win) {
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
function drawPlane(g, plane, v, win, cls, label, low = false) {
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

function drawRigParts(g, v, win) {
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

function drawHeat(g, v, win) {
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

function drawVolume(g, v, win, svg) {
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

function drawScale(g, win) {
  // A bar of a round length, bottom left.
  const target = win.w / 5 / win.scale;
  const p = 10 ** Math.floor(Math.log10(target));
  const len = [1, 2, 5, 10].map((k) => k * p).find((k) => k >= target) || p;
  const x = 10;
  const y = win.h - 10;
  el('line', { x1: x, y1: y, x2: x + len * win.scale, y2: y, class: 'scale' }, g);
  el('text', { x, y: y - 4, class: 'label' }, g).textContent = `${len} mm`;
}

function drawOptics() {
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
function setupDrag() {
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

function round1(x) { return Math.round(x * 10) / 10; }

function showVolumeInputs() {
  const [cx, cy, cz] = state.volume.center;
  const [sx, sy, sz] = state.volume.size;
  Object.entries({ 'vol-cx': cx, 'vol-cy': cy, 'vol-cz': cz, 'vol-sx': sx, 'vol-sy': sy, 'vol-sz': sz })
    .forEach(([id, v]) => { if (document.activeElement !== $(id)) $(id).value = v; });
  $('coc').value = state.cocUm;
}

function readVolumeInputs() {
  const n = (id) => parseFloat($(id).value);
  state.volume = { center: [n('vol-cx'), n('vol-cy'), n('vol-cz')], size: [n('vol-sx'), n('vol-sy'), n('vol-sz')] };
  state.cocUm = n('coc');
  drawOptics();
  requestCoverage(true);
}

function volumeRequest(sweeps) {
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
function requestCoverage(withSweeps) {
  state.again = withSweeps;
  if (!state.inFlight) sendCoverage();
}

async function sendCoverage() {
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

function showCoverage(ms) {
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

async function focusHere() {
  const body = { ...volumeRequest(false), apply: true };
  const r = await api('POST', '/v1/optics/volume', body, { motion: true });
  say(`moving to the planned pose: operation ${r.applied.id}`);
}

// ---- Sweeps ---------------------------------------------------------------------------------

async function startSweep(body) {
  const r = await api('POST', '/v1/sweeps', { ...body, format: 'png' }, { motion: true });
  state.sweep = { id: r.id, frames: 0, planned: r.planned_frames || 0 };
  say(`sweep ${r.id} started`);
  showProgress();
}

function planSweep() {
  return startSweep({
    volume: {
      volume: { center_mm: state.volume.center, size_mm: state.volume.size },
      coc_um: state.cocUm,
      sweep: $('sweep-choice').value,
    },
  });
}

function scan() {
  const n = (id) => parseFloat($(id).value);
  return startSweep({ scan: { axis: $('scan-axis').value, start: n('scan-start'), stop: n('scan-stop'), step: n('scan-step') } });
}

function showProgress() {
  const s = state.sweep;
  const bar = $('progress');
  if (!s) {
    $('cancel').disabled = true;
    return;
  }
  bar.max = Math.max(1, s.planned);
  bar.value = s.frames;
  const ended = s.state && s.state !== 'running';
  $('progress-text').textContent = ended
    ? `sweep ${s.id} ${s.state}: ${s.frames} of ${s.planned} frames${s.error ? ` (${s.error})` : ''}`
    : `sweep ${s.id}: ${s.frames} of ${s.planned} frames`;
  $('progress-text').dataset.state = s.state || 'running';
  $('cancel').disabled = !!ended;
}

async function cancelSweep() {
  if (!state.sweep) return;
  await api('POST', `/v1/sweeps/${encodeURIComponent(state.sweep.id)}/cancel`);
}

async function refreshSweepList(select) {
  const list = await api('GET', '/v1/sweeps');
  const sel = $('sweep-list');
  const keep = select || sel.value;
  sel.textContent = '';
  for (const s of list.slice().reverse()) {
    const o = document.createElement('option');
    o.value = s.id;
    o.textContent = `${s.id} (${s.state}, ${s.frames} frames)`;
    sel.appendChild(o);
  }
  if (keep && list.some((s) => s.id === keep)) sel.value = keep;
  if (sel.value) await showSweep(sel.value);
}

async function showSweep(id) {
  const m = await api('GET', `/v1/sweeps/${encodeURIComponent(id)}`);
  state.shownSweep = id;
  const gallery = $('gallery');
  gallery.textContent = '';
  for (const f of m.frames) {
    const fig = document.createElement('figure');
    const pose = Object.entries(f.measured).map(([a, v]) => `${a} ${v.toFixed(3)}`).join(', ');
    const focus = f.focus ? `focus ${f.focus.focus.toExponential(2)}` : 'not measured';
    const iris = f.iris ? `, iris ${f.iris.iris.diameter_px.toFixed(0)} px (${f.iris.grade})` : '';
    const url = `/v1/sweeps/${encodeURIComponent(id)}/frames/${f.index}`;
    if (m.format === 'png') {
      const img = document.createElement('img');
      img.loading = 'lazy';
      img.src = url;
      img.alt = `frame ${f.index}`;
      fig.appendChild(img);
    }
    const cap = document.createElement('figcaption');
    cap.textContent = `#${f.index}: ${pose}; ${focus}${iris}`;
    fig.appendChild(cap);
    const a = document.createElement('a');
    a.href = url;
    a.download = f.file;
    a.textContent = m.format === 'png' ? 'download' : `download (${m.format}; browsers do not show it)`;
    fig.appendChild(a);
    gallery.appendChild(fig);
  }
  const ended = m.state !== 'running';
  $('composite').disabled = !ended || m.frames.length === 0;
  const products = $('products');
  products.textContent = '';
  const dl = $('downloads');
  dl.textContent = '';
  if (m.products) {
    const base = `/v1/sweeps/${encodeURIComponent(id)}`;
    const fig = document.createElement('figure');
    const img = document.createElement('img');
    img.src = `${base}/composite?format=png`;
    img.alt = 'all-in-focus composite';
    fig.appendChild(img);
    const cap = document.createElement('figcaption');
    cap.textContent = 'all-in-focus composite';
    fig.appendChild(cap);
    products.appendChild(fig);
    const depthFig = document.createElement('figure');
    depthFig.id = 'depth-figure';
    const canvas = document.createElement('canvas');
    depthFig.appendChild(canvas);
    const depthCap = document.createElement('figcaption');
    depthCap.textContent = 'depth from focus: loading';
    depthFig.appendChild(depthCap);
    products.appendChild(depthFig);
    showDepth(`${base}/depth`, canvas, depthCap).catch((e) => { depthCap.textContent = `depth: ${e.message}`; });
    for (const [href, text] of [[`${base}/composite?format=tiff`, 'composite (16-bit TIFF)'],
                                [`${base}/composite/index`, 'index map (PNG)'],
                                [`${base}/depth`, 'depth (32-bit float TIFF, mm)'],
                                [`${base}/depth?map=confidence`, 'confidence']]) {
      const a = document.createElement('a');
      a.href = href;
      a.textContent = text;
      a.download = '';
      dl.appendChild(a);
      dl.append(' ');
    }
  }
  gallery.dataset.frames = String(m.frames.length);
}

// A single-channel 32-bit float TIFF, uncompressed, as the daemon writes its depth map:
// {width, height, data}. Only what that writer produces is read.
function readFloatTiff(buf) {
  const dv = new DataView(buf);
  const little = dv.getUint16(0) === 0x4949;
  const u16 = (o) => dv.getUint16(o, little);
  const u32 = (o) => dv.getUint32(o, little);
  if (u16(2) !== 42) throw new Error('not a TIFF');
  const ifd = u32(4);
  const tags = {};
  for (let k = 0; k < u16(ifd); k += 1) {
    const e = ifd + 2 + 12 * k;
    const type = u16(e + 2);
    const count = u32(e + 4);
    const size = type === 3 ? 2 : 4;
    const at = count * size <= 4 ? e + 8 : u32(e + 8);
    const values = [];
    for (let i = 0; i < count; i += 1) values.push(size === 2 ? u16(at + 2 * i) : u32(at + 4 * i));
    tags[u16(e)] = values;
  }
  const width = tags[256][0];
  const height = tags[257][0];
  if (tags[258][0] !== 32 || (tags[339] && tags[339][0] !== 3) || (tags[259] && tags[259][0] !== 1)) {
    throw new Error('not an uncompressed 32-bit float TIFF');
  }
  const data = new Float32Array(width * height);
  let n = 0;
  tags[273].forEach((offset, i) => {
    for (let b = 0; b < tags[279][i]; b += 4) data[n++] = dv.getFloat32(offset + b, little);
  });
  return { width, height, data };
}

// The depth map drawn nearest bright, farthest dark, unknown (NaN) in red.
async function showDepth(url, canvas, caption) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`HTTP ${r.status}`);
  const { width, height, data } = readFloatTiff(await r.arrayBuffer());
  let lo = Infinity;
  let hi = -Infinity;
  for (const d of data) if (Number.isFinite(d)) { lo = Math.min(lo, d); hi = Math.max(hi, d); }
  canvas.width = width;
  canvas.height = height;
  const g = canvas.getContext('2d');
  const img = g.createImageData(width, height);
  data.forEach((d, i) => {
    const p = 4 * i;
    if (Number.isFinite(d)) {
      const v = hi > lo ? Math.round(255 * (hi - d) / (hi - lo)) : 128;
      img.data[p] = v; img.data[p + 1] = v; img.data[p + 2] = v;
    } else {
      img.data[p] = 150; img.data[p + 1] = 30; img.data[p + 2] = 30;
    }
    img.data[p + 3] = 255;
  });
  g.putImageData(img, 0, 0);
  caption.textContent = Number.isFinite(lo)
    ? `depth from focus: ${lo.toFixed(0)} (bright) to ${hi.toFixed(0)} mm; red: unknown`
    : 'depth from focus: no pixel has a depth';
  caption.dataset.ready = 'true';
}

async function makeComposite() {
  const id = $('sweep-list').value;
  if (!id) return;
  const r = await api('POST', `/v1/sweeps/${encodeURIComponent(id)}/composite`);
  say(`making the composite and depth: operation ${r.id}`);
}

// ---- Events -----------------------------------------------------------------------------------

function setupEvents() {
  // EventSource reconnects by itself, resuming from the last event's id.
  const es = new EventSource('/v1/events');
  es.onopen = () => { state.eventsUp = true; if (state.status) renderBanners(state.status); };
  es.onerror = () => { state.eventsUp = false; if (state.status) renderBanners(state.status); };
  es.addEventListener('sweep', (ev) => {
    const d = JSON.parse(ev.data).data;
    if (d.state === 'deleted') { refreshSweepList().catch(() => {}); return; }
    if (!state.sweep || state.sweep.id !== d.id) {
      state.sweep = { id: d.id, frames: 0, planned: d.planned_frames || 0 };
    }
    const s = state.sweep;
    if (d.frames !== undefined) s.frames = d.frames;
    if (d.planned_frames !== undefined) s.planned = d.planned_frames;
    s.state = d.state;
    s.error = d.error || null;
    showProgress();
    if (d.state !== 'running') refreshSweepList(d.id).catch((e) => say(e.message, true));
  });
  es.addEventListener('camera', (ev) => {
    const d = JSON.parse(ev.data).data;
    if (d.delivering === false) state.camera = d.error;
    if (d.delivering === true) state.camera = null;
    if (state.status) renderBanners(state.status);
  });
  es.addEventListener('operation', (ev) => {
    const op = JSON.parse(ev.data).data;
    if ((op.kind === 'composite' || op.kind === 'depth') && op.state !== 'running' && state.shownSweep) {
      showSweep(state.shownSweep).catch(() => {});
    }
    if (op.state === 'failed') say(`operation ${op.id} failed: ${op.error || ''}`, true);
  });
  // The stage's news (link, faults, resets, homing) reaches the banners at once; the status
  // poll would find it within half a second anyway.
  const stageNews = (ev) => {
    const d = JSON.parse(ev.data).data;
    if (!state.status || d.link_up === undefined) return;
    const s = state.status.stage;
    s.link_up = d.link_up;
    s.faults = d.faults;
    s.resets = d.resets;
    for (const a of d.axes) {
      const mine = s.axes.find((x) => x.axis === a.axis);
      if (mine) Object.assign(mine, { state: a.state, homed: a.homed, needs_home: a.needs_home });
    }
    renderStage(state.status);
  };
  es.addEventListener('stage', stageNews);
  es.addEventListener('fault', stageNews);
}

// ---- Start ---------------------------------------------------------------------------------

function setup() {
  setupToken();
  $('estop').onclick = action(async () => {
    await api('POST', '/v1/stage/emergency-stop');
    say('EMERGENCY STOP: faults latched. Clear faults, then Home.', true);
  });
  $('stop').onclick = action(async () => { await api('POST', '/v1/stage/stop'); say('stopping'); });
  $('home').onclick = action(async () => {
    const r = await api('POST', '/v1/stage/home', undefined, { motion: true });
    say(`homing: operation ${r.id}`);
  });
  $('clear-faults').onclick = action(async () => {
    await api('POST', '/v1/stage/clear-faults', undefined, { motion: true });
    say('faults cleared: home before moving');
  });
  $('lease-release').onclick = action(releaseLease);
  $('camera-apply').onclick = action(applyCamera);
  $('show-tiles').onchange = drawOverlay;
  $('focus-here').onclick = action(focusHere);
  $('plan-sweep').onclick = action(planSweep);
  $('scan').onclick = action(scan);
  $('cancel').onclick = action(cancelSweep);
  $('composite').onclick = action(makeComposite);
  $('sweep-list').onchange = action(() => showSweep($('sweep-list').value));
  $('view-mode').onchange = () => { state.viewMode = $('view-mode').value; drawOptics(); };
  for (const id of ['vol-cx', 'vol-cy', 'vol-cz', 'vol-sx', 'vol-sy', 'vol-sz', 'coc']) {
    $(id).onchange = readVolumeInputs;
  }
  $('live').addEventListener('load', () => {
    // An MJPEG image fires load on its first part in Chromium: the time to the first frame.
    if (!$('first-frame').textContent) {
      $('first-frame').textContent = `first live frame after ${(performance.now() - state.pageStart).toFixed(0)} ms`;
    }
    drawOverlay();
  });
  window.addEventListener('resize', drawOverlay);
  showVolumeInputs();
  setupDrag();
  setupEvents();
  pollStatus();
  pollQuality();
  refreshSweepList().catch((e) => say(e.message, true));
}

setup();
