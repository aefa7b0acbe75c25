//! Faults an ops engineer would try, on separate `avery` processes over loopback mutual TLS
//! with the shipped access control: a drone that joins late or restarts, a worker that hangs
//! (SIGSTOP) or is killed, a router restart, a dashboard restart. A wiretap counts every
//! addressed packet and every answer by packet id: nothing may be lost or answered twice.

#[allow(dead_code)]
#[path = "../src/lab.rs"]
mod lab;

use std::time::Duration;

use lab::{Lab, Totals};

const INSIGHT: &str = "Highlight the people on the red roof";

fn lab() -> Lab {
    Lab::new(std::path::Path::new(env!("CARGO_BIN_EXE_avery"))).expect("a lab")
}

fn streaming(lab: &Lab, uav: &str, from_s: f64, timeout: Duration) -> Option<f64> {
    lab.wait_log(timeout, |log| log.first_packet_after(uav, from_s).is_some())
        .then(|| lab.with_log(|l| l.first_packet_after(uav, from_s).unwrap()))
}

/// Waits (up to `drain`) until every packet first seen in the window is answered, then counts.
fn settle(lab: &Lab, from_s: f64, to_s: f64, drain: Duration) -> Totals {
    lab.wait_log(drain, |log| log.totals(from_s, to_s).lost == 0);
    lab.with_log(|log| log.totals(from_s, to_s))
}

fn check(what: &str, t: &Totals, max_gap_s: f64, lab: &Lab) {
    eprintln!("{what}: {t:?}");
    let logs = || {
        ["uav-1", "uav-2", "worker-1", "worker-2", "router"]
            .map(|n| format!("--- {n}\n{}", lab.log_tail(n, 15)))
            .join("\n")
    };
    assert!(t.packets_sent > 0, "{what}: no packet was sent\n{}", logs());
    assert_eq!(t.lost, 0, "{what}: packets lost: {t:?}\n{}", logs());
    assert_eq!(
        t.answers_duplicate,
        0,
        "{what}: duplicate answers: {t:?}\n{}",
        logs()
    );
    assert!(
        t.max_gap_s <= max_gap_s,
        "{what}: an answer gap of {:.2} s (at most {max_gap_s} s)\n{}",
        t.max_gap_s,
        logs()
    );
}

#[test]
fn nothing_is_lost_to_late_joins_hangs_kills_and_restarts() {
    let mut lab = lab();
    let data = lab.dir().join("dashboard-data");
    lab.router().unwrap();
    lab.tap().unwrap();
    let dash = lab.dashboard(&data).unwrap();
    for w in ["worker-1", "worker-2"] {
        lab.worker(w, &[]).unwrap();
    }
    let rate = ["--max-insight-pps", "4"];
    lab.agent("uav-1", "north", &rate).unwrap();
    // The dashboard knows uav-1 (its token) before an intent can name the fleet's drones.
    lab::wait_for_a_drone(&lab, &dash, "uav-1", Duration::from_secs(60)).unwrap();
    let intent = lab::post_intent(&dash, &serde_json::json!({"target": "fleet", "prompt": INSIGHT, "level": "insight", "min_rate_pps": 0.5})).unwrap();
    assert!(
        lab.wait_log(Duration::from_secs(60), |l| l.answers_after("uav-1", 0.0)
            >= 5),
        "uav-1 is not answered\n{}",
        lab.log_tail("uav-1", 20)
    );

    // 1. A drone that starts after the fleet intent streams for it within 5 s.
    lab.agent("uav-2", "north", &rate).unwrap();
    let started = lab.started_s("uav-2").unwrap();
    let first = streaming(&lab, "uav-2", started, Duration::from_secs(30)).unwrap_or_else(|| {
        panic!(
            "the late drone never streamed\n{}",
            lab.log_tail("uav-2", 30)
        )
    });
    eprintln!(
        "late joiner: streaming {:.2} s after its process started",
        first - started
    );
    assert!(
        first - started <= 5.0,
        "the late drone streamed only {:.2} s after it started",
        first - started
    );

    // 2. A drone killed mid-intent resumes it when it comes back.
    lab.stop("uav-2", "KILL").unwrap();
    lab.restart("uav-2").unwrap();
    let started = lab.started_s("uav-2").unwrap();
    let first = streaming(&lab, "uav-2", started, Duration::from_secs(30)).unwrap_or_else(|| {
        panic!(
            "the restarted drone never resumed\n{}",
            lab.log_tail("uav-2", 30)
        )
    });
    eprintln!(
        "restarted drone: streaming {:.2} s after its process started",
        first - started
    );
    assert!(
        first - started <= 5.0,
        "the restarted drone resumed only {:.2} s after it started",
        first - started
    );
    assert!(
        lab.wait_log(Duration::from_secs(30), |l| l.answers_after("uav-2", first)
            >= 3),
        "the restarted drone is not answered"
    );

    // 3. A worker hung for 30 s: at most 2 s without answers, none lost, none twice.
    let from = lab.now();
    lab.signal("worker-1", "STOP").unwrap();
    std::thread::sleep(Duration::from_secs(30));
    lab.signal("worker-1", "CONT").unwrap();
    std::thread::sleep(Duration::from_secs(5));
    let to = lab.now();
    let t = settle(&lab, from, to, Duration::from_secs(15));
    check("worker hung 30 s", &t, 2.0, &lab);
    // The deadline path did the work: packets the hung worker held were sent again, and it
    // answered nothing while stopped (nor its late copies after).
    let (resent, by_hung) = lab.with_log(|l| {
        let resent = l
            .packets
            .values()
            .filter(|p| p.first_s >= from && p.first_s < to && p.sends >= 2)
            .count();
        (
            resent,
            l.answers
                .iter()
                .filter(|a| a.worker == "worker-1" && a.at_s >= from + 0.5 && a.at_s < from + 30.0)
                .count(),
        )
    });
    eprintln!("worker hung 30 s: {resent} packets re-sent past their deadline");
    assert!(
        resent >= 1,
        "no packet was re-sent: was the worker hung at all?"
    );
    assert_eq!(by_hung, 0, "the stopped worker answered");

    // 4. A worker killed mid-stream loses nothing.
    let from = lab.now();
    lab.stop("worker-2", "KILL").unwrap();
    std::thread::sleep(Duration::from_secs(4));
    lab.restart("worker-2").unwrap();
    std::thread::sleep(Duration::from_secs(6));
    let to = lab.now();
    let t = settle(&lab, from, to, Duration::from_secs(15));
    check("worker killed", &t, 5.0, &lab);

    // 5. A router restart: the mesh recovers and nothing the wiretap saw is lost.
    let from = lab.now();
    lab.stop("router", "KILL").unwrap();
    let down = lab.now();
    std::thread::sleep(Duration::from_secs(3));
    let during = lab.with_log(|l| l.answers.iter().filter(|a| a.at_s > down + 0.3).count());
    assert_eq!(
        during, 0,
        "answers while the router was down: the mesh does not go through it"
    );
    lab.restart("router").unwrap();
    let back = lab.now();
    for uav in ["uav-1", "uav-2"] {
        assert!(
            lab.wait_log(Duration::from_secs(30), |l| l.answers_after(uav, back) >= 3),
            "{uav} did not recover after the router restart\n{}",
            lab.log_tail(uav, 30)
        );
    }
    eprintln!(
        "router restart: answers again {:.2} s after the router came back",
        lab.with_log(|l| l
            .answers
            .iter()
            .find(|a| a.at_s >= back)
            .map(|a| a.at_s - back)
            .unwrap_or(f64::NAN))
    );
    let to = lab.now();
    let t = settle(&lab, from, to, Duration::from_secs(15));
    check("router restarted", &t, 60.0, &lab);

    // 6. A dashboard restart keeps every answer and intent.
    let answers = |v: serde_json::Value| -> Vec<String> {
        v["answers"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a["id"].as_str().unwrap().to_string())
            .collect()
    };
    let before = answers(lab::get(&dash, "/api/answers?limit=500").unwrap());
    let intents_before = lab::get(&dash, "/api/intents").unwrap();
    assert!(
        before.len() >= 50,
        "only {} answers before the restart",
        before.len()
    );
    assert!(intents_before["intents"]
        .as_array()
        .unwrap()
        .iter()
        .any(|i| i["id"] == intent.as_str()));
    lab.stop("dashboard", "INT").unwrap();
    let dash = lab.dashboard(&data).unwrap();
    let after = answers(lab::get(&dash, "/api/answers?limit=2000").unwrap());
    let missing: Vec<&String> = before.iter().filter(|id| !after.contains(id)).collect();
    assert!(
        missing.is_empty(),
        "{} of {} answers lost in the dashboard restart",
        missing.len(),
        before.len()
    );
    assert_eq!(
        lab::get(&dash, "/api/intents").unwrap(),
        intents_before,
        "the intents changed in the restart"
    );
}
