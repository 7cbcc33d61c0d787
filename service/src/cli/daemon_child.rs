//! A `didsee serve` child process, started and awaited the same way by every command that
//! needs one (`demo`, `bench`).

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

/// A child `didsee serve` that gets SIGTERM (a clean shutdown) on every exit path.
pub(crate) struct DaemonChild(std::process::Child);

impl DaemonChild {
    /// Starts `didsee serve ARGS` and returns once it printed that it is ready (within
    /// `timeout`). `log` is the child's `DIDSEE_LOG` (None: inherit).
    pub fn start(args: &[String], log: Option<&str>, timeout: Duration) -> Result<Self> {
        let exe = std::env::current_exe().context("locating the didsee binary")?;
        let mut command = Command::new(exe);
        command.arg("serve").args(args).stdout(Stdio::piped());
        if let Some(level) = log {
            command.env("DIDSEE_LOG", level);
        }
        let mut child = command.spawn().context("starting the daemon")?;
        let stdout = child.stdout.take().context("daemon stdout")?;
        let daemon = DaemonChild(child);
        let t = Instant::now();
        for line in BufReader::new(stdout).lines() {
            if line
                .context("reading the daemon's output")?
                .contains("ready")
            {
                return Ok(daemon);
            }
            if t.elapsed() > timeout {
                bail!("the daemon was not ready within {timeout:?}");
            }
        }
        bail!("the daemon exited before it was ready (see its log above)")
    }
}

impl Drop for DaemonChild {
    fn drop(&mut self) {
        let pid = nix::unistd::Pid::from_raw(self.0.id() as i32);
        let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
        let _ = self.0.wait();
    }
}
