//! The dashboard's Prometheus metrics, `avery_dashboard_*`, on its own HTTP port at `/metrics`
//! behind its login (scrape with `Authorization: Bearer TOKEN`): read from what it keeps when
//! scraped.

use std::sync::atomic::Ordering;
use std::sync::Arc;

use avery_metrics::{Exposition, Metrics};

use crate::Dashboard;

/// The metrics of `dash`.
pub(crate) fn exposition(dash: &Arc<Dashboard>) -> Arc<Exposition> {
    let mut m = Metrics::new("dashboard");
    let d = dash.clone();
    m.counter(
        "malformed_messages",
        "Messages from the mesh that did not decode or named someone else.",
        move || d.malformed.load(Ordering::Relaxed),
    );
    let d = dash.clone();
    m.counter(
        "forged_answers",
        "Answers refused: from a worker the packet was not sent to.",
        move || d.forged.load(Ordering::Relaxed),
    );
    let d = dash.clone();
    m.counter(
        "duplicate_answers",
        "Second answers to one packet, dropped.",
        move || d.with_state(|s| s.duplicate_answers),
    );
    let d = dash.clone();
    m.counter(
        "busy_replies",
        "Busy replies seen from every worker.",
        move || d.with_state(|s| s.busy_replies),
    );
    let d = dash.clone();
    m.gauge(
        "answers_kept",
        "Answers kept (bounded by the retention).",
        move || d.with_state(|s| s.answers.len() as f64),
    );
    let d = dash.clone();
    m.gauge(
        "uavs_online",
        "Drones whose liveliness token is up.",
        move || d.with_state(|s| s.uavs.values().filter(|u| u.online).count() as f64),
    );
    let d = dash.clone();
    m.gauge(
        "workers_online",
        "Workers whose liveliness token is up.",
        move || d.with_state(|s| s.workers.values().filter(|w| w.online).count() as f64),
    );
    let d = dash.clone();
    m.gauges(
        "uavs_by_tier",
        "Online drones streaming Insight, by tier.",
        "tier",
        move || {
            d.with_state(|s| {
                let mut by: std::collections::BTreeMap<String, f64> = Default::default();
                for u in s.uavs.values().filter(|u| u.online) {
                    if let Some(t) = &u.tier {
                        *by.entry(t.clone()).or_default() += 1.0;
                    }
                }
                by.into_iter().collect()
            })
        },
    );
    let d = dash.clone();
    m.gauge(
        "uavs_unanswered_packets",
        "Packets the online drones have sent and not had answered (their telemetry).",
        move || {
            d.with_state(|s| {
                s.uavs
                    .values()
                    .filter(|u| u.online)
                    .map(|u| f64::from(u.unanswered))
                    .sum()
            })
        },
    );
    type Field = fn(&crate::store::StoreStats) -> u64;
    let store: [(&str, &str, Field); 4] = [
        ("store_commits", "Records committed to the store.", |s| {
            s.committed
        }),
        ("store_batches", "Store transactions.", |s| s.batches),
        (
            "store_dropped",
            "Records the store's queue had no room for.",
            |s| s.dropped,
        ),
        ("store_failed", "Store writes that failed.", |s| s.failed),
    ];
    for (name, help, field) in store {
        let d = dash.clone();
        m.counter(name, help, move || field(&d.store.stats()));
    }
    m.build()
}
