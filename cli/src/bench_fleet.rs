//! `avery bench fleet`: N drones running the real agent code (controller, packets, link, mesh)
//! and W workers in this process, an embedded router, and the dashboard on loopback, all over
//! mutual TLS with access control for this fleet. The drones share one pool of frames whose edge
//! results are computed once (`FrameSource::Pool`), so 100 of them fit on 2 cores; the output
//! says so. Measures how long a fleet intent takes from the dashboard's POST to each drone (its
//! session receiving it, and its control thread applying it), and,
//! with every drone streaming Insight, answers per second, answer latency (link time excluded)
//! and each worker's busy share. Not a test: it prints what it measured.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use avery_agent::{AgentConfig, EdgePool, FrameSource, LinkConfig};
use avery_mesh::acl::{Fleet, UavEntry};
use avery_uplink::Trace;
use serde::Serialize;

#[derive(Serialize)]
struct Millis {
    p50: f64,
    p99: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    max: Option<f64>,
}

#[derive(Serialize)]
struct Report {
    uavs: usize,
    workers: usize,
    /// From the POST to each drone's mesh session receiving the intent.
    fanout_ms: Millis,
    /// From the POST to each drone's control thread applying it (it waits for the frame in hand).
    fanout_applied_ms: Millis,
    answers_per_s: f64,
    /// Answers per CPU-second of the workers' compute threads: how the workers scale apart
    /// from what the rest of the fleet takes from the same cores.
    answers_per_worker_cpu_s: f64,
    e2e_ms: Millis,
    worker_busy: Vec<f64>,
    /// The router runs inside this process: its CPU cannot be told from the drones'.
    router_cpu_s: Option<f64>,
    process_cpu_s: f64,
    /// The same CPU over the window by thread: each worker's compute thread, Zenoh's runtime
    /// (the router and every session share it), the drones' control and uplink threads, and
    /// the rest (the dashboard, the bench).
    cpu_s_by_thread: ThreadCpu,
    compute_threads: usize,
    /// The niceness the drones' and workers' threads ran at, and how many threads that was.
    nice: i32,
    reniced_threads: usize,
    frame_pool: usize,
    fanout_rounds: usize,
    seconds: f64,
    /// Each worker's largest batch, its wait, and the mean batch it made in the window.
    batch: usize,
    batch_wait_ms: f64,
    mean_batch: f64,
    /// Counts over the window that say where the workers' time went.
    window: Window,
    /// With two or more workers: one worker against all of them, in alternating windows of
    /// this run (absent with one worker or `--scaling-rounds 0`).
    #[serde(skip_serializing_if = "Option::is_none")]
    scaling: Option<Comparison>,
    /// With `--batch` above 1: every worker at batch 1 against `--batch`, the same way (absent
    /// at batch 1 or `--batch-rounds 0`).
    #[serde(skip_serializing_if = "Option::is_none")]
    batching: Option<Comparison>,
}

/// Two setups of the workers measured in alternating windows of one run, so that the
/// machine's own drift (a shared, noisy host) falls on both sides of each ratio: one worker
/// against all of them (`scaling`), batch 1 against `--batch` (`batching`).
#[derive(Serialize)]
struct Comparison {
    /// What each side is: the baseline, then the setup measured against it.
    sides: [String; 2],
    rounds: usize,
    /// Each window's length, after [`SETTLE`] for the drones to find the workers' new setup.
    seconds: f64,
    /// Each side's windows.
    answers_per_s: [Vec<f64>; 2],
    /// Each round's second window over the first.
    ratios: Vec<f64>,
    ratio_median: f64,
    /// The mean of the second side's windows over that of the first's.
    ratio_of_means: f64,
    /// The running workers' mean busy share, each side.
    worker_busy: [f64; 2],
    /// Answers per CPU-second of the running workers' compute threads, each side.
    answers_per_worker_cpu_s: [f64; 2],
    /// Packets per worker call (a batch), each side.
    mean_batch: [f64; 2],
}

/// How long the drones get to settle after workers stop or start: a stopped worker's packets
/// go to another after the dispatcher's grace (1 s) or their deadline, and the drones' windows
/// grow back within a few answers.
const SETTLE: Duration = Duration::from_secs(3);

/// Counts over the throughput window, summed over the drones or the workers.
#[derive(Serialize, Default, Clone, Copy)]
struct Window {
    insight_sent: u64,
    context_sent: u64,
    answers: u64,
    duplicate_answers: u64,
    redispatched: u64,
    deadlines_missed: u64,
    busy_replies: u64,
    worker_answered: u64,
    worker_expired: u64,
    worker_busy_refusals: u64,
}

impl Window {
    fn read(agents: &[avery_agent::AgentHandle], workers: &[avery_worker::WorkerHandle]) -> Self {
        let mut w = Window::default();
        for a in agents {
            let s = a.stats();
            w.insight_sent += s.insight_sent.load(Ordering::Relaxed);
            w.context_sent += s.context_sent.load(Ordering::Relaxed);
            w.answers += s.answers.load(Ordering::Relaxed);
            w.duplicate_answers += s.duplicate_answers.load(Ordering::Relaxed);
            w.redispatched += s.redispatched.load(Ordering::Relaxed);
            w.deadlines_missed += s.deadlines_missed.load(Ordering::Relaxed);
            w.busy_replies += s.busy_replies.load(Ordering::Relaxed);
        }
        for k in workers {
            let s = k.stats();
            w.worker_answered += s.processed.load(Ordering::Relaxed);
            w.worker_expired += s.expired.load(Ordering::Relaxed);
            w.worker_busy_refusals += s.busy_refusals.load(Ordering::Relaxed);
        }
        w
    }

    fn since(self, o: Self) -> Self {
        Window {
            insight_sent: self.insight_sent - o.insight_sent,
            context_sent: self.context_sent - o.context_sent,
            answers: self.answers - o.answers,
            duplicate_answers: self.duplicate_answers - o.duplicate_answers,
            redispatched: self.redispatched - o.redispatched,
            deadlines_missed: self.deadlines_missed - o.deadlines_missed,
            busy_replies: self.busy_replies - o.busy_replies,
            worker_answered: self.worker_answered - o.worker_answered,
            worker_expired: self.worker_expired - o.worker_expired,
            worker_busy_refusals: self.worker_busy_refusals - o.worker_busy_refusals,
        }
    }
}

/// The fan-out rounds start this far apart.
const ROUND_GAP: Duration = Duration::from_secs(1);

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn millis(mut v: Vec<f64>, with_max: bool) -> Millis {
    v.sort_by(f64::total_cmp);
    Millis {
        p50: percentile(&v, 0.5),
        p99: percentile(&v, 0.99),
        max: with_max.then(|| v.last().copied().unwrap_or(f64::NAN)),
    }
}

/// CPU seconds (user + system) in a `/proc/.../stat` line.
fn stat_cpu_s(stat: &str) -> f64 {
    // Fields after the command (which may hold spaces) start after the last ')'.
    let rest = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    // utime and stime are fields 14 and 15 (1-based), i.e. 11 and 12 after the ')'; 100 ticks/s.
    (ticks(11) + ticks(12)) / 100.0
}

/// CPU seconds this process has used.
fn process_cpu_s() -> f64 {
    stat_cpu_s(&std::fs::read_to_string("/proc/self/stat").unwrap_or_default())
}

/// Lowers the drones' threads (`agent-*`, `uplink-*`) and the workers' compute threads to
/// niceness `nice` with `renice` (a thread is a task of its own to the scheduler); the number
/// lowered. 0 leaves them.
fn renice_fleet(workers: &[String], nice: i32) -> anyhow::Result<usize> {
    if nice == 0 {
        return Ok(0);
    }
    let mut tids = Vec::new();
    for task in std::fs::read_dir("/proc/self/task")?.flatten() {
        let name = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
        if matches!(
            ThreadKind::of(name.trim(), workers),
            ThreadKind::Drone | ThreadKind::Worker(_)
        ) {
            tids.push(task.file_name().to_string_lossy().into_owned());
        }
    }
    let out = std::process::Command::new("renice")
        .args(["-n", &nice.to_string(), "-p"])
        .args(&tids)
        .output()
        .map_err(|e| {
            anyhow::anyhow!("running renice (util-linux): {e}; --nice 0 runs without it")
        })?;
    anyhow::ensure!(
        out.status.success(),
        "renice -n {nice}: {}",
        String::from_utf8_lossy(&out.stderr).trim()
    );
    Ok(tids.len())
}

/// What a thread of this process is, by its name.
enum ThreadKind {
    /// A drone's control (`agent-*`) or uplink (`uplink-*`) thread.
    Drone,
    /// Worker `i`'s compute thread (`worker-<id>`, as the worker names it).
    Worker(usize),
    /// Zenoh's runtime: the router and every session.
    Zenoh,
    Other,
}

impl ThreadKind {
    fn of(name: &str, workers: &[String]) -> Self {
        if let Some(i) = workers.iter().position(|w| name == format!("worker-{w}")) {
            ThreadKind::Worker(i)
        } else if name.starts_with("agent-") || name.starts_with("uplink-") {
            ThreadKind::Drone
        } else if ["rx-", "tx-", "net-", "acc-", "app-"]
            .iter()
            .any(|p| name.starts_with(p))
        {
            ThreadKind::Zenoh
        } else {
            ThreadKind::Other
        }
    }
}

/// CPU seconds by kind of thread (threads that ended are not counted).
#[derive(Serialize, Default, Clone)]
struct ThreadCpu {
    workers: Vec<f64>,
    zenoh: f64,
    drones: f64,
    other: f64,
}

impl ThreadCpu {
    /// From `/proc/self/task`, `workers` in order (their threads are named `worker-<id>`).
    fn read(workers: &[String]) -> Self {
        let mut t = ThreadCpu {
            workers: vec![0.0; workers.len()],
            ..ThreadCpu::default()
        };
        let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
            return t;
        };
        for task in tasks.flatten() {
            let read = |f: &str| std::fs::read_to_string(task.path().join(f)).unwrap_or_default();
            let (name, cpu) = (read("comm"), stat_cpu_s(&read("stat")));
            match ThreadKind::of(name.trim(), workers) {
                ThreadKind::Worker(i) => t.workers[i] += cpu,
                ThreadKind::Drone => t.drones += cpu,
                ThreadKind::Zenoh => t.zenoh += cpu,
                ThreadKind::Other => t.other += cpu,
            }
        }
        t
    }

    fn since(&self, o: &Self) -> Self {
        ThreadCpu {
            workers: self
                .workers
                .iter()
                .zip(&o.workers)
                .map(|(a, b)| a - b)
                .collect(),
            zenoh: self.zenoh - o.zenoh,
            drones: self.drones - o.drones,
            other: self.other - o.other,
        }
    }
}

/// Each worker's busy nanoseconds so far.
fn busy_ns(workers: &[avery_worker::WorkerHandle]) -> Vec<u64> {
    workers
        .iter()
        .map(|w| w.stats().busy_ns.load(Ordering::Relaxed))
        .collect()
}

/// The workers' model calls and the packets in them so far.
fn calls(workers: &[avery_worker::WorkerHandle]) -> (u64, u64) {
    workers.iter().fold((0, 0), |(c, p), w| {
        (
            c + w.stats().calls.load(Ordering::Relaxed),
            p + w.stats().call_packets.load(Ordering::Relaxed),
        )
    })
}

/// Stops the workers from index `keep` on.
fn stop_from(running: &mut Vec<avery_worker::WorkerHandle>, keep: usize) {
    for w in running.split_off(keep) {
        w.stop();
    }
}

/// `rounds` times: `to_first` sets the workers up as the baseline, settle, count over
/// `seconds`; `to_second` sets them up as the other side, settle, count again.
fn alternate(
    sides: [&str; 2],
    running: &mut Vec<avery_worker::WorkerHandle>,
    ids: &[String],
    (rounds, seconds): (usize, f64),
    answers: impl Fn() -> u64,
    mut to_first: impl FnMut(&mut Vec<avery_worker::WorkerHandle>) -> anyhow::Result<()>,
    mut to_second: impl FnMut(&mut Vec<avery_worker::WorkerHandle>) -> anyhow::Result<()>,
) -> anyhow::Result<Comparison> {
    struct Counted {
        answers_per_s: f64,
        busy: f64,
        worker_cpu_s: f64,
        calls: u64,
        packets: u64,
    }
    let window = |running: &[avery_worker::WorkerHandle]| {
        std::thread::sleep(SETTLE);
        let busy = || busy_ns(running).iter().sum::<u64>();
        let (a0, b0, (c0, p0)) = (answers(), busy(), calls(running));
        let (cpu0, t0) = (ThreadCpu::read(ids), Instant::now());
        std::thread::sleep(Duration::from_secs_f64(seconds));
        let elapsed = t0.elapsed().as_secs_f64();
        let (c1, p1) = calls(running);
        Counted {
            answers_per_s: (answers() - a0) as f64 / elapsed,
            busy: (busy() - b0) as f64 / 1e9 / elapsed / running.len() as f64,
            worker_cpu_s: ThreadCpu::read(ids).since(&cpu0).workers.iter().sum(),
            calls: c1 - c0,
            packets: p1 - p0,
        }
    };
    let (mut first, mut second) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        to_first(running)?;
        first.push(window(running));
        to_second(running)?;
        second.push(window(running));
    }
    let ratios: Vec<f64> = second
        .iter()
        .zip(&first)
        .map(|(b, a)| b.answers_per_s / a.answers_per_s.max(1e-9))
        .collect();
    let mut sorted = ratios.clone();
    sorted.sort_by(f64::total_cmp);
    let mean = |w: &[Counted]| w.iter().map(|x| x.answers_per_s).sum::<f64>() / w.len() as f64;
    let busy = |w: &[Counted]| (w.iter().map(|x| x.busy).sum::<f64>() / w.len() as f64).min(1.0);
    let per_cpu = |w: &[Counted]| {
        w.iter().map(|x| x.answers_per_s * seconds).sum::<f64>()
            / w.iter().map(|x| x.worker_cpu_s).sum::<f64>().max(1e-9)
    };
    let mean_batch = |w: &[Counted]| {
        w.iter().map(|x| x.packets).sum::<u64>() as f64
            / w.iter().map(|x| x.calls).sum::<u64>().max(1) as f64
    };
    Ok(Comparison {
        sides: sides.map(String::from),
        rounds,
        seconds,
        ratio_median: percentile(&sorted, 0.5),
        ratios,
        ratio_of_means: mean(&second) / mean(&first).max(1e-9),
        worker_busy: [busy(&first), busy(&second)],
        answers_per_worker_cpu_s: [per_cpu(&first), per_cpu(&second)],
        mean_batch: [mean_batch(&first), mean_batch(&second)],
        answers_per_s: [
            first.iter().map(|x| x.answers_per_s).collect(),
            second.iter().map(|x| x.answers_per_s).collect(),
        ],
    })
}

/// What `avery bench fleet` runs (its flags).
pub struct Options {
    pub uavs: usize,
    pub workers: usize,
    pub seconds: f64,
    pub threads: usize,
    pub nice: i32,
    pub pool_frames: usize,
    pub batch: usize,
    pub batch_wait_ms: f64,
    pub scaling_rounds: usize,
    pub batch_rounds: usize,
    pub compare_seconds: f64,
}

/// Runs the benchmark and prints it.
pub fn run(options: Options, json: bool) -> anyhow::Result<()> {
    let Options {
        uavs,
        workers,
        seconds,
        threads,
        nice,
        pool_frames,
        batch,
        batch_wait_ms,
        scaling_rounds,
        batch_rounds,
        compare_seconds,
    } = options;
    crate::mesh::batching("worker", batch, batch_wait_ms)?;
    anyhow::ensure!(
        uavs >= 1 && workers >= 1,
        "--uavs and --workers must be at least 1"
    );
    anyhow::ensure!(
        seconds.is_finite() && seconds >= 1.0,
        "--seconds must be at least 1"
    );
    anyhow::ensure!(
        compare_seconds.is_finite() && compare_seconds >= 1.0,
        "--compare-seconds must be at least 1"
    );
    // Every model call of this process (drones and workers) on `threads` compute threads each.
    let threads = crate::mesh::compute_threads(Some(threads))?;
    let groups = ["north", "south"];
    let fleet = Fleet {
        uavs: (0..uavs)
            .map(|i| UavEntry {
                id: format!("uav-{}", i + 1),
                group: groups[i % 2].into(),
            })
            .collect(),
        workers: (0..workers).map(|i| format!("worker-{}", i + 1)).collect(),
        dashboards: vec!["dashboard".into()],
        ..Fleet::default()
    };
    let model = Arc::new(
        avery_model::AveryModel::load_named("avery-tiny", &[], false, &candle_core::Device::Cpu)?.0,
    );
    let lut = avery_lut::Lut::load(&avery_lut::Lut::default_path(&model.config().name))?;
    let mut mesh = crate::harness::LocalMesh::start_with(&fleet, model.clone(), &[], |id| {
        crate::mesh::batching(id, batch, batch_wait_ms).expect("checked above")
    })?;

    let size = model.config().image.img_size as u32;
    let pool = Arc::new(EdgePool::synthetic(
        flood_synth::Split::Val,
        0,
        pool_frames,
        size,
    ));
    // No link limit: a constant 200 Mbps trace at scale 1.
    let trace = Trace::from_per_second(&[200.0; 3600]);
    let mut agents = Vec::with_capacity(uavs);
    for uav in &fleet.uavs {
        let link = LinkConfig {
            trace: trace.clone(),
            time_scale: 1.0,
            bandwidth_scale: 1.0,
        };
        let mut cfg = AgentConfig::new(&uav.id, &uav.group, FrameSource::Pool(pool.clone()), link);
        cfg.context_pps = 0.2;
        cfg.preview_px = 0;
        agents.push(avery_agent::spawn(
            cfg,
            mesh.client(&uav.id)?,
            model.clone(),
            lut.clone(),
        )?);
    }
    mesh.wait_online(uavs, Duration::from_secs(120))?;
    let reniced = renice_fleet(&fleet.workers, nice)?;

    // Fan-out: fleet-wide Context intents, from the POST to each drone's session receiving it
    // (and to its control thread applying it).
    let rounds = 10;
    let mut fanout = Vec::with_capacity(rounds * uavs);
    let mut applied = Vec::with_capacity(rounds * uavs);
    let mut round_started = Instant::now();
    for round in 0..rounds {
        let before: Vec<(u64, u64)> = agents
            .iter()
            .map(|a| {
                (
                    a.stats().intents_received.load(Ordering::Acquire),
                    a.stats().intents.load(Ordering::Relaxed),
                )
            })
            .collect();
        // A round a second: each round's question is a packet from every drone, and a round
        // posted into the last one's queue would time the queue, not the fan-out.
        if round > 0 {
            std::thread::sleep(ROUND_GAP.saturating_sub(round_started.elapsed()));
        }
        round_started = Instant::now();
        let posted_ms = avery_mesh::now_ms();
        let body = serde_json::json!({"target": "fleet", "prompt": format!("How many people are on the roofs? ({round})"), "level": "context"});
        mesh.post_intent(&body)?;
        let until = Instant::now() + Duration::from_secs(30);
        for (a, (received, accepted)) in agents.iter().zip(&before) {
            let s = a.stats();
            while s.intents_received.load(Ordering::Acquire) <= *received
                || s.intents.load(Ordering::Relaxed) <= *accepted
            {
                anyhow::ensure!(
                    Instant::now() < until,
                    "{} never got round {round}'s intent (its session received {} intents, {} before the round; it applied {}, {} before)",
                    a.id(),
                    s.intents_received.load(Ordering::Acquire),
                    received,
                    s.intents.load(Ordering::Relaxed),
                    accepted
                );
                std::thread::sleep(Duration::from_millis(1));
            }
            let at = s.last_intent_received_ms.load(Ordering::Relaxed);
            fanout.push(at.saturating_sub(posted_ms) as f64);
            let at = s.last_intent_ms.load(Ordering::Relaxed);
            applied.push(at.saturating_sub(posted_ms) as f64);
        }
    }

    // The rounds' questions are a packet from every drone each: let the workers finish them,
    // so the throughput window counts the Insight stream, not the questions' backlog.
    let drained = Instant::now() + Duration::from_secs(60);
    while Instant::now() < drained
        && agents
            .iter()
            .any(|a| a.stats().unanswered.load(Ordering::Relaxed) > 0)
    {
        std::thread::sleep(Duration::from_millis(100));
    }

    // Throughput: every drone streams Insight for `seconds`.
    let body = serde_json::json!({"target": "fleet", "prompt": "Highlight the people on the red roof", "level": "insight", "min_rate_pps": 0.5});
    mesh.post_intent(&body)?;
    // A warm-up second, then the window.
    std::thread::sleep(Duration::from_secs(2));
    let answers = |agents: &[avery_agent::AgentHandle]| -> u64 {
        agents
            .iter()
            .map(|a| a.stats().answers.load(Ordering::Relaxed))
            .sum()
    };
    for a in &agents {
        a.stats()
            .recent_latencies
            .lock()
            .expect("stats lock")
            .clear();
    }
    let threads0 = ThreadCpu::read(&fleet.workers);
    let (w0, a0, b0, cpu0, c0, t0) = (
        Window::read(&agents, &mesh.workers),
        answers(&agents),
        busy_ns(&mesh.workers),
        process_cpu_s(),
        calls(&mesh.workers),
        Instant::now(),
    );
    std::thread::sleep(Duration::from_secs_f64(seconds));
    let threads1 = ThreadCpu::read(&fleet.workers);
    let (w1, a1, b1, cpu1, c1, elapsed) = (
        Window::read(&agents, &mesh.workers),
        answers(&agents),
        busy_ns(&mesh.workers),
        process_cpu_s(),
        calls(&mesh.workers),
        t0.elapsed().as_secs_f64(),
    );
    let e2e: Vec<f64> = agents
        .iter()
        .flat_map(|a| {
            a.stats()
                .recent_latencies
                .lock()
                .expect("stats lock")
                .iter()
                .map(|s| s * 1e3)
                .collect::<Vec<_>>()
        })
        .collect();
    let cpu_by_thread = threads1.since(&threads0);
    // Client settings first: the workers leave `mesh` while they stop and start.
    let clients = fleet
        .workers
        .iter()
        .map(|id| Ok((id.clone(), mesh.client(id)?)))
        .collect::<anyhow::Result<std::collections::HashMap<_, _>>>()?;
    let spawn = |id: &str, batch: usize| -> anyhow::Result<avery_worker::WorkerHandle> {
        Ok(avery_worker::spawn_with(
            crate::mesh::batching(id, batch, batch_wait_ms)?,
            clients[id].clone(),
            model.clone(),
        )?)
    };
    // Stops the workers from `keep` on and starts `ids[keep..]` at `batch`.
    let restart = |running: &mut Vec<avery_worker::WorkerHandle>, keep: usize, batch: usize| {
        stop_from(running, keep);
        for id in &fleet.workers[keep..] {
            running.push(spawn(id, batch)?);
        }
        renice_fleet(&fleet.workers, nice).map(drop)
    };
    let mut running = std::mem::take(&mut mesh.workers);
    let scaling = (workers >= 2 && scaling_rounds > 0)
        .then(|| {
            let sides = ["1 worker".to_string(), format!("{workers} workers")];
            alternate(
                [&sides[0], &sides[1]],
                &mut running,
                &fleet.workers,
                (scaling_rounds, compare_seconds),
                || answers(&agents),
                |r| {
                    stop_from(r, 1);
                    Ok(())
                },
                |r| restart(r, 1, batch),
            )
        })
        .transpose();
    let batching = match scaling {
        Ok(_) if batch > 1 && batch_rounds > 0 => Some(alternate(
            ["batch 1", &format!("batch {batch}")],
            &mut running,
            &fleet.workers,
            (batch_rounds, compare_seconds),
            || answers(&agents),
            |r| restart(r, 0, 1),
            |r| restart(r, 0, batch),
        ))
        .transpose(),
        _ => Ok(None),
    };
    mesh.workers = running;
    let (scaling, batching) = (scaling?, batching?);
    let report = Report {
        uavs,
        workers,
        fanout_ms: millis(fanout, true),
        fanout_applied_ms: millis(applied, true),
        answers_per_s: (a1 - a0) as f64 / elapsed,
        answers_per_worker_cpu_s: (a1 - a0) as f64
            / cpu_by_thread.workers.iter().sum::<f64>().max(1e-9),
        e2e_ms: millis(e2e, false),
        worker_busy: b0
            .iter()
            .zip(&b1)
            .map(|(x, y)| ((y - x) as f64 / 1e9 / elapsed).min(1.0))
            .collect(),
        router_cpu_s: None,
        process_cpu_s: cpu1 - cpu0,
        cpu_s_by_thread: cpu_by_thread,
        compute_threads: threads,
        nice,
        reniced_threads: reniced,
        frame_pool: pool.len(),
        fanout_rounds: rounds,
        seconds: elapsed,
        batch,
        batch_wait_ms,
        mean_batch: (c1.1 - c0.1) as f64 / (c1.0 - c0.0).max(1) as f64,
        window: w1.since(w0),
        scaling,
        batching,
    };
    // The report first: it is what the run was for, whatever the teardown does.
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} drones (real agent code; frames from a pool of {} encoded once and shared), {} workers, {} compute thread(s) each, embedded router, dashboard on loopback, mutual TLS; the drones' and workers' {} threads at nice {} (the router and Zenoh's runtime at 0)",
            report.uavs, report.frame_pool, report.workers, report.compute_threads, report.reniced_threads, report.nice
        );
        println!(
            "fan-out of a fleet intent over {} rounds, POST to each drone's session: p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms (goal: p99 <= 50 ms at 100 drones); to its control thread applying it: p50 {:.1} ms, p99 {:.1} ms",
            rounds,
            report.fanout_ms.p50,
            report.fanout_ms.p99,
            report.fanout_ms.max.unwrap_or(f64::NAN),
            report.fanout_applied_ms.p50,
            report.fanout_applied_ms.p99,
        );
        println!(
            "Insight answers: {:.1}/s over {:.0} s; answer latency (link excluded) p50 {:.0} ms, p99 {:.0} ms; worker busy {:?}; process CPU {:.1} s (the router's is inside it)",
            report.answers_per_s, report.seconds, report.e2e_ms.p50, report.e2e_ms.p99, report.worker_busy, report.process_cpu_s
        );
        println!(
            "worker batches: up to {} waiting {} ms; mean batch {:.2}",
            report.batch, report.batch_wait_ms, report.mean_batch
        );
        let by = &report.cpu_s_by_thread;
        println!(
            "CPU by thread over the window (s): workers {:.1?}, Zenoh runtime (router and sessions) {:.1}, drones {:.1}, other {:.1}; {:.1} answers per worker CPU-second",
            by.workers, by.zenoh, by.drones, by.other, report.answers_per_worker_cpu_s
        );
        println!("window counts: {}", serde_json::to_string(&report.window)?);
        for (what, c) in [("scaling", &report.scaling), ("batching", &report.batching)] {
            let Some(c) = c else { continue };
            println!(
                "{what}: {} against {} in alternating {:.0} s windows of this run: answers/s {:.1?} against {:.1?}; ratios {:.2?}, median {:.2}, of the means {:.2}; busy {:.2?}; answers per worker CPU-second {:.1?}; mean batch {:.2?}",
                c.sides[1],
                c.sides[0],
                c.seconds,
                c.answers_per_s[1],
                c.answers_per_s[0],
                c.ratios,
                c.ratio_median,
                c.ratio_of_means,
                c.worker_busy,
                c.answers_per_worker_cpu_s,
                c.mean_batch,
            );
        }
    }
    for a in agents {
        a.stop();
    }
    stop_from(&mut mesh.workers, 0);
    Ok(())
}
