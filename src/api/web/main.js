// The operator's page. It uses only the public REST API and its event stream, as any client
// would: GET /v1/status and /v1/optics/current for the rig, /v1/events for what changes, the
// MJPEG live view, POST /v1/optics/volume for the coverage picture. No framework, no build step:
// the daemon embeds these modules as they are (src/api/web.rs). This one starts the others.

import { $, state, api, say, action, releaseLease, setupToken } from './api.js';
import { renderStage, renderBanners } from './stage.js';
import { pollQuality, drawOverlay, applyCamera } from './live.js';
import { drawOptics, setupDrag, showVolumeInputs, readVolumeInputs, requestCoverage, focusHere } from './optics.js';
import { planSweep, scan, showProgress, cancelSweep, refreshSweepList, showSweep, makeComposite } from './sweeps.js';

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
    if (op.state === 'stopped') say(`operation ${op.id} (${op.kind}) ${op.error || 'stopped'}`, true);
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
