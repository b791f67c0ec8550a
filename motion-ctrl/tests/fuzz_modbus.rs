//! A bounded fuzzing campaign of the Modbus request handling (the register
//! map behind every function code): any start, count and values are answered
//! with data or exception 02/03, never a panic; nothing outside the map is
//! read; the feedback block is never written; a refused write changes
//! nothing; an accepted write reads back as written.
//! `PROPTEST_CASES=1000000 cargo test --release -p motion-ctrl --test fuzz_modbus` runs longer.

use motion_ctrl::register_map::RegisterMap;
use proptest::prelude::*;
use proto::modbus::{feedback, setpoint, MapError};

fn cases() -> ProptestConfig {
    ProptestConfig::with_cases(
        std::env::var("PROPTEST_CASES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(20_000),
    )
}

/// Addresses near the map's edges more often than elsewhere.
fn address() -> impl Strategy<Value = u16> {
    prop_oneof![
        0u16..=setpoint::LEN + 2,
        feedback::MIRROR_BASE - 2..=feedback::MIRROR_BASE + feedback::LEN + 2,
        any::<u16>(),
    ]
}

fn count() -> impl Strategy<Value = u16> {
    prop_oneof![0u16..=130, any::<u16>()]
}

fn inside(start: u16, count: u16, base: u16, len: u16) -> bool {
    count > 0
        && start >= base
        && u32::from(start) + u32::from(count) <= u32::from(base) + u32::from(len)
}

proptest! {
    #![proptest_config(cases())]

    #[test]
    fn reads_answer_inside_the_map_and_refuse_outside(start in address(), n in count()) {
        let map = RegisterMap::new();
        let holding = map.read_holding(start, n);
        let in_map = n <= 125
            && (inside(start, n, 0, setpoint::LEN) || inside(start, n, feedback::MIRROR_BASE, feedback::LEN));
        match holding {
            Ok(words) => {
                prop_assert!(in_map, "read {n} at {start} answered");
                prop_assert_eq!(words.len(), usize::from(n));
            }
            Err(e) => prop_assert!(!in_map || e == MapError::IllegalValue, "{:?} at {}+{}", e, start, n),
        }
        let input = map.read_input(start, n);
        let in_input = n <= 125 && inside(start, n, 0, feedback::LEN);
        prop_assert_eq!(input.is_ok(), in_input, "input read {} at {}", n, start);
    }

    #[test]
    fn writes_change_the_setpoints_only_when_accepted(
        start in address(),
        values in prop::collection::vec(any::<u16>(), 0..130),
        read_start in address(),
        read_n in count(),
    ) {
        let mut map = RegisterMap::new();
        let before = map.clone();
        match map.write(start, &values) {
            Ok(()) => {
                prop_assert!(inside(start, values.len() as u16, 0, setpoint::LEN), "a write at {} was accepted", start);
                prop_assert_eq!(map.read_holding(start, values.len() as u16).unwrap(), values.clone());
            }
            Err(_) => prop_assert_eq!(&map, &before, "a refused write changed the map"),
        }
        let before = map.clone();
        match map.read_write(read_start, read_n, start, &values) {
            Ok(words) => prop_assert_eq!(words.len(), usize::from(read_n)),
            Err(_) => prop_assert_eq!(&map, &before, "a refused read/write changed the map"),
        }
        // The feedback block is never written, whatever is asked.
        let fb = map.read_holding(feedback::MIRROR_BASE, feedback::LEN).unwrap();
        prop_assert!(fb.iter().all(|w| *w == 0));
    }
}
