// The live view: the focus readout, the tile overlay and the iris circles, from
// GET /v1/camera/frame?quality=1 once a second (not during a sweep).

import { $, state, api, say } from './api.js';

export let quality = null; // {focus, iris}

export async function pollQuality() {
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

export function showQuality() {
  if (!quality || !quality.focus) return;
  $('focus').textContent = quality.focus.focus.toExponential(3);
  const iris = quality.iris;
  $('iris').textContent = iris ? `${iris.iris.diameter_px.toFixed(0)} px (${iris.grade})` : 'none found';
  drawOverlay();
}

export function drawOverlay() {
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

export async function applyCamera() {
  const settings = { ...state.status.camera_settings };
  settings.exposure_us = parseFloat($('exposure').value);
  settings.gain_db = parseFloat($('gain').value);
  await api('PUT', '/v1/camera/settings', settings);
  say('camera settings applied');
}
