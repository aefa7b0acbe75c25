//! Shared harness of the end-to-end tests: an embedded router on a free loopback port, with
//! mutual TLS and access control for the tests' fleet (a throwaway CA and every identity), the
//! shipped model loaded once, and an observer session that records what crosses the mesh.

use std::sync::{Arc, Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

use avery_agent::{AgentConfig, FrameSource, LinkConfig};
use avery_lut::Lut;
use avery_mesh::acl::{Fleet, RouterEntry, UavEntry};
use avery_mesh::local::LocalPki;
/// A process's session on the mesh (the harness has its own `Mesh`, the router).
pub use avery_mesh::Mesh as Session;
use avery_model::{AveryModel, ModelConfig};
use avery_protocol::{keys, Answer, Goal, Intent, Level, Message, Target, Telemetry};
use avery_uplink::Trace;

/// The tests share two cores: run them one at a time so timings mean something.
pub fn serial() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Logs to the test output (`RUST_LOG=info cargo test` to see them).
pub fn init_logs() {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "warn,zenoh=error".into()),
        )
        .with_test_writer()
        .try_init();
}

/// The shipped avery-tiny model, loaded once per test binary.
pub fn model() -> Arc<AveryModel> {
    static MODEL: OnceLock<Arc<AveryModel>> = OnceLock::new();
    MODEL
        .get_or_init(|| {
            let cfg = ModelConfig::avery_tiny();
            Arc::new(
                AveryModel::load(
                    &cfg,
                    &[avery_model::default_weights_path(&cfg.name)],
                    &candle_core::Device::Cpu,
                )
                .expect("shipped weights load"),
            )
        })
        .clone()
}

/// The measured LUT of the shipped model.
pub fn lut() -> Lut {
    Lut::load(&Lut::default_path("avery-tiny")).expect("shipped LUT loads")
}

/// The fleet every end-to-end test's router admits: each id a test gives a drone or a worker.
pub fn test_fleet() -> Fleet {
    let uav = |id: &str, group: &str| UavEntry {
        id: id.into(),
        group: group.into(),
    };
    Fleet {
        uavs: vec![
            uav("uav-a", "north"),
            uav("uav-n1", "north"),
            uav("uav-n2", "north"),
            uav("uav-s1", "south"),
            uav("uav-s2", "south"),
            uav("uav-o", "north"),
            uav("uav-e", "north"),
            uav("uav-x", "north"),
            uav("uav-y", "north"),
            uav("uav-1", "north"),
            uav("uav-2", "north"),
            uav("uav-3", "south"),
            uav("uav-s", "north"),
            uav("uav-m", "north"),
        ],
        workers: ["w-1", "w-2", "w-3"].map(String::from).to_vec(),
        dashboards: vec!["dashboard".into(), OBSERVER.into()],
        // The observer's wiretap on the Insight packets holds a router's identity: routers relay
        // everything, and no member's role may read other members' work.
        routers: [avery_mesh::local::LOCAL_ROUTER, TAP]
            .map(RouterEntry::named)
            .to_vec(),
        ..Fleet::default()
    }
}

/// The identity of the observer's wiretap (a router's role).
pub const TAP: &str = "tap";

/// The observer's identity: a dashboard (it reads answers and telemetry, and puts intents).
pub const OBSERVER: &str = "observer";

/// An embedded router on a free loopback port, mutual TLS with [`test_fleet`]'s access control.
pub struct Mesh {
    /// `tls/127.0.0.1:PORT`.
    pub endpoint: String,
    router: Option<avery_mesh::Router>,
    pki: LocalPki,
}

impl Mesh {
    /// Starts the router.
    pub fn start() -> Self {
        let mut m = Self::unstarted();
        m.restart();
        m
    }

    /// A mesh whose router is not started yet.
    pub fn unstarted() -> Self {
        let pki = LocalPki::new(test_fleet()).expect("a throwaway PKI");
        Self {
            endpoint: format!(
                "tls/127.0.0.1:{}",
                avery_mesh::free_loopback_port().expect("a free port")
            ),
            router: None,
            pki,
        }
    }

    /// (Re)starts the router on the same endpoint.
    pub fn restart(&mut self) {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            match avery_mesh::Router::start(
                self.pki
                    .router_config(&self.endpoint)
                    .expect("router config"),
            ) {
                Ok(r) => {
                    self.router = Some(r);
                    return;
                }
                Err(e) if Instant::now() < deadline => {
                    eprintln!("router not up yet: {e}");
                    std::thread::sleep(Duration::from_millis(200));
                }
                Err(e) => panic!("router: {e}"),
            }
        }
    }

    /// Stops the router (clients keep retrying).
    pub fn stop_router(&mut self) {
        if let Some(r) = self.router.take() {
            r.close().expect("router closes");
        }
    }

    /// A client configuration for this router, as the identity `id` of [`test_fleet`].
    pub fn client_as(&self, id: &str) -> avery_mesh::Config {
        self.pki
            .client_config(id, &self.endpoint)
            .expect("client config")
    }

    /// The throwaway PKI (to issue an identity the fleet does not name).
    pub fn pki(&self) -> &LocalPki {
        &self.pki
    }
}

impl Drop for Mesh {
    fn drop(&mut self) {
        self.stop_router();
    }
}

/// What an [`Observer`] has seen of one kind, in arrival order, shared with its subscriber.
pub type Seen<T> = Arc<Mutex<Vec<T>>>;

/// Records answers, telemetry and the work packets seen on the mesh.
pub struct Observer {
    session: Session,
    /// Every answer, in arrival order.
    pub answers: Seen<Answer>,
    /// Every telemetry sample.
    pub telemetry: Seen<Telemetry>,
    /// Every Insight work packet: (key, bytes), seen through a router's identity.
    pub insight: Seen<(String, Vec<u8>)>,
    _tap: Session,
    _subs: Vec<avery_mesh::Declared>,
}

impl Observer {
    /// Subscribes through its own session.
    pub fn new(mesh: &Mesh) -> Self {
        let session = avery_mesh::open(mesh.client_as(OBSERVER)).expect("observer session");
        let answers = Arc::new(Mutex::new(Vec::new()));
        let telemetry = Arc::new(Mutex::new(Vec::new()));
        let mut subs = Vec::new();
        let a = answers.clone();
        subs.push(
            session
                .subscribe(keys::ALL_ANSWERS, move |s| {
                    if let Ok(Message::Answer(x)) = avery_protocol::decode(s.payload()) {
                        a.lock().unwrap().push(x);
                    }
                })
                .unwrap(),
        );
        let t = telemetry.clone();
        subs.push(
            session
                .subscribe(keys::ALL_TELEMETRY, move |s| {
                    if let Ok(Message::Telemetry(x)) = avery_protocol::decode(s.payload()) {
                        t.lock().unwrap().push(x);
                    }
                })
                .unwrap(),
        );
        let tap = avery_mesh::open(mesh.client_as(TAP)).expect("wiretap session");
        let insight = Arc::new(Mutex::new(Vec::new()));
        let i = insight.clone();
        subs.push(
            tap.subscribe(keys::ALL_INSIGHT_ANY, move |s| {
                i.lock()
                    .unwrap()
                    .push((s.key().to_string(), s.payload().to_vec()))
            })
            .unwrap(),
        );
        Self {
            session,
            answers,
            telemetry,
            insight,
            _tap: tap,
            _subs: subs,
        }
    }

    /// The observer's session (to publish from a test).
    pub fn session(&self) -> &Session {
        &self.session
    }

    /// Answers so far.
    pub fn answers(&self) -> Vec<Answer> {
        self.answers.lock().unwrap().clone()
    }
}

/// A drone on a constant link of `mbps` (in the paper's units, scaled to this model), with no previews.
pub fn drone(id: &str, group: &str, mbps: f64) -> AgentConfig {
    let lut = lut();
    let link = LinkConfig {
        trace: Trace::constant(mbps, 3600.0),
        time_scale: 1.0,
        bandwidth_scale: lut.paper_bandwidth_scale(),
    };
    let mut cfg = AgentConfig::new(
        id,
        group,
        FrameSource::Synthetic {
            split: flood_synth::Split::Val,
            seed: 0,
            first: 0,
        },
        link,
    );
    cfg.preview_px = 0;
    cfg
}

/// An operator's intent, as a dashboard would publish it (Insight at the paper's 0.5 pps).
pub fn intent(id: &str, target: Target, prompt: &str, level: Level) -> Intent {
    Intent {
        id: id.into(),
        target,
        prompt: prompt.into(),
        level,
        goal: Goal::PrioritizeAccuracy,
        min_rate_pps: if level == Level::Insight { 0.5 } else { 0.0 },
        min_fidelity: None,
        issued_at_ms: avery_mesh::now_ms(),
        duration_s: None,
        operator: "test-operator".into(),
    }
}

/// Puts `intent` on its target's key through `session`.
pub fn put_intent(session: &Session, intent: &Intent) {
    let bytes = avery_protocol::encode(&Message::Intent(intent.clone())).expect("intents encode");
    session
        .put(&intent.target.key(), bytes, avery_mesh::Stream::Intent)
        .expect("put");
}

/// Polls `f` every 50 ms until it holds or `timeout` passes.
pub fn wait_until(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    f()
}

/// Intersection over union of two 0/1 masks (1 when both are empty).
pub fn iou(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len(), "mask sizes differ");
    let (mut inter, mut union) = (0usize, 0usize);
    for (&x, &y) in a.iter().zip(b) {
        inter += (x != 0 && y != 0) as usize;
        union += (x != 0 || y != 0) as usize;
    }
    if union == 0 {
        1.0
    } else {
        inter as f64 / union as f64
    }
}

/// A dashboard store in memory (nothing outlives the test).
pub fn memory_store() -> avery_dashboard::Store {
    avery_dashboard::Store::in_memory(avery_dashboard::Retention::new(30, 100_000))
        .expect("an in-memory store")
}
