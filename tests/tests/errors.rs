//! Bad input end to end: each refusal carries its documented gRPC code
//! (INVALID_ARGUMENT naming the field, FAILED_PRECONDITION for an
//! observation before the config, a refusal for an oversized message),
//! and the server keeps serving afterwards.

use freepush_client::config::ConfigBuilder;
use freepush_client::plant::Plant;
use freepush_client::{config, pb, Error};
use freepush_e2e::{session_config, Server};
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

fn check(what: &str, err: Error, code: Code, field: &str) {
    assert_eq!(err.code(), Some(code), "{what}: {err}");
    let message = err.message().unwrap_or_default();
    assert!(
        message.starts_with(field) && message.contains(field),
        "{what}: the message should name `{field}`: {message}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_inputs_get_their_documented_status_and_the_server_keeps_serving() {
    let server = Server::start(&[]);
    let client = server.client().await;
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
            "state",
        ),
    ];
    for (what, request, field) in cases {
        let err = client.plan(request).await.expect_err(what);
        eprintln!("Plan {what}: {err}");
        check(what, err, Code::InvalidArgument, field);
    }

    // Simulate with dt 0.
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

    // Control: a bad session config is refused on the stream.
    for (what, cfg, field) in [
        (
            "session horizon 1",
            mpc(|m| m.horizon(1)),
            "config.mpc.horizon",
        ),
        ("session q with 2 elements", q2.clone(), "config.mpc.q"),
    ] {
        let model = config::model(&pb::Config::default());
        let plant = Plant::at_origin(model, 0.1);
        let result = match client.session(session_config(&cfg, goal(), what)).await {
            Err(e) => Err(e),
            Ok(mut s) => {
                s.set_reconnect(false);
                s.step(plant.observation(0)).await
            }
        };
        let err = result.expect_err(what);
        eprintln!("Control {what}: {err}");
        check(what, err, Code::InvalidArgument, field);
    }

    // Control: an observation before the config.
    {
        let model = config::model(&pb::Config::default());
        let plant = Plant::at_origin(model, 0.1);
        let first = pb::ControlRequest {
            msg: Some(pb::control_request::Msg::Observation(plant.observation(0))),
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

    // Still serving: a plan succeeds, and so does a session.
    let reply = client
        .plan(plan(pb::Config::default(), zeros()))
        .await
        .expect("plan after the bad inputs");
    assert!(reply.v.is_finite() && reply.omega.is_finite());
    let status = freepush_client::json::status_name(reply.status);
    assert!(
        matches!(status, "converged" | "acceptable" | "deadline_reached"),
        "{status}"
    );
    let model = config::model(&pb::Config::default());
    let plant = Plant::at_origin(model, 0.1);
    let mut s = client
        .session(session_config(
            &pb::Config::default(),
            goal(),
            "after the errors",
        ))
        .await
        .unwrap();
    let reply = s
        .step(plant.observation(0))
        .await
        .expect("a session still works");
    assert_eq!(reply.seq, 0);
    s.finish().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_beyond_the_limit_are_refused_with_resource_exhausted() {
    let server = Server::start(&["--max-sessions", "1"]);
    let client = server.client().await;
    let model = config::model(&pb::Config::default());
    let plant = Plant::at_origin(model, 0.1);
    let cfg = pb::Config::default();
    let mut one = client
        .session(session_config(&cfg, goal(), "one"))
        .await
        .unwrap();
    one.step(plant.observation(0)).await.unwrap();
    let err = match client.session(session_config(&cfg, goal(), "two")).await {
        Err(e) => e,
        Ok(mut s) => {
            s.set_reconnect(false);
            s.step(plant.observation(0))
                .await
                .expect_err("a second session")
        }
    };
    assert_eq!(err.code(), Some(Code::ResourceExhausted), "{err}");
    one.finish().await.unwrap();
    // The place is free again.
    let mut again = client
        .session(session_config(&cfg, goal(), "three"))
        .await
        .unwrap();
    let mut ok = false;
    for _ in 0..50 {
        match again.step(plant.observation(0)).await {
            Ok(_) => {
                ok = true;
                break;
            }
            Err(e) if e.code() == Some(Code::ResourceExhausted) => {
                tokio::time::sleep(std::time::Duration::from_millis(20)).await;
                again = client
                    .session(session_config(&cfg, goal(), "three"))
                    .await
                    .unwrap();
            }
            Err(e) => panic!("{e}"),
        }
    }
    assert!(ok, "the session place was not freed");
}
