//! Kinematics for the 3D view and the assembly builder, computed here with the `kinematics` crate.
//!
//! `GET /api/urdf` is the arm master-pc runs (by the welcome's assembly
//! name); the builder endpoints take an assembly description as JSON — the
//! repo's assembly file (`kinematics/data/assemblies/*.toml`) with its
//! `[[module]]` list as `"modules"` — and answer its check, FK, IK, URDF or
//! the file text itself. None of them touches the arm. Every logged-in role
//! may use them.

use axum::body::Bytes;
use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use kinematics::{rotation_from_rpy, rpy_from_rotation, Assembly, Catalog};
use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::api::{self, ApiError};
use crate::http::AppState;

/// The built-in assemblies' files, for the builder to start from.
const BUILTIN_FILES: [(&str, &str); 4] = [
    (
        "paper-6dof",
        include_str!("../../kinematics/data/assemblies/paper-6dof.toml"),
    ),
    (
        "ref-4dof",
        include_str!("../../kinematics/data/assemblies/ref-4dof.toml"),
    ),
    (
        "ref-5dof",
        include_str!("../../kinematics/data/assemblies/ref-5dof.toml"),
    ),
    (
        "ref-7dof",
        include_str!("../../kinematics/data/assemblies/ref-7dof.toml"),
    ),
];

/// Most modules one described assembly may have.
pub const MAX_MODULES: usize = 64;

/// One module of a described assembly: the fields of a `[[module]]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModuleSpec {
    /// `rotary`, `swing` or `prismatic` for a joint module.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joint: Option<String>,
    /// A link module of the catalog (`perpendicular`, `parallel`, `flange`, `tube`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub link: Option<String>,
    /// The joint's name.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// The joint module's size from the catalog (`J110`, `J90`, `J70`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub size: Option<String>,
    /// Counts the joint angle the other way round.
    #[serde(default, skip_serializing_if = "is_false")]
    pub reversed: bool,
    /// Lower limit, degrees (mm for prismatic).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lower: Option<f64>,
    /// Upper limit, degrees (mm for prismatic).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub upper: Option<f64>,
    /// Fixed θ, degrees.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub theta_deg: f64,
    /// Fixed β, degrees.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub beta_deg: f64,
    /// Connection length h, mm.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub h_mm: f64,
    /// Connection length l, mm.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub l_mm: f64,
}

fn is_false(b: &bool) -> bool {
    !*b
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

fn default_payload() -> f64 {
    1.0
}

/// An assembly as the builder sends it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AssemblySpec {
    /// The assembly's name.
    pub name: String,
    /// Payload at the flange, kg (default 1).
    #[serde(default = "default_payload")]
    pub payload_kg: f64,
    /// The modules, base first.
    pub modules: Vec<ModuleSpec>,
}

/// The file form: the same fields with the list named `module`, as the repo's files have it.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct AssemblyFileForm {
    name: String,
    #[serde(default = "default_payload")]
    payload_kg: f64,
    module: Vec<ModuleSpec>,
}

impl AssemblySpec {
    /// The assembly file text in the repo's format.
    pub fn to_file_text(&self) -> String {
        let body = toml::to_string(&AssemblyFileForm {
            name: self.name.clone(),
            payload_kg: self.payload_kg,
            module: self.modules.clone(),
        })
        .expect("an assembly description serializes to TOML");
        format!(
            "# Assembly {:?}, exported from the modarm console's assembly builder.\n\
             # Lengths in mm, angles in degrees; see kinematics/data/assemblies/paper-6dof.toml.\n{body}",
            self.name
        )
    }

    /// Builds the assembly from the built-in catalog; `Err` is the kinematics crate's message.
    pub fn build(&self) -> Result<Assembly, String> {
        if self.modules.is_empty() {
            return Err(
                "the assembly has no modules; add joint and link modules, base first".into(),
            );
        }
        if self.modules.len() > MAX_MODULES {
            return Err(format!(
                "the assembly has {} modules; at most {MAX_MODULES} are allowed",
                self.modules.len()
            ));
        }
        Assembly::from_toml_str(&self.to_file_text(), "builder", &Catalog::builtin())
            .map_err(|e| e.to_string())
    }

    /// Reads a built-in assembly's file into a description.
    pub fn from_file_text(text: &str) -> Result<AssemblySpec, String> {
        let f: AssemblyFileForm = toml::from_str(text).map_err(|e| e.to_string())?;
        Ok(AssemblySpec {
            name: f.name,
            payload_kg: f.payload_kg,
            modules: f.module,
        })
    }
}

const SPEC_SHAPE: &str = r#"{"name":"my-arm","payload_kg":1.0,"modules":[{"joint":"rotary","name":"j1","size":"J110","lower":-180,"upper":180},{"link":"perpendicular","theta_deg":-90,"beta_deg":90},…]}"#;

fn built(spec: &AssemblySpec) -> Result<Assembly, ApiError> {
    spec.build().map_err(|e| {
        ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_assembly",
            format!("{e}; check it with POST /api/builder/check"),
        )
    })
}

/// A pose as the wire has it: position (m) and R = Rz(α)·Ry(β)·Rx(γ) angles (rad).
fn pose_json(r: &Rotation3<f64>, p: &Vector3<f64>) -> Value {
    json!({"position": [p.x, p.y, p.z], "rpy": rpy_from_rotation(r)})
}

fn joints_arg(a: &Assembly, q: &[f64]) -> Result<(), ApiError> {
    if q.len() != a.dof() || q.iter().any(|v| !v.is_finite()) {
        return Err(ApiError::bad_request(format!(
            "the assembly has {} joints; send {} finite joint values (rad), got {}",
            a.dof(),
            a.dof(),
            q.len()
        )));
    }
    Ok(())
}

/// The joint limits and sizes of a built assembly, for the builder's readout.
fn summary(a: &Assembly) -> Value {
    json!({"name": a.name(), "dof": a.dof(), "joints": a.description().joints})
}

/// `GET /api/urdf`: the URDF of the assembly master-pc runs.
pub async fn urdf(State(app): State<AppState>, headers: HeaderMap) -> Result<Response, ApiError> {
    api::session(&app, &headers)?;
    let Some(info) = app.hub.assembly() else {
        return Err(ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "unavailable",
            "master-pc has not said which assembly it runs yet (the link has not been up); try again when the link is up",
        ));
    };
    let a = Assembly::builtin(&info.name).map_err(|_| {
        ApiError::not_found(format!(
            "master-pc runs assembly {:?}, which is not built into the console, so it has no URDF for it; build it in the assembly builder (POST /api/builder/urdf)",
            info.name
        ))
    })?;
    Ok(xml(a.urdf()))
}

fn xml(text: String) -> Response {
    (
        [(header::CONTENT_TYPE, "application/xml; charset=utf-8")],
        text,
    )
        .into_response()
}

/// `GET /api/catalog`: the module catalog.
pub async fn catalog(
    State(app): State<AppState>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    api::session(&app, &headers)?;
    let c = Catalog::builtin();
    let joints: serde_json::Map<String, Value> = c
        .joints
        .iter()
        .map(|(name, j)| {
            (
                name.clone(),
                json!({
                    "mass_kg": j.mass,
                    "rated_torque_nm": j.rated_torque,
                    "peak_torque_nm": j.peak_torque,
                    "max_speed_rad_s": j.max_speed,
                    "gear_ratio": j.gear_ratio,
                    "brake_holding_nm": j.brake_holding_torque,
                    "diameter_m": j.diameter,
                    "length_m": j.length,
                    "encoder_bits": j.encoder_bits,
                }),
            )
        })
        .collect();
    let links: serde_json::Map<String, Value> = c
        .links
        .iter()
        .map(|(name, mass)| (name.clone(), json!({"mass_kg": mass})))
        .collect();
    Ok(Json(json!({
        "joint_kinds": ["rotary", "swing", "prismatic"],
        "joints": joints,
        "links": links,
        "tube_kg_per_m": c.tube_kg_per_m,
    }))
    .into_response())
}

/// The built-in assemblies as builder descriptions, with their joints.
pub fn builtin_specs() -> Vec<(AssemblySpec, Assembly)> {
    BUILTIN_FILES
        .iter()
        .filter_map(|(name, text)| {
            let spec = AssemblySpec::from_file_text(text).ok()?;
            let a = Assembly::builtin(name).ok()?;
            Some((spec, a))
        })
        .collect()
}

/// `GET /api/assemblies`: the built-in assemblies, each as a description the builder can edit.
pub async fn assemblies(
    State(app): State<AppState>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    api::session(&app, &headers)?;
    let list: Vec<Value> = builtin_specs()
        .into_iter()
        .map(|(spec, a)| {
            json!({
                "name": a.name(),
                "dof": a.dof(),
                "joints": a.description().joints,
                "assembly": spec,
            })
        })
        .collect();
    Ok(Json(json!({"assemblies": list})).into_response())
}

/// `POST /api/builder/check`: `{"valid":true,"dof","joints"}` or `{"valid":false,"errors":[…]}`.
pub async fn check(
    State(app): State<AppState>,
    headers: HeaderMap,
    bytes: Bytes,
) -> Result<Response, ApiError> {
    api::session(&app, &headers)?;
    let spec: AssemblySpec = api::body(&bytes, SPEC_SHAPE)?;
    Ok(Json(match spec.build() {
        Ok(a) => {
            let mut v = summary(&a);
            v["valid"] = json!(true);
            v
        }
        Err(e) => json!({"valid": false, "errors": [e]}),
    })
    .into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FkBody {
    assembly: AssemblySpec,
    joints: Vec<f64>,
}

/// `POST /api/builder/fk {"assembly":…,"joints":[…]}`: the flange pose and every joint's frame.
pub async fn fk(
    State(app): State<AppState>,
    headers: HeaderMap,
    bytes: Bytes,
) -> Result<Response, ApiError> {
    api::session(&app, &headers)?;
    let b: FkBody = api::body(&bytes, r#"{"assembly":{…},"joints":[rad, …]}"#)?;
    let a = built(&b.assembly)?;
    joints_arg(&a, &b.joints)?;
    let (r, p) = a.fk_parts(&b.joints);
    let frames: Vec<Value> = a
        .joint_frames(&b.joints)
        .iter()
        .map(|(r, p)| pose_json(&Rotation3::from_matrix_unchecked(*r), p))
        .collect();
    let mut v = pose_json(&Rotation3::from_matrix_unchecked(r), &p);
    v["frames"] = json!(frames);
    v["within_limits"] = json!(a.within_limits(&b.joints, 1e-9));
    Ok(Json(v).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Target {
    position: [f64; 3],
    rpy: [f64; 3],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct IkBody {
    assembly: AssemblySpec,
    target: Target,
    #[serde(default)]
    seed: Option<Vec<f64>>,
}

/// `POST /api/builder/ik {"assembly":…,"target":{"position","rpy"},"seed"?}`: every solution found.
pub async fn ik(
    State(app): State<AppState>,
    headers: HeaderMap,
    bytes: Bytes,
) -> Result<Response, ApiError> {
    api::session(&app, &headers)?;
    let b: IkBody = api::body(
        &bytes,
        r#"{"assembly":{…},"target":{"position":[x,y,z],"rpy":[a,b,g]},"seed":[rad, …]}"#,
    )?;
    if b.target
        .position
        .iter()
        .chain(&b.target.rpy)
        .any(|v| !v.is_finite())
    {
        return Err(ApiError::bad_request(
            "the target has a value that is not a finite number",
        ));
    }
    let a = built(&b.assembly)?;
    let seed = b.seed.unwrap_or_else(|| vec![0.0; a.dof()]);
    joints_arg(&a, &seed)?;
    let target = Isometry3::from_parts(
        Translation3::from(Vector3::from(b.target.position)),
        UnitQuaternion::from_rotation_matrix(&rotation_from_rpy(b.target.rpy)),
    );
    let result = tokio::task::spawn_blocking(move || a.ik(&target, &seed))
        .await
        .map_err(|e| {
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                format!("the IK solve failed: {e}; try again"),
            )
        })?;
    Ok(Json(result).into_response())
}

/// `POST /api/builder/urdf`: the described assembly's URDF.
pub async fn builder_urdf(
    State(app): State<AppState>,
    headers: HeaderMap,
    bytes: Bytes,
) -> Result<Response, ApiError> {
    api::session(&app, &headers)?;
    let spec: AssemblySpec = api::body(&bytes, SPEC_SHAPE)?;
    Ok(xml(built(&spec)?.urdf()))
}

/// `POST /api/builder/export`: the assembly file, as a download.
pub async fn export(
    State(app): State<AppState>,
    headers: HeaderMap,
    bytes: Bytes,
) -> Result<Response, ApiError> {
    api::session(&app, &headers)?;
    let spec: AssemblySpec = api::body(&bytes, SPEC_SHAPE)?;
    built(&spec)?;
    let file: String = spec
        .name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    Ok((
        [
            (
                header::CONTENT_TYPE,
                "application/toml; charset=utf-8".to_string(),
            ),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{file}.toml\""),
            ),
        ],
        spec.to_file_text(),
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builtin_assembly_has_its_file_here_and_round_trips() {
        let names: Vec<&str> = BUILTIN_FILES.iter().map(|(n, _)| *n).collect();
        assert_eq!(
            names,
            Assembly::builtin_names(),
            "a new builtin assembly needs its file in BUILTIN_FILES"
        );
        for (spec, a) in builtin_specs() {
            let again = spec.build().unwrap();
            assert_eq!(again.dof(), a.dof());
            let q: Vec<f64> = (0..a.dof()).map(|i| 0.1 * i as f64 - 0.2).collect();
            let (r1, p1) = a.fk_parts(&q);
            let (r2, p2) = again.fk_parts(&q);
            assert!(
                (p1 - p2).norm() < 1e-12 && (r1 - r2).norm() < 1e-12,
                "{}",
                a.name()
            );
            // The exported text reads back into the same description.
            assert_eq!(
                AssemblySpec::from_file_text(&spec.to_file_text()).unwrap(),
                spec
            );
        }
    }

    #[test]
    fn a_bad_description_says_what_is_wrong() {
        let spec = AssemblySpec {
            name: "x".into(),
            payload_kg: 1.0,
            modules: vec![ModuleSpec {
                joint: Some("rotary".into()),
                link: None,
                name: Some("j1".into()),
                size: Some("J999".into()),
                reversed: false,
                lower: Some(-90.0),
                upper: Some(90.0),
                theta_deg: 0.0,
                beta_deg: 0.0,
                h_mm: 0.0,
                l_mm: 0.0,
            }],
        };
        let e = spec.build().unwrap_err();
        assert!(e.contains("J999"), "{e}");
        let empty = AssemblySpec {
            modules: vec![],
            ..spec
        };
        assert!(empty.build().unwrap_err().contains("no modules"));
    }
}
