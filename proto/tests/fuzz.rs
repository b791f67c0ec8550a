//! Bounded fuzzing campaigns (proptest; cargo-fuzz needs a nightly compiler
//! that this project's machines do not have): the NDJSON parser and the
//! CANopen frame and SDO decoders take any input without panicking, answer
//! bad input with an error that says what was wrong, and whatever they accept
//! encodes back to what they read.
//!
//! `PROPTEST_CASES=1000000 cargo test --release -p proto --test fuzz` runs a
//! longer campaign (see docs/scenarios.md).

use proptest::prelude::*;
use proto::canopen::{
    CanFrame, Cob, Emcy, NmtCommand, NmtState, Rpdo1, SdoRequest, SdoResponse, Tpdo1, Tpdo2,
};
use proto::hmi::{parse_client_line, ClientMessage, Command};

fn cases(default: u32) -> ProptestConfig {
    let n = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default);
    ProptestConfig::with_cases(n)
}

/// JSON-ish text: fragments of the real messages glued at random, so that
/// the parser sees near-misses and not only noise.
fn jsonish() -> impl Strategy<Value = String> {
    let pieces = prop::sample::select(vec![
        "{",
        "}",
        "[",
        "]",
        ",",
        ":",
        "\"type\"",
        "\"request\"",
        "\"hello\"",
        "\"id\"",
        "\"op\"",
        "\"args\"",
        "\"move_j\"",
        "\"target\"",
        "\"speed\"",
        "\"jog\"",
        "\"frame\"",
        "\"tool\"",
        "\"token\"",
        "\"protocol\"",
        "1",
        "-1",
        "1e309",
        "0.5",
        "null",
        "true",
        "\"\"",
        "\"\\u0000\"",
        "18446744073709551616",
        " ",
        "\"role\"",
        "\"operator\"",
    ]);
    prop::collection::vec(pieces, 0..40).prop_map(|v| v.concat())
}

proptest! {
    #![proptest_config(cases(20_000))]

    #[test]
    fn any_text_is_a_message_or_a_bad_request_with_a_message(line in "\\PC{0,300}") {
        check_line(&line)?;
    }

    #[test]
    fn near_miss_json_is_a_message_or_a_bad_request(line in jsonish()) {
        check_line(&line)?;
    }

    #[test]
    fn any_request_is_a_command_or_a_clear_error(
        op in prop::sample::select(vec!["enable", "move_j", "move_l", "move_p", "jog", "ik", "fk",
            "run_program", "set_mode", "set_payload", "set_speed_override", "subscribe", "nope"]),
        args in jsonish(),
    ) {
        let line = format!("{{\"type\":\"request\",\"id\":5,\"op\":\"{op}\",\"args\":{args}}}");
        if let Ok(ClientMessage::Request(r)) = parse_client_line(&line) {
            if let Err(e) = Command::parse(&r) {
                prop_assert!(!e.message.trim().is_empty(), "{}: an error without a message", line);
            }
        }
    }

    #[test]
    fn any_frame_decodes_or_errs_and_what_decodes_encodes_back(
        id in 0u16..0x800,
        data in prop::collection::vec(any::<u8>(), 0..=8),
    ) {
        let frame = CanFrame::new(id, &data).expect("11 bits and at most 8 bytes");
        let node = (id & 0x7F) as u8;
        let _ = Cob::of(&frame);
        if let Ok(t) = Tpdo1::decode(&frame) {
            prop_assert_eq!(Tpdo1::decode(&t.frame(node)).unwrap(), t);
        }
        if let Ok(t) = Tpdo2::decode(&frame) {
            prop_assert_eq!(Tpdo2::decode(&t.frame(node)).unwrap(), t);
        }
        if let Ok(r) = Rpdo1::decode(&frame) {
            prop_assert_eq!(Rpdo1::decode(&r.frame(node)).unwrap(), r);
        }
        if let Ok(e) = Emcy::decode(&frame) {
            prop_assert_eq!(Emcy::decode(&e.frame(node)).unwrap(), e);
        }
        if let Ok(s) = NmtState::decode(&frame) {
            prop_assert_eq!(NmtState::decode(&s.heartbeat(node)).unwrap(), s);
        }
        if let Ok((cmd, target)) = NmtCommand::decode(&frame) {
            prop_assert_eq!(NmtCommand::decode(&cmd.frame(target)).unwrap(), (cmd, target));
        }
        match SdoRequest::decode(&frame) {
            Ok(r) => {
                let again = r.frame(node).expect("a decoded request encodes");
                prop_assert_eq!(SdoRequest::decode(&again).unwrap(), r);
            }
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
        match SdoResponse::decode(&frame) {
            Ok(r) => {
                let again = r.frame(node).expect("a decoded response encodes");
                prop_assert_eq!(SdoResponse::decode(&again).unwrap(), r);
            }
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
    }
}

fn check_line(line: &str) -> Result<(), TestCaseError> {
    match parse_client_line(line) {
        Ok(_) => Ok(()),
        Err(r) => {
            let v = serde_json::to_value(&r).expect("a response serializes");
            prop_assert_eq!(&v["ok"], &serde_json::json!(false));
            prop_assert_eq!(&v["error"]["code"], &serde_json::json!("bad_request"));
            let message = v["error"]["message"].as_str().unwrap_or("");
            prop_assert!(
                message.contains("send one JSON object per line"),
                "{}",
                message
            );
            Ok(())
        }
    }
}
