//! The didsee wire contract.
//!
//! Everything a process needs to talk to the didsee daemon over iceoryx2: the service names and
//! the iceoryx2 services themselves ([`transport`]), the `#[repr(C)]` request and response
//! headers, the byte layout of both payloads, the validation of a request header against its
//! payload, the status document, and the intrinsics whose back-projection the response's point
//! cloud follows. `docs/protocol.md` describes the same
//! contract for clients written in other languages; the tests in this crate pin the numbers
//! that document states (sizes and offsets).
//!
//! This crate knows nothing about models or the daemon: it is the contract and nothing else.

mod header;
mod intrinsics;
mod layout;
mod names;
mod range;
mod status;
pub mod transport;
mod validate;
mod view;

pub use header::{
    fixed_str, ColorEncoding, DepthEncoding, RequestFlags, RequestHeader, RequestKind,
    ResponseHeader, ResponseSections, ResponseWarnings, StageTimingsUs, Status, ERROR_MESSAGE_LEN,
    MAGIC, PROTOCOL_VERSION,
};
pub use intrinsics::Intrinsics;
pub use layout::{align_up, RequestLayout, ResponseLayout, SECTION_ALIGN};
pub use names::{ServiceNames, StreamNames, DEFAULT_SERVICE};
pub use range::{DepthRange, DepthRangePreset};
pub use status::DaemonStatus;
pub use validate::{validate_request, Limits, ProtocolError, ValidRequest};
pub use view::{DepthView, RequestView, ResponseView};
