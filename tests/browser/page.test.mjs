// The operator's page in headless Chromium against a running daemon (scripts/browser_test.sh
// starts it): loads with no console errors, shows the first live frame, homes, jogs an axis and
// sees its measured position change, drags the capture volume and sees the coverage follow,
// runs a planned sweep to its end with the gallery filled, then unplugs the simulated stage
// (its control socket) and sees the banner come and go. A screenshot of each step is kept.
//
// Environment: SCHEIMD_URL, SIM_CONTROL (the scheim-sim control socket), SHOTS_DIR, CHROMIUM;
// TOKEN_URL and TOKEN: a second daemon, one that asks for a bearer token.
import { chromium } from 'playwright-core';
import fs from 'node:fs';
import net from 'node:net';
import path from 'node:path';

const base = process.env.SCHEIMD_URL;
const control = process.env.SIM_CONTROL;
const shots = process.env.SHOTS_DIR || '.';
const executablePath = process.env.CHROMIUM || '/usr/bin/chromium';
if (!base || !control) throw new Error('SCHEIMD_URL and SIM_CONTROL must be set');
if (!fs.existsSync(executablePath)) {
  console.error(`no Chromium at ${executablePath}`);
  process.exit(1);
}

const figures = {};
const errors = [];
let shot = 0;

function check(cond, what) {
  if (!cond) throw new Error(`check failed: ${what}`);
}

// Sends one line to the simulator's control socket and returns its answer.
function simControl(line) {
  return new Promise((resolve, reject) => {
    const s = net.createConnection(control);
    let out = '';
    s.on('data', (d) => { out += d; });
    s.on('error', reject);
    s.on('connect', () => s.write(`${line}\n`));
    s.on('end', () => resolve(out));
    setTimeout(() => { s.end(); resolve(out); }, 500);
  });
}

const browser = await chromium.launch({
  executablePath,
  headless: true,
  // As root in a container Chromium has no sandbox; the rest keep it off a closed network.
  args: ['--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
         '--disable-background-networking', '--disable-component-update', '--disable-sync'],
});
const page = await browser.newPage({ viewport: { width: 1400, height: 1600 } });
page.on('console', (m) => { if (m.type() === 'error') errors.push(m.text()); });
page.on('pageerror', (e) => errors.push(e.message));
// Which request a "Failed to load resource" console error was about.
page.on('response', (r) => { if (r.status() >= 400) errors.push(`${r.status()} ${r.request().method()} ${r.url()}`); });

async function step(name, fn) {
  const t = Date.now();
  process.stdout.write(`${name} ... `);
  try {
    await fn();
  } finally {
    shot += 1;
    await page.screenshot({ path: path.join(shots, `${String(shot).padStart(2, '0')}-${name}.png`), fullPage: true });
  }
  console.log(`ok (${Date.now() - t} ms)`);
}

const measured = (axis) => page.$eval(`#axes tr[data-axis="${axis}"] .measured`, (e) => parseFloat(e.textContent));
const states = () => page.$$eval('#axes tbody tr .state', (es) => es.map((e) => e.textContent));
const banners = () => page.$$eval('#banners .banner', (es) => es.map((e) => e.textContent));

try {
  await step('load', async () => {
    const started = Date.now();
    await page.goto(`${base}/`);
    await page.waitForFunction(() => document.querySelectorAll('#axes tbody tr').length === 5);
    await page.waitForFunction(() => document.getElementById('live').naturalWidth > 0, null, { timeout: 20000 });
    figures.first_live_frame_ms = Date.now() - started;
    figures.page_says = await page.textContent('#first-frame');
    await page.waitForFunction(() => document.getElementById('coverage').textContent.includes('single pose'));
    check((await states()).every((s) => s === 'needs home'), 'a fresh rig needs homing');
    check((await banners()).some((b) => b.startsWith('Needs homing')), 'the needs-home banner');
  });

  await step('home', async () => {
    await page.click('#home');
    await page.waitForFunction(
      () => [...document.querySelectorAll('#axes tbody tr .state')].every((e) => e.textContent === 'homed'),
      null, { timeout: 60000 });
    check((await page.textContent('#lease')).includes('this page'), 'the page took the motion lease');
    check(!(await banners()).some((b) => b.startsWith('Needs homing')), 'the needs-home banner cleared');
  });

  await step('jog', async () => {
    const before = await measured('lens_tilt');
    await page.selectOption('#jog-step', '1');
    await page.click('#axes tr[data-axis="lens_tilt"] .jog-plus');
    await page.waitForFunction(
      (b) => Math.abs(parseFloat(document.querySelector('#axes tr[data-axis="lens_tilt"] .measured').textContent) - b - 1) < 0.01,
      before, { timeout: 20000 });
    const after = await measured('lens_tilt');
    check(Math.abs(after - before - 1) < 0.01, `lens_tilt ${before} -> ${after}`);
    // A typed target: the sensor to 160 mm (it homes at 140, below its soft limits).
    await page.fill('#axes tr[data-axis="sensor_distance"] .target', '160');
    await page.click('#axes tr[data-axis="sensor_distance"] .go');
    await page.waitForFunction(
      () => Math.abs(parseFloat(document.querySelector('#axes tr[data-axis="sensor_distance"] .measured').textContent) - 160) < 0.01,
      null, { timeout: 20000 });
  });

  await step('drag-volume', async () => {
    const centreBefore = await page.getAttribute('#coverage', 'data-center');
    const textBefore = await page.textContent('#coverage');
    // The page redraws its views on every status poll (500 ms), replacing the rect; a
    // locator's boundingBox() can resolve the old one just before it is detached and answer
    // null. The box is read in one evaluation in the page instead, retried until it is drawn.
    const box = await (await page.waitForFunction(() => {
      const e = document.querySelector('#view-yz rect.volume');
      const r = e && e.getBoundingClientRect();
      return r && r.width > 0 && r.height > 0 ? { x: r.x, y: r.y, width: r.width, height: r.height } : null;
    }, null, { timeout: 5000 })).jsonValue();
    const x = box.x + box.width / 2;
    const y = box.y + box.height / 2;
    await page.mouse.move(x, y);
    await page.mouse.down();
    // 30 px away from the camera: the volume (300 mm deep) then holds the iris and the
    // checkerboard behind it, so the sweep planned from it sees both.
    for (let k = 1; k <= 10; k += 1) await page.mouse.move(x - 3 * k, y);
    // While dragging, the single pose's coverage follows.
    await page.waitForFunction(() => document.getElementById('coverage-mode').textContent.startsWith('single pose'), null, { timeout: 5000 });
    await page.mouse.up();
    await page.waitForFunction(
      (c) => document.getElementById('coverage-mode').textContent.startsWith('full plan')
        && document.getElementById('coverage').dataset.center !== c,
      centreBefore, { timeout: 20000 });
    const centre = (await page.getAttribute('#coverage', 'data-center')).split(',').map(Number);
    const z = parseFloat(await page.inputValue('#vol-cz'));
    check(Math.abs(centre[2] - z) < 1e-6 && z < -2010, `the coverage is of the dragged volume (z ${z})`);
    check((await page.textContent('#coverage')) !== textBefore, 'the coverage figures changed');
    figures.coverage_after_drag = await page.textContent('#coverage');
    figures.plan_round_trip = await page.textContent('#coverage-mode');
  });

  await step('planned-sweep', async () => {
    await page.click('#plan-sweep');
    await page.waitForFunction(() => document.getElementById('progress-text').dataset.state === 'completed', null, { timeout: 120000 });
    const [value, max] = await page.$eval('#progress', (p) => [p.value, p.max]);
    check(value === max && max > 1, `progress ${value} of ${max}`);
    await page.waitForFunction((n) => document.querySelectorAll('#gallery figure').length === n, max, { timeout: 20000 });
    const first = page.locator('#gallery img').first();
    await first.scrollIntoViewIfNeeded();
    await page.waitForFunction(() => document.querySelector('#gallery img').naturalWidth > 0, null, { timeout: 20000 });
    const caption = await page.textContent('#gallery figcaption');
    check(caption.includes('focus'), `a frame's caption shows its quality: ${caption}`);
    figures.sweep_frames = max;
  });

  await step('composite-and-depth', async () => {
    await page.click('#composite');
    await page.waitForFunction(() => {
      const cap = document.querySelector('#depth-figure figcaption');
      return cap && cap.dataset.ready === 'true';
    }, null, { timeout: 180000 });
    await page.waitForFunction(() => document.querySelector('#products img').naturalWidth > 0, null, { timeout: 20000 });
    const caption = await page.textContent('#depth-figure figcaption');
    check(/\d+ \(bright\) to \d+ mm/.test(caption), `the depth map's range: ${caption}`);
    check((await page.$$('#downloads a')).length === 4, 'every product downloadable');
  });

  await step('unplug-stage', async () => {
    await simControl('unplug 3000');
    await page.waitForFunction(
      () => [...document.querySelectorAll('#banners .banner')].some((b) => b.textContent.startsWith('Stage link lost')),
      null, { timeout: 15000 });
    check((await page.textContent('#conn')) === 'stage link lost', 'the link pill says so');
  });

  await step('replugged', async () => {
    await page.waitForFunction(
      () => ![...document.querySelectorAll('#banners .banner')].some((b) => b.textContent.startsWith('Stage link lost')),
      null, { timeout: 30000 });
    check((await page.textContent('#conn')) === 'stage linked', 'the link pill is back');
  });

  // A daemon that asks for a bearer token (TOKEN_URL, TOKEN): the page asks for it once, keeps
  // it for the tab, and its changes then go through.
  if (process.env.TOKEN_URL) {
    await page.goto('about:blank');
    await step('token-asked', async () => {
      await page.goto(`${process.env.TOKEN_URL}/`);
      await page.waitForSelector('#token-form', { state: 'visible', timeout: 10000 });
      check((await page.textContent('#message')).includes('bearer token'), 'the page says why it asks');
      await page.fill('#token', process.env.TOKEN);
      await page.click('#token-form button[type=submit]');
      // The coverage, a POST, waited for the token.
      await page.waitForFunction(() => document.getElementById('coverage').textContent.includes('single pose'), null, { timeout: 20000 });
      await page.click('#home');
      await page.waitForFunction(
        () => [...document.querySelectorAll('#axes tbody tr .state')].every((e) => e.textContent === 'homed'),
        null, { timeout: 60000 });
    });
    await step('token-kept', async () => {
      await page.reload();
      await page.waitForFunction(() => document.querySelectorAll('#axes tbody tr').length === 5);
      await page.waitForTimeout(1500);
      check(await page.isHidden('#token-form'), 'not asked again in the same tab');
      // A change that needs the token, after the reload: a jog.
      const before = await measured('lens_tilt');
      await page.click('#axes tr[data-axis="lens_tilt"] .jog-plus');
      await page.waitForFunction(
        (b) => Math.abs(parseFloat(document.querySelector('#axes tr[data-axis="lens_tilt"] .measured').textContent) - b - 1) < 0.01,
        before, { timeout: 20000 });
    });
  }

  check(errors.length === 0, `console errors: ${JSON.stringify(errors)}`);
  figures.console_errors = errors.length;
  console.log(JSON.stringify({ browser_test: 'passed', figures }, null, 1));
} finally {
  await browser.close();
}
