//! The service around the MPC, end to end: gRPC health and reflection
//! answer; Plan is the in-process cold solve and Simulate the model's
//! accurate integrator; statistics; and the `freepush` command line
//! (`health`, `demo`, `plan`, `simulate`, `stats`, bad flags) against the
//! real server.

use std::process::{Command, Output, Stdio};
use std::time::Duration;

use freepush_client::{pb, ServingStatus};
use freepush_e2e::{
    cli_binary, deadline_config, effective_config, goal_msg, offline_plan, Server, GOAL,
};
use freepush_model::State;
use tonic_reflection::pb::v1 as refl;

async fn run_cli(args: Vec<String>, stdin: Option<&'static str>) -> Output {
    tokio::task::spawn_blocking(move || {
        let mut cmd = Command::new(cli_binary());
        cmd.args(&args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .stdin(if stdin.is_some() {
                Stdio::piped()
            } else {
                Stdio::null()
            });
        let mut child = cmd.spawn().expect("run freepush");
        if let Some(text) = stdin {
            use std::io::Write;
            child
                .stdin
                .take()
                .unwrap()
                .write_all(text.as_bytes())
                .unwrap();
        }
        child.wait_with_output().expect("freepush output")
    })
    .await
    .unwrap()
}

fn show(what: &str, out: &Output) -> String {
    format!(
        "{what}: {}\n--- stdout ---\n{}\n--- stderr ---\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn args(list: &[&str]) -> Vec<String> {
    list.iter().map(|s| s.to_string()).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_and_reflection_answer() {
    let server = Server::start(&[]);
    let client = server.client().await;
    assert_eq!(client.health("").await.unwrap(), ServingStatus::Serving);
    assert_eq!(
        client.health("freepush.v1.FreePush").await.unwrap(),
        ServingStatus::Serving
    );
    let unknown = client.health("no.such.Service").await.unwrap_err();
    assert_eq!(unknown.code(), Some(tonic::Code::NotFound), "{unknown}");

    // Reflection v1: list the services, then fetch the FreePush descriptor.
    let mut reflection =
        refl::server_reflection_client::ServerReflectionClient::new(client.channel());
    let requests = vec![
        refl::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(
                refl::server_reflection_request::MessageRequest::ListServices(String::new()),
            ),
        },
        refl::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(
                refl::server_reflection_request::MessageRequest::FileContainingSymbol(
                    "freepush.v1.FreePush".into(),
                ),
            ),
        },
    ];
    let mut replies = reflection
        .server_reflection_info(tokio_stream::iter(requests))
        .await
        .expect("reflection call")
        .into_inner();
    let first = replies.message().await.unwrap().expect("list reply");
    let names: Vec<String> = match first.message_response {
        Some(refl::server_reflection_response::MessageResponse::ListServicesResponse(l)) => {
            l.service.into_iter().map(|s| s.name).collect()
        }
        other => panic!("unexpected reflection reply {other:?}"),
    };
    eprintln!("reflection lists {names:?}");
    assert!(
        names.iter().any(|n| n == "freepush.v1.FreePush"),
        "{names:?}"
    );
    assert!(
        names.iter().any(|n| n == "grpc.health.v1.Health"),
        "{names:?}"
    );
    let second = replies.message().await.unwrap().expect("file reply");
    match second.message_response {
        Some(refl::server_reflection_response::MessageResponse::FileDescriptorResponse(f)) => {
            assert!(!f.file_descriptor_proto.is_empty());
            let bytes = &f.file_descriptor_proto[0];
            let text = String::from_utf8_lossy(bytes);
            assert!(
                text.contains("freepush/v1/freepush.proto"),
                "descriptor of another file"
            );
        }
        other => panic!("unexpected reflection reply {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plan_is_the_in_process_cold_solve_and_simulate_the_model_integrator() {
    let server = Server::start(&["--workers", "2"]);
    let mut grpc = server.grpc().await;

    // Plan: the same as `freepush-server plan`, the controller in process.
    let state: State = [0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.05, 0.0, 0.0];
    let reply = grpc
        .plan(pb::PlanRequest {
            config: Some(deadline_config(1000.0)),
            state: Some(pb::State {
                values: state.to_vec(),
            }),
            goal: Some(goal_msg(GOAL)),
        })
        .await
        .unwrap()
        .into_inner();
    let cold = offline_plan(&deadline_config(1000.0), &state, GOAL).await;
    assert_eq!(
        (reply.v, reply.omega),
        (cold.v, cold.omega),
        "{:?}",
        cold.json
    );
    // A usable plan (the tracking problem of a route can stop at Ipopt's
    // acceptable level, a cold start at its budget), the same as in process.
    let solved = [
        pb::SolveStatus::Converged,
        pb::SolveStatus::Acceptable,
        pb::SolveStatus::Truncated,
    ];
    assert!(
        solved.iter().any(|s| *s as i32 == reply.status),
        "{reply:?}"
    );
    let status = pb::SolveStatus::try_from(reply.status).unwrap();
    let name = match status {
        pb::SolveStatus::Converged => "converged",
        pb::SolveStatus::Truncated => "truncated",
        _ => "acceptable",
    };
    assert_eq!(cold.json["status"], name, "{:?}", cold.json);
    let n = effective_config(1000.0).mpc.horizon;
    assert_eq!(reply.plan.unwrap().states.len(), n + 1);
    assert!(reply.cost.is_finite());

    // Simulate: exactly the model's accurate integrator.
    let controls = [[0.2, 0.0], [0.1, 0.3], [0.0, -0.2]];
    let reply = grpc
        .simulate(pb::SimulateRequest {
            config: None,
            x0: Some(pb::State {
                values: state.to_vec(),
            }),
            controls: controls
                .iter()
                .map(|u| pb::ControlInput { a: u[0], xi: u[1] })
                .collect(),
            dt: 0.1,
        })
        .await
        .unwrap()
        .into_inner();
    let model = freepush_config::Config::default().model();
    let expected = model.simulate(&state, &controls, 0.1);
    assert_eq!(reply.states.len(), 3);
    for (want, got) in expected.iter().zip(&reply.states) {
        assert_eq!(got.values, want.to_vec());
    }

    // The plan counts as a solve, the simulation does not; no session.
    let stats = grpc
        .get_stats(pb::StatsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(stats.active_sessions, 0);
    assert_eq!(stats.total_sessions, 0);
    assert_eq!(stats.solves, 1, "{stats:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn command_line_against_the_real_server() {
    // A budget that a loaded test machine cannot miss: the test is about
    // the command line, not about timing (a cold `plan` once hit 50 ms).
    let server = Server::start(&["--default-deadline-ms", "2000"]);
    let addr = server.address().to_string();
    // Without the scheme too.
    let bare = addr.trim_start_matches("http://").to_string();

    let out = run_cli(args(&["health", "--server", &bare]), None).await;
    assert!(out.status.success(), "{}", show("health", &out));
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "SERVING");

    let svg = std::env::temp_dir().join(format!("freepush-e2e-{}.svg", std::process::id()));
    let out = run_cli(
        args(&[
            "demo",
            "--server",
            &addr,
            "--goal-distance",
            "0.4",
            "--goal-bearing-deg",
            "0",
            "--time-limit",
            "30",
            "--svg",
            svg.to_str().unwrap(),
        ]),
        None,
    )
    .await;
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{}", show("demo", &out));
    assert!(text.contains("REACHED"), "{text}");
    assert!(text.contains("round trip: p50"), "{text}");
    assert!(text.contains("t =   1.0 s"), "{text}");
    let picture = std::fs::read_to_string(&svg).expect("the SVG was written");
    assert!(picture.starts_with("<svg") && picture.contains("</svg>"));
    let _ = std::fs::remove_file(&svg);

    let out = run_cli(
        args(&[
            "plan",
            "--server",
            &addr,
            "--goal-distance",
            "1",
            "--goal-bearing-deg",
            "0",
        ]),
        None,
    )
    .await;
    assert!(out.status.success(), "{}", show("plan", &out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("plan prints JSON");
    assert!(v["v"].is_number() && v["omega"].is_number(), "{v}");
    assert!(
        v["plan"]["x"].as_array().is_some_and(|x| !x.is_empty()),
        "{v}"
    );

    let out = run_cli(
        args(&["simulate", "--server", &addr]),
        Some(r#"{"x0": [0,0,0,0,0,0,0,0,0], "u": [[0.5, 0], [0.5, 0], [0, 0]], "dt": 0.1}"#),
    )
    .await;
    assert!(out.status.success(), "{}", show("simulate", &out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("simulate prints JSON");
    let x = v["x"].as_array().expect("x");
    assert_eq!(x.len(), 3);
    assert_eq!(x[0].as_array().unwrap().len(), 9);
    // v_r after 0.1 s at 0.5 m/s².
    assert!((x[0][3].as_f64().unwrap() - 0.05).abs() < 1e-9, "{v}");

    let out = run_cli(
        args(&["simulate", "--server", &addr]),
        Some(r#"{"x0": [0,0,0,0,0,0,0,0], "u": [[0.5, 0]]}"#),
    )
    .await;
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        show("simulate 8 values", &out)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("x0"));

    let out = run_cli(args(&["stats", "--server", &addr]), None).await;
    assert!(out.status.success(), "{}", show("stats", &out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("stats prints JSON");
    assert!(v["total_sessions"].as_u64().unwrap() >= 1, "{v}");
    assert!(v["solves"].as_u64().unwrap() >= 1, "{v}");

    let out = run_cli(args(&["demo", "--goal-distance", "far"]), None).await;
    assert_eq!(out.status.code(), Some(2), "{}", show("bad flag", &out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    assert!(err.contains("--goal-distance"), "{err}");

    // Nothing listens on port 1: not healthy.
    let out = run_cli(
        args(&[
            "health",
            "--server",
            "127.0.0.1:1",
            "--connect-timeout-s",
            "2",
        ]),
        None,
    )
    .await;
    assert_eq!(
        out.status.code(),
        Some(1),
        "{}",
        show("health of nothing", &out)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demo_starts_and_stops_its_own_server() {
    // `freepush demo` without --server finds freepush-server next to itself.
    let out = tokio::time::timeout(
        Duration::from_secs(120),
        run_cli(
            args(&[
                "demo",
                "--goal-distance",
                "0.3",
                "--goal-bearing-deg",
                "0",
                "--quiet",
                "--no-svg",
            ]),
            None,
        ),
    )
    .await
    .expect("demo finished");
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{}", show("local demo", &out));
    assert!(
        text.contains("(local)") && text.contains("REACHED"),
        "{text}"
    );
    // The local server is gone: the address it printed refuses connections.
    let port: u16 = text
        .split("http://127.0.0.1:")
        .nth(1)
        .and_then(|s| s.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|p| p.parse().ok())
        .expect("the demo names its local server");
    assert!(
        std::net::TcpStream::connect(("127.0.0.1", port)).is_err(),
        "the local server on port {port} still accepts connections"
    );
}
