//! A pose goal's miss end to end against the real server: a box that
//! passes beside a 2 cm goal stops there when the session says
//! `on_miss` STOP, and when a new route would exceed `max_reroute_travel`;
//! the replies say why, with the distance and no solve, and the session's
//! stats count the goal given up.

use freepush_client::closed_loop::{self, LoopOptions};
use freepush_client::pb;
use freepush_e2e::{effective, session_config, Server};
use freepush_plant::model::ModelPlant;

/// The bench's `offset_d0.25_straight_1.0m` on the model plant: the robot
/// 0.25 m off the box's centre, the goal 1.0 m straight ahead. At a 2 cm
/// tolerance the box passes it about 5 cm beside (bench --plant model
/// --rows nominal --goal-tolerance 0.02 --on-miss stop).
const OFFSET: f64 = 0.25;
const TOLERANCE: f64 = 0.02;

async fn miss_with(
    server: &Server,
    on_miss: pb::OnMiss,
    max_reroute_travel: Option<f64>,
    name: &str,
) -> (closed_loop::LoopOutcome, pb::SessionStats) {
    let client = server.client().await;
    // A generous budget: the same plans whatever else the machine runs.
    let config = pb::Config {
        mpc: Some(pb::MpcSettings {
            deadline_ms: Some(1000.0),
            ..Default::default()
        }),
        ..Default::default()
    };
    let c = effective(&config);
    let model = c.model();
    let mut start = freepush_e2e::START;
    start[freepush_model::state::ix::D] = OFFSET;
    let goal = freepush_e2e::goal_msg(freepush_plant::relative_goal(&model, &start, 1.0, 0.0));
    let mut plant = ModelPlant::new(model, start, c.mpc.dt);
    let mut session_msg = session_config(&config, goal, name);
    session_msg.goal_tolerance = Some(TOLERANCE);
    session_msg.on_miss = on_miss as i32;
    session_msg.max_reroute_travel = max_reroute_travel;
    let mut session = client.session(session_msg).await.unwrap();
    let options = LoopOptions {
        time_limit: 40.0,
        tolerance: TOLERANCE,
        ..Default::default()
    };
    let out = closed_loop::run(&mut session, &mut plant, goal, options, |_| {})
        .await
        .unwrap();
    let stats = client.stats().await.unwrap();
    let mine = stats
        .sessions
        .into_iter()
        .find(|s| s.name == name)
        .expect("the live session's stats");
    session.finish().await.unwrap();
    (out, mine)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missed_goal_stops_and_says_why_when_the_session_says_so() {
    let server = Server::start(&[]);
    for (on_miss, travel, reason) in [
        (pb::OnMiss::Stop, None, pb::MissReason::Stopped),
        // A new route loops round (about 4.6 m here): more than allowed.
        (pb::OnMiss::Reroute, Some(1.0), pb::MissReason::TravelLimit),
    ] {
        let name = format!("e2e miss {reason:?}");
        let (out, stats) = miss_with(&server, on_miss, travel, &name).await;
        assert!(!out.reached, "{name}: reached");
        assert_eq!(out.given_up, Some(reason), "{name}");
        let last = &out.steps.last().unwrap().reply;
        assert_eq!(last.miss, reason as i32, "{last:?}");
        assert!(!last.goal_reached);
        assert!(last.goal_distance > TOLERANCE, "{last:?}");
        assert_eq!((last.v, last.omega, last.iterations), (0.0, 0.0, 0));
        assert_eq!(last.source, pb::CommandSource::Stop as i32);
        assert_eq!(last.status, pb::SolveStatus::Unspecified as i32);
        assert_eq!((last.reroutes, last.reroute_travel), (0, 0.0));
        // Only the last reply gave up; the ones before planned.
        assert!(out.steps[..out.steps.len() - 1]
            .iter()
            .all(|s| s.reply.miss == pb::MissReason::None as i32 && !s.reply.rerouted));
        // Bounded: the box went little farther than the straight line.
        let travel: f64 = out
            .steps
            .windows(2)
            .map(|w| {
                let (a, b) = (w[0].truth.object, w[1].truth.object);
                (a[0] - b[0]).hypot(a[1] - b[1])
            })
            .sum();
        assert!(travel < 1.25, "{name}: the box travelled {travel:.2} m");
        assert_eq!((stats.misses, stats.reroutes), (1, 0), "{stats:?}");
        assert_eq!(stats.reroute_travel, 0.0);
    }
}
