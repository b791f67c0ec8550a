// The force panel's logic: the set_mode requests with their parameters, which mode buttons make
// sense, and the flange wrench from the telemetry's `force` part (proto::hmi::ForceTelemetry:
// {mode, wrench: [fx, fy, fz, tx, ty, tz] base frame N and N·m, setpoint_n?}).
// Pure functions, so that `npm test` can check them without a browser.

/** Hand guiding's parameters: the set_mode key, the field's element id, label, unit and default. */
export const HAND_GUIDE_PARAMS = [
  { key: 'virtual_mass_kg', id: 'hg-mass', label: 'Virtual mass', unit: 'kg', value: 10 },
  { key: 'damping_ns_per_m', id: 'hg-damping', label: 'Damping', unit: 'N·s/m', value: 100 },
  { key: 'max_speed_m_s', id: 'hg-max-speed', label: 'Max speed', unit: 'm/s', value: 0.25 },
];
/** Force mode's parameters, their units and defaults. */
export const FORCE_PARAMS = [
  { key: 'setpoint_n', id: 'force-setpoint', label: 'Force setpoint along tool z', unit: 'N', value: 20 },
  { key: 'max_speed_m_s', id: 'force-max-speed', label: 'Max speed', unit: 'm/s', value: 0.02 },
];

/** How a mode is named on screen. */
export const MODE_NAMES = { position: 'position', hand_guide: 'hand guide', force: 'force' };

/**
 * The `set_mode` arguments for `mode` from the raw field texts `fields` ({key: text}); throws an
 * Error that names the field and what it needs when one is not a usable number.
 */
export function modeArgs(mode, fields = {}) {
  if (mode === 'position') return { mode: 'position' };
  const spec = mode === 'hand_guide' ? HAND_GUIDE_PARAMS : mode === 'force' ? FORCE_PARAMS : null;
  if (!spec) throw new Error(`unknown mode ${mode}; choose hand_guide, force or position`);
  const params = {};
  for (const p of spec) {
    const text = String(fields[p.key] ?? '').trim();
    const v = Number(text);
    if (text === '' || !Number.isFinite(v)) throw new Error(`${p.label} (${p.unit}) needs a number, e.g. ${p.value}`);
    // Every parameter is a size (the setpoint is the force the tool presses with along its z);
    // the upper limits are the master's, and its refusal names them.
    if (v <= 0) throw new Error(`${p.label} (${p.unit}) must be above 0, e.g. ${p.value}`);
    params[p.key] = v;
  }
  return { mode, params };
}

/** The mode the arm is in: the telemetry's, or read from the operator state when it has none. */
export function currentMode(telemetry) {
  if (telemetry?.force?.mode) return telemetry.force.mode;
  if (telemetry?.state === 'hand_guiding') return 'hand_guide';
  if (telemetry?.state === 'force_control') return 'force';
  return 'position';
}


/**
 * Which mode buttons make sense, and why not for the others.
 * `ctx`: {canOperate, linkUp, state, mode}.
 */
export function modeControls(ctx) {
  const { canOperate, linkUp, state, mode } = ctx;
  if (!canOperate || !linkUp) {
    const reason = canOperate ? 'the master link is down' : 'a viewer cannot change the mode';
    return { handGuide: false, force: false, position: false, why: { handGuide: reason, force: reason, position: reason } };
  }
  const why = {};
  // The master starts a mode only from enabled, still and in position control (another
  // mode is left with Position first; its parameters change by leaving and entering again).
  const inMode = state === 'hand_guiding' || state === 'force_control';
  const enter = state === 'enabled' && mode === 'position';
  if (!enter) {
    if (inMode || mode !== 'position') why.handGuide = 'leave the current mode with Position first';
    else if (state === 'disabled') why.handGuide = 'enable the drives first';
    else if (state === 'moving') why.handGuide = 'the arm is moving; wait for it or stop it';
    else why.handGuide = `the arm is ${state}; modes start only when it is enabled`;
    why.force = why.handGuide;
  }
  // Leaving a force mode is never held back while the link is up.
  const position = mode !== 'position' || state === 'hand_guiding' || state === 'force_control';
  if (!position) why.position = 'the arm is already in position control';
  return { handGuide: enter, force: enter, position, why };
}

/** The wrench as the panel shows it: |F| (N), |T| (N·m) and the six components. */
export function wrenchSummary(wrench) {
  if (!Array.isArray(wrench) || wrench.length !== 6 || wrench.some((v) => typeof v !== 'number')) return null;
  const [fx, fy, fz, tx, ty, tz] = wrench;
  return { force: Math.hypot(fx, fy, fz), torque: Math.hypot(tx, ty, tz), fx, fy, fz, tx, ty, tz };
}
