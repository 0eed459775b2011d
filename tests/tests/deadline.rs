//! A reply by the deadline whatever the worker does: four robots at 10 Hz
//! on two workers, and one worker process stopped (SIGSTOP) for 500 ms in
//! the middle. Every reply of every session leaves within its budget plus
//! 2 ms of the observation's receipt (by the server's own account,
//! `server_time_us`); those the stopped worker could not answer are marked
//! as fallbacks (a missed deadline, the previous plan's next command or a
//! stop); the sessions on the other worker are not touched.

use std::time::{Duration, Instant};

use freepush_client::pb;
use freepush_e2e::{goal_ahead, model_plant, observe, session_config, Server, Stream};
use freepush_plant::Plant;
use freepush_proto::v1::free_push_client::FreePushClient;
use pb::control_request::Msg;
use tonic::transport::Channel;

const ROBOTS: usize = 4;
/// The step budget (the default `mpc.deadline_ms`).
const BUDGET_MS: f64 = 50.0;
/// How late past its budget a reply may leave, ms (the bar).
const SLACK_MS: f64 = 2.0;
const STALL: Duration = Duration::from_millis(500);
const RUN: Duration = Duration::from_secs(4);
/// When, after the robots start, the worker is stopped.
const STALL_AT: Duration = Duration::from_millis(1500);

/// One reply as the robot saw it.
#[derive(Debug, Clone)]
struct Seen {
    /// When its observation was sent, since the test's start.
    sent: Duration,
    server_ms: f64,
    missed: bool,
    source: i32,
}

fn config() -> pb::Config {
    pb::Config {
        mpc: Some(pb::MpcSettings {
            // About a millisecond a step here: admission takes all four.
            horizon: Some(20),
            deadline_ms: Some(BUDGET_MS),
            ..Default::default()
        }),
        ..Default::default()
    }
}

async fn robot(mut grpc: FreePushClient<Channel>, name: String, t0: Instant) -> Vec<Seen> {
    let config = config();
    let mut plant = model_plant(&config);
    let goal = goal_ahead(&config, 30.0, 0.0);
    let mut s = Stream::session(&mut grpc, session_config(&config, goal, &name))
        .await
        .expect("a session");
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(plant.dt()));
    let mut seen = Vec::new();
    let mut seq = 0;
    while t0.elapsed() < RUN {
        ticker.tick().await;
        let sent = t0.elapsed();
        s.send(Msg::Observation(observe(&plant, seq))).await;
        let r = s
            .next()
            .await
            .unwrap_or_else(|e| panic!("{name} step {seq}: {e:?}"))
            .expect("an open stream");
        assert_eq!(r.seq, seq);
        assert!(r.v.is_finite() && r.omega.is_finite(), "{r:?}");
        seen.push(Seen {
            sent,
            server_ms: r.server_time_us as f64 / 1e3,
            missed: r.deadline_missed,
            source: r.source,
        });
        plant.step(r.v, r.omega);
        seq += 1;
    }
    s.close();
    assert!(s.next().await.expect("a clean end").is_none());
    seen
}

/// The pid of the server's worker `index` (from its environment).
fn worker_pid(server: &Server, index: u32) -> u32 {
    let want = format!("FREEPUSH_WORKER_INDEX={index}");
    server
        .workers()
        .into_iter()
        .find(|pid| {
            std::fs::read(format!("/proc/{pid}/environ"))
                .map(|env| env.split(|b| *b == 0).any(|v| v == want.as_bytes()))
                .unwrap_or(false)
        })
        .unwrap_or_else(|| panic!("no worker {index} among {:?}", server.workers()))
}

/// Sends SIGCONT to the process when dropped (a failing test leaves no
/// stopped worker behind).
struct Resume(u32);

impl Drop for Resume {
    fn drop(&mut self) {
        // SAFETY: kill(2) on a child of our child.
        unsafe { libc::kill(self.0 as libc::pid_t, libc::SIGCONT) };
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stopped_worker_costs_its_sessions_fallbacks_on_time_and_the_others_nothing() {
    let server = Server::start(&["--workers", "2"]);
    let client = server.client().await;
    let t0 = Instant::now();
    let mut robots = Vec::new();
    for k in 0..ROBOTS {
        let grpc = server.grpc().await;
        robots.push(tokio::spawn(robot(grpc, format!("robot {k}"), t0)));
    }
    tokio::time::sleep(STALL_AT).await;
    let stats = client.stats().await.unwrap();
    let worker_of: std::collections::HashMap<String, u32> = stats
        .sessions
        .iter()
        .map(|s| (s.name.clone(), s.worker))
        .collect();
    assert_eq!(worker_of.len(), ROBOTS, "{stats:?}");
    let stalled = worker_pid(&server, 0);
    // SAFETY: kill(2) on a child of our child.
    assert_eq!(
        unsafe { libc::kill(stalled as libc::pid_t, libc::SIGSTOP) },
        0
    );
    let resume = Resume(stalled);
    let stopped = t0.elapsed();
    tokio::time::sleep(STALL).await;
    drop(resume);
    let resumed = t0.elapsed();
    eprintln!("worker 0 (pid {stalled}) stopped from {stopped:?} to {resumed:?}");

    let mut on_stalled = 0;
    for (k, r) in robots.into_iter().enumerate() {
        let seen = r.await.unwrap();
        let name = format!("robot {k}");
        let worker = worker_of[&name];
        let late: Vec<_> = seen
            .iter()
            .filter(|s| s.server_ms > BUDGET_MS + SLACK_MS)
            .collect();
        // Observations sent while the worker was stopped (with a period's
        // margin at either end for the one it was solving).
        let during: Vec<_> = seen
            .iter()
            .filter(|s| {
                s.sent > stopped + Duration::from_millis(10)
                    && s.sent + Duration::from_millis(60) < resumed
            })
            .collect();
        let marked = during
            .iter()
            .filter(|s| s.missed && s.source != pb::CommandSource::Plan as i32)
            .count();
        let max_ms = seen.iter().map(|s| s.server_ms).fold(0.0, f64::max);
        let misses = seen.iter().filter(|s| s.missed).count();
        eprintln!(
            "{name} on worker {worker}: {} replies, {misses} missed, max {max_ms:.2} ms; \
             {} sent during the stall, {marked} of them fallbacks",
            seen.len(),
            during.len()
        );
        assert!(
            late.is_empty(),
            "{name}: replies past {BUDGET_MS} + {SLACK_MS} ms: {late:?}"
        );
        assert!(seen.len() >= 30, "{name}: {}", seen.len());
        if worker == 0 {
            on_stalled += 1;
            assert!(during.len() >= 3, "{name}: {during:?}");
            assert_eq!(marked, during.len(), "{name}: {during:?}");
        } else {
            // Nothing of the stall reaches the other worker's sessions.
            assert!(marked <= 1, "{name}: {during:?}");
        }
    }
    assert!(
        (1..ROBOTS).contains(&on_stalled),
        "sessions on both workers: {worker_of:?}"
    );
    let panics = server.panics();
    assert!(panics.is_empty(), "{panics:#?}");
}
