//! The step budget is a bound on the reply, restarts included: sessions
//! with a tight `deadline_ms` on the physics plant with realistic sensing
//! (pose noise, rates from poses, a mismatched box), one pushing to a
//! reachable goal and one to a goal beside the box, which the local MPC
//! cannot reach, so that the controller keeps running restart rounds.
//! Every reply must leave the server (its own `server_time_us`, receipt of
//! the observation to the reply's send) within the budget plus the
//! allowance below.
//!
//! The allowance is not a latency target (those are benchmarks): the
//! solver notices the deadline only after an iteration, and this machine
//! may be shared. It is small next to what an unbounded restart round
//! costs (each restart solve a fresh budget: several budgets per step).

use std::time::Duration;

use freepush_client::pb;
use freepush_e2e::{effective, goal_ahead, observe, session_config, Server, Stream, START};
use freepush_plant::{PlantKind, PlantSettings};
use pb::control_request::Msg;

/// The tight budget, ms, and the horizon planned within it (the paper's
/// N = 30: a warm step takes a few ms here, so plans keep coming and the
/// stuck session keeps restarting, even on a busy machine).
const DEADLINE_MS: f64 = 25.0;
const HORIZON: u32 = 30;
/// A reply may leave this much after the budget, ms.
const ALLOWANCE_MS: f64 = 10.0;
/// Share of replies that may exceed the allowance (the OS may deschedule
/// the server on a shared machine), though never twice the budget.
const LATE_SHARE: f64 = 0.02;
const STEPS: u64 = 80;

struct Run {
    server_ms: Vec<f64>,
    fallbacks: usize,
    stalled: usize,
}

async fn session(server: &Server, goal_distance: f64, bearing_deg: f64, seed: u64) -> Run {
    let config = pb::Config {
        mpc: Some(pb::MpcSettings {
            deadline_ms: Some(DEADLINE_MS),
            horizon: Some(HORIZON),
            ..Default::default()
        }),
        ..Default::default()
    };
    let c = effective(&config);
    let mut plant = PlantSettings::realistic(PlantKind::Physics, seed)
        .build(&c.robot, &c.object, &START, c.mpc.dt)
        .expect("the realistic physics plant");
    let goal = goal_ahead(&config, goal_distance, bearing_deg);
    let mut grpc = server.grpc().await;
    let mut s = Stream::session(&mut grpc, session_config(&config, goal, "budget"))
        .await
        .expect("a session");
    let mut run = Run {
        server_ms: Vec::new(),
        fallbacks: 0,
        stalled: 0,
    };
    for seq in 0..STEPS {
        s.send(Msg::Observation(observe(plant.as_ref(), seq))).await;
        let r = s
            .next()
            .await
            .unwrap_or_else(|e| panic!("step {seq}: {e:?}"))
            .expect("the stream stays open");
        assert_eq!(r.seq, seq);
        assert!(r.v.is_finite() && r.omega.is_finite(), "{r:?}");
        if r.source != pb::CommandSource::Plan as i32 {
            run.fallbacks += 1;
        }
        run.stalled += usize::from(r.stalled);
        run.server_ms.push(r.server_time_us as f64 / 1e3);
        plant.step(r.v, r.omega);
    }
    s.close();
    assert!(s.next().await.expect("a clean end").is_none());
    run
}

fn check(what: &str, run: &Run) {
    let late: Vec<f64> = run
        .server_ms
        .iter()
        .copied()
        .filter(|&ms| ms > DEADLINE_MS + ALLOWANCE_MS)
        .collect();
    let max = run.server_ms.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "{what}: {} replies, {} fallbacks, {} stalled, longest {max:.1} ms, {} over {} ms",
        run.server_ms.len(),
        run.fallbacks,
        run.stalled,
        late.len(),
        DEADLINE_MS + ALLOWANCE_MS
    );
    assert!(
        late.len() as f64 <= LATE_SHARE * run.server_ms.len() as f64,
        "{what}: {} of {} replies left more than {ALLOWANCE_MS} ms after the {DEADLINE_MS} ms \
         budget: {late:?}",
        late.len(),
        run.server_ms.len()
    );
    assert!(
        max < 2.0 * DEADLINE_MS,
        "{what}: a reply took {max:.1} ms, twice the budget"
    );
}

#[tokio::test]
async fn replies_leave_within_a_tight_budget_restarts_included() {
    let server = Server::start(&["--workers", "2"]);
    // One session per worker, at once.
    let (reachable, beside) = tokio::join!(
        session(&server, 1.5, 30.0, 3),
        session(&server, 0.6, 90.0, 4)
    );
    check("goal 1.5 m at 30°", &reachable);
    check("goal 0.6 m beside the box", &beside);
    tokio::time::sleep(Duration::from_millis(10)).await;
    let panics = server.panics();
    assert!(panics.is_empty(), "the server logged a panic: {panics:?}");
}
