use anyhow::Result;
use didsee_client::Client;

pub fn run(service: &str) -> Result<()> {
    let mut client = Client::connect(service)?;
    let s = client.status()?;
    println!(
        "daemon up on '{}' (pid {}, protocol v{})",
        s.service, s.pid, s.protocol_version
    );
    println!("backend:          {}", s.backend);
    println!("uptime:           {:.1} s", s.uptime_s);
    println!(
        "clients:          {} connected (max {})",
        s.connected_clients, s.max_clients
    );
    println!(
        "requests:         {} served, {} rejected, {} dropped (client gone)",
        s.requests_served, s.requests_rejected, s.requests_dropped
    );
    if !s.requests_rejected_by_status.is_empty() {
        let counts: Vec<String> = s
            .requests_rejected_by_status
            .iter()
            .map(|(status, n)| format!("{status} {n}"))
            .collect();
        println!("rejected:         {}", counts.join(", "));
    }
    if let Some(t) = &s.stream_topic {
        println!(
            "stream '{t}':     {} frames completed, {} dropped (newest frame won), {} rejected",
            s.stream_frames_completed, s.stream_frames_dropped, s.stream_frames_rejected
        );
    }
    Ok(())
}
