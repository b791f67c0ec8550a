//! Load figure: N logged-in WebSocket browsers on a running console for S seconds, against none.
//!
//! Reads master-pc's cycle counters (`/metrics`) over a quiet phase with no
//! browser and over a loaded phase with N browsers, and reports each
//! browser's telemetry rate and the age of each sample on arrival (the
//! browser's wall clock minus the master-cycle time stamped in the sample;
//! same machine, same clock). Usage, against `modarm up --free-ports --json`:
//!
//! ```text
//! cargo run --release -p upper-hmi --example browsers -- CONSOLE_URL MASTER_HTTP_URL ADMIN_PASSWORD [N=20] [SECONDS=30]
//! ```

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::{self, Message};

fn metric(body: &str, name: &str) -> f64 {
    body.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|r| r.strip_prefix(' ')))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("{name} is not in master-pc's /metrics"))
}

fn master_counters(master_http: &str) -> (f64, f64) {
    let body = ureq::get(&format!("{master_http}/metrics"))
        .call()
        .expect("master-pc's /metrics")
        .body_mut()
        .read_to_string()
        .expect("text");
    (
        metric(&body, "modarm_master_cycles_total"),
        metric(&body, "modarm_master_deadline_misses_total"),
    )
}

fn login(console: &str, password: &str) -> String {
    let resp = ureq::post(&format!("{console}/api/login"))
        .header("Content-Type", "application/json")
        .send(format!(r#"{{"user":"admin","password":"{password}"}}"#))
        .expect("login");
    let set = resp.headers()["set-cookie"].to_str().unwrap().to_string();
    set.split(';').next().unwrap().to_string()
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// One browser: counts telemetry and records the age of each sample on arrival, ms.
async fn browser(
    console: String,
    cookie: String,
    start: Instant,
    until: Instant,
) -> (usize, Vec<f64>) {
    let mut req = (console.replace("http://", "ws://") + "/ws")
        .into_client_request()
        .unwrap();
    req.headers_mut().insert("Cookie", cookie.parse().unwrap());
    req.headers_mut().insert("Origin", console.parse().unwrap());
    let (mut ws, _) = tokio_tungstenite::connect_async(req)
        .await
        .expect("websocket");
    use futures::StreamExt;
    let mut n = 0;
    let mut ages = Vec::new();
    loop {
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break;
        }
        match tokio::time::timeout(left, ws.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => {
                let now = SystemTime::now()
                    .duration_since(UNIX_EPOCH)
                    .unwrap()
                    .as_secs_f64();
                let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                if v["type"] == "telemetry" && Instant::now() >= start {
                    n += 1;
                    ages.push((now - v["time"].as_f64().unwrap()) * 1000.0);
                }
            }
            Ok(Some(Ok(_))) => {}
            Ok(Some(Err(tungstenite::Error::ConnectionClosed))) | Ok(None) => break,
            Ok(Some(Err(e))) => panic!("websocket: {e}"),
            Err(_) => break,
        }
    }
    (n, ages)
}

#[tokio::main]
async fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [console, master_http, password] =
        [&args[0], &args[1], &args[2]].map(|s| s.trim_end_matches('/').to_string());
    let n: usize = args.get(3).map_or(20, |s| s.parse().unwrap());
    let secs: u64 = args.get(4).map_or(30, |s| s.parse().unwrap());
    let span = Duration::from_secs(secs);

    let (c0, m0) = master_counters(&master_http);
    tokio::time::sleep(span).await;
    let (c1, m1) = master_counters(&master_http);
    println!(
        "0 browsers, {secs} s: master cycles {}, deadline misses {} ({:.4} %)",
        c1 - c0,
        m1 - m0,
        100.0 * (m1 - m0) / (c1 - c0)
    );

    let cookie = login(&console, &password);
    let start = Instant::now() + Duration::from_secs(1);
    let until = start + span;
    let tasks: Vec<_> = (0..n)
        .map(|_| tokio::spawn(browser(console.clone(), cookie.clone(), start, until)))
        .collect();
    tokio::time::sleep_until(start.into()).await;
    let (c2, m2) = master_counters(&master_http);
    let mut counts = Vec::new();
    let mut ages = Vec::new();
    for t in tasks {
        let (k, a) = t.await.unwrap();
        counts.push(k as f64 / secs as f64);
        ages.extend(a);
    }
    let (c3, m3) = master_counters(&master_http);
    println!(
        "{n} browsers, {secs} s: master cycles {}, deadline misses {} ({:.4} %)",
        c3 - c2,
        m3 - m2,
        100.0 * (m3 - m2) / (c3 - c2)
    );
    let samples = ages.len();
    println!(
        "telemetry per browser: median {:.1} Hz (min {:.1}, max {:.1}); sample age on arrival (master cycle → browser), {samples} samples: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        quantile(&mut counts, 0.5),
        quantile(&mut counts, 0.0),
        quantile(&mut counts, 1.0),
        quantile(&mut ages, 0.5),
        quantile(&mut ages, 0.99),
        quantile(&mut ages, 1.0),
    );
}
