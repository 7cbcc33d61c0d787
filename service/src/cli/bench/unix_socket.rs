//! The same round trip over a Unix-domain socket: what a user would otherwise write.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::time::{Duration, Instant};

use std::mem::MaybeUninit;

use anyhow::Result;
use didsee_backends::classical::NoopBackend;
use didsee_client::Frame;
use didsee_proto::{Limits, RequestHeader, ResponseHeader, ResponseView};

use super::{assume_init, checksum, frame_data, row, Row};
use crate::daemon::respond::{handle, Scratch};

pub(super) fn uds_server(listener: UnixListener) {
    for stream in listener.incoming() {
        let Ok(mut s) = stream else { return };
        std::thread::spawn(move || {
            let mut scratch = Scratch::default();
            let mut backend = NoopBackend;
            let mut payload = Vec::new();
            let mut hdr = [0u8; size_of::<RequestHeader>()];
            let mut len = [0u8; 8];
            let mut out = Vec::new();
            while s.read_exact(&mut hdr).is_ok() && s.read_exact(&mut len).is_ok() {
                let header: RequestHeader = bytemuck::pod_read_unaligned(&hdr);
                payload.resize(u64::from_le_bytes(len) as usize, 0);
                if s.read_exact(&mut payload).is_err() {
                    return;
                }
                let mut outcome = handle(
                    &header,
                    &payload,
                    &Limits::default(),
                    &mut backend,
                    &mut scratch,
                    Duration::ZERO,
                    None,
                    Vec::new,
                );
                out.resize(outcome.payload_len(), MaybeUninit::<u8>::uninit());
                outcome.write(&scratch, &mut out);
                outcome.finish_timings();
                // SAFETY: the buffer was fully written just above.
                let out: &[u8] = unsafe { assume_init(out.as_slice()) };
                let ok = s.write_all(bytemuck::bytes_of(&outcome.header)).is_ok()
                    && s.write_all(&(out.len() as u64).to_le_bytes()).is_ok()
                    && s.write_all(out).is_ok();
                if !ok {
                    return;
                }
            }
        });
    }
}

pub(super) fn uds_round_trips(
    path: &std::path::Path,
    clients: usize,
    w: u32,
    h: u32,
    n: usize,
) -> Result<Row> {
    let t = Instant::now();
    let handles: Vec<_> = (0..clients)
        .map(|_| {
            let path = path.to_path_buf();
            std::thread::spawn(move || -> Result<Vec<Duration>> {
                let (rgb, depth) = frame_data(w, h);
                let frame = Frame::realsense(w, h, &rgb, &depth, 0.001);
                let mut s = UnixStream::connect(&path)?;
                let mut req = vec![MaybeUninit::<u8>::uninit(); frame.layout().total_len];
                let mut rhdr = [0u8; size_of::<ResponseHeader>()];
                let mut len = [0u8; 8];
                let mut resp = Vec::new();
                let mut lat = Vec::with_capacity(n);
                for i in 0..n + 20 {
                    let t = Instant::now();
                    frame.write_payload(&mut req);
                    // SAFETY: the buffer was fully written just above.
                    let bytes: &[u8] = unsafe { assume_init(req.as_slice()) };
                    s.write_all(bytemuck::bytes_of(&frame.header()))?;
                    s.write_all(&(bytes.len() as u64).to_le_bytes())?;
                    s.write_all(bytes)?;
                    s.read_exact(&mut rhdr)?;
                    s.read_exact(&mut len)?;
                    resp.resize(u64::from_le_bytes(len) as usize, 0);
                    s.read_exact(&mut resp)?;
                    let h: ResponseHeader = bytemuck::pod_read_unaligned(&rhdr);
                    let sum = ResponseView::new(&h, &resp).map(|v| checksum(&v.depth_m));
                    std::hint::black_box(sum.ok());
                    if i >= 20 {
                        lat.push(t.elapsed());
                    }
                }
                Ok(lat)
            })
        })
        .collect();
    let mut lat = Vec::new();
    for hnd in handles {
        lat.extend(
            hnd.join()
                .map_err(|_| anyhow::anyhow!("client thread panicked"))??,
        );
    }
    Ok(row("unix socket", clients, w, h, lat, t.elapsed()))
}
