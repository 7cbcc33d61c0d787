//! Request-response client: connect, loan, send, wait, reconnect.

use std::time::{Duration, Instant};

use didsee_proto::{
    DepthEncoding, RequestHeader, RequestKind, RequestLayout, ResponseHeader, ResponseView,
    ServiceNames, Status,
};
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client as RrClient;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::request_mut::RequestMut;
use iceoryx2::response::Response;
use tracing::debug;

use crate::frame::{Completed, Frame};
use crate::ClientError;
use didsee_proto::transport::{
    cleanup_dead_daemon, node, service_name, EventService, Ipc, RequestResponse,
};
use didsee_proto::DaemonStatus;

type Port = RrClient<Ipc, [u8], RequestHeader, [u8], ResponseHeader>;
type Request = RequestMut<Ipc, [u8], RequestHeader, [u8], ResponseHeader>;
type PendingRr = PendingResponse<Ipc, [u8], RequestHeader, [u8], ResponseHeader>;
type ResponseSample = Response<Ipc, [u8], ResponseHeader>;

/// Settings of a client.
#[derive(Debug, Clone)]
pub struct ClientOptions {
    /// How long `wait` waits for an answer. The model backend on CPU is slow: give it room.
    pub timeout: Duration,
    /// Size of the first shared-memory request segment; it grows (power of two) when a larger
    /// frame is loaned, so this only saves the first reallocation.
    pub initial_request_bytes: usize,
    /// How long `wait` polls for the answer (yielding the CPU between polls) before it sleeps
    /// on the daemon's reply event: an answer that comes within this window costs no wake-up.
    /// Zero: sleep at once.
    pub spin: Duration,
}

impl Default for ClientOptions {
    fn default() -> Self {
        Self {
            timeout: Duration::from_secs(60),
            initial_request_bytes: RequestLayout::new(640, 480, DepthEncoding::F32Metres).total_len,
            spin: Duration::from_micros(500),
        }
    }
}

struct Connection {
    // Field order is drop order: ports before the services and the node that own them.
    port: Port,
    wake: Notifier<Ipc>,
    reply: Listener<Ipc>,
    _service: RequestResponse,
    _wake_service: EventService,
    _reply_service: EventService,
    node: Node<Ipc>,
}

/// A connection to one daemon. Not `Send` (iceoryx2 ports are bound to their thread): create
/// one client per thread.
pub struct Client {
    service: String,
    options: ClientOptions,
    conn: Option<Connection>,
    next_request_id: u64,
}

impl Client {
    /// Connects with default options; `DaemonUnavailable` when no daemon serves `service`.
    pub fn connect(service: &str) -> Result<Self, ClientError> {
        Self::connect_with(service, ClientOptions::default())
    }

    pub fn connect_with(service: &str, options: ClientOptions) -> Result<Self, ClientError> {
        let mut client = Self {
            service: service.to_string(),
            options,
            conn: None,
            next_request_id: first_request_id(),
        };
        client.connection()?;
        Ok(client)
    }

    pub fn service(&self) -> &str {
        &self.service
    }

    pub fn options(&self) -> &ClientOptions {
        &self.options
    }

    fn unavailable(&self, reason: impl Into<String>) -> ClientError {
        ClientError::DaemonUnavailable {
            service: self.service.clone(),
            reason: reason.into(),
        }
    }

    fn open(&self) -> Result<Connection, ClientError> {
        let names = ServiceNames::new(&self.service);
        let node = node("didsee-client")?;
        let open_service = || {
            node.service_builder(&service_name(&names.request_response)?)
                .request_response::<[u8], [u8]>()
                .request_user_header::<RequestHeader>()
                .response_user_header::<ResponseHeader>()
                .open()
                .map_err(|e| self.unavailable(format!("cannot open the service ({e:?})")))
        };
        let mut service = open_service()?;
        // A killed daemon still looks registered until someone removes its resources.
        if cleanup_dead_daemon(&node, &service) {
            drop(service);
            service = open_service()?;
        }
        if service.dynamic_config().number_of_servers() == 0 {
            return Err(self.unavailable("the service exists but no daemon is attached"));
        }
        let open_event = |name: &str| {
            node.service_builder(&service_name(name)?)
                .event()
                .open()
                .map_err(|e| self.unavailable(format!("cannot open event '{name}' ({e:?})")))
        };
        let wake_service = open_event(&names.server_wake)?;
        let reply_service = open_event(&names.client_wake)?;
        let port = service
            .client_builder()
            .initial_max_slice_len(self.options.initial_request_bytes)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| ClientError::TooManyClients {
                service: self.service.clone(),
                detail: format!("{e:?}"),
            })?;
        // The listener exists before the first request, so the daemon's wake-up cannot be lost.
        let reply = reply_service
            .listener_builder()
            .create()
            .map_err(|e| ClientError::transport("reply listener", e))?;
        let wake = wake_service
            .notifier_builder()
            .create()
            .map_err(|e| ClientError::transport("wake notifier", e))?;
        Ok(Connection {
            port,
            wake,
            reply,
            _service: service,
            _wake_service: wake_service,
            _reply_service: reply_service,
            node,
        })
    }

    fn connection(&mut self) -> Result<&Connection, ClientError> {
        if self.conn.is_none() {
            self.conn = Some(self.open()?);
        }
        self.conn
            .as_ref()
            .ok_or_else(|| ClientError::Protocol("connection vanished".into()))
    }

    /// Forgets the connection after a failure: cleans up dead nodes (a killed daemon's
    /// resources) so that the next call connects afresh.
    fn drop_connection(&mut self) {
        if let Some(conn) = self.conn.take() {
            cleanup_dead_daemon(&conn.node, &conn._service);
        }
    }

    fn request_id(&mut self) -> u64 {
        let id = self.next_request_id;
        self.next_request_id += 1;
        id
    }

    /// Loans a request for a `width` x `height` frame with depth in `depth_encoding`, zeroed.
    /// Write the frame in place, adjust the header, then `send`.
    pub fn loan(
        &mut self,
        width: u32,
        height: u32,
        depth_encoding: DepthEncoding,
    ) -> Result<FrameLoan<'_>, ClientError> {
        let layout = RequestLayout::new(width as usize, height as usize, depth_encoding);
        let mut raw = self.loan_raw(layout.total_len)?;
        *raw.header_mut() = RequestHeader {
            request_id: raw.header().request_id,
            reply_listener_lo: raw.header().reply_listener_lo,
            reply_listener_hi: raw.header().reply_listener_hi,
            width,
            height,
            depth_encoding: depth_encoding as u32,
            ..Default::default()
        };
        Ok(FrameLoan { raw, layout })
    }

    /// Loans `len` zeroed payload bytes with a default header carrying a fresh request id and
    /// this client's reply listener. Nothing is checked: the daemon validates what arrives.
    pub fn loan_raw(&mut self, len: usize) -> Result<RawLoan<'_>, ClientError> {
        let request_id = self.request_id();
        let conn = self.connection()?;
        let listener_id = conn.reply.id().value();
        let mut request = conn
            .port
            .loan_slice(len)
            .map_err(|e| ClientError::transport("loan", e))?;
        let h = request.user_header_mut();
        *h = RequestHeader {
            request_id,
            ..Default::default()
        };
        h.set_reply_listener(listener_id);
        Ok(RawLoan {
            client: self,
            request,
        })
    }

    /// Copies `frame` into shared memory, sends it and waits for the answer, copied out.
    pub fn complete(&mut self, frame: &Frame<'_>) -> Result<Completed, ClientError> {
        let answer = self.send_frame(frame)?.wait()?;
        answer.to_completed()
    }

    /// Copies `frame` into a loaned request (no zero-fill first) and sends it.
    pub fn send_frame(&mut self, frame: &Frame<'_>) -> Result<Pending<'_>, ClientError> {
        frame.check()?;
        let layout = frame.layout();
        let request_id = self.request_id();
        let conn = self.connection()?;
        let mut header = frame.header();
        header.request_id = request_id;
        header.set_reply_listener(conn.reply.id().value());
        let mut request = conn
            .port
            .loan_slice_uninit(layout.total_len)
            .map_err(|e| ClientError::transport("loan", e))?;
        *request.user_header_mut() = header;
        frame.write_payload(request.payload_mut());
        // SAFETY: `write_payload` initialises every byte of the payload, padding included.
        let request = unsafe { request.assume_init() };
        RawLoan {
            client: self,
            request,
        }
        .send()
    }

    /// Asks the daemon for its state.
    pub fn status(&mut self) -> Result<DaemonStatus, ClientError> {
        let mut raw = self.loan_raw(0)?;
        raw.header_mut().kind = RequestKind::Status as u16;
        let answer = raw.send()?.wait()?;
        let h = answer.header();
        if h.status != Status::Ok as u32 {
            return Err(rejected(h));
        }
        serde_json::from_slice(answer.payload())
            .map_err(|e| ClientError::Protocol(format!("status JSON: {e}")))
    }
}

/// A random starting id. iceoryx2 reuses a dead client's port slot for a new client, and a
/// response the daemon was still computing for the dead one can then arrive at the new one;
/// ids unique across processes let `wait` recognise and discard it.
fn first_request_id() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u32(std::process::id());
    // Keep clear of 0 and leave room to count up.
    (h.finish() >> 1) | 1
}

fn rejected(h: &ResponseHeader) -> ClientError {
    ClientError::Rejected {
        status: Status::from_wire(h.status).unwrap_or(Status::BackendError),
        message: h.error_message(),
    }
}

/// A loaned request with untyped payload bytes.
pub struct RawLoan<'c> {
    client: &'c mut Client,
    request: Request,
}

impl<'c> RawLoan<'c> {
    pub fn header(&self) -> &RequestHeader {
        self.request.user_header()
    }
    pub fn header_mut(&mut self) -> &mut RequestHeader {
        self.request.user_header_mut()
    }
    pub fn payload_mut(&mut self) -> &mut [u8] {
        self.request.payload_mut()
    }

    /// Sends the request and wakes the daemon.
    pub fn send(self) -> Result<Pending<'c>, ClientError> {
        let request_id = self.request.user_header().request_id;
        let client = self.client;
        let pending = match self.request.send() {
            Ok(p) => p,
            Err(e) => {
                client.drop_connection();
                return Err(client.unavailable(format!("send failed ({e:?})")));
            }
        };
        if pending.number_of_server_connections() == 0 {
            client.drop_connection();
            return Err(client.unavailable("no daemon received the request"));
        }
        let wake_failed = match client.conn.as_ref() {
            Some(conn) => conn.wake.notify().is_err(),
            None => true,
        };
        if wake_failed {
            client.drop_connection();
            return Err(client.unavailable("cannot wake the daemon"));
        }
        Ok(Pending {
            client,
            pending,
            request_id,
            sent_at: Instant::now(),
        })
    }
}

/// A frame-shaped loan: typed views of the colour and depth sections.
pub struct FrameLoan<'c> {
    raw: RawLoan<'c>,
    layout: RequestLayout,
}

impl<'c> FrameLoan<'c> {
    pub fn header_mut(&mut self) -> &mut RequestHeader {
        self.raw.header_mut()
    }
    pub fn layout(&self) -> &RequestLayout {
        &self.layout
    }
    /// H*W*3 colour bytes (RGB unless the header says BGR).
    pub fn color_mut(&mut self) -> &mut [u8] {
        let l = self.layout;
        &mut self.raw.payload_mut()[l.color_offset..l.color_offset + l.color_len]
    }
    fn depth_bytes(&mut self) -> &mut [u8] {
        let l = self.layout;
        &mut self.raw.payload_mut()[l.depth_offset..l.depth_offset + l.depth_len]
    }
    /// u16 depth units; `None` if the loan is for f32 depth or the segment is misaligned.
    pub fn depth_u16_mut(&mut self) -> Option<&mut [u16]> {
        if self.layout.depth_encoding != DepthEncoding::U16Scaled {
            return None;
        }
        bytemuck::try_cast_slice_mut(self.depth_bytes()).ok()
    }
    /// f32 metres; `None` if the loan is for u16 depth or the segment is misaligned.
    pub fn depth_f32_mut(&mut self) -> Option<&mut [f32]> {
        if self.layout.depth_encoding != DepthEncoding::F32Metres {
            return None;
        }
        bytemuck::try_cast_slice_mut(self.depth_bytes()).ok()
    }
    pub fn send(self) -> Result<Pending<'c>, ClientError> {
        self.raw.send()
    }
}

/// A sent request whose answer has not been read.
pub struct Pending<'c> {
    client: &'c mut Client,
    pending: PendingRr,
    request_id: u64,
    sent_at: Instant,
}

impl Pending<'_> {
    pub fn request_id(&self) -> u64 {
        self.request_id
    }

    /// Waits up to the client's timeout for the answer.
    pub fn wait(self) -> Result<Answer, ClientError> {
        let timeout = self.client.options.timeout;
        self.wait_for(timeout)
    }

    pub fn wait_for(self, timeout: Duration) -> Result<Answer, ClientError> {
        let deadline = self.sent_at + timeout;
        let spin_until = (Instant::now() + self.client.options.spin).min(deadline);
        while Instant::now() < spin_until {
            if let Some(answer) = self.try_receive()? {
                return Ok(answer);
            }
            std::thread::yield_now();
        }
        loop {
            if let Some(answer) = self.try_receive()? {
                return Ok(answer);
            }
            if !self.pending.is_connected() {
                // The daemon sends before it drops the request: look once more, then give up.
                if let Some(answer) = self.try_receive()? {
                    return Ok(answer);
                }
                self.client.drop_connection();
                return Err(self
                    .client
                    .unavailable("the daemon dropped the request without answering (it stopped)"));
            }
            let now = Instant::now();
            if now >= deadline {
                let service = self.client.service.clone();
                // A daemon that was killed looks connected until dead-node cleanup runs.
                self.client.drop_connection();
                return Err(ClientError::Timeout { service, timeout });
            }
            let Some(conn) = self.client.conn.as_ref() else {
                return Err(self.client.unavailable("connection lost"));
            };
            // Bounded slices so a dead daemon is noticed even if no wake-up ever comes.
            let slice = (deadline - now).min(Duration::from_millis(200));
            if let Err(e) = conn.reply.timed_wait(|_| {}, slice) {
                return Err(ClientError::transport("reply wait", e));
            }
        }
    }

    fn try_receive(&self) -> Result<Option<Answer>, ClientError> {
        loop {
            match self.pending.receive() {
                Ok(Some(response)) if response.user_header().request_id != self.request_id => {
                    debug!(
                        got = response.user_header().request_id,
                        want = self.request_id,
                        "discarded an answer meant for another request"
                    );
                }
                Ok(Some(response)) => {
                    return Ok(Some(Answer {
                        response,
                        round_trip: self.sent_at.elapsed(),
                    }))
                }
                Ok(None) => return Ok(None),
                Err(e) => return Err(ClientError::transport("receive", e)),
            }
        }
    }
}

/// An answer in shared memory, read in place; the daemon's segment is released on drop.
///
/// A view borrows the answer, so it cannot be read after the answer is dropped (and its
/// memory handed back for the next answer):
///
/// ```compile_fail
/// fn first_depth(answer: didsee_client::Answer) -> f32 {
///     let view = answer.view().unwrap();
///     drop(answer); // error[E0505]: cannot move out of `answer` because it is borrowed
///     view.depth_m[0]
/// }
/// ```
pub struct Answer {
    response: ResponseSample,
    round_trip: Duration,
}

impl Answer {
    pub fn header(&self) -> &ResponseHeader {
        self.response.user_header()
    }
    pub fn payload(&self) -> &[u8] {
        self.response.payload()
    }
    pub fn round_trip(&self) -> Duration {
        self.round_trip
    }

    /// The sections viewed in place; `Rejected` for an error status.
    pub fn view(&self) -> Result<ResponseView<'_>, ClientError> {
        let h = self.header();
        if h.status != Status::Ok as u32 {
            return Err(rejected(h));
        }
        ResponseView::new(h, self.payload()).map_err(|e| ClientError::Protocol(e.message))
    }

    /// Copies the answer out of shared memory.
    pub fn to_completed(&self) -> Result<Completed, ClientError> {
        let view = self.view()?;
        Ok(Completed::from_view(self.header(), &view, self.round_trip))
    }
}
