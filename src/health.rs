//! `modarm health URL`: one health probe, for container healthchecks that have no shell.

use std::time::Duration;

use anyhow::{bail, Context};

/// Arguments of `modarm health`.
#[derive(clap::Args, Debug)]
pub struct HealthArgs {
    /// The health endpoint, e.g. http://127.0.0.1:7201/healthz.
    pub url: String,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 3.0)]
    pub timeout: f64,
}

/// The health of the service at `url`: Ok with its body when it reports ok.
pub fn probe(url: &str, timeout: Duration) -> anyhow::Result<proto::health::Health> {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .timeout_global(Some(timeout))
        .http_status_as_error(false)
        .build()
        .into();
    let mut response = agent
        .get(url)
        .call()
        .with_context(|| format!("no answer from {url}"))?;
    let body = response
        .body_mut()
        .read_to_string()
        .with_context(|| format!("cannot read the answer of {url}"))?;
    let health: proto::health::Health = serde_json::from_str(&body)
        .with_context(|| format!("{url} did not answer with a health body: {body:.200}"))?;
    if !health.is_ok() {
        bail!("{} is {}: {}", health.service, health.status, health.detail);
    }
    Ok(health)
}

/// Runs the probe and prints the result.
pub fn run(args: HealthArgs) -> anyhow::Result<()> {
    let h = probe(&args.url, Duration::from_secs_f64(args.timeout))?;
    println!("{} ok: {}", h.service, h.detail);
    Ok(())
}
