//! `--metrics ADDR:PORT` of `avery agent` and `avery worker`: `GET /metrics` (Prometheus,
//! OpenMetrics text) on a small runtime of its own, loopback unless `--metrics-insecure`.

use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::Context;
use avery_metrics::Exposition;
use clap::Args;

/// The metrics flags.
#[derive(Args)]
pub struct MetricsArgs {
    /// Serve Prometheus metrics at http://ADDR:PORT/metrics (loopback only unless --metrics-insecure).
    #[arg(long, value_name = "ADDR:PORT")]
    metrics: Option<SocketAddr>,
    /// Let --metrics listen beyond loopback, where the endpoint has no login (warns).
    #[arg(long)]
    metrics_insecure: bool,
}

/// A running `/metrics` endpoint; dropping it stops it.
pub struct MetricsServer {
    _runtime: tokio::runtime::Runtime,
}

impl MetricsArgs {
    /// Refuses an address beyond loopback without `--metrics-insecure` (before anything starts).
    pub fn check(&self) -> anyhow::Result<()> {
        match self.metrics {
            Some(addr) => {
                avery_metrics::check_listen(addr, self.metrics_insecure).map_err(anyhow::Error::msg)
            }
            None => Ok(()),
        }
    }

    /// Serves `exposition` where the flags say, if they say anywhere.
    pub fn serve(&self, exposition: Arc<Exposition>) -> anyhow::Result<Option<MetricsServer>> {
        let Some(addr) = self.metrics else {
            return Ok(None);
        };
        self.check()?;
        if !addr.ip().is_loopback() {
            tracing::warn!(%addr, "serving /metrics beyond loopback without a login (--metrics-insecure)");
        }
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("metrics")
            .enable_all()
            .build()?;
        let listener = runtime
            .block_on(tokio::net::TcpListener::bind(addr))
            .with_context(|| format!("--metrics {addr}"))?;
        let local = listener.local_addr()?;
        let app = axum::Router::new().route(
            "/metrics",
            axum::routing::get(move || {
                let exposition = exposition.clone();
                async move {
                    (
                        [(
                            axum::http::header::CONTENT_TYPE,
                            avery_metrics::CONTENT_TYPE,
                        )],
                        exposition.render(),
                    )
                }
            }),
        );
        runtime.spawn(async move {
            if let Err(e) = axum::serve(listener, app).await {
                tracing::error!("serving /metrics: {e}");
            }
        });
        println!("metrics: http://{local}/metrics");
        Ok(Some(MetricsServer { _runtime: runtime }))
    }
}
