//! `didsee synth` then `didsee eval --dataset synthetic` end to end.

use std::path::Path;
use std::process::Command;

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
fn synth_then_eval_fill_writes_reports() {
    let data = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    let set = data.path().join("set-a");
    let o = didsee(&[
        "synth",
        "--out",
        path(&set),
        "--count",
        "3",
        "--seed",
        "7",
        "--width",
        "64",
        "--height",
        "48",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("wrote 3 frames (64x48, seed 7)"),
        "{stdout}"
    );
    for f in ["dataset.json", "000002_rgb.png", "000002_meta.json"] {
        assert!(set.join(f).is_file(), "{f}");
    }
    let o = didsee(&[
        "eval",
        "--dataset",
        "synthetic",
        "--root",
        path(&set),
        "--backend",
        "fill",
        "--visuals",
        "1",
        "--out",
        path(out.path()),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let md = std::fs::read_to_string(out.path().join("report.md")).unwrap();
    for want in ["| raw input depth |", "| fill |", "synthetic", "set-a"] {
        assert!(md.contains(want), "{want} missing from\n{md}");
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.path().join("report.json")).unwrap()).unwrap();
    assert_eq!(json["samples"], 3);
    assert!(out.path().join("per_image.csv").is_file());
}

#[test]
fn synth_rejects_bad_arguments_by_flag() {
    let dir = tempfile::tempdir().unwrap();
    for (args, want) in [
        (&["--count", "0"][..], "--count 0"),
        (&["--count", "1", "--width", "100"][..], "--width 100"),
        (&["--count", "1", "--height", "0"][..], "--height 0"),
    ] {
        let mut all = vec!["synth", "--out", path(dir.path()), "--seed", "1"];
        all.extend_from_slice(args);
        let o = didsee(&all);
        assert!(!o.status.success(), "{args:?}");
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains(want), "{args:?}: {e}");
    }
    assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none());
}
