//! Collision detection: the external torque per joint from the torque sensors and the arm's model, against per-joint thresholds.
//!
//! Pure: no tokio, no allocation in [`CollisionDetector::update`]. The
//! external torque is estimated by a De Luca momentum observer on the
//! measured motion, with the `kinematics` crate's RNEA and the catalog
//! payload: the measured joint torque less what the arm's own motion and
//! gravity explain, low-pass filtered by the observer's gain. It needs no
//! acceleration, so it does not depend on how closely the drives follow the
//! setpoints. A value over its joint's threshold is a collision.

use kinematics::{Assembly, Payload, GRAVITY};
use proto::modbus::MAX_JOINTS;

/// Threshold of the largest module by default, N·m (robot makers' collision
/// stops sit at 10–20 N·m on the big joints).
pub const DEFAULT_THRESHOLD_NM: f64 = 15.0;
/// No joint's threshold is below this, N·m: the model's error on a small
/// wrist joint (unmodelled cable and following error) stays under it.
pub const MIN_THRESHOLD_NM: f64 = 2.0;
/// Time constant of the observer (1/K), s.
pub const FILTER_S: f64 = 0.025;
/// Allowance added to a joint's threshold per N·m·s of its generalized
/// momentum M(q)·q̇, 1/s. The drives latch their encoders at instants that
/// drift against the bus cycles by a fraction of a cycle when the machine is
/// loaded (drive-sim's plant thread falls behind and its SYNC clock hunts):
/// differentiated on the nominal cycle, that reads as an acceleration of
/// every moving joint, an error of about 3.4 × |p| seen on joint 2 near full
/// stretch at full speed (M·q̇ ≈ 3.7 N·m·s there), at times nearly twice
/// that (a trip at 22.3 N·m seen with an allowance of 2/s). At rest it adds
/// nothing; at 30 % speed about 4 N·m on the big joints.
pub const MOMENTUM_MARGIN_PER_S: f64 = 3.0;
/// Updates in a row over the threshold that make a collision.
pub const CONFIRM_UPDATES: u8 = 3;
/// Samples after a stall of every drive's feedback at once that only
/// restart the observer (8 ms).
const STALL_HOLD_UPDATES: u8 = 4;
/// Updates after a bridge over stale samples before a crossing counts (8 ms).
const SETTLE_UPDATES: u8 = 4;
/// Stale samples in a row at most bridged (their interval added to the
/// next): on more the observer starts afresh from the next sample, holding
/// its estimate.
const MAX_SKIPPED: u8 = 10;
/// Feedback time without a sample taken in after which the estimate is
/// unreliable, s: the observer says so rather than guess.
pub const UNRELIABLE_S: f64 = 0.2;
/// Encoder quantum of the drives (19 bits a turn), rad: a joint that moves
/// faster than a few of these a cycle cannot read the same position twice.
const QUANTUM_RAD: f64 = std::f64::consts::TAU / 524_288.0;
/// Position deviation from the last velocity always accepted, rad (about
/// eight counts of a 19-bit encoder: the drives' tracking ripple).
const DISPLACED_FLOOR_RAD: f64 = 1.0e-4;
/// Share of a cycle's travel a sample may be off before it is taken as
/// sampled at another time.
const DISPLACED_FRACTION: f64 = 0.1;
/// Acceleration accepted between two samples when every moving joint is
/// off the same way, rad/s² (the planner's peak is about 10 rad/s²).
const DISPLACED_ACCEL: f64 = 25.0;
/// Acceleration always accepted between two samples, rad/s² (a hard
/// contact decelerates less).
const DISPLACED_ACCEL_FAR: f64 = 50.0;

/// What an update found wrong.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// A joint's external torque is over its threshold.
    Collision(Collision),
    /// No sample could be taken in for [`UNRELIABLE_S`]: the estimate says
    /// nothing about a collision any more.
    Unreliable(Unreliable),
}

/// Why the estimate became unreliable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unreliable {
    /// Joint feedback stayed stale (lost TPDOs): the joint moves but its
    /// readings do not change. The joint index, from 0.
    Stale(u8),
    /// The feedback's samples do not match their bus cycles (a stalled
    /// service along the chain).
    Displaced,
}

/// A detected collision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Collision {
    /// Joint index, from 0.
    pub joint: usize,
    /// The filtered external torque, N·m.
    pub torque: f64,
    /// The joint's threshold, N·m.
    pub threshold: f64,
}

/// Per-joint thresholds: `largest` on the module with the highest rated
/// torque, the others scaled by the square root of their rated torque's
/// share (a joint's model error grows slower than its size: 15 N·m on a
/// 90 N·m module gives 10 on a 40 N·m one and 5.5 on a 12 N·m wrist), never
/// below [`MIN_THRESHOLD_NM`].
pub fn thresholds(a: &Assembly, largest: f64) -> [f64; MAX_JOINTS] {
    let top = a
        .joints()
        .iter()
        .map(|j| j.rated_torque)
        .fold(0.0, f64::max);
    let mut t = [f64::INFINITY; MAX_JOINTS];
    for (slot, j) in t.iter_mut().zip(a.joints()) {
        *slot = if top > 0.0 {
            (largest * (j.rated_torque / top).sqrt()).max(MIN_THRESHOLD_NM.min(largest))
        } else {
            largest
        };
    }
    t
}

/// How the collision stop is set up: `--collision-threshold-nm`.
#[derive(Debug, Clone, PartialEq)]
pub enum ThresholdSetting {
    /// No stop: the estimate is only reported.
    Off,
    /// This threshold on the largest module, the others scaled ([`thresholds`]).
    Largest(f64),
    /// One threshold per joint, N·m, base first.
    PerJoint(Vec<f64>),
}

impl std::str::FromStr for ThresholdSetting {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let s = s.trim();
        if s.eq_ignore_ascii_case("off") {
            return Ok(ThresholdSetting::Off);
        }
        let values = s
            .split(',')
            .map(|v| {
                v.trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|t| t.is_finite() && *t > 0.0)
                    .ok_or_else(|| {
                        format!(
                            "{v:?} is not a positive torque in N·m; give one value for the largest \
                             module (e.g. 15), one per joint separated by commas (e.g. \
                             15,15,10,5,5,5), or off"
                        )
                    })
            })
            .collect::<Result<Vec<f64>, String>>()?;
        Ok(if values.len() == 1 {
            ThresholdSetting::Largest(values[0])
        } else {
            ThresholdSetting::PerJoint(values)
        })
    }
}

impl ThresholdSetting {
    /// The per-joint thresholds for `a` (infinite for `Off`), or why they do not fit it.
    pub fn resolve(&self, a: &Assembly) -> Result<[f64; MAX_JOINTS], String> {
        match self {
            ThresholdSetting::Off => Ok([f64::INFINITY; MAX_JOINTS]),
            ThresholdSetting::Largest(t) => Ok(thresholds(a, *t)),
            ThresholdSetting::PerJoint(v) => {
                if v.len() != a.dof() {
                    return Err(format!(
                        "{} thresholds given for the {} joints of {}; give one per joint or a single value",
                        v.len(),
                        a.dof(),
                        a.name()
                    ));
                }
                let mut t = [f64::INFINITY; MAX_JOINTS];
                t[..v.len()].copy_from_slice(v);
                Ok(t)
            }
        }
    }
}

/// The external-torque estimator (a De Luca momentum observer) and threshold check.
#[derive(Debug, Clone)]
pub struct CollisionDetector {
    /// Per-joint thresholds, N·m.
    thresholds: [f64; MAX_JOINTS],
    /// The observer's residual r: the measured torque less what the model
    /// explains, filtered, N·m. The torque discs sit between gear and link,
    /// so they read M·q̈ + c + g − τ_ext and r tends to −τ_ext.
    residual: [f64; MAX_JOINTS],
    /// The residual before the last sample was taken in: what a restart
    /// keeps when the sample after it is found displaced (see below).
    residual_before: [f64; MAX_JOINTS],
    /// The generalized momentum M(q)·q̇ at the last update, N·m·s.
    momentum: [f64; MAX_JOINTS],
    /// The external torque estimate −r, N·m: positive pushes the joint positive.
    tau_ext: [f64; MAX_JOINTS],
    /// The load at the flange the model includes.
    payload: Payload,
    /// Measured positions of the previous update, for the velocity.
    q_prev: [f64; MAX_JOINTS],
    /// Generalized momentum M(q)·q̇ when the observer started.
    p0: [f64; MAX_JOINTS],
    /// The observer's integral of τ − β(q, q̇) − r.
    integral: [f64; MAX_JOINTS],
    /// Updates since the start: the velocity needs one previous position,
    /// the momentum's start one velocity.
    samples: u8,
    /// Velocity of the last update taken in, rad/s.
    v_prev: [f64; MAX_JOINTS],
    /// Last velocity known, kept across restarts: whether a joint moves, to
    /// tell a stale reading from a standing joint.
    v_known: [f64; MAX_JOINTS],
    /// Halfway between the last two positions taken in, rad.
    q_mid_prev: [f64; MAX_JOINTS],
    /// Torques of the last update taken in, N·m.
    tau_prev: [f64; MAX_JOINTS],
    /// Time of samples left out since the last update taken in, s.
    pending_dt: f64,
    /// Samples left out in a row.
    skipped: u8,
    /// Samples left out since the start.
    displaced_total: u64,
    /// Restarts because the feedback lost its time base.
    restarts: u64,
    /// Stale samples (a moving joint's readings repeated) left out.
    stale_total: u64,
    /// Feedback time since the last sample taken in, s.
    unreliable_s: f64,
    /// What kept the last samples out.
    unreliable_why: Unreliable,
    /// Samples still to be taken as fresh starts after a stall of the
    /// drives' feedback: the motion is disturbed while the chain catches up.
    hold_left: u8,
    /// The next start keeps the estimate (a restart after a gap in the time
    /// base), rather than starting it from zero.
    keep: bool,
    /// The readings of the last call, taken in or not.
    q_seen: [f64; MAX_JOINTS],
    tau_seen: [f64; MAX_JOINTS],
    /// Updates in a row each joint's estimate has been over its threshold.
    over: [u8; MAX_JOINTS],
    /// Updates left before a crossing counts again after the feedback's
    /// timing was disturbed (a sample left out or a restart).
    settle: u8,
    /// Whether the last update took its sample in undisturbed (no restart,
    /// no sample left out, not settling after one).
    steady: bool,
}

impl CollisionDetector {
    /// A detector with `thresholds` for `payload`.
    pub fn new(thresholds: [f64; MAX_JOINTS], payload: Payload) -> Self {
        Self {
            thresholds,
            residual: [0.0; MAX_JOINTS],
            residual_before: [0.0; MAX_JOINTS],
            momentum: [0.0; MAX_JOINTS],
            tau_ext: [0.0; MAX_JOINTS],
            payload,
            q_prev: [0.0; MAX_JOINTS],
            p0: [0.0; MAX_JOINTS],
            integral: [0.0; MAX_JOINTS],
            samples: 0,
            v_prev: [0.0; MAX_JOINTS],
            v_known: [0.0; MAX_JOINTS],
            q_mid_prev: [0.0; MAX_JOINTS],
            tau_prev: [0.0; MAX_JOINTS],
            pending_dt: 0.0,
            skipped: 0,
            displaced_total: 0,
            restarts: 0,
            stale_total: 0,
            unreliable_s: 0.0,
            unreliable_why: Unreliable::Displaced,
            keep: false,
            hold_left: 0,
            q_seen: [f64::NAN; MAX_JOINTS],
            tau_seen: [f64::NAN; MAX_JOINTS],
            over: [0; MAX_JOINTS],
            settle: 0,
            steady: false,
        }
    }

    /// The per-joint thresholds, N·m.
    pub fn thresholds(&self) -> &[f64; MAX_JOINTS] {
        &self.thresholds
    }

    /// The filtered external torque estimate, N·m.
    pub fn tau_ext(&self) -> &[f64; MAX_JOINTS] {
        &self.tau_ext
    }

    /// The generalized momentum M(q)·q̇ at the last update, N·m·s.
    pub fn momentum(&self) -> &[f64; MAX_JOINTS] {
        &self.momentum
    }

    /// Whether the last update took its sample in undisturbed: no restart,
    /// no sample left out and not settling after one. The modes hold their
    /// wrench estimate otherwise.
    pub fn steady(&self) -> bool {
        self.steady
    }

    /// The load at the flange the model includes.
    pub fn payload(&self) -> Payload {
        self.payload
    }

    /// Changes the load at the flange the model includes; the observer restarts.
    pub fn set_payload(&mut self, payload: Payload) {
        self.payload = payload;
        self.reset();
    }

    /// Restarts the observer (after a change of model, such as a new payload,
    /// or a gap in the feedback).
    pub fn reset(&mut self) {
        self.samples = 0;
        self.v_known = [0.0; MAX_JOINTS];
        self.keep = false;
        self.unreliable_s = 0.0;
        self.over = [0; MAX_JOINTS];
        self.residual = [0.0; MAX_JOINTS];
        self.residual_before = [0.0; MAX_JOINTS];
        self.momentum = [0.0; MAX_JOINTS];
        self.tau_ext = [0.0; MAX_JOINTS];
    }

    /// Link-side M(q)·v: RNEA with the accelerations `v`, no velocity and no
    /// gravity, less the rotor's share the torque disc does not carry.
    fn mass_times(&self, a: &Assembly, q: &[f64], v: &[f64], out: &mut [f64]) {
        let n = a.dof();
        let zero = [0.0; MAX_JOINTS];
        a.rnea_into(q, &zero[..n], v, &self.payload, 0.0, out);
        for ((o, j), vj) in out.iter_mut().zip(a.joints()).zip(v) {
            *o -= j.armature * vj;
        }
    }

    /// Updates the observer from the measured positions `q` and torques
    /// `tau`, `dt` seconds after the last update; returns the first joint
    /// over its threshold (the caller counts it only in position mode with
    /// the drives enabled). No allocation.
    ///
    /// With the momentum p = M(q)·q̇ and β = g(q) + C(q, q̇)·q̇ − Ṁ(q)·q̇,
    /// the residual r = K·(∫(τ − β − r) dt − (p − p₀)) is τ less the torque
    /// the motion explains, through a first-order low pass of rate K; it
    /// needs the velocity but no acceleration.
    pub fn update(&mut self, a: &Assembly, q: &[f64], tau: &[f64], dt: f64) -> Option<Verdict> {
        let n = a.dof();
        self.steady = false;
        let fresh_start = self.samples == 0;
        if fresh_start {
            self.q_prev[..n].copy_from_slice(&q[..n]);
            self.q_mid_prev[..n].copy_from_slice(&q[..n]);
            self.v_prev = [0.0; MAX_JOINTS];
            self.pending_dt = 0.0;
            self.skipped = 0;
        }
        let step_dt = dt;
        let dt = dt + self.pending_dt;
        // A joint whose position and torque repeat to the bit while it moves
        // by several encoder counts a cycle: its TPDO of this cycle was lost
        // and motion-ctrl shows the last one again (noise never repeats a
        // torque while the joint moves). Its sample is of another instant.
        let stale = (0..n).find(|&j| {
            q[j] == self.q_seen[j]
                && tau[j] == self.tau_seen[j]
                && self.v_known[j].abs() * step_dt > 3.0 * QUANTUM_RAD
        });
        let moving = (0..n).filter(|&j| self.v_known[j].abs() * step_dt > 3.0 * QUANTUM_RAD);
        let all_stale = stale.is_some()
            && moving
                .clone()
                .all(|j| q[j] == self.q_seen[j] && tau[j] == self.tau_seen[j])
            && moving.count() > 1;
        if all_stale && !fresh_start {
            // Every moving joint stale at once is no lost frame (those are
            // each drive's own) but a stall of the drives' side: the
            // setpoints reach them in a burst as it catches up, and for a few
            // cycles the samples' instants and the torques' periods do not
            // match. The estimate holds until the motion is smooth again.
            self.hold_left = STALL_HOLD_UPDATES;
        }
        self.q_seen[..n].copy_from_slice(&q[..n]);
        self.tau_seen[..n].copy_from_slice(&tau[..n]);
        if let Some(j) = stale.filter(|_| !fresh_start) {
            // Not taken in; the next fresh sample covers this interval too
            // (the bus cycles still give its time). The estimate holds.
            self.stale_total += 1;
            self.unreliable_why = Unreliable::Stale(j as u8);
            self.skipped = self.skipped.saturating_add(1);
            if self.skipped >= 2 {
                // A bridge over several cycles carries a little error of
                // its own for a few updates.
                self.settle = SETTLE_UPDATES;
            }
            self.pending_dt = dt;
            return self.unreliable(step_dt);
        }
        let displaced = self.samples >= 2 && self.displaced(&q[..n], dt);
        let held = self.hold_left > 0;
        self.hold_left = self.hold_left.saturating_sub(1);
        if displaced || held || self.skipped > MAX_SKIPPED {
            // Sampled at another instant than its bus cycles say (a service
            // along the chain stalled), or after too many stale samples to
            // bridge: nothing is differentiated across the interval to the
            // last sample. The observer starts afresh from this sample and
            // keeps its estimate; a push that goes on goes on counting.
            if displaced {
                self.displaced_total += 1;
                self.unreliable_why = Unreliable::Displaced;
                // A sample off its instant by less than the check's margin
                // passes, and is found out only by the next one, which
                // departs from the velocity it implied: the last update
                // carries its error (a momentum jump of M·q̇·(time error)/dt,
                // which the next update would have taken back). The restart
                // keeps the estimate from before it instead.
                for j in 0..n {
                    self.residual[j] = self.residual_before[j];
                    self.tau_ext[j] = -self.residual[j];
                    if self.tau_ext[j].abs() <= self.threshold_at(j) {
                        self.over[j] = 0;
                    }
                }
            }
            // Nothing is differentiated across the gap, so the estimate
            // carries none of its error: no settling after it.
            self.restarts += 1;
            self.restart_keeping();
            self.q_prev[..n].copy_from_slice(&q[..n]);
            self.q_mid_prev[..n].copy_from_slice(&q[..n]);
            self.tau_prev[..n].copy_from_slice(&tau[..n]);
            self.v_prev = [0.0; MAX_JOINTS];
            self.samples = 1;
            return self.unreliable(step_dt);
        }
        self.skipped = 0;
        self.pending_dt = 0.0;
        // The velocity from two samples is their interval's mean velocity:
        // the momentum is taken halfway between them, and what changes it
        // from one such midpoint to the next is the bias at the sample in
        // between and the torque over that span (see below).
        let mut dq = [0.0; MAX_JOINTS];
        let mut q_mid = [0.0; MAX_JOINTS];
        let mut dq_at_prev = [0.0; MAX_JOINTS];
        for j in 0..n {
            dq[j] = (q[j] - self.q_prev[j]) / dt;
            q_mid[j] = 0.5 * (q[j] + self.q_prev[j]);
            dq_at_prev[j] = 0.5 * (dq[j] + self.v_prev[j]);
        }
        let zero = [0.0; MAX_JOINTS];
        let mut p = [0.0; MAX_JOINTS];
        self.mass_times(a, &q_mid[..n], &dq[..n], &mut p[..n]);
        let mut p_before = [0.0; MAX_JOINTS];
        let q_mid_before = self.q_mid_prev;
        self.mass_times(a, &q_mid_before[..n], &dq[..n], &mut p_before[..n]);
        // g + C·q̇ at the previous sample in one RNEA pass.
        let mut bias = [0.0; MAX_JOINTS];
        let q_prev = self.q_prev;
        a.rnea_into(
            &q_prev[..n],
            &dq_at_prev[..n],
            &zero[..n],
            &self.payload,
            GRAVITY,
            &mut bias[..n],
        );
        let tau_prev = self.tau_prev;
        self.q_prev[..n].copy_from_slice(&q[..n]);
        self.q_mid_prev = q_mid;
        self.tau_prev[..n].copy_from_slice(&tau[..n]);
        self.v_prev = dq;
        if self.samples >= 1 {
            self.v_known = dq;
        }
        if self.samples < 2 {
            self.p0 = p;
            if self.keep {
                // r = K·(∫ − (p − p₀)) with p = p₀: the integral carries r on.
                for j in 0..n {
                    self.integral[j] = self.residual[j] * FILTER_S;
                }
            } else {
                self.integral = [0.0; MAX_JOINTS];
                self.residual = [0.0; MAX_JOINTS];
                self.tau_ext = [0.0; MAX_JOINTS];
                self.over = [0; MAX_JOINTS];
            }
            self.samples += 1;
            if self.samples < 2 {
                // One position: no velocity yet.
                return self.unreliable(step_dt);
            }
            if self.keep {
                return self.unreliable(step_dt);
            }
            return None;
        }
        self.keep = false;
        self.unreliable_s = 0.0;
        let k = 1.0 / FILTER_S;
        let mut hit = None;
        let settling = self.settle > 0;
        self.settle = self.settle.saturating_sub(1);
        self.steady = !settling;
        self.residual_before = self.residual;
        self.momentum = p;
        for j in 0..n {
            let mdot_dq = (p[j] - p_before[j]) / dt;
            let beta = bias[j] - mdot_dq;
            // Each torque sample is the disc's mean over the interval it
            // ends; the two around the previous sample cover the interval
            // between the two velocity midpoints.
            let torque = 0.5 * (tau[j] + tau_prev[j]);
            self.integral[j] += (torque - beta - self.residual[j]) * dt;
            self.residual[j] = k * (self.integral[j] - (p[j] - self.p0[j]));
            let before = self.tau_ext[j];
            self.tau_ext[j] = -self.residual[j];
            // Over the threshold on three updates in a row, the same way
            // round: a sample's error (a feedback block off by a fraction of
            // a cycle, and the next that takes it back) is not taken for a
            // collision; a push is, two cycles after it crossed.
            let over = self.tau_ext[j].abs() > self.threshold_at(j);
            let same_way = before * self.tau_ext[j] > 0.0;
            self.over[j] = if !over {
                0
            } else if settling {
                // Just after a disturbed sample the estimate carries its
                // error for a few updates: a crossing waits until it has
                // settled (a push goes on, so it is seen then).
                self.over[j].min(CONFIRM_UPDATES - 1)
            } else if same_way {
                self.over[j].saturating_add(1)
            } else {
                1
            };
            if hit.is_none() && self.over[j] >= CONFIRM_UPDATES {
                hit = Some(Verdict::Collision(Collision {
                    joint: j,
                    torque: self.tau_ext[j],
                    threshold: self.threshold_at(j),
                }));
            }
        }
        hit
    }

    /// Whether the collision stop is on for any joint: with every threshold
    /// off the estimate is only reported.
    pub fn armed(&self) -> bool {
        self.thresholds.iter().any(|t| t.is_finite())
    }

    /// Joint `j`'s threshold now: its setting plus the allowance for its
    /// momentum ([`MOMENTUM_MARGIN_PER_S`]).
    fn threshold_at(&self, j: usize) -> f64 {
        self.thresholds[j] + MOMENTUM_MARGIN_PER_S * self.momentum[j].abs()
    }

    /// Starts the observer afresh from the next sample taken in, keeping
    /// the estimate and the over-threshold counts.
    fn restart_keeping(&mut self) {
        self.keep = self.samples >= 2 || self.keep;
        self.samples = 0;
        self.pending_dt = 0.0;
        self.skipped = 0;
    }

    /// Counts `dt` of feedback without a sample taken in; past
    /// [`UNRELIABLE_S`] the estimate is unreliable.
    fn unreliable(&mut self, dt: f64) -> Option<Verdict> {
        self.unreliable_s += dt;
        (self.unreliable_s > UNRELIABLE_S).then_some(Verdict::Unreliable(self.unreliable_why))
    }

    /// Stale samples (a moving joint's readings repeated) left out, since the start.
    pub fn stale_samples(&self) -> u64 {
        self.stale_total
    }

    /// Whether positions `q`, `dt` after the last ones taken in, were
    /// sampled at another time than the bus cycles say: the drives latch
    /// their encoders at the SYNC, but a TPDO that reaches motion-ctrl late
    /// or a drive that serves a SYNC late puts a sample of another instant
    /// into a block, and differentiating it would read as a torque spike of
    /// K·M·q̇·(its time error)/dt. Every joint that moves tells the same
    /// story then; an arm that is really pushed departs from its velocity by
    /// far less than a fraction of a cycle's travel within one cycle.
    fn displaced(&self, q: &[f64], dt: f64) -> bool {
        // Far off what any motion of the arm can do: displaced whatever the joints say.
        let far = q
            .iter()
            .zip(&self.q_prev)
            .zip(&self.v_prev)
            .any(|((now, before), v)| {
                let predicted = before + v * dt;
                let allowed = DISPLACED_FLOOR_RAD
                    + DISPLACED_FRACTION * v.abs() * dt
                    + 0.5 * DISPLACED_ACCEL_FAR * dt * dt;
                (now - predicted).abs() > allowed
            });
        if far {
            return true;
        }
        // Off by the same share of their travel, the same way, on every
        // joint that moves: the block was sampled at another instant. A push
        // moves the joints along the force, not all along their own motion.
        let mut moving = 0;
        let mut early = 0;
        let mut late = 0;
        for ((now, before), v) in q.iter().zip(&self.q_prev).zip(&self.v_prev) {
            let travel = v * dt;
            if travel.abs() < 20.0 * QUANTUM_RAD {
                continue;
            }
            moving += 1;
            let share = (now - before - travel) / travel;
            let allowed = DISPLACED_FRACTION
                + (DISPLACED_FLOOR_RAD + 0.5 * DISPLACED_ACCEL * dt * dt) / travel.abs();
            if share > allowed {
                late += 1;
            } else if share < -allowed {
                early += 1;
            }
        }
        moving > 0 && (late == moving || early == moving)
    }

    /// Feedback samples found displaced in time, since the start.
    pub fn displaced_samples(&self) -> u64 {
        self.displaced_total
    }

    /// Restarts of the observer because feedback lost its time base.
    pub fn restarts(&self) -> u64 {
        self.restarts
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;

    const Q: [f64; 6] = [0.3, -0.6, 1.2, 0.2, 0.7, -0.4];
    const DT: f64 = 0.002;

    fn arm() -> Assembly {
        Assembly::builtin("paper-6dof").unwrap()
    }

    #[test]
    fn thresholds_scale_with_rated_torque() {
        let a = arm();
        let t = thresholds(&a, 15.0);
        let top = a
            .joints()
            .iter()
            .map(|j| j.rated_torque)
            .fold(0.0, f64::max);
        for (j, joint) in a.joints().iter().enumerate() {
            let expect = (15.0 * (joint.rated_torque / top).sqrt()).max(MIN_THRESHOLD_NM);
            assert!((t[j] - expect).abs() < 1e-12);
        }
        assert_eq!(t.iter().take(6).cloned().fold(0.0, f64::max), 15.0);
    }

    #[test]
    fn threshold_settings_parse_and_fit_the_assembly() {
        let a = arm();
        let t = "15"
            .parse::<ThresholdSetting>()
            .unwrap()
            .resolve(&a)
            .unwrap();
        assert_eq!(t[0], 15.0);
        assert!((t[2] - 10.0).abs() < 1e-9, "{}", t[2]);
        assert!(t[3] > 5.0 && t[3] < 6.0, "{}", t[3]);
        let per = "15, 15,10,5,5,4".parse::<ThresholdSetting>().unwrap();
        assert_eq!(per.resolve(&a).unwrap()[5], 4.0);
        assert!("off"
            .parse::<ThresholdSetting>()
            .unwrap()
            .resolve(&a)
            .unwrap()[0]
            .is_infinite());
        let e = "15,x".parse::<ThresholdSetting>().unwrap_err();
        assert!(e.contains("\"x\""), "{e}");
        assert!("-3".parse::<ThresholdSetting>().is_err());
        let e = "15,15"
            .parse::<ThresholdSetting>()
            .unwrap()
            .resolve(&a)
            .unwrap_err();
        assert!(e.contains("6 joints"), "{e}");
    }

    /// Moves the arm on a smooth path and feeds the observer the torques the
    /// torque discs read (link-side inverse dynamics), plus `push` from
    /// cycle `from` on; returns the cycle of the first collision.
    fn run(push: [f64; 6], from: usize, cycles: usize) -> (Option<(usize, Collision)>, f64) {
        let a = arm();
        let mut d = CollisionDetector::new(thresholds(&a, 15.0), a.payload());
        let mut worst: f64 = 0.0;
        for k in 0..cycles {
            let t = k as f64 * DT;
            let mut q = [0.0; 6];
            let mut dq = [0.0; 6];
            let mut ddq = [0.0; 6];
            for j in 0..6 {
                let w = 2.0 + j as f64 * 0.3;
                q[j] = Q[j] + 0.3 * (w * t).sin();
                dq[j] = 0.3 * w * (w * t).cos();
                ddq[j] = -0.3 * w * w * (w * t).sin();
            }
            let mut tau = [0.0; 6];
            a.rnea_into(&q, &dq, &ddq, &a.payload(), GRAVITY, &mut tau);
            for j in 0..6 {
                tau[j] -= a.joints()[j].armature * ddq[j];
                if k >= from {
                    // A push on the link acts beyond the disc: the disc reads less.
                    tau[j] -= push[j];
                }
            }
            match d.update(&a, &q, &tau, DT) {
                Some(Verdict::Collision(c)) => return (Some((k, c)), worst),
                Some(v) => panic!("cycle {k}: {v:?}"),
                None => {}
            }
            if k > 10 && k < from {
                worst = worst.max(d.tau_ext()[..6].iter().fold(0.0, |m, v| m.max(v.abs())));
            }
        }
        (None, worst)
    }

    #[test]
    fn the_arm_s_own_motion_is_no_collision() {
        let (hit, worst) = run([0.0; 6], usize::MAX, 2000);
        assert_eq!(hit, None);
        // Finite differences of the positions leave a small model error.
        assert!(worst < 1.0, "{worst}");
    }

    #[test]
    fn a_push_during_motion_is_detected_within_a_few_cycles() {
        let mut push = [0.0; 6];
        push[1] = 30.0;
        let (hit, _) = run(push, 500, 2000);
        let (k, c) = hit.expect("detected");
        assert_eq!(c.joint, 1);
        assert!(c.torque > c.threshold);
        // 30 N·m crosses 15 N·m after ln 2 time constants (about 17 ms,
        // 9 cycles), and the collision is the next update.
        // The threshold grows with the joint's momentum (MOMENTUM_MARGIN_PER_S):
        // a few cycles more to cross it while the joint moves, and the third
        // update over it stops.
        assert!((505..=524).contains(&k), "{k}");
    }

    #[test]
    fn a_block_sampled_off_its_cycle_is_left_out_and_no_collision() {
        // Every 150 cycles one block carries positions and torques sampled
        // 1.5 cycles late (a late TPDO): differentiated as if on time, that
        // is a spike of K·M·q̇·1.5 on the big joints.
        let a = arm();
        let mut d = CollisionDetector::new(thresholds(&a, 15.0), a.payload());
        let mut worst: f64 = 0.0;
        for k in 0..1500 {
            let late = if k % 150 == 75 { 1.5 * DT } else { 0.0 };
            let t = k as f64 * DT + late;
            let mut q = [0.0; 6];
            let mut dq = [0.0; 6];
            let mut ddq = [0.0; 6];
            for j in 0..6 {
                // About 1 rad/s peak on every joint.
                let w = 3.0 + j as f64 * 0.2;
                q[j] = Q[j] + 0.35 * (w * t).sin();
                dq[j] = 0.35 * w * (w * t).cos();
                ddq[j] = -0.35 * w * w * (w * t).sin();
            }
            let mut tau = [0.0; 6];
            a.rnea_into(&q, &dq, &ddq, &a.payload(), GRAVITY, &mut tau);
            for j in 0..6 {
                tau[j] -= a.joints()[j].armature * ddq[j];
            }
            assert_eq!(d.update(&a, &q, &tau, DT), None, "cycle {k}");
            if k > 10 {
                worst = worst.max(d.tau_ext()[..6].iter().fold(0.0, |m, v| m.max(v.abs())));
            }
        }
        assert!(d.displaced_samples() >= 8, "{}", d.displaced_samples());
        assert!(worst < 3.0, "{worst}");
    }

    #[test]
    fn a_reset_forgets_the_estimate() {
        let a = arm();
        let mut d = CollisionDetector::new(thresholds(&a, 15.0), a.payload());
        let tau = [100.0; 6];
        for _ in 0..50 {
            d.update(&a, &Q, &tau, DT);
        }
        assert!(d.tau_ext()[0].abs() > 15.0);
        d.reset();
        assert_eq!(d.tau_ext()[0], 0.0);
    }

    /// The torques the discs read on the smooth path of [`run`] at time `t`.
    fn sample(a: &Assembly, t: f64) -> ([f64; 6], [f64; 6]) {
        let mut q = [0.0; 6];
        let mut dq = [0.0; 6];
        let mut ddq = [0.0; 6];
        for j in 0..6 {
            let w = 2.0 + j as f64 * 0.3;
            q[j] = Q[j] + 0.3 * (w * t).sin();
            dq[j] = 0.3 * w * (w * t).cos();
            ddq[j] = -0.3 * w * w * (w * t).sin();
        }
        let mut tau = [0.0; 6];
        a.rnea_into(&q, &dq, &ddq, &a.payload(), GRAVITY, &mut tau);
        for j in 0..6 {
            tau[j] -= a.joints()[j].armature * ddq[j];
        }
        (q, tau)
    }

    #[test]
    fn a_lost_tpdo_of_one_joint_is_left_out_not_differentiated() {
        // Every 7th cycle joint 2's TPDO is lost: motion-ctrl shows its last
        // position and torque again while the others are fresh.
        let a = arm();
        let mut d = CollisionDetector::new(thresholds(&a, 15.0), a.payload());
        let mut shown = sample(&a, 0.0);
        let mut worst: f64 = 0.0;
        for k in 0..2000 {
            let (q, tau) = sample(&a, k as f64 * DT);
            for j in 0..6 {
                if !(j == 1 && k % 7 == 3) {
                    shown.0[j] = q[j];
                    shown.1[j] = tau[j];
                }
            }
            assert_eq!(d.update(&a, &shown.0, &shown.1, DT), None, "cycle {k}");
            if k > 10 {
                worst = worst.max(d.tau_ext()[..6].iter().fold(0.0, |m, v| m.max(v.abs())));
            }
        }
        assert!(d.stale_samples() > 200, "{}", d.stale_samples());
        assert!(worst < 3.0, "{worst}");
    }

    #[test]
    fn feedback_that_stays_stale_is_unreliable_not_a_collision() {
        let a = arm();
        let mut d = CollisionDetector::new(thresholds(&a, 15.0), a.payload());
        let mut shown = sample(&a, 0.0);
        let mut verdict = None;
        for k in 0..400 {
            let (q, tau) = sample(&a, k as f64 * DT);
            for j in 0..6 {
                // Joint 3's TPDOs stop coming after cycle 100.
                if !(j == 2 && k > 100) {
                    shown.0[j] = q[j];
                    shown.1[j] = tau[j];
                }
            }
            if let Some(v) = d.update(&a, &shown.0, &shown.1, DT) {
                verdict = Some((k, v));
                break;
            }
        }
        let (k, v) = verdict.expect("said so");
        assert_eq!(v, Verdict::Unreliable(Unreliable::Stale(2)));
        let waited = (k - 100) as f64 * DT;
        assert!(
            (UNRELIABLE_S - DT..UNRELIABLE_S + 0.02).contains(&waited),
            "{waited}"
        );
    }

    #[test]
    fn a_push_goes_on_counting_across_a_displaced_block() {
        // A 30 N·m push from cycle 500; at cycle 505 one block is sampled a
        // cycle late. The observer restarts from it keeping its estimate,
        // and the push is still a collision.
        let a = arm();
        let mut d = CollisionDetector::new(thresholds(&a, 15.0), a.payload());
        let mut hit = None;
        for k in 0..700 {
            let late = if k == 505 { DT } else { 0.0 };
            let (q, mut tau) = sample(&a, k as f64 * DT + late);
            if k >= 500 {
                tau[1] -= 30.0;
            }
            if let Some(v) = d.update(&a, &q, &tau, DT) {
                hit = Some((k, v));
                break;
            }
        }
        let (k, v) = hit.expect("detected");
        assert!(matches!(v, Verdict::Collision(c) if c.joint == 1), "{v:?}");
        assert!(d.restarts() >= 1);
        assert!((505..=532).contains(&k), "{k}");
    }

    #[test]
    fn after_every_drive_stalled_at_once_the_estimate_holds_while_the_chain_catches_up() {
        let a = arm();
        let mut d = CollisionDetector::new(thresholds(&a, 15.0), a.payload());
        let mut shown = sample(&a, 0.0);
        for k in 0..300 {
            shown = sample(&a, k as f64 * DT);
            assert_eq!(d.update(&a, &shown.0, &shown.1, DT), None);
        }
        let before = *d.tau_ext();
        // The same block again (no drive's TPDO came), then the catch-up:
        // torques off by 40 N·m for the held samples are not taken in.
        assert_eq!(d.update(&a, &shown.0, &shown.1, DT), None);
        let restarts = d.restarts();
        for k in 301..301 + usize::from(STALL_HOLD_UPDATES) {
            let (q, mut tau) = sample(&a, k as f64 * DT);
            tau[1] += 40.0;
            assert_eq!(d.update(&a, &q, &tau, DT), None, "cycle {k}");
            assert_eq!(*d.tau_ext(), before);
        }
        assert_eq!(d.restarts(), restarts + u64::from(STALL_HOLD_UPDATES));
        for k in 305..400 {
            let (q, tau) = sample(&a, k as f64 * DT);
            assert_eq!(d.update(&a, &q, &tau, DT), None, "cycle {k}");
        }
        assert!(d.tau_ext()[1].abs() < 1.5, "{}", d.tau_ext()[1]);
    }

    #[test]
    fn a_recorded_full_speed_move_to_full_stretch_is_no_collision() {
        // Joint 2 to its −180° limit at full speed, recorded from the real
        // services on the loaded VM: the drives' sample instants drift
        // against the bus cycles there (see MOMENTUM_MARGIN_PER_S), which
        // holds joint 2's estimate near −10 N·m at full speed, and near the
        // end one block is sampled 0.7 of a cycle late yet inside the
        // displaced check's margin (a one-update spike to 17 N·m, taken
        // back by the restart after the next block). Neither is a collision.
        let a = arm();
        let mut d = CollisionDetector::new(thresholds(&a, 15.0), a.payload());
        let mut last: Option<u16> = None;
        let mut worst = [0.0f64; 6];
        let mut margin = f64::INFINITY;
        let text = include_str!("../tests/data/table1_row4_to_row1_full_speed.txt");
        for line in text.lines().filter(|l| !l.starts_with('#')) {
            let v: Vec<f64> = line.split(' ').map(|x| x.parse().unwrap()).collect();
            let cycle = v[0] as u16;
            let steps = last.map_or(1, |l| cycle.wrapping_sub(l));
            last = Some(cycle);
            if steps == 0 {
                continue;
            }
            let q: [f64; 6] = std::array::from_fn(|j| v[2 + j]);
            let tau: [f64; 6] = std::array::from_fn(|j| v[8 + j]);
            let hit = d.update(&a, &q, &tau, DT * f64::from(steps));
            assert!(
                !matches!(hit, Some(Verdict::Collision(_))),
                "{line}: {hit:?}"
            );
            if v[1] == 1.0 {
                for j in 0..6 {
                    worst[j] = worst[j].max(d.tau_ext()[j].abs());
                    margin = margin.min(d.threshold_at(j) - d.tau_ext()[j].abs());
                }
            }
        }
        println!("max |tau_ext| {worst:?}, least margin to the threshold {margin:.2} N·m");
        assert!(
            worst[1] > 5.0,
            "the recording moves joint 2 hard: {worst:?}"
        );
    }

    #[test]
    fn a_sample_off_its_instant_within_the_check_s_margin_leaves_no_estimate_behind() {
        // A slow motion (0.1 rad/s): one block sampled 0.7 of a cycle late
        // passes the displaced check (its deviation is inside the encoder
        // ripple floor), the next, on time, is found displaced. The restart
        // must not keep what the late block put into the estimate (a jump of
        // K·M·q̇·0.7 that the next update would have taken back).
        let a = arm();
        let mut d = CollisionDetector::new(thresholds(&a, 15.0), a.payload());
        let at = |t: f64| -> ([f64; 6], [f64; 6]) {
            let mut q = [0.0; 6];
            let mut dq = [0.0; 6];
            let mut ddq = [0.0; 6];
            for j in 0..6 {
                // 0.1 rad/s at the late block (t = 0.6 s).
                let w = 2.0 * (t - 0.6);
                q[j] = Q[j] + 0.05 * w.sin();
                dq[j] = 0.1 * w.cos();
                ddq[j] = -0.2 * w.sin();
            }
            let mut tau = [0.0; 6];
            a.rnea_into(&q, &dq, &ddq, &a.payload(), GRAVITY, &mut tau);
            for j in 0..6 {
                tau[j] -= a.joints()[j].armature * ddq[j];
            }
            (q, tau)
        };
        for k in 0..300 {
            let (q, tau) = at(k as f64 * DT);
            assert_eq!(d.update(&a, &q, &tau, DT), None);
        }
        let before = *d.tau_ext();
        let (q, tau) = at(300.7 * DT);
        d.update(&a, &q, &tau, DT);
        let jump = (0..6)
            .map(|j| (d.tau_ext()[j] - before[j]).abs())
            .fold(0.0, f64::max);
        assert!(jump > 1.0, "the late block was not taken in: {jump}");
        let displaced = d.displaced_samples();
        for k in 301..304 {
            let (q, tau) = at(k as f64 * DT);
            d.update(&a, &q, &tau, DT);
        }
        assert_eq!(d.displaced_samples(), displaced + 1);
        for j in 0..6 {
            assert!(
                (d.tau_ext()[j] - before[j]).abs() < 0.3,
                "joint {}: {} before the late block, {} after",
                j + 1,
                before[j],
                d.tau_ext()[j]
            );
        }
    }
}
