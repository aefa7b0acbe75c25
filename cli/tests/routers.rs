//! The deployment of `router-config/` built out of network namespaces, each one a host: this
//! process's namespace is the cloud (the cloud router, a worker, the dashboard, the wiretap), and
//! two namespaces are ground stations, each with its router and its drone. Veths join each
//! ground station to the cloud and the two ground stations to each other (the drones' radio
//! reaches both). The routers run the shipped files (their placeholder addresses replaced by
//! `--listen` and `--connect`) with mutual TLS and the fleet's access control. A fleet intent
//! reaches both drones, answers come back, and when one ground-station router stops its drone
//! goes on through the other within 5 s. Needs root (`AVERY_SKIP_KERNEL_TESTS=1` skips it).

#[allow(dead_code)]
#[path = "../src/lab.rs"]
mod lab;
#[path = "support/namespaces.rs"]
mod support;

use std::process::Command;
use std::time::Duration;

use lab::Lab;

const INSIGHT: &str = "Highlight the people on the red roof";
/// The ground-station routers' port, inside their namespaces.
const GS_PORT: u16 = 7448;

fn ip(args: &[&str]) {
    let out = Command::new("ip").args(args).output().unwrap();
    assert!(
        out.status.success(),
        "ip {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Two ground-station namespaces and their veths; removed on drop (with the veths' other ends).
struct Hosts {
    gs: [String; 2],
    cloud_ends: [String; 2],
    /// `10.NET.0.0/16`, free on this machine when made.
    net: u8,
}

impl Hosts {
    fn new() -> Self {
        let used = String::from_utf8(
            Command::new("ip")
                .args(["-o", "-4", "addr", "show"])
                .output()
                .unwrap()
                .stdout,
        )
        .unwrap();
        let start = (std::process::id() % 100) as u8;
        let net = (0..100u8)
            .map(|i| 150 + (start + i) % 100)
            .find(|n| !used.contains(&format!(" 10.{n}.")))
            .expect("a free 10.x.0.0/16");
        let tag = std::process::id();
        let hosts = Self {
            gs: [format!("avr{tag}g1"), format!("avr{tag}g2")],
            cloud_ends: [format!("avr{tag}c1"), format!("avr{tag}c2")],
            net,
        };
        for (i, ns) in hosts.gs.iter().enumerate() {
            ip(&["netns", "add", ns]);
            ip(&["-n", ns, "link", "set", "lo", "up"]);
            // The uplink to the cloud: 10.NET.(i+1).1 here, .2 at the ground station.
            let (here, there) = (&hosts.cloud_ends[i], format!("avr{tag}u{}", i + 1));
            ip(&["link", "add", here, "type", "veth", "peer", "name", &there]);
            ip(&["link", "set", &there, "netns", ns]);
            ip(&[
                "addr",
                "add",
                &format!("{}/30", hosts.cloud(i)),
                "dev",
                here,
            ]);
            ip(&["link", "set", here, "up"]);
            let addr = format!("10.{net}.{}.2/30", i + 1);
            ip(&["-n", ns, "addr", "add", &addr, "dev", &there]);
            ip(&["-n", ns, "link", "set", &there, "up"]);
        }
        // The radio between the two ground stations: 10.NET.3.1 at the first, .2 at the second.
        let (a, b) = (format!("avr{tag}x1"), format!("avr{tag}x2"));
        ip(&[
            "-n",
            &hosts.gs[0],
            "link",
            "add",
            &a,
            "type",
            "veth",
            "peer",
            "name",
            &b,
        ]);
        ip(&["-n", &hosts.gs[0], "link", "set", &b, "netns", &hosts.gs[1]]);
        for (i, dev) in [&a, &b].into_iter().enumerate() {
            let ns = &hosts.gs[i];
            ip(&[
                "-n",
                ns,
                "addr",
                "add",
                &format!("{}/30", hosts.radio(i)),
                "dev",
                dev,
            ]);
            ip(&["-n", ns, "link", "set", dev, "up"]);
        }
        hosts
    }

    /// The cloud's address on ground station `i`'s uplink.
    fn cloud(&self, i: usize) -> String {
        format!("10.{}.{}.1", self.net, i + 1)
    }

    /// Ground station `i`'s address on the radio between the two.
    fn radio(&self, i: usize) -> String {
        format!("10.{}.3.{}", self.net, i + 1)
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for ns in &self.gs {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
        for dev in &self.cloud_ends {
            let _ = Command::new("ip")
                .args(["link", "del", dev])
                .stderr(std::process::Stdio::null())
                .status();
        }
    }
}

/// The remote `address:port` of process `pid`'s established TCP connections in namespace `ns`.
fn peers(ns: &str, pid: u32) -> Vec<String> {
    let out = Command::new("ip")
        .args(["netns", "exec", ns, "ss", "-Htnp", "state", "established"])
        .output()
        .unwrap();
    let mut peers: Vec<String> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.contains(&format!("pid={pid},")))
        .filter_map(|l| l.split_whitespace().nth(3).map(String::from))
        .collect();
    peers.sort();
    peers.dedup();
    peers
}

#[test]
fn a_fleet_intent_crosses_three_routers_and_a_drone_fails_over_to_the_other_ground_station() {
    if !support::may_make_namespaces("the multi-router test") {
        return;
    }
    // Declared first, dropped last: the lab's processes stop before their namespaces go.
    let hosts = Hosts::new();
    let mut lab = Lab::new(std::path::Path::new(env!("CARGO_BIN_EXE_avery"))).unwrap();
    let port = avery_mesh::free_loopback_port().unwrap();
    let at = |host: &str, port: u16| format!("tls/{host}:{port}");
    let gs_ids = ["gs-1", "gs-2"];
    let gs_files = [
        "ground-station-router.json5",
        "ground-station-2-router.json5",
    ];

    // Certificates naming the addresses each router is dialled at.
    lab.reissue_router("cloud", &[&hosts.cloud(0), &hosts.cloud(1)])
        .unwrap();
    for (i, id) in gs_ids.iter().enumerate() {
        lab.reissue_router(id, &[&hosts.radio(i)]).unwrap();
    }

    // The cloud: its router on loopback and on both uplinks; the wiretap (as the shipped
    // fleet's `router`, which may see everything), the dashboard and a worker dial loopback.
    let cloud_listen = [
        at("127.0.0.1", port),
        at(&hosts.cloud(0), port),
        at(&hosts.cloud(1), port),
    ];
    lab.router_from(None, "cloud-router.json5", "cloud", &cloud_listen, &[])
        .unwrap();
    lab.set_endpoint(&at("127.0.0.1", port), "router");
    lab.tap().unwrap();
    let data = lab.dir().join("dashboard-data");
    let dash = lab.dashboard(&data).unwrap();
    lab.worker("worker-1", &[]).unwrap();

    // The ground stations, each connected up to the cloud, with a drone that dials its own
    // station first and the other over the radio second.
    let drones = [("uav-1", "north"), ("uav-3", "south")];
    for i in 0..2 {
        let ns = Some(hosts.gs[i].as_str());
        let listen = [at("127.0.0.1", GS_PORT), at(&hosts.radio(i), GS_PORT)];
        let up = [at(&hosts.cloud(i), port)];
        lab.router_from(ns, gs_files[i], gs_ids[i], &listen, &up)
            .unwrap();
        let routers = [at("127.0.0.1", GS_PORT), at(&hosts.radio(1 - i), GS_PORT)];
        let (id, group) = drones[i];
        lab.agent_via(ns, id, group, &routers, &["--max-insight-pps", "4"])
            .unwrap();
    }
    let logs = |lab: &Lab| {
        ["uav-1", "uav-3", "gs-1", "gs-2", "cloud", "worker-1"]
            .map(|n| format!("--- {n}\n{}", lab.log_tail(n, 12)))
            .join("\n")
    };
    for (id, _) in drones {
        if let Err(e) = lab::wait_for_a_drone(&lab, &dash, id, Duration::from_secs(60)) {
            panic!("{e}\n{}", logs(&lab));
        }
    }

    // One fleet intent from the cloud's dashboard reaches both ground stations' drones, and
    // their answers come back.
    lab::post_intent(
        &dash,
        &serde_json::json!({"target": "fleet", "prompt": INSIGHT, "level": "insight", "min_rate_pps": 0.5}),
    )
    .unwrap();
    for (id, _) in drones {
        assert!(
            lab.wait_log(Duration::from_secs(60), |l| l.answers_after(id, 0.0) >= 3),
            "{id} is not answered through its ground station\n{}",
            logs(&lab)
        );
    }

    // Each drone dials its own station first.
    let uav_1 = lab.pid("uav-1").unwrap();
    let to_own = at("127.0.0.1", GS_PORT).replace("tls/", "");
    assert_eq!(
        peers(&hosts.gs[0], uav_1),
        [to_own],
        "uav-1 is not on its own ground station"
    );

    // The first ground station's router stops: its drone goes on through the second.
    let stopped = lab.now();
    lab.stop("gs-1", "TERM").unwrap();
    let back = lab.wait_log(Duration::from_secs(30), |l| {
        l.first_packet_after("uav-1", stopped).is_some()
    });
    assert!(back, "uav-1 never came back\n{}", logs(&lab));
    let first = lab.with_log(|l| l.first_packet_after("uav-1", stopped).unwrap());
    eprintln!(
        "uav-1 streams again {:.2} s after gs-1 stopped",
        first - stopped
    );
    assert!(
        first - stopped <= 5.0,
        "uav-1 took {:.2} s to come back through gs-2\n{}",
        first - stopped,
        logs(&lab)
    );
    assert!(
        lab.wait_log(Duration::from_secs(30), |l| l.answers_after("uav-1", first)
            >= 3),
        "uav-1 is not answered through gs-2\n{}",
        logs(&lab)
    );
    let to_other = at(&hosts.radio(1), GS_PORT).replace("tls/", "");
    assert_eq!(
        peers(&hosts.gs[0], uav_1),
        [to_other],
        "uav-1 is not on the other ground station over the radio"
    );
    // The other drone never lost its station.
    assert!(
        lab.wait_log(Duration::from_secs(30), |l| l
            .answers_after("uav-3", stopped)
            >= 3),
        "uav-3 stopped being answered\n{}",
        logs(&lab)
    );
}
