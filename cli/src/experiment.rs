//! `avery experiment dynamic`: the paper's dynamic evaluation on the live mesh. One drone per
//! configuration (each adaptive controller, then each tier held static) runs the real agent on
//! the same trace at once, in step (one trace clock); an embedded router, workers and the
//! dashboard serve them over mutual TLS. The harness posts one fleet Insight intent through the
//! dashboard's API, watches answers and telemetry on the mesh as a second dashboard would, and
//! scores every answered mask against its scene's ground truth (the model never sees it).
//!
//! Time: the trace plays `--time-scale` trace seconds per wall second at the wall-time rate of
//! the trace (times the bandwidth scale), so rates (packets/s) are wall-time rates, as they
//! would be on the paper's link, and only the bandwidth's changes come faster. F_I is judged per
//! wall second over trailing windows ([`avery_uplink::rate`]).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use avery_agent::{AgentConfig, EdgePool, FrameSource, LinkConfig};
use avery_lut::{Lut, MissionGoal};
use avery_mesh::acl::{Fleet, UavEntry};
use avery_model::metrics::{Overlap, SegmentationMeter};
use avery_protocol::{keys, Message};
use avery_uplink::{BandwidthMode, Controller, Trace};
use clap::{Args, Subcommand};
use flood_synth::{scene_seed, InsightRequest, Query, Scene, SceneConfig, Split, SubjectKind};
use plotters::prelude::*;
use serde::Serialize;

use crate::controller::{Bandwidth, ControllerFlag, Goal};
use crate::mesh::LinkKind;
use crate::netns::DroneLink;
use crate::plot;

/// Subcommands of `avery experiment`.
#[derive(Subcommand)]
pub enum ExperimentCommand {
    /// The paper's dynamic evaluation on the live mesh: the adaptive controller(s) and each
    /// static tier on one trace at once; masks scored against ground truth; CSV, report.json
    /// and the paper's panels as SVG.
    Dynamic(DynamicArgs),
}

/// Flags of `avery experiment dynamic`.
#[derive(Args)]
pub struct DynamicArgs {
    /// Bandwidth trace (CSV `t_s,bandwidth_mbps`, in the paper's Mbps).
    #[arg(long)]
    trace: PathBuf,
    /// Trace seconds per wall second.
    #[arg(long, default_value_t = 10.0)]
    time_scale: f64,
    /// Mission goal of the intent.
    #[arg(long, value_enum, default_value = "accuracy")]
    goal: Goal,
    /// Minimum Insight update rate F_I of the intent, packets per second.
    #[arg(long, default_value_t = 0.5)]
    min_rate: f64,
    /// The drones' uplink.
    #[arg(long, value_enum, default_value = "model")]
    link: LinkKind,
    /// Adaptive controllers to run, one drone each (repeatable; default: alg1).
    #[arg(long = "controller", value_enum)]
    controllers: Vec<ControllerFlag>,
    /// Output folder (created).
    #[arg(long)]
    out: PathBuf,
    /// Print the summary as one JSON object.
    #[arg(long)]
    json: bool,
    /// Multiplier on the trace's rates, or `auto` to put the LUT's largest tier where
    /// LISA-7B's 2.92 MB is (so the paper's Mbps keep their meaning).
    #[arg(long, default_value = "auto")]
    bandwidth_scale: String,
    /// Where the controllers' bandwidth comes from.
    #[arg(long, value_enum, default_value = "estimated")]
    bandwidth: Bandwidth,
    /// Play only the first S seconds of the trace.
    #[arg(long)]
    trace_seconds: Option<f64>,
    /// Tail workers.
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// The trailing window F_I is judged over, wall seconds.
    #[arg(long, default_value_t = avery_uplink::rate::DEFAULT_WINDOW_S)]
    fi_window: usize,
    /// Each drone's standing Context packets per second (thinned while Insight runs).
    #[arg(long, default_value_t = 0.1)]
    context_pps: f64,
    /// Scenes in the shared frame pool (frame i is scene i mod N of flood-synth val).
    #[arg(long, default_value_t = 400)]
    frames: usize,
}

/// The Insight request every drone serves, and the query its ground truth is built from.
const PROMPT: &str = "Highlight the people";
const SUBJECT: SubjectKind = SubjectKind::People;

/// Seconds between telemetry messages of the experiment's drones (on a kernel link telemetry
/// shares the drone's uplink, so it comes once a second there).
const TELEMETRY_S: f64 = 0.25;
const KERNEL_TELEMETRY_S: f64 = 1.0;
/// Wall seconds from the drones' start to trace time 0 (they connect and get the intent).
const WARM_UP_S: f64 = 6.0;
/// Wall seconds after the trace for the last answers.
const DRAIN_S: f64 = 1.5;
/// Trailing window of the accuracy panel, wall seconds.
const ACCURACY_WINDOW_S: f64 = 30.0;

/// One configuration's drone.
struct Config {
    name: String,
    uav: String,
    controller: Controller,
    lut: Lut,
}

/// What the harness saw on the mesh, at wall seconds from trace time 0.
enum Seen {
    Answer {
        uav: String,
        frame_id: u64,
        tier: Option<String>,
        mask: Option<Vec<u8>>,
    },
    Telemetry {
        uav: String,
        tier: Option<String>,
        estimate_mbps: f64,
        intent: bool,
    },
}

/// One configuration's results (`--json`'s `configs`).
#[derive(Serialize)]
pub struct ConfigReport {
    name: String,
    avg_iou: f64,
    /// The mean of the LUT's Average IoU for the tier of each scored answer: what the tiers
    /// chosen are worth, without the luck of which scenes the drone happened to see (about
    /// 1.5-2 points either way at 70 answers).
    tier_iou: Option<f64>,
    giou: f64,
    ciou: f64,
    pps: f64,
    packets: u64,
    window_violations: u64,
    feasible_seconds: u64,
    /// Trace seconds in each tier (`none`: no tier running), from the drone's telemetry.
    tier_seconds: BTreeMap<String, f64>,
    controller: &'static str,
    uav: String,
    /// Insight packets the drone sent in the window, answered or not (in-process drones).
    sent: Option<u64>,
    /// Median of the drone's bandwidth estimate over the link's rate, in its telemetry.
    estimate_over_link: Option<f64>,
    /// Answers that carried no mask or one of the wrong size (never scored).
    unscored: u64,
}

/// `--json`'s object (also `report.json`, with the settings).
#[derive(Serialize)]
pub struct Report {
    trace: String,
    duration_s: f64,
    configs: Vec<ConfigReport>,
    plots: Vec<String>,
    time_scale: f64,
    wall_s: f64,
    goal: &'static str,
    min_rate_pps: f64,
    fi_window_s: usize,
    link: LinkKind,
    bandwidth: &'static str,
    bandwidth_scale: f64,
    prompt: &'static str,
    /// Scenes in the in-process drones' shared pool (none: each drone process renders its own).
    frame_pool: Option<usize>,
    workers: usize,
    /// With `--link kernel`: the drones' qdiscs read back once a wall second against the rate
    /// the trace set.
    qdisc: Option<QdiscCheck>,
    files: Vec<String>,
}

/// How closely the kernel's qdiscs followed the trace.
#[derive(Serialize)]
pub struct QdiscCheck {
    samples: usize,
    /// Largest `|kernel - set| / set` over the samples.
    max_relative_error: f64,
    /// Rates the trace asked for over the run, bits per second (lowest, highest).
    set_bps: (u64, u64),
    /// The drones' network namespaces (removed when the run ends).
    namespaces: Vec<String>,
}

impl LinkKind {
    fn name(self) -> &'static str {
        match self {
            LinkKind::Model => "model",
            LinkKind::Kernel => "kernel",
        }
    }
}

/// Runs `avery experiment`.
pub fn run(command: ExperimentCommand) -> anyhow::Result<()> {
    match command {
        ExperimentCommand::Dynamic(args) => dynamic(args),
    }
}

fn dynamic(args: DynamicArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.time_scale.is_finite() && args.time_scale > 0.0,
        "--time-scale must be > 0"
    );
    anyhow::ensure!(
        args.min_rate.is_finite() && args.min_rate > 0.0,
        "--min-rate must be > 0 packets per second"
    );
    anyhow::ensure!(args.workers >= 1, "--workers must be at least 1");
    anyhow::ensure!(args.frames >= 1, "--frames must be at least 1");
    anyhow::ensure!(args.fi_window >= 1, "--fi-window must be at least 1 s");
    if args.link == LinkKind::Kernel {
        crate::netns::check_kernel_link()?;
    }
    let mut trace = Trace::load(&args.trace)
        .with_context(|| format!("reading the trace {}", args.trace.display()))?;
    if let Some(s) = args.trace_seconds {
        anyhow::ensure!(s.is_finite() && s > 0.0, "--trace-seconds must be > 0");
        trace = trace.truncated(s);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;

    let model = Arc::new(
        avery_model::AveryModel::load_named("avery-tiny", &[], false, &candle_core::Device::Cpu)?.0,
    );
    let lut = Lut::load(&Lut::default_path(&model.config().name))?;
    let bandwidth_scale = crate::mesh::bandwidth_scale(&args.bandwidth_scale, &lut)?;
    let configs = configurations(&args.controllers, &lut);

    let fleet = Fleet {
        uavs: configs
            .iter()
            .map(|c| UavEntry {
                id: c.uav.clone(),
                group: "experiment".into(),
            })
            .collect(),
        workers: (0..args.workers)
            .map(|i| format!("worker-{}", i + 1))
            .collect(),
        dashboards: vec!["dashboard".into(), "harness".into()],
        ..Fleet::default()
    };
    // Kernel links exist before the router, which listens on their host ends.
    let first_rate_bps = (trace.at(0.0) * bandwidth_scale * 1e6) as u64;
    let mut links = Vec::new();
    if args.link == LinkKind::Kernel {
        let tag = std::process::id() % 100_000;
        let net = crate::netns::free_net()?;
        for i in 0..configs.len() {
            links.push(DroneLink::create(tag, net, i as u8, first_rate_bps)?);
        }
    }
    let hosts: Vec<String> = links.iter().map(|l| l.host_ip.clone()).collect();
    let namespaces: Vec<String> = links.iter().map(|l| l.ns.clone()).collect();
    let mut mesh = crate::harness::LocalMesh::start_on(&fleet, model.clone(), &hosts)?;

    // The harness watches as a second dashboard: answers stamped on arrival, telemetry when sent.
    let warm_up_s = match args.link {
        LinkKind::Model => WARM_UP_S,
        // Separate processes load the model and join first.
        LinkKind::Kernel => WARM_UP_S + 6.0,
    };
    let started = Instant::now();
    let epoch = started + Duration::from_secs_f64(warm_up_s);
    let epoch_unix_ms = avery_mesh::now_ms() + (warm_up_s * 1e3) as u64;
    let seen: Arc<Mutex<Vec<(f64, Seen)>>> = Arc::default();
    let watcher = avery_mesh::open(mesh.client("harness")?)?;
    let at = move || {
        let now = Instant::now();
        if now >= epoch {
            (now - epoch).as_secs_f64()
        } else {
            -(epoch - now).as_secs_f64()
        }
    };
    let mut watches = Vec::new();
    for key in [keys::ALL_ANSWERS, keys::ALL_TELEMETRY] {
        let seen = seen.clone();
        watches.push(watcher.subscribe(key, move |sample| {
            let item = match avery_protocol::decode(sample.payload()) {
                Ok(Message::Answer(a)) => Seen::Answer {
                    mask: avery_protocol::answer_mask(&a).and_then(Result::ok),
                    uav: a.uav,
                    frame_id: a.frame_id,
                    tier: a.tier,
                },
                Ok(Message::Telemetry(t)) => {
                    // Stamped when the drone sent it (same host, same clock): on a busy real
                    // link telemetry can wait seconds behind Insight packets.
                    let sent = (t.at_ms as f64 - epoch_unix_ms as f64) / 1e3;
                    let item = Seen::Telemetry {
                        intent: t.intent_id.is_some(),
                        uav: t.uav,
                        tier: t.tier.filter(|_| !t.no_feasible_tier),
                        estimate_mbps: t.bandwidth_mbps as f64,
                    };
                    seen.lock().expect("harness lock").push((sent, item));
                    return;
                }
                _ => return,
            };
            seen.lock().expect("harness lock").push((at(), item));
        })?);
    }

    let size = model.config().image.img_size as u32;
    let wall_s = trace.duration_s() / args.time_scale;
    let pool = Arc::new(EdgePool::synthetic(Split::Val, 0, args.frames, size));
    let drones = match args.link {
        LinkKind::Model => {
            let mut agents = Vec::with_capacity(configs.len());
            for c in &configs {
                let link = LinkConfig {
                    trace: trace.clone(),
                    time_scale: args.time_scale,
                    bandwidth_scale,
                };
                let mut cfg =
                    AgentConfig::new(&c.uav, "experiment", FrameSource::Pool(pool.clone()), link);
                cfg.bandwidth = match args.bandwidth {
                    Bandwidth::Oracle => BandwidthMode::Oracle,
                    Bandwidth::Estimated => BandwidthMode::Estimated,
                };
                cfg.context_pps = args.context_pps;
                cfg.preview_px = 0;
                cfg.controller = c.controller;
                cfg.trace_starts_at = Some(epoch);
                cfg.telemetry_interval_s = TELEMETRY_S;
                agents.push(avery_agent::spawn(
                    cfg,
                    mesh.client(&c.uav)?,
                    model.clone(),
                    c.lut.clone(),
                )?);
            }
            Drones::InProcess(agents)
        }
        LinkKind::Kernel => {
            let trace_file = args.out.join("trace.csv");
            write(&trace_file, &trace.to_csv())?;
            let logs = args.out.join("logs");
            std::fs::create_dir_all(&logs)?;
            let mut children = Children::default();
            for (i, (c, link)) in configs.iter().zip(&links).enumerate() {
                let lut_file = args.out.join(format!("lut-{}.json", c.name));
                c.lut.save(&lut_file)?;
                let child = link.spawn_agent(&crate::netns::AgentProcess {
                    id: &c.uav,
                    group: "experiment",
                    pki: mesh.pki_dir(),
                    router_port: mesh.port(),
                    seed: 0,
                    trace: &trace_file,
                    time_scale: args.time_scale,
                    bandwidth_scale,
                    bandwidth: match args.bandwidth {
                        Bandwidth::Oracle => "oracle",
                        Bandwidth::Estimated => "estimated",
                    },
                    lut: &lut_file,
                    controller: c.controller.name(),
                    context_pps: args.context_pps,
                    preview_px: 0,
                    trace_start_unix_ms: epoch_unix_ms,
                    telemetry_s: KERNEL_TELEMETRY_S,
                    survey_cell: (i, configs.len()),
                    survey_area: (crate::flight::DEFAULT_CENTRE, 2000.0),
                    duration_s: Some(warm_up_s + wall_s + DRAIN_S + 2.0),
                    log: &logs.join(format!("{}.log", c.uav)),
                })?;
                children.0.push(child);
            }
            Drones::Processes(children)
        }
    };
    mesh.wait_online(configs.len(), Duration::from_secs(60))?;
    let goal = match args.goal {
        Goal::Accuracy => MissionGoal::Accuracy,
        Goal::Throughput => MissionGoal::Throughput,
    };
    let goal_name = match goal {
        MissionGoal::Accuracy => "accuracy",
        MissionGoal::Throughput => "throughput",
    };
    mesh.post_intent(&serde_json::json!({
        "target": "fleet",
        "prompt": PROMPT,
        "level": "insight",
        "goal": goal_name,
        "min_rate_pps": args.min_rate,
    }))?;
    // Each drone says in its telemetry that it runs the intent.
    let until = Instant::now() + Duration::from_secs(15);
    for c in &configs {
        let running = || {
            seen.lock().expect("harness lock").iter().any(
                |(_, s)| matches!(s, Seen::Telemetry { uav, intent: true, .. } if uav == &c.uav),
            )
        };
        while !running() {
            anyhow::ensure!(Instant::now() < until, "{} never ran the intent", c.uav);
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    anyhow::ensure!(
        Instant::now() < epoch,
        "the drones took longer than the {warm_up_s} s warm-up to come online and run the intent"
    );

    let sent_at_start = drones.sent_at(epoch);
    let bar = indicatif::ProgressBar::new(wall_s.ceil() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} s ({eta} left)")
            .expect("a valid template"),
    );
    bar.set_message(format!(
        "{} drones on {} ({} trace s at x{}, {} link)",
        configs.len(),
        args.trace.display(),
        trace.duration_s(),
        args.time_scale,
        args.link.name()
    ));
    // The kernel's qdiscs follow the trace and are read back once a wall second.
    let shaper = (!links.is_empty()).then(|| {
        crate::netns::Shaper::start(
            std::mem::take(&mut links),
            &trace,
            args.time_scale,
            bandwidth_scale,
            epoch,
            false,
        )
    });
    let end = epoch + Duration::from_secs_f64(wall_s);
    while Instant::now() < end {
        bar.set_position((Instant::now() - epoch).as_secs());
        std::thread::sleep(Duration::from_millis(250));
    }
    let sent_at_end = drones.sent_at(Instant::now());
    std::thread::sleep(Duration::from_secs_f64(DRAIN_S));
    bar.finish_and_clear();
    drop(watches);
    let (links, qdisc_samples) = match shaper {
        Some(s) => s.stop()?,
        None => (Vec::new(), Vec::new()),
    };
    drones.stop();
    for w in std::mem::take(&mut mesh.workers) {
        w.stop();
    }
    drop(links);
    let seen = std::mem::take(&mut *seen.lock().expect("harness lock"));

    let run = Run {
        trace: &trace,
        time_scale: args.time_scale,
        bandwidth_scale,
        wall_s,
        min_rate: args.min_rate,
        fi_window: args.fi_window,
        lut: &lut,
        scene_of: match args.link {
            // In-process drones share the pool; processes render scene i for frame i.
            LinkKind::Model => pool.len() as u64,
            LinkKind::Kernel => u64::MAX,
        },
        telemetry_s: match args.link {
            LinkKind::Model => TELEMETRY_S,
            LinkKind::Kernel => KERNEL_TELEMETRY_S,
        },
        image_size: size,
    };
    let mut truth = GroundTruth::default();
    let mut scored = Vec::new();
    for (i, c) in configs.iter().enumerate() {
        scored.push(
            run.score(
                c,
                &seen,
                &mut truth,
                sent_at_end[i]
                    .zip(sent_at_start[i])
                    .map(|(e, s)| e.saturating_sub(s)),
            )?,
        );
    }
    let mut files = vec![
        write_timeline(&args.out, &run, &scored)?,
        write_answers(&args.out, &run, &scored)?,
    ];
    if !qdisc_samples.is_empty() {
        #[derive(Serialize)]
        struct QdiscRow {
            wall_s: f64,
            set_bps: u64,
            kernel_bps: u64,
        }
        let path = args.out.join("qdisc.csv");
        write_csv(
            &path,
            qdisc_samples
                .iter()
                .map(|&(wall_s, set_bps, kernel_bps)| QdiscRow {
                    wall_s,
                    set_bps,
                    kernel_bps,
                }),
        )?;
        files.push(path);
    }
    let plots = [
        plot_dynamic(&args.out.join("dynamic.svg"), &run, &scored)?,
        plot_tradeoff(&args.out.join("tradeoff.svg"), &scored)?,
    ];
    let report = Report {
        trace: args.trace.display().to_string(),
        duration_s: trace.duration_s(),
        configs: scored.into_iter().map(|s| s.report).collect(),
        plots: plots.iter().map(|p| p.display().to_string()).collect(),
        time_scale: args.time_scale,
        wall_s,
        goal: goal_name,
        min_rate_pps: args.min_rate,
        fi_window_s: args.fi_window,
        link: args.link,
        bandwidth: match args.bandwidth {
            Bandwidth::Oracle => "oracle",
            Bandwidth::Estimated => "estimated",
        },
        bandwidth_scale,
        prompt: PROMPT,
        frame_pool: (args.link == LinkKind::Model).then(|| pool.len()),
        workers: args.workers,
        qdisc: (!qdisc_samples.is_empty()).then(|| QdiscCheck {
            samples: qdisc_samples.len(),
            max_relative_error: qdisc_samples
                .iter()
                .map(|&(_, set, kernel)| (kernel as f64 - set as f64).abs() / set as f64)
                .fold(0.0, f64::max),
            set_bps: (
                qdisc_samples.iter().map(|s| s.1).min().unwrap_or(0),
                qdisc_samples.iter().map(|s| s.1).max().unwrap_or(0),
            ),
            namespaces,
        }),
        files: vec![],
    };
    let report_path = args.out.join("report.json");
    files.push(report_path.clone());
    let report = Report {
        files: files.iter().map(|p| p.display().to_string()).collect(),
        ..report
    };
    write(&report_path, &serde_json::to_string_pretty(&report)?)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table(&report);
    }
    Ok(())
}

/// The adaptive drone(s), then one per tier held static (its own one-tier LUT).
fn configurations(controllers: &[ControllerFlag], lut: &Lut) -> Vec<Config> {
    let mut adaptive: Vec<Controller> = controllers.iter().map(|&c| c.into()).collect();
    if adaptive.is_empty() {
        adaptive.push(Controller::Alg1);
    }
    adaptive.dedup();
    let several = adaptive.len() > 1;
    let mut out: Vec<Config> = adaptive
        .into_iter()
        .map(|controller| {
            let name = if several {
                format!("adaptive-{}", controller.name())
            } else {
                "adaptive".to_string()
            };
            Config {
                uav: format!("uav-{}", name.replace('_', "-")),
                name,
                controller,
                lut: lut.clone(),
            }
        })
        .collect();
    for t in &lut.tiers {
        let mut one = lut.clone();
        one.tiers.retain(|r| r.name == t.name);
        out.push(Config {
            name: t.name.clone(),
            uav: format!("uav-{}", t.name.replace('_', "-")),
            controller: Controller::Static,
            lut: one,
        });
    }
    out
}

/// The configurations' drones: agents in this process, or `avery agent` processes each in
/// its network namespace.
enum Drones {
    InProcess(Vec<avery_agent::AgentHandle>),
    Processes(Children),
}

/// Drone processes, stopped together (then killed) if they outlive the experiment.
#[derive(Default)]
struct Children(Vec<std::process::Child>);

impl Drop for Children {
    fn drop(&mut self) {
        crate::netns::stop_processes(&mut self.0, Duration::from_secs(5));
    }
}

impl Drones {
    /// Insight packets each drone has sent by `at` (waited for; known for in-process ones).
    fn sent_at(&self, at: Instant) -> Vec<Option<u64>> {
        if let Some(left) = at.checked_duration_since(Instant::now()) {
            std::thread::sleep(left);
        }
        match self {
            Drones::InProcess(agents) => agents
                .iter()
                .map(|a| Some(a.stats().insight_sent.load(Ordering::Relaxed)))
                .collect(),
            Drones::Processes(children) => children.0.iter().map(|_| None).collect(),
        }
    }

    fn stop(self) {
        match self {
            Drones::InProcess(agents) => agents.into_iter().for_each(|a| a.stop()),
            // They stop on their own `--duration`; what is left is killed.
            Drones::Processes(children) => drop(children),
        }
    }
}

/// Scenes' ground truth for the experiment's query, built once per scene.
#[derive(Default)]
struct GroundTruth {
    requests: HashMap<usize, InsightRequest>,
}

impl GroundTruth {
    fn of(&mut self, scene: usize, size: u32) -> &InsightRequest {
        self.requests.entry(scene).or_insert_with(|| {
            Scene::generate(
                scene_seed(Split::Val, 0, scene as u64),
                &SceneConfig {
                    width: size,
                    height: size,
                },
            )
            .insight_request(PROMPT.to_string(), Query::new(SUBJECT))
        })
    }
}

/// The run's clock and what judges it.
struct Run<'a> {
    trace: &'a Trace,
    time_scale: f64,
    bandwidth_scale: f64,
    wall_s: f64,
    min_rate: f64,
    fi_window: usize,
    lut: &'a Lut,
    /// Frame `i` shows scene `i % scene_of` of flood-synth val (base seed 0).
    scene_of: u64,
    /// Seconds between a drone's telemetry messages.
    telemetry_s: f64,
    /// Side of the model's frames (the ground truth's masks are built at it).
    image_size: u32,
}

/// One scored answer.
struct Scored {
    at_s: f64,
    tier: Option<String>,
    overlap: Overlap,
}

/// One configuration's answers, telemetry and totals.
struct ConfigRun {
    report: ConfigReport,
    answers: Vec<Scored>,
    /// (wall s, tier, estimate Mbps) from telemetry.
    telemetry: Vec<(f64, Option<String>, f64)>,
    delivered: Vec<u64>,
}

impl Run<'_> {
    fn seconds(&self) -> usize {
        self.wall_s.ceil() as usize
    }

    /// The (scaled) link rate at wall second `t` from trace time 0, Mbps.
    fn link_mbps(&self, t: f64) -> f64 {
        self.trace.at(t.max(0.0) * self.time_scale) * self.bandwidth_scale
    }

    /// Whether the trace let the smallest tier meet F_I through all of wall second `s`.
    fn feasible(&self, s: usize) -> bool {
        let smallest = self
            .lut
            .tiers
            .iter()
            .map(|t| t.payload_bytes_mean)
            .fold(f64::INFINITY, f64::min);
        let steps = (self.time_scale * 4.0).ceil().max(4.0) as usize;
        (0..steps).all(|j| {
            let t = s as f64 + j as f64 / steps as f64;
            avery_lut::max_rate_pps(self.link_mbps(t), smallest) >= self.min_rate
        })
    }

    fn score(
        &self,
        c: &Config,
        seen: &[(f64, Seen)],
        truth: &mut GroundTruth,
        sent: Option<u64>,
    ) -> anyhow::Result<ConfigRun> {
        let n = self.seconds();
        let in_window = |t: f64| t >= 0.0 && t < self.wall_s;
        let mut meter = SegmentationMeter::new();
        let (mut answers, mut telemetry, mut unscored) = (Vec::new(), Vec::new(), 0u64);
        let mut delivered = vec![0u64; n];
        for (t, item) in seen {
            match item {
                Seen::Answer {
                    uav,
                    frame_id,
                    tier,
                    mask,
                } if uav == &c.uav && in_window(*t) => {
                    delivered[(*t as usize).min(n - 1)] += 1;
                    let request = truth.of((*frame_id % self.scene_of) as usize, self.image_size);
                    match mask
                        .as_deref()
                        .map(|m| Overlap::of(m, &request.target, Some(&request.ignore)))
                    {
                        Some(Ok(overlap)) => {
                            meter.push_overlap(overlap);
                            answers.push(Scored {
                                at_s: *t,
                                tier: tier.clone(),
                                overlap,
                            });
                        }
                        _ => unscored += 1,
                    }
                }
                Seen::Telemetry {
                    uav,
                    tier,
                    estimate_mbps,
                    ..
                } if uav == &c.uav && in_window(*t) => {
                    telemetry.push((*t, tier.clone(), *estimate_mbps));
                }
                _ => {}
            }
        }
        // Telemetry carries its send time, and arrives in any order after a busy link.
        telemetry.sort_by(|a, b| a.0.total_cmp(&b.0));
        let feasible: Vec<bool> = (0..n).map(|s| self.feasible(s)).collect();
        let check = avery_uplink::rate::trailing_window(
            &delivered,
            &feasible,
            self.min_rate,
            self.fi_window,
        );
        let mut tier_seconds = BTreeMap::new();
        for (_, tier, _) in &telemetry {
            *tier_seconds
                .entry(tier.clone().unwrap_or_else(|| "none".into()))
                .or_insert(0.0) += self.telemetry_s * self.time_scale;
        }
        let packets = answers.len() as u64 + unscored;
        Ok(ConfigRun {
            report: ConfigReport {
                name: c.name.clone(),
                avg_iou: meter.average_iou(),
                tier_iou: {
                    let of = |a: &Scored| {
                        a.tier
                            .as_deref()
                            .and_then(|t| self.lut.tier(t))
                            .map(|t| t.avg_iou)
                    };
                    let known: Vec<f64> = answers.iter().filter_map(of).collect();
                    (!known.is_empty()).then(|| known.iter().sum::<f64>() / known.len() as f64)
                },
                giou: meter.giou(),
                ciou: meter.ciou(),
                pps: packets as f64 / self.wall_s,
                packets,
                window_violations: check.window_violations,
                feasible_seconds: check.feasible_seconds,
                tier_seconds,
                controller: c.controller.name(),
                uav: c.uav.clone(),
                sent,
                unscored,
                estimate_over_link: median(
                    telemetry
                        .iter()
                        .filter(|(_, _, e)| *e > 0.0)
                        .map(|(t, _, e)| e / self.link_mbps(*t))
                        .collect(),
                ),
            },
            answers,
            telemetry,
            delivered,
        })
    }
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    v.retain(|x| x.is_finite());
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied()
}

fn write(path: &Path, text: &str) -> anyhow::Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

fn write_csv<T: Serialize>(path: &Path, rows: impl IntoIterator<Item = T>) -> anyhow::Result<()> {
    let mut w =
        csv::Writer::from_path(path).with_context(|| format!("writing {}", path.display()))?;
    for row in rows {
        w.serialize(row)?;
    }
    w.flush()?;
    Ok(())
}

/// A row of `timeline.csv`.
#[derive(Serialize)]
struct TimelineRow<'a> {
    config: &'a str,
    wall_s: usize,
    trace_s: f64,
    link_kbps: f64,
    paper_mbps: f64,
    estimate_kbps: Option<f64>,
    tier: Option<&'a str>,
    answers: u64,
    avg_iou: Option<f64>,
}

/// `timeline.csv`: per configuration and wall second, the link, the drone's last estimate and
/// tier that second, its answers and their Average IoU.
fn write_timeline(out: &Path, run: &Run, configs: &[ConfigRun]) -> anyhow::Result<PathBuf> {
    let mut rows = Vec::new();
    for c in configs {
        for s in 0..run.seconds() {
            let t = s as f64;
            let last = c
                .telemetry
                .iter()
                .rev()
                .find(|(at, _, _)| *at < t + 1.0 && *at >= t);
            let mut m = SegmentationMeter::new();
            for a in c.answers.iter().filter(|a| a.at_s >= t && a.at_s < t + 1.0) {
                m.push_overlap(a.overlap);
            }
            rows.push(TimelineRow {
                config: &c.report.name,
                wall_s: s,
                trace_s: t * run.time_scale,
                link_kbps: run.link_mbps(t) * 1e3,
                paper_mbps: run.link_mbps(t) / run.bandwidth_scale,
                estimate_kbps: last.map(|l| l.2 * 1e3),
                tier: last.and_then(|l| l.1.as_deref()),
                answers: c.delivered[s],
                avg_iou: (m.samples() > 0).then(|| m.average_iou()),
            });
        }
    }
    let path = out.join("timeline.csv");
    write_csv(&path, rows)?;
    Ok(path)
}

/// A row of `answers.csv`.
#[derive(Serialize)]
struct AnswerRow<'a> {
    config: &'a str,
    wall_s: f64,
    trace_s: f64,
    tier: Option<&'a str>,
    intersection: u64,
    union: u64,
    iou: f64,
}

/// `answers.csv`: every scored answer.
fn write_answers(out: &Path, run: &Run, configs: &[ConfigRun]) -> anyhow::Result<PathBuf> {
    let rows = configs.iter().flat_map(|c| {
        c.answers.iter().map(|a| AnswerRow {
            config: &c.report.name,
            wall_s: a.at_s,
            trace_s: a.at_s * run.time_scale,
            tier: a.tier.as_deref(),
            intersection: a.overlap.intersection,
            union: a.overlap.union,
            iou: a.overlap.iou(),
        })
    });
    let path = out.join("answers.csv");
    write_csv(&path, rows)?;
    Ok(path)
}

const COLOURS: [RGBColor; 6] = [
    RGBColor(198, 40, 40),
    RGBColor(10, 88, 202),
    RGBColor(46, 125, 50),
    RGBColor(239, 108, 0),
    RGBColor(106, 27, 154),
    RGBColor(96, 96, 96),
];

/// The paper's figure for this run: (a) bandwidth, (b) the adaptive drones' tier, (c) Average
/// IoU and (d) Insight packets per second of every configuration over trailing windows.
fn plot_dynamic(path: &Path, run: &Run, configs: &[ConfigRun]) -> anyhow::Result<PathBuf> {
    let root = SVGBackend::new(path, (900, 1100)).into_drawing_area();
    root.fill(&WHITE).map_err(plot::err)?;
    let panels = root.split_evenly((4, 1));
    let x_end = run.wall_s * run.time_scale;
    let seconds = run.seconds();
    let to_trace = |wall: f64| wall * run.time_scale;

    // (a) bandwidth in the paper's Mbps (the link's kbps are these times the scale / 1000).
    let paper: Vec<(f64, f64)> = (0..seconds * 4)
        .map(|i| {
            let t = i as f64 / 4.0;
            (to_trace(t), run.link_mbps(t) / run.bandwidth_scale)
        })
        .collect();
    let top = paper.iter().map(|p| p.1).fold(1.0, f64::max) * 1.2;
    let mut chart = plot::panel(
        &panels[0],
        format!(
            "(a) Uplink bandwidth (paper Mbps; the link runs at x{:.5}: {:.1}-{:.1} kbps)",
            run.bandwidth_scale,
            paper.iter().map(|p| p.1).fold(f64::INFINITY, f64::min) * run.bandwidth_scale * 1e3,
            paper.iter().map(|p| p.1).fold(0.0, f64::max) * run.bandwidth_scale * 1e3
        ),
        0.0..x_end,
        0.0..top,
        50,
    )?;
    chart
        .configure_mesh()
        .y_desc("Mbps (paper)")
        .draw()
        .map_err(plot::err)?;
    plot::line(&mut chart, paper, BLACK, 2, "trace")?;
    for (i, c) in configs
        .iter()
        .enumerate()
        .filter(|(_, c)| c.report.name.starts_with("adaptive"))
    {
        let colour = COLOURS[i % COLOURS.len()];
        plot::line(
            &mut chart,
            c.telemetry
                .iter()
                .map(|(t, _, e)| (to_trace(*t), e / run.bandwidth_scale)),
            colour,
            1,
            format!("{} estimate", c.report.name),
        )?;
    }
    for t in &run.lut.tiers {
        let need =
            avery_lut::required_mbps(t.payload_bytes_mean, run.min_rate) / run.bandwidth_scale;
        if need < top {
            chart
                .draw_series(LineSeries::new(
                    [(0.0, need), (x_end, need)],
                    RGBColor(160, 160, 160).stroke_width(1),
                ))
                .map_err(plot::err)?;
        }
    }
    plot::legend(&mut chart)?;

    // (b) tier over time: 0 none, then the LUT's tiers from the smallest.
    let mut tiers: Vec<&avery_lut::TierRow> = run.lut.tiers.iter().collect();
    tiers.sort_by(|a, b| a.payload_bytes_mean.total_cmp(&b.payload_bytes_mean));
    let level = |tier: &Option<String>| -> f64 {
        tier.as_ref()
            .and_then(|t| tiers.iter().position(|r| &r.name == t))
            .map_or(0.0, |p| p as f64 + 1.0)
    };
    let names: Vec<String> = std::iter::once("none".to_string())
        .chain(tiers.iter().map(|t| t.name.clone()))
        .collect();
    let mut chart = plot::panel(
        &panels[1],
        "(b) Tier of the adaptive drone(s)",
        0.0..x_end,
        -0.5..names.len() as f64 - 0.5,
        110,
    )?;
    chart
        .configure_mesh()
        .y_labels(names.len())
        .y_label_formatter(&|y| {
            let i = y.round();
            if (y - i).abs() < 0.01 && i >= 0.0 {
                names.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .draw()
        .map_err(plot::err)?;
    for (i, c) in configs
        .iter()
        .enumerate()
        .filter(|(_, c)| c.report.name.starts_with("adaptive"))
    {
        let colour = COLOURS[i % COLOURS.len()];
        let mut steps = Vec::new();
        for (t, tier, _) in &c.telemetry {
            let y = level(tier) + 0.06 * i as f64;
            if let Some(&(_, last)) = steps.last() {
                steps.push((to_trace(*t), last));
            }
            steps.push((to_trace(*t), y));
        }
        plot::line(&mut chart, steps, colour, 2, c.report.name.clone())?;
    }
    plot::legend(&mut chart)?;

    // (c) Average IoU over a trailing window; (d) packets per second over the F_I window.
    let trailing_iou = |c: &ConfigRun, t: f64| -> Option<f64> {
        let mut m = SegmentationMeter::new();
        for a in c
            .answers
            .iter()
            .filter(|a| a.at_s <= t && a.at_s > t - ACCURACY_WINDOW_S)
        {
            m.push_overlap(a.overlap);
        }
        (m.samples() > 0).then(|| m.average_iou())
    };
    let iou_series: Vec<Vec<(f64, f64)>> = configs
        .iter()
        .map(|c| {
            (0..seconds)
                .filter_map(|s| {
                    let t = s as f64 + 1.0;
                    trailing_iou(c, t).map(|v| (to_trace(t), v))
                })
                .collect()
        })
        .collect();
    let lo = iou_series.iter().flatten().map(|p| p.1).fold(1.0, f64::min);
    let hi = iou_series.iter().flatten().map(|p| p.1).fold(0.0, f64::max);
    let mut chart = plot::panel(
        &panels[2],
        format!("(c) Average IoU over the last {ACCURACY_WINDOW_S:.0} s (wall) of answers"),
        0.0..x_end,
        (lo - 0.02).max(0.0)..(hi + 0.02).min(1.0),
        50,
    )?;
    chart
        .configure_mesh()
        .y_desc("Average IoU")
        .draw()
        .map_err(plot::err)?;
    config_lines(&mut chart, configs, iou_series, |r| {
        format!("{} ({:.4})", r.name, r.avg_iou)
    })?;
    plot::legend(&mut chart)?;

    let w = run.fi_window;
    let pps_series: Vec<Vec<(f64, f64)>> = configs
        .iter()
        .map(|c| {
            (w..=seconds)
                .map(|end| {
                    let n: u64 = c.delivered[end - w..end].iter().sum();
                    (to_trace(end as f64), n as f64 / w as f64)
                })
                .collect()
        })
        .collect();
    let top = pps_series
        .iter()
        .flatten()
        .map(|p| p.1)
        .fold(run.min_rate, f64::max)
        * 1.2;
    let mut chart = plot::panel(
        &panels[3],
        format!("(d) Insight answers per second over the last {w} s (wall); F_I dashed"),
        0.0..x_end,
        0.0..top,
        50,
    )?;
    chart
        .configure_mesh()
        .x_desc("trace time, s")
        .y_desc("packets/s")
        .draw()
        .map_err(plot::err)?;
    config_lines(&mut chart, configs, pps_series, |r| {
        format!("{} ({:.2}/s)", r.name, r.pps)
    })?;
    chart
        .draw_series(DashedLineSeries::new(
            [(0.0, run.min_rate), (x_end, run.min_rate)],
            6,
            4,
            BLACK.stroke_width(1),
        ))
        .map_err(plot::err)?;
    plot::legend(&mut chart)?;
    root.present().map_err(plot::err)?;
    Ok(path.to_path_buf())
}

/// Average IoU against packets per second, one point per configuration.
fn plot_tradeoff(path: &Path, configs: &[ConfigRun]) -> anyhow::Result<PathBuf> {
    let root = SVGBackend::new(path, (720, 460)).into_drawing_area();
    root.fill(&WHITE).map_err(plot::err)?;
    let pts: Vec<(f64, f64)> = configs
        .iter()
        .map(|c| (c.report.pps, c.report.avg_iou))
        .collect();
    let x_top = pts.iter().map(|p| p.0).fold(0.1, f64::max) * 1.25;
    let lo = pts.iter().map(|p| p.1).fold(1.0, f64::min);
    let hi = pts.iter().map(|p| p.1).fold(0.0, f64::max);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Trade-off: Average IoU against Insight throughput",
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..x_top, (lo - 0.02).max(0.0)..(hi + 0.02).min(1.0))
        .map_err(plot::err)?;
    chart
        .configure_mesh()
        .x_desc("Insight answers per second")
        .y_desc("Average IoU")
        .draw()
        .map_err(plot::err)?;
    for (i, c) in configs.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let p = (c.report.pps, c.report.avg_iou);
        chart
            .draw_series([
                Circle::new(p, 6, colour.filled()).into_dyn(),
                Text::new(
                    c.report.name.clone(),
                    (p.0, p.1),
                    ("sans-serif", 14).into_font(),
                )
                .into_dyn(),
            ])
            .map_err(plot::err)?;
    }
    root.present().map_err(plot::err)?;
    Ok(path.to_path_buf())
}

fn print_table(r: &Report) {
    println!(
        "{} ({:.0} trace s at x{} = {:.0} s wall; goal {}, F_I {} pps over {} s windows; {} link, {} bandwidth, scale x{:.5}; prompt {:?}; {})",
        r.trace,
        r.duration_s,
        r.time_scale,
        r.wall_s,
        r.goal,
        r.min_rate_pps,
        r.fi_window_s,
        r.link.name(),
        r.bandwidth,
        r.bandwidth_scale,
        r.prompt,
        r.frame_pool
            .map_or("each drone renders its own frames".to_string(), |n| format!(
                "frames from a pool of {n} scenes encoded once and shared"
            ))
    );
    println!(
        "config\tavg_iou\ttier_iou\tgiou\tciou\tpps\tpackets\twindow_violations/feasible_s\ttier_seconds"
    );
    for c in &r.configs {
        println!(
            "{}\t{:.4}\t{}\t{:.4}\t{:.4}\t{:.2}\t{}\t{}/{}\t{}",
            c.name,
            c.avg_iou,
            c.tier_iou.map_or("-".into(), |v| format!("{v:.4}")),
            c.giou,
            c.ciou,
            c.pps,
            c.packets,
            c.window_violations,
            c.feasible_seconds,
            c.tier_seconds
                .iter()
                .map(|(t, s)| format!("{t}={s:.0}"))
                .collect::<Vec<_>>()
                .join(" ")
        );
    }
    if let Some(q) = &r.qdisc {
        println!(
            "kernel qdiscs: {} readings, rates {}-{} bit/s as set, largest error {:.2}%",
            q.samples,
            q.set_bps.0,
            q.set_bps.1,
            q.max_relative_error * 100.0
        );
    }
    println!("plots: {}", r.plots.join(", "));
}

/// One line per configuration, in its colour, labelled by `label`.
fn config_lines<'a, 'b: 'a>(
    chart: &mut plot::Chart<'a, 'b>,
    configs: &[ConfigRun],
    series: Vec<Vec<(f64, f64)>>,
    label: impl Fn(&ConfigReport) -> String,
) -> anyhow::Result<()> {
    for (i, (c, points)) in configs.iter().zip(series).enumerate() {
        plot::line(
            chart,
            points,
            COLOURS[i % COLOURS.len()],
            2,
            label(&c.report),
        )?;
    }
    Ok(())
}
