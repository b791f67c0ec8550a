// Live time series (uPlot): per joint the positions, velocities, torques and external torques,
// and the flange force (|F|, Fx, Fy, Fz and the force setpoint) from the telemetry's force part;
// the last WINDOW_S seconds, with pause and CSV download of what is buffered.
import uPlot from 'uplot';

const WINDOW_S = 20;
/** Least time between two redraws of the charts, ms. */
const REDRAW_MS = 200;
const DEG = 180 / Math.PI;
const GREYS = ['#000000', '#555555', '#888888', '#222222', '#666666', '#999999', '#333333', '#777777'];
const DASH = [[], [], [], [6, 3], [6, 3], [6, 3], [2, 2], [2, 2]];

/** Per-joint charts: one line per joint. */
const JOINT_SERIES = [
  { key: 'q', el: 'plot-q', title: 'Joint position (°)', unit: 'deg', get: (j) => j.q * DEG },
  { key: 'dq', el: 'plot-dq', title: 'Joint velocity (°/s)', unit: 'deg_s', get: (j) => j.dq * DEG },
  { key: 'tau', el: 'plot-tau', title: 'Joint torque (N·m)', unit: 'nm', get: (j) => j.tau },
  { key: 'tau_ext', el: 'plot-ext', title: 'External torque (N·m)', unit: 'nm', get: (j) => j.tau_ext },
];

/** The flange force chart: fixed lines from the telemetry's force part (empty while it has none). */
const FORCE_LINES = [
  { label: '|F|', csv: 'flange_f_n', get: (f) => Math.hypot(f.wrench[0], f.wrench[1], f.wrench[2]) },
  { label: 'Fx', csv: 'flange_fx_n', get: (f) => f.wrench[0] },
  { label: 'Fy', csv: 'flange_fy_n', get: (f) => f.wrench[1] },
  { label: 'Fz', csv: 'flange_fz_n', get: (f) => f.wrench[2] },
  { label: 'setpoint', csv: 'force_setpoint_n', get: (f) => (Number.isFinite(f.setpoint_n) ? f.setpoint_n : null) },
];
const FORCE_CHART = { key: 'force', el: 'plot-force', title: 'Flange force, base frame (N)' };

export class Plots {
  constructor($) {
    this.$ = $;
    this.names = [];
    this.time = [];
    this.data = this.empty([]);
    this.plots = null;
    this.paused = false;
    this.visible = false;
    this.lastDraw = 0;
  }

  /** Empty buffers: per joint chart one array per joint, for the force chart one per line. */
  empty(names) {
    const data = Object.fromEntries(JOINT_SERIES.map((s) => [s.key, names.map(() => [])]));
    data.force = FORCE_LINES.map(() => []);
    return data;
  }

  /** Sets the joint names (and so the number of lines); clears the buffer. */
  setJoints(names) {
    if (names.join() === this.names.join()) return;
    this.names = names;
    this.time = [];
    this.data = this.empty(names);
    this.destroy();
  }

  destroy() {
    if (this.plots) for (const p of this.plots) p.destroy();
    this.plots = null;
  }

  /** Called when the plots tab is shown or hidden: uPlot needs a visible container to size. */
  show(visible) {
    this.visible = visible;
    if (visible && !this.plots) this.create();
    if (visible) this.draw(true);
  }

  /** The charts in drawing order, each with its element, title and line labels. */
  charts() {
    return [
      ...JOINT_SERIES.map((s) => ({ key: s.key, el: s.el, title: s.title, labels: this.names })),
      { ...FORCE_CHART, labels: FORCE_LINES.map((l) => l.label) },
    ];
  }

  create() {
    const width = Math.max(300, this.$('plot-q').clientWidth || 500);
    this.plots = this.charts().map((c) => {
      const host = this.$(c.el);
      host.textContent = '';
      const opts = {
        title: c.title,
        width,
        height: 150,
        scales: { x: { time: false } },
        axes: [{ label: 't (s)' }, {}],
        legend: { live: false },
        series: [{ label: 't (s)' }, ...c.labels.map((n, i) => ({ label: n, stroke: GREYS[i % 8], dash: DASH[i % 8], width: 1.4 }))],
      };
      return new uPlot(opts, [[], ...c.labels.map(() => [])], host);
    });
  }

  /** Adds one telemetry sample. */
  push(t) {
    if (this.paused || !this.names.length) return;
    this.time.push(t.time);
    for (const s of JOINT_SERIES) {
      this.names.forEach((_, i) => { this.data[s.key][i].push(t.joints[i] ? s.get(t.joints[i]) : null); });
    }
    const f = t.force && Array.isArray(t.force.wrench) && t.force.wrench.length === 6 ? t.force : null;
    FORCE_LINES.forEach((l, i) => this.data.force[i].push(f ? l.get(f) : null));
    const cutoff = t.time - WINDOW_S;
    let drop = 0;
    while (drop < this.time.length && this.time[drop] < cutoff) drop++;
    if (drop) {
      this.time.splice(0, drop);
      for (const lines of Object.values(this.data)) for (const a of lines) a.splice(0, drop);
    }
    this.draw(false);
  }

  draw(force) {
    if (!this.visible || !this.plots) return;
    const now = performance.now();
    // Five redraws a second is live enough for a 20 s window (a pixel is about 35 ms) and keeps
    // five charts light in a software-rendered browser beside the control system.
    if (!force && now - this.lastDraw < REDRAW_MS) return;
    this.lastDraw = now;
    const t0 = this.time.length ? this.time[this.time.length - 1] : 0;
    const x = this.time.map((t) => t - t0);
    this.charts().forEach((c, k) => this.plots[k].setData([x, ...this.data[c.key]]));
  }

  setPaused(paused) {
    this.paused = paused;
    if (!paused) this.draw(true);
  }

  /** The buffered samples as CSV: time, every series of every joint, then the flange force. */
  csv() {
    const header = ['time_s'];
    for (const s of JOINT_SERIES) for (const n of this.names) header.push(`${n}_${s.key}_${s.unit}`);
    for (const l of FORCE_LINES) header.push(l.csv);
    const columns = [...JOINT_SERIES.flatMap((s) => this.data[s.key]), ...this.data.force];
    const rows = [header.join(',')];
    this.time.forEach((t, r) => {
      const row = [t.toFixed(4)];
      for (const a of columns) row.push(a[r] == null ? '' : a[r].toFixed(5));
      rows.push(row.join(','));
    });
    return rows.join('\n') + '\n';
  }
}
