//! A bounded fuzzing campaign of the assembly file parser: damaged copies of
//! the real assembly files (lines dropped or repeated, values and keys
//! replaced, bytes flipped) are read without a panic; each is either a valid
//! assembly whose FK is finite, or an error that names the file.
//! `PROPTEST_CASES=200000 cargo test --release -p kinematics --test fuzz_assembly`
//! runs longer.

use kinematics::{Assembly, Catalog};
use proptest::prelude::*;

const FILES: [(&str, &str); 4] = [
    (
        "paper-6dof.toml",
        include_str!("../data/assemblies/paper-6dof.toml"),
    ),
    (
        "ref-4dof.toml",
        include_str!("../data/assemblies/ref-4dof.toml"),
    ),
    (
        "ref-5dof.toml",
        include_str!("../data/assemblies/ref-5dof.toml"),
    ),
    (
        "ref-7dof.toml",
        include_str!("../data/assemblies/ref-7dof.toml"),
    ),
];

/// One damage to a file's lines.
#[derive(Debug, Clone)]
enum Damage {
    Drop(usize),
    Repeat(usize),
    Value(usize, String),
    Key(usize, String),
    Flip(usize, u8),
}

fn damage() -> impl Strategy<Value = Damage> {
    let word = prop::sample::select(vec![
        "\"J110\"",
        "\"J999\"",
        "\"rotary\"",
        "\"swing\"",
        "\"wormhole\"",
        "-1e300",
        "1e309",
        "nan",
        "0",
        "-0.0",
        "true",
        "[]",
        "{}",
        "\"\"",
        "360.5",
        "-180.0",
        "\"perpendicular\"",
    ])
    .prop_map(str::to_string);
    let key = prop::sample::select(vec![
        "joint",
        "link",
        "size",
        "name",
        "lower",
        "upper",
        "reversed",
        "theta_deg",
        "beta_deg",
        "payload_kg",
        "mass",
        "[[module]]",
        "[module]",
    ])
    .prop_map(str::to_string);
    prop_oneof![
        (0usize..200).prop_map(Damage::Drop),
        (0usize..200).prop_map(Damage::Repeat),
        (0usize..200, word).prop_map(|(l, w)| Damage::Value(l, w)),
        (0usize..200, key).prop_map(|(l, k)| Damage::Key(l, k)),
        (0usize..8000, any::<u8>()).prop_map(|(i, b)| Damage::Flip(i, b)),
    ]
}

fn apply(text: &str, damages: &[Damage]) -> String {
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    for d in damages {
        let n = lines.len().max(1);
        match d {
            Damage::Drop(l) => {
                if !lines.is_empty() {
                    lines.remove(l % n);
                }
            }
            Damage::Repeat(l) => {
                if !lines.is_empty() {
                    let x = lines[l % n].clone();
                    lines.insert(l % n, x);
                }
            }
            Damage::Value(l, w) => {
                if let Some(line) = lines.get_mut(l % n) {
                    if let Some((k, _)) = line.split_once('=') {
                        *line = format!("{k}= {w}");
                    }
                }
            }
            Damage::Key(l, k) => {
                if let Some(line) = lines.get_mut(l % n) {
                    if let Some((_, v)) = line.split_once('=') {
                        *line = format!("{k} ={v}");
                    } else {
                        *line = k.clone();
                    }
                }
            }
            Damage::Flip(i, b) => {
                let mut bytes = lines.join("\n").into_bytes();
                if !bytes.is_empty() {
                    let at = i % bytes.len();
                    bytes[at] = *b;
                }
                lines = String::from_utf8_lossy(&bytes)
                    .lines()
                    .map(str::to_string)
                    .collect();
            }
        }
    }
    lines.join("\n")
}

fn cases() -> ProptestConfig {
    ProptestConfig::with_cases(
        std::env::var("PROPTEST_CASES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(20_000),
    )
}

proptest! {
    #![proptest_config(cases())]

    #[test]
    fn a_damaged_assembly_file_is_an_assembly_or_an_error_naming_the_file(
        which in 0usize..4,
        damages in prop::collection::vec(damage(), 1..4),
    ) {
        let catalog = Catalog::builtin();
        let (name, text) = FILES[which];
        let damaged = apply(text, &damages);
        match Assembly::from_toml_str(&damaged, name, &catalog) {
            Ok(arm) => {
                let q = vec![0.3; arm.dof()];
                let x = arm.fk(&q);
                prop_assert!(x.translation.vector.iter().all(|c| c.is_finite()), "{damaged}");
            }
            Err(e) => {
                let text = e.to_string();
                prop_assert!(text.contains(name), "the error does not name the file: {text}");
            }
        }
    }
}
