//! Fault injection: which faults are active and what they do to each drive's frames.

use proto::canopen::CanFrame;
use proto::sim::{FaultKind, FaultRequest};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::drive::Condition;

/// The hardware condition a fault kind sets in a drive, if it is one.
pub fn condition_of(kind: FaultKind) -> Option<Condition> {
    match kind {
        FaultKind::PowerLoss => Some(Condition::PowerLoss),
        FaultKind::Encoder => Some(Condition::Encoder),
        FaultKind::Overtemperature => Some(Condition::Overtemperature),
        FaultKind::BrakeFailure => Some(Condition::BrakeFailure),
        FaultKind::Silent | FaultKind::CanDrop | FaultKind::CanCorrupt => None,
    }
}

/// The active injected faults and the dice they roll.
#[derive(Debug, Clone)]
pub struct FaultInjector {
    /// Active faults; one per (joint, kind).
    faults: Vec<FaultRequest>,
    /// Source of the drop and corrupt decisions, seeded so runs repeat.
    rng: ChaCha8Rng,
    /// Frames dropped so far.
    dropped: u64,
    /// Frames corrupted so far.
    corrupted: u64,
}

impl FaultInjector {
    /// No faults; `seed` makes the random decisions repeatable.
    pub fn new(seed: u64) -> Self {
        Self {
            faults: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x6661_756c_7473),
            dropped: 0,
            corrupted: 0,
        }
    }

    /// Checks a request against an arm of `dof` joints; the message says what to fix.
    pub fn validate(request: &FaultRequest, dof: usize) -> Result<(), String> {
        if let Some(j) = request.joint {
            if j == 0 || usize::from(j) > dof {
                return Err(format!(
                    "joint {j} does not exist: joints count from 1 to {dof}"
                ));
            }
        }
        let rated = matches!(request.kind, FaultKind::CanDrop | FaultKind::CanCorrupt);
        match (rated, request.rate) {
            (true, None) => return Err("can_drop and can_corrupt need a rate in [0, 1]".into()),
            (true, Some(r)) if !(0.0..=1.0).contains(&r) => {
                return Err(format!(
                    "rate {r} is outside [0, 1]; give a probability per frame"
                ))
            }
            (false, Some(_)) => {
                return Err("rate applies only to can_drop and can_corrupt; leave it out".into())
            }
            _ => {}
        }
        if condition_of(request.kind).is_some() && request.joint.is_none() {
            return Err(format!(
                "{:?} is a fault of one drive: give the joint (1 to {dof})",
                request.kind
            )
            .to_lowercase());
        }
        Ok(())
    }

    /// Adds a validated fault, replacing one of the same kind on the same joint.
    pub fn add(&mut self, request: FaultRequest) {
        self.faults
            .retain(|f| !(f.kind == request.kind && f.joint == request.joint));
        self.faults.push(request);
    }

    /// Clears every fault and returns them.
    pub fn clear(&mut self) -> Vec<FaultRequest> {
        std::mem::take(&mut self.faults)
    }

    /// The active faults.
    pub fn faults(&self) -> &[FaultRequest] {
        &self.faults
    }

    /// Frames dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Frames corrupted so far.
    pub fn corrupted(&self) -> u64 {
        self.corrupted
    }

    fn rate(&self, node: u8, kind: FaultKind) -> f64 {
        self.faults
            .iter()
            .filter(|f| f.kind == kind && f.joint.is_none_or(|j| j == node))
            .map(|f| f.rate.unwrap_or(1.0))
            .fold(0.0, f64::max)
    }

    fn roll(&mut self, p: f64) -> bool {
        p > 0.0 && self.rng.random::<f64>() < p
    }

    /// Whether a frame to `node` is lost on its way in.
    pub fn drop_incoming(&mut self, node: u8) -> bool {
        let p = self.rate(node, FaultKind::CanDrop);
        let lost = self.roll(p);
        self.dropped += u64::from(lost);
        lost
    }

    /// Applies silence, loss and corruption to the frames `node` produced, `out[start..]`.
    pub fn filter_outgoing(&mut self, node: u8, out: &mut Vec<CanFrame>, start: usize) {
        if out.len() == start {
            return;
        }
        if self.rate(node, FaultKind::Silent) > 0.0 {
            out.truncate(start);
            return;
        }
        let drop = self.rate(node, FaultKind::CanDrop);
        let corrupt = self.rate(node, FaultKind::CanCorrupt);
        if drop == 0.0 && corrupt == 0.0 {
            return;
        }
        let mut i = start;
        while i < out.len() {
            if self.roll(drop) {
                out.remove(i);
                self.dropped += 1;
                continue;
            }
            if self.roll(corrupt) {
                corrupt_frame(&mut out[i], &mut self.rng);
                self.corrupted += 1;
            }
            i += 1;
        }
    }
}

/// Damages a frame the way a receiver would see a bad one: a flipped data bit, or a wrong length.
fn corrupt_frame(frame: &mut CanFrame, rng: &mut ChaCha8Rng) {
    if frame.len > 0 && rng.random::<bool>() {
        let bit = rng.random_range(0..u32::from(frame.len) * 8);
        frame.data[(bit / 8) as usize] ^= 1 << (bit % 8);
    } else {
        let len = frame.len;
        frame.len = if len >= 8 { len - 1 } else { len + 1 };
        for b in frame.data.iter_mut().skip(usize::from(frame.len)) {
            *b = 0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(joint: Option<u8>, kind: FaultKind, rate: Option<f64>) -> FaultRequest {
        FaultRequest { joint, kind, rate }
    }

    #[test]
    fn validation_names_what_to_fix() {
        let e = FaultInjector::validate(&req(Some(7), FaultKind::Encoder, None), 6).unwrap_err();
        assert!(e.contains("joint 7"), "{e}");
        let e = FaultInjector::validate(&req(None, FaultKind::CanDrop, Some(1.5)), 6).unwrap_err();
        assert!(e.contains("[0, 1]"), "{e}");
        let e = FaultInjector::validate(&req(None, FaultKind::PowerLoss, None), 6).unwrap_err();
        assert!(e.contains("give the joint"), "{e}");
        assert!(
            FaultInjector::validate(&req(Some(2), FaultKind::CanCorrupt, Some(0.5)), 6).is_ok()
        );
    }

    #[test]
    fn silent_drops_everything_and_drop_rate_is_about_right() {
        let frame = CanFrame::new(0x181, &[1, 2, 3]).unwrap();
        let mut inj = FaultInjector::new(1);
        inj.add(req(Some(1), FaultKind::Silent, None));
        let mut out = vec![frame; 5];
        inj.filter_outgoing(1, &mut out, 2);
        assert_eq!(out.len(), 2);
        let mut other = vec![frame; 3];
        inj.filter_outgoing(2, &mut other, 0);
        assert_eq!(other.len(), 3, "node 2 is not silent");

        let mut inj = FaultInjector::new(1);
        inj.add(req(None, FaultKind::CanDrop, Some(0.25)));
        let lost = (0..4000).filter(|_| inj.drop_incoming(3)).count();
        assert!((800..1200).contains(&lost), "{lost}");
    }

    #[test]
    fn corruption_changes_each_frame_it_hits() {
        let frame = CanFrame::new(0x181, &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        let mut inj = FaultInjector::new(3);
        inj.add(req(Some(1), FaultKind::CanCorrupt, Some(1.0)));
        let mut out = vec![frame; 20];
        inj.filter_outgoing(1, &mut out, 0);
        assert!(out.iter().all(|f| *f != frame));
        assert_eq!(inj.corrupted(), 20);
    }
}
