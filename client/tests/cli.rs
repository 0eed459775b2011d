//! The `freepush` command line without a server: flag errors are one line
//! with exit code 2, an unreachable server is exit code 1. (Being an
//! integration test of this package, it also makes `cargo test` build the
//! `freepush` binary that the end-to-end tests run.)

use std::process::{Command, Output};

fn freepush(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_freepush"))
        .args(args)
        .output()
        .expect("run freepush")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).trim().to_string()
}

#[test]
fn bad_flags_are_one_line_and_exit_2() {
    for args in [
        &["demo", "--bogus"][..],
        &["demo", "--goal-distance", "-1"],
        &["demo", "--time-limit", "nan"],
        &["demo", "--seed", "3"],
        &["load", "--sessions", "0"],
        &["load", "--duration", "100000"],
        &["load", "--rate", "0"],
        &["nonsense"],
    ] {
        let out = freepush(args);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", stderr(&out));
        let err = stderr(&out);
        assert_eq!(err.lines().count(), 1, "{args:?}: {err}");
        assert!(err.starts_with("error: "), "{args:?}: {err}");
    }
}

#[test]
fn a_missing_flag_is_named() {
    let out = freepush(&["demo", "--seed", "3"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("--realistic"), "{}", stderr(&out));
}

#[test]
fn load_refuses_remote_servers() {
    let out = freepush(&["load", "--server", "10.0.0.1:50051", "--duration", "1"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("loopback"), "{}", stderr(&out));
}

#[test]
fn unreachable_server_is_exit_1() {
    // Nothing listens on port 1.
    let out = freepush(&[
        "health",
        "--server",
        "127.0.0.1:1",
        "--connect-timeout-s",
        "2",
    ]);
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    assert!(stderr(&out).contains("cannot connect"), "{}", stderr(&out));
    let out = freepush(&["stats", "--server", "http://127.0.0.1:1", "--retries", "0"]);
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
}

#[test]
fn help_and_version_exit_0() {
    let out = freepush(&["--help"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for cmd in ["demo", "plan", "simulate", "stats", "health", "load"] {
        assert!(text.contains(cmd), "{text}");
    }
    assert!(freepush(&["--version"]).status.success());
}
