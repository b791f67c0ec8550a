//! The module catalog: what each joint size and link module weighs and can do.

use std::collections::BTreeMap;

use serde::Deserialize;

use crate::error::Error;

/// The catalog shipped with the crate, embedded so binaries work anywhere.
pub(crate) const BUILTIN_CATALOG: &str = include_str!("../data/catalog.toml");

/// Figures of one joint module size (J110, J90, J70), in SI units.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSize {
    /// Module mass, kg.
    pub mass: f64,
    /// Continuous output torque, N·m.
    pub rated_torque: f64,
    /// Short-time output torque, N·m.
    pub peak_torque: f64,
    /// Output speed limit, rad/s.
    pub max_speed: f64,
    /// Total reduction, harmonic × spur.
    pub gear_ratio: f64,
    /// Torque the power-off brake holds, N·m.
    pub brake_holding_torque: f64,
    /// Housing diameter, m (for inertia and URDF geometry).
    pub diameter: f64,
    /// Housing length, m.
    pub length: f64,
    /// Output encoder resolution, bits per turn.
    pub encoder_bits: u32,
    /// Standard deviation of the output torque sensor, N·m.
    pub torque_noise: f64,
    /// Rotor inertia reflected to the output (rotor × ratio²), kg·m².
    pub armature: f64,
}

/// The module catalog: joint sizes, link module masses and tube mass.
#[derive(Debug, Clone, PartialEq)]
pub struct Catalog {
    /// Joint module sizes by name.
    pub joints: BTreeMap<String, JointSize>,
    /// Link module masses by link type, kg.
    pub links: BTreeMap<String, f64>,
    /// Tube mass per metre of connection length, kg/m.
    pub tube_kg_per_m: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CatalogFile {
    tube_kg_per_m: f64,
    joint: BTreeMap<String, JointSizeFile>,
    link: BTreeMap<String, LinkFile>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct JointSizeFile {
    mass_kg: f64,
    rated_torque_nm: f64,
    peak_torque_nm: f64,
    max_speed_deg_s: f64,
    harmonic_ratio: f64,
    spur_ratio: f64,
    brake_holding_nm: f64,
    diameter_mm: f64,
    length_mm: f64,
    encoder_bits: u32,
    torque_noise_nm: f64,
    rotor_inertia_kgm2: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LinkFile {
    mass_kg: f64,
}

/// Turns a TOML error into ours, with the line and column it points at.
pub(crate) fn toml_error(file: &str, text: &str, err: &toml::de::Error) -> Error {
    let place = match err.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
            format!("line {line}, column {column}")
        }
        None => "file".to_string(),
    };
    let what = err.message().trim().to_string();
    Error::Invalid {
        file: file.to_string(),
        place,
        what: format!("{what}; fix the file (see kinematics/data/catalog.toml for the format)"),
    }
}

impl Catalog {
    /// The catalog embedded in the crate (`kinematics/data/catalog.toml`).
    pub fn builtin() -> Catalog {
        // The embedded file is checked by a unit test, so this cannot fail
        // in a released build.
        Catalog::from_toml_str(BUILTIN_CATALOG, "builtin:catalog.toml")
            .expect("the embedded catalog is valid")
    }

    /// Parses a catalog; `file` names it in errors.
    pub fn from_toml_str(text: &str, file: &str) -> Result<Catalog, Error> {
        let raw: CatalogFile = toml::from_str(text).map_err(|e| toml_error(file, text, &e))?;
        let invalid = |place: String, what: String| Error::Invalid {
            file: file.to_string(),
            place,
            what,
        };
        if !(raw.tube_kg_per_m.is_finite() && raw.tube_kg_per_m >= 0.0) {
            return Err(invalid(
                "tube_kg_per_m".into(),
                "tube mass must be a finite number of kg per metre, zero or more".into(),
            ));
        }
        let mut joints = BTreeMap::new();
        for (name, j) in raw.joint {
            let positive = [
                ("mass_kg", j.mass_kg),
                ("rated_torque_nm", j.rated_torque_nm),
                ("peak_torque_nm", j.peak_torque_nm),
                ("max_speed_deg_s", j.max_speed_deg_s),
                ("harmonic_ratio", j.harmonic_ratio),
                ("spur_ratio", j.spur_ratio),
                ("diameter_mm", j.diameter_mm),
                ("length_mm", j.length_mm),
                ("rotor_inertia_kgm2", j.rotor_inertia_kgm2),
            ];
            for (field, value) in positive {
                if !(value.is_finite() && value > 0.0) {
                    return Err(invalid(
                        format!("joint.{name}.{field}"),
                        format!("{field} is {value}; it must be a positive number"),
                    ));
                }
            }
            if j.peak_torque_nm < j.rated_torque_nm {
                return Err(invalid(
                    format!("joint.{name}.peak_torque_nm"),
                    "peak torque is below rated torque; swap or correct them".into(),
                ));
            }
            joints.insert(
                name,
                JointSize {
                    mass: j.mass_kg,
                    rated_torque: j.rated_torque_nm,
                    peak_torque: j.peak_torque_nm,
                    max_speed: j.max_speed_deg_s.to_radians(),
                    gear_ratio: j.harmonic_ratio * j.spur_ratio,
                    brake_holding_torque: j.brake_holding_nm,
                    diameter: j.diameter_mm / 1000.0,
                    length: j.length_mm / 1000.0,
                    encoder_bits: j.encoder_bits,
                    torque_noise: j.torque_noise_nm,
                    armature: j.rotor_inertia_kgm2 * (j.harmonic_ratio * j.spur_ratio).powi(2),
                },
            );
        }
        let mut links = BTreeMap::new();
        for (name, l) in raw.link {
            if !(l.mass_kg.is_finite() && l.mass_kg >= 0.0) {
                return Err(invalid(
                    format!("link.{name}.mass_kg"),
                    "link mass must be a finite number of kg, zero or more".into(),
                ));
            }
            links.insert(name, l.mass_kg);
        }
        Ok(Catalog {
            joints,
            links,
            tube_kg_per_m: raw.tube_kg_per_m,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_catalog_has_the_reference_sizes() {
        let c = Catalog::builtin();
        let j110 = &c.joints["J110"];
        assert_eq!(j110.mass, 3.6);
        assert!((j110.gear_ratio - 160.0).abs() < 1e-12);
        assert_eq!(c.joints["J70"].peak_torque, 22.0);
        assert_eq!(c.tube_kg_per_m, 1.5);
    }

    #[test]
    fn a_missing_field_names_file_and_line() {
        let text = "tube_kg_per_m = 1.5\n[joint.J1]\nmass_kg = 1.0\n[link.x]\nmass_kg = 0.1\n";
        let err = Catalog::from_toml_str(text, "c.toml").unwrap_err();
        let msg = err.to_string();
        assert!(msg.starts_with("c.toml: line 2"), "{msg}");
        assert!(msg.contains("rated_torque_nm"), "{msg}");
    }
}
