//! The mesh of one process for benchmarks and experiments: a throwaway PKI for a fleet, the
//! embedded router on a free loopback port, the fleet's workers, and the dashboard on loopback
//! with a generated operator, all over mutual TLS with the fleet's access control. Drones are the
//! caller's: they join with [`LocalMesh::client`].

use std::sync::Arc;

use anyhow::Context;
use avery_dashboard::auth::{Security, Users};
use avery_mesh::acl::Fleet;
use avery_mesh::local::LocalPki;

/// A running mesh; dropping it stops the dashboard's runtime and the router.
pub struct LocalMesh {
    pki: LocalPki,
    endpoint: String,
    /// The fleet's workers, in `fleet.workers` order.
    pub workers: Vec<avery_worker::WorkerHandle>,
    /// The in-process dashboard.
    pub dashboard: Arc<avery_dashboard::Dashboard>,
    /// Its HTTP address.
    pub http: std::net::SocketAddr,
    token: String,
    _rt: tokio::runtime::Runtime,
    _router: avery_mesh::Router,
}

impl LocalMesh {
    /// Starts the router, `fleet.workers` on `model` and the dashboard `fleet.dashboards[0]`,
    /// the router also listening (on the same port) at `hosts`, addresses of this machine that
    /// drones elsewhere reach it by (its certificate names them).
    pub fn start_on(
        fleet: &Fleet,
        model: Arc<avery_model::AveryModel>,
        hosts: &[String],
    ) -> anyhow::Result<Self> {
        Self::start_with(fleet, model, hosts, avery_worker::WorkerConfig::new)
    }

    /// The same, each worker with the settings `worker` gives for its id.
    pub fn start_with(
        fleet: &Fleet,
        model: Arc<avery_model::AveryModel>,
        hosts: &[String],
        worker: impl Fn(&str) -> avery_worker::WorkerConfig,
    ) -> anyhow::Result<Self> {
        let pki =
            LocalPki::with_router_names(fleet.clone(), hosts).context("making a throwaway PKI")?;
        let port = avery_mesh::free_loopback_port()?;
        let endpoint = pki.transport("router")?.loopback(port);
        let mut config = pki.router_config(&endpoint)?;
        let endpoints: Vec<String> = std::iter::once(endpoint.clone())
            .chain(hosts.iter().map(|h| format!("tls/{h}:{port}")))
            .collect();
        config.set("listen/endpoints", &serde_json::to_string(&endpoints)?)?;
        let router = avery_mesh::Router::start(config)
            .with_context(|| format!("starting the embedded router on {endpoints:?}"))?;
        let client = |id: &str| {
            pki.client_config(id, &endpoint)
                .map_err(anyhow::Error::from)
        };
        let workers = fleet
            .workers
            .iter()
            .map(|id| {
                Ok(avery_worker::spawn_with(
                    worker(id),
                    client(id)?,
                    model.clone(),
                )?)
            })
            .collect::<anyhow::Result<Vec<_>>>()?;

        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()?;
        let (users, password) = Users::generated_operator("operator");
        let http: std::net::SocketAddr = "127.0.0.1:0".parse().expect("an address");
        let security = Security::new(users, http).with_intent_rate(6000, 1000);
        let store = avery_dashboard::Store::temporary(avery_dashboard::Retention::default())?;
        let (tx, rx) = tokio::sync::oneshot::channel();
        let id = fleet
            .dashboards
            .first()
            .context("the fleet has no dashboard")?
            .clone();
        let dash_config = client(&id)?;
        let dashboard = rt.block_on(async move {
            let session = avery_mesh::Mesh::open(dash_config)?;
            let dash = avery_dashboard::Dashboard::start(session, &id, store).await?;
            tokio::spawn(avery_dashboard::serve(
                dash.clone(),
                security,
                http,
                Some(tx),
                std::future::pending::<()>(),
            ));
            anyhow::Ok(dash)
        })?;
        let http = rt.block_on(rx).context("the dashboard did not start")?;
        let token = avery_dashboard::client::login(http, "operator", &password)?;
        Ok(Self {
            pki,
            endpoint,
            workers,
            dashboard,
            http,
            token,
            _rt: rt,
            _router: router,
        })
    }

    /// The PKI folder (what `--pki` takes).
    pub fn pki_dir(&self) -> &std::path::Path {
        self.pki.dir()
    }

    /// The router's port (on loopback and every host it listens at).
    pub fn port(&self) -> u16 {
        self.endpoint
            .rsplit(':')
            .next()
            .and_then(|p| p.parse().ok())
            .unwrap_or(0)
    }

    /// The Zenoh configuration of fleet member `id` (its certificate, the router's endpoint).
    pub fn client(&self, id: &str) -> anyhow::Result<avery_mesh::Config> {
        self.pki
            .client_config(id, &self.endpoint)
            .map_err(anyhow::Error::from)
    }

    /// Posts an intent as the operator, as the dashboard's page would.
    pub fn post_intent(&self, body: &serde_json::Value) -> anyhow::Result<()> {
        let r =
            avery_dashboard::client::post_json_auth(self.http, "/api/intents", body, &self.token)?;
        anyhow::ensure!(
            r.status == 200,
            "POST /api/intents: {} {}",
            r.status,
            r.json()
        );
        Ok(())
    }

    /// Drones the dashboard sees online.
    pub fn online_uavs(&self) -> usize {
        self.dashboard
            .with_state(|s| s.uavs.values().filter(|u| u.online).count())
    }

    /// Waits until `n` drones are online, at most `limit`.
    pub fn wait_online(&self, n: usize, limit: std::time::Duration) -> anyhow::Result<()> {
        let deadline = std::time::Instant::now() + limit;
        loop {
            let online = self.online_uavs();
            if online >= n {
                return Ok(());
            }
            anyhow::ensure!(
                std::time::Instant::now() < deadline,
                "only {online} of {n} drones came online in {} s",
                limit.as_secs()
            );
            std::thread::sleep(std::time::Duration::from_millis(200));
        }
    }
}
