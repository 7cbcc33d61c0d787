//! A clean stop leaves nothing in iceoryx2's node directory, even while other processes are
//! cleaning up dead nodes at the same moment (as every didsee client and daemon does).
//!
//! A signal that came within milliseconds of the ready line used to kill the daemon outright
//! (iceoryx2 installs its handlers on first use), leaving its node to whichever process
//! cleaned next; the exit status check below is what catches that.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use common::*;
use iceoryx2::config::Config;
use iceoryx2::prelude::*;
use nix::sys::signal::Signal;

/// The ids (decimal, as iceoryx2 names their files) of every node `pid` has.
fn nodes_of(pid: u32) -> Vec<String> {
    let mut ids = Vec::new();
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        let id = *state.node_id();
        if id.pid::<ipc::Service>().map(|p| p.value() as u32) == Ok(pid) {
            ids.push(id.value().to_string());
        }
        CallbackProgression::Continue
    });
    ids
}

/// Entries of iceoryx2's node directory whose name contains `id`.
fn node_files(id: &str) -> Vec<String> {
    let dir = Config::global_config().global.node_dir();
    let dir = std::path::PathBuf::from(dir.to_string());
    std::fs::read_dir(&dir)
        .map(|entries| {
            entries
                .filter_map(Result::ok)
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|name| name.contains(id))
                .collect()
        })
        .unwrap_or_default()
}

/// Removes every dead node, over and over, as fast as it can.
fn cleaner(stop: Arc<AtomicBool>) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        while !stop.load(Ordering::Relaxed) {
            let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
                if let NodeState::Dead(view) = state {
                    let _ = view.try_remove_stale_resources();
                }
                CallbackProgression::Continue
            });
        }
    })
}

/// Set in the environment of this test binary when it runs as the cleaner process.
const CLEANER_ENV: &str = "DIDSEE_TEST_RUN_AS_CLEANER";

/// The other process: cleans until killed. Not a test of its own: the test below starts this
/// binary with `--ignored --exact cleaner_process` and the environment variable set.
#[test]
#[ignore = "the cleaner process that fifty_clean_stops_with_a_concurrent_cleaner starts"]
fn cleaner_process() {
    if std::env::var_os(CLEANER_ENV).is_none() {
        return;
    }
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Fatal);
    let _ = cleaner(Arc::new(AtomicBool::new(false))).join();
}

const ROUNDS: usize = 50;

/// The cleaners of one test would remove the node another test expects to find.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn fifty_clean_stops_with_a_concurrent_cleaner_leave_no_node() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let service = unique_service("shutdown-cleaner");
    let stop = Arc::new(AtomicBool::new(false));
    let cleaners = [cleaner(stop.clone()), cleaner(stop.clone())];
    let mut other = std::process::Command::new(std::env::current_exe().expect("test binary"));
    other
        .args(["--exact", "cleaner_process", "--ignored", "--nocapture"])
        .env(CLEANER_ENV, "1");
    // Killed on drop, also when an assertion below fails.
    let other = Proc::spawn(other);
    let mut left = Vec::new();
    for round in 0..ROUNDS {
        let mut daemon = start_daemon(&service, &[]);
        let pid = daemon.child.id();
        let ids = nodes_of(pid);
        assert!(
            !ids.is_empty(),
            "round {round}: the daemon's node is not listed"
        );
        for id in &ids {
            assert!(
                !node_files(id).is_empty(),
                "round {round}: no files of node {id}"
            );
        }
        daemon.signal(if round % 2 == 0 {
            Signal::SIGTERM
        } else {
            Signal::SIGINT
        });
        let status = daemon.wait_exit(Duration::from_secs(10)).expect("exited");
        assert!(status.success(), "round {round}: {status}");
        for id in ids {
            let files = node_files(&id);
            if !files.is_empty() || !nodes_of(pid).is_empty() {
                left.push(format!("round {round}: node {id} of pid {pid}: {files:?}"));
            }
        }
    }
    stop.store(true, Ordering::Relaxed);
    drop(other);
    for c in cleaners {
        let _ = c.join();
    }
    assert!(left.is_empty(), "left behind:\n{}", left.join("\n"));
}

#[test]
fn the_next_daemon_removes_the_node_a_killed_one_left() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let service = unique_service("shutdown-killed");
    let mut daemon = start_daemon(&service, &[]);
    let pid = daemon.child.id();
    let ids = nodes_of(pid);
    assert!(!ids.is_empty(), "the daemon's node is not listed");
    daemon.signal(Signal::SIGKILL);
    let _ = daemon.wait_exit(Duration::from_secs(10)).expect("killed");
    assert!(
        ids.iter().all(|id| !node_files(id).is_empty()),
        "SIGKILL should leave the node for the next start to clean"
    );
    let _next = start_daemon(&service, &[]);
    for id in ids {
        assert!(node_files(&id).is_empty(), "node {id} is still there");
    }
}
