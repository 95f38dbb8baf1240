//! A network namespace joined to this one by a veth pair, for the WiFi-cut test and
//! the throttled-link benchmark: the far end of a robot's link, made with `ip`.
//!
//! The namespace is `seatrack-<pid>-<n>`, the process's `n`th; the host's end of
//! the veth stays in the caller's namespace. Both ends carry addresses of one /30
//! in 10.213.0.0/16 (chosen from the process id and `n`, so parallel runs on one
//! machine and parallel tests in one process do not collide) and nothing else;
//! dropping the [`Netns`] deletes the namespace and with it the pair.

use std::process::Command;

/// Why a namespace could not be made.
#[derive(Debug, thiserror::Error)]
pub enum NetnsError {
    /// This process may not create namespaces (not root, or `ip` missing).
    #[error("network namespaces unavailable: {0}")]
    Unavailable(String),
    #[error("`ip {args}` failed: {stderr}")]
    Command { args: String, stderr: String },
}

/// The namespace and its veth pair.
#[derive(Debug)]
pub struct Netns {
    pub name: String,
    /// The veth end in the caller's namespace, and its address.
    pub host_if: String,
    pub host_addr: String,
    /// The veth end inside the namespace, and its address.
    pub ns_if: String,
    pub ns_addr: String,
}

fn run(program: &str, args: &[&str]) -> Result<(), NetnsError> {
    let output = Command::new(program).args(args).output().map_err(|e| {
        NetnsError::Unavailable(format!("cannot run `{program}` ({e}); install iproute2"))
    })?;
    if output.status.success() {
        Ok(())
    } else {
        Err(NetnsError::Command {
            args: format!("{program} {}", args.join(" ")),
            stderr: String::from_utf8_lossy(&output.stderr).trim().to_owned(),
        })
    }
}

impl Netns {
    /// Creates the namespace and the pair, both ends up.
    pub fn create() -> Result<Netns, NetnsError> {
        static CREATED: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = CREATED.fetch_add(1, std::sync::atomic::Ordering::Relaxed) % 8;
        let pid = std::process::id();
        let name = format!("seatrack-{pid}-{n}");
        match run("ip", &["netns", "add", &name]) {
            Err(NetnsError::Command { stderr, .. })
                if stderr.contains("Permission denied")
                    || stderr.contains("Operation not permitted") =>
            {
                return Err(NetnsError::Unavailable(format!(
                    "not allowed to create a network namespace ({stderr})"
                )));
            }
            other => other?,
        }
        let base = ((pid % 2_048) * 8 + n) * 4;
        let (third, fourth) = (base >> 8, base & 255);
        // Interface names are at most 15 bytes: "st", 7 digits of pid, n, one letter.
        let net = Netns {
            host_if: format!("st{pid}{n}s"),
            host_addr: format!("10.213.{third}.{}", fourth + 1),
            ns_if: format!("st{pid}{n}e"),
            ns_addr: format!("10.213.{third}.{}", fourth + 2),
            name,
        };
        // From here on, dropping `net` cleans up whatever was made.
        run(
            "ip",
            &[
                "link",
                "add",
                &net.host_if,
                "type",
                "veth",
                "peer",
                "name",
                &net.ns_if,
            ],
        )?;
        run("ip", &["link", "set", &net.ns_if, "netns", &net.name])?;
        run(
            "ip",
            &[
                "addr",
                "add",
                &format!("{}/30", net.host_addr),
                "dev",
                &net.host_if,
            ],
        )?;
        run("ip", &["link", "set", &net.host_if, "up"])?;
        run(
            "ip",
            &[
                "-n",
                &net.name,
                "addr",
                "add",
                &format!("{}/30", net.ns_addr),
                "dev",
                &net.ns_if,
            ],
        )?;
        run("ip", &["-n", &net.name, "link", "set", &net.ns_if, "up"])?;
        run("ip", &["-n", &net.name, "link", "set", "lo", "up"])?;
        Ok(net)
    }

    /// Takes the host's end down (the link is cut) or up again.
    pub fn set_host_link(&self, up: bool) -> Result<(), NetnsError> {
        run(
            "ip",
            &["link", "set", &self.host_if, if up { "up" } else { "down" }],
        )
    }

    /// Limits what leaves the namespace (robot -> shore) to `rate` (a `tc` rate such
    /// as `2mbit`) with a token bucket; `None` removes the limit.
    pub fn throttle(&self, rate: Option<&str>) -> Result<(), NetnsError> {
        let qdisc = |args: &[&str]| {
            let mut all = vec!["netns", "exec", &self.name, "tc", "qdisc"];
            all.extend_from_slice(args);
            run("ip", &all)
        };
        // Nothing to delete is not an error.
        let _ = qdisc(&["del", "dev", &self.ns_if, "root"]);
        match rate {
            None => Ok(()),
            Some(rate) => qdisc(&[
                "add",
                "dev",
                &self.ns_if,
                "root",
                "tbf",
                "rate",
                rate,
                "burst",
                "32kbit",
                "latency",
                "400ms",
            ]),
        }
    }

    /// A command that runs `program` inside the namespace.
    pub fn command(&self, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut command = Command::new("ip");
        command.args(["netns", "exec", &self.name]).arg(program);
        command
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        // Deleting the namespace destroys the veth pair with it; the host's end is
        // deleted first in case the namespace never got its end.
        let _ = Command::new("ip")
            .args(["link", "del", &self.host_if])
            .output();
        let _ = Command::new("ip")
            .args(["netns", "del", &self.name])
            .output();
    }
}
