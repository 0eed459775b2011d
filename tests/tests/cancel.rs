//! Cancellation reaches the solver: a Plan of `deadline_ms` 10,000 that
//! cannot converge, cancelled by its client while it solves, frees its
//! worker within 50 ms; so does a Control stream that goes away in the
//! middle of such a step. Each time the next request on the only worker
//! is measured: its round trip less its own solve, against the same on
//! the idle worker, is the time it waited.
//!
//! The 50 ms is a speed target, reported here (`freed … after the cancel`)
//! and recorded from quiet runs in `docs/decisions/tests-under-load.md`; the
//! assertion is the defect's bound, [`STOPPED_WITHIN`], so that a loaded
//! machine, where one iteration of this solve takes tens of milliseconds,
//! does not fail the test.

use std::time::{Duration, Instant};

use freepush_client::config::{ConfigBuilder, Hessian};
use freepush_client::pb;
use freepush_e2e::{effective, observation, session_config, Server, Stream, START};
use freepush_proto::v1::free_push_client::FreePushClient;
use pb::control_request::Msg;
use tonic::transport::Channel;

/// How soon a worker is free after its caller has gone on a quiet machine
/// (issue 33's bar; printed beside each measurement).
const FREED_WITHIN: Duration = Duration::from_millis(50);
/// The longest a worker may stay busy after its caller has gone, in the
/// test: a worker that waits for anything but its solver's next iteration
/// (the solve's 10 s budget, or its end) takes longer by far. Beside a
/// full build (load average 6 to 10 on 2 cores) it was free after 80 and
/// 112 ms, where iterations took twice as long as on the idle machine.
const STOPPED_WITHIN: Duration = Duration::from_millis(500);

/// Checks the wait for the worker after a cancel, and prints it against
/// the quiet machine's bar.
fn assert_freed(waited: Duration, overhead: Duration, what: &str) {
    let freed = waited.saturating_sub(overhead);
    eprintln!(
        "freed {freed:?} after the {what} (bar on a quiet machine: {FREED_WITHIN:?}; {})",
        if freed < FREED_WITHIN {
            "met"
        } else {
            "not met"
        }
    );
    assert!(
        freed < STOPPED_WITHIN,
        "the worker took {waited:?} (less {overhead:?} of overhead) to be free after the {what}"
    );
}

/// A solve that runs its whole 10 s: the largest horizon, a tolerance out
/// of reach, no iteration budget.
fn endless() -> pb::Config {
    ConfigBuilder::new()
        .mpc(|m| {
            m.horizon(200)
                .hessian(Hessian::LimitedMemory)
                .tol(1e-15)
                .max_iter(10_000)
                .cold_iterations(0)
                .deadline_ms(10_000.0)
        })
        .build()
}

fn far_goal() -> pb::Goal {
    pb::Goal {
        x: 30.0,
        y: 20.0,
        theta: 3.0,
    }
}

/// A quick Plan sent at `from`: how long it took less its own solve (the
/// wait for the worker and the call's own overhead).
async fn next_plan_waited(grpc: &mut FreePushClient<Channel>, from: Instant) -> Duration {
    let quick = pb::PlanRequest {
        config: Some(
            ConfigBuilder::new()
                .mpc(|m| m.horizon(10).deadline_ms(10_000.0))
                .build(),
        ),
        state: Some(pb::State {
            values: START.to_vec(),
        }),
        goal: Some(pb::Goal {
            x: 0.5,
            y: 0.0,
            theta: 0.0,
        }),
    };
    let r = grpc.plan(quick).await.expect("the next Plan").into_inner();
    let took = from.elapsed();
    let solve = Duration::from_micros(r.solve_time_us);
    eprintln!("quick Plan: {took:?}, {solve:?} of it solving");
    took.saturating_sub(solve)
}

/// A server with one worker, once its start-up calibration is done, and
/// what a quick Plan costs beside its solve on the idle worker.
async fn idle_server() -> (Server, FreePushClient<Channel>, Duration) {
    let server = Server::start(&["--workers", "1"]);
    let client = server.client().await;
    assert!(
        freepush_e2e::eventually(Duration::from_secs(20), || async {
            client.stats().await.unwrap().step_ms_per_interval > 0.0
        })
        .await,
        "the calibration did not end"
    );
    let mut grpc = server.grpc().await;
    let mut overhead = Duration::MAX;
    for _ in 0..3 {
        overhead = overhead.min(next_plan_waited(&mut grpc, Instant::now()).await);
    }
    eprintln!("a quick Plan's overhead on the idle worker: {overhead:?}");
    (server, grpc, overhead)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancelled_plan_frees_its_worker_at_once() {
    let (server, mut grpc, overhead) = idle_server().await;
    let endless_plan = pb::PlanRequest {
        config: Some(endless()),
        state: Some(pb::State {
            values: START.to_vec(),
        }),
        goal: Some(far_goal()),
    };
    let mut caller = grpc.clone();
    let call = tokio::spawn(async move { caller.plan(endless_plan).await });
    tokio::time::sleep(Duration::from_millis(700)).await;
    assert!(!call.is_finished(), "the endless Plan ended early");
    call.abort();
    let cancelled = Instant::now();
    let waited = next_plan_waited(&mut grpc, cancelled).await;
    assert_freed(waited, overhead, "cancel");
    let panics = server.panics();
    assert!(panics.is_empty(), "{panics:#?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_that_goes_in_the_middle_of_a_step_frees_its_worker_at_once() {
    let (server, mut grpc, overhead) = idle_server().await;
    let config = endless();
    let model = effective(&config).model();
    let s = Stream::session(&mut grpc, session_config(&config, far_goal(), "leaving"))
        .await
        .expect("a session");
    s.send(Msg::Observation(observation(&model, &START, 0.0, 0)))
        .await;
    tokio::time::sleep(Duration::from_millis(700)).await;
    drop(s);
    let cancelled = Instant::now();
    let waited = next_plan_waited(&mut grpc, cancelled).await;
    assert_freed(waited, overhead, "stream went");
    let panics = server.panics();
    assert!(panics.is_empty(), "{panics:#?}");
}
