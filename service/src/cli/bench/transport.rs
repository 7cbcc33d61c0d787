//! `didsee bench transport`: no-op round trips through the daemon, beside the same copies
//! inside one process (the floor) and over a Unix-domain socket.

use std::mem::MaybeUninit;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use didsee_backends::classical::NoopBackend;
use didsee_client::{Client, ClientOptions, Frame};
use didsee_proto::{Limits, ResponseView};
use std::os::unix::net::UnixListener;

use super::unix_socket::{uds_round_trips, uds_server};
use super::{assume_init, checksum, frame_data, percentile, row, start_daemon, Row, TransportArgs};
use crate::daemon::respond::{handle, Scratch};

fn iceoryx_round_trips(
    service: &str,
    clients: usize,
    (w, h): (u32, u32),
    n: usize,
    spin: Duration,
) -> Result<Row> {
    let t = Instant::now();
    let handles: Vec<_> = (0..clients)
        .map(|_| {
            let service = service.to_string();
            std::thread::spawn(move || -> Result<(Vec<Duration>, Vec<Duration>)> {
                let (rgb, depth) = frame_data(w, h);
                let frame = Frame::realsense(w, h, &rgb, &depth, 0.001);
                let options = ClientOptions {
                    spin,
                    ..Default::default()
                };
                let mut client = Client::connect_with(&service, options)?;
                let mut lat = Vec::with_capacity(n);
                let mut work = Vec::with_capacity(n);
                for i in 0..n + 20 {
                    let t = Instant::now();
                    let answer = client.send_frame(&frame)?.wait()?;
                    std::hint::black_box(checksum(&answer.view()?.depth_m));
                    let t_us = answer.header().timings;
                    drop(answer);
                    if i >= 20 {
                        lat.push(t.elapsed());
                        work.push(Duration::from_micros(
                            (t_us.preprocess_us + t_us.model_us + t_us.postprocess_us) as u64,
                        ));
                    }
                }
                Ok((lat, work))
            })
        })
        .collect();
    let mut lat = Vec::new();
    let mut work = Vec::new();
    for hnd in handles {
        let (l, wk) = hnd
            .join()
            .map_err(|_| anyhow::anyhow!("client thread panicked"))??;
        lat.extend(l);
        work.extend(wk);
    }
    work.sort();
    let mut r = row("iceoryx2 daemon", clients, w, h, lat, t.elapsed());
    r.daemon_p50_us = Some(percentile(&work, 0.5));
    Ok(r)
}

/// The request's bytes written, processed by the same code the daemon runs, the answer written
/// and read: everything but the transport.
fn in_process_floor(w: u32, h: u32, n: usize) -> Row {
    let (rgb, depth) = frame_data(w, h);
    let frame = Frame::realsense(w, h, &rgb, &depth, 0.001);
    let layout = frame.layout();
    let mut request = vec![MaybeUninit::<u8>::uninit(); layout.total_len];
    let mut scratch = Scratch::default();
    let mut backend = NoopBackend;
    let mut response: Vec<MaybeUninit<u8>> = Vec::new();
    let mut lat = Vec::with_capacity(n);
    let t0 = Instant::now();
    for i in 0..n + 20 {
        let t = Instant::now();
        frame.write_payload(&mut request);
        // SAFETY: the buffer was fully written just above.
        let req: &[u8] = unsafe { assume_init(request.as_slice()) };
        let header = frame.header();
        let mut outcome = handle(
            &header,
            req,
            &Limits::default(),
            &mut backend,
            &mut scratch,
            Duration::ZERO,
            None,
            Vec::new,
        );
        response.resize(outcome.payload_len(), MaybeUninit::uninit());
        outcome.write(&scratch, &mut response);
        outcome.finish_timings();
        // SAFETY: the buffer was fully written just above.
        let resp: &[u8] = unsafe { assume_init(response.as_slice()) };
        let sum = ResponseView::new(&outcome.header, resp).map(|v| checksum(&v.depth_m));
        std::hint::black_box(sum.ok());
        if i >= 20 {
            lat.push(t.elapsed());
        }
    }
    row("in-process floor", 1, w, h, lat, t0.elapsed())
}

pub(super) fn run(a: TransportArgs) -> Result<()> {
    let clients = if a.clients.is_empty() {
        vec![1, 4]
    } else {
        a.clients.clone()
    };
    if a.width.len() != a.height.len() {
        bail!("--width and --height must be given the same number of times");
    }
    let sizes: Vec<(u32, u32)> = if a.width.is_empty() {
        vec![(640, 480), (1280, 720)]
    } else {
        a.width
            .iter()
            .copied()
            .zip(a.height.iter().copied())
            .collect()
    };
    let max_clients = clients.iter().copied().max().unwrap_or(1);
    let service = format!("didsee/bench-{}", std::process::id());
    let _daemon = start_daemon(&service, max_clients, a.spin_us)?;
    let dir = std::env::temp_dir().join(format!("didsee-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let sock = dir.join("uds.sock");
    let _ = std::fs::remove_file(&sock);
    let listener = UnixListener::bind(&sock).context("binding the Unix socket")?;
    std::thread::spawn(move || uds_server(listener));

    let mut rows = Vec::new();
    for &(w, h) in &sizes {
        let n = a.requests;
        let floor = std::thread::spawn(move || {
            in_process_floor(w, h, n);
            in_process_floor(w, h, n)
        });
        rows.push(
            floor
                .join()
                .map_err(|_| anyhow::anyhow!("floor thread panicked"))?,
        );
        for &c in &clients {
            let spin = Duration::from_micros(a.spin_us);
            rows.push(iceoryx_round_trips(&service, c, (w, h), a.requests, spin)?);
            rows.push(uds_round_trips(&sock, c, w, h, a.requests)?);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    println!("| transport | clients | frame | p50 (us) | p99 (us) | aggregate req/s | daemon work p50 (us) |");
    println!("|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {} | {} | {:.0} | {:.0} | {:.0} | {} |",
            r.case,
            r.clients,
            r.size,
            r.p50_us,
            r.p99_us,
            r.per_s,
            r.daemon_p50_us.map_or("-".into(), |d| format!("{d:.0}"))
        );
    }
    Ok(())
}
