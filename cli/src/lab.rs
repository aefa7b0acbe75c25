//! A mesh of separate `avery` processes on loopback, over mutual TLS with the shipped access
//! control (`router-config/`), and a wiretap that sees every addressed packet and every answer
//! by packet id: what the fault tests (`cli/tests/faults.rs`) and `avery bench soak` run.
//! Processes are stopped, hung (SIGSTOP) and killed with `kill(1)`, so nothing here needs libc.

use std::collections::{BTreeMap, BTreeSet};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use avery_protocol::{keys, Message};

/// The identity the wiretap uses: a router of the shipped fleet, which the access control lets
/// see the whole key space (as any router relays it).
const TAP: &str = "cloud";

/// One addressed packet, as the wiretap saw it.
#[derive(Debug, Clone)]
pub struct PacketSeen {
    /// First seen, seconds since the lab started.
    pub first_s: f64,
    /// Times it was put (re-sends included).
    pub sends: u32,
}

/// One answer (or busy reply), as the wiretap saw it.
#[derive(Debug, Clone)]
pub struct AnswerSeen {
    /// Seen, seconds since the lab started.
    pub at_s: f64,
    /// Drone.
    pub uav: String,
    /// Packet answered.
    pub packet_id: u64,
    /// Worker.
    pub worker: String,
}

/// What the wiretap has seen.
#[derive(Debug, Default)]
pub struct TapLog {
    /// Addressed Insight and Context packets by (drone, packet id).
    pub packets: BTreeMap<(String, u64), PacketSeen>,
    /// Answers in arrival order.
    pub answers: Vec<AnswerSeen>,
    /// Busy replies.
    pub busy: u64,
    /// Messages that did not decode.
    pub malformed: u64,
}

/// Counts over a window of the tap's log.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Totals {
    /// Distinct packets put on work keys.
    pub packets_sent: usize,
    /// Distinct packets answered.
    pub answers_unique: usize,
    /// Answers beyond the first for a packet.
    pub answers_duplicate: usize,
    /// Packets never answered.
    pub lost: usize,
    /// The longest time a drone went without an answer while it streamed (from 5 s before the
    /// window), seconds.
    pub max_gap_s: f64,
}

impl TapLog {
    /// Totals over packets first seen in `[from_s, to_s)` and their answers (at any time).
    pub fn totals(&self, from_s: f64, to_s: f64) -> Totals {
        let window: BTreeSet<&(String, u64)> = self
            .packets
            .iter()
            .filter(|(_, p)| p.first_s >= from_s && p.first_s < to_s)
            .map(|(k, _)| k)
            .collect();
        let mut answered: BTreeMap<(String, u64), usize> = BTreeMap::new();
        for a in &self.answers {
            let k = (a.uav.clone(), a.packet_id);
            if window.contains(&k) {
                *answered.entry(k).or_default() += 1;
            }
        }
        let duplicate = answered.values().map(|n| n - 1).sum();
        let mut by_uav: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        // From a little before the window, so a gap that starts with it (a router going down) counts.
        for a in self
            .answers
            .iter()
            .filter(|a| a.at_s >= from_s - 5.0 && a.at_s < to_s)
        {
            by_uav.entry(&a.uav).or_default().push(a.at_s);
        }
        let max_gap_s = by_uav
            .values()
            .flat_map(|t| t.windows(2).map(|w| w[1] - w[0]))
            .fold(0.0, f64::max);
        Totals {
            packets_sent: window.len(),
            answers_unique: answered.len(),
            answers_duplicate: duplicate,
            lost: window.len() - answered.len(),
            max_gap_s,
        }
    }

    /// The packets first seen in `[from_s, to_s)` that no answer names: (drone, id, first seen, sends).
    pub fn unanswered(&self, from_s: f64, to_s: f64) -> Vec<(String, u64, f64, u32)> {
        let answered: BTreeSet<(&str, u64)> = self
            .answers
            .iter()
            .map(|a| (a.uav.as_str(), a.packet_id))
            .collect();
        self.packets
            .iter()
            .filter(|((u, id), p)| {
                p.first_s >= from_s && p.first_s < to_s && !answered.contains(&(u.as_str(), *id))
            })
            .map(|((u, id), p)| (u.clone(), *id, p.first_s, p.sends))
            .collect()
    }

    /// Answers from `uav` seen after `from_s`.
    pub fn answers_after(&self, uav: &str, from_s: f64) -> usize {
        self.answers
            .iter()
            .filter(|a| a.uav == uav && a.at_s >= from_s)
            .count()
    }

    /// The first packet of `uav` seen at or after `from_s`.
    pub fn first_packet_after(&self, uav: &str, from_s: f64) -> Option<f64> {
        self.packets
            .iter()
            .filter(|((u, _), p)| u == uav && p.first_s >= from_s)
            .map(|(_, p)| p.first_s)
            .reduce(f64::min)
    }
}

/// A process of the lab.
struct Proc {
    child: Child,
    args: Vec<String>,
    /// The network namespace it runs in (`ip netns exec`), if not this process's.
    ns: Option<String>,
    started_s: f64,
}

/// The mesh's processes and the wiretap.
pub struct Lab {
    bin: PathBuf,
    dir: tempfile::TempDir,
    clock: Instant,
    /// The router's endpoint, `tls/127.0.0.1:PORT`.
    pub endpoint: String,
    procs: BTreeMap<String, Proc>,
    tap: Option<(avery_mesh::Mesh, Vec<avery_mesh::Declared>)>,
    tap_id: String,
    log: Arc<Mutex<TapLog>>,
}

/// A dashboard of the lab: where it listens and an operator's token.
#[derive(Debug, Clone)]
pub struct DashboardAt {
    /// HTTP address.
    pub addr: SocketAddr,
    /// Bearer token of the generated operator.
    pub token: String,
}

impl Lab {
    /// A lab whose processes run `bin` (the `avery` binary), with the identities of the
    /// shipped fleet (`router-config/fleet.json`) in a fresh PKI.
    pub fn new(bin: &Path) -> anyhow::Result<Self> {
        let dir = tempfile::Builder::new().prefix("avery-lab-").tempdir()?;
        let fleet = avery_mesh::router_config_dir().join("fleet.json");
        let pki = dir.path().join("pki");
        let out = Command::new(bin)
            .args(["pki", "init", "--dir"])
            .arg(&pki)
            .arg("--fleet")
            .arg(&fleet)
            .output()?;
        if !out.status.success() {
            bail!("avery pki init: {}", String::from_utf8_lossy(&out.stderr));
        }
        std::fs::create_dir_all(dir.path().join("logs"))?;
        let port = avery_mesh::free_loopback_port()?;
        Ok(Self {
            bin: bin.to_path_buf(),
            dir,
            clock: Instant::now(),
            endpoint: format!("tls/127.0.0.1:{port}"),
            procs: BTreeMap::new(),
            tap: None,
            tap_id: TAP.into(),
            log: Arc::new(Mutex::new(TapLog::default())),
        })
    }

    /// Seconds since the lab started.
    pub fn now(&self) -> f64 {
        self.clock.elapsed().as_secs_f64()
    }

    /// The lab's folder (PKI, logs, data).
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    fn pki(&self) -> PathBuf {
        self.dir.path().join("pki")
    }

    /// Starts process `name` as `avery ARGS...` (stdout and stderr to `logs/NAME.log`).
    pub fn spawn(&mut self, name: &str, args: &[String]) -> anyhow::Result<()> {
        self.spawn_in(None, name, args)
    }

    /// The same, inside network namespace `ns` (`ip netns exec`, which runs the binary itself:
    /// the child's pid is the process's).
    pub fn spawn_in(
        &mut self,
        ns: Option<&str>,
        name: &str,
        args: &[String],
    ) -> anyhow::Result<()> {
        if let Some(p) = self.procs.get_mut(name) {
            if p.child.try_wait()?.is_none() {
                bail!("{name} is running already");
            }
        }
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.dir.path().join("logs").join(format!("{name}.log")))?;
        let mut command = match ns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns]).arg(&self.bin);
                c
            }
            None => Command::new(&self.bin),
        };
        let child = command
            .args(args)
            .env(
                "RUST_LOG",
                std::env::var("AVERY_LAB_LOG").unwrap_or_else(|_| "warn".into()),
            )
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting {name}"))?;
        let started_s = self.now();
        self.procs.insert(
            name.to_string(),
            Proc {
                child,
                args: args.to_vec(),
                ns: ns.map(String::from),
                started_s,
            },
        );
        Ok(())
    }

    /// Starts `name` again with the arguments it last ran with.
    pub fn restart(&mut self, name: &str) -> anyhow::Result<()> {
        let (args, ns) = self
            .procs
            .get(name)
            .map(|p| (p.args.clone(), p.ns.clone()))
            .with_context(|| format!("{name} never ran"))?;
        self.spawn_in(ns.as_deref(), name, &args)
    }

    /// Gives router `id` a certificate for the addresses clients dial (`sans`, besides
    /// localhost and 127.0.0.1): the lab's PKI is made with the default names.
    pub fn reissue_router(&self, id: &str, sans: &[&str]) -> anyhow::Result<()> {
        for ext in ["pem", "key"] {
            let _ = std::fs::remove_file(self.pki().join(format!("{id}.{ext}")));
        }
        let mut c = Command::new(&self.bin);
        c.args(["pki", "issue", "--dir"])
            .arg(self.pki())
            .args(["--role", "router", "--id", id]);
        for san in ["localhost", "127.0.0.1"].iter().chain(sans) {
            c.args(["--san", san]);
        }
        let out = c.output()?;
        if !out.status.success() {
            bail!(
                "avery pki issue {id}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        Ok(())
    }

    /// Starts router `id` from the shipped `config` (a file of `router-config/`) in namespace
    /// `ns`, listening on `listen` and connecting to `connect` instead of the file's placeholders.
    pub fn router_from(
        &mut self,
        ns: Option<&str>,
        config: &str,
        id: &str,
        listen: &[String],
        connect: &[String],
    ) -> anyhow::Result<()> {
        let mut args = vec![
            "router".to_string(),
            "--config".into(),
            avery_mesh::router_config_dir()
                .join(config)
                .display()
                .to_string(),
            "--id".into(),
            id.into(),
            "--pki".into(),
            self.pki().display().to_string(),
        ];
        for l in listen {
            args.extend(["--listen".into(), l.clone()]);
        }
        for c in connect {
            args.extend(["--connect".into(), c.clone()]);
        }
        self.spawn_in(ns, id, &args)
    }

    /// Starts drone `id` of `group` in namespace `ns`, dialling `routers` (in order), with an
    /// unshaped link as [`Lab::agent`]'s.
    pub fn agent_via(
        &mut self,
        ns: Option<&str>,
        id: &str,
        group: &str,
        routers: &[String],
        extra: &[&str],
    ) -> anyhow::Result<()> {
        let trace = self.fast_link()?;
        let mut args = vec!["agent".to_string(), "--pki".into()];
        args.push(self.pki().display().to_string());
        for r in routers {
            args.extend(["--router".into(), r.clone()]);
        }
        args.extend(["--id".into(), id.into(), "--group".into(), group.into()]);
        args.extend(["--trace".into(), trace.display().to_string()]);
        args.extend(["--bandwidth-scale".into(), "1".into()]);
        args.extend(extra.iter().map(|s| s.to_string()));
        self.spawn_in(ns, id, &args)
    }

    /// The endpoint the lab's own processes and its wiretap dial (default: a free loopback
    /// port), and the identity the wiretap uses (default: `cloud`).
    pub fn set_endpoint(&mut self, endpoint: &str, tap_id: &str) {
        self.endpoint = endpoint.into();
        self.tap_id = tap_id.into();
    }

    fn fast_link(&self) -> anyhow::Result<PathBuf> {
        let trace = self.dir.path().join("fast-link.csv");
        if !trace.exists() {
            std::fs::write(&trace, "t_s,bandwidth_mbps\n0,200\n3600,200\n")?;
        }
        Ok(trace)
    }

    fn mesh_args(&self, id: &str) -> Vec<String> {
        vec![
            "--pki".into(),
            self.pki().display().to_string(),
            "--router".into(),
            self.endpoint.clone(),
            "--id".into(),
            id.into(),
        ]
    }

    /// Starts the router (the shipped `embedded-loopback.json5`, on this lab's port).
    pub fn router(&mut self) -> anyhow::Result<()> {
        let args = vec![
            "router".into(),
            "--pki".into(),
            self.pki().display().to_string(),
            "--listen".into(),
            self.endpoint.clone(),
        ];
        self.spawn("router", &args)
    }

    /// Starts worker `id` with `extra` flags.
    pub fn worker(&mut self, id: &str, extra: &[&str]) -> anyhow::Result<()> {
        let mut args = vec!["worker".to_string()];
        args.extend(self.mesh_args(id));
        args.extend(extra.iter().map(|s| s.to_string()));
        self.spawn(id, &args)
    }

    /// Starts drone `id` of `group`: an unshaped link (a constant 200 Mbps trace), so the
    /// drone streams as fast as its frames come, plus `extra` flags.
    pub fn agent(&mut self, id: &str, group: &str, extra: &[&str]) -> anyhow::Result<()> {
        let trace = self.fast_link()?;
        let mut args = vec!["agent".to_string()];
        args.extend(self.mesh_args(id));
        args.extend([
            "--group".into(),
            group.into(),
            "--trace".into(),
            trace.display().to_string(),
            "--bandwidth-scale".into(),
            "1".into(),
        ]);
        args.extend(extra.iter().map(|s| s.to_string()));
        self.spawn(id, &args)
    }

    /// Starts the dashboard (identity `dashboard`) with its store in `data` and waits for it
    /// to listen; logs in as its generated operator.
    pub fn dashboard(&mut self, data: &Path) -> anyhow::Result<DashboardAt> {
        let name = "dashboard";
        let log = self.dir.path().join("logs").join(format!("{name}.log"));
        let skip = std::fs::read_to_string(&log).map(|s| s.len()).unwrap_or(0);
        let mut args = vec!["dashboard".to_string()];
        args.extend(self.mesh_args(name));
        args.extend([
            "--http".into(),
            "127.0.0.1:0".into(),
            "--data".into(),
            data.display().to_string(),
        ]);
        self.spawn(name, &args)?;
        let deadline = Instant::now() + Duration::from_secs(60);
        while Instant::now() < deadline {
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            let text = &text[skip.min(text.len())..];
            let addr = text
                .lines()
                .find_map(|l| l.strip_prefix("dashboard: http://"))
                .map(|a| a.trim_end_matches('/').to_string());
            let login = text
                .lines()
                .find_map(|l| l.strip_prefix("login: "))
                .and_then(|l| l.split_once(' '))
                .map(|(u, p)| (u.to_string(), p.to_string()));
            if let (Some(addr), Some((user, password))) = (addr, login) {
                let addr: SocketAddr = addr
                    .parse()
                    .with_context(|| format!("the dashboard's address {addr:?}"))?;
                let token = avery_dashboard::client::login(addr, &user, &password)?;
                return Ok(DashboardAt { addr, token });
            }
            if !self.running(name) {
                bail!("the dashboard exited: {}", text);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        bail!(
            "the dashboard did not come up in 60 s (log: {})",
            log.display()
        )
    }

    /// Whether `name` runs (stopped counts as running).
    pub fn running(&mut self, name: &str) -> bool {
        self.procs
            .get_mut(name)
            .is_some_and(|p| matches!(p.child.try_wait(), Ok(None)))
    }

    /// The process id of `name`.
    pub fn pid(&self, name: &str) -> anyhow::Result<u32> {
        Ok(self
            .procs
            .get(name)
            .with_context(|| format!("no process {name}"))?
            .child
            .id())
    }

    /// Sends `signal` (`INT`, `KILL`, `STOP`, `CONT`) to `name`.
    pub fn signal(&self, name: &str, signal: &str) -> anyhow::Result<()> {
        let status = Command::new("kill")
            .arg(format!("-{signal}"))
            .arg(self.pid(name)?.to_string())
            .status()?;
        anyhow::ensure!(status.success(), "kill -{signal} {name} failed");
        Ok(())
    }

    /// Stops `name` with `signal` and waits (up to 20 s, then SIGKILL) for it to exit.
    pub fn stop(&mut self, name: &str, signal: &str) -> anyhow::Result<()> {
        if !self.running(name) {
            return Ok(());
        }
        self.signal(name, signal)?;
        let deadline = Instant::now() + Duration::from_secs(20);
        while self.running(name) {
            if Instant::now() > deadline {
                self.signal(name, "KILL")?;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        Ok(())
    }

    /// Resident memory of `name`, MiB.
    pub fn rss_mb(&self, name: &str) -> Option<f64> {
        let status =
            std::fs::read_to_string(format!("/proc/{}/status", self.pid(name).ok()?)).ok()?;
        let kb: f64 = status
            .lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))?
            .trim()
            .trim_end_matches("kB")
            .trim()
            .parse()
            .ok()?;
        Some(kb / 1024.0)
    }

    /// When `name` was (last) started, lab seconds.
    pub fn started_s(&self, name: &str) -> Option<f64> {
        self.procs.get(name).map(|p| p.started_s)
    }

    /// The last `lines` lines of `name`'s log (for failure messages).
    pub fn log_tail(&self, name: &str, lines: usize) -> String {
        let text =
            std::fs::read_to_string(self.dir.path().join("logs").join(format!("{name}.log")))
                .unwrap_or_default();
        let all: Vec<&str> = text.lines().collect();
        all[all.len().saturating_sub(lines)..].join("\n")
    }

    /// Opens the wiretap: every addressed packet and every answer, by packet id.
    pub fn tap(&mut self) -> anyhow::Result<()> {
        let transport = avery_mesh::Transport::from_pki(&self.pki(), &self.tap_id)?;
        let mut config =
            avery_mesh::client_config(std::slice::from_ref(&self.endpoint), &transport)?;
        // Back on a restarted router before the processes it watches (they back off to 2 s),
        // so it misses none of their traffic.
        config.set(
            "connect/retry",
            "{period_init_ms: 50, period_max_ms: 100, period_increase_factor: 1}",
        )?;
        let session = avery_mesh::open(config)?;
        let mut subs = Vec::new();
        for key in [
            keys::ALL_INSIGHT_ANY,
            keys::ALL_CONTEXT_WORK,
            keys::ALL_ANSWERS,
        ] {
            let (log, clock) = (self.log.clone(), self.clock);
            let sub = session
                .subscribe(key, move |sample| {
                    let at_s = clock.elapsed().as_secs_f64();
                    let mut log = log.lock().unwrap_or_else(|e| e.into_inner());
                    match avery_protocol::decode(sample.payload()) {
                        Ok(Message::Insight(p)) => note_packet(&mut log, p.uav, p.packet_id, at_s),
                        Ok(Message::Context(p)) => note_packet(&mut log, p.uav, p.packet_id, at_s),
                        Ok(Message::Answer(a)) => log.answers.push(AnswerSeen {
                            at_s,
                            uav: a.uav,
                            packet_id: a.packet_id,
                            worker: a.worker,
                        }),
                        Ok(Message::Busy(_)) => log.busy += 1,
                        Ok(_) => {}
                        Err(_) => log.malformed += 1,
                    }
                })
                .map_err(|e| anyhow::anyhow!("tap on {key}: {e}"))?;
            subs.push(sub);
        }
        self.tap = Some((session, subs));
        Ok(())
    }

    /// Reads the wiretap's log.
    pub fn with_log<T>(&self, f: impl FnOnce(&TapLog) -> T) -> T {
        f(&self.log.lock().unwrap_or_else(|e| e.into_inner()))
    }

    /// Waits up to `timeout` for `cond` on the tap's log.
    pub fn wait_log(&self, timeout: Duration, cond: impl Fn(&TapLog) -> bool) -> bool {
        let deadline = Instant::now() + timeout;
        loop {
            if self.with_log(&cond) {
                return true;
            }
            if Instant::now() > deadline {
                return false;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

fn note_packet(log: &mut TapLog, uav: String, packet_id: u64, at_s: f64) {
    log.packets
        .entry((uav, packet_id))
        .or_insert(PacketSeen {
            first_s: at_s,
            sends: 0,
        })
        .sends += 1;
}

impl Drop for Lab {
    fn drop(&mut self) {
        if let Some((session, subs)) = self.tap.take() {
            drop(subs);
            let _ = session.close();
        }
        for (name, p) in &mut self.procs {
            if matches!(p.child.try_wait(), Ok(None)) {
                let _ = Command::new("kill")
                    .arg("-CONT")
                    .arg(p.child.id().to_string())
                    .status();
                if let Err(e) = p.child.kill() {
                    eprintln!("lab: stopping {name}: {e}");
                }
                let _ = p.child.wait();
            }
        }
    }
}

/// Posts an intent to the lab's dashboard; its id.
pub fn post_intent(dash: &DashboardAt, body: &serde_json::Value) -> anyhow::Result<String> {
    let r = avery_dashboard::client::post_json_auth(dash.addr, "/api/intents", body, &dash.token)?;
    let v = r.json();
    anyhow::ensure!(
        r.status == 200,
        "POST /api/intents {body}: {} {v}",
        r.status
    );
    Ok(v["id"].as_str().unwrap_or_default().to_string())
}

/// Waits (at most `timeout`) until the dashboard knows some drone: before that an intent cannot
/// name the fleet's drones. The error carries `uav`'s log.
pub fn wait_for_a_drone(
    lab: &Lab,
    dash: &DashboardAt,
    uav: &str,
    timeout: Duration,
) -> anyhow::Result<()> {
    let deadline = Instant::now() + timeout;
    while get(dash, "/api/fleet")
        .map(|f| f["uavs"].as_array().is_none_or(|u| u.is_empty()))
        .unwrap_or(true)
    {
        if Instant::now() >= deadline {
            bail!("{uav} never came online\n{}", lab.log_tail(uav, 20));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    Ok(())
}

/// `GET path` on the lab's dashboard, as JSON.
pub fn get(dash: &DashboardAt, path: &str) -> anyhow::Result<serde_json::Value> {
    let r = avery_dashboard::client::get_auth(dash.addr, path, &dash.token)?;
    anyhow::ensure!(r.status == 200, "GET {path}: {}", r.status);
    Ok(r.json())
}
