//! Telemetry-only simulated drones: a liveliness token and telemetry per drone, no camera or
//! model, so one process can stand in for a large fleet (dashboard load, router scale). Their
//! tiers come from the real controller over the paper's LUT on each drone's own trace.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use avery_flight::{Survey, SurveyArea};
use avery_lut::{decide, Decision, Inputs, Lut, MissionGoal};
use avery_mesh::Mesh;
use avery_mesh::Stream;
use avery_protocol::{keys, Level, Message, Telemetry};
use avery_uplink::Trace;

use crate::Error;

/// A running simulated fleet.
pub struct SimFleet {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<u64>>,
    session: Mesh,
}

impl SimFleet {
    /// Stops it; returns the telemetry messages published.
    pub fn stop(mut self) -> u64 {
        self.stop.store(true, Ordering::SeqCst);
        let sent = self.thread.take().and_then(|t| t.join().ok()).unwrap_or(0);
        let _ = self.session.close();
        sent
    }
}

/// Starts `n` drones `{prefix}-{i}` in groups `sim-{i % 5}`, each publishing telemetry `hz`
/// times a second through one session. With `survey: (area, cells, count)`, drone `i` flies
/// cell `cells[i]` of `count` cells of the area (the others are the real drones').
pub fn spawn_fleet(
    n: usize,
    prefix: &str,
    hz: f64,
    survey: Option<(SurveyArea, Vec<usize>, usize)>,
    zenoh_config: avery_mesh::Config,
) -> Result<SimFleet, Error> {
    if !(hz.is_finite() && hz > 0.0 && hz <= 100.0) {
        return Err(Error::Config(format!(
            "telemetry rate {hz} Hz must be in (0, 100]"
        )));
    }
    let ids: Vec<String> = (0..n).map(|i| format!("{prefix}-{i:03}")).collect();
    for id in &ids {
        keys::check_id("uav", id).map_err(|e| Error::Config(e.to_string()))?;
    }
    let flights = match survey {
        Some((area, cells, count)) if cells.len() == n => cells
            .iter()
            .map(|&c| Survey::new(area, c, count).map(Some))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| Error::Config(e.to_string()))?,
        Some((_, cells, _)) => {
            return Err(Error::Config(format!(
                "{} survey cells for {n} simulated drones",
                cells.len()
            )))
        }
        None => vec![None; n],
    };
    let session = avery_mesh::open(zenoh_config)?;
    let mut tokens = Vec::new();
    for id in &ids {
        tokens.push(session.declare_alive(&keys::alive_uav(id))?);
    }
    let stop = Arc::new(AtomicBool::new(false));
    let thread = {
        let (session, stop) = (session.clone(), stop.clone());
        std::thread::Builder::new()
            .name("sim-fleet".into())
            .spawn(move || {
                let _keep = tokens;
                let lut = Lut::paper_lisa7b();
                let traces: Vec<Trace> = (0..ids.len())
                    .map(|i| Trace::envelope(1000 + i as u64, 1200))
                    .collect();
                let started = Instant::now();
                let period = Duration::from_secs_f64(1.0 / hz);
                let mut next = Instant::now();
                let mut sent = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    let t = started.elapsed().as_secs_f64();
                    for (i, id) in ids.iter().enumerate() {
                        let b = traces[i].at(t % 1200.0);
                        let insight = i % 2 == 0;
                        let d = decide(
                            &lut,
                            &Inputs {
                                bandwidth_mbps: b,
                                level: avery_lut::Level::Insight,
                                goal: MissionGoal::Accuracy,
                                min_rate_pps: 0.5,
                                min_fidelity: None,
                            },
                        );
                        let (tier, pps, none) = match (&d, insight) {
                            (Decision::Insight { tier, pps }, true) => {
                                (Some(tier.clone()), *pps as f32, false)
                            }
                            (Decision::NoFeasibleTier { .. }, true) => (None, 1.0, true),
                            _ => (None, 1.0, false),
                        };
                        let pose = flights[i].as_ref().map(|s| s.pose(t)).unwrap_or_default();
                        let tele = Telemetry {
                            uav: id.clone(),
                            group: format!("sim-{}", i % 5),
                            at_ms: avery_mesh::now_ms(),
                            bandwidth_mbps: b as f32,
                            stream: if tier.is_some() {
                                Level::Insight
                            } else {
                                Level::Context
                            },
                            tier,
                            no_feasible_tier: none,
                            pps,
                            edge_ms: 0.0,
                            queue_depth: 0,
                            intent_id: None,
                            link_mbps: Some(b as f32),
                            needed_mbps: None,
                            workers: 0,
                            unanswered: 0,
                            redispatched: 0,
                            refused: 0,
                            busy_replies: 0,
                            position: pose.position,
                            heading_deg: pose.heading_deg,
                            battery_percent: pose.battery_percent,
                            battery_v: pose.battery_v,
                        };
                        if let Ok(bytes) = avery_protocol::encode(&Message::Telemetry(tele)) {
                            if session
                                .put(&keys::telemetry(id), bytes, Stream::Telemetry)
                                .is_ok()
                            {
                                sent += 1;
                            }
                        }
                    }
                    next += period;
                    let now = Instant::now();
                    if next > now {
                        std::thread::sleep(next - now);
                    } else {
                        next = now;
                    }
                }
                sent
            })
            .map_err(|e| Error::Config(format!("cannot start a thread: {e}")))?
    };
    Ok(SimFleet {
        stop,
        thread: Some(thread),
        session,
    })
}
