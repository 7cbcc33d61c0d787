//! The daemon under real client processes: concurrency, crashes, garbage, restarts, streaming.

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use common::*;
use nix::sys::signal::Signal;

#[test]
fn four_clients_fifty_requests_each_nothing_lost_nothing_crossed() {
    let service = unique_service("four-clients");
    let _daemon = start_daemon(&service, &[]);
    let clients: Vec<Proc> = (0..4)
        .map(|seed| {
            Proc::spawn(loadgen(&[
                "roundtrip",
                "--service",
                &service,
                "--seed",
                &seed.to_string(),
                "--requests",
                "50",
                "--width",
                &(64 + 8 * seed).to_string(),
                "--height",
                "48",
            ]))
        })
        .collect();
    for mut c in clients {
        let status = c
            .wait_exit(Duration::from_secs(120))
            .expect("client finished");
        let rest = c.rest();
        assert!(status.success(), "client failed: {rest:?}");
        assert!(rest.iter().any(|l| l == "ok 50"), "{rest:?}");
    }
    let (up, text) = status(&service);
    assert!(up, "{text}");
    assert!(text.contains("200 served"), "{text}");
}

#[test]
fn killed_client_with_request_in_flight_does_not_hurt_others() {
    let service = unique_service("killed-client");
    let daemon = start_daemon(&service, &[]);
    let victim = Proc::spawn(loadgen(&[
        "send-and-hang",
        "--service",
        &service,
        "--width",
        "2048",
        "--height",
        "2048",
    ]));
    victim.expect_line("sent", Duration::from_secs(30));
    victim.signal(Signal::SIGKILL);
    drop(victim);
    // The others and a brand-new client are served.
    for seed in 10..13 {
        run_ok(loadgen(&[
            "roundtrip",
            "--service",
            &service,
            "--seed",
            &seed.to_string(),
            "--requests",
            "5",
        ]));
    }
    let (up, text) = status(&service);
    assert!(up, "{text}");
    drop(daemon);
}

#[test]
fn malformed_requests_are_answered_with_errors_and_the_daemon_keeps_serving() {
    let service = unique_service("malformed");
    let _daemon = start_daemon(&service, &[]);
    let out = run_ok(loadgen(&["malformed", "--service", &service]));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("malformed ok"), "{text}");
    assert!(
        text.contains("case nan fx: Some(InvalidIntrinsics) fx: NaN"),
        "{text}"
    );
    assert!(text.contains("case unknown colour: Some(InvalidEncoding) color_encoding: 42 is not one of 1 (rgb8), 2 (bgr8)"), "{text}");
    run_ok(loadgen(&[
        "roundtrip",
        "--service",
        &service,
        "--requests",
        "3",
    ]));
    let (_, text) = status(&service);
    assert!(text.contains("16 rejected"), "{text}");
}

/// A flood of rejected requests writes a summary per interval, not a line each, and a log
/// that is not a terminal gets no colour codes.
#[test]
fn a_flood_of_rejections_writes_a_few_plain_log_lines() {
    let service = unique_service("flood");
    let log = std::env::temp_dir().join(format!("didsee-flood-{}.log", std::process::id()));
    let mut cmd = Command::new(didsee_bin());
    cmd.args(["serve", "--service", &service, "--backend", "fill"])
        .env("DIDSEE_LOG", "info")
        .env_remove("NO_COLOR")
        .stderr(std::fs::File::create(&log).expect("log file"));
    let mut child = cmd
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("spawn the daemon");
    let stdout = child.stdout.take().expect("stdout");
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(stdout));
    assert!(
        lines.any(|l| l.is_ok_and(|l| l.contains("didsee: ready"))),
        "the daemon did not start"
    );
    // 6250 rounds of the 16 malformed kinds: 100 000 rejections.
    let flood = Instant::now();
    let out = run_ok(loadgen(&[
        "malformed",
        "--service",
        &service,
        "--rounds",
        "6250",
    ]));
    assert!(String::from_utf8_lossy(&out.stdout).contains("malformed ok"));
    let (_, text) = status(&service);
    assert!(text.contains("100000 rejected"), "{text}");
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(child.id() as i32),
        Signal::SIGTERM,
    );
    let _ = child.wait();
    let written = std::fs::read_to_string(&log).expect("read the log");
    let _ = std::fs::remove_file(&log);
    let rejection_lines = written.lines().filter(|l| l.contains("reject")).count();
    // One line in full and one summary per 10 s interval (the daemon's REJECTION_LOG_INTERVAL)
    // that the flood lasted; on a loaded machine it lasts several.
    let intervals = flood.elapsed().as_secs() as usize / 10 + 2;
    assert!(
        (1..=2 * intervals).contains(&rejection_lines),
        "{rejection_lines} lines about rejections in {} intervals:\n{written}",
        intervals
    );
    assert!(
        !written.contains('\x1b'),
        "colour codes in a log file:\n{written}"
    );
}

#[test]
fn second_daemon_on_the_same_service_is_refused() {
    let service = unique_service("second-daemon");
    let _first = start_daemon(&service, &[]);
    let out = Command::new(didsee_bin())
        .args(["serve", "--service", &service])
        .output()
        .expect("second daemon");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("another didsee daemon is already serving"),
        "{err}"
    );
    // The first one is unaffected.
    run_ok(loadgen(&[
        "roundtrip",
        "--service",
        &service,
        "--requests",
        "2",
    ]));
}

#[test]
fn no_daemon_gives_a_clear_error() {
    let service = unique_service("no-daemon");
    let (up, text) = status(&service);
    assert!(!up);
    assert!(text.contains("no didsee daemon is serving"), "{text}");
}

#[test]
fn daemon_killed_and_restarted_client_sees_an_error_then_works_again() {
    let service = unique_service("restart");
    let mut daemon = start_daemon(&service, &[]);
    let client = Proc::spawn(loadgen(&[
        "survive",
        "--service",
        &service,
        "--duration",
        "25",
        "--timeout-ms",
        "800",
    ]));
    client.expect_line("ok", Duration::from_secs(20));
    daemon.signal(Signal::SIGKILL);
    let _ = daemon.wait_exit(Duration::from_secs(5));
    let err = client.expect_line("error:", Duration::from_secs(10));
    assert!(
        err.contains("no didsee daemon is serving") || err.contains("did not answer within"),
        "{err}"
    );
    let _daemon2 = start_daemon(&service, &[]);
    let t = Instant::now();
    client.expect_line("ok", Duration::from_secs(15));
    eprintln!("client recovered {:?} after the restart", t.elapsed());
}

#[test]
fn sigterm_shuts_the_daemon_down_cleanly() {
    let service = unique_service("sigterm");
    let mut daemon = start_daemon(&service, &[]);
    run_ok(loadgen(&[
        "roundtrip",
        "--service",
        &service,
        "--requests",
        "2",
    ]));
    daemon.signal(Signal::SIGTERM);
    let status = daemon.wait_exit(Duration::from_secs(10)).expect("exited");
    assert!(status.success(), "{status}");
    // The name is free again: a new daemon starts at once.
    let _again = start_daemon(&service, &[]);
}

#[test]
fn camera_faster_than_backend_two_subscribers_see_newest_untorn_frames() {
    let service = unique_service("stream");
    let topic = format!("{service}/camera");
    let _daemon = start_daemon(&service, &["--stream", &topic]);
    let subs: Vec<Proc> = (0..2)
        .map(|_| Proc::spawn(loadgen(&["subscribe", "--topic", &topic, "--idle-s", "4"])))
        .collect();
    for s in &subs {
        s.expect_line("subscribed", Duration::from_secs(10));
    }
    // 1280x720 colour-guided fill takes several ms per frame; the camera publishes at 500 Hz.
    let count = 600u64;
    let camera = run_ok(loadgen(&[
        "camera",
        "--topic",
        &topic,
        "--width",
        "1280",
        "--height",
        "720",
        "--rate-hz",
        "500",
        "--count",
        &count.to_string(),
    ]));
    assert!(String::from_utf8_lossy(&camera.stdout).contains("published 600"));
    for mut s in subs {
        // The exit status tells a subscriber that failed (its error is on stderr) from one
        // that saw a torn frame.
        let exit = s.wait_exit(Duration::from_secs(30));
        let rest = s.rest();
        let seen: Vec<u64> = rest
            .iter()
            .find_map(|l| l.strip_prefix("seen "))
            .map(|l| l.split(' ').filter_map(|x| x.parse().ok()).collect())
            .unwrap_or_default();
        assert!(
            rest.iter().any(|l| l == "torn 0"),
            "subscriber exit {exit:?}, stdout {rest:?}"
        );
        assert!(seen.len() >= 2, "too few frames seen: {seen:?}");
        assert!(
            seen.windows(2).all(|w| w[0] < w[1]),
            "frames out of order: {seen:?}"
        );
        assert!(
            (seen.len() as u64) < count,
            "backend was not slower than the camera"
        );
        // Newest frame wins: the last completed frame is one of the last published.
        let last = *seen.last().unwrap_or(&0);
        assert!(last + 20 >= count, "last completed frame {last} of {count}");
    }
    let (_, text) = status(&service);
    let dropped: u64 = text
        .lines()
        .find(|l| l.contains("frames completed"))
        .and_then(|l| l.split(", ").nth(1))
        .and_then(|l| l.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or(0);
    assert!(dropped > 0, "status shows no dropped frames: {text}");
}

/// The initial environment of a running process, one `KEY=VALUE` per line. glibc (2.36 here)
/// parses `GLIBC_TUNABLES` in that memory and may cut it at each `:` (the process itself reads
/// an intact copy), so the tunables are looked for one by one.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn environ_of(pid: u32) -> String {
    let raw = std::fs::read(format!("/proc/{pid}/environ")).expect("environ");
    String::from_utf8_lossy(&raw).replace('\0', "\n")
}

/// didsee re-executes itself with glibc heap tunables, candle's pool spin off and its pool
/// workers gone (service/src/tuning.rs): same pid, so signals and supervisors still reach
/// it. Other tunables a user set are kept; a user's own heap thresholds, spin limit and
/// thread counts win.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[test]
fn daemon_runs_tuned_unless_the_user_chose() {
    let serve = |service: &str, env: &[(&str, &str)]| {
        let mut cmd = Command::new(didsee_bin());
        cmd.args(["serve", "--service", service, "--backend", "fill"])
            .env("DIDSEE_LOG", "warn")
            .env_remove("DIDSEE_TUNED")
            .env_remove("GLIBC_TUNABLES")
            .env_remove("CANDLE_BARRIER_POOL_SPIN_LIMIT")
            .env_remove("CANDLE_NUM_THREADS")
            .env_remove("RAYON_NUM_THREADS")
            .envs(env.iter().copied());
        let p = Proc::spawn(cmd);
        p.expect_line("didsee: ready", Duration::from_secs(30));
        let env = environ_of(p.child.id());
        (p, env)
    };
    let ours = [
        "glibc.malloc.mmap_threshold=33554432",
        "glibc.malloc.trim_threshold=1073741824",
    ];
    let has_line = |env: &str, line: &str| env.lines().any(|l| l == line);

    let service = unique_service("tuned-default");
    let (p, env) = serve(&service, &[]);
    assert!(env.contains("GLIBC_TUNABLES=glibc.malloc."), "{env}");
    assert!(ours.iter().all(|t| env.contains(t)), "{env}");
    assert!(has_line(&env, "CANDLE_BARRIER_POOL_SPIN_LIMIT=0"), "{env}");
    assert!(has_line(&env, "CANDLE_NUM_THREADS=1"), "{env}");
    let threads = env
        .lines()
        .find_map(|l| l.strip_prefix("RAYON_NUM_THREADS="))
        .and_then(|n| n.parse::<usize>().ok());
    assert!(threads.is_some_and(|n| n >= 1), "{env}");
    assert!(has_line(&env, "DIDSEE_TUNED=1"), "{env}");
    run_ok(loadgen(&[
        "roundtrip",
        "--service",
        &service,
        "--requests",
        "2",
    ]));
    p.signal(Signal::SIGTERM);

    let service = unique_service("tuned-other");
    let (_p, env) = serve(&service, &[("GLIBC_TUNABLES", "glibc.malloc.arena_max=1")]);
    assert!(
        env.contains("GLIBC_TUNABLES=glibc.malloc.arena_max=1"),
        "{env}"
    );
    assert!(ours.iter().all(|t| env.contains(t)), "{env}");

    let service = unique_service("tuned-user");
    let (_p, env) = serve(
        &service,
        &[
            ("GLIBC_TUNABLES", "glibc.malloc.mmap_threshold=65536"),
            ("CANDLE_BARRIER_POOL_SPIN_LIMIT", "5"),
            ("CANDLE_NUM_THREADS", "2"),
            ("RAYON_NUM_THREADS", "1"),
        ],
    );
    assert!(
        has_line(&env, "GLIBC_TUNABLES=glibc.malloc.mmap_threshold=65536"),
        "{env}"
    );
    assert!(!env.contains("trim_threshold"), "{env}");
    assert!(has_line(&env, "CANDLE_BARRIER_POOL_SPIN_LIMIT=5"), "{env}");
    assert!(has_line(&env, "CANDLE_NUM_THREADS=2"), "{env}");
    assert!(has_line(&env, "RAYON_NUM_THREADS=1"), "{env}");
    // Nothing to set: no re-execution.
    assert!(!env.contains("DIDSEE_TUNED"), "{env}");
}

/// Negative numbers in `didsee complete`'s flags reach the protocol's validation (whose message
/// names the field and the allowed values) instead of failing as unknown arguments.
#[test]
fn complete_passes_negative_numbers_to_the_validation() {
    let service = unique_service("negative");
    let _daemon = start_daemon(&service, &[]);
    let dir = std::env::temp_dir().join(format!("didsee-negative-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (w, h) = (32, 24);
    didsee_lab::io::write::rgb8(&dir.join("rgb.png"), w, h, vec![120; w * h * 3]).unwrap();
    didsee_lab::io::write::gray16(&dir.join("depth.png"), w, h, vec![800; w * h]).unwrap();
    let complete = |flag: &str, value: &str| {
        let out = Command::new(didsee_bin())
            .args(["complete", "--rgb"])
            .arg(dir.join("rgb.png"))
            .arg("--depth")
            .arg(dir.join("depth.png"))
            .args([flag, value, "--service", &service, "--out"])
            .arg(dir.join("out"))
            .output()
            .unwrap();
        assert!(!out.status.success(), "{flag} {value} was accepted");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let e = complete("--intrinsics", "-500,500,16,12");
    assert!(e.contains("fx: -500") && e.contains("positive"), "{e}");
    let e = complete("--depth-scale", "-0.001");
    assert!(e.contains("depth_scale_m_per_unit: -0.001"), "{e}");
    let e = complete("--range", "-1,2");
    assert!(
        e.contains("--range") && !e.contains("unexpected argument"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A depth image read with the wrong scale is loud: a 0.1 mm PNG read with the default 1 mm
/// scale warns naming --depth-scale (exit status 0: the answer is valid); depth that leaves no
/// valid pixel at all is exit status 1. summary.json says how much of the frame has depth.
#[test]
fn a_wrong_depth_scale_warns_and_no_valid_depth_fails() {
    let service = unique_service("depth-scale");
    let _daemon = start_daemon(&service, &[]);
    let dir = std::env::temp_dir().join(format!("didsee-scale-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (w, h) = (32, 24);
    didsee_lab::io::write::rgb8(&dir.join("rgb.png"), w, h, vec![120; w * h * 3]).unwrap();
    // 0.8 m in 0.1 mm units (D405, this project's synthetic data).
    didsee_lab::io::write::gray16(&dir.join("depth.png"), w, h, vec![8000; w * h]).unwrap();
    let complete = |extra: &[&str]| {
        Command::new(didsee_bin())
            .args(["complete", "--rgb"])
            .arg(dir.join("rgb.png"))
            .arg("--depth")
            .arg(dir.join("depth.png"))
            .args(["--service", &service, "--out"])
            .arg(dir.join("out"))
            .args(extra)
            .output()
            .unwrap()
    };
    let out = complete(&[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("warning: median sensor depth 8.00 m") && err.contains("--depth-scale"),
        "{err}"
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("out/summary.json")).unwrap()).unwrap();
    assert_eq!(summary["coverage"]["valid_depth"], 1.0, "{summary}");
    assert!(summary["warning"].as_str().unwrap().contains("depth scale"));

    let out = complete(&["--depth-scale", "0.0001"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && !err.contains("warning"), "{err}");

    // Every pixel outside the range: nothing valid in, nothing valid out.
    let out = complete(&["--range", "0.3,1.5"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("0.0 % of depth pixels are valid inside [0.3, 1.5] m")
            && err.contains("no valid pixel"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// One largest-frame request does not grow the daemon's shared memory: a client under a 4 GiB
/// address-space limit (as in many robot containers) is served after it, and a larger frame
/// is refused naming `--max-frame`.
#[test]
fn shared_memory_stays_bounded_by_the_largest_frame() {
    let service = unique_service("max-frame");
    let _daemon = start_daemon(&service, &[]);
    let roundtrip = |w: u32, h: u32| {
        loadgen(&[
            "roundtrip",
            "--service",
            &service,
            "--requests",
            "1",
            "--width",
            &w.to_string(),
            "--height",
            &h.to_string(),
        ])
        .output()
        .unwrap()
    };
    let big = roundtrip(4096, 4096);
    assert!(!big.status.success());
    let e = String::from_utf8_lossy(&big.stderr);
    assert!(
        e.contains("4096x4096") && e.contains("1920x1080") && e.contains("--max-frame"),
        "{e}"
    );
    assert!(roundtrip(1920, 1080).status.success());
    let limited = Command::new("bash")
        .arg("-c")
        .arg(format!(
            "ulimit -v 4194304 && exec {} roundtrip --service {service} --requests 3",
            loadgen_bin().display()
        ))
        .output()
        .unwrap();
    assert!(
        limited.status.success(),
        "{}",
        String::from_utf8_lossy(&limited.stderr)
    );
}

/// A 64 MB /dev/shm (Docker's default), made in a private mount namespace: the default daemon
/// refuses to start with a message that says how much it needs and which flags need less
/// (never a SIGBUS later), and a daemon sized to fit serves frames there.
#[test]
fn a_small_dev_shm_is_a_clear_startup_error_or_a_served_frame() {
    let probe = Command::new("unshare").args(["--mount", "true"]).output();
    if !probe.is_ok_and(|o| o.status.success()) {
        eprintln!("skipped: this user cannot make a mount namespace (unshare --mount)");
        return;
    }
    let service = unique_service("small-shm");
    let script = format!(
        r#"set -u
mount -t tmpfs -o size=64m tmpfs /dev/shm || exit 90
{didsee} serve --backend fill --service {service}
echo "default exit $?"
{didsee} serve --backend fill --service {service} --max-frame 320x240 --max-clients 2 &
daemon=$!
for i in $(seq 100); do
  {loadgen} roundtrip --service {service} --requests 3 --width 320 --height 240 2>/dev/null && break
  sleep 0.1
done
kill -TERM $daemon
wait $daemon
echo "sized exit $?""#,
        didsee = didsee_bin().display(),
        loadgen = loadgen_bin().display(),
    );
    let out = Command::new("unshare")
        .args(["--mount", "bash", "-c", &script])
        .env("DIDSEE_LOG", "warn")
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(stdout.contains("default exit 1"), "{stdout}\n{stderr}");
    assert!(
        stderr.contains("/dev/shm has 64 MiB free") && stderr.contains("--max-frame"),
        "{stderr}"
    );
    assert!(
        stdout.contains("ok 3"),
        "the sized daemon served: {stdout}\n{stderr}"
    );
    assert!(stdout.contains("sized exit 0"), "{stdout}\n{stderr}");
}

/// README.md's Rust block is `examples/readme.rs` (after its `use` and service lines), and it
/// runs against a daemon.
#[test]
fn the_readme_rust_block_is_the_readme_example_and_runs() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let block = readme
        .split("```rust\n")
        .nth(1)
        .and_then(|rest| rest.split("```\n").next())
        .expect("a rust block in README.md");
    let example = std::fs::read_to_string(root.join("examples/readme.rs")).unwrap();
    let region = example
        .split("    // README begins\n")
        .nth(1)
        .and_then(|rest| rest.split("    // README ends").next())
        .expect("README markers in examples/readme.rs");
    let region: String = region
        .lines()
        .map(|l| format!("{}\n", l.strip_prefix("    ").unwrap_or(l)))
        .collect();
    let expected =
        format!("use didsee_client::{{Client, Frame}};\nlet service = \"didsee/depth\";\n{region}");
    assert_eq!(
        block, expected,
        "README.md's rust block and examples/readme.rs differ"
    );

    let service = unique_service("readme");
    let _daemon = start_daemon(&service, &[]);
    let bin = didsee_bin().parent().unwrap().join("examples/readme");
    let mut cmd = Command::new(&bin);
    cmd.arg(&service);
    let out = run_ok(cmd);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("centre depth 0.8 m"), "{text}");
}

/// A camera that came first and created the stream's services with iceoryx2's defaults (not
/// the settings of docs/protocol.md): the daemon still starts and completes its frames.
#[test]
fn a_publisher_started_before_the_daemon_with_other_settings() {
    use didsee_client::proto::RequestHeader;
    use iceoryx2::prelude::*;

    let service = unique_service("stream-first");
    let topic = format!("{service}/cam");
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let ready = node
        .service_builder(&ServiceName::new(&format!("{topic}/ready")).unwrap())
        .event()
        .create()
        .unwrap();
    let frames = node
        .service_builder(&ServiceName::new(&topic).unwrap())
        .publish_subscribe::<[u8]>()
        .user_header::<RequestHeader>()
        .create()
        .unwrap();
    let _daemon = start_daemon(&service, &["--stream", &topic]);
    let subscriber = didsee_client::CompletedSubscriber::new(&topic).unwrap();
    let mut camera = didsee_client::FramePublisher::new(&topic).unwrap();
    let (rgb, depth) = (vec![90u8; 16 * 8 * 3], vec![700u16; 16 * 8]);
    camera
        .publish(&didsee_client::Frame::realsense(16, 8, &rgb, &depth, 0.001))
        .unwrap();
    let done = subscriber
        .next_newest(Duration::from_secs(10))
        .unwrap()
        .expect("a completed frame");
    let done = done.to_completed().unwrap();
    assert_eq!(done.depth_m[0], 700.0 * 0.001);
    drop((ready, frames));
}

/// One completed frame kept and two more buffered: `next_newest` drops the older buffered one
/// to borrow the newer (the stream lends each subscriber two) instead of failing.
#[test]
fn a_kept_frame_does_not_stop_next_newest_skipping_to_the_newest() {
    use didsee_client::{CompletedSubscriber, Frame, FramePublisher};

    let service = unique_service("stream-kept");
    let topic = format!("{service}/cam");
    let _daemon = start_daemon(&service, &["--stream", &topic]);
    let subscriber = CompletedSubscriber::new(&topic).unwrap();
    let watcher = CompletedSubscriber::new(&topic).unwrap();
    let mut camera = FramePublisher::new(&topic).unwrap();
    let rgb = vec![90u8; 16 * 8 * 3];
    let mut kept = None;
    for seq in 1..=3u64 {
        let depth = vec![700 + seq as u16; 16 * 8];
        let mut frame = Frame::realsense(16, 8, &rgb, &depth, 0.001);
        frame.frame_seq = seq;
        camera.publish(&frame).unwrap();
        // The watcher sees each completed frame, so the subscriber has it buffered too.
        let seen = watcher.next_newest(Duration::from_secs(10)).unwrap();
        assert_eq!(seen.map(|f| f.header().frame_seq), Some(seq));
        if seq == 1 {
            kept = subscriber.next_newest(Duration::from_secs(10)).unwrap();
        }
    }
    let newest = subscriber
        .next_newest(Duration::from_secs(10))
        .unwrap()
        .expect("a completed frame");
    assert_eq!(newest.header().frame_seq, 3);
    let kept = kept
        .expect("the first completed frame")
        .to_completed()
        .unwrap();
    assert_eq!(kept.depth_m[0], 701.0 * 0.001);
}

/// A stream service the daemon cannot use at all (another header type): the daemon exits with
/// one message that names the setting and the document with the right ones.
#[test]
fn an_unusable_stream_service_is_one_message_naming_the_setting() {
    use iceoryx2::prelude::*;

    let service = unique_service("stream-unusable");
    let topic = format!("{service}/cam");
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let _frames = node
        .service_builder(&ServiceName::new(&topic).unwrap())
        .publish_subscribe::<[u8]>()
        .user_header::<u64>()
        .create()
        .unwrap();
    let out = Command::new(didsee_bin())
        .args([
            "serve",
            "--backend",
            "fill",
            "--service",
            &service,
            "--stream",
            &topic,
        ])
        .env("DIDSEE_LOG", "warn")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert_eq!(err.matches("didsee cannot use").count(), 1, "{err}");
    assert!(
        err.contains("payload or header type") && err.contains("docs/protocol.md"),
        "{err}"
    );
    assert_eq!(err.lines().count(), 1, "{err}");
}

/// `didsee demo --service NAME` uses a daemon that is already running (here `fill`).
#[test]
fn demo_runs_against_a_running_daemon() {
    let service = unique_service("demo");
    let _daemon = start_daemon(&service, &[]);
    let dir = std::env::temp_dir().join(format!("didsee-demo-{}", std::process::id()));
    let out = Command::new(didsee_bin())
        .args(["demo", "--service", &service, "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains(&format!("using the daemon on service '{service}'"))
            && text.contains("vs ground truth: raw depth covers"),
        "{text}"
    );
    assert!(dir.join("completed/depth.npy").exists());
    let _ = std::fs::remove_dir_all(&dir);
    let both = Command::new(didsee_bin())
        .args(["demo", "--service", &service, "--backend", "fill"])
        .output()
        .unwrap();
    assert!(!both.status.success());
}
