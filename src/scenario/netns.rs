//! master-pc in a network namespace of its own, so that a scenario can
//! partition its Modbus link to motion-ctrl at the IP level: packets dropped
//! silently in both directions, no FIN, no RST, as a broken cable or switch
//! does. The TCP proxy's faults act on connections; this acts on packets.
//!
//! The namespace is joined to the host by a veth pair on a /30 of
//! 100.64.0.0/10 (shared address space, never routed beyond this machine).
//! A partition is two iptables rules inside the namespace; healing removes
//! them. Everything is removed when the [`Netns`] is dropped, and namespaces
//! left by a runner that was killed are removed by the next one.

use std::process::Command;

use anyhow::Context;

/// Prefix of the namespaces this runner makes: `modarm-<pid>-<tag>`.
const PREFIX: &str = "modarm-";

/// A namespace with its veth pair.
pub struct Netns {
    /// Its name, for `ip netns exec`.
    pub name: String,
    host_if: String,
    /// The host end's address: where motion-ctrl listens for the master.
    pub host_ip: String,
    /// The namespace end's address: where master-pc listens.
    pub ns_ip: String,
}

fn run(args: &[&str]) -> Result<(), String> {
    let out = Command::new(args[0])
        .args(&args[1..])
        .output()
        .map_err(|e| format!("cannot run {}: {e}", args[0]))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "`{}` failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// Removes the namespaces of runners that no longer run.
fn remove_stale() {
    let Ok(out) = Command::new("ip").args(["netns", "list"]).output() else {
        return;
    };
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let name = line.split_whitespace().next().unwrap_or("");
        let Some(rest) = name.strip_prefix(PREFIX) else {
            continue;
        };
        let pid = rest.split('-').next().unwrap_or("");
        if !pid.is_empty() && !std::path::Path::new(&format!("/proc/{pid}")).exists() {
            let _ = run(&["ip", "netns", "del", name]);
        }
    }
}

impl Netns {
    /// Makes the namespace for the system `tag` of this process, or says why
    /// this machine cannot (not root, no `ip`, no iptables in a namespace).
    pub fn create(tag: u16) -> Result<Netns, String> {
        remove_stale();
        let pid = std::process::id();
        let name = format!("{PREFIX}{pid}-{tag}");
        // Interface names have at most 15 characters.
        let host_if = format!("mh{}x{}", pid % 100_000, tag % 1000);
        let ns_if = format!("mn{}x{}", pid % 100_000, tag % 1000);
        let (a, b, c) = (64 + (pid >> 8) % 64, pid % 256, u32::from(tag % 64) * 4);
        let host_ip = format!("100.{a}.{b}.{}", c + 1);
        let ns_ip = format!("100.{a}.{b}.{}", c + 2);
        let _ = run(&["ip", "netns", "del", &name]);
        let _ = run(&["ip", "link", "del", &host_if]);
        run(&["ip", "netns", "add", &name])?;
        // From here on, Drop cleans up whatever was made.
        let ns = Netns {
            name,
            host_if,
            host_ip,
            ns_ip,
        };
        let n = ns.name.as_str();
        let host_cidr = format!("{}/30", ns.host_ip);
        let ns_cidr = format!("{}/30", ns.ns_ip);
        run(&[
            "ip",
            "link",
            "add",
            &ns.host_if,
            "type",
            "veth",
            "peer",
            "name",
            &ns_if,
        ])?;
        run(&["ip", "link", "set", &ns_if, "netns", n])?;
        run(&["ip", "addr", "add", &host_cidr, "dev", &ns.host_if])?;
        run(&["ip", "link", "set", &ns.host_if, "up"])?;
        run(&[
            "ip", "netns", "exec", n, "ip", "addr", "add", &ns_cidr, "dev", &ns_if,
        ])?;
        run(&["ip", "netns", "exec", n, "ip", "link", "set", &ns_if, "up"])?;
        run(&["ip", "netns", "exec", n, "ip", "link", "set", "lo", "up"])?;
        run(&["ip", "netns", "exec", n, "iptables", "-L", "-n"])?;
        Ok(ns)
    }

    /// Drops every packet between master-pc and the Modbus server on `port`.
    pub fn partition(&self, port: u16) -> anyhow::Result<()> {
        let p = port.to_string();
        let n = self.name.as_str();
        for rule in [["OUTPUT", "--dport"], ["INPUT", "--sport"]] {
            run(&[
                "ip", "netns", "exec", n, "iptables", "-A", rule[0], "-p", "tcp", rule[1], &p,
                "-j", "DROP",
            ])
            .map_err(anyhow::Error::msg)
            .context("cannot partition the link")?;
        }
        Ok(())
    }

    /// Lets every packet through again.
    pub fn heal(&self) -> anyhow::Result<()> {
        run(&["ip", "netns", "exec", &self.name, "iptables", "-F"])
            .map_err(anyhow::Error::msg)
            .context("cannot heal the partition")
    }

    /// `ip netns exec <name>`: the prefix of a command run inside.
    pub fn exec_prefix(&self) -> Vec<String> {
        vec![
            "ip".into(),
            "netns".into(),
            "exec".into(),
            self.name.clone(),
        ]
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = run(&["ip", "netns", "del", &self.name]);
        let _ = run(&["ip", "link", "del", &self.host_if]);
    }
}
