// Live time series of the joints (uPlot): positions, velocities, torques and external torques,
// the last WINDOW_S seconds, with pause and CSV download of what is buffered.
import uPlot from 'uplot';

const WINDOW_S = 20;
const DEG = 180 / Math.PI;
const GREYS = ['#000000', '#555555', '#888888', '#222222', '#666666', '#999999', '#333333', '#777777'];
const DASH = [[], [], [], [6, 3], [6, 3], [6, 3], [2, 2], [2, 2]];

const SERIES = [
  { key: 'q', el: 'plot-q', title: 'Joint position (°)', get: (j) => j.q * DEG },
  { key: 'dq', el: 'plot-dq', title: 'Joint velocity (°/s)', get: (j) => j.dq * DEG },
  { key: 'tau', el: 'plot-tau', title: 'Joint torque (N·m)', get: (j) => j.tau },
  { key: 'tau_ext', el: 'plot-ext', title: 'External torque (N·m)', get: (j) => j.tau_ext },
];

export class Plots {
  constructor($) {
    this.$ = $;
    this.names = [];
    this.time = [];
    this.data = Object.fromEntries(SERIES.map((s) => [s.key, []]));
    this.plots = null;
    this.paused = false;
    this.visible = false;
    this.lastDraw = 0;
  }

  /** Sets the joint names (and so the number of lines); clears the buffer. */
  setJoints(names) {
    if (names.join() === this.names.join()) return;
    this.names = names;
    this.time = [];
    for (const s of SERIES) this.data[s.key] = names.map(() => []);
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

  create() {
    const width = Math.max(300, this.$('plot-q').clientWidth || 500);
    this.plots = SERIES.map((s) => {
      const host = this.$(s.el);
      host.textContent = '';
      const opts = {
        title: s.title,
        width,
        height: 150,
        scales: { x: { time: false } },
        axes: [{ label: 't (s)' }, {}],
        legend: { live: false },
        series: [{ label: 't (s)' }, ...this.names.map((n, i) => ({ label: n, stroke: GREYS[i % 8], dash: DASH[i % 8], width: 1.4 }))],
      };
      return new uPlot(opts, [[], ...this.names.map(() => [])], host);
    });
  }

  /** Adds one telemetry sample. */
  push(t) {
    if (this.paused || !this.names.length) return;
    this.time.push(t.time);
    for (const s of SERIES) {
      this.names.forEach((_, i) => { this.data[s.key][i].push(t.joints[i] ? s.get(t.joints[i]) : null); });
    }
    const cutoff = t.time - WINDOW_S;
    let drop = 0;
    while (drop < this.time.length && this.time[drop] < cutoff) drop++;
    if (drop) {
      this.time.splice(0, drop);
      for (const s of SERIES) for (const a of this.data[s.key]) a.splice(0, drop);
    }
    this.draw(false);
  }

  draw(force) {
    if (!this.visible || !this.plots) return;
    const now = performance.now();
    // Ten redraws a second is live enough and keeps a software-rendered browser light.
    if (!force && now - this.lastDraw < 100) return;
    this.lastDraw = now;
    const t0 = this.time.length ? this.time[this.time.length - 1] : 0;
    const x = this.time.map((t) => t - t0);
    SERIES.forEach((s, k) => this.plots[k].setData([x, ...this.data[s.key]]));
  }

  setPaused(paused) {
    this.paused = paused;
    if (!paused) this.draw(true);
  }

  /** The buffered samples as CSV: time and every series of every joint. */
  csv() {
    const header = ['time_s'];
    for (const s of SERIES) for (const n of this.names) header.push(`${n}_${s.key}${s.key === 'q' ? '_deg' : s.key === 'dq' ? '_deg_s' : '_nm'}`);
    const rows = [header.join(',')];
    this.time.forEach((t, r) => {
      const row = [t.toFixed(4)];
      for (const s of SERIES) for (const a of this.data[s.key]) row.push(a[r] == null ? '' : a[r].toFixed(5));
      rows.push(row.join(','));
    });
    return rows.join('\n') + '\n';
  }
}
