//! The solver worker processes of the real server: sessions are spread
//! over them, a worker that dies takes only its own sessions with it
//! (UNAVAILABLE), is replaced, and new sessions go to the replacement.

use std::time::{Duration, Instant};

use freepush_e2e::{
    effective_config, free_port, goal_session, lock_step, metrics, observation, Server, Stream,
    START,
};
use freepush_proto::v1::control_request::Msg;
use tonic::Code;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_spread_over_worker_processes_and_survive_a_worker_death() {
    let server = Server::start(&["--workers", "2"]);
    let workers = server.workers();
    assert_eq!(workers.len(), 2, "{workers:?}");
    let client = server.client().await;
    let mut grpc = server.grpc().await;
    let mut a = Stream::session(&mut grpc, goal_session(1000.0, "a"))
        .await
        .unwrap();
    lock_step(&mut a, 2, 1000.0).await;
    let mut b = Stream::session(&mut grpc, goal_session(1000.0, "b"))
        .await
        .unwrap();
    lock_step(&mut b, 2, 1000.0).await;
    let stats = client.stats().await.unwrap();
    let mut on: Vec<u32> = stats.sessions.iter().map(|s| s.worker).collect();
    on.sort();
    assert_eq!(on, vec![0, 1], "{stats:?}");

    // Kill one worker: exactly one of the sessions fails.
    let victim = workers[0];
    // SAFETY: kill(2) on a worker process of our server.
    unsafe {
        libc::kill(victim as i32, libc::SIGKILL);
    }
    let model = effective_config(1000.0).model();
    let mut failed = Vec::new();
    for (name, s) in [("a", &mut a), ("b", &mut b)] {
        s.send(Msg::Observation(observation(&model, &START, 10.0, 7)))
            .await;
        match s.next().await {
            Ok(Some(r)) => assert_eq!(r.seq, 7),
            Ok(None) => panic!("stream {name} ended without a status"),
            Err(e) => {
                assert_eq!(e.code(), Code::Unavailable, "{e:?}");
                assert!(e.message().contains("died"), "{e:?}");
                failed.push(name);
            }
        }
    }
    assert_eq!(
        failed.len(),
        1,
        "exactly one session was on the killed worker"
    );
    let survivor = if failed[0] == "a" { &mut b } else { &mut a };
    survivor
        .send(Msg::Observation(observation(&model, &START, 10.1, 8)))
        .await;
    assert_eq!(survivor.next().await.unwrap().unwrap().seq, 8);

    // The dead worker is replaced.
    let end = Instant::now() + Duration::from_secs(10);
    loop {
        let now = server.workers();
        if now.len() == 2 && !now.contains(&victim) {
            break;
        }
        assert!(Instant::now() < end, "worker not restarted: {now:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // And a new session works (on the restarted worker: the least loaded).
    let mut c = Stream::session(&mut grpc, goal_session(1000.0, "c"))
        .await
        .unwrap();
    lock_step(&mut c, 2, 1000.0).await;
    let stats = client.stats().await.unwrap();
    let workers_used: Vec<u32> = stats.sessions.iter().map(|s| s.worker).collect();
    assert_eq!(stats.active_sessions, 2, "{stats:?}");
    assert_ne!(workers_used[0], workers_used[1], "{stats:?}");
}

/// Measures the worker hop: `cargo test --release -p freepush-e2e --test
/// workers transport_overhead -- --ignored --nocapture`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "a measurement, run by hand"]
async fn transport_overhead() {
    let metrics_address = format!("127.0.0.1:{}", free_port());
    let server = Server::start(&["--workers", "1", "--metrics-listen", &metrics_address]);
    let mut grpc = server.grpc().await;
    let mut config = goal_session(1000.0, "overhead");
    config.include_plan = false;
    let mut s = Stream::session(&mut grpc, config).await.unwrap();
    let replies = lock_step(&mut s, 150, 1000.0).await;
    let mut extra: Vec<f64> = replies
        .iter()
        .map(|r| (r.server_time_us - r.solve_time_us) as f64)
        .collect();
    extra.sort_by(f64::total_cmp);
    let text = metrics(&metrics_address).await;
    let lines: Vec<&str> = text
        .lines()
        .filter(|l| l.starts_with("freepush_worker_transport_seconds"))
        .collect();
    let mut solve: Vec<f64> = replies.iter().map(|r| r.solve_time_us as f64).collect();
    solve.sort_by(f64::total_cmp);
    eprintln!(
        "solve p50 {:.0} µs; server_time - solve_time: p50 {:.0} µs, p90 {:.0} µs, max {:.0} µs\n{}",
        solve[solve.len() / 2],
        extra[extra.len() / 2],
        extra[extra.len() * 9 / 10],
        extra[extra.len() - 1],
        lines.join("\n")
    );
}
