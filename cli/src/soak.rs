//! `avery bench soak`: the mesh as separate processes for minutes, with a worker killed and
//! restarted every minute and the router restarted once, counted by the lab's wiretap.

use std::time::{Duration, Instant};

use anyhow::Context;

use crate::lab::{self, Lab};

const UAVS: [(&str, &str); 3] = [("uav-1", "north"), ("uav-2", "north"), ("uav-3", "south")];
const WORKERS: [&str; 2] = ["worker-1", "worker-2"];

/// Runs the soak for `minutes` and prints its totals (one JSON object with `json`).
pub fn run(minutes: f64, max_insight_pps: f64, json: bool) -> anyhow::Result<()> {
    anyhow::ensure!(
        minutes.is_finite() && minutes >= 1.0,
        "--minutes must be at least 1 (a worker is killed once a minute)"
    );
    let bin = std::env::current_exe().context("finding the avery binary")?;
    let mut lab = Lab::new(&bin)?;
    let data = lab.dir().join("dashboard-data");
    lab.router()?;
    lab.tap()?;
    let dash = lab.dashboard(&data)?;
    for w in WORKERS {
        lab.worker(w, &[])?;
    }
    let rate = max_insight_pps.to_string();
    for (uav, group) in UAVS {
        lab.agent(uav, group, &["--max-insight-pps", &rate])?;
    }
    let deadline = Instant::now() + Duration::from_secs(120);
    while lab::get(&dash, "/api/fleet")
        .map(|f| f["uavs"].as_array().map_or(0, Vec::len) < UAVS.len())
        .unwrap_or(true)
    {
        anyhow::ensure!(
            Instant::now() < deadline,
            "the drones did not come online in 120 s"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let seconds = minutes * 60.0;
    lab::post_intent(
        &dash,
        &serde_json::json!({"target": "fleet", "prompt": "Highlight the people on the red roof", "level": "insight", "min_rate_pps": 0.5, "duration_s": seconds}),
    )?;
    let from = lab.now();
    let names: Vec<&str> = ["router", "dashboard"]
        .into_iter()
        .chain(WORKERS)
        .chain(UAVS.map(|(u, _)| u))
        .collect();
    // Memory after the first ten seconds (allocators and caches warm), and at the end.
    std::thread::sleep(Duration::from_secs(10));
    let start_rss: Vec<Option<f64>> = names.iter().map(|n| lab.rss_mb(n)).collect();
    let router_restart_s = from + seconds / 2.0 + 15.0;
    let mut router_restarted = false;
    let mut kills = 0u32;
    let mut next_kill = from + 30.0;
    while lab.now() < from + seconds {
        if lab.now() >= next_kill && lab.now() < from + seconds - 20.0 {
            let w = WORKERS[kills as usize % WORKERS.len()];
            eprintln!("soak: {:.1} s: killing {w}", lab.now() - from);
            lab.stop(w, "KILL")?;
            std::thread::sleep(Duration::from_secs(2));
            lab.restart(w)?;
            kills += 1;
            next_kill += 60.0;
        }
        if !router_restarted && lab.now() >= router_restart_s {
            eprintln!("soak: {:.1} s: restarting the router", lab.now() - from);
            lab.stop("router", "KILL")?;
            std::thread::sleep(Duration::from_secs(2));
            lab.restart("router")?;
            router_restarted = true;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let end_rss: Vec<Option<f64>> = names.iter().map(|n| lab.rss_mb(n)).collect();
    let to = lab.now();
    // The intent ends with the run; whatever is in flight gets its answer or is lost.
    lab.wait_log(Duration::from_secs(30), |l| l.totals(from, to).lost == 0);
    let totals = lab.with_log(|l| l.totals(from, to));
    for (uav, id, at, sends) in lab.with_log(|l| l.unanswered(from, to)) {
        eprintln!(
            "soak: never answered: {uav} packet {id}, first seen at {:.1} s, put {sends} times",
            at - from
        );
    }
    let busy = lab.with_log(|l| l.busy);
    let processes: Vec<serde_json::Value> = names
        .iter()
        .zip(start_rss.iter().zip(&end_rss))
        .map(|(n, (s, e))| serde_json::json!({"name": n, "rss_mb_start": s, "rss_mb_end": e}))
        .collect();
    let report = serde_json::json!({
        "minutes": minutes,
        "uavs": UAVS.len(),
        "workers": WORKERS.len(),
        "worker_kills": kills,
        "router_restarts": router_restarted as u32,
        "busy_replies": busy,
        "totals": totals,
        "processes": processes,
    });
    if json {
        println!("{report}");
    } else {
        println!(
            "soak {minutes} min: {} packets, {} answered once, {} duplicates, {} lost, longest gap {:.2} s; {kills} worker kills, {} router restart",
            totals.packets_sent, totals.answers_unique, totals.answers_duplicate, totals.lost, totals.max_gap_s, router_restarted as u32
        );
        for p in &processes {
            println!(
                "  {:<10} rss {:>7.1} MiB -> {:>7.1} MiB",
                p["name"].as_str().unwrap_or(""),
                p["rss_mb_start"].as_f64().unwrap_or(f64::NAN),
                p["rss_mb_end"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}
