// What the open page costs a sweep (issue 15's figures): the same 41-frame focal sweep as
// `scheimd bench-daemon` (sensor distance 155 to 165 mm, 0.25 mm apart), run with no client
// but this script and then with the operator's page open in headless Chromium (live view, status
// polling, the event stream), alternating; for each, its wall time from the manifest against its
// physical bound (per frame: the trapezoidal move at the device's limits, the settle time,
// exposure and readout) and the daemon's CPU seconds over the sweep. Also the page's weight and
// its time to the first live frame. Prints JSON. `scripts/browser_test.sh --bench` runs it.
//
// Environment: SCHEIMD_URL, DAEMON_PID, CHROMIUM; SETTLE_MS (the rig's settle time, 5 in
// config/sim.toml).
import { chromium } from 'playwright-core';
import fs from 'node:fs';

const base = process.env.SCHEIMD_URL;
const pid = process.env.DAEMON_PID;
const settleS = parseFloat(process.env.SETTLE_MS || '5') * 1e-3;
const executablePath = process.env.CHROMIUM || '/usr/bin/chromium';
const ticks = 100; // USER_HZ on Linux

async function call(method, path, body) {
  const r = await fetch(`${base}${path}`, {
    method,
    headers: body === undefined ? {} : { 'Content-Type': 'application/json' },
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const data = await r.json().catch(() => null);
  if (!r.ok) throw new Error(`${method} ${path}: ${r.status} ${JSON.stringify(data)}`);
  return data;
}

const sleep = (ms) => new Promise((r) => { setTimeout(r, ms); });

async function waitOp(url) {
  for (;;) {
    const op = await call('GET', url);
    if (op.state !== 'running') return op;
    await sleep(50);
  }
}

function cpuSeconds() {
  const f = fs.readFileSync(`/proc/${pid}/stat`, 'utf8');
  const rest = f.slice(f.lastIndexOf(')') + 2).split(' ');
  return (parseInt(rest[11], 10) + parseInt(rest[12], 10)) / ticks;
}

// Time of a move of d at speed v and acceleration a (trapezoid, or triangle when short).
function moveTime(d, v, a) {
  const x = Math.abs(d);
  if (x === 0) return 0;
  return x * a < v * v ? 2 * Math.sqrt(x / a) : x / v + v / a;
}

async function sweepOnce(label) {
  await waitOp((await call('POST', '/v1/stage/move', { sensor_distance_mm: 155 })).url);
  const status = await call('GET', '/v1/status');
  const dev = status.stage.device.axes.find((a) => a.firmware_axis === 4);
  const v = dev.max_velocity_steps / dev.steps_per_unit;
  const a = dev.max_accel_steps / dev.steps_per_unit;
  const exposureS = status.camera_settings.exposure_us * 1e-6;
  const cpu0 = cpuSeconds();
  const r = await call('POST', '/v1/sweeps', { scan: { axis: 'sensor_distance', start: 155, stop: 165, step: 0.25 }, format: 'tiff' });
  let m;
  for (;;) {
    m = await call('GET', `/v1/sweeps/${r.id}`);
    if (m.state !== 'running') break;
    await sleep(50);
  }
  const cpu = cpuSeconds() - cpu0;
  let bound = 0;
  let previous = 155;
  for (const f of m.frames) {
    const target = f.setpoints.sensor_distance;
    if (Math.abs(target - previous) > 1e-9) bound += moveTime(target - previous, v, a) + settleS;
    bound += exposureS + (f.readout_us || 0) * 1e-6;
    previous = target;
  }
  const wall = (m.finished_ms - m.created_ms) / 1e3;
  await call('DELETE', `/v1/sweeps/${r.id}`);
  return { label, state: m.state, frames: m.frames.length, wall_s: wall, physical_bound_s: bound, over_bound: wall / bound - 1, daemon_cpu_s: cpu };
}

const browser = await chromium.launch({
  executablePath,
  args: ['--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
         '--disable-background-networking', '--disable-component-update', '--disable-sync'],
});
const out = { runs: [] };
try {
  // The page's weight: its files as served (src/api/web.rs FILES).
  let bytes = 0;
  for (const p of ['/', '/ui/style.css', '/ui/main.js', '/ui/api.js', '/ui/stage.js', '/ui/live.js', '/ui/optics.js', '/ui/sweeps.js']) bytes += (await (await fetch(`${base}${p}`)).arrayBuffer()).byteLength;
  out.page_bytes = bytes;
  await waitOp((await call('POST', '/v1/stage/home')).url);
  const page = await browser.newPage({ viewport: { width: 1400, height: 1600 } });
  for (let k = 0; k < 3; k += 1) {
    out.runs.push(await sweepOnce('no page'));
    const t0 = Date.now();
    await page.goto(`${base}/`);
    await page.waitForFunction(() => document.getElementById('live').naturalWidth > 0, null, { timeout: 20000 });
    if (k === 0) out.first_live_frame_ms = Date.now() - t0;
    await sleep(1000);
    out.runs.push(await sweepOnce('page open'));
    await page.goto('about:blank');
    await sleep(500);
  }
  const mean = (label, key) => {
    const rs = out.runs.filter((x) => x.label === label);
    return rs.reduce((s, x) => s + x[key], 0) / rs.length;
  };
  out.mean = {
    wall_s_no_page: mean('no page', 'wall_s'),
    wall_s_page_open: mean('page open', 'wall_s'),
    over_bound_no_page: mean('no page', 'over_bound'),
    over_bound_page_open: mean('page open', 'over_bound'),
    daemon_cpu_s_no_page: mean('no page', 'daemon_cpu_s'),
    daemon_cpu_s_page_open: mean('page open', 'daemon_cpu_s'),
  };
  out.mean.wall_ratio_page_over_no_page = out.mean.wall_s_page_open / out.mean.wall_s_no_page;
  console.log(JSON.stringify(out, null, 1));
} finally {
  await browser.close();
}
