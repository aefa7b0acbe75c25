//! `avery bench ...`: benchmarks that print ratios measured in one run (medians of interleaved
//! repeats, so machine noise hits both sides alike). Weights are seeded random: compute time
//! does not depend on their values.

use std::time::Instant;

use anyhow::Context;
use avery_model::weights::seeded_inference;
use avery_model::{ContextEncoder, ImageEncoder, ModelConfig};
use candle_core::{Device, Tensor};
use clap::Subcommand;
use serde::Serialize;

/// Subcommands of `avery bench`.
#[derive(Subcommand)]
pub enum BenchCommand {
    /// A fleet in this process: N drones running the real agent code (frames from a shared pool
    /// encoded once), W workers, an embedded router and the dashboard, over mutual TLS: fan-out of
    /// a fleet intent, Insight answers per second, answer latency, worker busy shares.
    Fleet {
        /// Drones.
        #[arg(long, default_value_t = 100)]
        uavs: usize,
        /// Workers.
        #[arg(long, default_value_t = 1)]
        workers: usize,
        /// Seconds of the Insight window.
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// Compute threads of every model call (each worker's and each drone's).
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Frames in the shared pool.
        #[arg(long, default_value_t = 16)]
        pool: usize,
        /// Niceness of the drones' and the workers' threads (0 to 19; 0: as the rest). The
        /// router and Zenoh's runtime stay at 0: in a deployment the router has a host of its
        /// own, and here 100 drones' threads that wake at once queued it behind them.
        #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(i32).range(0..=19))]
        nice: i32,
        /// Each worker's largest batch of Insight packets (`avery worker --batch`).
        #[arg(long, default_value_t = 1)]
        batch: usize,
        /// How long a batch waits for more packets, ms (`avery worker --batch-wait-ms`).
        #[arg(long, default_value_t = 5.0)]
        batch_wait_ms: f64,
        /// With two or more workers, then this many rounds of one worker against all of them
        /// in alternating windows (0: none): the ratio measured within one run.
        #[arg(long, default_value_t = 3)]
        scaling_rounds: usize,
        /// With `--batch` above 1, then this many rounds of batch 1 against it, the same way.
        #[arg(long, default_value_t = 3)]
        batch_rounds: usize,
        /// Seconds of each of those windows (after 3 s for the drones to settle).
        #[arg(long, default_value_t = 8.0)]
        compare_seconds: f64,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// The robust controller against Algorithm 1 (`avery controller replay --controller`), with
    /// estimated bandwidth, on the given traces and on seeded regime traces, for the paper's LUT
    /// and the model's own: F_I window violations, held share, Average IoU, packets/s.
    Controllers {
        /// Traces to replay (CSV `t_s,bandwidth_mbps`).
        #[arg(long)]
        trace: Vec<std::path::PathBuf>,
        /// Seeded 20-minute regime traces to add.
        #[arg(long, default_value_t = 8)]
        generated: u32,
        /// Seed of the first regime trace (the next ones count up from it).
        #[arg(long, default_value_t = 101)]
        first_seed: u32,
        /// F_I, packets per second.
        #[arg(long, default_value_t = 0.5)]
        min_rate: f64,
        /// Prioritize throughput instead of accuracy.
        #[arg(long)]
        throughput: bool,
        /// Print one JSON array (a table per LUT).
        #[arg(long)]
        json: bool,
    },
    /// The mesh as separate processes for minutes (3 drones, 2 workers, the router and the
    /// dashboard), a worker killed and restarted every minute and the router restarted once:
    /// packets sent, answered once, duplicated, lost, the longest answer gap, and memory.
    Soak {
        /// Minutes to run (at least 1).
        #[arg(long, default_value_t = 5.0)]
        minutes: f64,
        /// Insight packets per second each drone sends at most.
        #[arg(long, default_value_t = 4.0)]
        max_insight_pps: f64,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Edge time of the Insight head at the split against the whole encoder on the drone.
    Split {
        /// Configurations to measure (default: avery-tiny and sam-vit-b at 1024x1024).
        #[arg(long, value_delimiter = ',', default_values_t = vec!["avery-tiny".to_string(), "sam-vit-b".to_string()])]
        configs: Vec<String>,
        /// Timed repeats per side for avery-tiny (full-size configurations use a third, at least 3).
        #[arg(long, default_value_t = 15)]
        repeats: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Forward + backward time of the model's fused training ops against candle's composed ones,
    /// at avery-tiny's encoder sizes (what made a stage-0 step 1.5x faster), of its im2col
    /// convolutions against candle's conv2d, of the decoder's refinement folded into one-output
    /// kernels against its convolution, and of its one-pass AdamW step against candle's ops.
    TrainOps {
        /// Timed repeats per side.
        #[arg(long, default_value_t = 21)]
        repeats: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// A worker finishing real Insight packets in batches of 1, 2, 4, ... against one at a time
    /// (`avery worker --batch`): time per packet, medians of interleaved repeats.
    WorkerBatch {
        /// Packets (frames), each batch size finishes them all.
        #[arg(long, default_value_t = 16)]
        packets: usize,
        /// Timed repeats per batch size.
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Compute threads of the model.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// A stage-0 training step (forward + backward, batch 8) split into `--shards` parallel
    /// shards against the same batch unsharded, on seeded random weights.
    TrainStep {
        /// Shards of the sharded side.
        #[arg(long, default_value_t = 2)]
        shards: usize,
        /// Timed repeats per side.
        #[arg(long, default_value_t = 9)]
        repeats: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// One training phase's step (forward + backward, batch 8 in 2 shards, 6 requests per scene)
    /// with the frozen weights as variables against the phase's view in which they are detached
    /// (what `avery train` uses), on seeded random weights; also checks both give the same loss
    /// and gradients.
    TrainPhase {
        /// Phase index: 0 stage 0, then distillation and fine-tuning of each tier (1 and 2 for
        /// high accuracy, 3 and 4 balanced, 5 and 6 high throughput), 7 the answers phase.
        #[arg(long, default_value_t = 5)]
        phase: usize,
        /// Timed repeats per side.
        #[arg(long, default_value_t = 9)]
        repeats: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// One training phase's step (the view `avery train` uses, batch 8 in 2 shards, 6 requests per
    /// scene) with upstream candle's arithmetic against the vendored, patched candle-core's
    /// (third_party/candle-core/AVERY-PATCH.md); also checks that both give the same loss and the
    /// same gradients bit for bit.
    Backprop {
        /// Phase index, as for `train-phase`: 0 stage 0, 7 the answers phase.
        #[arg(long, default_value_t = 0)]
        phase: usize,
        /// Which patch to compare: `all`, `gradient-seeding` (each node's first gradient
        /// contribution stored, not added to zeros), `reduce-sum` (sums over leading dimensions
        /// in runs, without a division per element) or `exp-lanes` (not candle's: libm's expf
        /// eight lanes at a time in the model's fused ops, avery-expf).
        #[arg(long, default_value = "all")]
        patch: String,
        /// Timed repeats per side.
        #[arg(long, default_value_t = 9)]
        repeats: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Server-Sent Events the dashboard sustains with a simulated fleet streaming telemetry.
    Dashboard {
        /// Simulated drones.
        #[arg(long, default_value_t = 50)]
        uavs: usize,
        /// Telemetry rate per drone, Hz.
        #[arg(long, default_value_t = 10.0)]
        hz: f64,
        /// Seconds measured.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Serialize)]
struct SplitRow {
    config: String,
    img_size: usize,
    split_block: usize,
    depth: usize,
    repeats: usize,
    head_seconds: f64,
    full_encoder_seconds: f64,
    head_over_full: f64,
    edge_compute_saving_percent: f64,
    context_seconds: f64,
    insight_head_over_context: f64,
    activation_bytes_f32: usize,
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(|a, b| a.total_cmp(b));
    let n = xs.len();
    if n % 2 == 1 {
        xs[n / 2]
    } else {
        (xs[n / 2 - 1] + xs[n / 2]) / 2.0
    }
}

fn time<T>(f: impl FnOnce() -> anyhow::Result<T>) -> anyhow::Result<f64> {
    let t = Instant::now();
    f()?;
    Ok(t.elapsed().as_secs_f64())
}

fn bench_config(name: &str, repeats: usize, device: &Device) -> anyhow::Result<SplitRow> {
    let cfg = ModelConfig::by_name(name).with_context(|| format!("unknown config {name:?}"))?;
    let (encoder, context) = seeded_inference(7, device, |vb| {
        Ok((
            ImageEncoder::new(&cfg.image, vb.pp("image_encoder"))?,
            ContextEncoder::new(&cfg.context, cfg.context_backend, vb)?,
        ))
    })?;
    let s = cfg.image.img_size;
    let pixels = Tensor::randn(0f32, 1f32, (1, 3, s, s), device)?;
    let cs = cfg.context.image_size;
    let context_pixels = Tensor::randn(0f32, 1f32, (1, 3, cs, cs), device)?;
    let k = cfg.split_block;
    let repeats = if name == "avery-tiny" {
        repeats
    } else {
        (repeats / 3).max(3)
    };

    // Warm up allocators and caches once on each path.
    encoder.head(&pixels, k)?;
    encoder.forward(&pixels)?;
    context.forward(&context_pixels)?;
    let (mut head, mut full, mut ctx) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..repeats {
        head.push(time(|| Ok(encoder.head(&pixels, k)?))?);
        full.push(time(|| Ok(encoder.forward(&pixels)?))?);
        ctx.push(time(|| Ok(context.forward(&context_pixels)?))?);
    }
    let (head, full, ctx) = (median(head), median(full), median(ctx));
    Ok(SplitRow {
        config: cfg.name.clone(),
        img_size: s,
        split_block: k,
        depth: cfg.image.depth,
        repeats,
        head_seconds: head,
        full_encoder_seconds: full,
        head_over_full: head / full,
        edge_compute_saving_percent: 100.0 * (1.0 - head / full),
        context_seconds: ctx,
        insight_head_over_context: head / ctx,
        activation_bytes_f32: encoder.raw_activation_bytes(),
    })
}

/// Runs a bench subcommand.
pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Fleet {
            uavs,
            workers,
            seconds,
            threads,
            pool,
            nice,
            batch,
            batch_wait_ms,
            scaling_rounds,
            batch_rounds,
            compare_seconds,
            json,
        } => crate::bench_fleet::run(
            crate::bench_fleet::Options {
                uavs,
                workers,
                seconds,
                threads,
                nice,
                pool_frames: pool,
                batch,
                batch_wait_ms,
                scaling_rounds,
                batch_rounds,
                compare_seconds,
            },
            json,
        ),
        BenchCommand::Controllers {
            trace,
            generated,
            first_seed,
            min_rate,
            throughput,
            json,
        } => {
            crate::bench_controllers::run(&trace, generated, first_seed, min_rate, throughput, json)
        }
        BenchCommand::Dashboard {
            uavs,
            hz,
            seconds,
            json,
        } => bench_dashboard(uavs, hz, seconds, json),
        BenchCommand::Soak {
            minutes,
            max_insight_pps,
            json,
        } => crate::soak::run(minutes, max_insight_pps, json),
        BenchCommand::TrainOps { repeats, json } => bench_train_ops(repeats, json),
        BenchCommand::WorkerBatch {
            packets,
            repeats,
            threads,
            json,
        } => crate::bench_batch::run(packets, repeats, threads, json),
        BenchCommand::TrainStep {
            shards,
            repeats,
            json,
        } => bench_train_step(shards, repeats, json),
        BenchCommand::TrainPhase {
            phase,
            repeats,
            json,
        } => bench_train_phase(phase, repeats, json),
        BenchCommand::Backprop {
            phase,
            patch,
            repeats,
            json,
        } => bench_backprop(phase, &patch, repeats, json),
        BenchCommand::Split {
            configs,
            repeats,
            json,
        } => {
            if repeats == 0 {
                anyhow::bail!("--repeats must be at least 1");
            }
            let device = Device::Cpu;
            let mut rows = Vec::new();
            for name in &configs {
                tracing::info!(config = %name, "timing head@split and the full encoder");
                rows.push(bench_config(name, repeats, &device)?);
            }
            if json {
                println!(
                    "{}",
                    serde_json::json!({
                        "benchmark": "split",
                        "note": "medians of interleaved repeats on this machine's CPU; seeded random weights",
                        "paper_edge_energy_saving_percent": 93.98,
                        "configs": rows,
                    })
                );
            } else {
                for r in &rows {
                    println!(
                        "{:<26} {}px split@{}/{}: head {:.4}s, full encoder {:.4}s, head/full = {:.4} ({:.2}% less edge compute; paper: 93.98% less energy); context encoder {:.4}s; {} repeats",
                        r.config, r.img_size, r.split_block, r.depth, r.head_seconds, r.full_encoder_seconds, r.head_over_full,
                        r.edge_compute_saving_percent, r.context_seconds, r.repeats
                    );
                }
            }
            Ok(())
        }
    }
}

/// A router, the dashboard and `uavs` simulated drones at `hz`; an SSE client counts what the
/// dashboard delivers against what the fleet offered, in the same window.
fn bench_dashboard(uavs: usize, hz: f64, seconds: f64, json: bool) -> anyhow::Result<()> {
    anyhow::ensure!(
        uavs > 0 && seconds > 0.0 && seconds <= 600.0,
        "--uavs must be > 0 and --seconds in (0, 600]"
    );
    // The mesh as deployed: mutual TLS and access control, with a throwaway CA.
    let fleet = avery_mesh::acl::Fleet {
        dashboards: vec!["dashboard".into()],
        simulators: vec![avery_mesh::acl::SimulatorEntry {
            id: "sim".into(),
            prefix: "sim".into(),
            group: "sim".into(),
        }],
        ..Default::default()
    };
    let pki = avery_mesh::local::LocalPki::new(fleet)?;
    let endpoint = format!("tls/127.0.0.1:{}", avery_mesh::free_loopback_port()?);
    let router = avery_mesh::Router::start(pki.router_config(&endpoint)?)?;
    let client = |id: &str| pki.client_config(id, &endpoint);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let config = client("dashboard")?;
    let http: std::net::SocketAddr = "127.0.0.1:0".parse()?;
    let (users, password) = avery_dashboard::auth::Users::generated_operator("bench");
    let security = avery_dashboard::auth::Security::new(users, http);
    let addr = rt.block_on(async move {
        let session = avery_mesh::Mesh::open(config)?;
        // A store on disk, as a deployment has: its writes are part of what is measured.
        let store =
            avery_dashboard::Store::temporary(avery_dashboard::store::Retention::new(30, 100_000))?;
        let dash = avery_dashboard::Dashboard::start(session, "dashboard", store).await?;
        let (tx, rx) = tokio::sync::oneshot::channel();
        tokio::spawn(avery_dashboard::serve(
            dash,
            security,
            http,
            Some(tx),
            std::future::pending(),
        ));
        anyhow::Ok(rx.await?)
    })?;
    let token = avery_dashboard::client::login(addr, "bench", &password)?;
    let sim = avery_agent::sim::spawn_fleet(uavs, "sim", hz, None, client("sim")?)?;
    std::thread::sleep(std::time::Duration::from_secs(1)); // warm-up: tokens and first samples
    let started = Instant::now();
    let mut per_second: Vec<u64> = vec![0; seconds.ceil() as usize + 1];
    let seen = avery_dashboard::client::sse_auth(
        addr,
        "/api/events",
        &token,
        std::time::Duration::from_secs_f64(seconds),
        |kind, _| {
            if kind == "telemetry" {
                let s = started.elapsed().as_secs() as usize;
                if let Some(c) = per_second.get_mut(s) {
                    *c += 1;
                }
            }
            true
        },
    )?;
    let elapsed = started.elapsed().as_secs_f64();
    let published = sim.stop();
    rt.shutdown_background();
    router.close()?;
    let full: Vec<u64> = per_second[..(elapsed.floor() as usize).min(per_second.len())].to_vec();
    let mut sorted = full.clone();
    sorted.sort_unstable();
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0) as f64;
    let offered = uavs as f64 * hz;
    let report = serde_json::json!({
        "uavs": uavs, "hz": hz, "seconds": elapsed, "offered_events_per_s": offered,
        "sse_events": seen, "sse_telemetry_per_s_median": median, "delivered_over_offered": median / offered,
        "telemetry_published": published, "per_second": full,
    });
    if json {
        println!("{report}");
    } else {
        println!("{uavs} drones x {hz} Hz = {offered} telemetry/s offered; the dashboard's SSE stream delivered a median {median} per second ({:.3} of offered) over {elapsed:.1} s", median / offered);
    }
    Ok(())
}

#[derive(Serialize)]
struct OpRow {
    op: &'static str,
    shape: Vec<usize>,
    fused_seconds: f64,
    composed_seconds: f64,
    speedup: f64,
}

/// Median forward + backward time of `fused` and `composed` on the same input, interleaved.
fn time_op(
    op: &'static str,
    x: &candle_core::Var,
    repeats: usize,
    fused: impl Fn(&Tensor) -> candle_core::Result<Tensor>,
    composed: impl Fn(&Tensor) -> candle_core::Result<Tensor>,
) -> anyhow::Result<OpRow> {
    let run = |f: &dyn Fn(&Tensor) -> candle_core::Result<Tensor>| -> anyhow::Result<f64> {
        time(|| Ok(f(x.as_tensor())?.sqr()?.sum_all()?.backward()?))
    };
    run(&fused)?;
    run(&composed)?;
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for _ in 0..repeats {
        a.push(run(&fused)?);
        b.push(run(&composed)?);
    }
    let (a, b) = (median(a), median(b));
    Ok(OpRow {
        op,
        shape: x.dims().to_vec(),
        fused_seconds: a,
        composed_seconds: b,
        speedup: b / a,
    })
}

fn bench_train_step(shards: usize, repeats: usize, json: bool) -> anyhow::Result<()> {
    let base = avery_train::TrainConfig {
        per_scene: 3,
        shards: 1,
        ..avery_train::TrainConfig::default()
    };
    if repeats == 0 || shards == 0 || !base.batch.is_multiple_of(shards) {
        anyhow::bail!(
            "--repeats must be at least 1 and --shards must divide the batch ({})",
            base.batch
        );
    }
    let sharded = avery_train::TrainConfig {
        shards,
        ..base.clone()
    };
    let seconds = avery_train::time_stage0_steps(
        &avery_model::ModelConfig::avery_tiny(),
        &[base.clone(), sharded.clone()],
        repeats,
    )?;
    let (one, many) = (median(seconds[0].clone()), median(seconds[1].clone()));
    // Each shard alone, paired with the sharded step: the part of it that is its slowest shard's own work.
    let shard_times = avery_train::time_stage0_shards(
        &avery_model::ModelConfig::avery_tiny(),
        &sharded,
        repeats,
    )?;
    let alone: Vec<f64> = shard_times.alone.iter().cloned().map(median).collect();
    let slowest_share = median(shard_times.slowest_shares());
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_default();
    if json {
        println!(
            "{}",
            serde_json::json!({
                "benchmark": "train-step",
                "note": "stage-0 forward + backward, batch 8, 3 requests per scene; medians of interleaved repeats on this machine's CPU",
                "batch": base.batch,
                "shards": shards,
                "rayon_num_threads": threads,
                "unsharded_seconds": one,
                "sharded_seconds": many,
                "speedup": one / many,
                "shard_alone_seconds": alone,
                "slowest_shard_share": slowest_share,
                "repeats": repeats,
            })
        );
    } else {
        println!(
            "stage-0 step, batch {}: unsharded {one:.3}s, {shards} shards {many:.3}s, speedup {:.2}x ({repeats} repeats, RAYON_NUM_THREADS={threads})",
            base.batch,
            one / many
        );
        let alone_text: Vec<String> = alone.iter().map(|s| format!("{s:.3}s")).collect();
        println!(
            "each shard alone: {}; the slowest is {:.0}% of the sharded step beside it (median of paired repeats; the rest: the shards slowing each other on shared caches and memory, and the averaging)",
            alone_text.join(" / "),
            100.0 * slowest_share
        );
    }
    Ok(())
}

/// The training configuration the per-phase benchmarks time: batch 8 in 2 shards, 6 requests and
/// questions per scene, with an answers phase.
fn phase_bench_config() -> avery_train::TrainConfig {
    avery_train::TrainConfig {
        per_scene: 6,
        shards: 2,
        // So that the run has its last phase, the answers phase, to time.
        answers: Some(avery_train::AnswersPhase::new(1, 5e-4, 10.0)),
        ..avery_train::TrainConfig::default()
    }
}

fn bench_backprop(phase: usize, patch: &str, repeats: usize, json: bool) -> anyhow::Result<()> {
    use avery_train::CandlePatch;
    if repeats == 0 {
        anyhow::bail!("--repeats must be at least 1");
    }
    let patches: &[CandlePatch] = match patch {
        "all" => &CandlePatch::ALL,
        "gradient-seeding" => &[CandlePatch::GradientSeeding],
        "reduce-sum" => &[CandlePatch::ReduceSum],
        "exp-lanes" => &[CandlePatch::ExpLanes],
        other => anyhow::bail!(
            "--patch {other:?}: expected all, gradient-seeding, reduce-sum or exp-lanes"
        ),
    };
    // As the shipped recipe trains (`--fused-mask-loss`).
    let cfg = avery_train::TrainConfig {
        mask_loss: avery_model::losses::MaskLossKernel::Fused,
        ..phase_bench_config()
    };
    let [upstream, patched] = avery_train::time_candle_patches(
        &avery_model::ModelConfig::avery_tiny(),
        &cfg,
        phase,
        repeats,
        patches,
    )?;
    // Each repeat's two steps ran back to back: the median of their ratios is the least
    // disturbed by a machine whose speed drifts between repeats.
    let paired = median(upstream.iter().zip(&patched).map(|(u, p)| u / p).collect());
    let (upstream, patched) = (median(upstream), median(patched));
    if json {
        println!(
            "{}",
            serde_json::json!({
                "benchmark": "backprop",
                "note": "forward + backward of one step, batch 8 in 2 shards, 6 requests per scene, the fused mask loss; gradients checked equal bit for bit; medians of interleaved repeats on this machine's CPU",
                "phase": phase,
                "patch": patch,
                "upstream_seconds": upstream,
                "patched_seconds": patched,
                "speedup": upstream / patched,
                "paired_speedup": paired,
                "repeats": repeats,
            })
        );
    } else {
        println!(
            "phase {phase} step: upstream candle ({patch} switched back) {upstream:.3}s, patched {patched:.3}s, speedup {:.2}x (median of paired ratios {paired:.2}x), same gradients bit for bit ({repeats} repeats)",
            upstream / patched
        );
    }
    Ok(())
}

fn bench_train_phase(phase: usize, repeats: usize, json: bool) -> anyhow::Result<()> {
    if repeats == 0 {
        anyhow::bail!("--repeats must be at least 1");
    }
    let cfg = phase_bench_config();
    let [full, view] = avery_train::time_phase_views(
        &avery_model::ModelConfig::avery_tiny(),
        &cfg,
        phase,
        repeats,
    )?;
    let (full, view) = (median(full), median(view));
    if json {
        println!(
            "{}",
            serde_json::json!({
                "benchmark": "train-phase",
                "note": "forward + backward of one step, batch 8 in 2 shards; medians of interleaved repeats on this machine's CPU",
                "phase": phase,
                "all_variables_seconds": full,
                "frozen_view_seconds": view,
                "speedup": full / view,
                "repeats": repeats,
            })
        );
    } else {
        println!("phase {phase} step: all weights variables {full:.3}s, frozen ones detached {view:.3}s, speedup {:.2}x ({repeats} repeats)", full / view);
    }
    Ok(())
}

/// The reasoner over one shard's prompts (4 frames, 6 questions and 6 requests each), forward +
/// backward through the frames' tokens: the frame as a prefix computed once against every prompt
/// seeing every token (the same weights).
fn time_reasoner_prefix(repeats: usize, dev: &Device) -> anyhow::Result<OpRow> {
    let vars = avery_model::weights::SeededVarMap::new(0);
    let mut cfg = avery_model::ModelConfig::avery_tiny();
    cfg.reasoner.vision_prefix = true;
    let prefixed = avery_model::AveryModel::new(&cfg, vars.builder(dev))?;
    cfg.reasoner.vision_prefix = false;
    let mixed = avery_model::AveryModel::new(&cfg, vars.builder(dev))?;
    let (frames, per_frame) = (4usize, 12usize);
    let tokens = candle_core::Var::randn(
        0f32,
        1f32,
        (frames, cfg.context.num_tokens(), cfg.context.embed_dim),
        dev,
    )?;
    let pooled = Tensor::randn(0f32, 1f32, (frames, cfg.context.projection_dim), dev)?;
    let prompts: Vec<String> = (0..frames * per_frame)
        .map(|i| format!("how many people are on the roofs in the north {i}?"))
        .collect();
    let prompts: Vec<&str> = prompts.iter().map(String::as_str).collect();
    let frame_of = Tensor::from_vec(
        (0..frames * per_frame)
            .map(|i| (i / per_frame) as u32)
            .collect::<Vec<_>>(),
        frames * per_frame,
        dev,
    )?;
    let run = |model: &avery_model::AveryModel, x: &Tensor| -> candle_core::Result<Tensor> {
        let ctx = avery_model::ContextFeatures {
            pooled: pooled.clone(),
            tokens: x.clone(),
        };
        model
            .reason_grouped(&prompts, &ctx, &frame_of)
            .map(|o| o.answer_logits)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))
    };
    time_op(
        "reasoner_prefix",
        &tokens,
        repeats,
        |x| run(&prefixed, x),
        |x| run(&mixed, x),
    )
}

/// One AdamW step over avery-tiny's stage-0 variables (the model and its auxiliary heads, one
/// random gradient each): a single f32 pass per variable on every core against candle's ops
/// one variable after another. The two give the same weights to the last bit (a unit test).
fn time_adamw_step(repeats: usize, dev: &Device) -> anyhow::Result<OpRow> {
    let vars = avery_model::weights::SeededVarMap::new(0);
    let cfg = ModelConfig::avery_tiny();
    avery_model::AveryModel::new(&cfg, vars.builder(dev))?;
    avery_train::AuxHeads::new(&cfg, vars.builder(dev))?;
    let all: Vec<(String, candle_core::Var)> = vars
        .varmap()
        .data()
        .lock()
        .expect("var map")
        .iter()
        .map(|(n, v)| (n.clone(), v.clone()))
        .collect();
    // d/dv sum(v * g) is g, so this backward pass is a store of the gradients g.
    let mut loss = Tensor::zeros((), candle_core::DType::F32, dev)?;
    for (_, v) in &all {
        let g = Tensor::randn(0f32, 0.01, v.shape(), dev)?;
        loss = (loss + (v.as_tensor() * g)?.sum_all()?)?;
    }
    let grads = loss.backward()?;
    let elements = all.iter().map(|(_, v)| v.elem_count()).sum();
    let mut fused = avery_train::AdamW::new(all.clone(), 0.01)?;
    let mut composed = avery_train::AdamW::new(all.clone(), 0.01)?;
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for r in 0..=repeats {
        let ta = time(|| Ok(fused.step(&grads, 1e-4, 1.0)?))?;
        let tb = time(|| Ok(composed.step_composed(&grads, 1e-4, 1.0)?))?;
        // The first of each is untimed: first-touch allocations and thread start-up.
        if r > 0 {
            a.push(ta);
            b.push(tb);
        }
    }
    let (a, b) = (median(a), median(b));
    Ok(OpRow {
        op: "adamw_step",
        shape: vec![all.len(), elements],
        fused_seconds: a,
        composed_seconds: b,
        speedup: b / a,
    })
}

fn bench_train_ops(repeats: usize, json: bool) -> anyhow::Result<()> {
    if repeats == 0 {
        anyhow::bail!("--repeats must be at least 1");
    }
    let dev = Device::Cpu;
    // avery-tiny's encoder at batch 8: 16x16 tokens of width 96, MLP width 384.
    let tokens = candle_core::Var::randn(0f32, 1f32, (8, 16, 16, 96), &dev)?;
    let hidden = candle_core::Var::randn(0f32, 1f32, (2048, 384), &dev)?;
    let gamma = candle_core::Var::ones(96, candle_core::DType::F32, &dev)?;
    let beta = candle_core::Var::zeros(96, candle_core::DType::F32, &dev)?;
    let bias = candle_core::Var::randn(0f32, 1f32, 384, &dev)?;
    let rows = vec![
        time_op(
            "layer_norm",
            &tokens,
            repeats,
            |x| avery_model::layer_norm(x, &gamma, &beta, 1e-6),
            |x| candle_nn::ops::layer_norm_slow(x, &gamma, &beta, 1e-6),
        )?,
        time_op(
            "bias_add",
            &hidden,
            repeats,
            |x| avery_model::add_rows(x, &bias),
            |x| x.broadcast_add(&bias),
        )?,
        time_op("gelu", &hidden, repeats, avery_model::gelu, |x| {
            x.gelu_erf()
        })?,
        // The same op with the forward's erf kept for the backward against computed again.
        time_op(
            "gelu_kept_erf",
            &hidden,
            repeats,
            avery_model::gelu,
            avery_model::gelu_recomputing,
        )?,
    ];
    // The convolutions at one shard's batch (4): the Context stem's three stride-2 3x3s and the
    // encoder neck's 3x3, im2col + gemm against candle's conv2d.
    let halving = avery_model::ConvGeometry {
        kernel: 3,
        stride: 2,
        padding: 1,
    };
    let same = avery_model::ConvGeometry {
        kernel: 3,
        stride: 1,
        padding: 1,
    };
    let convs = [
        ("stem_conv1", 3, 16, 128, halving),
        ("stem_conv2", 16, 32, 64, halving),
        ("stem_conv3", 32, 64, 32, halving),
        ("neck_conv3x3", 64, 64, 16, same),
    ];
    let mut rows = rows;
    for (op, cin, cout, side, geometry) in convs {
        let vb = candle_nn::VarBuilder::from_varmap(
            &candle_nn::VarMap::new(),
            candle_core::DType::F32,
            &dev,
        );
        let conv = avery_model::Conv2d::new(cin, cout, geometry, true, vb)?;
        let reference = conv.to_candle();
        let x = candle_core::Var::randn(0f32, 1f32, (4, cin, side, side), &dev)?;
        rows.push(time_op(
            op,
            &x,
            repeats,
            |x| conv.forward(x),
            |x| candle_core::Module::forward(&reference, x),
        )?);
    }
    // The mask decoder's first upscaling at one shard's requests (4 scenes x 6): per token,
    // channels last, against candle's transposed conv on the NCHW map it needed before.
    let vb = candle_nn::VarBuilder::from_varmap(
        &candle_nn::VarMap::new(),
        candle_core::DType::F32,
        &dev,
    );
    let upscale = avery_model::PixelUpscale::new(64, 32, vb)?;
    let reference = upscale.to_candle();
    let keys = candle_core::Var::randn(0f32, 1f32, (24 * 256, 64), &dev)?;
    let nchw = |x: &Tensor| {
        x.reshape((24, 256, 64))?
            .transpose(1, 2)?
            .reshape((24, 64, 16, 16))
    };
    rows.push(time_op(
        "decoder_upscale",
        &keys,
        repeats,
        |x| upscale.forward(x),
        |x| candle_core::Module::forward(&reference, &nchw(x)?),
    )?);
    // The decoder's refining 3x3 convolution at one shard's requests (4 scenes x 6), 16 channels
    // at 64 px: the request's weights folded into the kernel against convolving every channel.
    let vb = candle_nn::VarBuilder::from_varmap(
        &candle_nn::VarMap::new(),
        candle_core::DType::F32,
        &dev,
    );
    let refine = avery_model::Conv2d::new(16, 16, same, true, vb.pp("refine"))?;
    let up = candle_core::Var::randn(0f32, 1f32, (24, 16 * 256, 16), &dev)?;
    let weights = Tensor::randn(0f32, 1f32, (24, 16), &dev)?;
    rows.push(time_op(
        "mask_refine",
        &up,
        repeats,
        |x| avery_model::refine_masks(&refine, x, &weights, 16, 16),
        |x| avery_model::refine_masks_by_convolution(&refine, x, &weights, 16, 16),
    )?);
    rows.push(time_reasoner_prefix(repeats, &dev)?);
    // The mask loss at one shard's requests (4 scenes x 6) on the 128 px logits, about 10% of
    // them ignored; the dense loss has as many pixels (4 scenes x 24 subjects x 64 x 64).
    let logits = candle_core::Var::randn(0f32, 3f32, (24, 128, 128), &dev)?;
    let targets = Tensor::rand(0f32, 1f32, (24, 128, 128), &dev)?
        .ge(0.9)?
        .to_dtype(candle_core::DType::F32)?;
    let valid = Tensor::rand(0f32, 1f32, (24, 128, 128), &dev)?
        .ge(0.1)?
        .to_dtype(candle_core::DType::F32)?;
    use avery_model::losses::MaskLossKernel;
    let (t, v) = (&targets, &valid);
    rows.push(time_op(
        "mask_loss",
        &logits,
        repeats,
        |x| MaskLossKernel::Fused.loss(x, t, v),
        |x| MaskLossKernel::Composed.loss(x, t, v),
    )?);
    rows.push(time_adamw_step(repeats, &dev)?);
    if json {
        println!(
            "{}",
            serde_json::json!({
                "benchmark": "train-ops",
                "note": "forward + backward (adamw_step: one optimiser step over every stage-0 variable), medians of interleaved repeats on this machine's CPU",
                "ops": rows,
            })
        );
    } else {
        for r in &rows {
            println!(
                "{:<13} {:?}: fused {:.5}s, composed {:.5}s, speedup {:.2}x ({} repeats)",
                r.op, r.shape, r.fused_seconds, r.composed_seconds, r.speedup, repeats
            );
        }
    }
    Ok(())
}
