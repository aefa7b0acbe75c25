//! The mesh processes: `avery router`, `avery agent`, `avery worker`, `avery dashboard`, and
//! `avery demo`, which runs them all on this machine.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use avery_agent::{AgentConfig, FrameSource, LinkConfig};
use avery_dashboard::auth::{Security, Users};
use avery_lut::Lut;
use avery_mesh::acl::{Fleet, SimulatorEntry, UavEntry};
use avery_mesh::local::LocalPki;
use avery_mesh::Transport;
use avery_model::AveryModel;
use avery_uplink::{BandwidthMode, Controller, Trace};
use clap::{Args, ValueEnum};

/// How a process proves who it is: mutual TLS with an identity of a PKI folder, or (only
/// when asked for) plain TCP.
#[derive(Args, Clone)]
pub struct TrustArgs {
    /// PKI folder (`avery pki init --dir DIR`): every link is mutual TLS as this process's identity.
    #[arg(long, env = "AVERY_PKI")]
    pki: Option<PathBuf>,
    /// Plain TCP with no authentication and no access control (prints a warning on every start).
    #[arg(long)]
    insecure: bool,
}

impl TrustArgs {
    fn transport(&self, id: &str) -> anyhow::Result<Transport> {
        match (&self.pki, self.insecure) {
            (Some(_), true) => bail!("--pki and --insecure exclude each other"),
            (Some(dir), false) => Transport::from_pki(dir, id).with_context(|| format!("the identity {id} in {}", dir.display())),
            (None, true) => {
                warn_insecure();
                Ok(Transport::InsecureTcp)
            }
            (None, false) => bail!(
                "no --pki DIR: the mesh runs over mutual TLS (make a CA and identities with `avery pki init --dir DIR`), or give --insecure for plain TCP without authentication"
            ),
        }
    }
}

/// The warning every insecure start prints.
pub fn warn_insecure() {
    eprintln!(
        "WARNING: --insecure: plain TCP with no authentication and no access control; anyone who reaches the router can read every packet and command the fleet. Use --pki DIR."
    );
}

/// Where a process finds the routers.
#[derive(Args, Clone)]
pub struct MeshArgs {
    /// Router endpoint to connect to (repeat for several; default tls/127.0.0.1:7447, or tcp/ with --insecure).
    #[arg(long = "router")]
    routers: Vec<String>,
    /// A zenoh client configuration (e.g. router-config/agent-client.json5) instead of --router;
    /// its TLS files are replaced by --pki's.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    #[command(flatten)]
    trust: TrustArgs,
}

impl MeshArgs {
    fn config(&self, id: &str) -> anyhow::Result<avery_mesh::Config> {
        let transport = self.trust.transport(id)?;
        Ok(match &self.zenoh_config {
            Some(p) => {
                let mut config = avery_mesh::load_config(p)?;
                transport
                    .apply(&mut config)
                    .with_context(|| p.display().to_string())?;
                config
            }
            None if self.routers.is_empty() => {
                avery_mesh::client_config(&[transport.loopback(7447)], &transport)?
            }
            None => avery_mesh::client_config(&self.routers, &transport)?,
        })
    }
}

/// Model weights for agents and workers.
#[derive(Args, Clone)]
pub struct ModelArgs {
    /// Model configuration.
    #[arg(long, default_value = "avery-tiny")]
    config: String,
    /// Weights (safetensors); default: the shipped built-in weights.
    #[arg(long)]
    weights: Vec<PathBuf>,
}

impl ModelArgs {
    fn load(&self) -> anyhow::Result<Arc<AveryModel>> {
        let device = candle_core::Device::Cpu;
        Ok(Arc::new(
            AveryModel::load_named(&self.config, &self.weights, false, &device)?.0,
        ))
    }
}

/// Bandwidth source flag.
#[derive(Clone, Copy, ValueEnum)]
pub enum Bandwidth {
    /// Read the trace (the paper's oracle).
    Oracle,
    /// Estimate from the drone's own transmissions.
    Estimated,
}

/// The uplink and controller settings of a drone.
#[derive(Args, Clone)]
pub struct UplinkArgs {
    /// Bandwidth trace (CSV `t_s,bandwidth_mbps`); default: a built-in seeded 8-20 Mbps trace.
    #[arg(long)]
    trace: Option<PathBuf>,
    /// Trace seconds per wall second (20 plays a 20-minute trace in one).
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Multiplier on the trace's rates, or `auto` to put the LUT's largest tier where LISA-7B's 2.92 MB is.
    #[arg(long, default_value = "auto")]
    bandwidth_scale: String,
    /// Where the controller's bandwidth comes from.
    #[arg(long, value_enum, default_value_t = Bandwidth::Estimated)]
    bandwidth: Bandwidth,
    /// LUT file; default: the measured one of the model (lut/<model>.json).
    #[arg(long)]
    lut: Option<PathBuf>,
    /// Context packets per second.
    #[arg(long, default_value_t = 1.0)]
    context_pps: f64,
    /// Preview JPEG side in pixels (0: no previews).
    #[arg(long, default_value_t = 64)]
    preview_px: u32,
    /// Which controller picks the Insight tier: the paper's Algorithm 1, or the robust one.
    #[arg(long, value_enum, default_value = "alg1")]
    controller: crate::controller::ControllerFlag,
}

impl UplinkArgs {
    fn lut(&self, model: &str) -> anyhow::Result<Lut> {
        let path = self.lut.clone().unwrap_or_else(|| Lut::default_path(model));
        let lut =
            Lut::load(&path).with_context(|| format!("loading the LUT {}", path.display()))?;
        lut.check_model(model)
            .with_context(|| format!("the LUT {} is for another model", path.display()))?;
        Ok(lut)
    }

    fn link(&self, lut: &Lut, seed: u64) -> anyhow::Result<LinkConfig> {
        let trace = match &self.trace {
            Some(p) => Trace::load(p)?,
            None => Trace::envelope(seed, 1200),
        };
        let bandwidth_scale = bandwidth_scale(&self.bandwidth_scale, lut)?;
        anyhow::ensure!(
            self.time_scale.is_finite() && self.time_scale > 0.0,
            "--time-scale must be > 0"
        );
        Ok(LinkConfig {
            trace,
            time_scale: self.time_scale,
            bandwidth_scale,
        })
    }

    fn apply(&self, cfg: &mut AgentConfig) {
        cfg.bandwidth = match self.bandwidth {
            Bandwidth::Oracle => BandwidthMode::Oracle,
            Bandwidth::Estimated => BandwidthMode::Estimated,
        };
        cfg.context_pps = self.context_pps;
        cfg.preview_px = self.preview_px;
        cfg.controller = self.controller.into();
    }
}

/// Flags of `avery router`.
#[derive(Args)]
pub struct RouterArgs {
    /// A router configuration from router-config/ (default: embedded-loopback.json5).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Listen on this endpoint instead of the file's (repeat for several).
    #[arg(long)]
    listen: Vec<String>,
    /// Connect to this router instead of the file's `connect` endpoints (repeat for several):
    /// a ground-station router's upstream.
    #[arg(long)]
    connect: Vec<String>,
    /// This router's identity in --pki (its certificate's common name).
    #[arg(long, default_value = "router")]
    id: String,
    #[command(flatten)]
    trust: TrustArgs,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
}

/// Flags of `avery agent`.
#[derive(Args)]
pub struct AgentArgs {
    /// Drone id.
    #[arg(long)]
    id: String,
    /// Drone group.
    #[arg(long, default_value = "default")]
    group: String,
    /// Frames: `synthetic` (flood-synth val scenes) or a folder of PNG/JPEG files.
    #[arg(long, default_value = "synthetic")]
    source: String,
    /// Seed of the synthetic scenes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    mesh: MeshArgs,
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    uplink: UplinkArgs,
    /// Insight packets per second at most (the link and the controller usually bind first).
    #[arg(long, default_value_t = 10.0)]
    max_insight_pps: f64,
    /// The uplink: the trace-driven link model, or a real interface (`--uplink-dev`) that
    /// something else shapes, such as `avery experiment dynamic --link kernel`'s HTB class.
    #[arg(long, value_enum, default_value = "model")]
    link: LinkKind,
    /// With `--link kernel`: the interface the drone's packets leave by (its transmit counter
    /// tells when a packet has gone; the estimator measures it).
    #[arg(long)]
    uplink_dev: Option<String>,
    /// When the trace's time 0 is, ms since the Unix epoch (drones started apart play one
    /// trace in step; default: when the agent starts).
    #[arg(long)]
    trace_start_unix_ms: Option<u64>,
    /// Seconds between telemetry messages.
    #[arg(long, default_value_t = 1.0)]
    telemetry_interval: f64,
    #[command(flatten)]
    flight: crate::flight::FlightArgs,
    #[command(flatten)]
    metrics: crate::metrics::MetricsArgs,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
}

/// Which link a drone's uplink is.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LinkKind {
    /// The agent's trace-driven link model (a token bucket in the drone's process).
    Model,
    /// A real interface shaped by the kernel (an HTB class on a veth in the drone's network namespace).
    Kernel,
}

/// `--bandwidth-scale`: a positive number, or `auto` (the LUT's largest tier where LISA-7B's
/// 2.92 MB is, [`Lut::paper_bandwidth_scale`]).
pub(crate) fn bandwidth_scale(arg: &str, lut: &Lut) -> anyhow::Result<f64> {
    let scale = if arg == "auto" {
        lut.paper_bandwidth_scale()
    } else {
        arg.parse::<f64>()
            .with_context(|| format!("--bandwidth-scale {arg:?} is not a number or `auto`"))?
    };
    anyhow::ensure!(
        scale.is_finite() && scale > 0.0,
        "--bandwidth-scale must be > 0"
    );
    Ok(scale)
}

/// The `Instant` of `unix_ms` (ms since the Unix epoch) on this process's clock.
fn instant_of_unix_ms(unix_ms: u64) -> Instant {
    let (now, now_ms) = (Instant::now(), avery_mesh::now_ms());
    if unix_ms >= now_ms {
        now + Duration::from_millis(unix_ms - now_ms)
    } else {
        now.checked_sub(Duration::from_millis(now_ms - unix_ms))
            .unwrap_or(now)
    }
}

/// Flags of `avery worker`.
#[derive(Args)]
pub struct WorkerArgs {
    /// Worker id (its identity in --pki, which the routers' access control must name).
    #[arg(long, default_value = "worker-1")]
    id: String,
    /// Packets waiting at most; past it a packet gets a busy reply and the drone sends it elsewhere.
    #[arg(long, default_value_t = 32)]
    queue: usize,
    /// Compute threads of the model (candle's matrix products and rayon's pool; default: one per
    /// core). One lets two workers share two cores without fighting over them.
    #[arg(long)]
    threads: Option<usize>,
    /// Insight packets finished together at most, from different drones (1: one at a time).
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// How long a batch waits for more packets once its first is in hand, ms.
    #[arg(long, default_value_t = 5.0)]
    batch_wait_ms: f64,
    #[command(flatten)]
    mesh: MeshArgs,
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    metrics: crate::metrics::MetricsArgs,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
}

/// Flags of `avery dashboard`.
#[derive(Args)]
pub struct DashboardArgs {
    /// HTTP address of the page and API.
    #[arg(long, default_value = "127.0.0.1:8080")]
    http: SocketAddr,
    /// The dashboard's identity in --pki (also its liveliness token, which drones ask for the standing intents).
    #[arg(long, default_value = "dashboard")]
    id: String,
    /// Directory of the history database (answers, intents, audit log, fleet events) [default: the user's data directory/avery/dashboard].
    #[arg(long, value_name = "DIR")]
    data: Option<PathBuf>,
    #[command(flatten)]
    retention: RetentionArgs,
    #[command(flatten)]
    mesh: MeshArgs,
    #[command(flatten)]
    login: LoginArgs,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
}

/// How much history the dashboard keeps.
#[derive(Args, Clone, Copy)]
pub struct RetentionArgs {
    /// Forget answers, intents, audit entries and fleet events older than this many days.
    #[arg(long, value_name = "N", default_value_t = 30, value_parser = clap::value_parser!(u32).range(1..))]
    keep_days: u32,
    /// Keep at most this many answers (the oldest go first).
    #[arg(long, value_name = "N", default_value_t = 100_000, value_parser = clap::value_parser!(u64).range(1..))]
    max_answers: u64,
}

impl RetentionArgs {
    fn retention(self) -> avery_dashboard::Retention {
        avery_dashboard::Retention::new(self.keep_days, self.max_answers)
    }
}

/// The dashboard's operators.
#[derive(Args, Clone)]
pub struct LoginArgs {
    /// Users file (`avery users add --file F ...`); without one, an operator `operator` with a generated password.
    #[arg(long)]
    users: Option<PathBuf>,
    /// Another name the dashboard is reached by (the Host header it accepts besides its own address; repeatable).
    #[arg(long = "public-host")]
    public_hosts: Vec<String>,
    /// Intents each operator may post per minute (after a burst of --intent-burst).
    #[arg(long, default_value_t = 30)]
    intents_per_minute: u32,
    /// Intents an operator may post at once before the per-minute rate applies.
    #[arg(long, default_value_t = 10)]
    intent_burst: u32,
    /// Append the audit log (who posted which intent, when, to whom) to this JSON-lines file.
    #[arg(long)]
    audit: Option<PathBuf>,
}

impl LoginArgs {
    /// The security settings, and the generated operator's password when there is no users file.
    fn security(&self, http: SocketAddr) -> anyhow::Result<(Security, Option<(String, String)>)> {
        let (users, generated) = match &self.users {
            Some(p) => (
                Users::load(p).with_context(|| format!("the users file {}", p.display()))?,
                None,
            ),
            None => {
                let (users, password) = Users::generated_operator("operator");
                (users, Some(("operator".to_string(), password)))
            }
        };
        let mut security = Security::new(users, http);
        for h in &self.public_hosts {
            security = security.with_host(h);
        }
        security = security.with_intent_rate(self.intents_per_minute, self.intent_burst);
        if let Some(p) = &self.audit {
            security = security.with_audit_file(p);
        }
        Ok((security, generated))
    }
}

/// Flags of `avery demo`.
#[derive(Args)]
pub struct DemoArgs {
    /// HTTP address of the dashboard.
    #[arg(long, default_value = "127.0.0.1:8080")]
    http: SocketAddr,
    /// Directory of the dashboard's history database [default: a temporary one, removed at exit].
    #[arg(long, value_name = "DIR")]
    data: Option<PathBuf>,
    #[command(flatten)]
    retention: RetentionArgs,
    /// Port of the embedded router on 127.0.0.1 (0: any free port).
    #[arg(long, default_value_t = 7447)]
    router_port: u16,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
    /// Simulated drones.
    #[arg(long, default_value_t = 3)]
    uavs: usize,
    /// Tail workers.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Extra telemetry-only simulated drones (dashboard load; no camera or model).
    #[arg(long, default_value_t = 0)]
    sim_uavs: usize,
    /// Telemetry rate of each simulated drone, Hz.
    #[arg(long, default_value_t = 1.0)]
    sim_hz: f64,
    /// Centre of the area the fleet surveys (each drone, simulated ones too, flies one cell of
    /// it), `LAT,LON`.
    #[arg(long, default_value = crate::flight::DEFAULT_CENTRE, value_name = "LAT,LON")]
    survey_centre: String,
    /// Side of that square area, metres.
    #[arg(long, default_value_t = 2000.0)]
    survey_side_m: f64,
    /// Plain TCP with no authentication and no access control, instead of a throwaway CA (warns).
    #[arg(long)]
    insecure: bool,
    /// The drones' uplinks: the link model in this process, or (root) each drone an `avery
    /// agent` process in its own network namespace behind a veth that HTB shapes to its trace.
    #[arg(long, value_enum, default_value = "model")]
    link: LinkKind,
    #[command(flatten)]
    login: LoginArgs,
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    uplink: UplinkArgs,
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .worker_threads(2)
        .build()?)
}

/// Waits for Ctrl-C or the duration.
fn wait(duration: Option<f64>) -> anyhow::Result<()> {
    let (tx, rx) = std::sync::mpsc::channel::<()>();
    let rt = runtime()?;
    rt.spawn(async move {
        let _ = tokio::signal::ctrl_c().await;
        let _ = tx.send(());
    });
    match duration {
        Some(s) => {
            anyhow::ensure!(s.is_finite() && s >= 0.0, "--duration must be >= 0 seconds");
            let _ = rx.recv_timeout(Duration::from_secs_f64(s));
        }
        None => {
            let _ = rx.recv();
        }
    }
    rt.shutdown_background();
    Ok(())
}

/// Runs `avery router`.
pub fn router(args: RouterArgs) -> anyhow::Result<()> {
    let path = args
        .config
        .unwrap_or_else(|| avery_mesh::router_config_dir().join("embedded-loopback.json5"));
    let mut config = avery_mesh::load_config(&path)?;
    if !args.listen.is_empty() {
        config
            .set("listen/endpoints", &serde_json::to_string(&args.listen)?)
            .map_err(|e| anyhow::anyhow!("--listen {:?}: {e}", args.listen))?;
    }
    if !args.connect.is_empty() {
        config
            .set("connect/endpoints", &serde_json::to_string(&args.connect)?)
            .map_err(|e| anyhow::anyhow!("--connect {:?}: {e}", args.connect))?;
    }
    args.trust
        .transport(&args.id)?
        .apply(&mut config)
        .with_context(|| path.display().to_string())?;
    let router = avery_mesh::Router::start(config)
        .with_context(|| format!("starting the router from {}", path.display()))?;
    println!("router up ({}); Ctrl-C to stop", path.display());
    wait(args.duration)?;
    router.close()?;
    Ok(())
}

fn source(s: &str, seed: u64, first: u64) -> FrameSource {
    if s == "synthetic" {
        FrameSource::Synthetic {
            split: flood_synth::Split::Val,
            seed,
            first,
        }
    } else {
        FrameSource::Folder(PathBuf::from(s))
    }
}

/// The demo's drones as `avery agent` processes, each in its network namespace behind its
/// shaped veth (`--link kernel`), with what they need on disk.
struct KernelDrones {
    children: Vec<std::process::Child>,
    shapers: Vec<crate::netns::Shaper>,
    _files: tempfile::TempDir,
}

fn kernel_drones(
    args: &DemoArgs,
    fleet: &Fleet,
    links: Vec<(crate::netns::DroneLink, LinkConfig)>,
    pki: &LocalPki,
    port: u16,
    lut: &Lut,
) -> anyhow::Result<KernelDrones> {
    let files = tempfile::Builder::new().prefix("avery-demo-").tempdir()?;
    let lut_file = files.path().join("lut.json");
    lut.save(&lut_file)?;
    let epoch = Instant::now();
    let epoch_unix_ms = avery_mesh::now_ms();
    let mut drones = KernelDrones {
        children: Vec::new(),
        shapers: Vec::new(),
        _files: files,
    };
    let cells = fleet.uavs.len() + args.sim_uavs;
    let (real_cells, _) = crate::flight::fleet_cells(fleet.uavs.len(), args.sim_uavs);
    for (i, ((link, cfg), uav)) in links.into_iter().zip(&fleet.uavs).enumerate() {
        let trace_file = drones._files.path().join(format!("{}-trace.csv", uav.id));
        std::fs::write(&trace_file, cfg.trace.to_csv())?;
        let log = drones._files.path().join(format!("{}.log", uav.id));
        let child = link.spawn_agent(&crate::netns::AgentProcess {
            id: &uav.id,
            group: &uav.group,
            pki: pki.dir(),
            router_port: port,
            seed: drones.children.len() as u64,
            trace: &trace_file,
            time_scale: cfg.time_scale,
            bandwidth_scale: cfg.bandwidth_scale,
            bandwidth: match args.uplink.bandwidth {
                Bandwidth::Oracle => "oracle",
                Bandwidth::Estimated => "estimated",
            },
            lut: &lut_file,
            controller: Controller::from(args.uplink.controller).name(),
            context_pps: args.uplink.context_pps,
            preview_px: args.uplink.preview_px,
            trace_start_unix_ms: epoch_unix_ms,
            telemetry_s: 1.0,
            survey_cell: (real_cells[i], cells),
            survey_area: (&args.survey_centre, args.survey_side_m),
            duration_s: args.duration,
            log: &log,
        })?;
        println!(
            "{}: its own network namespace {}, uplink {} shaped by HTB to its trace ({:.1}-{:.1} kbit/s; paper {:.1}-{:.1} Mbps); log {}",
            uav.id,
            link.ns,
            link.device,
            cfg.trace.samples().iter().map(|s| s.1).fold(f64::INFINITY, f64::min) * cfg.bandwidth_scale * 1e3,
            cfg.trace.samples().iter().map(|s| s.1).fold(0.0, f64::max) * cfg.bandwidth_scale * 1e3,
            cfg.trace.samples().iter().map(|s| s.1).fold(f64::INFINITY, f64::min),
            cfg.trace.samples().iter().map(|s| s.1).fold(0.0, f64::max),
            log.display()
        );
        drones.children.push(child);
        drones.shapers.push(crate::netns::Shaper::start(
            vec![link],
            &cfg.trace,
            cfg.time_scale,
            cfg.bandwidth_scale,
            epoch,
            true,
        ));
    }
    Ok(drones)
}

impl KernelDrones {
    /// Stops the shaping (the links open up), then the drones, then their namespaces.
    fn stop(mut self) -> anyhow::Result<()> {
        let mut links = Vec::new();
        for s in std::mem::take(&mut self.shapers) {
            links.extend(s.stop()?.0);
        }
        self.kill();
        drop(links);
        Ok(())
    }

    fn kill(&mut self) {
        crate::netns::stop_processes(&mut self.children, Duration::from_secs(5));
    }
}

/// Dropped on an error: the drones die before their namespaces go (the shapers' own drop).
impl Drop for KernelDrones {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Runs `avery agent`.
pub fn agent(args: AgentArgs) -> anyhow::Result<()> {
    args.metrics.check()?;
    let model = args.model.load()?;
    let lut = args.uplink.lut(&model.config().name)?;
    let link = args.uplink.link(&lut, args.seed)?;
    let mut cfg = AgentConfig::new(
        &args.id,
        &args.group,
        source(&args.source, args.seed, 0),
        link,
    );
    args.uplink.apply(&mut cfg);
    cfg.max_insight_pps = args.max_insight_pps;
    cfg.trace_starts_at = args.trace_start_unix_ms.map(instant_of_unix_ms);
    anyhow::ensure!(
        args.telemetry_interval.is_finite() && args.telemetry_interval > 0.0,
        "--telemetry-interval must be > 0 seconds"
    );
    cfg.telemetry_interval_s = args.telemetry_interval;
    cfg.flight = args.flight.plan(&args.id)?;
    cfg.uplink_device = match (args.link, args.uplink_dev) {
        (LinkKind::Kernel, Some(dev)) => Some(dev),
        (LinkKind::Kernel, None) => {
            anyhow::bail!(
                "--link kernel needs --uplink-dev DEV, the interface the packets leave by"
            )
        }
        (LinkKind::Model, Some(_)) => anyhow::bail!("--uplink-dev is for --link kernel"),
        (LinkKind::Model, None) => None,
    };
    print_scales(&cfg);
    let handle = avery_agent::spawn(cfg, args.mesh.config(&args.id)?, model, lut)?;
    let metrics = args.metrics.serve(handle.metrics())?;
    wait(args.duration)?;
    drop(metrics);
    handle.stop();
    Ok(())
}

fn print_scales(cfg: &AgentConfig) {
    println!(
        "{}: time scale {} (trace s per wall s), bandwidth scale {:.6}, bandwidth {:?}",
        cfg.id, cfg.link.time_scale, cfg.link.bandwidth_scale, cfg.bandwidth
    );
}

/// Holds the model's compute to `threads` (before anything computes): candle sizes its matrix
/// products by `RAYON_NUM_THREADS` and its other kernels run on rayon's global pool. Returns the
/// number in force.
pub(crate) fn compute_threads(threads: Option<usize>) -> anyhow::Result<usize> {
    let Some(n) = threads else {
        return Ok(rayon::current_num_threads());
    };
    anyhow::ensure!(n >= 1, "--threads must be at least 1");
    // Read by candle on every matrix product; set before any thread of ours starts.
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
        .map_err(|e| anyhow::anyhow!("--threads {n}: {e}"))?;
    Ok(n)
}

/// Worker `id`'s settings with batches of up to `batch` waiting `wait_ms` (checked here, so a
/// bad flag is refused before anything starts).
pub(crate) fn batching(
    id: &str,
    batch: usize,
    wait_ms: f64,
) -> anyhow::Result<avery_worker::WorkerConfig> {
    anyhow::ensure!(
        (1..=avery_worker::MAX_BATCH).contains(&batch),
        "--batch {batch}: a batch holds 1 to {} packets",
        avery_worker::MAX_BATCH
    );
    anyhow::ensure!(
        wait_ms.is_finite() && (0.0..=1000.0).contains(&wait_ms),
        "--batch-wait-ms {wait_ms}: 0 to 1000"
    );
    Ok(avery_worker::WorkerConfig {
        max_batch: batch,
        batch_wait: Duration::from_secs_f64(wait_ms / 1e3),
        ..avery_worker::WorkerConfig::new(id)
    })
}

/// Runs `avery worker`.
pub fn worker(args: WorkerArgs) -> anyhow::Result<()> {
    args.metrics.check()?;
    let threads = compute_threads(args.threads)?;
    let model = args.model.load()?;
    let id = args.id;
    let config = avery_worker::WorkerConfig {
        queue: args.queue,
        ..batching(&id, args.batch, args.batch_wait_ms)?
    };
    let handle = avery_worker::spawn_with(config, args.mesh.config(&id)?, model)?;
    println!(
        "worker {id} up (compute threads: {threads}, batches of up to {} waiting {} ms)",
        args.batch, args.batch_wait_ms
    );
    let metrics = args.metrics.serve(handle.metrics())?;
    wait(args.duration)?;
    drop(metrics);
    handle.stop();
    Ok(())
}

/// Runs `avery dashboard`.
pub fn dashboard(args: DashboardArgs) -> anyhow::Result<()> {
    let rt = runtime()?;
    let config = args.mesh.config(&args.id)?;
    let (security, generated) = args.login.security(args.http)?;
    let data = match &args.data {
        Some(d) => d.clone(),
        None => avery_dashboard::Store::default_dir()?,
    };
    let store = avery_dashboard::Store::open(&data, args.retention.retention())?;
    println!("dashboard data: {}", data.display());
    rt.block_on(async move {
        let session = avery_mesh::Mesh::open(config)?;
        let dash = avery_dashboard::Dashboard::start(session.clone(), &args.id, store).await?;
        let (tx, rx) = tokio::sync::oneshot::channel();
        let duration = args.duration;
        let server = tokio::spawn(avery_dashboard::serve(
            dash.clone(),
            security,
            args.http,
            Some(tx),
            shutdown(duration),
        ));
        if let Ok(addr) = rx.await {
            println!("dashboard: http://{addr}/");
            if let Some((user, password)) = &generated {
                println!("login: {user} {password}");
            }
        }
        let served = server.await?;
        // Everything queued reaches the disk before the process ends.
        dash.close().await?;
        let _ = session.close();
        served?;
        anyhow::Ok(())
    })
}

async fn shutdown(duration: Option<f64>) {
    match duration {
        Some(s) => {
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_secs_f64(s.max(0.0))) => {}
                _ = tokio::signal::ctrl_c() => {}
            }
        }
        None => {
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

/// Runs `avery demo`: the whole mesh on this machine.
pub fn demo(args: DemoArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let port = if args.router_port == 0 {
        avery_mesh::free_loopback_port()?
    } else {
        args.router_port
    };
    let groups = ["north", "north", "south"];
    let fleet = Fleet {
        uavs: (0..args.uavs)
            .map(|i| UavEntry {
                id: format!("uav-{}", i + 1),
                group: groups[i % groups.len()].into(),
            })
            .collect(),
        workers: (0..args.workers)
            .map(|i| format!("worker-{}", i + 1))
            .collect(),
        dashboards: vec!["dashboard".into()],
        simulators: if args.sim_uavs > 0 {
            vec![SimulatorEntry {
                id: "sim".into(),
                prefix: "sim".into(),
                group: "sim".into(),
            }]
        } else {
            Vec::new()
        },
        ..Fleet::default()
    };
    // Kernel links exist before the router, which listens on their host ends too.
    let model = args.model.load()?;
    let lut = args.uplink.lut(&model.config().name)?;
    let mut links = Vec::new();
    if args.link == LinkKind::Kernel {
        anyhow::ensure!(
            !args.insecure,
            "--link kernel reaches the router beyond loopback, so only over mutual TLS: drop --insecure"
        );
        crate::netns::check_kernel_link()?;
        let (tag, net) = (std::process::id() % 100_000, crate::netns::free_net()?);
        for i in 0..fleet.uavs.len() {
            let link = args.uplink.link(&lut, i as u64)?;
            let first_bps = (link.trace.at(0.0) * link.bandwidth_scale * 1e6) as u64;
            links.push((
                crate::netns::DroneLink::create(tag, net, i as u8, first_bps)?,
                link,
            ));
        }
    }
    let hosts: Vec<String> = links.iter().map(|(l, _)| l.host_ip.clone()).collect();
    // A throwaway CA and every identity, removed when the demo ends.
    let local = if args.insecure {
        warn_insecure();
        None
    } else {
        Some(
            LocalPki::with_router_names(fleet.clone(), &hosts)
                .context("making the demo's throwaway PKI")?,
        )
    };
    let transport = |id: &str| -> anyhow::Result<Transport> {
        Ok(match &local {
            Some(l) => l.transport(id)?,
            None => Transport::InsecureTcp,
        })
    };
    let endpoint = transport("router")?.loopback(port);
    let mut router_config = match &local {
        Some(l) => l.router_config(&endpoint)?,
        None => avery_mesh::router_config(&endpoint, &Transport::InsecureTcp, None)?,
    };
    if !hosts.is_empty() {
        let endpoints: Vec<String> = std::iter::once(endpoint.clone())
            .chain(hosts.iter().map(|h| format!("tls/{h}:{port}")))
            .collect();
        router_config.set("listen/endpoints", &serde_json::to_string(&endpoints)?)?;
    }
    let router = avery_mesh::Router::start(router_config)
        .with_context(|| format!("starting the embedded router on {endpoint}"))?;
    match &local {
        Some(l) => {
            println!("router: {endpoint} (embedded, loopback only, mutual TLS, access control for {} members)", fleet.identities().len());
            println!("pki: {}", l.dir().display());
        }
        None => println!(
            "router: {endpoint} (embedded, loopback only, INSECURE: no TLS, no access control)"
        ),
    }
    let client = |id: &str| {
        avery_mesh::client_config(std::slice::from_ref(&endpoint), &transport(id)?)
            .map_err(anyhow::Error::from)
    };

    let mut workers = Vec::new();
    for id in &fleet.workers {
        workers.push(avery_worker::spawn(id, client(id)?, model.clone())?);
    }
    let mut agents = Vec::new();
    let kernel = match &local {
        Some(pki) if !links.is_empty() => Some(kernel_drones(
            &args,
            &fleet,
            std::mem::take(&mut links),
            pki,
            port,
            &lut,
        )?),
        _ => None,
    };
    let (real_cells, sim_cells) = crate::flight::fleet_cells(fleet.uavs.len(), args.sim_uavs);
    for (i, uav) in fleet.uavs.iter().enumerate().filter(|_| kernel.is_none()) {
        let link = args.uplink.link(&lut, i as u64)?;
        let mut cfg = AgentConfig::new(
            &uav.id,
            &uav.group,
            FrameSource::Synthetic {
                split: flood_synth::Split::Val,
                seed: 0,
                first: 1000 * i as u64,
            },
            link,
        );
        args.uplink.apply(&mut cfg);
        cfg.flight = crate::flight::survey_plan(
            &args.survey_centre,
            args.survey_side_m,
            real_cells[i],
            fleet.uavs.len() + args.sim_uavs,
        )?;
        if i == 0 {
            print_scales(&cfg);
        }
        agents.push(avery_agent::spawn(
            cfg,
            client(&uav.id)?,
            model.clone(),
            lut.clone(),
        )?);
    }
    println!(
        "{} drones (groups north, south), {} workers, model {}",
        args.uavs,
        args.workers,
        model.config().name
    );
    let sim = if args.sim_uavs > 0 {
        println!(
            "{} simulated telemetry-only drones at {} Hz",
            args.sim_uavs, args.sim_hz
        );
        let area = avery_flight::SurveyArea::parse(&args.survey_centre, args.survey_side_m)?;
        Some(avery_agent::sim::spawn_fleet(
            args.sim_uavs,
            "sim",
            args.sim_hz,
            Some((area, sim_cells, fleet.uavs.len() + args.sim_uavs)),
            client("sim")?,
        )?)
    } else {
        None
    };

    let rt = runtime()?;
    let (tx, rx) = tokio::sync::oneshot::channel();
    let dash_config = client("dashboard")?;
    let http = args.http;
    let duration = args.duration;
    let (security, generated) = args.login.security(http)?;
    let store = match &args.data {
        Some(d) => avery_dashboard::Store::open(d, args.retention.retention())?,
        None => avery_dashboard::Store::temporary(args.retention.retention())?,
    };
    if let Some(p) = store.path() {
        println!(
            "dashboard data: {}{}",
            p.display(),
            if args.data.is_none() {
                " (temporary)"
            } else {
                ""
            }
        );
    }
    let (dash, server) = rt.block_on(async move {
        let session = avery_mesh::Mesh::open(dash_config)?;
        let dash = avery_dashboard::Dashboard::start(session, "dashboard", store).await?;
        let server = tokio::spawn(avery_dashboard::serve(
            dash.clone(),
            security,
            http,
            Some(tx),
            shutdown(duration.map(|d| (d - 0.5).max(0.0))),
        ));
        anyhow::Ok((dash, server))
    })?;
    let addr = rt
        .block_on(rx)
        .context("the dashboard did not start (is the --http port free?)")?;
    println!("dashboard: http://{addr}/   (API: /api/fleet, /api/answers, /api/events)");
    let token = match &generated {
        Some((user, password)) => {
            println!("login: {user} {password}");
            avery_dashboard::client::login(addr, user, password)
                .context("logging in to the dashboard")?
        }
        None => bail!("the demo posts its intents as the generated operator: give no --users file"),
    };

    // Print answers as they arrive.
    let mut events = dash.subscribe();
    rt.spawn(async move {
        while let Ok(e) = events.recv().await {
            match e.kind {
                "answer" => println!(
                    "answer  {} <- {}: {} [{}{}]",
                    e.data["uav"].as_str().unwrap_or("?"),
                    e.data["worker"].as_str().unwrap_or("?"),
                    e.data["text"].as_str().unwrap_or(""),
                    e.data["kind"].as_str().unwrap_or(""),
                    e.data["mask_url"]
                        .as_str()
                        .map(|u| format!(", mask {u}"))
                        .unwrap_or_default(),
                ),
                "tier_switch" => println!(
                    "tier    {}: {} -> {} at {:.3} Mbps",
                    e.data["uav"], e.data["from"], e.data["to"], e.data["bandwidth_mbps"]
                ),
                "no_feasible_tier" => println!(
                    "warning {}: no feasible Insight tier ({} Mbps)",
                    e.data["uav"], e.data["bandwidth_mbps"]
                ),
                _ => {}
            }
        }
    });

    // Wait until the drones are online and have a worker, then ask.
    let deadline = Instant::now() + Duration::from_secs(30);
    while Instant::now() < deadline
        && dash.with_state(|s| {
            s.uavs.values().filter(|u| u.online).count() < args.uavs + args.sim_uavs
                || s.workers.values().filter(|w| w.online).count() < args.workers
        })
    {
        std::thread::sleep(Duration::from_millis(100));
    }
    let post = |body: serde_json::Value| -> anyhow::Result<()> {
        let r = avery_dashboard::client::post_json_auth(addr, "/api/intents", &body, &token)?;
        let v = r.json();
        anyhow::ensure!(
            r.status == 200,
            "POST /api/intents {body}: {} {v}",
            r.status
        );
        println!(
            "intent  {} -> {}: {:?} ({})",
            v["id"].as_str().unwrap_or("?"),
            v["target"].as_str().unwrap_or("?"),
            body["prompt"].as_str().unwrap_or(""),
            v["level"].as_str().unwrap_or("?")
        );
        Ok(())
    };
    post(
        serde_json::json!({"target": "fleet", "prompt": "How many people are stranded on the roofs?"}),
    )?;
    post(
        serde_json::json!({"target": "uav:uav-1", "prompt": "Highlight the people on the red roof", "min_rate_pps": 0.5}),
    )?;

    let left = args
        .duration
        .map(|d| (d - started.elapsed().as_secs_f64()).max(0.0));
    wait(left)?;
    println!("stopping");
    for a in agents {
        a.stop();
    }
    if let Some(k) = kernel {
        k.stop()?;
    }
    for w in workers {
        w.stop();
    }
    if let Some(sim) = sim {
        sim.stop();
    }
    let _ = rt.block_on(server);
    // Commits what is queued and closes the store (a temporary one is removed).
    if let Err(e) = rt.block_on(dash.close()) {
        eprintln!("dashboard store: {e}");
    }
    let (answers, uavs) = dash.with_state(|s| (s.answers.len(), s.uavs.len()));
    rt.shutdown_timeout(Duration::from_secs(2));
    router.close()?;
    println!(
        "done: {answers} answers from {uavs} drones in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batch_flags_out_of_range_are_refused_before_anything_starts() {
        let ok = batching("worker-1", 8, 5.0).unwrap();
        assert_eq!((ok.max_batch, ok.batch_wait), (8, Duration::from_millis(5)));
        assert_eq!(batching("worker-1", 1, 0.0).unwrap().max_batch, 1);
        for (batch, wait) in [
            (0, 5.0),
            (avery_worker::MAX_BATCH + 1, 5.0),
            (4, -1.0),
            (4, f64::NAN),
            (4, 2000.0),
        ] {
            let e = batching("worker-1", batch, wait).unwrap_err().to_string();
            assert!(e.starts_with("--batch"), "{batch} {wait}: {e}");
        }
    }
}
