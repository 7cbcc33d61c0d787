//! Every iceoryx2 port the daemon owns, built in one place: the node, the request-response
//! server, the two wake-up events and, in streaming mode, the stream's ports.

use didsee_proto::transport::{
    open_stream, service_name, CompletedService, EventService, FramesService, Ipc, RequestResponse,
};
use didsee_proto::{RequestHeader, ResponseHeader, ResponseLayout, ServiceNames};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use super::{DaemonConfig, DaemonError, IceResult};

/// Streaming mode ports.
pub(super) struct Stream {
    pub topic: String,
    pub frames: Subscriber<Ipc, [u8], RequestHeader>,
    pub completed: Publisher<Ipc, [u8], ResponseHeader>,
    pub completed_ready: Notifier<Ipc>,
    pub last_seq: Option<u64>,
    pub frames_completed: u64,
    pub frames_dropped: u64,
    /// Frames answered with an error status (invalid, over the memory budget).
    pub frames_rejected: u64,
}

type StreamFactories = (FramesService, EventService, CompletedService, EventService);

/// Response slots the server preallocates: two active requests per client, each answered
/// once, plus slack for the response being written.
pub(super) fn responses_in_flight(max_clients: usize) -> usize {
    2 * max_clients + 2
}

pub(super) struct Ports {
    pub node: Node<Ipc>,
    pub service: RequestResponse,
    pub server: Server<Ipc, [u8], RequestHeader, [u8], ResponseHeader>,
    /// Clients notify it after sending.
    pub wake: Listener<Ipc>,
    /// Wakes the asking client's listener.
    pub reply: Notifier<Ipc>,
    pub stream: Option<Stream>,
    pub frames_ready: Option<Listener<Ipc>>,
    pub max_clients: usize,
    /// The services stay open as long as their ports.
    _events: (EventService, EventService),
    _stream_services: Option<(String, StreamFactories)>,
}

impl Ports {
    pub fn open(config: &DaemonConfig) -> Result<Self, DaemonError> {
        let node_name = NodeName::new("didsee-daemon").ice("node name")?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<Ipc>()
            .ice("node")?;
        // A daemon that crashed leaves its server registered: clean before claiming the name.
        node.try_cleanup_dead_nodes();

        let names = ServiceNames::new(&config.service);
        let max_clients = config.max_clients.max(1);
        // Sized once for the largest frame and never grown: a segment that grew with one
        // big request would be mapped by every client connecting later.
        let (max_w, max_h) = config.limits.max_frame;
        let largest_response = ResponseLayout::largest(max_w as usize, max_h as usize).total_len;
        let largest_stream_start =
            largest_response.min(ResponseLayout::largest(640, 480).total_len);
        let service = node
            .service_builder(&service_name(&names.request_response)?)
            .request_response::<[u8], [u8]>()
            .request_user_header::<RequestHeader>()
            .response_user_header::<ResponseHeader>()
            .max_servers(1)
            .max_clients(max_clients)
            .max_nodes(max_clients + 4)
            .max_active_requests_per_client(2)
            .max_loaned_requests(2)
            .max_response_buffer_size(1)
            .max_borrowed_responses_per_pending_response(1)
            .open_or_create()
            .map_err(|e| match format!("{e:?}") {
                d if d.contains("Incompatible") || d.contains("DoesNotSupport") => {
                    DaemonError::AlreadyRunning {
                        service: config.service.clone(),
                        detail: d,
                    }
                }
                d => DaemonError::Iceoryx {
                    what: "request-response service",
                    detail: d,
                },
            })?;
        let server: Server<Ipc, [u8], RequestHeader, [u8], ResponseHeader> = service
            .server_builder()
            .initial_max_slice_len(largest_response)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_responses_per_request(1)
            // iceoryx2's worst case is 2 x active x (buffer + borrowed + loaned) responses per
            // client (96 for 8 clients); this daemon sends one response per request, one at a
            // time, and a client holds at most one per active request. Each slot is the
            // largest frame's response, and every client maps them all.
            .override_response_preallocation(move |_| responses_in_flight(max_clients))
            .create()
            .map_err(|e| match format!("{e:?}") {
                d if d.contains("ExceedsMaxSupportedServers") => DaemonError::AlreadyRunning {
                    service: config.service.clone(),
                    detail: d,
                },
                d => DaemonError::Iceoryx {
                    what: "server port",
                    detail: d,
                },
            })?;
        let event = |name: &str, notifiers: usize, listeners: usize| {
            node.service_builder(&service_name(name)?)
                .event()
                .max_notifiers(notifiers)
                .max_listeners(listeners)
                .max_nodes(max_clients + 4)
                .open_or_create()
                .ice("event service")
        };
        let wake_service = event(&names.server_wake, max_clients + 2, 2)?;
        let reply_service = event(&names.client_wake, 2, max_clients + 2)?;
        let wake = wake_service
            .listener_builder()
            .create()
            .ice("wake listener")?;
        let reply = reply_service
            .notifier_builder()
            .create()
            .ice("reply notifier")?;

        let stream_services = match &config.stream_topic {
            Some(topic) => Some((topic.clone(), open_stream(&node, topic)?)),
            None => None,
        };
        let mut stream = None;
        let mut frames_ready: Option<Listener<Ipc>> = None;
        if let Some((topic, (frames, ready, completed, completed_ready))) = &stream_services {
            stream = Some(Stream {
                topic: topic.clone(),
                frames: frames
                    .subscriber_builder()
                    .buffer_size(1)
                    .create()
                    .ice("frame subscriber")?,
                completed: completed
                    .publisher_builder()
                    // Grows with the frames, at most to the largest one (larger are refused):
                    // every subscriber holds up to 4 samples, too many to preallocate at the
                    // largest size.
                    .initial_max_slice_len(largest_stream_start)
                    .allocation_strategy(AllocationStrategy::PowerOfTwo)
                    .max_loaned_samples(1)
                    .create()
                    .ice("completed publisher")?,
                completed_ready: completed_ready
                    .notifier_builder()
                    .create()
                    .ice("completed notifier")?,
                last_seq: None,
                frames_completed: 0,
                frames_dropped: 0,
                frames_rejected: 0,
            });
            frames_ready = Some(ready.listener_builder().create().ice("frame listener")?);
        }
        Ok(Self {
            node,
            service,
            server,
            wake,
            reply,
            stream,
            frames_ready,
            max_clients,
            _events: (wake_service, reply_service),
            _stream_services: stream_services,
        })
    }
}
