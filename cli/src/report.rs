//! `avery report static`: the paper's static characterization on our own model, as CSV, JSON
//! and SVG plots.

use std::path::{Path, PathBuf};

use anyhow::Context;
use avery_model::AveryModel;
use candle_core::Device;
use clap::Subcommand;
use plotters::prelude::*;

use crate::plot::err as plot_err;

/// Subcommands of `avery report`.
#[derive(Subcommand)]
pub enum ReportCommand {
    /// Equal-bytes raw-image baseline and Context vs Insight edge cost (CSV, JSON, SVG).
    Static {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Validation scenes `0..N` for the accuracy comparisons.
        #[arg(long, default_value_t = 50)]
        scenes: usize,
        /// Timed repeats for the edge cost.
        #[arg(long, default_value_t = 30)]
        repeats: usize,
        /// Distillation steps of each split point's bottleneck in the sweep (0 skips the sweep).
        #[arg(long, default_value_t = 80)]
        sweep_steps: u64,
        /// Validation scenes scored at each split point.
        #[arg(long, default_value_t = 20)]
        sweep_scenes: usize,
        /// Weights (default: the shipped built-in weights).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Print the report as one JSON object.
        #[arg(long)]
        json: bool,
    },
}

/// Runs `avery report`.
pub fn run(command: ReportCommand) -> anyhow::Result<()> {
    let ReportCommand::Static {
        out,
        scenes,
        repeats,
        sweep_steps,
        sweep_scenes,
        weights,
        json,
    } = command;
    anyhow::ensure!(
        scenes > 0 && repeats > 0,
        "--scenes and --repeats must be at least 1"
    );
    let weights: Vec<_> = weights.into_iter().collect();
    let (model, _) = AveryModel::load_named("avery-tiny", &weights, false, &Device::Cpu)?;
    let config = model.config().clone();
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;

    let bar = indicatif::ProgressBar::new_spinner()
        .with_message(format!("equal-bytes baseline on {scenes} val scenes"));
    bar.enable_steady_tick(std::time::Duration::from_millis(200));
    let rows = avery_train::equal_bytes_baseline(&model, scenes)?;
    bar.set_message(format!("edge cost, {repeats} repeats"));
    let edge = avery_train::edge_cost(&model, repeats)?;
    bar.finish_and_clear();
    let ratio = config
        .tiers
        .iter()
        .find(|t| t.name == "balanced")
        .map_or(0.1, |t| t.ratio);
    let sweep = if sweep_steps > 0 {
        anyhow::ensure!(sweep_scenes > 0, "--sweep-scenes must be at least 1");
        let bar = indicatif::ProgressBar::new(sweep_steps * config.image.depth as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "split sweep {msg} [{bar:30}] {pos}/{len} eta {eta}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let rows =
            avery_train::split_sweep(&model, ratio, sweep_steps, sweep_scenes, 0, |k, _| {
                bar.set_message(format!("k={k}"));
                bar.inc(1);
            })?;
        bar.finish_and_clear();
        rows
    } else {
        Vec::new()
    };
    if !sweep.is_empty() {
        write(
            &out.join("split-sweep.csv"),
            &avery_train::split_sweep_csv(&sweep)?,
        )?;
        plot_sweep(&out.join("split-sweep.svg"), &sweep, ratio)?;
    }

    write(
        &out.join("equal-bytes.csv"),
        &avery_train::equal_bytes_csv(&rows)?,
    )?;
    write(
        &out.join("edge-cost.csv"),
        &avery_train::edge_cost_csv(&edge)?,
    )?;
    plot_equal_bytes(&out.join("equal-bytes.svg"), &rows)?;
    plot_edge(&out.join("edge-cost.svg"), &edge)?;
    let report = serde_json::json!({
        "model": config.name, "scenes": scenes, "equal_bytes": rows, "edge_cost": edge,
        "split_sweep": {"ratio": ratio, "distill_steps": sweep_steps, "scenes": sweep_scenes, "rows": sweep},
        "files": ["equal-bytes.csv", "equal-bytes.svg", "edge-cost.csv", "edge-cost.svg", "split-sweep.csv", "split-sweep.svg", "report.json"],
    });
    write(
        &out.join("report.json"),
        &serde_json::to_string_pretty(&report)?,
    )?;
    if json {
        println!("{report}");
    } else {
        for r in &rows {
            println!(
                "{:<16} {:>6.0} B: bottleneck Average IoU {:.4}, raw JPEG (q{:.0}, {:.0} px, {:.0} B) {:.4}: {:+.2} points ({:+.1}%); with Context features from the JPEG too {:.4}",
                r.tier,
                r.budget_bytes,
                r.bottleneck.avg_iou,
                r.jpeg_quality_mean,
                r.jpeg_side_mean,
                r.jpeg_bytes_mean,
                r.raw_jpeg.avg_iou,
                r.margin_points,
                r.margin_percent,
                r.raw_jpeg_own_features.avg_iou
            );
            println!(
                "{:<16} against a JPEG whose scan alone fits ({:.0} px, {:.0} B counted; headers agreed out of band) {:.4}: {:+.2} points ({:+.1}%)",
                "", r.jpeg_scan_side_mean, r.jpeg_scan_bytes_mean, r.raw_jpeg_scan_only.avg_iou, r.margin_scan_only_points, r.margin_scan_only_percent
            );
            if r.jpeg_over_budget_frames > 0 {
                println!("{:<16} no JPEG fit {} frames' budgets: the baseline had its smallest JPEG there, over the budget", "", r.jpeg_over_budget_frames);
            }
        }
        for r in &sweep {
            println!(
                "split@{}: edge {:.2} ms ({:.0}% of the encoder), Average IoU {:.4}, latent {:.0} B",
                r.k,
                r.edge_ms,
                r.edge_fraction * 100.0,
                r.scores.avg_iou,
                r.latent_bytes_mean
            );
        }
        println!(
            "edge: Context {:.2} ms, Insight ({}) {:.2} ms: Insight/Context = {:.2}",
            edge.context_ms, edge.insight_ms[0].0, edge.insight_ms[0].1, edge.insight_over_context
        );
        println!("wrote {}", out.display());
    }
    Ok(())
}

fn write(path: &Path, text: &str) -> anyhow::Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

fn plot_equal_bytes(path: &Path, rows: &[avery_train::EqualBytesRow]) -> anyhow::Result<()> {
    let root = SVGBackend::new(path, (720, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let n = rows.len() as f64;
    let top = rows
        .iter()
        .flat_map(|r| [r.bottleneck.avg_iou, r.raw_jpeg.avg_iou])
        .fold(0.05, f64::max)
        * 1.2;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Average IoU at equal bytes: bottleneck tier vs raw JPEG",
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..n, 0.0..top)
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(rows.len())
        .x_label_formatter(&|x| {
            rows.get(x.floor() as usize)
                .map(|r| format!("{} ({:.0} B)", r.tier, r.budget_bytes))
                .unwrap_or_default()
        })
        .y_desc("Average IoU")
        .draw()
        .map_err(plot_err)?;
    let blue = RGBColor(10, 88, 202);
    let grey = RGBColor(150, 150, 150);
    chart
        .draw_series(rows.iter().enumerate().map(|(i, r)| {
            Rectangle::new(
                [
                    (i as f64 + 0.15, 0.0),
                    (i as f64 + 0.48, r.bottleneck.avg_iou),
                ],
                blue.filled(),
            )
        }))
        .map_err(plot_err)?
        .label("bottleneck (split@1)")
        .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], blue.filled()));
    chart
        .draw_series(rows.iter().enumerate().map(|(i, r)| {
            Rectangle::new(
                [
                    (i as f64 + 0.52, 0.0),
                    (i as f64 + 0.85, r.raw_jpeg.avg_iou),
                ],
                grey.filled(),
            )
        }))
        .map_err(plot_err)?
        .label("raw JPEG, unsplit image encoder")
        .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], grey.filled()));
    crate::plot::legend(&mut chart)?;
    root.present().map_err(plot_err)?;
    Ok(())
}

fn plot_edge(path: &Path, edge: &avery_train::EdgeCost) -> anyhow::Result<()> {
    let root = SVGBackend::new(path, (720, 380)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let mut bars: Vec<(String, f64)> = vec![("context".into(), edge.context_ms)];
    bars.extend(
        edge.insight_ms
            .iter()
            .map(|(t, ms)| (format!("insight {t}"), *ms)),
    );
    let top = bars.iter().map(|b| b.1).fold(0.1, f64::max) * 1.2;
    let mut chart = ChartBuilder::on(&root)
        .caption("Edge compute per packet (median ms)", ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..bars.len() as f64, 0.0..top)
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(bars.len())
        .x_label_formatter(&|x| {
            bars.get(x.floor() as usize)
                .map(|b| b.0.clone())
                .unwrap_or_default()
        })
        .y_desc("ms")
        .draw()
        .map_err(plot_err)?;
    let colour = RGBColor(106, 27, 154);
    chart
        .draw_series(bars.iter().enumerate().map(|(i, b)| {
            Rectangle::new(
                [(i as f64 + 0.2, 0.0), (i as f64 + 0.8, b.1)],
                colour.filled(),
            )
        }))
        .map_err(plot_err)?;
    root.present().map_err(plot_err)?;
    Ok(())
}

fn plot_sweep(path: &Path, rows: &[avery_train::SplitRow], ratio: f64) -> anyhow::Result<()> {
    let root = SVGBackend::new(path, (720, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let kmax = rows.iter().map(|r| r.k).max().unwrap_or(1) as f64;
    let top = rows.iter().map(|r| r.scores.avg_iou).fold(0.05, f64::max) * 1.2;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("Split point sweep (bottleneck r = {ratio})"),
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .right_y_label_area_size(50)
        .build_cartesian_2d(0.5..kmax + 0.5, 0.0..top)
        .map_err(plot_err)?
        .set_secondary_coord(
            0.5..kmax + 0.5,
            0.0..rows
                .iter()
                .map(|r| r.edge_fraction * 1.1)
                .fold(1.05, f64::max),
        );
    chart
        .configure_mesh()
        .x_desc("encoder blocks on the drone (k)")
        .y_desc("Average IoU")
        .x_labels(rows.len())
        .draw()
        .map_err(plot_err)?;
    chart
        .configure_secondary_axes()
        .y_desc("edge compute / full encoder")
        .draw()
        .map_err(plot_err)?;
    let blue = RGBColor(10, 88, 202);
    let orange = RGBColor(239, 108, 0);
    chart
        .draw_series(LineSeries::new(
            rows.iter().map(|r| (r.k as f64, r.scores.avg_iou)),
            blue.stroke_width(2),
        ))
        .map_err(plot_err)?
        .label("Average IoU")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], blue.stroke_width(2)));
    chart
        .draw_series(
            rows.iter()
                .map(|r| Circle::new((r.k as f64, r.scores.avg_iou), 4, blue.filled())),
        )
        .map_err(plot_err)?;
    chart
        .draw_secondary_series(LineSeries::new(
            rows.iter().map(|r| (r.k as f64, r.edge_fraction)),
            orange.stroke_width(2),
        ))
        .map_err(plot_err)?
        .label("edge compute fraction")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], orange.stroke_width(2)));
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE)
        .draw()
        .map_err(plot_err)?;
    root.present().map_err(plot_err)?;
    Ok(())
}
