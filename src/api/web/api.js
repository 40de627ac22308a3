// The page's link to the daemon: its state, the API call with the token and the motion lease,
// and the small helpers every panel uses.

import { requestCoverage } from './optics.js';

export const $ = (id) => document.getElementById(id);
export const SVG_NS = 'http://www.w3.org/2000/svg';

// Axis units at the API: degrees for the angles, mm for the distance.
export const UNIT = { lens_tilt: 'deg', lens_swing: 'deg', sensor_tilt: 'deg', sensor_swing: 'deg',
               sensor_distance: 'mm' };

export const state = {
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

export class ApiError extends Error {
  constructor(status, problem) {
    const field = problem && problem.field ? ` (${problem.field})` : '';
    const text = problem ? `${problem.title}: ${problem.detail || ''}${field}` : `HTTP ${status}`;
    super(text);
    this.status = status;
    this.problem = problem;
  }
}

export async function api(method, path, body, opts = {}) {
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

export function say(text, isError = false) {
  const m = $('message');
  m.textContent = text;
  m.className = isError ? 'error' : '';
}

// Runs an action from a button, saying what went wrong instead of throwing it away.
export function action(fn) {
  return async (ev) => {
    try { await fn(ev); } catch (e) { say(e.message, true); }
  };
}

// ---- The motion lease: taken when the page first moves, renewed as it keeps moving ----------

export const LEASE_TTL_S = 120;

export async function ensureLease() {
  const now = Date.now();
  if (state.lease && state.lease.expires - now > 30_000) return state.lease.id;
  if (state.lease) {
    try {
      await api('PUT', `/v1/lease/${encodeURIComponent(state.lease.id)}`, { ttl_s: LEASE_TTL_S });
      state.lease.expires = now + LEASE_TTL_S * 1000;
      return state.lease.id;
    } catch (e) {
      // Lapsed or taken back: take a new one.
      state.lease = null;
    }
  }
  const data = await api('POST', '/v1/lease', { holder: 'operator page', ttl_s: LEASE_TTL_S });
  state.lease = { id: data.id, expires: now + LEASE_TTL_S * 1000 };
  return data.id;
}

export async function releaseLease() {
  if (!state.lease) return;
  await api('DELETE', `/v1/lease/${encodeURIComponent(state.lease.id)}`);
  state.lease = null;
  say('lease given back');
}

export function showLease(info) {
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

export function showTokenForm(why) {
  $('token-form').hidden = false;
  if (why) say(why, true);
}

export function setupToken() {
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

export function fmt(v, digits = 3) {
  return v === null || v === undefined || !Number.isFinite(v) ? '-' : v.toFixed(digits);
}
