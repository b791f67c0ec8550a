//! `modarm scenario run PATH…`: scripted end-to-end scenarios against a system
//! the runner starts itself (the four services on free ports and a private
//! bus), or with `--target URL` against a running stack through its console.
//!
//! Each scenario gets a fresh system; the results go to a table on stdout and,
//! when asked, to JSON and JUnit XML files.

pub mod client;
pub mod file;
mod netns;
mod proxy;
mod run;
pub mod stack;

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context};
use serde::Serialize;

use run::{Figure, Runner};

/// Arguments of `modarm scenario`.
#[derive(clap::Args, Debug)]
pub struct ScenarioArgs {
    #[command(subcommand)]
    command: ScenarioCommand,
}

#[derive(clap::Subcommand, Debug)]
enum ScenarioCommand {
    /// Run scenario files (or every *.toml in a folder), each on a fresh system.
    Run(RunArgs),
    /// Read scenario files and report any error in them, without running anything.
    Check {
        /// Files or folders.
        #[arg(required = true)]
        paths: Vec<PathBuf>,
    },
}

/// Arguments of `modarm scenario run`.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Files or folders.
    #[arg(required = true)]
    paths: Vec<PathBuf>,
    /// Write the results as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the results as JUnit XML here.
    #[arg(long)]
    junit: Option<PathBuf>,
    /// Folder for the services' logs (one file per scenario).
    #[arg(long, default_value = "target/scenarios")]
    logs: PathBuf,
    /// Run against a running stack through its console (e.g. the compose
    /// stack's `http://127.0.0.1:8080`) instead of starting one: requests go
    /// over the console's WebSocket, drive-sim calls through its proxy; steps
    /// that need the processes (kill, restart, proxy, bytes, modbus,
    /// can_frames) fail with the reason.
    #[arg(long)]
    target: Option<String>,
    /// The console user for `--target` (an operator or admin).
    #[arg(long, default_value = "admin")]
    user: String,
    /// Its password.
    #[arg(long, env = "MODARM_ADMIN_PASSWORD", hide_env_values = true)]
    password: Option<String>,
}

/// The result of one scenario.
#[derive(Debug, Serialize)]
pub struct Outcome {
    /// Its name.
    pub name: String,
    /// Its file.
    pub file: String,
    /// What it proves.
    pub description: String,
    /// Passed? (A skipped scenario counts as not failed.)
    pub passed: bool,
    /// Why it was not run, when this machine cannot make its system.
    pub skipped: Option<String>,
    /// Why not.
    pub failure: Option<String>,
    /// Figures measured.
    pub figures: Vec<Figure>,
    /// Wall time, s.
    pub seconds: f64,
    /// The services' log.
    pub log: String,
}

/// Runs `modarm scenario …`.
pub fn main(args: ScenarioArgs) -> anyhow::Result<()> {
    match args.command {
        ScenarioCommand::Check { paths } => {
            let files = files(&paths)?;
            for f in &files {
                let s = file::load(f)?;
                println!("{}: {} ({} steps) ok", f.display(), s.name, s.steps.len());
            }
            Ok(())
        }
        ScenarioCommand::Run(a) => run_all(a),
    }
}

fn files(paths: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut all = Vec::new();
    for p in paths {
        all.extend(file::collect(p)?);
    }
    Ok(all)
}

fn run_all(a: RunArgs) -> anyhow::Result<()> {
    // Every file is read before anything starts: a typo in the tenth file
    // should not cost the time of the first nine.
    let scenarios = files(&a.paths)?
        .iter()
        .map(|f| file::load(f))
        .collect::<anyhow::Result<Vec<_>>>()?;
    std::fs::create_dir_all(&a.logs)
        .with_context(|| format!("cannot create the log folder {}", a.logs.display()))?;
    // The fault proxies carry the master's 2 ms Modbus cycle: they get the
    // services' real-time priority where the machine allows it (threads
    // started from here on inherit it), else they run as they are.
    let _ = std::process::Command::new("chrt")
        .args(["-f", "-p", "20", &std::process::id().to_string()])
        .stderr(std::process::Stdio::null())
        .status();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let mut outcomes = Vec::new();
    for (n, s) in scenarios.iter().enumerate() {
        let stem = std::path::Path::new(&s.path)
            .file_stem()
            .map(|x| x.to_string_lossy().to_string())
            .unwrap_or_else(|| format!("scenario-{n}"));
        let log = a.logs.join(format!("{stem}.log"));
        let _ = std::fs::remove_file(&log);
        eprintln!("scenario: {} ({})", s.name, s.path);
        let t0 = std::time::Instant::now();
        let (result, figures) = runtime.block_on(async {
            if a.target.is_some() && s.system.netns {
                return (
                    Err(anyhow::Error::new(stack::Unavailable(
                        "it puts master-pc in a network namespace, which only a system the runner starts has; run it without --target".into(),
                    ))),
                    Vec::new(),
                );
            }
            if let Some(base) = &a.target {
                let console = run::Console {
                    base: base.trim_end_matches('/').to_string(),
                    user: a.user.clone(),
                    password: a.password.clone().unwrap_or_default(),
                    cookie: None,
                };
                let mut runner = Runner::new(run::Target::Console(console));
                let r = run_one(&mut runner, s).await;
                return (r, std::mem::take(&mut runner.figures));
            }
            // A port taken by someone else between choosing and binding it is
            // the one start-up failure worth a second try.
            let mut started = stack::Stack::start(&s.system, &log, n as u16 + 1).await;
            if started
                .as_ref()
                .is_err_and(|e| format!("{e:#}").contains("exited during start-up"))
            {
                eprintln!("scenario: a service did not start; trying once more on new ports");
                started = stack::Stack::start(&s.system, &log, n as u16 + 1).await;
            }
            let mut stack = match started {
                Ok(st) => st,
                Err(e) => return (Err(e.context("the system did not start")), Vec::new()),
            };
            let mut runner = Runner::new(run::Target::Local(&mut stack));
            let r = run_one(&mut runner, s).await;
            let figures = std::mem::take(&mut runner.figures);
            drop(runner);
            tokio::task::block_in_place(|| drop(stack));
            (r, figures)
        });
        let skipped = result.as_ref().err().and_then(|e| {
            e.chain()
                .find_map(|c| c.downcast_ref::<stack::Unavailable>())
                .map(|u| u.0.clone())
        });
        let o = Outcome {
            name: s.name.clone(),
            file: s.path.clone(),
            description: s.description.trim().to_string(),
            passed: result.is_ok() || skipped.is_some(),
            failure: result
                .err()
                .filter(|_| skipped.is_none())
                .map(|e| format!("{e:#}")),
            skipped,
            figures,
            seconds: t0.elapsed().as_secs_f64(),
            log: log.display().to_string(),
        };
        eprintln!(
            "scenario: {} {} in {:.1} s{}",
            o.name,
            match (&o.skipped, o.passed) {
                (Some(_), _) => "SKIPPED",
                (None, true) => "passed",
                (None, false) => "FAILED",
            },
            o.seconds,
            o.failure
                .as_ref()
                .or(o.skipped.as_ref())
                .map(|f| format!(": {f}"))
                .unwrap_or_default()
        );
        outcomes.push(o);
    }
    print!("{}", table(&outcomes));
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&outcomes)?)
            .with_context(|| format!("cannot write {}", p.display()))?;
    }
    if let Some(p) = &a.junit {
        std::fs::write(p, junit(&outcomes))
            .with_context(|| format!("cannot write {}", p.display()))?;
    }
    let failed = outcomes.iter().filter(|o| !o.passed).count();
    if failed > 0 {
        bail!("{failed} of {} scenarios failed", outcomes.len());
    }
    Ok(())
}

async fn run_one(runner: &mut Runner<'_>, s: &file::Scenario) -> anyhow::Result<()> {
    match tokio::time::timeout(Duration::from_secs_f64(s.timeout_s), runner.run(s)).await {
        Ok(r) => r,
        Err(_) => Err(anyhow::anyhow!(
            "the scenario ran past its timeout_s = {} s",
            s.timeout_s
        )),
    }
}

fn figure_text(f: &Figure) -> String {
    let bound = match (f.min, f.max) {
        (Some(lo), Some(hi)) => format!(" in [{lo}, {hi}]"),
        (None, Some(hi)) => format!(" ≤ {hi}"),
        (Some(lo), None) => format!(" ≥ {lo}"),
        (None, None) => String::new(),
    };
    format!("{} {:.4} {}{bound}", f.name, f.value, f.unit)
}

/// The results as a text table.
pub fn table(outcomes: &[Outcome]) -> String {
    let mut out = String::new();
    let width = outcomes
        .iter()
        .map(|o| o.name.len())
        .max()
        .unwrap_or(8)
        .max(8);
    out += &format!("{:width$}  result  time (s)  figures\n", "scenario");
    for o in outcomes {
        let figures: Vec<String> = o.figures.iter().map(figure_text).collect();
        out += &format!(
            "{:width$}  {:6}  {:8.1}  {}\n",
            o.name,
            match (&o.skipped, o.passed) {
                (Some(_), _) => "skip",
                (None, true) => "pass",
                (None, false) => "FAIL",
            },
            o.seconds,
            figures.join("; ")
        );
        if let Some(f) = o.failure.as_ref().or(o.skipped.as_ref()) {
            out += &format!("{:width$}    ↳ {f}\n", "");
        }
    }
    let skipped = outcomes.iter().filter(|o| o.skipped.is_some()).count();
    let passed = outcomes.iter().filter(|o| o.passed).count() - skipped;
    out += &format!("{passed} of {} passed", outcomes.len());
    if skipped > 0 {
        out += &format!(", {skipped} skipped");
    }
    out += "\n";
    out
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The results as JUnit XML (one test case per scenario).
pub fn junit(outcomes: &[Outcome]) -> String {
    let failures = outcomes.iter().filter(|o| !o.passed).count();
    let total: f64 = outcomes.iter().map(|o| o.seconds).sum();
    let mut x = format!(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<testsuite name=\"modarm scenarios\" tests=\"{}\" failures=\"{failures}\" skipped=\"{}\" time=\"{total:.3}\">\n",
        outcomes.len(),
        outcomes.iter().filter(|o| o.skipped.is_some()).count()
    );
    for o in outcomes {
        x += &format!(
            "  <testcase classname=\"{}\" name=\"{}\" time=\"{:.3}\">\n",
            xml_escape(&o.file),
            xml_escape(&o.name),
            o.seconds
        );
        if let Some(why) = &o.skipped {
            x += &format!("    <skipped message=\"{}\"/>\n", xml_escape(why));
        }
        if let Some(f) = &o.failure {
            x += &format!(
                "    <failure message=\"{}\">{}</failure>\n",
                xml_escape(f.lines().next().unwrap_or("")),
                xml_escape(f)
            );
        }
        let figures: Vec<String> = o.figures.iter().map(figure_text).collect();
        if !figures.is_empty() {
            x += &format!(
                "    <system-out>{}</system-out>\n",
                xml_escape(&figures.join("\n"))
            );
        }
        x += "  </testcase>\n";
    }
    x += "</testsuite>\n";
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcome(passed: bool) -> Outcome {
        Outcome {
            name: "a <b> & c".into(),
            file: "tests/scenarios/x.toml".into(),
            description: String::new(),
            passed,
            skipped: None,
            failure: (!passed).then(|| "step 2 (wait): not within 1s: state is \"fault\"".into()),
            figures: vec![Figure {
                name: "deviation".into(),
                value: 0.25,
                unit: "mm",
                max: Some(0.5),
                min: None,
            }],
            seconds: 1.5,
            log: "x.log".into(),
        }
    }

    #[test]
    fn junit_escapes_and_counts_failures() {
        let x = junit(&[outcome(true), outcome(false)]);
        assert!(x.contains("tests=\"2\" failures=\"1\""), "{x}");
        assert!(x.contains("a &lt;b&gt; &amp; c"), "{x}");
        assert!(x.contains("&quot;fault&quot;"), "{x}");
        assert_eq!(x.matches("<failure").count(), 1);
    }

    #[test]
    fn a_skipped_scenario_says_why_and_is_not_a_pass_or_a_failure() {
        let mut o = outcome(true);
        o.skipped = Some("this machine cannot make network namespaces".into());
        let t = table(&[o, outcome(true)]);
        assert!(t.contains("skip"), "{t}");
        assert!(t.contains("cannot make network namespaces"), "{t}");
        assert!(t.contains("1 of 2 passed, 1 skipped"), "{t}");
        let mut o = outcome(true);
        o.skipped = Some("no netns".into());
        let x = junit(&[o]);
        assert!(x.contains("failures=\"0\" skipped=\"1\""), "{x}");
        assert!(x.contains("<skipped message=\"no netns\"/>"), "{x}");
    }

    #[test]
    fn the_table_shows_failures_and_figures() {
        let t = table(&[outcome(false)]);
        assert!(
            t.contains("FAIL") && t.contains("deviation 0.2500 mm ≤ 0.5"),
            "{t}"
        );
        assert!(t.contains("0 of 1 passed"), "{t}");
    }
}
