//! The iceoryx2 services of the protocol, opened the same way by every process.
//!
//! The daemon creates the request-response service with its limits; clients only open it (so a
//! client never creates a service nobody serves). The stream services are opened-or-created by
//! whichever side comes first, so their settings live here, once.

use crate::{RequestHeader, ResponseHeader, StreamNames};
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

/// What opening a service or node can fail with.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("service name '{name}' is not valid for iceoryx2: {detail}")]
    InvalidServiceName { name: String, detail: String },
    #[error("iceoryx2 {what}: {detail}")]
    Iceoryx2 { what: &'static str, detail: String },
    #[error(
        "stream service '{service}' exists with settings didsee cannot use ({setting}; iceoryx2: \
         {detail}): another process created it with other settings; every peer must use those \
         of docs/protocol.md (\"Streaming mode\")"
    )]
    Incompatible {
        service: String,
        setting: &'static str,
        detail: String,
    },
}

impl TransportError {
    pub fn iceoryx2(what: &'static str, e: impl core::fmt::Debug) -> Self {
        Self::Iceoryx2 {
            what,
            detail: format!("{e:?}"),
        }
    }
}

pub type Ipc = ipc::Service;
pub type RequestResponse = iceoryx2::service::port_factory::request_response::PortFactory<
    Ipc,
    [u8],
    RequestHeader,
    [u8],
    ResponseHeader,
>;
pub type EventService = iceoryx2::service::port_factory::event::PortFactory<Ipc>;
pub type FramesService =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], RequestHeader>;
pub type CompletedService =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], ResponseHeader>;

/// Most processes one stream topic connects (camera, daemon, subscribers).
pub const STREAM_MAX_NODES: usize = 32;
/// Most subscribers of the completed frames.
pub const STREAM_MAX_SUBSCRIBERS: usize = 16;

/// Removes what a killed daemon left behind (the stale resources of dead nodes that hold the
/// server of `service`), so that the next open finds no daemon instead of a ghost that never
/// answers. Returns whether anything was removed.
pub fn cleanup_dead_daemon(node: &Node<Ipc>, service: &RequestResponse) -> bool {
    let mut server_nodes = Vec::new();
    service.dynamic_config().list_servers(|d| {
        server_nodes.push(d.node_id);
        CallbackProgression::Continue
    });
    if server_nodes.is_empty() {
        return false;
    }
    let mut cleaned = false;
    let _ = Node::<Ipc>::list(node.config(), |state| {
        if let NodeState::Dead(view) = state {
            if server_nodes.contains(view.id()) {
                cleaned |= view.try_remove_stale_resources().is_ok();
            }
        }
        CallbackProgression::Continue
    });
    cleaned
}

pub fn service_name(name: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(name).map_err(|e| TransportError::InvalidServiceName {
        name: name.to_string(),
        detail: format!("{e:?}"),
    })
}

pub fn node(name: &str) -> Result<Node<Ipc>, TransportError> {
    let node_name = NodeName::new(name).map_err(|e| TransportError::iceoryx2("node name", e))?;
    NodeBuilder::new()
        .name(&node_name)
        // Signals are the host program's business (a robot controller has its own handlers).
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| TransportError::iceoryx2("node creation", e))
}

/// Opens (or creates) the two publish-subscribe services and two events of a stream topic.
///
/// Frames keep a buffer of one per subscriber with safe overflow: when the daemon is slower than
/// the camera, the camera's newest frame replaces the unread one (newest frame wins).
///
/// A peer that came first may have created a service with other settings (a camera that
/// opened `TOPIC/ready` with iceoryx2's defaults). Such a service is opened as it is, asking
/// for nothing, when the first open-or-create refuses it; if that fails too, the error names
/// the setting the first attempt was refused for.
pub fn open_stream(
    node: &Node<Ipc>,
    topic: &str,
) -> Result<(FramesService, EventService, CompletedService, EventService), TransportError> {
    let names = StreamNames::new(topic);
    let frames_name = service_name(&names.frames)?;
    let frames = node
        .service_builder(&frames_name)
        .publish_subscribe::<[u8]>()
        .user_header::<RequestHeader>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(1)
        .history_size(0)
        .max_publishers(2)
        .max_subscribers(4)
        .max_nodes(STREAM_MAX_NODES)
        .open_or_create()
        .or_else(|first| {
            node.service_builder(&frames_name)
                .publish_subscribe::<[u8]>()
                .user_header::<RequestHeader>()
                .open()
                .map_err(|_| incompatible(&names.frames, &first))
        })?;
    let frames_ready = event(node, &names.frames_ready)?;
    let completed_name = service_name(&names.completed)?;
    let completed = node
        .service_builder(&completed_name)
        .publish_subscribe::<[u8]>()
        .user_header::<ResponseHeader>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        .max_publishers(1)
        .max_subscribers(STREAM_MAX_SUBSCRIBERS)
        .max_nodes(STREAM_MAX_NODES)
        .open_or_create()
        .or_else(|first| {
            node.service_builder(&completed_name)
                .publish_subscribe::<[u8]>()
                .user_header::<ResponseHeader>()
                .open()
                .map_err(|_| incompatible(&names.completed, &first))
        })?;
    let completed_ready = event(node, &names.completed_ready)?;
    Ok((frames, frames_ready, completed, completed_ready))
}

/// A stream service another process created with settings this one cannot use, named by the
/// setting iceoryx2 refused (`DoesNotSupportRequestedAmountOfNotifiers`, ...).
fn incompatible(service: &str, refusal: &impl core::fmt::Debug) -> TransportError {
    let detail = format!("{refusal:?}");
    let setting = [
        ("Notifiers", "max_notifiers"),
        ("Listeners", "max_listeners"),
        ("Publishers", "max_publishers"),
        ("Subscribers", "max_subscribers"),
        ("Nodes", "max_nodes"),
        ("BufferSize", "subscriber_max_buffer_size"),
        ("Borrowed", "subscriber_max_borrowed_samples"),
        ("History", "history_size"),
        ("Overflow", "enable_safe_overflow"),
        ("Type", "payload or header type"),
        ("MessagingPattern", "messaging pattern"),
    ]
    .iter()
    .find(|(k, _)| detail.contains(k))
    .map_or("a setting", |(_, s)| s);
    TransportError::Incompatible {
        service: service.to_string(),
        setting,
        detail,
    }
}

/// The services of a stream topic with the node that opened them, kept alive by a client-side
/// stream port (field order is drop order: services before their node).
pub struct StreamServices {
    pub frames: FramesService,
    pub frames_ready: EventService,
    pub completed: CompletedService,
    pub completed_ready: EventService,
    _node: Node<Ipc>,
}

impl StreamServices {
    pub fn open(node_name: &str, topic: &str) -> Result<Self, TransportError> {
        let node = node(node_name)?;
        let (frames, frames_ready, completed, completed_ready) = open_stream(&node, topic)?;
        Ok(Self {
            frames,
            frames_ready,
            completed,
            completed_ready,
            _node: node,
        })
    }
}

fn event(node: &Node<Ipc>, name: &str) -> Result<EventService, TransportError> {
    let service = service_name(name)?;
    node.service_builder(&service)
        .event()
        .max_notifiers(STREAM_MAX_NODES)
        .max_listeners(STREAM_MAX_NODES)
        .max_nodes(STREAM_MAX_NODES)
        .open_or_create()
        .or_else(|first| {
            node.service_builder(&service)
                .event()
                .open()
                .map_err(|_| incompatible(name, &first))
        })
}
