//! Every process's `/metrics`, read by a Prometheus text-format parser, on separate `avery`
//! processes over loopback mutual TLS: the agent's and the worker's on `--metrics`, the
//! dashboard's on its own port behind its login. The counters move with the mesh's work.

#[allow(dead_code)]
#[path = "../src/lab.rs"]
mod lab;

use std::net::SocketAddr;
use std::time::{Duration, Instant};

fn scrape(text: &str) -> prometheus_parse::Scrape {
    prometheus_parse::Scrape::parse(text.lines().map(|l| Ok(l.to_string())))
        .unwrap_or_else(|e| panic!("not Prometheus text ({e}):\n{text}"))
}

fn sample(s: &prometheus_parse::Scrape, name: &str) -> Option<f64> {
    s.samples
        .iter()
        .find(|x| x.metric == name)
        .and_then(|x| match x.value {
            prometheus_parse::Value::Counter(v)
            | prometheus_parse::Value::Gauge(v)
            | prometheus_parse::Value::Untyped(v) => Some(v),
            _ => None,
        })
}

fn metrics_of(addr: SocketAddr) -> Option<prometheus_parse::Scrape> {
    let r = avery_dashboard::client::get(addr, "/metrics").ok()?;
    (r.status == 200).then(|| scrape(&String::from_utf8_lossy(&r.body)))
}

#[test]
fn every_process_serves_prometheus_metrics_that_move_with_the_work() {
    let mut lab = lab::Lab::new(std::path::Path::new(env!("CARGO_BIN_EXE_avery"))).unwrap();
    let data = lab.dir().join("dashboard-data");
    lab.router().unwrap();
    let dash = lab.dashboard(&data).unwrap();
    let port = || avery_mesh::free_loopback_port().unwrap();
    let (worker_at, agent_at): (SocketAddr, SocketAddr) = (
        format!("127.0.0.1:{}", port()).parse().unwrap(),
        format!("127.0.0.1:{}", port()).parse().unwrap(),
    );
    lab.worker(
        "worker-1",
        &["--metrics", &worker_at.to_string(), "--threads", "1"],
    )
    .unwrap();
    lab.agent(
        "uav-1",
        "north",
        &["--max-insight-pps", "4", "--metrics", &agent_at.to_string()],
    )
    .unwrap();
    lab::wait_for_a_drone(&lab, &dash, "uav-1", Duration::from_secs(60)).unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    lab::post_intent(
        &dash,
        &serde_json::json!({"target": "uav:uav-1", "prompt": "Highlight the people on the red roof", "level": "insight", "min_rate_pps": 0.5}),
    )
    .unwrap();
    let answered =
        |s: &prometheus_parse::Scrape| sample(s, "avery_agent_answers_total").unwrap_or(0.0);
    let agent = loop {
        if let Some(s) = metrics_of(agent_at).filter(|s| answered(s) >= 3.0) {
            break s;
        }
        assert!(
            Instant::now() < deadline + Duration::from_secs(60),
            "the agent's metrics never showed 3 answers\n{}",
            lab.log_tail("uav-1", 20)
        );
        std::thread::sleep(Duration::from_millis(300));
    };
    for name in [
        "avery_agent_insight_packets_total",
        "avery_agent_bytes_sent_total",
        "avery_agent_unanswered_packets",
    ] {
        assert!(sample(&agent, name).is_some(), "{name} missing");
    }
    assert!(sample(&agent, "avery_agent_bytes_sent_total").unwrap() > 0.0);
    let latency = agent
        .samples
        .iter()
        .find(|s| s.metric == "avery_agent_answer_latency_seconds")
        .expect("the answer latency histogram");
    match &latency.value {
        prometheus_parse::Value::Histogram(b) => {
            let all = b.iter().find(|b| b.less_than.is_infinite()).unwrap().count;
            assert!(all >= 3.0, "{b:?}");
        }
        other => panic!("not a histogram: {other:?}"),
    }
    let by_tier = agent
        .samples
        .iter()
        .filter(|s| s.metric == "avery_agent_insight_packets_by_tier_total")
        .count();
    assert!(by_tier >= 1, "no Insight packet counted by tier");

    let worker = metrics_of(worker_at).expect("the worker's /metrics");
    assert!(
        lab.log_tail("worker-1", 20).contains("compute threads: 1"),
        "--threads 1 is not what the worker says it runs\n{}",
        lab.log_tail("worker-1", 20)
    );
    assert!(sample(&worker, "avery_worker_packets_answered_total").unwrap() >= 3.0);
    assert!(sample(&worker, "avery_worker_queue_depth").is_some());

    let unauthenticated = avery_dashboard::client::get(dash.addr, "/metrics").unwrap();
    assert_eq!(
        unauthenticated.status, 401,
        "the dashboard's metrics need a login"
    );
    let r = avery_dashboard::client::get_auth(dash.addr, "/metrics", &dash.token).unwrap();
    assert_eq!(r.status, 200);
    let board = scrape(&String::from_utf8_lossy(&r.body));
    assert_eq!(sample(&board, "avery_dashboard_uavs_online"), Some(1.0));
    assert_eq!(sample(&board, "avery_dashboard_workers_online"), Some(1.0));
    assert!(sample(&board, "avery_dashboard_answers_kept").unwrap() >= 1.0);

    // Beyond loopback without --metrics-insecure, a worker refuses to start.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_avery"))
        .args([
            "worker",
            "--id",
            "worker-2",
            "--metrics",
            "0.0.0.0:1",
            "--duration",
            "1",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--metrics-insecure"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
