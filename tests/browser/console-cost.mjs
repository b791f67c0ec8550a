// Measures what the console page costs Chromium (headless, software WebGL) against a running
// `modarm up`: 20 s with the arm still and telemetry live, then three MoveJ.
// Usage: node tests/browser/console-cost.mjs CONSOLE_URL ADMIN_PASSWORD [FRAMES_PER_S]
// Reads the Chromium processes' CPU time from /proc (Linux only). Prints figures, asserts nothing.
import { chromium } from 'playwright-core';
import { execSync } from 'node:child_process';

const [url, password, fps] = process.argv.slice(2);
if (!url || !password) {
  console.error('usage: node console-cost.mjs CONSOLE_URL ADMIN_PASSWORD [FRAMES_PER_S]');
  process.exit(2);
}
const base = url.replace(/\/$/, '');
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  headless: true,
  args: ['--no-sandbox', '--enable-unsafe-swiftshader', '--use-angle=swiftshader'],
});
const page = await browser.newPage({ viewport: { width: 1280, height: 800 } });
/** CPU time (s) of every headless Chromium process now. */
const cpu = () => Number(execSync(
  "for p in $(pgrep -f 'chromium.*--headless'); do awk '{print $14+$15}' /proc/$p/stat 2>/dev/null; done | paste -sd+ | bc",
).toString()) / 100;
const seq = () => page.evaluate(() => Number(document.querySelector('#telemetry-seq').textContent.slice(1)));
const frames = () => page.evaluate(() => window.modarmView.frames());

await page.goto(`${base}/login`);
await page.fill('#login-user', 'admin');
await page.fill('#login-password', password);
await page.click('#btn-login');
await page.waitForFunction(() => document.querySelector('#telemetry-seq')?.textContent.startsWith('#'), null, { timeout: 30000 });
if (fps) await page.selectOption('#view-fps', fps);
await page.waitForTimeout(3000);

const [c0, s0, f0] = [cpu(), await seq(), await frames()];
await page.waitForTimeout(20000);
const [c1, s1, f1] = [cpu(), await seq(), await frames()];
console.log(`arm still, telemetry live: ${((c1 - c0) / 20 * 100).toFixed(1)} % of one core over 20 s; `
  + `${((s1 - s0) / 20).toFixed(1)} telemetry/s reached the page; ${f1 - f0} frames drawn`);

await page.click('#btn-enable');
await page.waitForFunction(() => document.querySelector('#state').textContent === 'enabled', null, { timeout: 15000 });
const t0 = Date.now();
const [c2, f2] = [cpu(), await frames()];
for (const target of [[40, -40, 30, 20, 20, 10], [-40, -70, 60, -20, 40, -10], [0, -45, 45, 0, 30, 0]]) {
  for (let j = 0; j < 6; j++) await page.fill(`#movej-${j}`, String(target[j]));
  await page.fill('#movej-speed', '0.3');
  await page.click('#btn-movej');
  await page.waitForFunction((t) => t.every((d, j) => Math.abs(parseFloat(document.querySelector(`#joint-${j}`).textContent) - d) < 0.1), target, { timeout: 60000 });
}
const dt = (Date.now() - t0) / 1000;
console.log(`arm moving (three MoveJ, ${dt.toFixed(1)} s): ${((cpu() - c2) / dt * 100).toFixed(1)} % of one core; `
  + `${(((await frames()) - f2) / dt).toFixed(1)} frames/s`);
await page.click('#btn-disable');
await browser.close();
