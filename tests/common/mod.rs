//! Starting the real daemon binary and client processes, each test on its own service name.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc::{channel, Receiver};
use std::time::Duration;

use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

/// `target/<profile>/didsee`, built by `cargo test --workspace` (didsee-service's own
/// integration test needs it).
pub fn didsee_bin() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().and_then(|d| d.parent()).expect("target dir");
    let bin = dir.join("didsee");
    assert!(
        bin.exists(),
        "{} not found: run the tests with `cargo test --workspace` (or `cargo build -p didsee-service` first)",
        bin.display()
    );
    bin
}

pub fn loadgen_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_didsee-loadgen"))
}

/// A service name no other test (or test run) uses.
pub fn unique_service(test: &str) -> String {
    // Clients in this process: iceoryx2's "no config file" notice is noise here.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    format!("didsee-test/{test}/{}", std::process::id())
}

/// A child process whose stdout lines arrive on a channel; killed on drop.
pub struct Proc {
    pub child: Child,
    pub lines: Receiver<String>,
}

impl Proc {
    pub fn spawn(mut cmd: Command) -> Proc {
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn");
        let stdout = child.stdout.take().expect("stdout");
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Proc { child, lines }
    }

    /// Waits for a line containing `needle`, returning it; panics after `timeout`.
    pub fn expect_line(&self, needle: &str, timeout: Duration) -> String {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) if l.contains(needle) => return l,
                Ok(_) => {}
                Err(_) => panic!("no line containing '{needle}' within {timeout:?}"),
            }
        }
    }

    pub fn signal(&self, sig: Signal) {
        let _ = kill(Pid::from_raw(self.child.id() as i32), sig);
    }

    pub fn wait_exit(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let deadline = std::time::Instant::now() + timeout;
        while std::time::Instant::now() < deadline {
            if let Ok(Some(s)) = self.child.try_wait() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    /// All remaining stdout after the process exits.
    pub fn rest(&mut self) -> Vec<String> {
        let _ = self.child.wait();
        self.lines.try_iter().collect()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts `didsee serve` on `service` and waits until it is ready. Without a `--backend` in
/// `extra` it runs `fill` (deterministic and fast; the tests check its exact answers).
pub fn start_daemon(service: &str, extra: &[&str]) -> Proc {
    let mut cmd = Command::new(didsee_bin());
    cmd.args(["serve", "--service", service]);
    if !extra.contains(&"--backend") {
        cmd.args(["--backend", "fill"]);
    }
    cmd.args(extra);
    cmd.env("DIDSEE_LOG", "warn");
    let p = Proc::spawn(cmd);
    p.expect_line("didsee: ready", Duration::from_secs(30));
    p
}

/// Starts `didsee serve` with no backend flags (the embedded model) on `service` and waits
/// until it is ready.
pub fn start_default_daemon(service: &str) -> Proc {
    let mut cmd = Command::new(didsee_bin());
    cmd.args(["serve", "--service", service]);
    cmd.env("DIDSEE_LOG", "warn");
    let p = Proc::spawn(cmd);
    p.expect_line("didsee: ready", Duration::from_secs(60));
    p
}

pub fn loadgen(args: &[&str]) -> Command {
    let mut cmd = Command::new(loadgen_bin());
    cmd.args(args);
    cmd
}

pub fn run_ok(mut cmd: Command) -> Output {
    let out = cmd.stderr(Stdio::piped()).output().expect("run");
    assert!(
        out.status.success(),
        "{:?} failed: {}\nstdout: {}\nstderr: {}",
        cmd,
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// `didsee status --service S` output, or the error text.
pub fn status(service: &str) -> (bool, String) {
    let out = Command::new(didsee_bin())
        .args(["status", "--service", service])
        .output()
        .expect("status");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}
