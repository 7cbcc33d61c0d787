//! SIGTERM / SIGINT while the backend is busy. The daemon's node lets iceoryx2 handle both
//! signals: its handler records them and the WaitSet reports them, but only once the main
//! thread comes back from the backend, which for a large model and frame takes minutes. A
//! watcher thread raises the backend's interrupt flag as soon as the signal arrives, so the
//! running call ends within one model block and the daemon shuts down as usual.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use iceoryx2_bb_posix::signal::SignalHandler;

/// How often the watcher looks at the signal flag.
const POLL: Duration = Duration::from_millis(20);

pub struct StopWatcher {
    /// Raised on SIGTERM / SIGINT; the backend checks it.
    pub stop: Arc<AtomicBool>,
    done: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl StopWatcher {
    pub fn start() -> std::io::Result<Self> {
        // iceoryx2 installs its signal handlers on first use, not when the node is created:
        // without this call a SIGTERM right after the ready line would find the default
        // action and kill the process before the watcher thread first looks.
        let early = SignalHandler::termination_requested();
        let stop = Arc::new(AtomicBool::new(early));
        let done = Arc::new(AtomicBool::new(false));
        let (s, d) = (stop.clone(), done.clone());
        let thread = std::thread::Builder::new()
            .name("didsee-stop".into())
            .spawn(move || {
                while !d.load(Ordering::Relaxed) {
                    // Reading the flag clears it (iceoryx2 swaps it out)...
                    if s.load(Ordering::Relaxed) || SignalHandler::termination_requested() {
                        s.store(true, Ordering::Relaxed);
                        // ...so raise the signal again for the WaitSet, which then ends the
                        // main loop as for any other termination request.
                        let _ = nix::sys::signal::raise(nix::sys::signal::Signal::SIGTERM);
                        return;
                    }
                    std::thread::sleep(POLL);
                }
            })?;
        Ok(Self {
            stop,
            done,
            thread: Some(thread),
        })
    }

    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

impl Drop for StopWatcher {
    fn drop(&mut self) {
        self.done.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
