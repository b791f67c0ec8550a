//! The `fk`, `ik` and `urdf` subcommands: the kinematics crate in mm and degrees, as in the paper's tables.

use anyhow::{bail, Context};
use kinematics::{rotation_from_rpy, rpy_from_rotation, Assembly, IkResult, Unreachable};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use serde_json::json;

/// Arguments of `modarm fk`.
#[derive(clap::Args, Debug)]
pub struct FkArgs {
    /// Builtin assembly name (paper-6dof, ref-4dof, ref-5dof, ref-7dof) or path to an assembly file.
    #[arg(long, default_value = "paper-6dof")]
    pub assembly: String,
    /// Joint values in degrees (mm for prismatic joints), comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        required = true
    )]
    pub joints_deg: Vec<f64>,
    /// Print JSON: {"position_mm":[…],"rpy_deg":[…],"matrix":[[…]]}.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `modarm ik`.
#[derive(clap::Args, Debug)]
pub struct IkArgs {
    /// Builtin assembly name (paper-6dof, ref-4dof, ref-5dof, ref-7dof) or path to an assembly file.
    #[arg(long, default_value = "paper-6dof")]
    pub assembly: String,
    /// Target flange pose x,y,z (mm), α,β,γ (degrees) with R = Rz(α)·Ry(β)·Rx(γ).
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        required = true
    )]
    pub pose: Vec<f64>,
    /// Seed joint values in degrees; solutions are ordered by distance to it (default: the middle of each joint's range).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub seed_deg: Option<Vec<f64>>,
    /// Print JSON: {"solver":…,"solutions":[{"joints_deg":[…],"within_limits":…,"position_error_mm":…,"orientation_error_deg":…}]}.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `modarm urdf`.
#[derive(clap::Args, Debug)]
pub struct UrdfArgs {
    /// Builtin assembly name (paper-6dof, ref-4dof, ref-5dof, ref-7dof) or path to an assembly file.
    #[arg(long, default_value = "paper-6dof")]
    pub assembly: String,
}

/// Joint values from the command line's units (degrees, mm) to SI.
fn joints_si(arm: &Assembly, values: &[f64], what: &str) -> anyhow::Result<Vec<f64>> {
    if values.len() != arm.dof() {
        bail!(
            "{what} has {} values but {} has {} joints; give one value per joint",
            values.len(),
            arm.name(),
            arm.dof()
        );
    }
    Ok(arm
        .joints()
        .iter()
        .zip(values)
        .map(|(j, v)| {
            if j.kind.is_revolute() {
                v.to_radians()
            } else {
                v / 1000.0
            }
        })
        .collect())
}

/// Rounding noise (1e-14 mm or degrees) printed as exact zeros and
/// integers, so that the paper's table values read back as they were.
fn tidy(v: f64) -> f64 {
    let r = v.round();
    if (v - r).abs() < 1e-9 {
        r + 0.0
    } else {
        v
    }
}

/// Joint values from SI to the command line's units.
fn joints_shown(arm: &Assembly, q: &[f64]) -> Vec<f64> {
    arm.joints()
        .iter()
        .zip(q)
        .map(|(j, v)| {
            tidy(if j.kind.is_revolute() {
                v.to_degrees()
            } else {
                v * 1000.0
            })
        })
        .collect()
}

fn load(name: &str) -> anyhow::Result<Assembly> {
    Assembly::load(name).with_context(|| format!("cannot load assembly {name:?}"))
}

/// `modarm fk`: prints the flange pose for the given joints.
pub fn fk(args: FkArgs) -> anyhow::Result<()> {
    let arm = load(&args.assembly)?;
    let q = joints_si(&arm, &args.joints_deg, "--joints-deg")?;
    let x = arm.fk(&q);
    let p = (x.translation.vector * 1000.0).map(tidy);
    let rpy = rpy_from_rotation(&x.rotation.to_rotation_matrix()).map(|a| tidy(a.to_degrees()));
    let mut m = x.to_homogeneous();
    for r in 0..3 {
        m[(r, 3)] *= 1000.0;
    }
    let m = m.map(tidy);
    if args.json {
        let matrix: Vec<Vec<f64>> = (0..4)
            .map(|r| (0..4).map(|c| m[(r, c)]).collect())
            .collect();
        let out = json!({"position_mm": [p.x, p.y, p.z], "rpy_deg": rpy, "matrix": matrix});
        println!("{out}");
    } else {
        println!("position  X {:.3}  Y {:.3}  Z {:.3} mm", p.x, p.y, p.z);
        println!(
            "rpy       α {:.4}  β {:.4}  γ {:.4} deg",
            rpy[0], rpy[1], rpy[2]
        );
        for r in 0..4 {
            println!(
                "  [{:10.6} {:10.6} {:10.6} {:12.3}]",
                m[(r, 0)],
                m[(r, 1)],
                m[(r, 2)],
                m[(r, 3)]
            );
        }
    }
    Ok(())
}

fn solution_json(arm: &Assembly, s: &kinematics::IkSolution) -> serde_json::Value {
    json!({
        "joints_deg": joints_shown(arm, &s.q),
        "within_limits": s.within_limits,
        "position_error_mm": s.position_error * 1000.0,
        "orientation_error_deg": s.orientation_error.to_degrees(),
    })
}

/// `modarm ik`: prints every solution for the pose; exits non-zero when the
/// pose is unreachable (after printing why).
pub fn ik(args: IkArgs) -> anyhow::Result<()> {
    let arm = load(&args.assembly)?;
    if args.pose.len() != 6 {
        bail!(
            "--pose has {} values; give x,y,z in mm and α,β,γ in degrees",
            args.pose.len()
        );
    }
    let v = &args.pose;
    let rot = rotation_from_rpy([v[3].to_radians(), v[4].to_radians(), v[5].to_radians()]);
    let target = Isometry3::from_parts(
        Translation3::new(v[0] / 1000.0, v[1] / 1000.0, v[2] / 1000.0),
        UnitQuaternion::from_rotation_matrix(&rot),
    );
    let seed = match &args.seed_deg {
        Some(s) => joints_si(&arm, s, "--seed-deg")?,
        None => arm
            .joints()
            .iter()
            .map(|j| (j.lower + j.upper) / 2.0)
            .collect(),
    };
    let res: IkResult = arm.ik(&target, &seed);
    let reason = res.unreachable.as_ref().map(|u| u.to_string());
    if args.json {
        let mut out = json!({
            "solver": res.solver,
            "task": res.task,
            "solutions": res.solutions.iter().map(|s| solution_json(&arm, s)).collect::<Vec<_>>(),
            "iterations": res.iterations,
        });
        if let Some(reason) = &reason {
            out["reason"] = json!(reason);
            match &res.unreachable {
                Some(Unreachable::OutOfReach { by }) => out["out_of_reach_mm"] = json!(by * 1000.0),
                Some(Unreachable::Orientation { nearest, .. }) => {
                    out["nearest"] = json!(nearest
                        .iter()
                        .map(|s| solution_json(&arm, s))
                        .collect::<Vec<_>>())
                }
                _ => {}
            }
        }
        println!("{out}");
    } else {
        let solver = serde_json::to_value(res.solver)?;
        println!(
            "{} solver, {} solution(s) for {}",
            solver.as_str().unwrap_or("?"),
            res.solutions.len(),
            arm.name()
        );
        for (k, s) in res.solutions.iter().enumerate() {
            let q: Vec<String> = joints_shown(&arm, &s.q)
                .iter()
                .map(|v| format!("{v:.4}"))
                .collect();
            println!(
                "{:2}: [{}]{}  error {:.2e} mm {:.2e} deg",
                k + 1,
                q.join(", "),
                if s.within_limits {
                    ""
                } else {
                    "  OUTSIDE LIMITS"
                },
                s.position_error * 1000.0,
                s.orientation_error.to_degrees()
            );
        }
    }
    match reason {
        Some(reason) => bail!("pose unreachable: {reason}"),
        None => Ok(()),
    }
}

/// `modarm urdf`: prints the assembly as URDF.
pub fn urdf(args: UrdfArgs) -> anyhow::Result<()> {
    let arm = load(&args.assembly)?;
    print!("{}", arm.urdf());
    Ok(())
}
