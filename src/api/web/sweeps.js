// Sweeps: starting one, its progress, the gallery of a stored sweep, its composite and depth.

import { $, state, api, say } from './api.js';

export async function startSweep(body) {
  const r = await api('POST', '/v1/sweeps', { ...body, format: 'png' }, { motion: true });
  state.sweep = { id: r.id, frames: 0, planned: r.planned_frames || 0 };
  say(`sweep ${r.id} started`);
  showProgress();
}

export function planSweep() {
  return startSweep({
    volume: {
      volume: { center_mm: state.volume.center, size_mm: state.volume.size },
      coc_um: state.cocUm,
      sweep: $('sweep-choice').value,
    },
  });
}

export function scan() {
  const n = (id) => parseFloat($(id).value);
  return startSweep({ scan: { axis: $('scan-axis').value, start: n('scan-start'), stop: n('scan-stop'), step: n('scan-step') } });
}

export function showProgress() {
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

export async function cancelSweep() {
  if (!state.sweep) return;
  await api('POST', `/v1/sweeps/${encodeURIComponent(state.sweep.id)}/cancel`);
}

export async function refreshSweepList(select) {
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

export async function showSweep(id) {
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
export function readFloatTiff(buf) {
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
export async function showDepth(url, canvas, caption) {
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

export async function makeComposite() {
  const id = $('sweep-list').value;
  if (!id) return;
  const r = await api('POST', `/v1/sweeps/${encodeURIComponent(id)}/composite`);
  say(`making the composite and depth: operation ${r.id}`);
}
