//! `didsee serve`: the long-lived process that owns the backend and answers clients.
//!
//! One thread owns every iceoryx2 port (they are `!Send`). It sleeps on a WaitSet until a
//! client's wake-up event, a camera frame or the housekeeping tick, drains the new requests
//! into a per-client round-robin queue, and answers one request at a time, draining again in
//! between, so a new client waits for at most one request of every other client.

mod queue;
mod rejections;
pub mod respond;
pub mod shm;
mod stop;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use didsee_proto::transport::{Ipc, RequestResponse};
use didsee_proto::DaemonStatus;
use didsee_proto::{Limits, RequestHeader, ResponseHeader, PROTOCOL_VERSION};
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::identifiers::UniqueClientId;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use tracing::{debug, info, info_span, warn};

use didsee_backends::Backend;
use ports::{Ports, Stream};
use queue::FairQueue;
use rejections::RejectionLog;
use respond::{handle, prepare, run_batch, Outcome, Prepared, Scratch};

/// Loans `outcome.payload_len()` bytes from `$port` (an active request or the stream's
/// publisher: the same calls, no common trait), writes the outcome into them and sends.
macro_rules! publish {
    ($port:expr, $outcome:expr, $scratch:expr) => {
        $port
            .loan_slice_uninit($outcome.payload_len())
            .map_err(|e| format!("loan: {e:?}"))
            .and_then(|mut out| {
                $outcome.write($scratch, out.payload_mut());
                $outcome.finish_timings();
                *out.user_header_mut() = $outcome.header;
                // SAFETY: `Outcome::write` initialised every byte of the payload.
                let out = unsafe { out.assume_init() };
                out.send().map(|_| ()).map_err(|e| format!("send: {e:?}"))
            })
    };
}

mod ports;

type Request = ActiveRequest<Ipc, [u8], RequestHeader, [u8], ResponseHeader>;

/// Settings of one daemon.
#[derive(Debug, Clone)]
pub struct DaemonConfig {
    pub service: String,
    pub max_clients: usize,
    pub stream_topic: Option<String>,
    pub limits: Limits,
    /// Dead-node cleanup and queue pruning period.
    pub housekeeping: Duration,
    pub shm_dir: PathBuf,
    /// Most same-size requests (of different clients, in turn) run in one backend call.
    pub max_batch: usize,
    /// Bytes a backend call may need beyond the resident model (its estimate): larger frames
    /// are refused, batches are cut to fit. `None`: no budget.
    pub max_memory: Option<u64>,
    /// After a request, keep polling this long before sleeping on the WaitSet again: a
    /// client in a loop sends its next frame within this window and is picked up without
    /// the cost of a wake-up (zero: always sleep).
    pub spin: Duration,
}

impl Default for DaemonConfig {
    fn default() -> Self {
        Self {
            service: didsee_proto::DEFAULT_SERVICE.into(),
            max_clients: 8,
            stream_topic: None,
            limits: Limits::with_max_frame(1920, 1080),
            housekeeping: Duration::from_millis(250),
            shm_dir: PathBuf::from("/dev/shm"),
            max_batch: 4,
            max_memory: None,
            spin: Duration::from_micros(500),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    #[error("another didsee daemon is already serving '{service}' (iceoryx2: {detail}); stop it or pick another --service")]
    AlreadyRunning { service: String, detail: String },
    #[error("shared memory: {0}")]
    SharedMemory(String),
    #[error("iceoryx2 {what}: {detail}")]
    Iceoryx { what: &'static str, detail: String },
    #[error(transparent)]
    Transport(#[from] didsee_proto::transport::TransportError),
    #[error("could not start the signal watcher thread: {0}")]
    Thread(std::io::Error),
}

/// Names the iceoryx2 call that failed.
trait IceResult<T> {
    fn ice(self, what: &'static str) -> Result<T, DaemonError>;
}

impl<T, E: core::fmt::Debug> IceResult<T> for Result<T, E> {
    fn ice(self, what: &'static str) -> Result<T, DaemonError> {
        self.map_err(|e| DaemonError::Iceoryx {
            what,
            detail: format!("{e:?}"),
        })
    }
}

struct Queued {
    request: Request,
    received_at: Instant,
}

struct Counters {
    served: u64,
    rejected: u64,
    dropped: u64,
    rejections: RejectionLog,
}

/// How often a flood of rejected requests gets a summary line.
const REJECTION_LOG_INTERVAL: Duration = Duration::from_secs(10);

/// Runs until SIGINT/SIGTERM. `on_ready` is called once the service is up.
pub fn serve(
    config: DaemonConfig,
    mut backend: Box<dyn Backend>,
    on_ready: impl FnOnce(),
) -> Result<(), DaemonError> {
    let (max_w, max_h) = config.limits.max_frame;
    let needed = shm::bytes_needed(config.max_clients, max_w as usize, max_h as usize);
    let free = shm::check(&config.shm_dir, needed).map_err(DaemonError::SharedMemory)?;
    info!(
        free_mib = free >> 20,
        needed_mib = needed >> 20,
        "shared memory ok"
    );

    let Ports {
        node,
        service,
        server,
        wake,
        reply,
        mut stream,
        frames_ready,
        max_clients,
        ..
    } = Ports::open(&config)?;

    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Ipc>()
        .ice("waitset")?;
    let _wake_guard = waitset.attach_notification(&wake).ice("waitset attach")?;
    let _tick_guard = waitset
        .attach_interval(config.housekeeping)
        .ice("waitset interval")?;
    let _frames_guard = match &frames_ready {
        Some(l) => Some(waitset.attach_notification(l).ice("waitset attach")?),
        None => None,
    };

    let watcher = stop::StopWatcher::start().map_err(DaemonError::Thread)?;
    backend.set_interrupt(watcher.stop.clone());

    info!(
        service = %config.service,
        backend = backend.name(),
        max_clients,
        stream = ?config.stream_topic,
        max_memory_mib = config.max_memory.map(|b| b >> 20),
        "serving"
    );
    on_ready();

    let started = Instant::now();
    let backend_name = backend.name().to_string();
    let mut queue: FairQueue<Queued> = FairQueue::default();
    let mut counters = Counters {
        served: 0,
        rejected: 0,
        dropped: 0,
        rejections: RejectionLog::new(REJECTION_LOG_INTERVAL, Instant::now()),
    };
    let mut scratch = Scratch::default();
    let mut last_housekeeping = Instant::now();

    // `busy`: the last turn did work, so look for more without sleeping (the zero-timeout
    // poll still notices SIGINT/SIGTERM under constant load). Within `config.spin` of the
    // last work it polls too, yielding the CPU between polls.
    let mut busy = false;
    let mut last_work = Instant::now();
    loop {
        let spinning = !busy && last_work.elapsed() < config.spin;
        if spinning {
            std::thread::yield_now();
        }
        let woke = if busy || spinning {
            waitset.wait_and_process_once_with_timeout(
                |_| CallbackProgression::Continue,
                Duration::ZERO,
            )
        } else {
            waitset.wait_and_process_once(|_| CallbackProgression::Continue)
        };
        match woke {
            Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => break,
            Ok(_) if watcher.stopping() => break,
            Ok(_) => {}
            Err(e) => return Err(e).ice("waitset wait"),
        }
        // Consume the notifications so the WaitSet does not wake again for them.
        let _ = wake.try_wait(|_| {});
        if let Some(l) = &frames_ready {
            let _ = l.try_wait(|_| {});
        }
        // Between requests, so no request is being computed when a dead client's slot is
        // freed; its queued requests go before new ones are drained into the queue.
        if last_housekeeping.elapsed() >= config.housekeeping {
            last_housekeeping = Instant::now();
            housekeeping(&node, &service, &mut queue, &mut counters);
        }
        drain(&server, &mut queue);
        busy = false;
        if let Some(q) = queue.pop() {
            busy = true;
            let key = batch_key(q.request.user_header());
            let (w, h) = (key.0 as usize, key.1 as usize);
            let max_batch = respond::frames_within_budget(
                backend.as_ref(),
                w,
                h,
                config.max_batch.max(1),
                config.max_memory,
            );
            let mut batch = vec![q];
            while batch.len() < max_batch {
                match queue.pop_if(|c| batch_key(c.request.user_header()) == key) {
                    Some(q) => batch.push(q),
                    None => break,
                }
            }
            let status = |counters: &Counters| {
                status_json(
                    &config,
                    &backend_name,
                    service.dynamic_config().number_of_clients(),
                    started,
                    counters,
                    stream.as_ref(),
                )
            };
            serve_batch(
                batch,
                &service,
                &reply,
                &config.limits,
                config.max_memory,
                backend.as_mut(),
                &mut scratch,
                &mut counters,
                status,
            );
        }
        if let Some(s) = stream.as_mut() {
            busy |= stream_once(
                s,
                &config.limits,
                config.max_memory,
                backend.as_mut(),
                &mut scratch,
                &mut counters.rejections,
            );
        }
        if busy {
            last_work = Instant::now();
        }
    }
    info!(served = counters.served, "shutting down");
    Ok(())
}

/// Frees the slots of dead clients and drops their queued requests without running them.
fn housekeeping(
    node: &Node<Ipc>,
    service: &RequestResponse,
    queue: &mut FairQueue<Queued>,
    counters: &mut Counters,
) {
    node.try_cleanup_dead_nodes();
    counters.rejections.flush_if_due(Instant::now());
    let mut gone = Vec::new();
    queue.retain_or_take(|q| client_alive(service, &q.request), &mut gone);
    if !gone.is_empty() {
        counters.dropped += gone.len() as u64;
        info!(
            gone = gone.len(),
            "dropped queued requests of clients that disconnected"
        );
        gone.into_iter().for_each(|q| retire(service, q.request));
    }
}

/// Requests with the same key can share one backend call.
fn batch_key(h: &RequestHeader) -> (u32, u32, u16, u32) {
    (
        h.width,
        h.height,
        h.kind,
        h.flags & didsee_proto::RequestFlags::WANT_SEMANTIC,
    )
}

/// Runs queued requests (one backend call for all valid frames) and answers each, unless its
/// client has gone.
#[allow(clippy::too_many_arguments)]
fn serve_batch(
    batch: Vec<Queued>,
    service: &RequestResponse,
    reply: &Notifier<Ipc>,
    limits: &Limits,
    max_memory: Option<u64>,
    backend: &mut dyn Backend,
    scratch: &mut Scratch,
    counters: &mut Counters,
    status: impl Fn(&Counters) -> Vec<u8>,
) {
    let mut live = Vec::with_capacity(batch.len());
    for q in batch {
        if client_alive(service, &q.request) {
            live.push(q);
        } else {
            counters.dropped += 1;
            debug!("client gone before its request ran: dropped");
            retire(service, q.request);
        }
    }
    let Some(first) = live.first() else {
        return;
    };
    let h0 = *first.request.user_header();
    let span = info_span!(
        "request",
        id = h0.request_id,
        w = h0.width,
        h = h0.height,
        batch = live.len()
    );
    let _enter = span.enter();
    let headers: Vec<RequestHeader> = live.iter().map(|q| *q.request.user_header()).collect();
    let mut outcomes: Vec<Option<Outcome>> = (0..live.len()).map(|_| None).collect();
    {
        let mut jobs = Vec::new();
        let mut job_of = Vec::new();
        for (i, q) in live.iter().enumerate() {
            let prepared = prepare(
                &headers[i],
                q.request.payload(),
                limits,
                scratch,
                jobs.len(),
                q.received_at.elapsed(),
                || status(counters),
            );
            match prepared {
                Prepared::Done(o) => outcomes[i] = Some(o),
                Prepared::Frame(job) => match job.memory_refusal(&*backend, max_memory) {
                    None => {
                        jobs.push(job);
                        job_of.push(i);
                    }
                    refused => outcomes[i] = refused,
                },
            }
        }
        if !jobs.is_empty() {
            for (o, i) in run_batch(&jobs, backend, scratch).into_iter().zip(job_of) {
                outcomes[i] = Some(o);
            }
        }
    }
    for (q, outcome) in live.into_iter().zip(outcomes) {
        let Some(outcome) = outcome else {
            retire(service, q.request);
            continue;
        };
        let h = *q.request.user_header();
        if !client_alive(service, &q.request) {
            counters.dropped += 1;
            debug!("client left while its request ran: answer dropped");
            retire(service, q.request);
            continue;
        }
        if outcome.header.status == 0 {
            counters.served += 1;
        } else {
            counters.rejected += 1;
            counters
                .rejections
                .record_answer(&outcome.header, Instant::now());
        }
        if let Err(e) = respond_to(&q.request, outcome, scratch) {
            warn!("could not answer request {}: {e}", h.request_id);
        }
        notify_client(reply, h.reply_listener());
        retire(service, q.request);
    }
}

fn drain(
    server: &Server<Ipc, [u8], RequestHeader, [u8], ResponseHeader>,
    queue: &mut FairQueue<Queued>,
) {
    loop {
        match server.receive() {
            Ok(Some(request)) => {
                let client = request.origin().value();
                queue.push(
                    client,
                    Queued {
                        request,
                        received_at: Instant::now(),
                    },
                );
            }
            Ok(None) => break,
            Err(e) => {
                warn!("receive failed: {e:?}");
                break;
            }
        }
    }
}

/// Whether `origin` still has a client port on the service.
fn listed(service: &RequestResponse, origin: UniqueClientId) -> bool {
    let mut found = false;
    service.dynamic_config().list_clients(|d| {
        found = d.client_id == origin;
        if found {
            CallbackProgression::Stop
        } else {
            CallbackProgression::Continue
        }
    });
    found
}

/// Whether the process that sent `request` is still there. `ActiveRequest::is_connected` alone
/// cannot tell: iceoryx2 gives a dead client's connection slot to the next new client (service
/// open cleans dead nodes), whose first request carries the same internal id, so a stale
/// request then looks connected and answering it would reach the newcomer.
fn client_alive(service: &RequestResponse, request: &Request) -> bool {
    listed(service, request.origin()) && request.is_connected()
}

/// Lets go of a request. Dropping a request whose client is gone would close the channel state
/// (and release the chunk) of whichever client now holds its slot, so such a request is leaked
/// instead: a few bytes of bookkeeping per crashed client; the chunk lives in the dead client's
/// segment, which dead-node cleanup removes.
fn retire(service: &RequestResponse, request: Request) {
    if listed(service, request.origin()) {
        drop(request);
    } else {
        debug!("request of a vanished client released without closing its slot");
        std::mem::forget(request);
    }
}

fn respond_to(request: &Request, mut outcome: Outcome, scratch: &Scratch) -> Result<(), String> {
    publish!(request, outcome, scratch)
}

/// Wakes only the listener the asking client named in its header.
fn notify_client(reply: &Notifier<Ipc>, listener: u128) {
    if listener == 0 {
        return;
    }
    reply.for_each_listener(|monofier, details| {
        if details.listener_id.value() == listener {
            let _ = monofier.notify();
            CallbackProgression::Stop
        } else {
            CallbackProgression::Continue
        }
    });
}

/// Completes the newest waiting camera frame, if any. Returns whether there was one.
fn stream_once(
    s: &mut Stream,
    limits: &Limits,
    max_memory: Option<u64>,
    backend: &mut dyn Backend,
    scratch: &mut Scratch,
    rejections: &mut RejectionLog,
) -> bool {
    let mut newest = None;
    loop {
        match s.frames.receive() {
            Ok(Some(sample)) => newest = Some(sample),
            Ok(None) => break,
            Err(e) => {
                warn!("frame receive failed: {e:?}");
                break;
            }
        }
    }
    let Some(sample) = newest else {
        return false;
    };
    let received_at = Instant::now();
    let h = *sample.user_header();
    if let Some(last) = s.last_seq {
        if h.frame_seq > last + 1 {
            s.frames_dropped += h.frame_seq - last - 1;
        }
    }
    s.last_seq = Some(h.frame_seq);
    let span = info_span!("frame", topic = %s.topic, seq = h.frame_seq);
    let _enter = span.enter();
    let mut outcome = handle(
        &h,
        sample.payload(),
        limits,
        backend,
        scratch,
        received_at.elapsed(),
        max_memory,
        Vec::new,
    );
    drop(sample);
    rejections.record_answer(&outcome.header, Instant::now());
    // A refused frame is published too (its subscribers see the status), but not completed.
    let refused = outcome.header.status != 0;
    let published = publish!(s.completed, outcome, scratch);
    match published {
        Ok(_) => {
            if refused {
                s.frames_rejected += 1;
            } else {
                s.frames_completed += 1;
            }
            let _ = s.completed_ready.notify();
        }
        Err(e) => warn!("could not publish completed frame: {e}"),
    }
    true
}

fn status_json(
    config: &DaemonConfig,
    backend: &str,
    connected_clients: usize,
    started: Instant,
    c: &Counters,
    stream: Option<&Stream>,
) -> Vec<u8> {
    let status = DaemonStatus {
        protocol_version: PROTOCOL_VERSION,
        pid: std::process::id(),
        backend: backend.to_string(),
        service: config.service.clone(),
        uptime_s: started.elapsed().as_secs_f64(),
        max_clients: config.max_clients,
        connected_clients,
        requests_served: c.served,
        requests_rejected: c.rejected,
        requests_rejected_by_status: c.rejections.totals.clone(),
        requests_dropped: c.dropped,
        stream_topic: stream.map(|s| s.topic.clone()),
        stream_frames_completed: stream.map_or(0, |s| s.frames_completed),
        stream_frames_dropped: stream.map_or(0, |s| s.frames_dropped),
        stream_frames_rejected: stream.map_or(0, |s| s.frames_rejected),
    };
    serde_json::to_vec(&status).unwrap_or_default()
}
