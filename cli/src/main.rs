//! `avery`: the one command-line entry point of AVERY mesh. Flags and glue only; the work is
//! done by the library crates.

mod bench;
mod bench_batch;
mod bench_controllers;
mod bench_fleet;
mod controller;
mod data;
mod eval;
mod experiment;
mod flight;
mod harness;
mod infer;
mod intent;
#[allow(dead_code)] // shared with cli/tests/faults.rs, which uses the rest
mod lab;
mod lut;
mod mesh;
mod metrics;
mod netns;
mod plot;
mod report;
mod soak;
mod train;
mod trust;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "avery",
    version,
    about = "AVERY mesh: intent-driven split VLM for disaster-response drones"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Synthetic flood scenes (flood-synth).
    Data {
        #[command(subcommand)]
        command: data::DataCommand,
    },
    /// Run the split model on one image: a mask overlay for an Insight request, a text answer for a Context question.
    Infer(infer::InferArgs),
    /// Score weights on a slice of a flood-synth split (gIoU, cIoU, Average IoU, answer accuracy).
    Eval(eval::EvalArgs),
    /// Train the built-in model on flood-synth (seeded, resumable).
    Train(train::TrainArgs),
    /// The System Lookup Table of Insight tiers.
    Lut {
        #[command(subcommand)]
        command: lut::LutCommand,
    },
    /// The onboard controller (Algorithm 1).
    Controller {
        #[command(subcommand)]
        command: controller::ControllerCommand,
    },
    /// Operator intent gating.
    Intent {
        #[command(subcommand)]
        command: intent::IntentCommand,
    },
    /// The whole mesh on this machine: embedded router, three drones, two workers, the dashboard.
    Demo(mesh::DemoArgs),
    /// A UAV agent (one per drone).
    Agent(mesh::AgentArgs),
    /// A stateless tail worker (start as many as you like).
    Worker(mesh::WorkerArgs),
    /// The operator dashboard (web page and JSON API).
    Dashboard(mesh::DashboardArgs),
    /// An embedded Zenoh router from a router-config/ file.
    Router(mesh::RouterArgs),
    /// The mesh's certificate authority and identities (mutual TLS).
    Pki {
        #[command(subcommand)]
        command: trust::PkiCommand,
    },
    /// The routers' configurations, generated from the fleet description.
    RouterConfig {
        #[command(subcommand)]
        command: trust::RouterConfigCommand,
    },
    /// The dashboard's operators and viewers.
    Users {
        #[command(subcommand)]
        command: trust::UsersCommand,
    },
    /// Reports reproducing the paper's characterization on our model.
    Report {
        #[command(subcommand)]
        command: report::ReportCommand,
    },
    /// Experiments on the live mesh (the paper's dynamic evaluation).
    Experiment {
        #[command(subcommand)]
        command: experiment::ExperimentCommand,
    },
    /// Benchmarks (ratios measured in one run; not tests).
    Bench {
        #[command(subcommand)]
        command: bench::BenchCommand,
    },
}

/// Training and evaluation parallelise over shards and scenes (`avery_train`'s `parallel`), so
/// each candle kernel should run on one thread: split across rayon, this model's small matrix
/// products lose more to fork/join than they gain (a stage-0 step in two shards: 0.72 s with one
/// thread per kernel, 1.33 s without). Candle reads its gemm thread count from
/// `RAYON_NUM_THREADS` on every product; set it before any thread exists, unless the user did.
fn one_thread_per_kernel() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    if matches!(
        cli.command,
        Command::Train(_)
            | Command::Eval(_)
            | Command::Bench {
                command: bench::BenchCommand::TrainStep { .. }
                    | bench::BenchCommand::TrainPhase { .. }
                    | bench::BenchCommand::Backprop { .. }
            }
    ) {
        one_thread_per_kernel();
    }
    let result = match cli.command {
        Command::Data { command } => data::run(command),
        Command::Infer(args) => infer::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Train(args) => train::run(args),
        Command::Intent { command } => intent::run(command),
        Command::Controller { command } => controller::run(command),
        Command::Lut { command } => lut::run(command),
        Command::Bench { command } => bench::run(command),
        Command::Report { command } => report::run(command),
        Command::Experiment { command } => experiment::run(command),
        Command::Demo(args) => mesh::demo(args),
        Command::Agent(args) => mesh::agent(args),
        Command::Worker(args) => mesh::worker(args),
        Command::Dashboard(args) => mesh::dashboard(args),
        Command::Router(args) => mesh::router(args),
        Command::Pki { command } => trust::pki(command),
        Command::RouterConfig { command } => trust::router_config(command),
        Command::Users { command } => trust::users(command),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
