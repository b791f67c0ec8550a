// What the programs view shows and allows, from the telemetry's `program` part
// (proto::hmi::ProgramTelemetry: {name?, index, count, state, message?}) and the arm's state.
// Pure functions, so that `npm test` can check them without a browser.

/** Program states in which the master is still working through the waypoints. */
const ACTIVE = new Set(['running', 'paused']);

/** Whether a program is running or paused (and so may be stopped, and no other run). */
export function programActive(program) {
  return !!program && ACTIVE.has(program.state);
}

/**
 * Which of Run, Pause, Resume and Stop make sense now, and for each one that does not, why.
 * `ctx`: {canOperate, linkUp, state (operator state), program (telemetry part or null),
 * waypointCount (of the program in the editor)}.
 */
export function programControls(ctx) {
  const { canOperate, linkUp, state, program, waypointCount } = ctx;
  const why = {};
  const off = (reason) => ({ run: false, pause: false, resume: false, stop: false, why: { run: reason, pause: reason, resume: reason, stop: reason } });
  if (!canOperate) return off('a viewer sees the program but cannot run it');
  if (!linkUp) return off('the master link is down');
  const active = programActive(program);
  const run = !active && state === 'enabled' && waypointCount > 0;
  if (!run) {
    if (active) why.run = `a program is ${program.state}; stop it first`;
    else if (waypointCount <= 0) why.run = 'teach or load waypoints first';
    else if (state === 'moving') why.run = 'the arm is moving; wait for it or stop it';
    else if (state === 'disabled') why.run = 'the drives are disabled; enable them first';
    else why.run = `the arm is ${state}; it runs programs only when enabled`;
  }
  const pause = active && program.state === 'running';
  if (!pause) why.pause = active ? 'the program is already paused' : 'no program is running';
  // The master holds a paused program enabled once the arm stands; until then it is still
  // decelerating to its pause (moving), and from a stop the program has ended anyway.
  const resume = active && program.state === 'paused' && state === 'enabled';
  if (!resume) {
    if (!active || program.state !== 'paused') why.resume = 'no program is paused';
    else if (state === 'moving') why.resume = 'the arm is still decelerating to its pause';
    else why.resume = `the arm is ${state}; reset and enable it first`;
  }
  const stop = active;
  if (!stop) why.stop = 'no program is running or paused';
  return { run, pause, resume, stop, why };
}

/**
 * The progress display: `text` (one line a person reads), `state`, `index` (1-based waypoint
 * shown, or null), `count`, `fraction` (0–1 of the waypoints reached), `current` (0-based row to
 * highlight, or null) and `message` (why it ended, when it ended otherwise than done).
 */
export function programProgress(program) {
  if (!program) {
    return { text: 'no program run yet', state: null, index: null, count: null, fraction: 0, current: null, message: '' };
  }
  const { count, state } = program;
  const name = program.name ? `${program.name}: ` : '';
  const index = Math.min(Math.max(0, program.index | 0), count);
  const at = Math.min(index + 1, count);
  const message = program.message || '';
  let text;
  let current = null;
  let shown = at;
  let reached = index;
  switch (state) {
    case 'running':
      text = `${name}running, moving to waypoint ${at} of ${count}`;
      current = index < count ? index : null;
      break;
    case 'paused':
      text = `${name}paused on the way to waypoint ${at} of ${count}; Resume goes on, Stop ends it`;
      current = index < count ? index : null;
      break;
    case 'done':
      text = `${name}done: all ${count} waypoints reached`;
      shown = count;
      reached = count;
      break;
    case 'stopped':
      // Why it stopped is the master's message, shown beside this line.
      text = `${name}stopped before waypoint ${at} of ${count}`;
      current = index < count ? index : null;
      break;
    default:
      text = `${name}${state} at waypoint ${at} of ${count}`;
  }
  return { text, state, index: shown, count, fraction: count > 0 ? reached / count : 0, current, message };
}

/**
 * Whether the program in the editor is the one the telemetry speaks of, so that its rows may be
 * highlighted: the same name (when the master knows one) and the same number of waypoints.
 */
export function editorShowsRun(program, editorName, waypointCount) {
  if (!program) return false;
  if (program.count !== waypointCount) return false;
  return program.name === undefined || program.name === null || program.name === editorName;
}
