//! Bad input and limits end to end: each refusal carries its documented
//! gRPC code (INVALID_ARGUMENT naming the field, with a `BadRequest`
//! detail, FAILED_PRECONDITION for an observation before the config,
//! RESOURCE_EXHAUSTED beyond `--max-sessions`, a refusal for a message
//! over the 1 MiB default or `--max-message-bytes`), extreme but finite
//! values are answered without a crash, the server keeps serving
//! afterwards, and its Prometheus metrics count what happened.

use std::time::Duration;

use freepush_client::config::ConfigBuilder;
use freepush_client::{pb, Error};
use freepush_e2e::{
    assert_invalid_argument, effective_config, eventually, free_port, goal_msg, goal_session,
    lock_step, metrics, model_plant, observation, observe, pose, session_config, Server, Stream,
    START,
};
use pb::control_request::Msg;
use tokio_stream::StreamExt;
use tonic::Code;

fn goal() -> pb::Goal {
    pb::Goal {
        x: 1.5,
        y: 0.0,
        theta: 0.0,
    }
}

fn plan(config: pb::Config, state: Vec<f64>) -> pb::PlanRequest {
    pb::PlanRequest {
        config: Some(config),
        state: Some(pb::State { values: state }),
        goal: Some(goal()),
    }
}

fn zeros() -> Vec<f64> {
    vec![0.0; 9]
}

/// `err` has `code` and a message `field: reason`.
fn check(what: &str, err: Error, code: Code, field: &str) {
    assert_eq!(err.code(), Some(code), "{what}: {err}");
    let message = err.message().unwrap_or_default();
    assert!(
        message.starts_with(&format!("{field}: ")),
        "{what}: the message should name `{field}`: {message}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_inputs_get_their_documented_status_and_the_server_keeps_serving() {
    let server = Server::start(&["--workers", "1"]);
    let client = server.client().await;
    let mut grpc = server.grpc().await;
    let mpc =
        |f: fn(freepush_client::config::MpcBuilder) -> freepush_client::config::MpcBuilder| {
            ConfigBuilder::new().mpc(f).build()
        };
    let q2 = pb::Config {
        mpc: Some(pb::MpcSettings {
            q: vec![1.0, 1.0],
            ..Default::default()
        }),
        ..Default::default()
    };

    // Plan: config fields and the state.
    let cases: Vec<(&str, pb::PlanRequest, &str)> = vec![
        (
            "horizon 1",
            plan(mpc(|m| m.horizon(1)), zeros()),
            "config.mpc.horizon",
        ),
        ("dt 0", plan(mpc(|m| m.dt(0.0)), zeros()), "config.mpc.dt"),
        ("dt 2", plan(mpc(|m| m.dt(2.0)), zeros()), "config.mpc.dt"),
        (
            "negative mass",
            plan(
                ConfigBuilder::new().object(|o| o.mass(-1.5)).build(),
                zeros(),
            ),
            "config.object.mass",
        ),
        (
            "NaN radius",
            plan(
                ConfigBuilder::new().robot(|r| r.radius(f64::NAN)).build(),
                zeros(),
            ),
            "config.robot.radius",
        ),
        (
            "q with 2 elements",
            plan(q2.clone(), zeros()),
            "config.mpc.q",
        ),
        (
            "state with 8 values",
            plan(pb::Config::default(), vec![0.0; 8]),
            "state.values",
        ),
    ];
    for (what, request, field) in cases {
        let err = client.plan(request).await.expect_err(what);
        eprintln!("Plan {what}: {err}");
        check(what, err, Code::InvalidArgument, field);
    }

    // Simulate: the step and the configuration.
    let err = client
        .simulate(pb::SimulateRequest {
            config: None,
            x0: Some(pb::State { values: zeros() }),
            controls: vec![pb::ControlInput { a: 0.1, xi: 0.0 }],
            dt: 0.0,
        })
        .await
        .expect_err("simulate dt 0");
    eprintln!("Simulate dt 0: {err}");
    check("simulate dt 0", err, Code::InvalidArgument, "dt");
    let err = client
        .simulate(pb::SimulateRequest {
            config: Some(ConfigBuilder::new().object(|o| o.mu(-1.0)).build()),
            x0: Some(pb::State { values: zeros() }),
            controls: vec![],
            dt: 0.1,
        })
        .await
        .expect_err("simulate mu -1");
    eprintln!("Simulate mu -1: {err}");
    check(
        "simulate mu -1",
        err,
        Code::InvalidArgument,
        "config.object.mu",
    );

    // Control: a bad session config is refused on the stream, with a
    // BadRequest detail.
    for (what, cfg, field) in [
        (
            "session horizon 1",
            mpc(|m| m.horizon(1)),
            "config.mpc.horizon",
        ),
        ("session q with 2 elements", q2.clone(), "config.mpc.q"),
    ] {
        let mut stream = Stream::session(&mut grpc, session_config(&cfg, goal(), what))
            .await
            .unwrap();
        let model = effective_config(1000.0).model();
        stream
            .send(Msg::Observation(observation(&model, &START, 0.0, 0)))
            .await;
        let status = stream.next().await.expect_err(what);
        eprintln!("Control {what}: {status:?}");
        assert_invalid_argument(what, &status, field);
        if field == "config.mpc.horizon" {
            assert_eq!(
                status.message(),
                "config.mpc.horizon: must be in [2, 200], got 1"
            );
        }
    }

    // Control: a non-finite observation ends the session with INVALID_ARGUMENT.
    {
        let mut stream = Stream::session(&mut grpc, goal_session(50.0, "nan"))
            .await
            .unwrap();
        let model = effective_config(50.0).model();
        let mut o = observation(&model, &START, 0.0, 1);
        o.object = pose([f64::NAN, 0.0, 0.0]);
        stream.send(Msg::Observation(o)).await;
        let status = stream.next().await.expect_err("a NaN observation");
        eprintln!("Control NaN observation: {status:?}");
        assert_invalid_argument("NaN observation", &status, "observation.object.x");
    }

    // Control: an observation before the config.
    {
        let plant = model_plant(&pb::Config::default());
        let first = pb::ControlRequest {
            msg: Some(pb::control_request::Msg::Observation(observe(&plant, 0))),
        };
        let outcome: Result<(), tonic::Status> =
            match client.raw().control(tokio_stream::iter(vec![first])).await {
                Err(status) => Err(status),
                Ok(response) => {
                    let mut replies = response.into_inner();
                    match replies.next().await {
                        Some(Err(status)) => Err(status),
                        other => {
                            panic!("observation before config: expected an error, got {other:?}")
                        }
                    }
                }
            };
        let status = outcome.unwrap_err();
        eprintln!("Control observation before config: {status:?}");
        assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
        assert!(status.message().contains("config"), "{status:?}");
    }

    // A message over the server's 1 MiB limit.
    {
        let huge = plan(pb::Config::default(), vec![0.5; 200_000]); // ~1.6 MB
        let err = client.plan(huge).await.expect_err("oversized plan");
        eprintln!("oversized Plan: {err}");
        assert!(
            matches!(err.code(), Some(Code::ResourceExhausted | Code::OutOfRange)),
            "oversized: {err}"
        );
        let message = err.message().unwrap_or_default();
        assert!(
            message.contains("too large") || message.contains("limit"),
            "{message}"
        );
    }

    // Extreme but finite values are answered (or refused), not crashed on.
    let huge = 1e6;
    let extreme = vec![huge, -huge, huge, huge, -huge, huge, huge, -huge, huge];
    let reply = client
        .plan(pb::PlanRequest {
            config: None,
            state: Some(pb::State {
                values: extreme.clone(),
            }),
            goal: Some(goal_msg([-huge, huge, 0.0])),
        })
        .await;
    eprintln!("extreme plan: {:?}", reply.as_ref().map(|r| r.status));
    let reply = client
        .simulate(pb::SimulateRequest {
            config: None,
            x0: Some(pb::State { values: extreme }),
            controls: vec![pb::ControlInput { a: huge, xi: -huge }; 3],
            dt: 1.0,
        })
        .await;
    eprintln!(
        "extreme simulate: {:?}",
        reply.as_ref().map(|r| r.states.len())
    );

    // Still serving: a plan succeeds, and so does a session, on the same
    // one worker process.
    let reply = client
        .plan(plan(pb::Config::default(), zeros()))
        .await
        .expect("plan after the bad inputs");
    assert!(reply.v.is_finite() && reply.omega.is_finite());
    let status = freepush_client::json::status_name(reply.status);
    assert!(
        matches!(
            status.as_str(),
            "converged" | "acceptable" | "truncated" | "deadline_reached"
        ),
        "{status}"
    );
    let mut s = Stream::session(&mut grpc, goal_session(1000.0, "after the errors"))
        .await
        .unwrap();
    lock_step(&mut s, 2, 1000.0).await;
    assert_eq!(server.workers().len(), 1, "the worker was replaced");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_and_messages_beyond_the_limits_are_refused_and_counted_in_the_metrics() {
    let metrics_address = format!("127.0.0.1:{}", free_port());
    let server = Server::start(&[
        "--workers",
        "1",
        "--max-sessions",
        "1",
        "--max-message-bytes",
        "4096",
        "--metrics-listen",
        &metrics_address,
    ]);
    let client = server.client().await;
    let mut grpc = server.grpc().await;
    let small = |name: &str| pb::SessionConfig {
        include_plan: false, // a plan is larger than 4 KiB
        ..goal_session(1000.0, name)
    };

    // One session; a second one is refused.
    let mut one = Stream::session(&mut grpc, small("one")).await.unwrap();
    lock_step(&mut one, 2, 1000.0).await;
    let err = Stream::refusal(&mut grpc).await;
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    let mut rejected = 1u64;

    // The client ends the first; its place is free again.
    one.close();
    assert!(one.next().await.unwrap().is_none());
    let model = effective_config(1000.0).model();
    let mut freed = false;
    for _ in 0..50 {
        let mut again = Stream::session(&mut grpc, small("three")).await.unwrap();
        again
            .send(Msg::Observation(observation(&model, &START, 0.0, 0)))
            .await;
        match again.next().await {
            Ok(Some(r)) => {
                assert_eq!(r.seq, 0);
                again.close();
                assert!(again.next().await.unwrap().is_none());
                freed = true;
                break;
            }
            Err(e) if e.code() == Code::ResourceExhausted => {
                rejected += 1;
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            other => panic!("{other:?}"),
        }
    }
    assert!(freed, "the session place was not freed");
    assert!(
        eventually(Duration::from_secs(5), || async {
            client.stats().await.unwrap().active_sessions == 0
        })
        .await
    );

    // A message over 4 KiB is refused.
    let mut config = small("big");
    config.session_name = "x".repeat(10_000);
    let mut big = Stream::session(&mut grpc, config).await.unwrap();
    let err = big.next().await.unwrap_err();
    assert!(
        matches!(
            err.code(),
            Code::ResourceExhausted | Code::OutOfRange | Code::Internal
        ),
        "{err:?}"
    );

    // Prometheus text: 2 + 1 solves, the refused sessions.
    let text = metrics(&metrics_address).await;
    assert!(text.starts_with("HTTP/1.1 200 OK"), "{text}");
    assert!(text.contains("\nfreepush_solves_total 3\n"), "{text}");
    assert!(
        text.contains(&format!("\nfreepush_sessions_rejected_total {rejected}\n")),
        "{text}"
    );
    assert!(
        text.contains("freepush_solve_duration_seconds_count 3"),
        "{text}"
    );
    assert!(text.contains("\nfreepush_active_sessions "), "{text}");
    let transport = |what: &str| -> f64 {
        let key = format!("\nfreepush_worker_transport_seconds_{what} ");
        let i = text.find(&key).unwrap_or_else(|| panic!("no {key:?}")) + key.len();
        text[i..]
            .split_whitespace()
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    eprintln!(
        "worker transport overhead: mean {:.1} µs over {} round trips",
        transport("sum") / transport("count") * 1e6,
        transport("count")
    );
}
