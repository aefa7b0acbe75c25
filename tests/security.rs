//! The attacks of issue 36, each against the routers `router-config/` ships (generated from
//! `fleet.json`) with the identities `avery pki init` makes for that fleet, and each shown to
//! fail: no certificate, another CA, plain TCP; a drone's or a worker's certificate used to
//! command the fleet, impersonate a worker, eavesdrop or forge answers.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use avery_e2e::Session;
use avery_e2e::{
    drone, init_logs, intent, lut, memory_store, model, put_intent, serial, wait_until,
};
use avery_mesh::acl::Fleet;
use avery_mesh::Config;
use avery_mesh::{Stream, Transport};
use avery_pki::{Pki, Request, Role};
use avery_protocol::{keys, Answer, AnswerBody, Intent, Level, Message, Target};

const T: Duration = Duration::from_secs(60);

/// A router started from a shipped `router-config/` file, on a free loopback port, with a PKI
/// for the shipped fleet.
struct Shipped {
    pki: tempfile::TempDir,
    endpoint: String,
    router: Option<avery_mesh::Router>,
}

/// A PKI folder with every identity of the shipped fleet, as `avery pki init` makes it.
fn shipped_pki() -> tempfile::TempDir {
    let fleet = Fleet::load(&avery_mesh::router_config_dir().join("fleet.json")).unwrap();
    let pki = tempfile::tempdir().unwrap();
    let requests: Vec<Request> = fleet
        .identities()
        .into_iter()
        .map(|(role, id)| Request::new(role, &id))
        .collect();
    Pki::init(pki.path(), &requests).unwrap();
    pki
}

/// The shipped router file `file` as `router_id` of `pki`, listening on `endpoint` (its
/// placeholder addresses replaced by loopback ones) and connecting to `upstream`.
fn shipped_router(
    pki: &Path,
    file: &str,
    router_id: &str,
    endpoint: &str,
    upstream: &[String],
) -> avery_mesh::Router {
    let mut config = avery_mesh::load_config(&avery_mesh::router_config_dir().join(file)).unwrap();
    config
        .set(
            "listen/endpoints",
            &serde_json::to_string(&[endpoint]).unwrap(),
        )
        .unwrap();
    config
        .set(
            "connect/endpoints",
            &serde_json::to_string(upstream).unwrap(),
        )
        .unwrap();
    Transport::from_pki(pki, router_id)
        .unwrap()
        .apply(&mut config)
        .unwrap();
    avery_mesh::Router::start(config).unwrap()
}

fn loopback() -> String {
    format!(
        "tls/127.0.0.1:{}",
        avery_mesh::free_loopback_port().unwrap()
    )
}

impl Shipped {
    fn start(file: &str, router_id: &str) -> Self {
        let pki = shipped_pki();
        let endpoint = loopback();
        let router = Some(shipped_router(pki.path(), file, router_id, &endpoint, &[]));
        Self {
            pki,
            endpoint,
            router,
        }
    }

    fn dir(&self) -> &Path {
        self.pki.path()
    }

    fn client(&self, id: &str) -> Config {
        avery_mesh::client_config(
            std::slice::from_ref(&self.endpoint),
            &Transport::from_pki(self.dir(), id).unwrap(),
        )
        .unwrap()
    }

    fn open(&self, id: &str) -> Session {
        avery_mesh::open(self.client(id)).unwrap()
    }
}

impl Drop for Shipped {
    fn drop(&mut self) {
        if let Some(r) = self.router.take() {
            let _ = r.close();
        }
    }
}

/// A client that gives up after 3 s instead of retrying forever.
fn one_try(mut c: Config) -> Config {
    c.set("connect/timeout_ms", "3000").unwrap();
    c.set("connect/exit_on_failure", "true").unwrap();
    c
}

#[test]
fn without_a_certificate_of_the_mesh_no_session_opens() {
    let _s = serial();
    init_logs();
    let mesh = Shipped::start("embedded-loopback.json5", "router");
    // The positive control: a member's certificate opens a session.
    let member = avery_mesh::open(one_try(mesh.client("uav-1"))).expect("a member connects");
    drop(member);

    // TLS that trusts the CA but shows no certificate of its own.
    let mut anonymous = one_try(Config::default());
    anonymous.set("mode", "\"client\"").unwrap();
    anonymous
        .set(
            "connect/endpoints",
            &serde_json::to_string(&[&mesh.endpoint]).unwrap(),
        )
        .unwrap();
    anonymous
        .set(
            "transport/link/tls/root_ca_certificate",
            &serde_json::to_string(&mesh.dir().join("ca.pem")).unwrap(),
        )
        .unwrap();
    anonymous
        .set("scouting/multicast/enabled", "false")
        .unwrap();
    assert!(
        avery_mesh::open(anonymous).is_err(),
        "a client without a certificate opened a session"
    );

    // A certificate of another CA, with a member's name.
    let rogue = tempfile::tempdir().unwrap();
    Pki::init(rogue.path(), &[Request::new(Role::Dashboard, "dashboard")]).unwrap();
    let mut impostor = one_try(
        avery_mesh::client_config(
            std::slice::from_ref(&mesh.endpoint),
            &Transport::from_pki(rogue.path(), "dashboard").unwrap(),
        )
        .unwrap(),
    );
    // It trusts the real CA (so the failure is the router refusing it, not the other way round).
    impostor
        .set(
            "transport/link/tls/root_ca_certificate",
            &serde_json::to_string(&mesh.dir().join("ca.pem")).unwrap(),
        )
        .unwrap();
    assert!(
        avery_mesh::open(impostor).is_err(),
        "a certificate of another CA opened a session"
    );

    // Plain TCP to the TLS port.
    let port = mesh.endpoint.rsplit(':').next().unwrap();
    let plain = one_try(
        avery_mesh::client_config(&[format!("tcp/127.0.0.1:{port}")], &Transport::InsecureTcp)
            .unwrap(),
    );
    assert!(
        avery_mesh::open(plain).is_err(),
        "plain TCP opened a session"
    );
}

/// An intent from someone who should not be able to send one.
fn forged_intent(id: &str, target: Target) -> Intent {
    Intent {
        operator: "mallory".into(),
        ..intent(id, target, "Highlight every boat", Level::Insight)
    }
}

/// Counts what a session receives on `key` (nothing, when the router refuses it the subscription).
fn count(session: &Session, key: &str) -> (Arc<AtomicU64>, avery_mesh::Declared) {
    let n = Arc::new(AtomicU64::new(0));
    let c = n.clone();
    let sub = session.subscribe(key, move |_| {
        c.fetch_add(1, Ordering::Relaxed);
    });
    (n, sub.unwrap())
}

fn alive_workers(session: &Session) -> Vec<String> {
    let mut out = session.alive_now(keys::ALL_ALIVE_WORKERS).unwrap();
    out.sort();
    out
}

fn forged_answer(uav: &str, intent: &str, frame_id: u64, worker: &str) -> Vec<u8> {
    avery_protocol::encode(&Message::Answer(Answer {
        id: format!("forged-{frame_id}"),
        uav: uav.into(),
        intent_id: intent.into(),
        frame_id,
        worker: worker.into(),
        tier: None,
        body: AnswerBody::Text("FORGED: the roofs are empty".into()),
        captured_at_ms: 0,
        answered_at_ms: avery_mesh::now_ms(),
        server_ms: 0.0,
        preview_jpeg: None,
        packet_id: frame_id,
        position: None,
    }))
    .unwrap()
}

#[test]
fn a_drones_certificate_cannot_command_the_fleet_impersonate_a_worker_or_eavesdrop() {
    let _s = serial();
    init_logs();
    let mesh = Shipped::start("embedded-loopback.json5", "router");
    let dashboard = mesh.open("dashboard");
    // The real dashboard too, as `avery dashboard` runs it.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let dash_session = mesh.open("dashboard");
    let dash = rt
        .block_on(avery_dashboard::Dashboard::start(
            dash_session,
            "dashboard",
            memory_store(),
        ))
        .unwrap();
    let answers = Arc::new(Mutex::new(Vec::<(String, Answer)>::new()));
    let a = answers.clone();
    let _answers = dashboard
        .subscribe(keys::ALL_ANSWERS, move |s| {
            if let Ok(Message::Answer(x)) = avery_protocol::decode(s.payload()) {
                a.lock().unwrap().push((s.key().to_string(), x));
            }
        })
        .unwrap();
    let worker = avery_worker::spawn("worker-1", mesh.client("worker-1"), model()).unwrap();
    let victim = avery_agent::spawn(
        drone("uav-1", "north", 16.0),
        mesh.client("uav-1"),
        model(),
        lut(),
    )
    .unwrap();
    assert!(wait_until(T, || alive_workers(&dashboard).len() == 1));

    let attacker = mesh.open("uav-2");
    // Eavesdropping (on a session of its own: a session also hears its own puts): everything,
    // and the victim's packets in particular.
    let spy = mesh.open("uav-2");
    let (everything, _s1) = count(&spy, "avery/v1/**");
    let (victims, _s2) = count(&spy, &keys::uav_all("uav-1"));
    let (answers_to_victim, _s3) = count(&spy, &keys::answers_of("uav-1"));
    // A worker token of its own, to draw the victim's packets.
    let _evil = attacker.declare_alive(&keys::alive_worker("evil")).unwrap();
    // A forged intent to the fleet, and one to the victim.
    put_intent(&attacker, &forged_intent("forged-1", Target::Fleet));
    put_intent(
        &attacker,
        &forged_intent("forged-2", Target::Uav("uav-1".into())),
    );
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(
        victim.stats().intents.load(Ordering::Relaxed),
        0,
        "the drone acted on an intent from a drone's certificate"
    );
    assert_eq!(
        alive_workers(&dashboard),
        vec![keys::alive_worker("worker-1")],
        "a drone declared a worker token"
    );

    // The operator's own intent still works, and its packets and answers flow...
    put_intent(
        &dashboard,
        &intent(
            "real-1",
            Target::Uav("uav-1".into()),
            "Highlight the people on the roofs",
            Level::Insight,
        ),
    );
    assert!(
        wait_until(T, || answers.lock().unwrap().len() >= 3),
        "no answers to the operator's intent"
    );
    assert_eq!(victim.stats().intents.load(Ordering::Relaxed), 1);
    // ...while the attacker saw none of them, and no packet went to its fake worker.
    assert_eq!(
        everything.load(Ordering::Relaxed),
        0,
        "a drone's certificate read the mesh"
    );
    assert_eq!(
        victims.load(Ordering::Relaxed),
        0,
        "a drone's certificate read another drone's packets"
    );
    assert_eq!(
        answers_to_victim.load(Ordering::Relaxed),
        0,
        "a drone's certificate read another drone's answers"
    );
    assert!(answers
        .lock()
        .unwrap()
        .iter()
        .all(|(_, a)| a.worker == "worker-1"));

    // A forged answer on the real worker's key: the router drops it.
    let before = victim.stats().refused_answers.load(Ordering::Relaxed);
    attacker
        .put(
            &keys::answer("uav-1", "real-1", "worker-1"),
            forged_answer("uav-1", "real-1", 1, "worker-1"),
            Stream::Answer,
        )
        .unwrap();
    std::thread::sleep(Duration::from_secs(1));
    assert!(
        answers
            .lock()
            .unwrap()
            .iter()
            .all(|(_, a)| !a.id.starts_with("forged")),
        "a forged answer reached the dashboard's session"
    );
    let (shown, forged) = dash.with_state(|s| {
        (
            s.answers.len(),
            s.answers
                .iter()
                .filter(|a| a.answer.id.starts_with("forged"))
                .count(),
        )
    });
    assert!(
        shown >= 3 && forged == 0,
        "the dashboard shows {shown} answers, {forged} of them forged"
    );
    assert_eq!(
        victim.stats().refused_answers.load(Ordering::Relaxed),
        before,
        "the router should have dropped it before the drone"
    );
    victim.stop();
    worker.stop();
    rt.shutdown_background();
}

#[test]
fn a_workers_certificate_cannot_put_intents_nor_answer_for_another_worker() {
    let _s = serial();
    init_logs();
    let mesh = Shipped::start("embedded-loopback.json5", "router");
    let dashboard = mesh.open("dashboard");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let dash = rt
        .block_on(avery_dashboard::Dashboard::start(
            mesh.open("dashboard"),
            "dashboard",
            memory_store(),
        ))
        .unwrap();
    let worker = avery_worker::spawn("worker-1", mesh.client("worker-1"), model()).unwrap();
    let victim = avery_agent::spawn(
        drone("uav-1", "north", 16.0),
        mesh.client("uav-1"),
        model(),
        lut(),
    )
    .unwrap();
    assert!(wait_until(T, || alive_workers(&dashboard).len() == 1));

    let rogue = mesh.open("worker-2");
    put_intent(&rogue, &forged_intent("forged-1", Target::Fleet));
    // A worker may not subscribe to another worker's work either.
    let (stolen, _s) = count(&rogue, &keys::work_for("worker-1")[1]);
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(
        victim.stats().intents.load(Ordering::Relaxed),
        0,
        "the drone acted on an intent from a worker's certificate"
    );

    put_intent(
        &dashboard,
        &intent(
            "real-1",
            Target::Uav("uav-1".into()),
            "Highlight the people on the roofs",
            Level::Insight,
        ),
    );
    assert!(
        wait_until(T, || victim.stats().answers.load(Ordering::Relaxed) >= 2),
        "no answers to the operator's intent"
    );
    assert_eq!(
        stolen.load(Ordering::Relaxed),
        0,
        "a worker read another worker's packets"
    );

    // Answers for packets sent to worker-1: on worker-1's key the router drops them; on its own
    // key the drone refuses them, since it never sent worker-2 those packets.
    let refused = victim.stats().refused_answers.load(Ordering::Relaxed);
    let sent = victim.stats().insight_sent.load(Ordering::Relaxed);
    for frame in 0..sent + 5 {
        rogue
            .put(
                &keys::answer("uav-1", "real-1", "worker-1"),
                forged_answer("uav-1", "real-1", frame, "worker-1"),
                Stream::Answer,
            )
            .unwrap();
        rogue
            .put(
                &keys::answer("uav-1", "real-1", "worker-2"),
                forged_answer("uav-1", "real-1", frame, "worker-2"),
                Stream::Answer,
            )
            .unwrap();
        // A body that names worker-1 on worker-2's key.
        rogue
            .put(
                &keys::answer("uav-1", "real-1", "worker-2"),
                forged_answer("uav-1", "real-1", frame, "worker-1"),
                Stream::Answer,
            )
            .unwrap();
    }
    assert!(
        wait_until(Duration::from_secs(10), || victim
            .stats()
            .refused_answers
            .load(Ordering::Relaxed)
            >= refused + 2 * (sent + 5)),
        "the drone accepted answers from a worker it never sent the packets to ({} refused)",
        victim.stats().refused_answers.load(Ordering::Relaxed) - refused
    );
    // The dashboard shows none that claims to be worker-1's: the key says who wrote it.
    let impersonations = dash.with_state(|s| {
        s.answers
            .iter()
            .filter(|a| a.answer.id.starts_with("forged") && a.answer.worker == "worker-1")
            .count()
    });
    assert_eq!(
        impersonations, 0,
        "the dashboard shows answers worker-2 wrote as worker-1's"
    );
    rt.shutdown_background();
    victim.stop();
    worker.stop();
}

#[test]
fn the_shipped_cloud_and_ground_station_routers_carry_intents_down_and_answers_up() {
    let _s = serial();
    init_logs();
    let pki = shipped_pki();
    let (cloud, ground) = (loopback(), loopback());
    let _cloud = shipped_router(pki.path(), "cloud-router.json5", "cloud", &cloud, &[]);
    let _ground = shipped_router(
        pki.path(),
        "ground-station-router.json5",
        "gs-1",
        &ground,
        std::slice::from_ref(&cloud),
    );
    let at = |id: &str, endpoint: &String| {
        avery_mesh::client_config(
            std::slice::from_ref(endpoint),
            &Transport::from_pki(pki.path(), id).unwrap(),
        )
        .unwrap()
    };
    // Workers and the dashboard at the cloud, the drones at the ground station.
    let dashboard = avery_mesh::open(at("dashboard", &cloud)).unwrap();
    let worker = avery_worker::spawn("worker-1", at("worker-1", &cloud), model()).unwrap();
    let drone_1 = avery_agent::spawn(
        drone("uav-1", "north", 16.0),
        at("uav-1", &ground),
        model(),
        lut(),
    )
    .unwrap();
    assert!(wait_until(T, || drone_1
        .stats()
        .frames
        .load(Ordering::Relaxed)
        > 0
        && alive_workers(&dashboard).len() == 1));
    let uavs = || dashboard.alive_now(keys::ALL_ALIVE_UAVS).unwrap().len();
    assert!(
        wait_until(T, || uavs() == 1),
        "the cloud's dashboard does not see the ground station's drone"
    );

    // A drone at the ground station may not command its neighbours through either router.
    let rogue = avery_mesh::open(at("uav-2", &ground)).unwrap();
    put_intent(&rogue, &forged_intent("forged-1", Target::Fleet));
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(
        drone_1.stats().intents.load(Ordering::Relaxed),
        0,
        "an intent from a drone's certificate crossed the routers"
    );

    put_intent(
        &dashboard,
        &intent(
            "real-1",
            Target::Group("north".into()),
            "Highlight the people on the roofs",
            Level::Insight,
        ),
    );
    assert!(
        wait_until(T, || drone_1.stats().answers.load(Ordering::Relaxed) >= 2),
        "no answers came back down to the drone"
    );
    assert_eq!(drone_1.stats().intents.load(Ordering::Relaxed), 1);
    assert_eq!(drone_1.stats().refused_answers.load(Ordering::Relaxed), 0);
    drone_1.stop();
    worker.stop();
}

#[test]
fn only_a_dashboard_can_replay_standing_intents_and_a_drone_gets_only_its_own() {
    let _s = serial();
    init_logs();
    let mesh = Shipped::start("embedded-loopback.json5", "router");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let dash = rt
        .block_on(avery_dashboard::Dashboard::start(
            mesh.open("dashboard"),
            "dashboard",
            memory_store(),
        ))
        .unwrap();
    let (users, password) = avery_dashboard::Users::generated_operator("op");
    let security = avery_dashboard::Security::new(users, "127.0.0.1:0".parse().unwrap());
    let (tx, rx) = tokio::sync::oneshot::channel();
    rt.spawn(avery_dashboard::serve(
        dash.clone(),
        security,
        "127.0.0.1:0".parse().unwrap(),
        Some(tx),
        std::future::pending(),
    ));
    let addr = rt.block_on(rx).unwrap();
    let token = avery_dashboard::client::login(addr, "op", &password).unwrap();
    // A drone the dashboard knows, so it takes an intent for uav-3; then the drone goes.
    let early = avery_agent::spawn(
        drone("uav-3", "south", 16.0),
        mesh.client("uav-3"),
        model(),
        lut(),
    )
    .unwrap();
    assert!(wait_until(T, || dash
        .with_state(|s| s.uavs.get("uav-3").is_some_and(|u| u.online))));
    let body = serde_json::json!({"target": "uav:uav-3", "prompt": "Highlight the people on the roofs", "level": "insight"});
    let r = avery_dashboard::client::post_json_auth(addr, "/api/intents", &body, &token).unwrap();
    assert_eq!(r.status, 200, "{}", r.json());
    early.stop();

    // A worker's certificate poses as a dashboard: a queryable on the intent keys that serves a
    // forged intent, and a dashboard's liveliness token. The routers refuse both.
    let rogue = mesh.open("worker-1");
    let forged =
        avery_protocol::encode(&Message::Intent(forged_intent("forged-1", Target::Fleet))).unwrap();
    let queryable = rogue.serve(keys::ALL_INTENTS, move |q| {
        let _ = q.reply(keys::INTENT_FLEET, forged.clone());
    });
    let token = rogue.declare_alive(&keys::alive_dashboard("evil"));

    // A drone that starts now gets nothing forged, and uav-1 cannot read uav-3's standing intent.
    let late = avery_agent::spawn(
        drone("uav-1", "north", 16.0),
        mesh.client("uav-1"),
        model(),
        lut(),
    )
    .unwrap();
    let uav1 = mesh.open("uav-1");
    let got = uav1
        .ask_all(&keys::intent_uav("uav-3"), Duration::from_secs(2))
        .unwrap();
    assert!(
        got.is_empty(),
        "a drone read another drone's standing intent"
    );
    std::thread::sleep(Duration::from_secs(3));
    assert_eq!(
        late.stats().intents.load(Ordering::Relaxed),
        0,
        "the drone took an intent served by a worker's certificate"
    );

    // uav-3 comes back and resumes its intent from the real dashboard.
    let worker = avery_worker::spawn("worker-2", mesh.client("worker-2"), model()).unwrap();
    let back = avery_agent::spawn(
        drone("uav-3", "south", 16.0),
        mesh.client("uav-3"),
        model(),
        lut(),
    )
    .unwrap();
    assert!(
        wait_until(T, || back.stats().intents_replayed.load(Ordering::Relaxed)
            == 1),
        "uav-3 did not get its standing intent back"
    );
    assert!(
        wait_until(T, || back.stats().insight_sent.load(Ordering::Relaxed) >= 2),
        "uav-3 did not resume streaming"
    );
    drop((queryable, token));
    for a in [late, back] {
        a.stop();
    }
    worker.stop();
    rt.shutdown_background();
}
