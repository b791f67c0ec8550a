// node --test: the force panel's logic (src/force.js).
import test from 'node:test';
import assert from 'node:assert/strict';
import { modeArgs, modeControls, currentMode, wrenchSummary, HAND_GUIDE_PARAMS, FORCE_PARAMS } from '../src/force.js';

const defaults = (spec) => Object.fromEntries(spec.map((p) => [p.key, String(p.value)]));

test('the documented defaults make the documented set_mode requests', () => {
  assert.deepEqual(modeArgs('hand_guide', defaults(HAND_GUIDE_PARAMS)),
    { mode: 'hand_guide', params: { virtual_mass_kg: 10, damping_ns_per_m: 100, max_speed_m_s: 0.25 } });
  assert.deepEqual(modeArgs('force', defaults(FORCE_PARAMS)),
    { mode: 'force', params: { setpoint_n: 20, max_speed_m_s: 0.02 } });
  assert.deepEqual(modeArgs('position'), { mode: 'position' });
});

test('a parameter that is not a usable number is named and nothing is sent', () => {
  const hg = defaults(HAND_GUIDE_PARAMS);
  assert.throws(() => modeArgs('hand_guide', { ...hg, virtual_mass_kg: '' }), /Virtual mass \(kg\) needs a number/);
  assert.throws(() => modeArgs('hand_guide', { ...hg, damping_ns_per_m: 'lots' }), /Damping \(N·s\/m\) needs a number/);
  assert.throws(() => modeArgs('hand_guide', { ...hg, max_speed_m_s: '-0.1' }), /Max speed \(m\/s\) must be above 0/);
  const f = defaults(FORCE_PARAMS);
  assert.throws(() => modeArgs('force', { ...f, setpoint_n: '0' }), /Force setpoint along tool z \(N\) must be above 0/);
  assert.equal(modeArgs('force', { ...f, setpoint_n: ' 35.5 ' }).params.setpoint_n, 35.5);
  assert.throws(() => modeArgs('fly', {}), /unknown mode fly/);
});

test('modes are entered from enabled, and Position is always there to leave them', () => {
  const op = { canOperate: true, linkUp: true, state: 'enabled', mode: 'position' };
  assert.deepEqual(pick(modeControls(op)), { handGuide: true, force: true, position: false });
  // One mode to another goes through position, as the master has it.
  const guiding = modeControls({ ...op, state: 'hand_guiding', mode: 'hand_guide' });
  assert.deepEqual(pick(guiding), { handGuide: false, force: false, position: true });
  assert.match(guiding.why.force, /Position first/);
  assert.match(modeControls({ ...op, state: 'moving' }).why.handGuide, /moving/);
  // Even in a stop, a mode other than position can be left.
  assert.deepEqual(pick(modeControls({ ...op, state: 'protective_stop', mode: 'force' })), { handGuide: false, force: false, position: true });
  assert.match(modeControls({ ...op, state: 'disabled' }).why.handGuide, /enable the drives/);
  assert.deepEqual(pick(modeControls({ ...op, canOperate: false, state: 'hand_guiding' })), { handGuide: false, force: false, position: false });
  assert.match(modeControls({ ...op, linkUp: false }).why.position, /link/);
});

test('the mode comes from the telemetry, or from the state when the master sends no force part', () => {
  assert.equal(currentMode({ state: 'enabled', force: { mode: 'force', wrench: [0, 0, 0, 0, 0, 0] } }), 'force');
  assert.equal(currentMode({ state: 'hand_guiding' }), 'hand_guide');
  assert.equal(currentMode({ state: 'force_control' }), 'force');
  assert.equal(currentMode({ state: 'enabled' }), 'position');
  assert.equal(currentMode(null), 'position');
});

test('the wrench gives |F| and |T|', () => {
  const w = wrenchSummary([3, 0, -4, 0, 1, 0]);
  assert.equal(w.force, 5);
  assert.equal(w.torque, 1);
  assert.equal(w.fz, -4);
  assert.equal(wrenchSummary([1, 2, 3]), null);
  assert.equal(wrenchSummary(undefined), null);
});

function pick(c) {
  return { handGuide: c.handGuide, force: c.force, position: c.position };
}
