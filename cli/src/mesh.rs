//! The mesh processes: `avery router`, `avery agent`, `avery worker`, `avery dashboard`, and
//! `avery demo`, which runs them all on this machine.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use avery_agent::{AgentConfig, FrameSource, LinkConfig};
use avery_lut::Lut;
use avery_model::{AveryModel, ModelConfig};
use avery_uplink::{BandwidthMode, Trace};
use clap::{Args, ValueEnum};

/// Where a process finds the routers.
#[derive(Args, Clone)]
pub struct MeshArgs {
    /// Router endpoint to connect to (repeat for several).
    #[arg(long = "router", default_value = "tcp/127.0.0.1:7447")]
    routers: Vec<String>,
    /// A zenoh client configuration (e.g. router-config/agent-client.json5) instead of --router.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
}

impl MeshArgs {
    fn config(&self) -> anyhow::Result<avery_mesh::zenoh::Config> {
        Ok(match &self.zenoh_config {
            Some(p) => avery_mesh::load_config(p)?,
            None => avery_mesh::client_config(&self.routers)?,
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
        let config = ModelConfig::by_name(&self.config).with_context(|| format!("unknown --config {:?}", self.config))?;
        let paths = if self.weights.is_empty() { vec![avery_model::default_weights_path(&config.name)] } else { self.weights.clone() };
        if let Some(p) = paths.iter().find(|p| !p.exists()) {
            bail!("no weights at {}: pass --weights FILE or train them with `avery train`", p.display());
        }
        Ok(Arc::new(AveryModel::load(&config, &paths, &candle_core::Device::Cpu)?))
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
}

impl UplinkArgs {
    fn lut(&self, model: &str) -> anyhow::Result<Lut> {
        let path = self.lut.clone().unwrap_or_else(|| Lut::default_path(model));
        let lut = Lut::load(&path).with_context(|| format!("loading the LUT {}", path.display()))?;
        lut.check_model(model).with_context(|| format!("the LUT {} is for another model", path.display()))?;
        Ok(lut)
    }

    fn link(&self, lut: &Lut, seed: u64) -> anyhow::Result<LinkConfig> {
        let trace = match &self.trace {
            Some(p) => Trace::load(p)?,
            None => Trace::envelope(seed, 1200),
        };
        let bandwidth_scale = if self.bandwidth_scale == "auto" {
            lut.paper_bandwidth_scale()
        } else {
            self.bandwidth_scale.parse::<f64>().with_context(|| format!("--bandwidth-scale {:?} is not a number or `auto`", self.bandwidth_scale))?
        };
        anyhow::ensure!(self.time_scale.is_finite() && self.time_scale > 0.0, "--time-scale must be > 0");
        anyhow::ensure!(bandwidth_scale.is_finite() && bandwidth_scale > 0.0, "--bandwidth-scale must be > 0");
        Ok(LinkConfig { trace, time_scale: self.time_scale, bandwidth_scale })
    }

    fn apply(&self, cfg: &mut AgentConfig) {
        cfg.bandwidth = match self.bandwidth {
            Bandwidth::Oracle => BandwidthMode::Oracle,
            Bandwidth::Estimated => BandwidthMode::Estimated,
        };
        cfg.context_pps = self.context_pps;
        cfg.preview_px = self.preview_px;
    }
}

/// Flags of `avery router`.
#[derive(Args)]
pub struct RouterArgs {
    /// A router configuration from router-config/ (default: embedded-loopback.json5).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Listen on this endpoint instead of the file's.
    #[arg(long)]
    listen: Option<String>,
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
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
}

/// Flags of `avery worker`.
#[derive(Args)]
pub struct WorkerArgs {
    /// Worker id (default: worker-<pid>).
    #[arg(long)]
    id: Option<String>,
    #[command(flatten)]
    mesh: MeshArgs,
    #[command(flatten)]
    model: ModelArgs,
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
    #[command(flatten)]
    mesh: MeshArgs,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
}

/// Flags of `avery demo`.
#[derive(Args)]
pub struct DemoArgs {
    /// HTTP address of the dashboard.
    #[arg(long, default_value = "127.0.0.1:8080")]
    http: SocketAddr,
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
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    uplink: UplinkArgs,
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().worker_threads(2).build()?)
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
    let path = args.config.unwrap_or_else(|| avery_mesh::router_config_dir().join("embedded-loopback.json5"));
    let mut config = avery_mesh::load_config(&path)?;
    if let Some(l) = &args.listen {
        config.insert_json5("listen/endpoints", &serde_json::to_string(&[l])?).map_err(|e| anyhow::anyhow!("--listen {l}: {e}"))?;
    }
    let router = avery_mesh::Router::start(config).with_context(|| format!("starting the router from {}", path.display()))?;
    println!("router up ({}); Ctrl-C to stop", path.display());
    wait(args.duration)?;
    router.close()?;
    Ok(())
}

fn source(s: &str, seed: u64, first: u64) -> FrameSource {
    if s == "synthetic" {
        FrameSource::Synthetic { split: flood_synth::Split::Val, seed, first }
    } else {
        FrameSource::Folder(PathBuf::from(s))
    }
}

/// Runs `avery agent`.
pub fn agent(args: AgentArgs) -> anyhow::Result<()> {
    let model = args.model.load()?;
    let lut = args.uplink.lut(&model.config().name)?;
    let link = args.uplink.link(&lut, args.seed)?;
    let mut cfg = AgentConfig::new(&args.id, &args.group, source(&args.source, args.seed, 0), link);
    args.uplink.apply(&mut cfg);
    print_scales(&cfg);
    let handle = avery_agent::spawn(cfg, args.mesh.config()?, model, lut)?;
    wait(args.duration)?;
    handle.stop();
    Ok(())
}

fn print_scales(cfg: &AgentConfig) {
    println!(
        "{}: time scale {} (trace s per wall s), bandwidth scale {:.6}, bandwidth {:?}",
        cfg.id, cfg.link.time_scale, cfg.link.bandwidth_scale, cfg.bandwidth
    );
}

/// Runs `avery worker`.
pub fn worker(args: WorkerArgs) -> anyhow::Result<()> {
    let model = args.model.load()?;
    let id = args.id.unwrap_or_else(|| format!("worker-{}", std::process::id()));
    let handle = avery_worker::spawn(&id, args.mesh.config()?, model)?;
    println!("worker {id} up");
    wait(args.duration)?;
    handle.stop();
    Ok(())
}

/// Runs `avery dashboard`.
pub fn dashboard(args: DashboardArgs) -> anyhow::Result<()> {
    let rt = runtime()?;
    let config = args.mesh.config()?;
    rt.block_on(async move {
        let session = avery_mesh::zenoh::open(config).await.map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        let dash = avery_dashboard::Dashboard::start(session.clone()).await?;
        let (tx, rx) = tokio::sync::oneshot::channel();
        let duration = args.duration;
        let server = tokio::spawn(avery_dashboard::serve(dash, args.http, Some(tx), shutdown(duration)));
        if let Ok(addr) = rx.await {
            println!("dashboard: http://{addr}/");
        }
        server.await??;
        let _ = session.close().await;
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
    let port = if args.router_port == 0 { avery_mesh::free_loopback_port()? } else { args.router_port };
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let router = avery_mesh::Router::start(avery_mesh::router_config(&endpoint)?).with_context(|| format!("starting the embedded router on {endpoint}"))?;
    println!("router: {endpoint} (embedded, loopback only, no scouting)");
    let client = || avery_mesh::client_config(std::slice::from_ref(&endpoint));

    let model = args.model.load()?;
    let lut = args.uplink.lut(&model.config().name)?;
    let mut workers = Vec::new();
    for i in 0..args.workers {
        workers.push(avery_worker::spawn(&format!("worker-{}", i + 1), client()?, model.clone())?);
    }
    let groups = ["north", "north", "south"];
    let mut agents = Vec::new();
    for i in 0..args.uavs {
        let id = format!("uav-{}", i + 1);
        let link = args.uplink.link(&lut, i as u64)?;
        let mut cfg =
            AgentConfig::new(&id, groups[i % groups.len()], FrameSource::Synthetic { split: flood_synth::Split::Val, seed: 0, first: 1000 * i as u64 }, link);
        args.uplink.apply(&mut cfg);
        if i == 0 {
            print_scales(&cfg);
        }
        agents.push(avery_agent::spawn(cfg, client()?, model.clone(), lut.clone())?);
    }
    println!("{} drones (groups north, south), {} workers, model {}", args.uavs, args.workers, model.config().name);
    let sim = if args.sim_uavs > 0 {
        println!("{} simulated telemetry-only drones at {} Hz", args.sim_uavs, args.sim_hz);
        Some(avery_agent::sim::spawn_fleet(args.sim_uavs, "sim", args.sim_hz, client()?)?)
    } else {
        None
    };

    let rt = runtime()?;
    let (tx, rx) = tokio::sync::oneshot::channel();
    let dash_config = client()?;
    let http = args.http;
    let duration = args.duration;
    let (dash, server) = rt.block_on(async move {
        let session = avery_mesh::zenoh::open(dash_config).await.map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        let dash = avery_dashboard::Dashboard::start(session).await?;
        let server = tokio::spawn(avery_dashboard::serve(dash.clone(), http, Some(tx), shutdown(duration.map(|d| (d - 0.5).max(0.0)))));
        anyhow::Ok((dash, server))
    })?;
    let addr = rt.block_on(rx).context("the dashboard did not start (is the --http port free?)")?;
    println!("dashboard: http://{addr}/   (API: /api/fleet, /api/answers, /api/events)");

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
                    e.data["mask_url"].as_str().map(|u| format!(", mask {u}")).unwrap_or_default(),
                ),
                "tier_switch" => println!("tier    {}: {} -> {} at {:.3} Mbps", e.data["uav"], e.data["from"], e.data["to"], e.data["bandwidth_mbps"]),
                "no_feasible_tier" => println!("warning {}: no feasible Insight tier ({} Mbps)", e.data["uav"], e.data["bandwidth_mbps"]),
                _ => {}
            }
        }
    });

    // Wait until the drones are online and have a worker, then ask.
    let deadline = Instant::now() + Duration::from_secs(30);
    while Instant::now() < deadline
        && dash.with_state(|s| {
            s.uavs.values().filter(|u| u.online).count() < args.uavs + args.sim_uavs || s.workers.values().filter(|w| w.online).count() < args.workers
        })
    {
        std::thread::sleep(Duration::from_millis(100));
    }
    let post = |body: serde_json::Value| -> anyhow::Result<()> {
        let r = avery_dashboard::client::post_json(addr, "/api/intents", &body)?;
        let v = r.json();
        anyhow::ensure!(r.status == 200, "POST /api/intents {body}: {} {v}", r.status);
        println!(
            "intent  {} -> {}: {:?} ({})",
            v["id"].as_str().unwrap_or("?"),
            v["target"].as_str().unwrap_or("?"),
            body["prompt"].as_str().unwrap_or(""),
            v["level"].as_str().unwrap_or("?")
        );
        Ok(())
    };
    post(serde_json::json!({"target": "fleet", "prompt": "How many people are stranded on the roofs?"}))?;
    post(serde_json::json!({"target": "uav:uav-1", "prompt": "Highlight the people on the red roof", "min_rate_pps": 0.5}))?;

    let left = args.duration.map(|d| (d - started.elapsed().as_secs_f64()).max(0.0));
    wait(left)?;
    println!("stopping");
    for a in agents {
        a.stop();
    }
    for w in workers {
        w.stop();
    }
    if let Some(sim) = sim {
        sim.stop();
    }
    let _ = rt.block_on(server);
    let (answers, uavs) = dash.with_state(|s| (s.answers.len(), s.uavs.len()));
    rt.shutdown_timeout(Duration::from_secs(2));
    router.close()?;
    println!("done: {answers} answers from {uavs} drones in {:.1} s", started.elapsed().as_secs_f64());
    Ok(())
}
