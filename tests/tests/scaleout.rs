//! Scale-out past one box: `freepush load` given two servers, the first
//! full after two sessions (`--max-sessions 2`), places every robot on one
//! of them: those the first refuses with RESOURCE_EXHAUSTED go to the
//! second, with their configuration, goal and first observation sent again.

use std::process::Command;

use freepush_e2e::{cli_binary, Server};

#[test]
fn robots_refused_by_a_full_server_are_placed_on_the_next() {
    let full = Server::start(&["--workers", "1", "--max-sessions", "2"]);
    let other = Server::start(&["--workers", "2"]);
    let servers = format!("{},{}", full.address(), other.address());
    let out = Command::new(cli_binary())
        .args([
            "load",
            "--server",
            &servers,
            "--sessions",
            "6",
            "--duration",
            "4",
            "--json",
        ])
        .output()
        .expect("run freepush load");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}\n{text}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_str(&text).expect("a JSON report");
    eprintln!(
        "admitted {} per server {} misses {} of {} replies, errors {}",
        report["admitted"],
        report["admitted_per_server"],
        report["deadline_misses"],
        report["replies"],
        report["error_messages"]
    );
    assert_eq!(report["refused"], 0, "{report:#}");
    assert_eq!(report["errors"], 0, "{report:#}");
    assert_eq!(report["admitted"], 6, "{report:#}");
    // Robots 0, 2, 4 start on the full server: it takes two of them.
    assert_eq!(
        report["admitted_per_server"],
        serde_json::json!([2, 4]),
        "{report:#}"
    );
    for robot in report["robots"].as_array().unwrap() {
        assert!(robot["replies"].as_u64().unwrap() > 10, "{robot}");
    }
}
