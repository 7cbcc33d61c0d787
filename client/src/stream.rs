//! Streaming mode: a camera publishes frames, the daemon completes the newest one, any number
//! of subscribers read the completed frames.

use std::time::{Duration, Instant};

use didsee_proto::{RequestHeader, ResponseHeader, ResponseView, Status};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::ReceiveError;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use crate::frame::{Completed, Frame};
use crate::ClientError;
use didsee_proto::transport::{Ipc, StreamServices};

/// Publishes camera frames on a topic the daemon (`didsee serve --stream TOPIC`) completes.
pub struct FramePublisher {
    publisher: Publisher<Ipc, [u8], RequestHeader>,
    ready: Notifier<Ipc>,
    _services: StreamServices,
    next_seq: u64,
}

impl FramePublisher {
    pub fn new(topic: &str) -> Result<Self, ClientError> {
        let services = StreamServices::open("didsee-camera", topic)?;
        let publisher = services
            .frames
            .publisher_builder()
            .initial_max_slice_len(1)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            .create()
            .map_err(|e| ClientError::transport("frame publisher", e))?;
        let ready = services
            .frames_ready
            .notifier_builder()
            .create()
            .map_err(|e| ClientError::transport("frame notifier", e))?;
        Ok(Self {
            publisher,
            ready,
            _services: services,
            next_seq: 1,
        })
    }

    /// Publishes one frame; its `frame_seq` is taken from the frame when non-zero, else counted.
    /// Returns the sequence number used.
    pub fn publish(&mut self, frame: &Frame<'_>) -> Result<u64, ClientError> {
        frame.check()?;
        let seq = if frame.frame_seq != 0 {
            frame.frame_seq
        } else {
            self.next_seq
        };
        self.next_seq = seq + 1;
        let mut header = frame.header();
        header.frame_seq = seq;
        let layout = frame.layout();
        let mut sample = self
            .publisher
            .loan_slice_uninit(layout.total_len)
            .map_err(|e| ClientError::transport("frame loan", e))?;
        *sample.user_header_mut() = header;
        frame.write_payload(sample.payload_mut());
        // SAFETY: `write_payload` initialises every payload byte, padding included.
        let sample = unsafe { sample.assume_init() };
        sample
            .send()
            .map_err(|e| ClientError::transport("frame send", e))?;
        self.ready
            .notify()
            .map_err(|e| ClientError::transport("frame notify", e))?;
        Ok(seq)
    }
}

/// Receives the daemon's completed frames of a topic.
pub struct CompletedSubscriber {
    subscriber: Subscriber<Ipc, [u8], ResponseHeader>,
    ready: Listener<Ipc>,
    _services: StreamServices,
}

/// A completed frame in shared memory, read in place.
pub struct CompletedFrame {
    sample: Sample<Ipc, [u8], ResponseHeader>,
}

impl CompletedFrame {
    pub fn header(&self) -> &ResponseHeader {
        self.sample.user_header()
    }
    pub fn view(&self) -> Result<ResponseView<'_>, ClientError> {
        let h = self.header();
        if h.status != Status::Ok as u32 {
            return Err(ClientError::Rejected {
                status: Status::from_wire(h.status).unwrap_or(Status::BackendError),
                message: h.error_message(),
            });
        }
        ResponseView::new(h, self.sample.payload()).map_err(|e| ClientError::Protocol(e.message))
    }
    pub fn to_completed(&self) -> Result<Completed, ClientError> {
        let v = self.view()?;
        Ok(Completed::from_view(self.header(), &v, Duration::ZERO))
    }
}

impl CompletedSubscriber {
    pub fn new(topic: &str) -> Result<Self, ClientError> {
        let services = StreamServices::open("didsee-subscriber", topic)?;
        let subscriber = services
            .completed
            .subscriber_builder()
            .create()
            .map_err(|e| ClientError::transport("completed subscriber", e))?;
        let ready = services
            .completed_ready
            .listener_builder()
            .create()
            .map_err(|e| ClientError::transport("completed listener", e))?;
        Ok(Self {
            subscriber,
            ready,
            _services: services,
        })
    }

    /// The newest completed frame that arrived, waiting up to `timeout` for one; older unread
    /// frames are skipped.
    pub fn next_newest(&self, timeout: Duration) -> Result<Option<CompletedFrame>, ClientError> {
        let deadline = Instant::now() + timeout;
        loop {
            let mut newest: Option<Sample<Ipc, [u8], ResponseHeader>> = None;
            loop {
                match self.subscriber.receive() {
                    Ok(Some(sample)) => newest = Some(sample),
                    Ok(None) => break,
                    // The older frame this loop still holds is the borrow in the way: drop it
                    // and take the newer one, rather than failing a caller that holds fewer
                    // frames than the stream lends.
                    Err(ReceiveError::ExceedsMaxBorrows) if newest.is_some() => newest = None,
                    Err(e) => return Err(ClientError::transport("completed receive", e)),
                }
            }
            if let Some(sample) = newest {
                return Ok(Some(CompletedFrame { sample }));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            self.ready
                .timed_wait(|_| {}, deadline - now)
                .map_err(|e| ClientError::transport("completed wait", e))?;
        }
    }
}
