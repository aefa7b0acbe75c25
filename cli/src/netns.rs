//! Real shaped links for `--link kernel`: each drone in its own network namespace, joined to
//! the router's (this process's) by a veth pair, its egress shaped by a `tbf` qdisc whose rate
//! the harness changes as the trace does. Built with iproute2's `ip` and `tc` (tc's one batch
//! process per namespace takes each change as a line, so following a fast trace costs no
//! process per change). Needs root; everything made is removed on drop.

use std::io::Write;
use std::process::{Child, Command, Stdio};

use anyhow::{bail, Context};

/// The veths' MTU. A shaper lets one frame out at once after an idle moment; small frames keep
/// that burst small next to a packet, so the drone's timing of its sends shows the rate.
const MTU: u32 = 576;
/// `tbf`'s bucket: a little over one frame, so a frame is never refused whole.
const BURST_BYTES: u32 = 640;
/// The bucket drains at most this much faster than the rate (tbf's `peakrate`, with a bucket of
/// one frame): a radio does not send a bucket's worth at line rate after an idle moment, and an
/// estimator timing single packets would read such a burst as a faster link.
const PEAK_OVER_RATE: f64 = 1.05;
/// `tbf`'s queue, in time at the current rate: long enough for TCP to keep it busy.
const LATENCY: &str = "2s";

/// Whether this process may make namespaces (effective uid 0), and the tools are there.
pub fn check_kernel_link() -> anyhow::Result<()> {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let euid = status
        .lines()
        .find_map(|l| l.strip_prefix("Uid:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .unwrap_or("");
    if euid != "0" {
        bail!("--link kernel makes network namespaces, veth pairs and tbf qdiscs: it needs root (run as root, or use --link model)");
    }
    for tool in ["ip", "tc"] {
        let ok = Command::new(tool)
            .arg("-V")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
        if !ok {
            bail!("--link kernel needs iproute2's `{tool}` (apt-get install iproute2)");
        }
    }
    Ok(())
}

fn run(args: &[&str]) -> anyhow::Result<()> {
    let out = Command::new(args[0])
        .args(&args[1..])
        .output()
        .with_context(|| format!("running {}", args.join(" ")))?;
    if !out.status.success() {
        bail!(
            "{}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(())
}

/// The qdisc's words after `root`: tbf at `rate_bps` (at least 1 kbit/s).
fn shape(rate_bps: u64) -> Vec<String> {
    let rate = rate_bps.max(1000);
    let peak = (rate as f64 * PEAK_OVER_RATE).ceil() as u64;
    [
        "tbf".to_string(),
        "rate".into(),
        format!("{rate}bit"),
        "burst".into(),
        BURST_BYTES.to_string(),
        "peakrate".into(),
        format!("{peak}bit"),
        "mtu".into(),
        BURST_BYTES.to_string(),
        "latency".into(),
        LATENCY.into(),
    ]
    .to_vec()
}

/// One drone's namespace and shaped veth.
pub struct DroneLink {
    /// The namespace (`ip netns exec NAME ...` runs inside it).
    pub ns: String,
    /// The veth end inside the namespace (the drone's uplink, shaped).
    pub device: String,
    /// The router's address on this veth.
    pub host_ip: String,
    shaper: Option<Child>,
    rate_bps: u64,
}

impl DroneLink {
    /// Namespace `av<tag>n<index>` with veth `av<tag>h<index>` (here, `10.<net>.<index>.1/30`)
    /// and `av<tag>d<index>` (inside, `.2`), shaped to `rate_bps`.
    pub fn create(tag: u32, net: u8, index: u8, rate_bps: u64) -> anyhow::Result<Self> {
        let ns = format!("av{tag}n{index}");
        let host = format!("av{tag}h{index}");
        let device = format!("av{tag}d{index}");
        let host_ip = format!("10.{net}.{index}.1");
        let drone_ip = format!("10.{net}.{index}.2");
        run(&["ip", "netns", "add", &ns])?;
        let mut link = Self {
            ns: ns.clone(),
            device: device.clone(),
            host_ip: host_ip.clone(),
            shaper: None,
            rate_bps,
        };
        run(&[
            "ip", "link", "add", &host, "type", "veth", "peer", "name", &device,
        ])?;
        run(&["ip", "link", "set", &device, "netns", &ns])?;
        run(&["ip", "link", "set", &host, "mtu", &MTU.to_string()])?;
        run(&[
            "ip",
            "-n",
            &ns,
            "link",
            "set",
            &device,
            "mtu",
            &MTU.to_string(),
        ])?;
        run(&["ip", "addr", "add", &format!("{host_ip}/30"), "dev", &host])?;
        run(&["ip", "link", "set", &host, "up"])?;
        run(&[
            "ip",
            "-n",
            &ns,
            "addr",
            "add",
            &format!("{drone_ip}/30"),
            "dev",
            &device,
        ])?;
        run(&["ip", "-n", &ns, "link", "set", &device, "up"])?;
        run(&["ip", "-n", &ns, "link", "set", "lo", "up"])?;
        let shaped = shape(rate_bps);
        let mut add = vec!["tc", "-n", &ns, "qdisc", "add", "dev", &device, "root"];
        add.extend(shaped.iter().map(String::as_str));
        run(&add)?;
        link.shaper = Some(
            Command::new("tc")
                .args(["-n", &ns, "-force", "-batch", "-"])
                .stdin(Stdio::piped())
                .stdout(Stdio::null())
                .stderr(Stdio::inherit())
                .spawn()
                .context("starting tc -batch")?,
        );
        Ok(link)
    }

    /// Sets the uplink's rate (bits per second; at least 1 kbit/s, tbf's floor here).
    pub fn set_rate(&mut self, rate_bps: u64) -> anyhow::Result<()> {
        if rate_bps == self.rate_bps {
            return Ok(());
        }
        let line = format!(
            "qdisc change dev {} root {}\n",
            self.device,
            shape(rate_bps).join(" ")
        );
        let stdin = self
            .shaper
            .as_mut()
            .and_then(|c| c.stdin.as_mut())
            .context("the tc batch process is gone")?;
        stdin.write_all(line.as_bytes())?;
        stdin.flush()?;
        self.rate_bps = rate_bps;
        Ok(())
    }

    /// The rate the kernel's qdisc holds now, bits per second (`tc -j qdisc show`).
    pub fn kernel_rate_bps(&self) -> anyhow::Result<u64> {
        let out = Command::new("tc")
            .args(["-j", "-n", &self.ns, "qdisc", "show", "dev", &self.device])
            .output()?;
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).with_context(|| {
            format!("tc -j qdisc show: {}", String::from_utf8_lossy(&out.stdout))
        })?;
        v.as_array()
            .and_then(|q| q.iter().find(|q| q["kind"] == "tbf"))
            .and_then(|q| q["options"]["rate"].as_u64())
            .map(|bytes_per_s| bytes_per_s * 8)
            .context("no tbf qdisc on the drone's uplink")
    }

    /// `ip netns exec NS`: the prefix that runs a command inside the namespace.
    pub fn exec_prefix(&self) -> [String; 4] {
        ["ip".into(), "netns".into(), "exec".into(), self.ns.clone()]
    }
}

impl Drop for DroneLink {
    fn drop(&mut self) {
        if let Some(mut c) = self.shaper.take() {
            drop(c.stdin.take());
            let _ = c.wait();
        }
        // Deleting the namespace deletes the veth pair with it.
        let _ = run(&["ip", "netns", "del", &self.ns]);
    }
}
