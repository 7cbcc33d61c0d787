use std::time::Duration;

use didsee_proto::transport::TransportError;
use didsee_proto::Status;

/// Everything a client call can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// No daemon serves this name, or the one that did has gone.
    #[error("no didsee daemon is serving '{service}': {reason} (start one with `didsee serve --service {service}`)")]
    DaemonUnavailable { service: String, reason: String },
    /// The daemon did not answer in time.
    #[error("the daemon on '{service}' did not answer within {timeout:?}")]
    Timeout { service: String, timeout: Duration },
    /// The daemon rejected the request (bad input) or its backend failed.
    #[error("request rejected ({status:?}): {message}")]
    Rejected { status: Status, message: String },
    /// The frame is inconsistent; nothing was sent.
    #[error("invalid frame: {0}")]
    InvalidFrame(String),
    /// The daemon has as many clients as it allows.
    #[error("the daemon on '{service}' has reached its client limit: {detail}")]
    TooManyClients { service: String, detail: String },
    /// Anything else iceoryx2 reported.
    #[error("iceoryx2 {what}: {detail}")]
    Transport { what: &'static str, detail: String },
    /// The answer did not follow the protocol.
    #[error("malformed answer: {0}")]
    Protocol(String),
}

impl ClientError {
    pub(crate) fn transport(what: &'static str, e: impl core::fmt::Debug) -> Self {
        Self::Transport {
            what,
            detail: format!("{e:?}"),
        }
    }
}

impl From<TransportError> for ClientError {
    fn from(e: TransportError) -> Self {
        match e {
            TransportError::InvalidServiceName { .. } => Self::InvalidFrame(e.to_string()),
            TransportError::Iceoryx2 { what, detail } => Self::Transport { what, detail },
            TransportError::Incompatible { .. } => Self::Transport {
                what: "stream service",
                detail: e.to_string(),
            },
        }
    }
}
