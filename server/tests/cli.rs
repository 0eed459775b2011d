//! The offline subcommands as a script would use them: JSON on stdin,
//! JSON on stdout, one-line errors with exit code 2.

use std::io::Write;
use std::process::{Command, Output, Stdio};

use freepush_model::{Model, ObjectParams, RobotParams};

fn run(args: &[&str], stdin: &str) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_freepush-server"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start freepush-server");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.as_bytes())
        .unwrap();
    child.wait_with_output().unwrap()
}

fn json(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "exit {:?}: {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("JSON on stdout")
}

#[test]
fn simulate_matches_the_exact_flow_to_1e_8() {
    let x0 = [0.0, 0.0, 0.1, 0.1, 0.05, 0.05, 0.02, 0.0, 0.0];
    let u = [[0.2, 0.1], [0.1, -0.3], [-0.2, 0.4], [0.0, 0.0]];
    let input = serde_json::json!({"x0": x0, "u": u, "dt": 0.1}).to_string();
    let v = json(&run(&["simulate"], &input));
    let xs = v["x"].as_array().unwrap();
    assert_eq!(xs.len(), u.len());
    // Reference: the exact flow approximated by RK4 with 20 000 steps per
    // control (error ~1e-17 per unit time).
    let model = Model::new(RobotParams::default(), ObjectParams::default());
    let mut x = x0;
    for (k, uk) in u.iter().enumerate() {
        x = model.rk4(&x, uk, 0.1, 20_000);
        for i in 0..9 {
            let got = xs[k][i].as_f64().unwrap();
            assert!((got - x[i]).abs() < 1e-8, "x[{k}][{i}] = {got} vs {}", x[i]);
        }
    }
}

#[test]
fn plan_returns_a_command_and_the_whole_plan() {
    let input = r#"{"config": {"mpc": {"horizon": 20, "deadline_ms": 5000}},
                    "state": [0,0,0,0,0,0,0,0,0], "goal": [1.5, 0.2, 0]}"#;
    let v = json(&run(&["plan"], input));
    assert!(
        matches!(
            v["status"].as_str(),
            Some("converged" | "acceptable" | "truncated")
        ),
        "{v}"
    );
    assert_eq!(v["plan"]["x"].as_array().unwrap().len(), 21);
    assert_eq!(v["plan"]["u"].as_array().unwrap().len(), 20);
    let vel = v["v"].as_f64().unwrap();
    assert!(vel > 0.0 && vel <= 0.3 + 1e-9, "v = {vel}");
    assert_eq!(v["v"], v["plan"]["x"][1][3]);
}

#[test]
fn bad_input_is_one_line_naming_the_field_with_exit_code_2() {
    let cases = [
        (
            vec!["plan"],
            r#"{"state": [0,0,0,0,0,0,0,0,0], "goal": [1,0,0], "config": {"mpc": {"horizon": 1}}}"#,
            "config.mpc.horizon",
        ),
        (
            vec!["plan"],
            r#"{"state": [0,0,0], "goal": [1,0,0]}"#,
            "state",
        ),
        (
            vec!["plan"],
            r#"{"state": [0,0,0,0,0,0,0,0,0], "goal": [1,0,0], "config": {"object": {"colour": 1}}}"#,
            "config.object",
        ),
        (
            vec!["simulate"],
            r#"{"x0": [0,0,0,0,0,0,0,0,0], "u": [[0,0]], "dt": 0}"#,
            "dt",
        ),
        (
            vec!["simulate"],
            r#"{"x0": [0,0,0,0,0,0,0,0,0], "u": [[0,0]], "config": {"robot": {"radius": -1}}}"#,
            "config.robot.radius",
        ),
        (vec!["simulate"], "not json", "invalid input"),
    ];
    for (args, input, field) in cases {
        let out = run(&args, input);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?} {input}: {err}");
        assert_eq!(err.lines().count(), 1, "one line: {err}");
        assert!(err.contains(field), "`{err}` should name {field}");
        assert!(out.stdout.is_empty());
    }
}

/// `bench` arguments for straight_1.5m on the model plant's nominal row.
const STRAIGHT: [&str; 6] = [
    "--scenario",
    "straight_1.5m",
    "--plant",
    "model",
    "--rows",
    "nominal",
];

/// `bench --json` of [`STRAIGHT`], with `extra` arguments.
fn bench_straight(extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["bench", "--json"];
    args.extend_from_slice(&STRAIGHT);
    args.extend_from_slice(extra);
    json(&run(&args, ""))
}

#[test]
fn bench_json_reports_every_field() {
    let v = bench_straight(&[]);
    assert_eq!(v["scenarios"].as_array().unwrap().len(), 1);
    let s = &v["scenarios"][0];
    assert_eq!(s["name"], "straight_1.5m");
    assert_eq!(
        (&s["plant"], &s["rows"]),
        (&"model".into(), &"nominal".into())
    );
    assert_eq!(s["reached"], true);
    let ratio = s["time_ratio"].as_f64().unwrap();
    let expected = s["sim_time_s"].as_f64().unwrap() / (1.5 / 0.3);
    assert!((ratio - expected).abs() < 1e-9, "{ratio} vs {expected}");
    assert!(s["max_server_time_ms"].as_f64().unwrap() >= s["solve_ms"]["max"].as_f64().unwrap());
    assert!(s["final_error_m"].as_f64().unwrap() <= 0.05);
    for key in ["p50", "p90", "p99", "max"] {
        assert!(s["solve_ms"][key].as_f64().unwrap() > 0.0, "{key}");
    }
    assert!(s["iterations"]["max"].as_f64().unwrap() >= s["iterations"]["p50"].as_f64().unwrap());
    assert!(v["cold_solve_ms"].as_f64().unwrap() > 0.0);
}

#[test]
fn bench_summarises_each_row_set_over_the_pose_goals_within_60_degrees() {
    // A straight goal counts; one 90° beside the box does not.
    let v = bench_straight(&["--scenario", "sideways_0.6m_left"]);
    let scenarios = v["scenarios"].as_array().unwrap();
    let bearings: Vec<f64> = scenarios
        .iter()
        .map(|s| s["bearing_deg"].as_f64().unwrap())
        .collect();
    assert!(
        bearings[0].abs() < 1e-9 && (bearings[1] - 90.0).abs() < 1e-9,
        "{bearings:?}"
    );
    let straight = &scenarios[0];
    let summaries = v["summaries"].as_array().unwrap();
    assert_eq!(summaries.len(), 1, "{summaries:?}");
    let s = &summaries[0];
    assert_eq!(
        (&s["plant"], &s["rows"], &s["mode"]),
        (&"model".into(), &"nominal".into(), &"free".into())
    );
    assert_eq!((&s["scenarios"], &s["reached"]), (&1.into(), &1.into()));
    assert_eq!(s["median_time_ratio"], straight["time_ratio"]);
    assert_eq!(s["max_time_ratio"], straight["time_ratio"]);
    assert_eq!(s["reroutes"], straight["reroutes"]);
    assert_eq!(s["max_server_time_ms"], straight["max_server_time_ms"]);
    // The table says the same in a line of its own.
    let mut args = vec!["bench"];
    args.extend_from_slice(&STRAIGHT);
    let out = run(&args, "");
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(
        table.contains("model nominal free: 1/1 reached, time ratio median"),
        "{table}"
    );
}

#[test]
fn bench_trace_has_one_line_per_step_that_agrees_with_the_report() {
    let dir = std::env::temp_dir().join(format!("freepush-trace-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("trace.jsonl");
    let v = bench_straight(&["--trace", path.to_str().unwrap()]);
    let s = &v["scenarios"][0];
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    let steps: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
        .collect();
    assert_eq!(steps.len() as u64, s["solves"].as_u64().unwrap());
    let iterations: u64 = steps
        .iter()
        .map(|r| r["iterations"].as_u64().unwrap())
        .sum();
    assert!(iterations > 0);
    assert_eq!(steps[0]["t"], 0.0);
    assert_eq!(steps[0]["scenario"], "straight_1.5m");
    assert_eq!(steps[0]["state"].as_array().unwrap().len(), 9);
    // The report's slowest warm step is in the trace.
    let slowest = steps[1..]
        .iter()
        .map(|r| r["solve_ms"].as_f64().unwrap())
        .fold(0.0, f64::max);
    let max = s["solve_ms"]["max"].as_f64().unwrap();
    assert!((slowest - max).abs() < 0.01, "{slowest} vs {max}");
    let last = steps.last().unwrap();
    assert!(last["t"].as_f64().unwrap() < s["sim_time_s"].as_f64().unwrap());
}

#[test]
fn bench_trace_to_an_unwritable_path_is_a_clear_error() {
    let out = run(
        &[
            "bench",
            "--scenario",
            "straight_1.5m",
            "--trace",
            "/nonexistent-dir/trace.jsonl",
        ],
        "",
    );
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--trace /nonexistent-dir/trace.jsonl"),
        "{err}"
    );
}

#[test]
fn bench_draws_report_each_scenario_over_the_draws_median_and_worst() {
    let v = json(&run(
        &[
            "bench",
            "--json",
            "--scenario",
            "straight_1.5m",
            "--plant",
            "model",
            "--rows",
            "realistic",
            "--draws",
            "2",
        ],
        "",
    ));
    let scenarios = v["scenarios"].as_array().unwrap();
    let seeds: Vec<_> = scenarios
        .iter()
        .map(|s| s["seed"].as_u64().unwrap())
        .collect();
    assert_eq!(seeds, [0, 100]);
    assert_eq!(v["draws"], 2);
    let groups = v["over_draws"].as_array().unwrap();
    assert_eq!(groups.len(), 1, "{groups:?}");
    let s = &groups[0]["per_scenario"][0];
    assert_eq!(
        (&s["name"], &s["draws"]),
        (&"straight_1.5m".into(), &2.into())
    );
    let ratios: Vec<f64> = scenarios
        .iter()
        .filter(|s| s["reached"] == true)
        .map(|s| s["time_ratio"].as_f64().unwrap())
        .collect();
    // The straight push arrives on the model plant whatever the draw.
    assert_eq!(ratios.len(), 2, "{scenarios:?}");
    assert_eq!(s["reached"], 2);
    let worst = ratios[0].max(ratios[1]);
    let median = 0.5 * (ratios[0] + ratios[1]);
    assert!((s["time_ratio"]["worst"].as_f64().unwrap() - worst).abs() < 1e-12);
    assert!((s["time_ratio"]["median"].as_f64().unwrap() - median).abs() < 1e-12);
}

#[test]
fn a_bad_tuning_file_is_refused_naming_the_field() {
    let path = std::env::temp_dir().join(format!("freepush-tuning-{}.json", std::process::id()));
    std::fs::write(&path, r#"{"calm": {"look": -1}}"#).unwrap();
    let out = run(
        &[
            "bench",
            "--tuning",
            path.to_str().unwrap(),
            "--scenario",
            "straight_1.5m",
        ],
        "",
    );
    let _ = std::fs::remove_file(&path);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("tuning.calm.look"), "{err}");
}
