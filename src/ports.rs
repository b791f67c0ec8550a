//! Free TCP ports for a system started on loopback (`modarm up --free-ports`,
//! the tests' own servers). Also compiled into `tests/field_independent.rs`.
//!
//! Binding port 0 would pick a port from the kernel's ephemeral range, the
//! range outgoing connections take their source ports from: between this
//! check and the service's own bind, a client connecting anywhere can take
//! it (a CI run saw master-pc fail so). The ports here come from below that
//! range, where no outgoing connection lands.

use std::io::Read;
use std::net::TcpListener;

/// The lowest port of the kernel's ephemeral range (Linux's default when unknown).
fn ephemeral_low() -> u16 {
    std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(32768)
}

/// `n` distinct ports on `host` that nothing listens on now, below the
/// ephemeral range, each tried from a random place so that systems started
/// at once do not race for the same one (port 0's pick when none is free
/// there); each is held until all are chosen.
pub fn free_ports(host: &str, n: usize) -> std::io::Result<Vec<u16>> {
    hold_ports(host, n)?
        .iter()
        .map(|l| l.local_addr().map(|a| a.port()))
        .collect()
}

/// Listeners on `n` distinct free ports of `host` below the ephemeral range.
fn hold_ports(host: &str, n: usize) -> std::io::Result<Vec<TcpListener>> {
    let mut held = Vec::with_capacity(n);
    for _ in 0..n {
        held.push(hold_free(host)?);
    }
    Ok(held)
}

/// A listener on a free port of `host` below the ephemeral range.
fn hold_free(host: &str) -> std::io::Result<TcpListener> {
    let low = ephemeral_low();
    let floor: u16 = if low > 21_000 { 20_000 } else { 1024 };
    let span = low.saturating_sub(floor).max(1);
    let mut seed = [0u8; 2];
    let start = match std::fs::File::open("/dev/urandom").and_then(|mut f| f.read_exact(&mut seed))
    {
        Ok(()) => u16::from_le_bytes(seed) % span,
        Err(_) => (std::process::id() % u32::from(span)) as u16,
    };
    for k in 0..span {
        let port = floor + (start + k) % span;
        if let Ok(l) = TcpListener::bind((host, port)) {
            return Ok(l);
        }
    }
    TcpListener::bind((host, 0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_ports_are_distinct_below_the_ephemeral_range_and_bound_while_chosen() {
        // Checked on the listeners that held them: once they are dropped,
        // another test of this binary may take a port for its own system
        // (a CI run saw a re-bind here fail so).
        let held = hold_ports("127.0.0.1", 6).expect("ports");
        let ports: Vec<u16> = held
            .iter()
            .map(|l| l.local_addr().expect("bound").port())
            .collect();
        for (i, p) in ports.iter().enumerate() {
            assert!(*p < ephemeral_low(), "{p} is in the ephemeral range");
            assert!(!ports[..i].contains(p), "{p} twice in {ports:?}");
        }
        // While held, nobody else gets them.
        for p in &ports {
            assert!(
                TcpListener::bind(("127.0.0.1", *p)).is_err(),
                "{p} could be bound twice"
            );
        }
        assert_eq!(free_ports("127.0.0.1", 3).expect("ports").len(), 3);
    }
}
