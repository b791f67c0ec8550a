//! Setpoint interpolation: the master's position and velocity feed-forward, sampled at its own rate and phase, turned into one target per bus cycle within each joint's speed and acceleration limits.
//!
//! The master writes a target position and a velocity feed-forward every
//! master cycle, out of phase with the bus. Each bus cycle the target is
//! extrapolated by the feed-forward over the setpoint's age on the master's
//! sample clock, back as well as forward (a setpoint that arrived before the
//! instant the clock puts it at), forward by less than two master periods,
//! so a setpoint one period late is still followed smoothly; past that the
//! master fell silent, and the joint comes to rest where it is at the
//! acceleration limit rather than run away. The result then passes a speed
//! and acceleration limit that plans its braking, so a jump in the master's target becomes a ramp that
//! arrives without overshoot; each time the limit starts to act it is counted.
//! This is safety in depth: the drives limit again.
//!
//! Pure: no I/O, no clock, no allocation.

use proto::modbus::MAX_JOINTS;

/// Tolerance below which the output counts as on the target, rad: rounding only.
const ON_TARGET_RAD: f64 = 1e-9;

/// The limits of one joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    /// Speed limit, rad/s (the assembly's `max_speed`).
    pub max_speed: f64,
    /// Acceleration limit, rad/s².
    pub max_accel: f64,
}

impl Default for JointLimits {
    fn default() -> Self {
        // Generous but finite, for tests that do not care about limits.
        Self {
            max_speed: 10.0,
            max_accel: 1000.0,
        }
    }
}

/// One joint's commanded motion.
#[derive(Debug, Clone, Copy, Default)]
struct Track {
    /// Position commanded last cycle, rad.
    position: f64,
    /// Velocity of the commanded position over the last cycle, rad/s.
    velocity: f64,
    /// The limit acted last cycle, so that a ramp is counted once, not every cycle.
    limiting: bool,
}

/// Longest extrapolation, in master periods. With one, the phase of the
/// master's cycle to the bus's could put its setpoints' arrivals around the
/// bus read, and every one that arrived just after it left the read with a
/// setpoint over the horizon: a standing goal for a cycle, a stutter of the
/// drives at their acceleration limit.
const HORIZON_PERIODS: f64 = 2.0;

/// The interpolator of every joint of the bus.
#[derive(Debug, Clone)]
pub struct Interpolator {
    /// Bus cycle, s.
    dt: f64,
    /// The master's period, s: an age down to minus this is an early
    /// arrival, and [`HORIZON_PERIODS`] of it the longest extrapolation.
    master_period: f64,
    /// Per joint limits.
    limits: [JointLimits; MAX_JOINTS],
    /// Per joint commanded motion.
    tracks: [Track; MAX_JOINTS],
    /// Times the limit started to act on a joint (a jump became a ramp).
    limited_events: u64,
}

impl Interpolator {
    /// An interpolator for a bus cycle of `bus_period_s` and a master cycle of `master_period_s`.
    pub fn new(bus_period_s: f64, master_period_s: f64, limits: [JointLimits; MAX_JOINTS]) -> Self {
        Self {
            dt: bus_period_s.max(1e-6),
            master_period: master_period_s.max(0.0),
            limits,
            tracks: [Track::default(); MAX_JOINTS],
            limited_events: 0,
        }
    }

    /// Starts joint `j` at rest at `position` (on enabling, or whenever the master does not lead).
    pub fn reset(&mut self, j: usize, position: f64) {
        if let Some(t) = self.tracks.get_mut(j) {
            *t = Track {
                position,
                ..Track::default()
            };
        }
    }

    /// Position commanded last for joint `j`, rad.
    pub fn position(&self, j: usize) -> f64 {
        self.tracks.get(j).map_or(0.0, |t| t.position)
    }

    /// Velocity commanded last for joint `j`, rad/s.
    pub fn velocity(&self, j: usize) -> f64 {
        self.tracks.get(j).map_or(0.0, |t| t.velocity)
    }

    /// Times a limit started to act on a joint since start.
    pub fn limited_events(&self) -> u64 {
        self.limited_events
    }

    /// Whether the limit is acting on joint `j` now.
    pub fn limiting(&self, j: usize) -> bool {
        self.tracks.get(j).is_some_and(|t| t.limiting)
    }

    /// One bus cycle of joint `j` without the master leading (hold, halt): comes
    /// to rest from the commanded speed at the acceleration limit, then stays.
    pub fn hold(&mut self, j: usize) -> f64 {
        let (Some(track), Some(lim)) = (self.tracks.get_mut(j), self.limits.get(j)) else {
            return 0.0;
        };
        let step = lim.max_accel.max(1e-9) * self.dt;
        let v = track.velocity - track.velocity.clamp(-step, step);
        *track = Track {
            position: track.position + v * self.dt,
            velocity: v,
            limiting: false,
        };
        track.position
    }

    /// One bus cycle of joint `j`: the master's `target` (rad) and `feed_forward`
    /// (rad/s), written `age_s` seconds ago. Returns the position to command, rad.
    pub fn step(&mut self, j: usize, target: f64, feed_forward: f64, age_s: f64) -> f64 {
        let Some(track) = self.tracks.get_mut(j) else {
            return target;
        };
        // A non-finite setpoint holds where the joint is.
        if !target.is_finite() || !feed_forward.is_finite() {
            track.velocity = 0.0;
            return track.position;
        }
        // Past the horizon the master fell silent: come to rest from the
        // commanded speed where the joint is, as `hold` does, rather than
        // brake onto the last extrapolated goal and turn back to it.
        if age_s >= HORIZON_PERIODS * self.master_period {
            return self.hold(j);
        }
        let (Some(track), Some(lim)) = (self.tracks.get_mut(j), self.limits.get(j)) else {
            return target;
        };
        let (dt, vmax, amax) = (self.dt, lim.max_speed.max(0.0), lim.max_accel.max(1e-9));
        let v_goal = feed_forward.clamp(-vmax, vmax);
        let age = age_s.max(-self.master_period);
        let goal = target + v_goal * age;

        let e = goal - track.position;
        let exact = e / dt;
        let step = amax * dt;
        // Relative to the moving goal: the error before this cycle's move, and
        // the fastest speed from which the joint still stops on the goal.
        let r_max = braking_speed((e - v_goal * dt).abs(), step, dt);
        let wanted = v_goal + (exact - v_goal).clamp(-r_max, r_max);
        let v = wanted
            .clamp(track.velocity - step, track.velocity + step)
            .clamp(-vmax, vmax);
        let reached = (v - exact).abs() * dt <= ON_TARGET_RAD;
        let next = if reached {
            goal
        } else {
            track.position + v * dt
        };
        // Lagging by less than one master period at full speed is smoothing of
        // the master's timing noise; beyond it the setpoint jumped.
        let limiting = !reached && (goal - next).abs() > vmax * self.master_period.max(dt);
        if limiting && !track.limiting {
            self.limited_events += 1;
        }
        *track = Track {
            position: next,
            velocity: if reached { exact } else { v },
            limiting,
        };
        next
    }
}

/// The master's sample clock as seen from motion-ctrl: when each setpoint was
/// taken, estimated from the arrival times of the sequence numbers.
///
/// The master steps its planner by a fixed period, but its writes arrive with
/// the jitter of its timer and of the network; taking the arrival time as the
/// sample time would turn that jitter into position noise of speed × jitter.
/// Each sequence step is one master period, so the estimate advances by the
/// period per step and is pulled a sixty-fourth of the way towards each
/// arrival (a sixteenth left 5.8 rad/s² of commanded noise at 0.8 rad/s with
/// ±0.3 ms of jitter, a sixty-fourth 1.45); an arrival over a period late (a
/// restart, a long stall) or over half a period early (the back-to-back
/// writes after a stall) starts it afresh.
#[derive(Debug, Clone, Copy, Default)]
pub struct SampleClock {
    /// Estimated sample time of the last sequence, ns on the caller's clock, and that sequence.
    last: Option<(u64, u16)>,
}

impl SampleClock {
    /// Takes in that `sequence` arrived at `arrival_ns`; returns its estimated
    /// sample time, ns. A repeated sequence keeps the previous estimate.
    pub fn observe(&mut self, sequence: u16, arrival_ns: u64, period_ns: u64) -> u64 {
        let est = match self.last {
            Some((t, seq)) if seq == sequence => return t,
            Some((t, seq)) => {
                let steps = u64::from(sequence.wrapping_sub(seq));
                let predicted = t.saturating_add(steps.saturating_mul(period_ns));
                let err = arrival_ns as i128 - predicted as i128;
                // Over a period late (a stall), or so early that it cannot
                // be jitter (the master writing the cycles it owes after a
                // stall, back to back): the grid is lost, start afresh. A
                // clock left to run ahead of such a burst would date its
                // setpoints in the future, and the joint would turn back.
                if err > i128::from(period_ns) || err < -(i128::from(period_ns) / 2) {
                    arrival_ns
                } else {
                    (predicted as i128 + err / 64) as u64
                }
            }
            None => arrival_ns,
        };
        self.last = Some((est, sequence));
        est
    }
}

/// The fastest speed that still stops within `distance`, slowing by `step`
/// per cycle of `dt` and counting this cycle's move: from speed v the moves are
/// v, v − step, … down to the last positive one, and this inverts their sum.
fn braking_speed(distance: f64, step: f64, dt: f64) -> f64 {
    let n = ((0.25 + 2.0 * distance / (step * dt)).sqrt() - 0.5)
        .floor()
        .max(0.0);
    distance / (dt * (n + 1.0)) + step * n / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.002;

    fn limits(max_speed: f64, max_accel: f64) -> [JointLimits; MAX_JOINTS] {
        [JointLimits {
            max_speed,
            max_accel,
        }; MAX_JOINTS]
    }

    #[test]
    fn a_smooth_target_within_the_limits_is_followed_exactly() {
        let mut ip = Interpolator::new(DT, DT, limits(2.0, 20.0));
        ip.reset(0, 0.0);
        // x = A(1 − cos ωt) from rest: at most 1 rad/s and 2 rad/s². The master
        // samples it 0.7 ms before each bus cycle; extrapolating by its
        // feed-forward lands within the curvature term ½·a·age² of the path.
        let (a, w, age) = (0.5, 2.0, 0.0007);
        let x = |t: f64| a * (1.0 - (w * t).cos());
        let v = |t: f64| a * w * (w * t).sin();
        for k in 1..2000 {
            let t = k as f64 * DT;
            let out = ip.step(0, x(t - age), v(t - age), age);
            assert!(
                (out - x(t)).abs() < 0.5 * 2.0 * age * age,
                "cycle {k}: {out} vs {}",
                x(t)
            );
        }
        assert_eq!(ip.limited_events(), 0);
    }

    #[test]
    fn extrapolation_stops_after_two_master_periods() {
        let mut ip = Interpolator::new(DT, DT, limits(2.0, 1e6));
        ip.reset(0, 1.0);
        assert!((ip.step(0, 1.0, 0.5, 0.001) - 1.0005).abs() < 1e-12);
        // An early arrival: the goal is back along the feed-forward.
        assert!((ip.step(0, 1.0, 0.5, -0.001) - 0.9995).abs() < 1e-12);
        assert!((ip.step(0, 1.0, 0.5, 0.0039) - 1.00195).abs() < 1e-12);
        // The master fell silent: however old its setpoint, the joint comes
        // to rest where it is (at this acceleration limit, at once).
        let mut last = 0.0;
        for age_ms in [4, 6, 50, 1000] {
            last = ip.step(0, 1.0, 0.5, age_ms as f64 * 1e-3);
        }
        assert!((last - 1.00195).abs() < 1e-12, "{last}");
        assert_eq!(ip.velocity(0), 0.0);
        assert_eq!(ip.limited_events(), 0);
    }

    #[test]
    fn a_jump_becomes_a_ramp_within_the_limits_without_overshoot() {
        let (vmax, amax) = (1.5, 15.0);
        let mut ip = Interpolator::new(DT, DT, limits(vmax, amax));
        ip.reset(2, 0.0);
        let mut prev = (0.0, 0.0);
        let mut reached_at = None;
        for k in 0..1000 {
            let p = ip.step(2, 0.5, 0.0, 0.0);
            let v = (p - prev.0) / DT;
            let a = (v - prev.1) / DT;
            assert!(v.abs() <= vmax + 1e-9, "cycle {k}: speed {v}");
            assert!(
                a.abs() <= amax * (1.0 + 1e-9),
                "cycle {k}: acceleration {a}"
            );
            assert!(p <= 0.5 + 1e-12, "cycle {k}: overshoot to {p}");
            prev = (p, v);
            if p == 0.5 && reached_at.is_none() {
                reached_at = Some(k);
            }
        }
        // Trapezoid: 0.1 s up, 0.1 s down, 0.233 s cruising, about 0.433 s in all.
        let k = reached_at.expect("the ramp arrives");
        assert!((200..240).contains(&k), "arrived after {k} cycles");
        assert_eq!(ip.limited_events(), 1, "one ramp, one warning");
        assert!(!ip.limiting(2));
        assert_eq!(ip.velocity(2), 0.0);
    }

    #[test]
    fn each_jump_ramps_and_counts_once() {
        let mut ip = Interpolator::new(DT, DT, limits(1.0, 10.0));
        ip.reset(0, 0.0);
        for _ in 0..300 {
            ip.step(0, 0.2, 0.0, 0.0);
        }
        assert_eq!(ip.position(0), 0.2);
        for _ in 0..300 {
            ip.step(0, -0.2, 0.0, 0.0);
        }
        assert_eq!(ip.position(0), -0.2);
        assert_eq!(ip.limited_events(), 2);
    }

    #[test]
    fn a_feed_forward_over_the_speed_limit_is_clamped() {
        let mut ip = Interpolator::new(DT, DT, limits(1.0, 1e6));
        ip.reset(0, 0.0);
        // A hostile feed-forward extrapolates at most at the speed limit.
        let p = ip.step(0, 0.0, 1e9, 0.002);
        assert!((p - 0.002).abs() < 1e-12, "{p}");
    }

    #[test]
    fn a_non_finite_setpoint_holds() {
        let mut ip = Interpolator::new(DT, DT, limits(1.0, 10.0));
        ip.reset(1, 0.3);
        assert_eq!(ip.step(1, f64::NAN, 0.0, 0.0), 0.3);
        assert_eq!(ip.step(1, 0.3, f64::INFINITY, 0.0), 0.3);
        assert_eq!(ip.velocity(1), 0.0);
    }

    #[test]
    fn hold_comes_to_rest_at_the_acceleration_limit() {
        let mut ip = Interpolator::new(DT, DT, limits(1.0, 10.0));
        ip.reset(0, 0.0);
        for _ in 0..100 {
            ip.step(0, 5.0, 0.0, 0.0);
        }
        assert_eq!(ip.velocity(0), 1.0, "cruising at the speed limit");
        let from = ip.position(0);
        let mut cycles = 0;
        while ip.velocity(0) != 0.0 {
            let v = ip.velocity(0);
            ip.hold(0);
            assert!(v - ip.velocity(0) <= 10.0 * DT + 1e-12);
            cycles += 1;
            assert!(cycles < 100, "does not come to rest");
        }
        assert!(
            (50..=51).contains(&cycles),
            "1 rad/s at 10 rad/s² is 0.1 s, not {cycles} cycles"
        );
        // Stopping distance v²/2a = 0.05 rad, give or take the discretisation.
        assert!((ip.position(0) - from - 0.05).abs() < 0.002);
        let rest = ip.position(0);
        ip.hold(0);
        assert_eq!(ip.position(0), rest);
        assert_eq!(ip.limited_events(), 1, "holding is no warning");
    }

    /// What [`chain`] saw after its first 200 cycles.
    struct ChainRun {
        /// Largest commanded acceleration, rad/s².
        accel: f64,
        /// Largest deviation from the path over the last 1000 cycles, rad.
        deviation: f64,
        /// Slowest commanded speed, rad/s (the path never moves back).
        slowest: f64,
    }

    /// The master's setpoints of a smooth path that only moves forward,
    /// sampled every master period on the bus cycles' grid less `phase_ns`,
    /// arriving when `arrival` says (from the sequence and its sample time,
    /// ns), stamped by a [`SampleClock`] and aged at each bus read as
    /// motion-ctrl does.
    fn chain(phase_ns: i64, arrival: impl Fn(usize, i64) -> i64) -> ChainRun {
        const PERIOD: i64 = 2_000_000;
        let (amp, w) = (2.0, 0.4);
        let x = |t: f64| amp * (1.0 - (w * t).cos());
        let v = |t: f64| amp * w * (w * t).sin();
        let mut ip = Interpolator::new(DT, DT, limits(2.0, 40.0));
        ip.reset(0, 0.0);
        let mut clock = SampleClock::default();
        // The newest setpoint that has arrived: (target, feed-forward, stamp ns).
        let mut latest: Option<(f64, f64, u64)> = None;
        let mut next = 0usize;
        let mut run = ChainRun {
            accel: 0.0,
            deviation: 0.0,
            slowest: f64::INFINITY,
        };
        let mut prev = (0.0, 0.0);
        for k in 1..3000i64 {
            let read = k * PERIOD;
            // Every setpoint that arrived by this read, in order.
            loop {
                let sample = next as i64 * PERIOD - phase_ns;
                let at = arrival(next, sample);
                if at > read {
                    break;
                }
                let t = sample as f64 * 1e-9;
                let stamp = clock.observe(next as u16, at.max(0) as u64, PERIOD as u64);
                latest = Some((x(t), v(t), stamp));
                next += 1;
            }
            let Some((target, ff, stamp)) = latest else {
                continue;
            };
            let age = (read - stamp as i64) as f64 * 1e-9;
            let p = ip.step(0, target, ff, age);
            let vel = (p - prev.0) / DT;
            if k > 200 {
                run.accel = run.accel.max(((vel - prev.1) / DT).abs());
                run.slowest = run.slowest.min(vel);
            }
            if k > 2000 {
                run.deviation = run.deviation.max((p - x(read as f64 * 1e-9)).abs());
            }
            prev = (p, vel);
        }
        run
    }

    #[test]
    fn setpoints_arriving_around_the_bus_read_are_followed_smoothly() {
        // The master's and the bus's 2 ms cycles run on one clock at a phase
        // set at start-up. Whatever the phase, and with a setpoint now and then
        // arriving just after the read it was meant for, the commanded motion
        // follows the path (at most 0.32 rad/s²) with the sample clock's small
        // noise (1.45 rad/s² here; 5.8 with a clock gain of 1/16), not the
        // stutter at the acceleration limit (40 rad/s²) that a horizon of one
        // period and ages clamped at zero gave in three phases of ten: the
        // torque discs read a stutter as an external force. The lag is the
        // transit, 0.3 ms at up to 0.8 rad/s.
        let jitter = [0, 150_000, -150_000, 300_000, -50_000, 100_000, -300_000];
        for phase_us in (0..2000).step_by(100) {
            let run = chain(phase_us * 1000, |seq, sample| {
                sample + 300_000 + jitter[seq % jitter.len()]
            });
            assert!(
                run.accel < 2.0,
                "phase {phase_us} µs: commanded {:.2} rad/s²",
                run.accel
            );
            assert!(
                run.deviation < 3e-4,
                "phase {phase_us} µs: {:.2e} rad off the path",
                run.deviation
            );
        }
    }

    #[test]
    fn a_burst_of_setpoints_after_a_stall_of_the_master_never_moves_back() {
        // The master stalls for 20 ms, then writes the cycles it owes back to
        // back, 0.2 ms apart. They are all late: the joint catches up, and
        // never turns back on a sample clock that runs ahead of them.
        for phase_us in (0..2000).step_by(250) {
            let run = chain(phase_us * 1000, |seq, sample| match seq {
                1000..=1010 => {
                    (1010 * 2_000_000 - phase_us * 1000) + 300_000 + (seq as i64 - 1000) * 200_000
                }
                _ => sample + 300_000,
            });
            assert!(
                run.slowest >= 0.0,
                "phase {phase_us} µs: moved back at {:.3} rad/s",
                run.slowest
            );
            assert!(
                run.deviation < 3e-4,
                "phase {phase_us} µs: {:.2e} rad off the path after the stall",
                run.deviation
            );
        }
    }

    #[test]
    fn the_sample_clock_filters_arrival_jitter() {
        let mut c = SampleClock::default();
        let period = 2_000_000;
        // Arrivals 0.3 ms after each sample, ±0.5 ms of timer jitter.
        let jitter = [0, 500_000, -500_000, 250_000, -250_000];
        let mut worst = 0i64;
        for k in 0..400u64 {
            let arrival = (k * period + 300_000) as i64 + jitter[(k % 5) as usize];
            let est = c.observe(k as u16, arrival as u64, period) as i64;
            if k > 100 {
                worst = worst.max((est - (k * period + 300_000) as i64).abs());
            }
        }
        assert!(worst < 200_000, "estimate off by {worst} ns");
        // A repeated sequence keeps its time; a jump of several periods starts afresh.
        let t = c.observe(399, 10, period);
        assert_eq!(t, c.observe(399, 10_000_000_000, period));
        assert_eq!(c.observe(5, 2_000_000_000_000, period), 2_000_000_000_000);
    }

    #[test]
    fn braking_speed_inverts_the_stopping_distance() {
        let (step, dt) = (0.02, 0.002);
        for v in [0.0, 0.005, 0.02, 0.03, 0.5, 1.234] {
            // Moves v, v − step, …: the distance they cover.
            let (mut d, mut u) = (0.0, v);
            while u > 0.0 {
                d += u * dt;
                u -= step;
            }
            assert!((braking_speed(d, step, dt) - v).abs() < 1e-9, "{v}");
        }
    }

    #[test]
    fn reset_starts_at_rest() {
        let mut ip = Interpolator::new(DT, DT, limits(1.0, 10.0));
        ip.reset(0, 0.0);
        for _ in 0..50 {
            ip.step(0, 1.0, 0.0, 0.0);
        }
        assert!(ip.velocity(0) > 0.5);
        ip.reset(0, 0.4);
        assert_eq!((ip.position(0), ip.velocity(0)), (0.4, 0.0));
        // From rest the first cycle accelerates by at most amax·dt.
        let p = ip.step(0, 1.0, 0.0, 0.0);
        assert!((p - 0.4 - 10.0 * DT * DT).abs() < 1e-12, "{p}");
    }
}
