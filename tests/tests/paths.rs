//! Path goals end to end: a session given a path (in its config, or by a
//! path message in the middle of a session) follows it over gRPC and its
//! replies report the progress along the path and the box's lateral
//! error; invalid paths are INVALID_ARGUMENT naming the field.

use freepush_client::closed_loop::{self, LoopOptions};
use freepush_client::config::{self, SessionConfigBuilder};
use freepush_client::pb;
use freepush_config::path::Shape;
use freepush_e2e::{
    assert_invalid_argument, deadline_config, effective, goal_msg, model_plant, observe,
    session_config, Server, Stream,
};
use freepush_plant::Plant;
use pb::control_request::Msg;

/// The quarter circle (radius 1.5 m) from the box's start.
fn quarter_circle(config: &pb::Config) -> Vec<[f64; 2]> {
    let plant = model_plant(config);
    Shape::QuarterCircle.points(plant.object_pose())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_path_session_follows_the_path_and_reports_its_progress() {
    let server = Server::start(&["--workers", "1"]);
    let client = server.client().await;
    // A generous budget: the outcome must not depend on the machine's load.
    let config = deadline_config(500.0);
    let points = quarter_circle(&config);
    let path = config::path(&points, Some(0.15));
    let checked = freepush_config::convert::path(&path, &effective(&config)).unwrap();
    let mut session = client
        .session(
            SessionConfigBuilder::new(0.0, 0.0)
                .config(config.clone())
                .path(path)
                .session_name("e2e path")
                .build(),
        )
        .await
        .expect("open a session");
    let mut plant = model_plant(&config);
    let options = LoopOptions {
        time_limit: 40.0,
        tolerance: 0.05,
        ..Default::default()
    };
    let out = closed_loop::run_path(&mut session, &mut plant, &checked, options, |_| {})
        .await
        .expect("closed loop");
    session.finish().await.expect("clean end");
    let (rmse, max) = out.lateral_error().expect("a path run");
    eprintln!(
        "reached={} t={:.1} s steps={} lateral rmse {rmse:.3} m max {max:.3} m",
        out.reached,
        out.sim_time,
        out.steps.len()
    );
    assert!(out.reached, "end not reached: {:.3} m", out.final_error);
    assert!(max < 0.15, "lateral error up to {max:.3} m");
    // Progress only grows, and progress + remaining is the path's length.
    let mut last = 0.0;
    for s in &out.steps {
        let r = &s.reply;
        assert!(r.path_progress >= last, "{r:?}");
        last = r.path_progress;
        assert!(
            (r.path_progress + r.path_remaining - checked.length()).abs() < 1e-9,
            "{r:?}"
        );
        // The server's lateral error is judged on the observed box, which
        // is the true one on this plant.
        let truth = s.lateral_error.unwrap();
        assert!((r.lateral_error - truth).abs() < 1e-9, "{r:?} vs {truth}");
    }
    assert!(
        last > checked.length() - 0.1,
        "progress {last:.3} of {:.3} m",
        checked.length()
    );
    // The box took the path's time at its speed, give or take the start.
    let at_speed = checked.length() / checked.speed();
    assert!(
        out.sim_time > 0.8 * at_speed && out.sim_time < 1.6 * at_speed,
        "{:.1} s for a path of {at_speed:.1} s at its speed",
        out.sim_time
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_path_message_turns_a_goal_session_into_a_path_session() {
    let server = Server::start(&["--workers", "1"]);
    let mut grpc = server.grpc().await;
    let config = deadline_config(500.0);
    let mut stream = Stream::session(
        &mut grpc,
        session_config(&config, goal_msg([1.5, 0.0, 0.0]), "e2e goal then path"),
    )
    .await
    .unwrap();
    let mut plant = model_plant(&config);
    let mut replies = Vec::new();
    let mut observed = [0.0; 3];
    for k in 0..30u64 {
        if k == 10 {
            let points = quarter_circle(&config);
            stream
                .send(Msg::Path(config::path(&points, Some(0.15))))
                .await;
        }
        observed = plant.object_pose();
        stream.send(Msg::Observation(observe(&plant, k))).await;
        let reply = stream.next().await.unwrap().expect("a reply");
        plant.step(reply.v, reply.omega);
        replies.push(reply);
    }
    // Pose-goal replies carry no path figures; the path replies do, and
    // the box moves along it.
    assert!(replies[..10]
        .iter()
        .all(|r| r.path_progress == 0.0 && r.path_remaining == 0.0));
    let last = replies.last().unwrap();
    assert!(last.path_remaining > 0.0, "{last:?}");
    assert!(last.path_progress > 0.1, "{last:?}");
    assert!(last.lateral_error < 0.1, "{last:?}");
    assert_eq!(last.source, pb::CommandSource::Plan as i32, "{last:?}");
    // The goal distance of a path session is to the path's end.
    let end = *quarter_circle(&config).last().unwrap();
    let to_end = (end[0] - observed[0]).hypot(end[1] - observed[1]);
    assert!((last.goal_distance - to_end).abs() < 1e-9, "{last:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invalid_paths_are_refused_naming_the_field() {
    let server = Server::start(&["--workers", "1"]);
    let mut grpc = server.grpc().await;
    let config = deadline_config(500.0);
    let good = || config::path(&[[0.5, 0.0], [1.0, 0.0], [1.5, 0.2]], None);
    let mut nan = good();
    nan.points[1].x = f64::NAN;
    let mut repeated = good();
    repeated.points[2] = repeated.points[1];
    let too_fast = pb::Path {
        speed: Some(1.0),
        ..good()
    };
    let too_many = config::path(
        &(0..=freepush_config::path::MAX_PATH_POINTS)
            .map(|i| [i as f64 * 0.01, 0.0])
            .collect::<Vec<_>>(),
        None,
    );
    let one = config::path(&[[0.5, 0.0]], None);
    // A 0.2 m radius: tighter than the 0.267 m the robot can push round.
    let tight = config::path(
        &freepush_config::path::BoxPath::along_arcs([0.5, 0.0, 0.0], &[(5.0, 0.6)]),
        None,
    );
    let cases = [
        (nan, "path.points[1].x"),
        (repeated, "path.points[2]"),
        (too_fast, "path.speed"),
        (too_many, "path.points"),
        (one, "path.points"),
        (tight, "path.points"),
    ];
    for (path, field) in &cases {
        // In the session config …
        let mut stream = Stream::session(
            &mut grpc,
            pb::SessionConfig {
                config: Some(config.clone()),
                path: Some(path.clone()),
                ..Default::default()
            },
        )
        .await
        .unwrap();
        let status = stream.next().await.expect_err("refused");
        assert_invalid_argument(&format!("config {field}"), &status, field);
        // … and in the middle of a session.
        let mut stream = Stream::session(
            &mut grpc,
            session_config(&config, goal_msg([1.5, 0.0, 0.0]), "e2e bad path"),
        )
        .await
        .unwrap();
        stream.send(Msg::Path(path.clone())).await;
        let status = loop {
            match stream.next().await {
                Err(s) => break s,
                Ok(Some(_)) => continue,
                Ok(None) => panic!("{field}: the stream ended without a status"),
            }
        };
        assert_invalid_argument(&format!("message {field}"), &status, field);
    }
    // Both a goal and a path.
    let mut stream = Stream::session(
        &mut grpc,
        pb::SessionConfig {
            path: Some(good()),
            ..session_config(&config, goal_msg([1.5, 0.0, 0.0]), "e2e both")
        },
    )
    .await
    .unwrap();
    let status = stream.next().await.expect_err("refused");
    assert_invalid_argument("goal and path", &status, "path");
}
