//! Admission control end to end: a server with one worker and a low
//! `--target-utilisation` takes Control streams until their demand fills
//! the worker, refuses the next with RESOURCE_EXHAUSTED saying how loaded
//! it is and what the session would need, shows the demand and the
//! worker's utilisation in `GetStats` and `/metrics`, and admits a new
//! session again once one has closed; a fresh server has measured its step
//! cost (the start-up calibration) before it answers. The admitted sessions only ever
//! see observations at their goal (answered without a solve), so that no
//! measured step time changes what a new session is assumed to need.

use std::time::Duration;

use freepush_e2e::{
    effective_config, eventually, free_port, goal_msg, metrics, observation, session_config,
    Server, Stream, GOAL, START,
};
use freepush_proto::v1::free_push_client::FreePushClient;
use freepush_proto::v1::{self as pb, control_request::Msg};
use tonic::transport::Channel;
use tonic::Code;

const TARGET: &str = "0.5";
/// More than can fit: the loop below must find a refusal before this.
const MAX_TRIES: usize = 30;

fn config() -> pb::Config {
    pb::Config {
        mpc: Some(pb::MpcSettings {
            deadline_ms: Some(1000.0),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// The pose of the box at the start: a goal there is reached at once.
fn goal_at_the_box() -> pb::Goal {
    let model = effective_config(1000.0).model();
    goal_msg(model.object_pose(&START))
}

/// Opens a session with its goal at the box and sends one observation:
/// `Ok` with the stream when it is answered (admitted), the status when
/// the stream is refused.
async fn try_session(
    grpc: &mut FreePushClient<Channel>,
    name: &str,
) -> Result<Stream, tonic::Status> {
    let mut s = Stream::session(grpc, session_config(&config(), goal_at_the_box(), name)).await?;
    let model = effective_config(1000.0).model();
    s.send(Msg::Observation(observation(&model, &START, 0.0, 0)))
        .await;
    let reply = s.next().await?.expect("a reply to the observation");
    assert!(reply.goal_reached, "{reply:?}");
    Ok(s)
}

async fn stats(grpc: &mut FreePushClient<Channel>) -> pb::StatsReply {
    grpc.get_stats(pb::StatsRequest {})
        .await
        .expect("GetStats")
        .into_inner()
}

fn check_refusal(status: &tonic::Status) {
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    let m = status.message();
    for part in [
        "at capacity",
        "capacity 50 % of each, --target-utilisation",
        "this session would need about",
        "is free on one",
    ] {
        assert!(m.contains(part), "{part:?} not in the refusal {m:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fresh_server_has_measured_its_step_cost_before_it_takes_requests() {
    let server = Server::start(&["--workers", "2"]);
    let mut grpc = server.grpc().await;
    let r = stats(&mut grpc).await;
    // The start-up calibration's steps, not a session's: nothing was
    // served, and the prior of a first session is priced by the machine.
    assert_eq!((r.solves, r.total_sessions, r.active_sessions), (0, 0, 0));
    assert!(
        r.step_ms_per_interval > 0.0 && r.step_ms_per_interval < 10.0,
        "{r:?}"
    );
    assert!(
        r.workers.iter().all(|w| w.alive && w.sessions == 0),
        "{r:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_beyond_the_measured_capacity_are_refused_until_one_closes() {
    let metrics_address = format!("127.0.0.1:{}", free_port());
    let server = Server::start(&[
        "--workers",
        "1",
        "--target-utilisation",
        TARGET,
        "--metrics-listen",
        &metrics_address,
    ]);
    let mut grpc = server.grpc().await;

    // Open sessions until one is refused.
    let mut admitted = Vec::new();
    let refusal = loop {
        assert!(
            admitted.len() < MAX_TRIES,
            "no refusal after {MAX_TRIES} sessions"
        );
        match try_session(&mut grpc, &format!("s{}", admitted.len())).await {
            Ok(s) => admitted.push(s),
            Err(status) => break status,
        }
    };
    check_refusal(&refusal);
    // A worker without sessions always takes one.
    assert!(!admitted.is_empty());
    let n = admitted.len() as u32;

    let r = stats(&mut grpc).await;
    assert_eq!(r.target_utilisation, 0.5);
    assert_eq!(r.refused_at_capacity, 1);
    assert_eq!(r.refused_max_sessions, 0);
    assert_eq!(r.active_sessions, n);
    assert_eq!(r.workers.len(), 1);
    let w = &r.workers[0];
    assert!(w.alive);
    assert_eq!(w.sessions, n);
    // Nothing was solved: the sessions are at their priors, which add up
    // to the worker's demand, and admitting one more would pass the target.
    assert!(r
        .sessions
        .iter()
        .all(|s| !s.demand_measured && s.demand > 0.0));
    let sum: f64 = r.sessions.iter().map(|s| s.demand).sum();
    assert!((sum - w.demand).abs() < 1e-9, "{sum} vs {}", w.demand);
    let prior = r.sessions[0].demand;
    assert!(w.demand + prior > 0.5, "{w:?}, prior {prior}");
    assert!((0.0..=1.0).contains(&w.utilisation), "{w:?}");
    assert_eq!(r.solves, 0);

    // One closes: once it is gone a new session is admitted, and the one
    // after that refused again.
    let mut gone = admitted.pop().unwrap();
    gone.close();
    assert!(gone.next().await.unwrap().is_none());
    assert!(
        eventually(Duration::from_secs(10), || {
            let mut g = grpc.clone();
            async move {
                let r = stats(&mut g).await;
                r.active_sessions == n - 1 && r.workers[0].sessions == n - 1
            }
        })
        .await,
        "the closed session stayed on the worker"
    );
    admitted.push(
        try_session(&mut grpc, "again")
            .await
            .expect("a session after one closed"),
    );
    check_refusal(&try_session(&mut grpc, "one too many").await.err().unwrap());
    assert_eq!(stats(&mut grpc).await.refused_at_capacity, 2);

    // A real step: the worker's utilisation shows it.
    let model = effective_config(1000.0).model();
    let s = &mut admitted[0];
    s.send(Msg::Goal(goal_msg(GOAL))).await;
    s.send(Msg::Observation(observation(&model, &START, 0.1, 1)))
        .await;
    let reply = s.next().await.unwrap().unwrap();
    assert!(!reply.goal_reached && reply.solve_time_us > 0, "{reply:?}");
    let r = stats(&mut grpc).await;
    assert_eq!(r.solves, 1);
    assert!(r.workers[0].utilisation > 0.0, "{:?}", r.workers[0]);

    let text = metrics(&metrics_address).await;
    for line in [
        "freepush_sessions_refused_at_capacity_total 2\n",
        "freepush_target_utilisation 0.5\n",
        &format!("freepush_worker_sessions{{worker=\"0\"}} {n}\n"),
    ] {
        assert!(text.contains(line), "{line:?} not in {text}");
    }
    assert!(
        text.contains("freepush_worker_utilisation{worker=\"0\"} 0."),
        "{text}"
    );
    assert!(
        text.contains("freepush_worker_demand{worker=\"0\"} "),
        "{text}"
    );
}

#[test]
fn a_target_utilisation_outside_its_range_is_refused_at_start() {
    for bad in ["0", "1.5", "-0.2", "NaN"] {
        let out = std::process::Command::new(freepush_e2e::server_binary())
            .args(["serve", "--listen", "127.0.0.1:0"])
            .arg(format!("--target-utilisation={bad}"))
            .output()
            .expect("run freepush-server");
        assert_eq!(out.status.code(), Some(2), "{bad}: {out:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--target-utilisation"), "{bad}: {err}");
    }
}
