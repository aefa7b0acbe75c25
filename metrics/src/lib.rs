//! Prometheus metrics of AVERY's processes, with the Prometheus project's own client
//! (`prometheus-client`, OpenMetrics text).
//!
//! The processes already keep their counters (atomics the agent, the worker and the dashboard
//! report in telemetry and JSON): a [`Metrics`] reads them when scraped, so nothing is counted
//! twice and no hot path changes. Latencies are [`Histogram`]s the process observes. Names
//! follow the Prometheus conventions: `avery_<process>_<what>_total` for counters (the encoder
//! adds `_total`), base units (`_seconds`, `_bytes`).
//!
//! The binary serves `GET /metrics` for the processes with no HTTP server of their own (agent,
//! worker: `--metrics ADDR:PORT`, loopback unless [`check_listen`] is told otherwise); the
//! dashboard adds the route to its own, behind its login. This crate stays free of any server,
//! so the agent and the worker can keep histograms in it.

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::{Registry, Unit};

pub use prometheus_client::metrics::histogram::Histogram;

/// The content type of the exposition.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// A histogram of durations in seconds: 1 ms to about 33 s in doublings.
pub fn seconds_histogram() -> Histogram {
    Histogram::new(prometheus_client::metrics::histogram::exponential_buckets(
        0.001, 2.0, 16,
    ))
}

/// [`seconds_histogram`] as a field a `#[derive(Default)]` struct can hold.
#[derive(Debug, Clone)]
pub struct SecondsHistogram(pub Histogram);

impl Default for SecondsHistogram {
    fn default() -> Self {
        Self(seconds_histogram())
    }
}

/// [`count_histogram`] as a field a `#[derive(Default)]` struct can hold.
#[derive(Debug, Clone)]
pub struct CountHistogram(pub Histogram);

impl Default for CountHistogram {
    fn default() -> Self {
        Self(count_histogram())
    }
}

/// A histogram of small counts (batch sizes): 1, 2, 4, ... 128.
pub fn count_histogram() -> Histogram {
    Histogram::new(prometheus_client::metrics::histogram::exponential_buckets(
        1.0, 2.0, 8,
    ))
}

/// A row of [`Metrics::atomic_counters`]: name, help, and the counter it reads.
pub type AtomicCounter<S> = (&'static str, &'static str, fn(&S) -> &AtomicU64);

type Read<T> = Box<dyn Fn() -> T + Send + Sync>;
type ReadLabelled<T> = Box<dyn Fn() -> Vec<(String, T)> + Send + Sync>;

enum Value {
    Counter(Read<u64>),
    Gauge(Read<f64>),
    Counters(&'static str, ReadLabelled<u64>),
    Gauges(&'static str, ReadLabelled<f64>),
}

struct Family {
    name: String,
    help: String,
    unit: Option<Unit>,
    value: Value,
}

/// The values read when scraped.
#[derive(Default)]
struct Readings(Vec<Family>);

impl fmt::Debug for Readings {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_list()
            .entries(self.0.iter().map(|m| &m.name))
            .finish()
    }
}

impl Collector for Readings {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), fmt::Error> {
        for m in &self.0 {
            let unit = m.unit.as_ref();
            match &m.value {
                Value::Counter(read) => {
                    let c = ConstCounter::new(read());
                    c.encode(encoder.encode_descriptor(
                        &m.name,
                        &m.help,
                        unit,
                        c.metric_type(),
                    )?)?;
                }
                Value::Gauge(read) => {
                    let g = ConstGauge::new(read());
                    g.encode(encoder.encode_descriptor(
                        &m.name,
                        &m.help,
                        unit,
                        g.metric_type(),
                    )?)?;
                }
                Value::Counters(label, read) => {
                    let values = read();
                    let kind = ConstCounter::new(0u64).metric_type();
                    let mut family = encoder.encode_descriptor(&m.name, &m.help, unit, kind)?;
                    for (value_of, v) in values {
                        let labels = [(*label, value_of.as_str())];
                        ConstCounter::new(v).encode(family.encode_family(&labels)?)?;
                    }
                }
                Value::Gauges(label, read) => {
                    let values = read();
                    let kind = ConstGauge::new(0.0f64).metric_type();
                    let mut family = encoder.encode_descriptor(&m.name, &m.help, unit, kind)?;
                    for (value_of, v) in values {
                        let labels = [(*label, value_of.as_str())];
                        ConstGauge::new(v).encode(family.encode_family(&labels)?)?;
                    }
                }
            }
        }
        Ok(())
    }
}

/// One process's metrics, `avery_<process>_...`.
pub struct Metrics {
    registry: Registry,
    readings: Readings,
}

impl fmt::Debug for Metrics {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Metrics")
            .field("readings", &self.readings)
            .finish_non_exhaustive()
    }
}

impl Metrics {
    /// Metrics named `avery_<process>_...`.
    pub fn new(process: &str) -> Self {
        Self {
            registry: Registry::with_prefix(format!("avery_{process}")),
            readings: Readings::default(),
        }
    }

    fn push(&mut self, name: &str, help: &str, unit: Option<Unit>, value: Value) -> &mut Self {
        self.readings.0.push(Family {
            name: name.to_string(),
            help: help.to_string(),
            unit,
            value,
        });
        self
    }

    /// A counter read when scraped (`_total` is added).
    pub fn counter(
        &mut self,
        name: &str,
        help: &str,
        read: impl Fn() -> u64 + Send + Sync + 'static,
    ) -> &mut Self {
        self.push(name, help, None, Value::Counter(Box::new(read)))
    }

    /// One counter per row of `table` (name, help, the atomic it reads in `stats`).
    pub fn atomic_counters<S: Send + Sync + 'static>(
        &mut self,
        stats: &Arc<S>,
        table: &[AtomicCounter<S>],
    ) -> &mut Self {
        for &(name, help, field) in table {
            let s = stats.clone();
            self.counter(name, help, move || field(&s).load(Ordering::Relaxed));
        }
        self
    }

    /// Counters of one family by `label` (`read` gives each label value's count).
    pub fn counters(
        &mut self,
        name: &str,
        help: &str,
        label: &'static str,
        read: impl Fn() -> Vec<(String, u64)> + Send + Sync + 'static,
    ) -> &mut Self {
        self.push(name, help, None, Value::Counters(label, Box::new(read)))
    }

    /// A gauge read when scraped.
    pub fn gauge(
        &mut self,
        name: &str,
        help: &str,
        read: impl Fn() -> f64 + Send + Sync + 'static,
    ) -> &mut Self {
        self.push(name, help, None, Value::Gauge(Box::new(read)))
    }

    /// Gauges of one family by `label`.
    pub fn gauges(
        &mut self,
        name: &str,
        help: &str,
        label: &'static str,
        read: impl Fn() -> Vec<(String, f64)> + Send + Sync + 'static,
    ) -> &mut Self {
        self.push(name, help, None, Value::Gauges(label, Box::new(read)))
    }

    /// A histogram the process observes, in seconds (`_seconds` is added).
    pub fn seconds(&mut self, name: &str, help: &str, histogram: &Histogram) -> &mut Self {
        self.registry
            .register_with_unit(name, help, Unit::Seconds, histogram.clone());
        self
    }

    /// A histogram of counts the process observes.
    pub fn histogram(&mut self, name: &str, help: &str, histogram: &Histogram) -> &mut Self {
        self.registry.register(name, help, histogram.clone());
        self
    }

    /// Done: what is scraped.
    pub fn build(mut self) -> Arc<Exposition> {
        self.registry
            .register_collector(Box::new(std::mem::take(&mut self.readings)));
        Arc::new(Exposition {
            registry: self.registry,
        })
    }
}

/// A process's metrics, ready to scrape.
#[derive(Debug)]
pub struct Exposition {
    registry: Registry,
}

impl Exposition {
    /// The OpenMetrics text of every metric now.
    pub fn render(&self) -> String {
        let mut out = String::new();
        // Writing into a String cannot fail; a metric that fails to encode is a bug here.
        if let Err(e) = prometheus_client::encoding::text::encode(&mut out, &self.registry) {
            tracing::error!("encoding the metrics: {e}");
        }
        out
    }
}

/// `--metrics ADDR`: loopback, or anywhere with `insecure` (the endpoint has no login; the caller
/// warns). The refusal names the flags.
pub fn check_listen(addr: std::net::SocketAddr, insecure: bool) -> Result<(), String> {
    if addr.ip().is_loopback() || insecure {
        Ok(())
    } else {
        Err(format!(
            "--metrics {addr}: the endpoint has no login, so it listens on loopback only (127.0.0.1 or ::1); give --metrics-insecure to listen there anyway"
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> prometheus_parse::Scrape {
        let lines = text.lines().map(|l| Ok(l.to_string()));
        prometheus_parse::Scrape::parse(lines).expect("Prometheus text")
    }

    fn value(scrape: &prometheus_parse::Scrape, name: &str, label: Option<(&str, &str)>) -> f64 {
        let s = scrape
            .samples
            .iter()
            .find(|s| s.metric == name && label.is_none_or(|(k, v)| s.labels.get(k) == Some(v)))
            .unwrap_or_else(|| panic!("no sample {name} {label:?} in {:?}", scrape.samples));
        match s.value {
            prometheus_parse::Value::Counter(v)
            | prometheus_parse::Value::Gauge(v)
            | prometheus_parse::Value::Untyped(v) => v,
            ref other => panic!("{name}: {other:?}"),
        }
    }

    #[test]
    fn counters_are_read_when_scraped_and_named_by_the_conventions() {
        let packets = Arc::new(AtomicU64::new(3));
        let latency = seconds_histogram();
        let mut m = Metrics::new("agent");
        let p = packets.clone();
        m.counter("packets_sent", "Packets through the link.", move || {
            p.load(Ordering::Relaxed)
        })
        .counters(
            "insight_packets",
            "Insight packets by tier.",
            "tier",
            || vec![("high_accuracy".into(), 2), ("balanced".into(), 5)],
        )
        .gauge("queue_depth", "Packets waiting.", || 1.5)
        .seconds("answer_latency", "From send to answer.", &latency);
        let metrics = m.build();
        latency.observe(0.02);
        latency.observe(0.3);
        packets.fetch_add(4, Ordering::Relaxed);
        let text = metrics.render();
        let scrape = parse(&text);
        assert_eq!(value(&scrape, "avery_agent_packets_sent_total", None), 7.0);
        assert_eq!(
            value(
                &scrape,
                "avery_agent_insight_packets_total",
                Some(("tier", "balanced"))
            ),
            5.0
        );
        assert_eq!(value(&scrape, "avery_agent_queue_depth", None), 1.5);
        let h = scrape
            .samples
            .iter()
            .find(|s| s.metric == "avery_agent_answer_latency_seconds")
            .unwrap_or_else(|| panic!("no histogram in {text}"));
        match &h.value {
            prometheus_parse::Value::Histogram(buckets) => {
                let at = |le: f64| buckets.iter().find(|b| b.less_than == le).unwrap().count;
                assert_eq!(at(0.032), 1.0, "{buckets:?}");
                assert_eq!(at(f64::INFINITY), 2.0);
            }
            other => panic!("not a histogram: {other:?}"),
        }
        assert!(
            text.contains("# HELP avery_agent_packets_sent Packets through the link."),
            "{text}"
        );
    }

    #[test]
    fn listens_on_loopback_and_elsewhere_only_when_told() {
        assert!(check_listen("127.0.0.1:9100".parse().unwrap(), false).is_ok());
        assert!(check_listen("[::1]:9100".parse().unwrap(), false).is_ok());
        let refused = check_listen("0.0.0.0:9100".parse().unwrap(), false).unwrap_err();
        assert!(refused.contains("--metrics-insecure"), "{refused}");
        assert!(check_listen("0.0.0.0:9100".parse().unwrap(), true).is_ok());
    }
}
