//! Real shaped links for `--link kernel`: each drone in its own network namespace, joined to
//! the router's (this process's) by a veth pair, its egress shaped by an HTB class whose rate
//! the harness changes as the trace does. Built with iproute2's `ip` and `tc` (tc's one batch
//! process per namespace takes each change as a line, so following a fast trace costs no
//! process per change). Needs root; everything made is removed on drop.

use std::io::Write;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use avery_uplink::Trace;

/// The veths' MTU. A shaper lets one frame out at once after an idle moment; small frames keep
/// that burst small next to a packet, so the drone's timing of its sends shows the rate.
const MTU: u32 = 576;
/// The HTB class's bucket (`burst` and `cburst`): a little over one frame, so a frame is never
/// held back whole, and an idle moment saves up no more than one.
const BURST_BYTES: u32 = 640;

/// Whether this process may make namespaces (effective uid 0), and the tools are there.
pub fn check_kernel_link() -> anyhow::Result<()> {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let euid = status
        .lines()
        .find_map(|l| l.strip_prefix("Uid:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .unwrap_or("");
    if euid != "0" {
        bail!("--link kernel makes network namespaces, veth pairs and HTB classes: it needs root (run as root, or use --link model)");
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

/// The drone's uplink class's words after `classid 1:1`: HTB at `rate_bps` (at least 1 kbit/s),
/// never borrowing above it.
///
/// HTB, not tbf: `tc qdisc change` on a tbf refills its bucket, and the trace changes the rate
/// ten times a wall second at the experiment's time scale, which let a backlogged flow through at
/// 1.4x a 13 kbit/s setting. `tc class change` on HTB keeps the class's tokens.
fn shape(rate_bps: u64) -> Vec<String> {
    let rate = format!("{}bit", rate_bps.max(1000));
    let burst = BURST_BYTES.to_string();
    // The class has no siblings to share with; a quantum of a frame or more keeps HTB quiet.
    [
        "htb", "rate", &rate, "ceil", &rate, "burst", &burst, "cburst", &burst, "quantum", "1500",
    ]
    .map(String::from)
    .to_vec()
}

/// `tc class show`'s rate (`13416bit`, `20Kbit`, `1234Mbit`: tc's units are powers of 1000) in
/// bits per second.
fn parse_tc_rate(word: &str) -> Option<u64> {
    let digits = word.find(|c: char| !c.is_ascii_digit())?;
    let (number, unit) = word.split_at(digits);
    let scale = match unit {
        "bit" => 1,
        "Kbit" => 1_000,
        "Mbit" => 1_000_000,
        "Gbit" => 1_000_000_000,
        _ => return None,
    };
    number.parse::<u64>().ok()?.checked_mul(scale)
}

/// A `10.NET.0.0/16` no interface here uses yet, for one run's veths (tried from a point the
/// process id picks, so two runs at once rarely even look at the same one).
pub fn free_net() -> anyhow::Result<u8> {
    let out = Command::new("ip")
        .args(["-o", "-4", "addr", "show"])
        .output()?;
    let text = String::from_utf8_lossy(&out.stdout);
    let used: Vec<u8> = text
        .split_whitespace()
        .filter_map(|w| w.strip_prefix("10."))
        .filter_map(|w| w.split('.').next()?.parse().ok())
        .collect();
    let start = (std::process::id() % 150) as u8;
    (0..150u8)
        .map(|i| 100 + (start + i) % 150)
        .find(|n| !used.contains(n))
        .context("every 10.100-249.0.0/16 is in use here")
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
        // One frame per socket buffer, so the class's tokens are spent a frame at a time (a
        // segmentation-offload buffer of many frames would leave in one go).
        run(&["ip", "-n", &ns, "link", "set", &device, "gso_max_segs", "1"])?;
        run(&[
            "tc", "-n", &ns, "qdisc", "add", "dev", &device, "root", "handle", "1:", "htb",
            "default", "1",
        ])?;
        let shaped = shape(rate_bps);
        let mut add = vec![
            "tc", "-n", &ns, "class", "add", "dev", &device, "parent", "1:", "classid", "1:1",
        ];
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

    /// Sets the uplink's rate (bits per second; at least 1 kbit/s, the floor here).
    pub fn set_rate(&mut self, rate_bps: u64) -> anyhow::Result<()> {
        if rate_bps == self.rate_bps {
            return Ok(());
        }
        let line = format!(
            "class change dev {} parent 1: classid 1:1 {}\n",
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

    /// The rate the kernel's uplink class holds now, bits per second (`tc class show`; this
    /// iproute2 has no JSON for HTB classes).
    pub fn kernel_rate_bps(&self) -> anyhow::Result<u64> {
        let out = Command::new("tc")
            .args(["-n", &self.ns, "class", "show", "dev", &self.device])
            .output()?;
        let text = String::from_utf8_lossy(&out.stdout);
        let words: Vec<&str> = text.split_whitespace().collect();
        words
            .windows(2)
            .find(|w| w[0] == "rate")
            .and_then(|w| parse_tc_rate(w[1]))
            .with_context(|| format!("no HTB class rate on the drone's uplink: {text:?}"))
    }
}

/// The rate `link`'s class holds, read until it is within 1 % of `rate_bps` or 0.2 s have
/// passed: the `tc -batch` process applies a change a moment after it is written, and on a
/// loaded machine a reading taken at once (CI, with the demo's namespaces beside it) still
/// showed the previous trace second's rate.
fn settled_rate_bps(link: &DroneLink, rate_bps: u64) -> anyhow::Result<u64> {
    let want = rate_bps.max(1000) as f64;
    let mut got = link.kernel_rate_bps()?;
    for _ in 0..10 {
        if (got as f64 / want - 1.0).abs() < 0.01 {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
        got = link.kernel_rate_bps()?;
    }
    Ok(got)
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

/// How an `avery agent` process is started inside a drone's namespace (`--link kernel`).
pub struct AgentProcess<'a> {
    /// Drone id and group.
    pub id: &'a str,
    pub group: &'a str,
    /// The PKI folder and the router's port (on the veth's host address).
    pub pki: &'a Path,
    pub router_port: u16,
    /// Seed of its synthetic scenes (frame `i` is val scene `i` of that seed).
    pub seed: u64,
    /// The trace file and how it plays (the agent's link model sets deadlines and telemetry).
    pub trace: &'a Path,
    pub time_scale: f64,
    pub bandwidth_scale: f64,
    /// `oracle` or `estimated`.
    pub bandwidth: &'a str,
    pub lut: &'a Path,
    /// `alg1`, `robust` or `static`.
    pub controller: &'a str,
    pub context_pps: f64,
    pub preview_px: u32,
    /// When the trace's time 0 is, ms since the Unix epoch.
    pub trace_start_unix_ms: u64,
    pub telemetry_s: f64,
    /// Its survey cell and the fleet's number of cells, of the square of side `.1` metres
    /// around `.0` (`LAT,LON`).
    pub survey_cell: (usize, usize),
    pub survey_area: (&'a str, f64),
    /// Stop after this many seconds (none: until killed).
    pub duration_s: Option<f64>,
    /// Its stdout and stderr.
    pub log: &'a Path,
}

impl DroneLink {
    /// Starts `avery agent` (this executable) in the namespace, its uplink this veth.
    pub fn spawn_agent(&self, p: &AgentProcess) -> anyhow::Result<Child> {
        let log = std::fs::File::create(p.log)
            .with_context(|| format!("creating {}", p.log.display()))?;
        let mut command = Command::new("ip");
        command
            .args(["netns", "exec", &self.ns])
            .arg(std::env::current_exe()?)
            .args(["agent", "--id", p.id, "--group", p.group, "--pki"])
            .arg(p.pki)
            .args([
                "--router",
                &format!("tls/{}:{}", self.host_ip, p.router_port),
            ])
            .args([
                "--source",
                "synthetic",
                "--seed",
                &p.seed.to_string(),
                "--trace",
            ])
            .arg(p.trace)
            .args(["--time-scale", &p.time_scale.to_string()])
            .args(["--bandwidth-scale", &p.bandwidth_scale.to_string()])
            .args(["--bandwidth", p.bandwidth, "--lut"])
            .arg(p.lut)
            .args(["--controller", p.controller])
            .args(["--context-pps", &p.context_pps.to_string()])
            .args(["--preview-px", &p.preview_px.to_string()])
            .args(["--link", "kernel", "--uplink-dev", &self.device])
            .args(["--trace-start-unix-ms", &p.trace_start_unix_ms.to_string()])
            .args(["--telemetry-interval", &p.telemetry_s.to_string()])
            .args(["--survey-cell", &p.survey_cell.0.to_string()])
            .args(["--survey-cells", &p.survey_cell.1.to_string()])
            .args(["--survey-centre", p.survey_area.0])
            .args(["--survey-side-m", &p.survey_area.1.to_string()]);
        if let Some(d) = p.duration_s {
            command.args(["--duration", &d.to_string()]);
        }
        command
            .env(
                "RUST_LOG",
                std::env::var("AVERY_DRONE_LOG").unwrap_or_else(|_| "warn".into()),
            )
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting {} in {}", p.id, self.ns))
    }
}

/// Asks drone processes to stop (SIGINT: each closes its Zenoh session, so the router is not
/// left waiting on a dead link), all at once, and kills those still running after `grace`.
pub fn stop_processes<'a>(children: impl IntoIterator<Item = &'a mut Child>, grace: Duration) {
    let mut running: Vec<&mut Child> = children.into_iter().collect();
    running.retain_mut(|c| c.try_wait().ok().flatten().is_none());
    for c in &running {
        let _ = Command::new("kill")
            .args(["-INT", &c.id().to_string()])
            .status();
    }
    let until = Instant::now() + grace;
    while !running.is_empty() && Instant::now() < until {
        running.retain_mut(|c| c.try_wait().ok().flatten().is_none());
        std::thread::sleep(Duration::from_millis(50));
    }
    for c in running {
        let _ = c.kill();
        let _ = c.wait();
    }
}

/// A link's rate once its shaper stops.
const OPEN_BPS: u64 = 1_000_000_000;

/// One reading of a drone's qdisc: wall seconds from trace time 0, the rate set, the kernel's.
pub type QdiscReading = (f64, u64, u64);

/// A thread that holds every drone's qdisc at the trace's rate (changed at each sample's wall
/// time; looped when `repeat`) and reads the kernel's back once a wall second.
pub struct Shaper {
    stop: Arc<AtomicBool>,
    thread: Option<ShaperThread>,
}

type ShaperThread = std::thread::JoinHandle<anyhow::Result<(Vec<DroneLink>, Vec<QdiscReading>)>>;

impl Shaper {
    /// Starts shaping `links` to `trace` played `time_scale` times faster, its rates times
    /// `bandwidth_scale`, trace time 0 at `epoch` (the first rate holds before it).
    pub fn start(
        mut links: Vec<DroneLink>,
        trace: &Trace,
        time_scale: f64,
        bandwidth_scale: f64,
        epoch: Instant,
        repeat: bool,
    ) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let (trace, flag) = (trace.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let mut readings = Vec::new();
            let mut next_reading = 0.0;
            let period = trace.duration_s();
            while !flag.load(Ordering::Relaxed) {
                let now = Instant::now();
                let wall = if now >= epoch {
                    (now - epoch).as_secs_f64()
                } else {
                    -(epoch - now).as_secs_f64()
                };
                let mut tau = wall.max(0.0) * time_scale;
                if repeat && period > 0.0 {
                    tau %= period;
                }
                let rate = (trace.at(tau) * bandwidth_scale * 1e6) as u64;
                for link in &mut links {
                    link.set_rate(rate)?;
                }
                if wall >= next_reading {
                    next_reading = wall.floor() + 1.0;
                    for link in &links {
                        readings.push((wall, rate.max(1000), settled_rate_bps(link, rate)?));
                    }
                }
                // Wake at the next sample (or soon, to stop promptly).
                let next = trace
                    .samples()
                    .iter()
                    .map(|s| s.0)
                    .find(|&t| t > tau)
                    .map_or(0.25, |t| ((t - tau) / time_scale).clamp(0.001, 0.25));
                std::thread::sleep(Duration::from_secs_f64(next));
            }
            // The run is over: what the drones still send (their goodbyes, a backlog) leaves
            // at once, so they close their sessions before their namespaces go.
            for link in &mut links {
                link.set_rate(OPEN_BPS)?;
            }
            Ok((links, readings))
        });
        Self {
            stop,
            thread: Some(thread),
        }
    }

    /// Stops shaping and opens the links up; the links (still up) and the readings.
    pub fn stop(mut self) -> anyhow::Result<(Vec<DroneLink>, Vec<QdiscReading>)> {
        self.stop.store(true, Ordering::Relaxed);
        self.thread
            .take()
            .expect("a running shaper has its thread")
            .join()
            .map_err(|_| anyhow::anyhow!("the shaper thread panicked"))?
    }
}

/// A shaper dropped unstopped (an error on the way) still takes its namespaces down.
impl Drop for Shaper {
    fn drop(&mut self) {
        if let Some(t) = self.thread.take() {
            self.stop.store(true, Ordering::Relaxed);
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tc_rates_read_back_in_bits_per_second() {
        assert_eq!(parse_tc_rate("13416bit"), Some(13_416));
        assert_eq!(parse_tc_rate("20Kbit"), Some(20_000));
        assert_eq!(parse_tc_rate("1234Mbit"), Some(1_234_000_000));
        assert_eq!(parse_tc_rate("2Gbit"), Some(2_000_000_000));
        assert_eq!(parse_tc_rate("20KiB"), None);
        assert_eq!(parse_tc_rate("bit"), None);
        assert_eq!(parse_tc_rate("12"), None);
    }

    #[test]
    fn the_class_never_borrows_above_its_rate() {
        let words = shape(13_418);
        let at = |k: &str| &words[words.iter().position(|w| w == k).unwrap() + 1];
        assert_eq!(at("rate"), "13418bit");
        assert_eq!(at("ceil"), "13418bit");
        assert_eq!(shape(10)[2], "1000bit");
    }
}
