// Drives the console in real Chromium: log in (a wrong password first), enable, MoveJ in
// degrees, and watch the readouts arrive; then a viewer logs in and its move is refused.
// Usage: node console.mjs SCREENSHOT_PATH, then the console's URL as one line on stdin;
// MODARM_CONSOLE_USER and MODARM_CONSOLE_PASSWORD name the login (default admin and
// the tests' MODARM_ADMIN_PASSWORD).
//
// Chromium is started before the URL is read, so that its start-up (a second of
// both cores) is over before the control system under test is started.
import { chromium } from 'playwright-core';
import { mkdtempSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { join } from 'node:path';
import { createInterface } from 'node:readline';

const [shot] = process.argv.slice(2);
const target = [20, -60, 45, 10, 30, -15];
const user = process.env.MODARM_CONSOLE_USER || 'admin';
const password = process.env.MODARM_CONSOLE_PASSWORD || process.env.MODARM_ADMIN_PASSWORD || '';

const browser = await chromium.launchPersistentContext(mkdtempSync(join(tmpdir(), 'modarm-chromium-')), {
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  headless: true,
  viewport: { width: 1280, height: 800 },
  args: ['--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync'],
});
const fail = async (msg) => {
  console.error(`console test failed: ${msg}`);
  // What the page showed when it failed: state, link, faults, joints and the log.
  const seen = await page.evaluate(() => {
    const text = (sel) => document.querySelector(sel)?.textContent.trim() ?? '(missing)';
    const joints = [0, 1, 2, 3, 4, 5].map((j) => text(`#joint-${j}`)).join(' | ');
    const log = [...document.querySelectorAll('#log li')].slice(-12).map((li) => li.textContent.trim());
    return `state ${text('#state')}; link ${text('#link')}; faults ${text('#faults')}; `
      + `telemetry ${text('#telemetry-seq')}; joints ${joints}\nlog:\n  ${log.join('\n  ')}`;
  }).catch((e) => `(page not readable: ${e.message})`);
  console.error(`the page showed: ${seen}`);
  if (shot) await page.screenshot({ path: shot }).catch(() => {});
  await browser.close();
  process.exit(1);
};
const page = browser.pages()[0] ?? await browser.newPage();
page.on('pageerror', (e) => console.error(`page error: ${e.message}`));
await page.goto('about:blank');
console.log('browser ready');
const lines = createInterface({ input: process.stdin });
const url = (await lines[Symbol.asyncIterator]().next()).value?.trim();
lines.close();
if (!url) await fail('no console URL on stdin');
try {
  // Not logged in: the console sends the browser to its login page.
  await page.goto(url);
  await page.waitForURL(/\/login$/, { timeout: 10000 });
  await page.fill('#login-user', user);
  await page.fill('#login-password', `${password}-wrong`);
  await page.click('#btn-login');
  await page.waitForFunction(() => document.querySelector('#login-error')?.textContent.includes('wrong'), null, { timeout: 10000 });
  console.log(`wrong password refused: ${(await page.textContent('#login-error')).trim()}`);
  await page.fill('#login-password', password);
  await page.click('#btn-login');
  await page.waitForURL((u) => u.pathname === '/', { timeout: 10000 });
  console.log(`logged in as ${user}`);
  await page.waitForFunction(() => document.querySelector('#state')?.textContent.trim().toLowerCase() === 'disabled', null, { timeout: 20000 });
  await page.click('#btn-enable');
  await page.waitForFunction(() => document.querySelector('#state')?.textContent.trim().toLowerCase() === 'enabled', null, { timeout: 15000 });
  for (let j = 0; j < target.length; j++) {
    await page.fill(`#movej-${j}`, String(target[j]));
  }
  await page.fill('#movej-speed', '0.5');
  await page.click('#btn-movej');
  await page.waitForFunction((t) => t.every((deg, j) => {
    const text = document.querySelector(`#joint-${j}`)?.textContent ?? '';
    const v = parseFloat(text.replace(/[^0-9.eE+\-]/g, ''));
    return Math.abs(v - deg) < 0.02;
  }), target, { timeout: 30000 });
  const shown = await Promise.all(target.map((_, j) => page.textContent(`#joint-${j}`)));
  const tcp = await Promise.all(['x', 'y', 'z'].map((k) => page.textContent(`#tcp-${k}`)));
  console.log(`joints shown: ${shown.join(' | ')}; tcp mm: ${tcp.join(' | ')}`);
  if (shot) await page.screenshot({ path: shot });

  // A viewer: the administrator creates one, logs out, and the viewer logs in at /login.
  const created = await page.evaluate(async () => (await fetch('/api/users', {
    method: 'POST',
    headers: { 'Content-Type': 'application/json' },
    body: JSON.stringify({ user: 'e2e-viewer', password: 'e2e-viewer-pw', role: 'viewer' }),
  })).status);
  if (created !== 201) throw new Error(`creating the viewer answered HTTP ${created}`);
  await page.evaluate(() => fetch('/api/logout', { method: 'POST' }));
  await page.goto(url);
  await page.waitForURL(/\/login$/, { timeout: 10000 });
  await page.fill('#login-user', 'e2e-viewer');
  await page.fill('#login-password', 'e2e-viewer-pw');
  await page.click('#btn-login');
  await page.waitForURL((u) => u.pathname === '/', { timeout: 10000 });
  // The viewer's browser, with its own session cookie, asks for a move on a WebSocket
  // of its own: the console refuses it itself, and the arm stays where it is.
  const refusal = await page.evaluate(() => new Promise((resolve, reject) => {
    const ws = new WebSocket(`ws://${location.host}/ws`);
    const timer = setTimeout(() => reject(new Error('no answer to the viewer\'s move_j within 10 s')), 10000);
    ws.onmessage = (ev) => {
      const m = JSON.parse(ev.data);
      if (m.type === 'welcome') {
        ws.send(JSON.stringify({ type: 'request', id: 1, op: 'move_j', args: { target: [0, 0, 0, 0, 0, 0], speed: 0.5 } }));
      } else if (m.type === 'response' && m.id === 1) {
        clearTimeout(timer);
        ws.close();
        resolve({ role: 'viewer', ok: m.ok, code: m.error?.code, message: m.error?.message });
      }
    };
    ws.onerror = () => reject(new Error('the viewer\'s WebSocket failed'));
  }));
  if (refusal.ok !== false || refusal.code !== 'unauthorized') {
    throw new Error(`the viewer's move_j was not refused: ${JSON.stringify(refusal)}`);
  }
  console.log(`viewer's move refused: ${refusal.message}`);
  const still = await page.evaluate(async () => (await (await fetch('/api/state')).json()).joints.map((j) => j.q * 180 / Math.PI));
  if (!target.every((deg, j) => Math.abs(still[j] - deg) < 0.05)) {
    throw new Error(`the arm moved after the viewer's refused move: ${still}`);
  }
} catch (e) {
  await fail(e.message);
}
await browser.close();
process.exit(0);
