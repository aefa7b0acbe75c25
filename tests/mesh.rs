//! End to end over loopback mutual TLS through the embedded router (access control on): real agents, workers and the
//! dashboard, each with its own Zenoh client session, exactly as `avery demo` runs them.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use avery_agent::LinkConfig;
use avery_dashboard::auth::{Security, Users};
use avery_e2e::{
    drone, init_logs, intent, iou, lut, memory_store, model, put_intent, serial, wait_until, Mesh,
    Observer,
};
use avery_mesh::Stream;
use avery_protocol::{keys, AnswerBody, InsightPacket, Intent, Level, Message, Target};
use avery_uplink::{BandwidthMode, Trace};
use flood_synth::{scene_seed, Scene, SceneConfig, Split};

const T: Duration = Duration::from_secs(60);

fn publish(obs: &Observer, i: &Intent) {
    put_intent(obs.session(), i);
}

fn alive(obs: &Observer, key: &str, n: usize) -> bool {
    wait_until(T, || {
        obs.session().alive_now(key).is_ok_and(|up| up.len() >= n)
    })
}

#[test]
fn a_context_question_gets_text_and_an_insight_request_a_mask_identical_to_one_process() {
    let _s = serial();
    init_logs();
    let mesh = Mesh::start();
    let obs = Observer::new(&mesh);
    let worker = avery_worker::spawn("w-1", mesh.client_as("w-1"), model()).unwrap();
    let agent = avery_agent::spawn(
        drone("uav-a", "north", 16.0),
        mesh.client_as("uav-a"),
        model(),
        lut(),
    )
    .unwrap();
    assert!(
        alive(&obs, "avery/v1/alive/**", 2),
        "agent and worker tokens"
    );

    publish(
        &obs,
        &intent(
            "q-1",
            Target::Uav("uav-a".into()),
            "How many people are on the roofs?",
            Level::Context,
        ),
    );
    assert!(
        wait_until(T, || obs.answers().iter().any(|a| a.intent_id == "q-1")),
        "no text answer"
    );
    let text = obs
        .answers()
        .into_iter()
        .find(|a| a.intent_id == "q-1")
        .unwrap();
    match &text.body {
        AnswerBody::Text(t) => assert!(!t.trim().is_empty()),
        other => panic!("a Context question got {other:?}"),
    }
    assert_eq!(
        (
            text.uav.as_str(),
            text.worker.as_str(),
            text.tier.as_deref()
        ),
        ("uav-a", "w-1", None)
    );

    // A request the shipped weights answer with a sizeable mask, so the comparison means something.
    let prompt = "Outline all the roofs";
    publish(
        &obs,
        &intent("m-1", Target::Uav("uav-a".into()), prompt, Level::Insight),
    );
    assert!(
        wait_until(T, || obs
            .answers()
            .iter()
            .filter(|a| a.intent_id == "m-1")
            .count()
            >= 3),
        "no mask answers"
    );
    agent.stop();
    worker.stop();

    // The same frames, tiers and prompt through the model in this process, without the mesh.
    let m = model();
    let size = m.config().image.img_size as u32;
    let packets: BTreeMap<u64, InsightPacket> = obs
        .insight
        .lock()
        .unwrap()
        .iter()
        .filter_map(|(_, b)| match avery_protocol::decode(b) {
            Ok(Message::Insight(p)) => Some((p.frame_id, p)),
            _ => None,
        })
        .collect();
    let (mut checked, mut pixels) = (0, 0);
    for a in obs.answers().into_iter().filter(|a| a.intent_id == "m-1") {
        let AnswerBody::Mask { mask, .. } = &a.body else {
            panic!("an Insight request got {:?}", a.body)
        };
        let mesh_mask = mask.decode().unwrap();
        let p = &packets[&a.frame_id];
        assert_eq!(a.tier.as_deref(), Some(p.tier.as_str()));
        let frame = Scene::generate(
            scene_seed(Split::Val, 0, a.frame_id),
            &SceneConfig {
                width: size,
                height: size,
            },
        )
        .image;
        let latent = m.insight_head(&frame, &p.tier).unwrap();
        assert_eq!(
            latent.to_bytes(),
            p.latent_bytes().unwrap(),
            "the drone's latent is the model's head output, bit for bit"
        );
        let features = m.context_features(&frame).unwrap();
        let embedding = m.insight_tail(&latent, &p.tier).unwrap();
        let (local, _) = m.segment(prompt, &features, &embedding).unwrap();
        let score = iou(&local.mask, &mesh_mask);
        eprintln!(
            "frame {} tier {}: IoU mesh vs one process {score:.4} ({} / {} pixels)",
            a.frame_id,
            p.tier,
            local.mask.iter().filter(|&&v| v != 0).count(),
            mesh_mask.iter().filter(|&&v| v != 0).count()
        );
        assert!(score >= 0.99, "frame {}: IoU {score}", a.frame_id);
        checked += 1;
        pixels += mesh_mask.iter().filter(|&&v| v != 0).count();
    }
    assert!(checked >= 3);
    assert!(
        pixels >= 100 * checked,
        "masks too small to compare: {pixels} pixels over {checked} frames"
    );
}

#[test]
fn intents_reach_exactly_the_drones_they_address() {
    let _s = serial();
    init_logs();
    let mesh = Mesh::start();
    let obs = Observer::new(&mesh);
    let worker = avery_worker::spawn("w-1", mesh.client_as("w-1"), model()).unwrap();
    let drones = [
        ("uav-n1", "north"),
        ("uav-n2", "north"),
        ("uav-s1", "south"),
        ("uav-s2", "south"),
    ];
    let agents: Vec<_> = drones
        .iter()
        .map(|(id, g)| {
            avery_agent::spawn(drone(id, g, 16.0), mesh.client_as(id), model(), lut()).unwrap()
        })
        .collect();
    assert!(alive(&obs, "avery/v1/alive/uav/*", 4));

    let cases = [
        ("to-one", Target::Uav("uav-s1".into()), vec!["uav-s1"]),
        (
            "to-group",
            Target::Group("north".into()),
            vec!["uav-n1", "uav-n2"],
        ),
        (
            "to-fleet",
            Target::Fleet,
            vec!["uav-n1", "uav-n2", "uav-s1", "uav-s2"],
        ),
        ("to-nobody", Target::Group("east".into()), vec![]),
    ];
    for (id, target, _) in &cases {
        publish(
            &obs,
            &intent(
                id,
                target.clone(),
                "Is the road to the hospital flooded?",
                Level::Context,
            ),
        );
    }
    assert!(wait_until(T, || obs
        .answers()
        .iter()
        .filter(|a| a.intent_id == "to-fleet")
        .count()
        >= 4));
    std::thread::sleep(Duration::from_secs(2)); // let any stray answer arrive
    for (id, _, expected) in &cases {
        let mut got: Vec<String> = obs
            .answers()
            .into_iter()
            .filter(|a| a.intent_id == *id)
            .map(|a| a.uav)
            .collect();
        got.sort();
        assert_eq!(got, *expected, "answers to {id}");
    }
    let per_agent: Vec<u64> = agents
        .iter()
        .map(|a| a.stats().intents.load(std::sync::atomic::Ordering::Relaxed))
        .collect();
    assert_eq!(
        per_agent,
        vec![2, 2, 2, 1],
        "intents received by n1, n2, s1, s2"
    );
    for a in agents {
        a.stop();
    }
    worker.stop();
}

#[test]
fn with_two_workers_every_packet_is_answered_exactly_once_and_a_new_worker_takes_load() {
    let _s = serial();
    init_logs();
    let mesh = Mesh::start();
    let obs = Observer::new(&mesh);
    let w1 = avery_worker::spawn("w-1", mesh.client_as("w-1"), model()).unwrap();
    let w2 = avery_worker::spawn("w-2", mesh.client_as("w-2"), model()).unwrap();
    // A fast link: several Insight packets per second.
    let mut cfg = drone("uav-a", "north", 200.0);
    cfg.max_insight_pps = 8.0;
    let agent = avery_agent::spawn(cfg.clone(), mesh.client_as(&cfg.id), model(), lut()).unwrap();
    assert!(alive(&obs, "avery/v1/alive/**", 3));
    publish(
        &obs,
        &intent("m-1", Target::Fleet, "Highlight the boats", Level::Insight),
    );
    assert!(
        wait_until(T, || obs.answers().len() >= 12),
        "only {} answers",
        obs.answers().len()
    );
    let w3 = avery_worker::spawn("w-3", mesh.client_as("w-3"), model()).unwrap();
    let before = obs.answers().len();
    assert!(
        wait_until(T, || obs
            .answers()
            .iter()
            .filter(|a| a.worker == "w-3")
            .count()
            >= 2),
        "the new worker got no load"
    );
    assert!(obs.answers().len() > before);
    agent.stop();
    // Let in-flight packets finish, then count.
    std::thread::sleep(Duration::from_secs(3));
    let sent: Vec<(String, u64)> = obs
        .insight
        .lock()
        .unwrap()
        .iter()
        .map(|(k, b)| match avery_protocol::decode(b) {
            Ok(Message::Insight(p)) => (k.rsplit('/').next().unwrap().to_string(), p.packet_id),
            other => panic!("{other:?}"),
        })
        .collect();
    let answers = obs.answers();
    let mut per_packet: BTreeMap<u64, Vec<String>> = BTreeMap::new();
    for a in &answers {
        per_packet
            .entry(a.packet_id)
            .or_default()
            .push(a.worker.clone());
    }
    // One answer per packet, from a worker it was sent to (a packet whose worker missed its
    // deadline under load is sent to a second one; the first then drops its late copy).
    for (worker, packet) in &sent {
        let by = per_packet
            .get(packet)
            .unwrap_or_else(|| panic!("packet {packet} sent to {worker} was never answered"));
        assert_eq!(
            by.len(),
            1,
            "packet {packet} answered {} times: {by:?}",
            by.len()
        );
        assert!(
            sent.iter().any(|(w, p)| p == packet && w == &by[0]),
            "packet {packet} answered by {} which never got it",
            by[0]
        );
    }
    let distinct: std::collections::BTreeSet<u64> = sent.iter().map(|(_, p)| *p).collect();
    assert_eq!(
        per_packet.len(),
        distinct.len(),
        "every answer answers a sent packet"
    );
    let mut load: BTreeMap<&str, usize> = BTreeMap::new();
    for a in &answers {
        *load.entry(a.worker.as_str()).or_default() += 1;
    }
    eprintln!("load per worker: {load:?} over {} packets", sent.len());
    assert!(
        load.len() == 3 && load.values().all(|&n| n >= 2),
        "{load:?}"
    );
    for w in [w1, w2, w3] {
        w.stop();
    }
}

#[test]
fn the_agent_switches_between_high_accuracy_and_balanced_across_11_68_mbps() {
    let _s = serial();
    init_logs();
    let mesh = Mesh::start();
    let obs = Observer::new(&mesh);
    let worker = avery_worker::spawn("w-1", mesh.client_as("w-1"), model()).unwrap();
    let lut = lut();
    // The paper's units: 16 Mbps (above 11.68), then halfway between High Accuracy's line (11.68 by
    // the bandwidth scale) and Balanced's own (where our LUT's Balanced packets put it), then 16;
    // played 2x faster. Our tiers' packets are closer in size than LISA's, so a fixed 10 Mbps could
    // fall below Balanced's line too.
    let scale = lut.paper_bandwidth_scale();
    let line = |tier: &str| {
        avery_lut::required_mbps(
            lut.tier(tier).expect("tier in the LUT").payload_bytes_mean,
            0.5,
        ) / scale
    };
    let (accuracy_line, balanced_line) = (line("high_accuracy"), line("balanced"));
    assert!(
        (accuracy_line - 11.68).abs() < 0.01 && balanced_line < accuracy_line,
        "lines at {accuracy_line} and {balanced_line} Mbps"
    );
    let low = (accuracy_line + balanced_line) / 2.0;
    let mut per_second = vec![16.0; 24];
    per_second.extend(vec![low; 24]);
    per_second.extend(vec![16.0; 24]);
    for mode in [BandwidthMode::Oracle, BandwidthMode::Estimated] {
        let mut cfg = drone(
            &format!(
                "uav-{}",
                if mode == BandwidthMode::Oracle {
                    "o"
                } else {
                    "e"
                }
            ),
            "north",
            0.0,
        );
        cfg.link = LinkConfig {
            trace: Trace::from_per_second(&per_second),
            time_scale: 2.0,
            bandwidth_scale: lut.paper_bandwidth_scale(),
        };
        cfg.bandwidth = mode;
        let id = cfg.id.clone();
        let agent =
            avery_agent::spawn(cfg.clone(), mesh.client_as(&cfg.id), model(), lut.clone()).unwrap();
        // The token is declared after the subscriptions: once the router has it, they are in place.
        assert!(alive(&obs, &keys::alive_uav(&id), 1));
        publish(
            &obs,
            &intent(
                &format!("m-{id}"),
                Target::Uav(id.clone()),
                "Highlight the people on the roofs",
                Level::Insight,
            ),
        );
        std::thread::sleep(Duration::from_secs(36));
        agent.stop();
        let tiers: Vec<(f32, Option<String>)> = obs
            .telemetry
            .lock()
            .unwrap()
            .iter()
            .filter(|t| t.uav == id && t.intent_id.is_some())
            .map(|t| (t.link_mbps.unwrap_or(0.0), t.tier.clone()))
            .collect();
        // Collapse runs: the sequence of tiers the drone went through.
        let mut runs: Vec<String> = Vec::new();
        for (_, t) in &tiers {
            let t = t.clone().unwrap_or_else(|| "none".into());
            if runs.last() != Some(&t) {
                runs.push(t);
            }
        }
        eprintln!("{mode:?}: {runs:?}");
        let pos = |name: &str, from: usize| {
            runs.iter()
                .skip(from)
                .position(|r| r == name)
                .map(|p| p + from)
        };
        let ha = pos("high_accuracy", 0)
            .unwrap_or_else(|| panic!("{mode:?}: never high_accuracy: {runs:?}"));
        let bal = pos("balanced", ha)
            .unwrap_or_else(|| panic!("{mode:?}: never balanced below 11.68 Mbps: {runs:?}"));
        assert!(
            pos("high_accuracy", bal).is_some(),
            "{mode:?}: no return to high_accuracy: {runs:?}"
        );
        // While the link was below the line, the drone was in balanced (after the estimate caught up).
        let scale = scale as f32;
        let low: Vec<&Option<String>> = tiers
            .iter()
            .filter(|(l, _)| (*l / scale - low as f32).abs() < 0.01)
            .map(|(_, t)| t)
            .collect();
        let in_balanced = low
            .iter()
            .filter(|t| t.as_deref() == Some("balanced"))
            .count();
        eprintln!(
            "{mode:?}: balanced in {in_balanced} of {} seconds below the line",
            low.len()
        );
        assert!(
            in_balanced * 2 >= low.len(),
            "{mode:?}: balanced {in_balanced} of {} low seconds",
            low.len()
        );
    }
    worker.stop();
}

#[test]
fn malformed_packets_are_counted_and_the_worker_keeps_serving() {
    let _s = serial();
    init_logs();
    let mesh = Mesh::start();
    let obs = Observer::new(&mesh);
    let worker = avery_worker::spawn("w-1", mesh.client_as("w-1"), model()).unwrap();
    assert!(alive(&obs, "avery/v1/alive/worker/w-1", 1));

    // A valid Insight packet, built as a drone would.
    let m = model();
    let size = m.config().image.img_size as u32;
    let frame = Scene::generate(
        scene_seed(Split::Val, 0, 3),
        &SceneConfig {
            width: size,
            height: size,
        },
    )
    .image;
    let latent = m.insight_head(&frame, "balanced").unwrap();
    let features = m.context_features(&frame).unwrap();
    let good = avery_packets::insight_packet(
        &m,
        "uav-x",
        1,
        0,
        "i-1",
        "highlight the boats",
        "balanced",
        &latent,
        &features,
        0.0,
    )
    .unwrap();
    let encode = |p: &InsightPacket| avery_protocol::encode(&Message::Insight(p.clone())).unwrap();
    let good_bytes = encode(&good);

    // A coded latent whose header claims 65535^3 codes, and version 3's zstd frame of a huge one.
    let mut huge = good.latent_coded.clone();
    huge[2..8].copy_from_slice(&[0xff; 6]);
    let bomb = InsightPacket {
        latent_coded: huge,
        frame_id: 2,
        ..good.clone()
    };
    let zstd_bomb = InsightPacket {
        latent_coded: zstd::bulk::compress(&vec![0u8; 64 << 20], 19).unwrap(),
        frame_id: 6,
        ..good.clone()
    };
    let mut wrong_features = good.clone();
    wrong_features.features.tokens = avery_protocol::Q8Rows::encode(&[3, 64], &[0.0; 192]).unwrap();
    wrong_features.frame_id = 3;
    let wrong_tier = InsightPacket {
        tier: "ultra".into(),
        frame_id: 4,
        ..good.clone()
    };
    let wrong_latent = InsightPacket {
        latent_coded: InsightPacket::compress_latent(
            &m.insight_head(&frame, "high_accuracy").unwrap().to_bytes(),
        )
        .unwrap(),
        frame_id: 5,
        ..good.clone()
    };
    let mut rng_bytes = vec![0u8; 4096];
    let mut x = 0x2545_F491_4F6C_DD1Du64;
    for b in rng_bytes.iter_mut() {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        *b = x as u8;
    }
    let bad: Vec<Vec<u8>> = vec![
        rng_bytes,
        good_bytes[..good_bytes.len() / 2].to_vec(),
        vec![],
        encode(&bomb),
        encode(&zstd_bomb),
        encode(&wrong_features),
        encode(&wrong_tier),
        encode(&wrong_latent),
        avery_protocol::encode(&Message::Intent(intent(
            "x",
            Target::Fleet,
            "hi",
            Level::Context,
        )))
        .unwrap(),
    ];
    // Sent as the drones whose keys they use: the routers let no one else put there.
    let uav_x = avery_mesh::open(mesh.client_as("uav-x")).unwrap();
    let uav_y = avery_mesh::open(mesh.client_as("uav-y")).unwrap();
    let key = keys::insight_work("uav-x", "w-1");
    for b in &bad {
        uav_x.put(&key, b.clone(), Stream::Insight).unwrap();
    }
    // A packet whose key names another drone than the packet does.
    uav_y
        .put(
            &keys::insight_work("uav-y", "w-1"),
            good_bytes.clone(),
            Stream::Insight,
        )
        .unwrap();
    uav_x.put(&key, good_bytes, Stream::Insight).unwrap();
    assert!(
        wait_until(T, || obs
            .answers()
            .iter()
            .any(|a| a.uav == "uav-x" && a.frame_id == 1)),
        "the valid packet after the garbage was not answered"
    );
    let refused = worker
        .stats()
        .malformed
        .load(std::sync::atomic::Ordering::Relaxed);
    assert_eq!(refused, bad.len() as u64 + 1, "every bad packet counted");
    assert_eq!(
        worker
            .stats()
            .processed
            .load(std::sync::atomic::Ordering::Relaxed),
        1
    );
    assert_eq!(obs.answers().len(), 1, "no answer for a bad packet");
    worker.stop();
}

#[test]
fn processes_start_in_any_order_and_survive_a_router_restart() {
    let _s = serial();
    init_logs();
    let mut mesh = Mesh::unstarted();
    // The agent and the worker come up before the router does.
    let client = mesh.client_as("uav-a");
    let agent = std::thread::spawn(move || {
        avery_agent::spawn(drone("uav-a", "north", 16.0), client, model(), lut()).unwrap()
    });
    let client = mesh.client_as("w-1");
    let worker = std::thread::spawn(move || avery_worker::spawn("w-1", client, model()).unwrap());
    std::thread::sleep(Duration::from_secs(1));
    mesh.restart();
    let (agent, worker) = (agent.join().unwrap(), worker.join().unwrap());
    let obs = Observer::new(&mesh);
    assert!(alive(&obs, "avery/v1/alive/**", 2));
    publish(
        &obs,
        &intent(
            "q-1",
            Target::Fleet,
            "Any people on the roofs?",
            Level::Context,
        ),
    );
    assert!(wait_until(T, || obs
        .answers()
        .iter()
        .any(|a| a.intent_id == "q-1")));

    mesh.stop_router();
    drop(obs);
    std::thread::sleep(Duration::from_secs(1));
    mesh.restart();
    let obs = Observer::new(&mesh);
    assert!(
        alive(&obs, "avery/v1/alive/**", 2),
        "agent and worker reconnected"
    );
    publish(
        &obs,
        &intent(
            "q-2",
            Target::Fleet,
            "Any people on the roofs?",
            Level::Context,
        ),
    );
    assert!(
        wait_until(T, || obs.answers().iter().any(|a| a.intent_id == "q-2")),
        "no answer after the restart"
    );
    agent.stop();
    worker.stop();
}

/// The dashboard with one operator (`ops`), logged in: its address and the session token.
fn dashboard(
    mesh: &Mesh,
    rt: &tokio::runtime::Runtime,
    security: impl FnOnce(Security) -> Security,
) -> (Arc<avery_dashboard::Dashboard>, SocketAddr, String) {
    let config = mesh.client_as("dashboard");
    let http: SocketAddr = "127.0.0.1:0".parse().unwrap();
    let (users, password) = Users::generated_operator("ops");
    let security = security(Security::new(users, http));
    let (dash, addr) = rt.block_on(async move {
        let session = avery_mesh::Mesh::open(config).unwrap();
        let dash = avery_dashboard::Dashboard::start(session, "dashboard", memory_store())
            .await
            .unwrap();
        let (tx, rx) = tokio::sync::oneshot::channel();
        tokio::spawn(avery_dashboard::serve(
            dash.clone(),
            security,
            http,
            Some(tx),
            std::future::pending(),
        ));
        (dash, rx.await.unwrap())
    });
    let token = avery_dashboard::client::login(addr, "ops", &password).unwrap();
    (dash, addr, token)
}

#[test]
fn the_dashboard_api_fans_intents_out_and_refuses_bad_input() {
    use avery_dashboard::client::{get_auth, post_json_auth, request_with};
    use serde_json::json;
    let _s = serial();
    init_logs();
    let mesh = Mesh::start();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let (_dash, addr, token) = dashboard(&mesh, &rt, |s| s);
    let bearer = format!("Bearer {token}");
    let get = |addr, path: &str| get_auth(addr, path, &token);
    let post_json =
        |addr, path: &str, body: &serde_json::Value| post_json_auth(addr, path, body, &token);
    let request = |addr, method: &str, path: &str, ct: Option<&str>, body: &[u8]| {
        request_with(
            addr,
            method,
            path,
            ct,
            body,
            &[("Authorization", bearer.as_str())],
        )
    };
    let obs = Observer::new(&mesh);
    let worker = avery_worker::spawn("w-1", mesh.client_as("w-1"), model()).unwrap();
    let agents: Vec<_> = [("uav-1", "north"), ("uav-2", "north"), ("uav-3", "south")]
        .iter()
        .map(|(id, g)| {
            avery_agent::spawn(drone(id, g, 16.0), mesh.client_as(id), model(), lut()).unwrap()
        })
        .collect();
    assert!(wait_until(T, || {
        let f = get(addr, "/api/fleet").unwrap().json();
        f["uavs"].as_array().is_some_and(|u| {
            u.len() == 3 && u.iter().all(|u| u["online"] == true && u["group"] != "")
        }) && f["workers"]
            .as_array()
            .is_some_and(|w| w.iter().any(|w| w["id"] == "w-1" && w["online"] == true))
    }));

    assert_eq!(
        get(addr, "/api/classify?prompt=highlight%20the%20boats")
            .unwrap()
            .json()["level"],
        "insight"
    );
    assert_eq!(
        get(addr, "/api/classify?prompt=how%20many%20boats%3F")
            .unwrap()
            .json()["level"],
        "context"
    );
    assert!(
        String::from_utf8_lossy(&get(addr, "/").unwrap().body).contains("intent-form"),
        "the page is served"
    );
    assert_eq!(
        get(addr, "/api/openapi.json").unwrap().json()["openapi"],
        "3.0.3"
    );

    // Every bad input: a 4xx with a message, and nothing published.
    let before = obs.answers().len();
    let bad = [
        (json!({"target": "fleet", "prompt": "   "}), 400),
        (json!({"target": "fleet", "prompt": "x".repeat(5000)}), 413),
        (json!({"target": "uav:nope", "prompt": "any people?"}), 404),
        (
            json!({"target": "group:east", "prompt": "any people?"}),
            404,
        ),
        (json!({"target": "moon", "prompt": "any people?"}), 400),
        (json!({"target": "fleet", "prompt": 42}), 422),
        (
            json!({"target": "fleet", "prompt": "any people?", "level": "loud"}),
            422,
        ),
        (
            json!({"target": "fleet", "prompt": "any people?", "min_rate_pps": -1}),
            400,
        ),
        (
            json!({"target": "fleet", "prompt": "any people?", "min_fidelity": 2}),
            400,
        ),
        (json!({"prompt": "any people?"}), 422),
    ];
    for (body, status) in &bad {
        let r = post_json(addr, "/api/intents", body).unwrap();
        assert_eq!(
            r.status,
            *status,
            "{body} -> {}",
            String::from_utf8_lossy(&r.body)
        );
        assert!(
            r.json()["error"].as_str().is_some_and(|m| m.len() > 10),
            "{body}: a message that says what to fix"
        );
    }
    let r = request(
        addr,
        "POST",
        "/api/intents",
        Some("application/json"),
        b"{\"target\": \"fleet\", ",
    )
    .unwrap();
    assert_eq!(r.status, 400);
    let r = request(addr, "POST", "/api/intents", None, b"{}").unwrap();
    assert_eq!(r.status, 415);
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(
        obs.answers().len(),
        before,
        "a refused intent published nothing"
    );
    assert!(agents
        .iter()
        .all(|a| a.stats().intents.load(std::sync::atomic::Ordering::Relaxed) == 0));

    // One drone, a group, the fleet; a Context question and an Insight request.
    let sse_token = token.clone();
    let sse = std::thread::spawn(move || {
        let mut kinds = BTreeMap::<String, usize>::new();
        avery_dashboard::client::sse_auth(
            addr,
            "/api/events",
            &sse_token,
            Duration::from_secs(50),
            |kind, _| {
                *kinds.entry(kind.to_string()).or_default() += 1;
                kinds.get("answer").copied().unwrap_or(0) < 6
            },
        )
        .unwrap();
        kinds
    });
    std::thread::sleep(Duration::from_millis(300));
    let mut ids = Vec::new();
    for (target, prompt, level, n) in [
        ("uav:uav-3", "How many boats are there?", "context", 1),
        ("group:north", "Is anyone on the red roof?", "context", 2),
        ("fleet", "Highlight the people on the roofs", "insight", 3),
    ] {
        let r = post_json(
            addr,
            "/api/intents",
            &json!({"target": target, "prompt": prompt, "min_rate_pps": 0.5, "duration_s": 20}),
        )
        .unwrap();
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
        let v = r.json();
        assert_eq!(v["level"], level, "{prompt}");
        ids.push((v["id"].as_str().unwrap().to_string(), n, level));
    }
    for (id, n, level) in &ids {
        assert!(
            wait_until(T, || get(addr, &format!("/api/answers?intent={id}"))
                .unwrap()
                .json()["answers"]
                .as_array()
                .is_some_and(|a| {
                    let mut uavs: Vec<&str> = a.iter().filter_map(|x| x["uav"].as_str()).collect();
                    uavs.sort();
                    uavs.dedup();
                    uavs.len() >= *n
                })),
            "answers to {id}"
        );
        let answers = get(addr, &format!("/api/answers?intent={id}"))
            .unwrap()
            .json();
        for a in answers["answers"].as_array().unwrap() {
            for field in [
                "id",
                "uav",
                "intent_id",
                "kind",
                "text",
                "mask_url",
                "created_at",
            ] {
                assert!(a.get(field).is_some(), "{field} in {a}");
            }
            let kind = if *level == "insight" { "mask" } else { "text" };
            assert_eq!(a["kind"], kind);
            if kind == "mask" {
                let png = get(addr, a["mask_url"].as_str().unwrap()).unwrap();
                assert_eq!(
                    (png.status, png.content_type.as_deref()),
                    (200, Some("image/png"))
                );
                assert_eq!(&png.body[1..4], b"PNG");
            }
        }
        let mut uavs: Vec<String> = answers["answers"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a["uav"].as_str().unwrap().to_string())
            .collect();
        uavs.sort();
        uavs.dedup();
        let expected: Vec<&str> = match *n {
            1 => vec!["uav-3"],
            2 => vec!["uav-1", "uav-2"],
            _ => vec!["uav-1", "uav-2", "uav-3"],
        };
        assert_eq!(uavs, expected, "{id}");
    }
    let kinds = sse.join().unwrap();
    assert!(
        kinds.get("answer").copied().unwrap_or(0) >= 6 && kinds.contains_key("telemetry"),
        "SSE saw {kinds:?}"
    );
    let one = get(addr, "/api/uavs/uav-1").unwrap().json();
    assert!(
        one["history"].as_array().is_some_and(|h| !h.is_empty())
            && one["answers"].as_array().is_some_and(|a| !a.is_empty()),
        "{one}"
    );
    assert_eq!(get(addr, "/api/uavs/nope").unwrap().status, 404);
    for a in agents {
        a.stop();
    }
    worker.stop();
    rt.shutdown_background();
}

#[test]
fn the_dashboard_needs_a_login_and_a_flood_of_intents_reaches_the_drones_at_the_allowed_rate() {
    use avery_dashboard::client::{get, post_json, post_json_auth, request_with};
    use serde_json::json;
    let _s = serial();
    init_logs();
    let mesh = Mesh::start();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let (per_minute, burst) = (60, 5);
    let (_dash, addr, token) = dashboard(&mesh, &rt, |s| s.with_intent_rate(per_minute, burst));
    let agent = avery_agent::spawn(
        drone("uav-1", "north", 16.0),
        mesh.client_as("uav-1"),
        model(),
        lut(),
    )
    .unwrap();
    let obs = Observer::new(&mesh);
    assert!(alive(&obs, &keys::alive_uav("uav-1"), 1));

    // No token, a wrong token, a rebinding Host: refused, nothing published.
    let body = json!({"target": "uav:uav-1", "prompt": "Highlight the people on the roofs"});
    assert_eq!(post_json(addr, "/api/intents", &body).unwrap().status, 401);
    assert_eq!(get(addr, "/api/fleet").unwrap().status, 401);
    assert_eq!(get(addr, "/api/answers").unwrap().status, 401);
    assert_eq!(
        post_json_auth(addr, "/api/intents", &body, "not-a-token")
            .unwrap()
            .status,
        401
    );
    let rebound = request_with(
        addr,
        "GET",
        "/api/fleet",
        None,
        &[],
        &[
            ("Host", "attacker.example:80"),
            ("Authorization", &format!("Bearer {token}")),
        ],
    )
    .unwrap();
    assert_eq!(rebound.status, 421);
    assert_eq!(
        post_json(
            addr,
            "/api/login",
            &json!({"user": "ops", "password": "wrong password"})
        )
        .unwrap()
        .status,
        401
    );

    // A flood: the burst passes, then 429s with a message, and the drone hears only what passed.
    let started = std::time::Instant::now();
    let (mut ok, mut limited) = (0u64, 0u64);
    for i in 0..200 {
        let r = post_json_auth(
            addr,
            "/api/intents",
            &json!({"target": "uav:uav-1", "prompt": format!("How many boats are there? ({i})")}),
            &token,
        )
        .unwrap();
        match r.status {
            200 => ok += 1,
            429 => {
                assert!(
                    r.json()["error"].as_str().is_some_and(|m| m.len() > 10),
                    "a 429 says why"
                );
                limited += 1;
            }
            s => panic!("unexpected {s}: {}", String::from_utf8_lossy(&r.body)),
        }
    }
    let allowed = burst as f64 + per_minute as f64 * started.elapsed().as_secs_f64() / 60.0;
    assert!(
        limited > 0,
        "200 intents in {:.2} s and none limited",
        started.elapsed().as_secs_f64()
    );
    assert!(
        ok as f64 <= allowed.ceil(),
        "{ok} intents passed, at most {allowed:.1} allowed"
    );
    std::thread::sleep(Duration::from_secs(2));
    let heard = agent
        .stats()
        .intents
        .load(std::sync::atomic::Ordering::Relaxed);
    assert_eq!(
        heard, ok,
        "the drone received {heard} intents; the dashboard let {ok} through"
    );
    agent.stop();
    rt.shutdown_background();
}

#[test]
fn a_batching_worker_answers_several_drones_once_each_in_batches() {
    let _s = serial();
    init_logs();
    let mesh = Mesh::start();
    let obs = Observer::new(&mesh);
    // A long wait so that the drones' packets, which arrive apart, still meet in one batch.
    let config = avery_worker::WorkerConfig {
        max_batch: 4,
        batch_wait: Duration::from_millis(300),
        ..avery_worker::WorkerConfig::new("w-1")
    };
    let worker = avery_worker::spawn_with(config, mesh.client_as("w-1"), model()).unwrap();
    let mut agents = Vec::new();
    for id in ["uav-a", "uav-n1", "uav-n2"] {
        let mut cfg = drone(id, "north", 200.0);
        cfg.max_insight_pps = 4.0;
        agents.push(avery_agent::spawn(cfg.clone(), mesh.client_as(id), model(), lut()).unwrap());
    }
    assert!(alive(&obs, "avery/v1/alive/**", 4));
    publish(
        &obs,
        &intent("b-1", Target::Fleet, "Highlight the boats", Level::Insight),
    );
    let answered = |uav: &str| obs.answers().iter().filter(|a| a.uav == uav).count();
    assert!(
        wait_until(T, || ["uav-a", "uav-n1", "uav-n2"]
            .iter()
            .all(|u| answered(u) >= 3)),
        "answers per drone: {:?}",
        ["uav-a", "uav-n1", "uav-n2"].map(answered)
    );
    for a in agents {
        a.stop();
    }
    std::thread::sleep(Duration::from_secs(1));
    let stats = worker.stats();
    let (calls, packets) = (
        stats.calls.load(std::sync::atomic::Ordering::Relaxed),
        stats
            .call_packets
            .load(std::sync::atomic::Ordering::Relaxed),
    );
    assert!(
        packets > calls,
        "no batch of more than one packet: {packets} packets in {calls} calls"
    );
    // Every answer is a mask, and no packet is answered twice.
    let answers = obs.answers();
    let mut ids: Vec<&str> = answers.iter().map(|a| a.id.as_str()).collect();
    ids.sort_unstable();
    let n = ids.len();
    ids.dedup();
    assert_eq!(ids.len(), n, "an answer came twice");
    assert!(answers
        .iter()
        .all(|a| matches!(a.body, AnswerBody::Mask { .. })));
    // The batch sizes are in the worker's metrics.
    assert!(worker
        .metrics()
        .render()
        .contains("avery_worker_batch_size_count"));
    worker.stop();
}
