//! iceoryx2 service names derived from the one name a user configures.

/// The service name `didsee serve` and clients use unless told otherwise.
pub const DEFAULT_SERVICE: &str = "didsee/depth";

/// Names for the request-response service `base` and its two wake-up events.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// Request-response: `[u8]` payloads with `RequestHeader` / `ResponseHeader`.
    pub request_response: String,
    /// Event: a client notifies it after sending, so the daemon sleeps between requests.
    pub server_wake: String,
    /// Event: the daemon notifies the asking client's listener (id in the request header).
    pub client_wake: String,
}

impl ServiceNames {
    pub fn new(base: &str) -> Self {
        Self {
            request_response: base.to_string(),
            server_wake: format!("{base}/wake"),
            client_wake: format!("{base}/reply"),
        }
    }
}

/// Names for streaming mode on camera topic `topic`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamNames {
    /// Publish-subscribe of frames: `[u8]` request payload with `RequestHeader`.
    pub frames: String,
    /// Event the camera notifies after each frame.
    pub frames_ready: String,
    /// Publish-subscribe of completed frames: response payload with `ResponseHeader`.
    pub completed: String,
    /// Event the daemon notifies after each completed frame.
    pub completed_ready: String,
}

impl StreamNames {
    pub fn new(topic: &str) -> Self {
        Self {
            frames: topic.to_string(),
            frames_ready: format!("{topic}/ready"),
            completed: format!("{topic}/completed"),
            completed_ready: format!("{topic}/completed/ready"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_protocol_md() {
        let n = ServiceNames::new(DEFAULT_SERVICE);
        assert_eq!(n.server_wake, "didsee/depth/wake");
        assert_eq!(n.client_wake, "didsee/depth/reply");
        let s = StreamNames::new("cam0");
        assert_eq!(s.completed, "cam0/completed");
        assert_eq!(s.completed_ready, "cam0/completed/ready");
    }
}
