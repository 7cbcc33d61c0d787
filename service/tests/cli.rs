//! The CLI surface: every command has --help, bad flags name the allowed values.

use std::process::Command;

fn didsee() -> Command {
    Command::new(env!("CARGO_BIN_EXE_didsee"))
}

#[test]
fn every_command_has_help() {
    for args in [
        vec!["--help"],
        vec!["serve", "--help"],
        vec!["complete", "--help"],
        vec!["status", "--help"],
        vec!["bench", "transport", "--help"],
        vec!["bench", "model", "--help"],
        vec!["init-from-sd2", "--help"],
        vec!["demo", "--help"],
    ] {
        let out = didsee().args(&args).output().unwrap();
        assert!(out.status.success(), "{args:?}");
        assert!(
            String::from_utf8_lossy(&out.stdout).contains("Usage"),
            "{args:?}"
        );
    }
}

#[test]
fn unknown_backend_lists_the_allowed_ones() {
    let out = didsee()
        .args([
            "serve",
            "--backend",
            "magic",
            "--service",
            "didsee-test/cli-backend",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--backend magic")
            && err.contains("didsee (the embedded model, or --model DIR), fill, nearest, noop"),
        "{err}"
    );
}
