// Drives the operator console in real Chromium against a running `modarm up`: a wrong password
// refused, log in, enable, jog a joint, MoveJ with the 3D view following, teach two waypoints,
// save, run them to the end, pause and resume a run, hand guiding and back to position, the
// emergency stop and its alarm, a viewer's move refused. Screenshots go to SHOT_DIR.
// A step the master cannot do yet (it answers unknown_op) prints `step: NAME UNAVAILABLE: …`.
//
// Usage: node console-ui.mjs SHOT_DIR, then lines on stdin: the console's URL, then the admin
// password. Chromium is started before the URL is read, so that its start-up (a second or more
// of both cores) is over before the control system under test starts.
// Prints `step: NAME ok` per step, and `console-ui: N passed, M failed` at the end.
import { chromium } from 'playwright-core';
import { mkdirSync, mkdtempSync, readFileSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { join } from 'node:path';
import { createInterface } from 'node:readline';

const [shotDir] = process.argv.slice(2);
if (shotDir) mkdirSync(shotDir, { recursive: true });
const DEG = Math.PI / 180;
/** Waits for a navigation: the URL is enough (the next check waits for what the page shows), and a loaded VM is slow. */
const NAVIGATION = { timeout: 60000, waitUntil: 'commit' };

const context = await chromium.launchPersistentContext(mkdtempSync(join(tmpdir(), 'modarm-chromium-')), {
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  headless: true,
  viewport: { width: 1280, height: 800 },
  // WebGL through SwiftShader, as a machine without a GPU has it.
  args: ['--no-sandbox', '--enable-unsafe-swiftshader', '--use-angle=swiftshader', '--no-first-run',
    '--disable-quic', '--disable-background-networking', '--disable-component-update', '--disable-sync'],
});
let page = context.pages()[0] ?? await context.newPage();
const pageErrors = [];
const watch = (p) => {
  p.on('pageerror', (e) => { pageErrors.push(e.message); console.error(`page error: ${e.message}`); });
  p.on('console', (m) => { if (m.type() === 'error') console.error(`page console: ${m.text()}`); });
};
watch(page);
await page.goto('about:blank');
console.log('browser ready');

const lines = createInterface({ input: process.stdin });
const it = lines[Symbol.asyncIterator]();
const url = (await it.next()).value?.trim();
const adminPassword = (await it.next()).value?.trim();
lines.close();

let passed = 0;
let failed = 0;
const shot = async (name, p = page) => {
  if (shotDir) await p.screenshot({ path: join(shotDir, `${name}.png`) }).catch((e) => console.error(`screenshot ${name}: ${e.message}`));
};

/** What the page shows now: state, link, user, alarms, joints and the last log lines. */
async function seen(p = page) {
  return p.evaluate(() => {
    const text = (sel) => document.querySelector(sel)?.textContent.trim() ?? '(missing)';
    const joints = [0, 1, 2, 3, 4, 5].map((j) => text(`#joint-${j}`)).join(' | ');
    const alarms = [...document.querySelectorAll('#alarm-list tr')].map((r) => r.textContent.trim()).join(' / ');
    const log = [...document.querySelectorAll('#log li')].slice(0, 12).map((li) => li.textContent.trim());
    const view = window.modarmView ? JSON.stringify(window.modarmView.jointValues().map((v) => +(v * 180 / Math.PI).toFixed(2))) : '(none)';
    return `url ${location.pathname}; state ${text('#state')}; link ${text('#link')}; user ${text('#user')}; `
      + `faults ${text('#faults')}; telemetry ${text('#telemetry-seq')}; joints ${joints}; 3D ${view}; `
      + `notice ${text('#notice')}; alarms ${alarms}\nlog (newest first):\n  ${log.join('\n  ')}`;
  }).catch((e) => `(page not readable: ${e.message})`);
}

/** Runs one step; a failed step is reported and the next ones still run, unless it is `critical`. */
async function step(name, fn, critical = false) {
  try {
    await fn();
    passed++;
    console.log(`step: ${name} ok`);
  } catch (e) {
    if (e.unavailable) {
      console.log(`step: ${name} UNAVAILABLE: ${e.message}`);
      return;
    }
    failed++;
    console.error(`step: ${name} FAILED: ${e.message.split('\n')[0]}`);
    console.error(`the page showed: ${await seen()}`);
    await shot(`failed-${name.replace(/[^a-z0-9]+/gi, '-')}`);
    if (critical) throw e;
  }
}

const stateIs = (s, timeout = 15000, p = page) => p.waitForFunction(
  (want) => document.querySelector('#state')?.textContent.trim() === want, s, { timeout });
const readJoint = (j) => page.evaluate((k) => parseFloat(document.querySelector(`#joint-${k}`).textContent), j);
const logHas = (re, timeout = 10000, p = page) => p.waitForFunction(
  (src) => [...document.querySelectorAll('#log li')].some((li) => new RegExp(src).test(li.textContent)), re, { timeout });

async function login(p, user, password) {
  await p.goto(`${url}/`, NAVIGATION);
  await p.waitForURL(/\/login/, NAVIGATION);
  await p.fill('#login-user', user);
  await p.fill('#login-password', password);
  await p.click('#btn-login');
}

try {
  if (!url) throw new Error('no console URL on stdin');
  if (!adminPassword) throw new Error('no admin password on stdin');

  await step('wrong password refused', async () => {
    await login(page, 'admin', `${adminPassword}-wrong`);
    await page.waitForFunction(() => (document.querySelector('#login-error')?.textContent.trim() ?? '') !== '', null, { timeout: 10000 });
    if (!/\/login/.test(page.url())) throw new Error(`a wrong password reached ${page.url()}`);
    await shot('login-refused');
  });

  await step('log in', async () => {
    await login(page, 'admin', adminPassword);
    await page.waitForURL((u) => !/\/login/.test(u.pathname), NAVIGATION);
    await page.waitForFunction(() => /admin/.test(document.querySelector('#user')?.textContent ?? ''), null, { timeout: 60000 });
    await stateIs('disabled', 30000);
  }, true);

  await step('3D view loads the arm', async () => {
    // Software WebGL beside the control system on two cores: ten frames a second is enough here.
    await page.selectOption('#view-fps', '10');
    await page.waitForFunction(() => window.modarmView && window.modarmView.jointValues().length === 6, null, { timeout: 20000 });
  });

  await step('enable', async () => {
    await page.click('#btn-enable');
    await stateIs('enabled');
    await shot('operate-enabled');
  }, true);

  await step('jog a joint and see the readout change', async () => {
    const before = await readJoint(0);
    await page.selectOption('#jog-frame', 'joint');
    await page.selectOption('#jog-step', '0');
    await page.fill('#jog-speed', '20');
    // hover() scrolls the button into view and puts the mouse on it; then press and hold.
    await page.locator('#jog-plus-0').hover();
    await page.mouse.down();
    // Hold until the readout moved by a degree (or time out).
    await page.waitForFunction((b) => parseFloat(document.querySelector('#joint-0').textContent) > b + 1, before, { timeout: 15000 });
    await page.mouse.up();
    await stateIs('enabled', 10000);
    // Readouts refresh ten times a second: let one pass, then the joint must stay put.
    await page.waitForTimeout(300);
    const after = await readJoint(0);
    await page.waitForTimeout(600);
    const settled = await readJoint(0);
    console.log(`jog: J1 ${before}° -> ${after}° (settled ${settled}°)`);
    if (Math.abs(settled - after) > 0.1) throw new Error(`J1 went on moving after release: ${after}° then ${settled}°`);
  });

  const target = [20, -60, 45, 10, 30, -15];
  await step('MoveJ and the 3D view follows', async () => {
    for (let j = 0; j < 6; j++) await page.fill(`#movej-${j}`, String(target[j]));
    await page.fill('#movej-speed', '0.3');
    // Before the move starts, the ghost shows its target.
    const ghost = await page.evaluate(() => window.modarmView.ghostValues());
    if (!ghost || ghost.some((v, j) => Math.abs(v / DEG - target[j]) > 0.01)) throw new Error(`the ghost shows ${JSON.stringify(ghost)}, not the target`);
    await page.click('#btn-movej');
    await page.waitForFunction((t) => t.every((deg, j) => Math.abs(parseFloat(document.querySelector(`#joint-${j}`).textContent) - deg) < 0.05), target, { timeout: 30000 });
    await page.waitForFunction((t) => {
      const v = window.modarmView.jointValues();
      return v.length === t.length && t.every((deg, j) => Math.abs(v[j] * 180 / Math.PI - deg) < 0.05);
    }, target, { timeout: 10000 });
    const shown = await page.evaluate(() => window.modarmView.jointValues());
    console.log(`3D view joint values (°): ${shown.map((v) => (v / DEG).toFixed(2)).join(', ')}`);
    await shot('operate-after-movej');
  });

  await step('IK preview lists the solutions and one is the current pose', async () => {
    await page.click('#btn-movel-current');
    await page.selectOption('#movel-kind', 'move_p');
    await page.click('#btn-ik-preview');
    await page.waitForSelector('#ik-solution-0', { timeout: 15000 });
    const found = await page.evaluate((t) => [...document.querySelectorAll('#ik-solutions li')].map((li) => li.textContent), target);
    const near = found.some((text) => {
      const v = text.match(/-?[0-9.]+(?=°)/g).map(Number);
      return v.length === 6 && v.every((deg, j) => Math.abs(deg - target[j]) < 0.2);
    });
    console.log(`IK preview: ${found.length} solutions`);
    if (!near) throw new Error(`no IK solution is the current pose: ${found.join(' / ')}`);
    await page.click('#ik-pick-0');
    await shot('ik-preview');
  });

  await step('a held jog stops when the window loses focus', async () => {
    await page.selectOption('#jog-step', '0');
    await page.locator('#jog-minus-0').hover();
    const before = await readJoint(0);
    await page.mouse.down();
    await page.waitForFunction((b) => parseFloat(document.querySelector('#joint-0').textContent) < b - 0.5, before, { timeout: 15000 });
    await page.evaluate(() => window.dispatchEvent(new Event('blur')));
    // The button is still held, but the jog stopped.
    await stateIs('enabled', 10000);
    await page.waitForTimeout(300);
    const stopped = await readJoint(0);
    await page.waitForTimeout(600);
    const later = await readJoint(0);
    await page.mouse.up();
    if (Math.abs(later - stopped) > 0.1) throw new Error(`J1 kept moving after the blur: ${stopped}° then ${later}°`);
    await logHas('jog stopped: the window lost focus');
  });

  const first = [20, -60, 45, 10, 30, -15];
  const second = [0, -30, 30, 0, 20, 0];
  await step('teach two waypoints', async () => {
    await page.click('#tab-programs');
    // Back to the first waypoint after the jog.
    await page.click('#tab-operate');
    for (let j = 0; j < 6; j++) await page.fill(`#movej-${j}`, String(first[j]));
    await page.click('#btn-movej');
    await page.waitForFunction((t) => t.every((deg, j) => Math.abs(parseFloat(document.querySelector(`#joint-${j}`).textContent) - deg) < 0.05), first, { timeout: 30000 });
    await page.click('#tab-programs');
    await page.click('#btn-program-new');
    await page.fill('#program-name', 'e2e-two-points');
    await page.fill('#teach-speed', '0.5');
    await page.click('#btn-teach');
    await page.click('#tab-operate');
    for (let j = 0; j < 6; j++) await page.fill(`#movej-${j}`, String(second[j]));
    await page.click('#btn-movej');
    await page.waitForFunction((t) => t.every((deg, j) => Math.abs(parseFloat(document.querySelector(`#joint-${j}`).textContent) - deg) < 0.05), second, { timeout: 30000 });
    await page.click('#tab-programs');
    await page.click('#btn-teach');
    await page.waitForSelector('#wp-row-1');
    const taught = await page.inputValue('#wp-target-0');
    if (taught.split(',').map(Number).some((v, j) => Math.abs(v - first[j]) > 0.05)) throw new Error(`waypoint 1 is ${taught}, not the pose it was taught at`);
  });

  await step('save and load the program', async () => {
    await page.click('#btn-program-save');
    await logHas('program e2e-two-points saved');
    // Load it back from the server to prove it was stored.
    await page.click('#btn-program-new');
    await page.waitForSelector('#wp-row-0', { state: 'detached' });
    await page.selectOption('#program-list', 'e2e-two-points');
    await page.click('#btn-program-load');
    await page.waitForSelector('#wp-row-1');
    await shot('programs');
  });

  /** Throws an `unavailable` error when the master answered `op` with unknown_op (it does not have it yet). */
  const unavailableIf = async (op) => {
    const refused = await page.evaluate((o) => [...document.querySelectorAll('#log li')].map((li) => li.textContent)
      .find((t) => new RegExp(`${o} #\\d+ failed: unknown_op`).test(t)), op);
    if (refused) throw Object.assign(new Error(refused), { unavailable: true });
  };
  const enabled = (id) => page.evaluate((i) => !document.querySelector(i).disabled, id);
  const buttons = async () => Object.fromEntries(await Promise.all(['run', 'pause', 'resume', 'stop']
    .map(async (b) => [b, await enabled(`#btn-program-${b}`)])));
  const programState = () => page.textContent('#program-state');
  /** Waits for the program state `want`, or for the master's refusal of `op`. */
  const programStateIs = async (want, op, timeout = 60000) => {
    // A program that stopped (a stop, a fault, a lost link) will not get there: fail at once, saying why.
    await page.waitForFunction(([w, o]) => {
      const now = document.querySelector('#program-state').textContent.trim();
      return now === w || now === 'stopped'
        || [...document.querySelectorAll('#log li')].some((li) => new RegExp(`${o} #\\d+ failed`).test(li.textContent));
    }, [want, op], { timeout, polling: 100 });
    await unavailableIf(op);
    const now = (await programState()).trim();
    if (now !== want) throw new Error(`the program is ${now}, not ${want}: ${await page.textContent('#program-status')} ${await page.textContent('#program-message')}`);
  };
  const jointsAt = (t, tol, timeout = 30000) => page.waitForFunction(([want, d]) => want.every((deg, j) => Math.abs(parseFloat(document.querySelector(`#joint-${j}`).textContent) - deg) < d), [t, tol], { timeout });

  /** Clicks a button that must be enabled now; a disabled one fails the step with the reason it shows. */
  const press = async (id) => {
    if (!(await enabled(id))) throw new Error(`${id} is disabled: ${await page.getAttribute(id, 'title')}`);
    await page.click(id);
  };

  await step('run the program and see it finish', async () => {
    await page.click('#tab-programs');
    const before = await buttons();
    if (JSON.stringify(before) !== JSON.stringify({ run: true, pause: false, resume: false, stop: false })) {
      throw new Error(`before the run the buttons are ${JSON.stringify(before)}; only Run should be enabled`);
    }
    await page.click('#btn-program-run');
    // While it runs: the progress names the waypoint, its row is highlighted, Run is off and Pause on.
    // Polled on a timer, not on frames: a starved browser draws few, and the run lasts seconds.
    await page.waitForFunction(() => document.querySelector('#program-state').textContent.trim() === 'running'
      && document.querySelector('#waypoints tr.current') && !document.querySelector('#btn-program-pause').disabled
      && document.querySelector('#btn-program-run').disabled
      || /failed/.test(document.querySelector('#program-status').textContent + [...document.querySelectorAll('#log li')].slice(0, 3).map((li) => li.textContent).join(' ')), null, { timeout: 20000, polling: 100 });
    await unavailableIf('run_program');
    const status = await page.textContent('#program-status');
    if (/not run/.test(status)) throw new Error(`run_program: ${status}`);
    console.log(`program running: ${status}`);
    await shot('program-running');
    await programStateIs('done', 'run_program');
    const index = (await page.textContent('#program-index')).trim();
    if (index !== '2 of 2') throw new Error(`done, but the progress shows waypoint ${index}`);
    // The arm went to the first waypoint and back to the second, where the program ends.
    await jointsAt(second, 0.05);
    await stateIs('enabled', 10000);
    const after = await buttons();
    if (!after.run || after.pause || after.resume || after.stop) throw new Error(`after the run the buttons are ${JSON.stringify(after)}`);
    console.log(`program done: ${await page.textContent('#program-status')}`);
    await shot('program-done');
  });

  await step('pause and resume the program', async () => {
    await page.click('#tab-programs');
    // Slowly, so that there is time to pause on the way: speed 0.1 for both waypoints.
    for (const i of [0, 1]) {
      await page.fill(`#wp-speed-${i}`, '0.1');
      await page.dispatchEvent(`#wp-speed-${i}`, 'change');
    }
    await press('#btn-program-run');
    await programStateIs('running', 'run_program', 20000);
    await press('#btn-program-pause');
    await programStateIs('paused', 'pause_program', 15000);
    // The arm decelerates on its path to the pause, then holds there, enabled.
    await stateIs('enabled', 15000);
    const paused = await buttons();
    if (JSON.stringify(paused) !== JSON.stringify({ run: false, pause: false, resume: true, stop: true })) {
      throw new Error(`paused, the buttons are ${JSON.stringify(paused)}; Resume and Stop should be enabled`);
    }
    // Paused means held: the joints stay where they are.
    await page.waitForTimeout(500);
    const held = await Promise.all([0, 1, 2, 3, 4, 5].map(readJoint));
    await page.waitForTimeout(800);
    const later = await Promise.all([0, 1, 2, 3, 4, 5].map(readJoint));
    if (held.some((v, j) => Math.abs(v - later[j]) > 0.1)) throw new Error(`paused, the arm moved from ${held} to ${later}`);
    await shot('program-paused');
    await press('#btn-program-resume');
    await programStateIs('running', 'resume_program', 15000);
    await programStateIs('done', 'resume_program', 90000);
    await jointsAt(second, 0.05);
  });

  await step('force panel: hand guide, then Position', async () => {
    await page.click('#tab-force');
    const fields = await page.evaluate(() => Object.fromEntries([...document.querySelectorAll('#panel-force input')]
      .map((i) => [i.id, [i.value, i.closest('label')?.textContent.trim()]])));
    const want = { 'hg-mass': ['10', 'Virtual mass (kg)'], 'hg-damping': ['100', 'Damping (N·s/m)'], 'hg-max-speed': ['0.25', 'Max speed (m/s)'],
      'force-setpoint': ['20', 'Force setpoint along tool z (N)'], 'force-max-speed': ['0.02', 'Max speed (m/s)'] };
    for (const [id, [value, label]] of Object.entries(want)) {
      if (!fields[id] || fields[id][0] !== value || fields[id][1] !== label) throw new Error(`#${id} is ${JSON.stringify(fields[id])}, not ${value} labelled ${label}`);
    }
    if (await enabled('#btn-position-mode')) throw new Error('Position is enabled while the arm is already in position control');
    await press('#btn-hand-guide');
    await page.waitForFunction(() => document.querySelector('#state').textContent.trim() === 'hand_guiding'
      || [...document.querySelectorAll('#log li')].some((li) => /set_mode #\d+ failed/.test(li.textContent)), null, { timeout: 15000 });
    await unavailableIf('set_mode');
    await stateIs('hand_guiding', 1000);
    await page.waitForFunction(() => document.querySelector('#mode').textContent.trim() === 'hand guide', null, { timeout: 5000 });
    await page.waitForFunction(() => Number.isFinite(parseFloat(document.querySelector('#flange-f').textContent)), null, { timeout: 5000 });
    console.log(`hand guiding: |F| ${await page.textContent('#flange-f')} N, mode ${await page.textContent('#mode')}`);
    // From one mode to another goes through Position.
    if (await enabled('#btn-force-mode') || !(await enabled('#btn-position-mode'))) throw new Error('while hand guiding, Force should be disabled and Position enabled');
    await shot('force-hand-guide');
    await press('#btn-position-mode');
    await stateIs('enabled');
    await page.waitForFunction(() => document.querySelector('#mode').textContent.trim() === 'position', null, { timeout: 5000 });
  });

  await step('emergency stop (Escape) and its alarm', async () => {
    await page.click('#tab-alarms');
    await page.keyboard.press('Escape');
    await stateIs('emergency_stop');
    await page.waitForSelector('#alarm-list .alarm-row', { timeout: 10000 });
    await shot('alarms-estop');
    // Acknowledging moves the alarms to the history and resets nothing.
    await page.click('#btn-ack-all');
    await page.waitForFunction(() => /no active alarms/.test(document.querySelector('#alarm-list').textContent), null, { timeout: 5000 });
    await page.waitForFunction(() => /acknowledged: /.test(document.querySelector('#alarm-history').textContent), null, { timeout: 5000 });
    await page.waitForTimeout(500);
    await stateIs('emergency_stop', 1000);
  });

  await step('simulator: place a table and see it', async () => {
    if (await page.isHidden('#tab-sim')) throw new Error('the simulator tab is hidden, but modarm up runs drive-sim');
    await page.click('#tab-sim');
    await page.fill('#sim-table-z', '-100');
    await page.click('#btn-sim-table');
    await page.waitForSelector('#sim-obstacles button', { timeout: 10000 });
    const listed = await page.textContent('#sim-obstacles');
    if (!/z = -100 mm/.test(listed)) throw new Error(`the obstacle list shows ${listed}`);
    await shot('simulator');
    await page.click('#sim-obstacles button');
    await page.waitForFunction(() => /no obstacles/.test(document.querySelector('#sim-obstacles').textContent), null, { timeout: 10000 });
  });

  await step('plots render', async () => {
    await page.click('#tab-plots');
    // Five charts drawn in software beside the control system: give the page time on a loaded machine.
    for (const id of ['plot-q', 'plot-dq', 'plot-tau', 'plot-ext', 'plot-force']) {
      await page.waitForSelector(`#${id} canvas`, { state: 'attached', timeout: 30000 })
        .catch((e) => { throw new Error(`#${id} has no chart: ${e.message.split('\n')[0]}`); });
    }
    await page.waitForTimeout(500);
    await shot('plots');
    // Pause freezes the charts (and the buffer the CSV is made of); the download is of what was buffered.
    await page.click('#btn-plot-pause');
    if (await page.getAttribute('#btn-plot-pause', 'aria-pressed') !== 'true') throw new Error('Pause did not press');
    const [download] = await Promise.all([page.waitForEvent('download', { timeout: 30000 }), page.click('#btn-plot-csv')]);
    await page.click('#btn-plot-pause');
    const csv = readFileSync(await download.path(), 'utf8').trim().split('\n');
    if (!csv[0].startsWith('time_s,j1_q_deg') || !csv[0].includes('flange_f_n') || csv.length < 10) throw new Error(`the CSV starts ${csv.slice(0, 2).join(' / ')} and has ${csv.length} lines`);
    console.log(`plots CSV: ${csv.length - 1} samples, ${csv[0].split(',').length} columns`);
  });

  await step('builder: start from paper-6dof, check, FK, show in 3D', async () => {
    await page.click('#tab-builder');
    await page.waitForSelector('#builder-base option[value="paper-6dof"]', { state: 'attached', timeout: 10000 });
    await page.selectOption('#builder-base', 'paper-6dof');
    await page.waitForSelector('#builder-module-0');
    await page.click('#btn-builder-check');
    await page.waitForFunction(() => /valid: 6 joints/.test(document.querySelector('#builder-result').textContent), null, { timeout: 10000 });
    await page.fill('#builder-q', '0, 0, 0, 0, 0, 0');
    await page.click('#btn-builder-fk');
    // The paper's arm at zero: a2 = 420 mm out, d4 + d6 = 530 mm up.
    await page.waitForFunction(() => /x 420\.0, y -?0\.0, z 530\.0 mm/.test(document.querySelector('#builder-result').textContent), null, { timeout: 10000 });
    await page.click('#btn-builder-view');
    await page.waitForFunction(() => /shown in 3D: 6 joints/.test(document.querySelector('#builder-result').textContent), null, { timeout: 10000 });
    await shot('builder');
  });

  await step('tablet layout keeps the emergency stop in view', async () => {
    // A tablet, upright: one column, the emergency stop still in view.
    await page.setViewportSize({ width: 820, height: 1180 });
    await page.click('#tab-operate');
    await page.waitForTimeout(300);
    const estop = await page.locator('#btn-estop').boundingBox();
    if (!estop || estop.y + estop.height > 1180) throw new Error('the emergency stop is not on screen on a tablet');
    await shot('tablet');
    await page.setViewportSize({ width: 1280, height: 800 });
  });

  await step("a viewer's move is refused", async () => {
    await page.click('#tab-users');
    await page.fill('#new-user-name', 'e2e-viewer');
    await page.fill('#new-user-password', 'viewer-pass-1');
    await page.selectOption('#new-user-role', 'viewer');
    await page.click('#btn-user-add');
    await logHas('user e2e-viewer added');
    await shot('users');
    // A second browser would cost another Chromium start on this machine: log out and in instead.
    await page.click('#btn-logout');
    await page.waitForURL(/\/login/, NAVIGATION);
    await page.fill('#login-user', 'e2e-viewer');
    await page.fill('#login-password', 'viewer-pass-1');
    await page.click('#btn-login');
    await page.waitForURL((u) => !/\/login/.test(u.pathname), NAVIGATION);
    await page.waitForFunction(() => /viewer/.test(document.querySelector('#user')?.textContent ?? ''), null, { timeout: 15000 });
    await page.waitForFunction(() => document.querySelector('#telemetry-seq')?.textContent.startsWith('#'), null, { timeout: 15000 });
    // A viewer sees the program and force controls, all of them disabled.
    await page.click('#tab-programs');
    for (const id of ['#btn-program-run', '#btn-program-pause', '#btn-program-resume', '#btn-program-stop']) {
      if (await enabled(id)) throw new Error(`${id} is enabled for a viewer`);
    }
    await page.click('#tab-force');
    for (const id of ['#btn-hand-guide', '#btn-force-mode', '#btn-position-mode']) {
      if (await enabled(id)) throw new Error(`${id} is enabled for a viewer`);
    }
    await page.click('#tab-operate');
    await page.click('#btn-movej-current');
    await page.click('#btn-movej');
    await logHas('move_j #\\d+ failed: unauthorized');
    await shot('viewer-refused');
  });
} catch (e) {
  if (failed === 0) {
    failed++;
    console.error(`console-ui failed: ${e.message}`);
    console.error(`the page showed: ${await seen()}`);
  }
}
if (pageErrors.length) console.error(`page errors seen: ${pageErrors.join(' | ')}`);
await context.close();
console.log(`console-ui: ${passed} passed, ${failed} failed`);
process.exit(failed ? 1 : 0);
