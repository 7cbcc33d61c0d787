//! `didsee eval` end to end on fixtures written in each dataset's on-disk layout.

use std::path::Path;
use std::process::Command;

use didsee_lab::data::fixture;

fn didsee(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_didsee"))
        .args(args)
        .output()
        .unwrap()
}

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn transcg_eval_writes_every_report_file() {
    let data = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    fixture::transcg(data.path()).unwrap();
    let o = didsee(&[
        "eval",
        "--dataset",
        "transcg",
        "--root",
        path(data.path()),
        "--backend",
        "fill,nearest",
        "--visuals",
        "2",
        "--out",
        path(out.path()),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    let md = std::fs::read_to_string(out.path().join("report.md")).unwrap();
    for row in [
        "| raw input depth |",
        "| fill |",
        "| nearest |",
        "320x240",
        "skipped",
    ] {
        assert!(md.contains(row), "{row} missing from\n{md}");
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.path().join("report.json")).unwrap()).unwrap();
    assert_eq!(json["samples"], 3);
    assert_eq!(json["methods"].as_array().unwrap().len(), 3);
    assert_eq!(json["methods"][1]["object"]["skipped_empty_mask"], 1);
    let csv = std::fs::read_to_string(out.path().join("per_image.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 3 * 3 * 2);
    let vis: Vec<_> = std::fs::read_dir(out.path().join("vis")).unwrap().collect();
    assert_eq!(vis.len(), 2 * 2, "two samples x two backends");
    let (width, height, _) =
        didsee_lab::io::read::rgb8(&out.path().join("vis/0000_scene1-0-d435_fill.png")).unwrap();
    // Six 320-pixel panels (fill reports where its depth came from) with 2-pixel gaps, colour
    // bars below.
    assert_eq!(width, 6 * 320 + 5 * 2);
    assert!(height > 240);
}

#[test]
fn every_layout_evaluates() {
    type Writer = fn(&Path) -> Result<(), didsee_lab::LabError>;
    let layouts: [(&str, Writer); 3] = [
        ("clearpose", fixture::clearpose),
        ("dreds", fixture::dreds),
        ("std", fixture::std_dataset),
    ];
    for (name, write) in layouts {
        let data = tempfile::tempdir().unwrap();
        let out = tempfile::tempdir().unwrap();
        write(data.path()).unwrap();
        let o = didsee(&[
            "eval",
            "--dataset",
            name,
            "--root",
            path(data.path()),
            "--limit",
            "1",
            "--visuals",
            "1",
            "--out",
            path(out.path()),
        ]);
        assert!(
            o.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        for f in ["report.md", "report.json", "per_image.csv"] {
            assert!(out.path().join(f).is_file(), "{name}: {f}");
        }
        let md = std::fs::read_to_string(out.path().join("report.md")).unwrap();
        assert!(md.contains("1 of"), "{name}: --limit 1\n{md}");
    }
}

#[test]
fn eval_errors_name_the_problem() {
    let data = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    fixture::clearpose(data.path()).unwrap();
    let run = |extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--root",
            path(data.path()),
            "--out",
            path(out.path()),
        ];
        args.extend_from_slice(extra);
        let o = didsee(&args);
        assert!(!o.status.success(), "{extra:?}");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let e = run(&["--dataset", "transcg"]);
    assert!(
        e.contains("not a TransCG root") && e.contains("metadata.json"),
        "{e}"
    );
    let e = run(&["--dataset", "clearpose", "--backend", "magic"]);
    assert!(
        e.contains("--backend magic") && e.contains("fill, nearest, noop"),
        "{e}"
    );
    let e = run(&["--dataset", "clearpose", "--empty-mask", "zero"]);
    assert!(e.contains("skip or perfect"), "{e}");
    let e = run(&["--dataset", "synthetic"]);
    assert!(
        e.contains("not a synthetic root") && e.contains("dataset.json"),
        "{e}"
    );
    let e = run(&["--dataset", "clearpose", "--fusion-see-through-m", "-0.1"]);
    assert!(
        e.contains("--fusion-see-through-m") && e.contains("or off"),
        "{e}"
    );
    let e = run(&[
        "--dataset",
        "clearpose",
        "--service",
        "nobody/here",
        "--fusion-see-through-m",
        "off",
    ]);
    assert!(e.contains("didsee serve"), "{e}");
}

#[test]
fn eval_has_help() {
    let o = didsee(&["eval", "--help"]);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stdout).contains("--dataset"));
}

/// `--service`: the same numbers through a running daemon as in-process.
#[test]
fn eval_through_a_daemon_matches_in_process() {
    use std::io::{BufRead, BufReader};
    let service = format!("didsee-test/eval-{}", std::process::id());
    let mut daemon = Command::new(env!("CARGO_BIN_EXE_didsee"))
        .args(["serve", "--backend", "fill", "--service", &service])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // `serve` prints "didsee: ready" on stdout once clients can connect.
    let mut lines = BufReader::new(daemon.stdout.take().unwrap()).lines();
    assert!(
        lines.any(|l| l.is_ok_and(|l| l.contains("ready"))),
        "daemon did not start"
    );
    let data = tempfile::tempdir().unwrap();
    fixture::transcg(data.path()).unwrap();
    let mut means = Vec::new();
    for extra in [vec!["--service", service.as_str()], vec![]] {
        let out = tempfile::tempdir().unwrap();
        let mut args = vec!["eval", "--dataset", "transcg", "--root", path(data.path())];
        args.extend(["--visuals", "0", "--out", path(out.path())]);
        args.extend(extra);
        let o = didsee(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.path().join("report.json")).unwrap())
                .unwrap();
        means.push(json["methods"][1]["object"]["mean"].clone());
    }
    daemon.kill().unwrap();
    daemon.wait().unwrap();
    assert_eq!(means[0], means[1]);
}

#[test]
fn eval_examples_writes_every_layout_and_each_evaluates() {
    let dir = tempfile::tempdir().unwrap();
    let o = didsee(&["eval-examples", "--out", path(dir.path())]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for dataset in ["transcg", "clearpose", "dreds", "std", "synthetic"] {
        let out = tempfile::tempdir().unwrap();
        let root = dir.path().join(dataset);
        let o = didsee(&[
            "eval",
            "--dataset",
            dataset,
            "--root",
            path(&root),
            "--backend",
            "fill",
            "--out",
            path(out.path()),
        ]);
        assert!(
            o.status.success(),
            "{dataset}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(out.path().join("report.md").exists(), "{dataset}");
    }
}
