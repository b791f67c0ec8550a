// node --test: the programs view's logic (src/program.js).
import test from 'node:test';
import assert from 'node:assert/strict';
import { programControls, programProgress, editorShowsRun, programActive } from '../src/program.js';

const operator = { canOperate: true, linkUp: true, state: 'enabled', program: null, waypointCount: 2 };

test('run needs an operator, the link, an enabled arm, waypoints and no program under way', () => {
  assert.deepEqual(pick(programControls(operator)), { run: true, pause: false, resume: false, stop: false });
  const viewer = programControls({ ...operator, canOperate: false });
  assert.deepEqual(pick(viewer), { run: false, pause: false, resume: false, stop: false });
  assert.match(viewer.why.run, /viewer/);
  assert.match(programControls({ ...operator, linkUp: false }).why.run, /link/);
  assert.match(programControls({ ...operator, waypointCount: 0 }).why.run, /teach or load/);
  assert.match(programControls({ ...operator, state: 'disabled' }).why.run, /enable/);
  assert.match(programControls({ ...operator, state: 'protective_stop' }).why.run, /protective_stop/);
  assert.equal(programControls({ ...operator, state: 'moving' }).run, false);
  // A finished or stopped program may be run again.
  for (const state of ['done', 'stopped']) {
    assert.equal(programControls({ ...operator, program: { index: 2, count: 2, state } }).run, true, state);
  }
});

test('pause while running, resume while paused, stop while either', () => {
  const running = programControls({ ...operator, state: 'moving', program: { index: 0, count: 2, state: 'running' } });
  assert.deepEqual(pick(running), { run: false, pause: true, resume: false, stop: true });
  assert.match(running.why.run, /running; stop it first/);
  const paused = programControls({ ...operator, program: { index: 1, count: 2, state: 'paused' } });
  assert.deepEqual(pick(paused), { run: false, pause: false, resume: true, stop: true });
  // Still decelerating to the pause: the master would answer busy, so Resume waits.
  const stopping = programControls({ ...operator, state: 'moving', program: { index: 1, count: 2, state: 'paused' } });
  assert.deepEqual(pick(stopping), { run: false, pause: false, resume: false, stop: true });
  assert.match(stopping.why.resume, /decelerating/);
  // A paused program does not go on from a stop: the arm needs a reset first.
  const stopped = programControls({ ...operator, state: 'protective_stop', program: { index: 1, count: 2, state: 'paused' } });
  assert.deepEqual(pick(stopped), { run: false, pause: false, resume: false, stop: true });
  assert.match(stopped.why.resume, /reset/);
  assert.equal(programActive({ state: 'done' }), false);
});

test('progress says where the program is and which row is current', () => {
  assert.equal(programProgress(null).text, 'no program run yet');
  const r = programProgress({ name: 'pick', index: 1, count: 3, state: 'running' });
  assert.equal(r.text, 'pick: running, moving to waypoint 2 of 3');
  assert.deepEqual([r.index, r.count, r.current], [2, 3, 1]);
  assert.ok(Math.abs(r.fraction - 1 / 3) < 1e-12);
  const p = programProgress({ index: 0, count: 2, state: 'paused' });
  assert.match(p.text, /^paused on the way to waypoint 1 of 2/);
  assert.equal(p.current, 0);
  const d = programProgress({ name: 'pick', index: 3, count: 3, state: 'done' });
  assert.equal(d.text, 'pick: done: all 3 waypoints reached');
  assert.deepEqual([d.index, d.fraction, d.current], [3, 1, null]);
  const s = programProgress({ name: 'pick', index: 1, count: 3, state: 'stopped', message: 'protective stop: collision on j2' });
  assert.equal(s.text, 'pick: stopped before waypoint 2 of 3');
  assert.equal(s.message, 'protective stop: collision on j2');
  assert.equal(s.current, 1);
});

test('rows are highlighted only for the program that runs', () => {
  const run = { name: 'pick', index: 0, count: 2, state: 'running' };
  assert.equal(editorShowsRun(run, 'pick', 2), true);
  assert.equal(editorShowsRun(run, 'place', 2), false);
  assert.equal(editorShowsRun(run, 'pick', 3), false);
  assert.equal(editorShowsRun({ index: 0, count: 2, state: 'running' }, 'any', 2), true);
  assert.equal(editorShowsRun(null, 'pick', 2), false);
});

function pick(c) {
  return { run: c.run, pause: c.pause, resume: c.resume, stop: c.stop };
}
