use anyhow::{anyhow, Result};
use clap::Args;
use didsee_proto::DEFAULT_SERVICE;
use didsee_service::backend::{by_name, BACKENDS};
use didsee_service::daemon::{serve, DaemonConfig};

#[derive(Args, Debug)]
pub struct ServeArgs {
    /// Backend: fill (colour-guided hole filling), nearest (TransCG-style nearest valid
    /// pixel), noop (returns the input depth; for transport benchmarks).
    #[arg(long, default_value = "fill")]
    backend: String,
    /// iceoryx2 service name clients connect to.
    #[arg(long, default_value = DEFAULT_SERVICE)]
    service: String,
    /// Most client processes connected at once.
    #[arg(long, default_value_t = 8)]
    max_clients: usize,
    /// Also complete camera frames published on this topic and publish them on TOPIC/completed.
    #[arg(long, value_name = "TOPIC")]
    stream: Option<String>,
}

pub fn run(a: ServeArgs) -> Result<()> {
    let backend = by_name(&a.backend)
        .ok_or_else(|| anyhow!("--backend {}: unknown; allowed: {BACKENDS}", a.backend))?;
    if a.max_clients == 0 || a.max_clients > 256 {
        return Err(anyhow!(
            "--max-clients {}: must be in 1..=256",
            a.max_clients
        ));
    }
    let config = DaemonConfig {
        service: a.service,
        max_clients: a.max_clients,
        stream_topic: a.stream,
        ..Default::default()
    };
    serve(config, backend, || {
        // A line on stdout that scripts and tests can wait for.
        println!("didsee: ready");
    })?;
    Ok(())
}
