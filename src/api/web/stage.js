// The stage panel (each axis, its limits, jog and target) and the fault banners.

import { $, UNIT, state, api, say, action, showLease, showTokenForm, fmt } from './api.js';

export function axisBadge(a) {
  if (a.state === 'faulted') return ['faulted', 'faulted'];
  if (['moving', 'homing', 'accepted'].includes(a.state)) return [a.state, a.state];
  if (a.needs_home) return ['needs home', 'needs_home'];
  if (a.homed) return [['idle', 'settled'].includes(a.state) ? 'homed' : `homed, ${a.state}`, 'homed'];
  return [a.state, ''];
}

export function buildAxisRows(axes) {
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

export function renderStage(st) {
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

export function renderBanners(st) {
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

// ---- Motion --------------------------------------------------------------------------------

export function moveBody(targets) {
  const body = {};
  for (const [axis, v] of Object.entries(targets)) body[`${axis}_${UNIT[axis]}`] = v;
  return body;
}

export async function moveTo(targets) {
  const r = await api('POST', '/v1/stage/move', moveBody(targets), { motion: true });
  say(`moving: operation ${r.id}`);
}

export async function jog(axis, sign) {
  const a = state.status && state.status.stage.axes.find((x) => x.axis === axis);
  if (!a || !Number.isFinite(a.measured)) throw new Error(`${axis}: position unknown`);
  const step = parseFloat($('jog-step').value);
  await moveTo({ [axis]: a.measured + sign * step });
}
