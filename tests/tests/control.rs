//! Control streams end to end against the real server: a closed-loop push
//! reaches its goal; a session's replies (the first one the in-process
//! cold solve, timings, plan, goal changes, contact loss, goal reached)
//! and its statistics; the newest of a burst of observations wins;
//! concurrent sessions compute exactly what the same sessions compute one
//! after the other; a robot that applies its commands late is planned for
//! the delay the server estimates; a client that goes away in the middle of a solve frees
//! its session; a session reconnects when the server restarts.

use std::time::{Duration, Instant};

use freepush_client::closed_loop::{LoopOptions, LoopOutcome};
use freepush_client::config::{ConfigBuilder, Hessian};
use freepush_client::{pb, Client};
use freepush_e2e::{
    deadline_config, effective_config, eventually, goal_ahead, goal_msg, goal_session, lock_step,
    model_plant, observation, observe, observed, offline_plan, pose, push, session_config, Server,
    Stream, GOAL, START,
};
use freepush_plant::Plant;
use freepush_proto::latency::brief;
use pb::control_request::Msg;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closed_loop_push_through_grpc_reaches_its_goal() {
    let server = Server::start(&[]);
    let client = server.client().await;
    let options = LoopOptions {
        time_limit: 40.0,
        tolerance: 0.05,
        ..Default::default()
    };
    let out = push(
        &client,
        &pb::Config::default(),
        1.0,
        0.0,
        options,
        "e2e straight 1 m",
    )
    .await;
    eprintln!(
        "reached={} error={:.3} m t={:.1} s steps={} rtt {} server {} misses={}",
        out.reached,
        out.final_error,
        out.sim_time,
        out.steps.len(),
        brief(&out.round_trip()),
        brief(&out.server()),
        out.deadline_misses()
    );
    assert!(
        out.reached,
        "not reached: error {:.3} m after {:.1} s",
        out.final_error, out.sim_time
    );
    assert!(out.final_error <= 0.05);
    assert!(out.sim_time <= 40.0);
    // Lock-step: every observation got its own reply, none dropped.
    for (k, s) in out.steps.iter().enumerate() {
        assert_eq!(s.reply.seq, k as u64);
        assert!(s.reply.v.is_finite() && s.reply.omega.is_finite());
        assert!(!s.reply.contact_lost, "step {k}: contact lost");
        assert_eq!(s.reply.friction_mu_estimate, 0.0, "adaptation is off");
    }
    assert_eq!(out.dropped(), 0);
    // The server's view of it.
    let stats = client.stats().await.unwrap();
    assert!(stats.total_sessions >= 1, "{stats:?}");
    assert!(stats.solves as usize >= out.steps.len() - 1, "{stats:?}");
    assert!(
        eventually(Duration::from_secs(5), || async {
            client.stats().await.unwrap().active_sessions == 0
        })
        .await
    );
}

/// `field` of each reply whose command came from a new plan.
fn planned<T>(out: &LoopOutcome, field: impl Fn(&pb::ControlReply) -> T) -> Vec<T> {
    out.steps
        .iter()
        .filter(|s| s.reply.source == pb::CommandSource::Plan as i32)
        .map(|s| field(&s.reply))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replies_carry_the_friction_estimate_when_adapting() {
    let server = Server::start(&[]);
    let client = server.client().await;
    let config = ConfigBuilder::new()
        .adaptation(|a| a.enabled(true).window(20).min_samples(10).segment(5))
        .build();
    let options = LoopOptions {
        time_limit: 15.0,
        tolerance: 0.05,
        ..Default::default()
    };
    let out = push(&client, &config, 1.5, 0.0, options, "e2e adapting").await;
    let mu = freepush_e2e::effective(&config).object.mu;
    let solved = planned(&out, |r| r.friction_mu_estimate);
    assert!(solved.len() > 20, "{} solved steps", solved.len());
    // The configured μ until the window is full enough, then an estimate
    // inside the clamp (the model plant is the controller's own box).
    assert_eq!(solved[0], mu);
    assert!(
        solved.iter().all(|m| (0.5 * mu..=2.0 * mu).contains(m)),
        "{solved:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_that_applies_commands_late_is_planned_for_the_delay_estimated() {
    let server = Server::start(&[]);
    let client = server.client().await;
    let config = pb::Config::default();
    let c = freepush_e2e::effective(&config);
    // A robot whose velocity loop takes each command two periods late.
    let settings = freepush_plant::PlantSettings {
        kind: freepush_plant::PlantKind::Model,
        sensing: freepush_plant::SensingSettings {
            delay_periods: 2,
            ..Default::default()
        },
        ..Default::default()
    };
    let mut plant = settings
        .build(&c.robot, &c.object, &START, c.mpc.dt)
        .unwrap();
    let goal = goal_ahead(&config, 1.5, 45.0);
    let mut session = client
        .session(session_config(&config, goal, "e2e delayed robot"))
        .await
        .unwrap();
    let options = LoopOptions {
        time_limit: 8.0,
        tolerance: 0.05,
        ..Default::default()
    };
    let out =
        freepush_client::closed_loop::run(&mut session, plant.as_mut(), goal, options, |_| {})
            .await
            .unwrap();
    session.finish().await.unwrap();
    let delays = planned(&out, |r| r.delay_periods);
    // The configured 0 until a window of velocities has been compared with
    // the commands, then the robot's 2, and it stays there.
    assert_eq!(delays.first(), Some(&0), "{delays:?}");
    let found = delays
        .iter()
        .position(|&d| d == 2)
        .expect("the delay found");
    assert!(delays[found..].iter().all(|&d| d == 2), "{delays:?}");
}

/// `steps` lock-step exchanges of a push at `bearing_deg`; the commands.
async fn commands(
    client: &Client,
    config: &pb::Config,
    distance: f64,
    bearing_deg: f64,
    steps: usize,
    name: &str,
) -> Vec<(f64, f64)> {
    let mut plant = model_plant(config);
    let goal = goal_ahead(config, distance, bearing_deg);
    let mut session = client
        .session(session_config(config, goal, name))
        .await
        .expect("session");
    session.set_reconnect(false);
    let mut out = Vec::with_capacity(steps);
    for k in 0..steps {
        let reply = session
            .step(observe(&plant, k as u64))
            .await
            .expect("reply");
        assert!(
            !reply.deadline_missed,
            "{name} step {k}: the deadline cut a solve"
        );
        out.push((reply.v, reply.omega));
        plant.step(reply.v, reply.omega);
    }
    session.finish().await.expect("clean end");
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_sessions_get_the_same_commands_as_sequential_ones() {
    let server = Server::start(&["--workers", "2"]);
    let client = server.client().await;
    // A generous deadline: no solve is cut short, so timing cannot matter.
    let config = ConfigBuilder::new().mpc(|m| m.deadline_ms(5000.0)).build();
    const STEPS: usize = 40;
    let a_seq = commands(&client, &config, 1.0, 25.0, STEPS, "seq-a").await;
    let b_seq = commands(&client, &config, 0.8, -35.0, STEPS, "seq-b").await;
    let (a_par, b_par) = tokio::join!(
        commands(&client, &config, 1.0, 25.0, STEPS, "par-a"),
        commands(&client, &config, 0.8, -35.0, STEPS, "par-b"),
    );
    let mut worst = 0.0f64;
    for (name, seq, par) in [("a", &a_seq, &a_par), ("b", &b_seq, &b_par)] {
        for (k, (s, p)) in seq.iter().zip(par.iter()).enumerate() {
            let dv = (s.0 - p.0).abs();
            let dw = (s.1 - p.1).abs();
            worst = worst.max(dv).max(dw);
            assert!(
                dv <= 1e-9 && dw <= 1e-9,
                "session {name} step {k}: sequential {s:?} vs concurrent {p:?}"
            );
        }
    }
    // The two pushes really differ (else the comparison says little).
    assert!(a_seq
        .iter()
        .zip(&b_seq)
        .any(|(a, b)| (a.1 - b.1).abs() > 1e-3));
    eprintln!("worst |Δ| between sequential and concurrent commands: {worst:e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_disconnects_mid_solve_frees_its_session() {
    let server = Server::start(&[]);
    let client = server.client().await;
    // A solve that runs until its 3 s deadline (tolerance out of reach).
    let deadline_ms = 3000.0;
    let config = ConfigBuilder::new()
        .mpc(|m| {
            m.horizon(200)
                .hessian(Hessian::LimitedMemory)
                .tol(1e-12) // the least allowed
                .max_iter(10_000) // the most allowed
                .cold_iterations(0) // no budget: it runs on
                .deadline_ms(deadline_ms)
        })
        .build();
    let plant = model_plant(&config);
    let goal = goal_ahead(&config, 3.0, 0.0);
    let mut session = client
        .session(session_config(&config, goal, "goes away"))
        .await
        .unwrap();
    session.send(observe(&plant, 0)).await.unwrap();
    assert!(
        eventually(Duration::from_secs(5), || async {
            client.stats().await.unwrap().active_sessions == 1
        })
        .await,
        "the session never showed up in the stats"
    );
    tokio::time::sleep(Duration::from_millis(300)).await;
    let before = client.stats().await.unwrap();
    assert_eq!(before.solves, 0, "the solve ended before the client left");
    let left = Instant::now();
    drop(session);
    assert!(
        eventually(Duration::from_secs_f64(deadline_ms / 1e3 + 5.0), || async {
            client.stats().await.unwrap().active_sessions == 0
        })
        .await,
        "active_sessions did not drop back to 0"
    );
    eprintln!("session freed {:?} after the client left", left.elapsed());
    // The server still works: a plan and a fresh session.
    let reply = client
        .plan_from(pb::Config::default(), &[0.0; 9], goal)
        .await
        .expect("plan after the disconnect");
    assert!(reply.v.is_finite());
    let out = commands(
        &client,
        &ConfigBuilder::new().mpc(|m| m.deadline_ms(5000.0)).build(),
        0.5,
        0.0,
        3,
        "after",
    )
    .await;
    assert_eq!(out.len(), 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_reconnects_and_resends_its_config_when_the_server_restarts() {
    let first = Server::start(&[]);
    let port = first.port();
    let client = first.client().await;
    let config = ConfigBuilder::new().mpc(|m| m.deadline_ms(5000.0)).build();
    let mut plant = model_plant(&config);
    let goal = goal_ahead(&config, 1.0, 0.0);
    let mut session = client
        .session(session_config(&config, goal, "survivor"))
        .await
        .unwrap();
    for seq in 0..5 {
        let r = session.step(observe(&plant, seq)).await.unwrap();
        plant.step(r.v, r.omega);
    }
    // The server dies hard; another one comes up on the same port.
    first.signal(libc::SIGKILL);
    drop(first);
    let second = Server::start_on(&format!("127.0.0.1:{port}"), &[]);
    assert_eq!(second.port(), port);
    for seq in 5..10 {
        let r = session
            .step(observe(&plant, seq))
            .await
            .expect("the session carries on on the new server");
        assert_eq!(r.seq, seq);
        assert!(r.v.is_finite());
        plant.step(r.v, r.omega);
    }
    assert_eq!(session.reconnects(), 1);
    // The new server knows the session under its config (sent again).
    let stats = client.stats().await.unwrap();
    assert_eq!(stats.active_sessions, 1, "{stats:?}");
    assert_eq!(stats.sessions[0].name, "survivor");
    session.finish().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_seeded_server_starts_a_first_step_from_rest_from_a_template() {
    let server = Server::start_seeded(&["--workers", "1"]);
    let mut grpc = server.grpc().await;
    let mut stream = Stream::session(&mut grpc, goal_session(1000.0, "seeded"))
        .await
        .unwrap();
    let model = effective_config(1000.0).model();
    stream
        .send(Msg::Observation(observation(&model, &START, 0.0, 1)))
        .await;
    let reply = stream.next().await.unwrap().expect("an open stream");
    // From rolled-out guesses the same step takes the cold budget's
    // iterations; from the seeded template fewer, to a plan that pushes
    // the box the same way.
    let est = model.estimate(&observed(&model, &START, 0.0), None);
    let cold = offline_plan(&deadline_config(1000.0), &est.state, GOAL).await;
    let cold_iterations = cold.json["iterations"].as_u64().unwrap();
    assert!(
        u64::from(reply.iterations) < cold_iterations,
        "{} iterations from the template, {cold_iterations} cold",
        reply.iterations
    );
    assert!(reply.v > 0.0 && cold.v > 0.0, "{reply:?} {:?}", cold.json);
    assert!(
        (reply.omega - cold.omega).abs() < 0.2,
        "{reply:?} {:?}",
        cold.json
    );
    stream.close();
    let log = server.stderr_tail();
    assert!(
        log.contains("seeded the default configuration's cold-start templates"),
        "{log}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_reports_its_solves_goal_changes_contact_loss_and_goal_reached() {
    let server = Server::start(&["--workers", "2"]);
    let client = server.client().await;
    let mut grpc = server.grpc().await;

    // A config, then a closed loop; the first reply is the in-process cold solve.
    let mut stream = Stream::session(&mut grpc, goal_session(1000.0, "smoke"))
        .await
        .unwrap();
    let replies = lock_step(&mut stream, 12, 1000.0).await;
    assert_eq!(replies.len(), 12);
    let first = &replies[0];
    assert!(first.iterations > 0, "{first:?}");
    assert!(first.solve_time_us > 0);
    assert!(first.server_time_us >= first.solve_time_us, "{first:?}");
    assert!(!first.contact_lost && !first.goal_reached);
    assert!(first.contact_separation.abs() < 1e-9);
    let plan = first.plan.as_ref().expect("include_plan");
    let n = effective_config(1000.0).mpc.horizon;
    assert_eq!(plan.states.len(), n + 1);
    assert_eq!(plan.controls.len(), n);
    assert_eq!(plan.push_force.len(), n);
    assert_eq!(first.push_force, plan.push_force[0]);
    let last = replies.last().unwrap();
    assert!(
        last.goal_distance < first.goal_distance,
        "{first:?} {last:?}"
    );
    for r in &replies {
        assert!(
            r.status == pb::SolveStatus::Converged as i32
                || r.status == pb::SolveStatus::Acceptable as i32
                || r.status == pb::SolveStatus::Truncated as i32,
            "{r:?}"
        );
    }

    // A new goal mid-session changes the distance reported.
    stream.send(Msg::Goal(goal_msg([1.8, -0.3, 0.0]))).await;
    let model = effective_config(1000.0).model();
    stream
        .send(Msg::Observation(observation(&model, &START, 5.0, 999)))
        .await;
    let r = stream.next().await.unwrap().unwrap();
    let object = model.object_pose(&START);
    let expected = (object[0] - 1.8).hypot(object[1] + 0.3);
    assert!((r.goal_distance - expected).abs() < 1e-12, "{r:?}");

    // Contact lost: the robot 30 cm behind the box.
    let mut far = observation(&model, &START, 6.0, 1000);
    far.robot = pose([-0.3, 0.0, 0.0]);
    stream.send(Msg::Observation(far)).await;
    let r = stream.next().await.unwrap().unwrap();
    assert_eq!(r.status, pb::SolveStatus::ContactLost as i32, "{r:?}");
    assert_eq!(r.source, pb::CommandSource::Stop as i32);
    assert!(r.contact_lost);
    assert_eq!((r.v, r.omega), (0.0, 0.0));
    assert!((r.contact_separation - 0.3).abs() < 1e-9, "{r:?}");

    // Goal reached: the goal where the object is.
    stream
        .send(Msg::Goal(goal_msg([object[0] + 0.01, object[1], 0.0])))
        .await;
    stream
        .send(Msg::Observation(observation(&model, &START, 6.1, 1001)))
        .await;
    let r = stream.next().await.unwrap().unwrap();
    assert!(r.goal_reached, "{r:?}");
    assert_eq!(r.source, pb::CommandSource::Stop as i32);
    assert_eq!((r.v, r.omega, r.iterations), (0.0, 0.0, 0));

    // Stats while the session is live: 12 + 1 solves (no solve for the
    // contact loss and the goal reached).
    let stats = client.stats().await.unwrap();
    assert_eq!(stats.active_sessions, 1);
    assert_eq!(stats.sessions.len(), 1);
    let s = &stats.sessions[0];
    assert_eq!(s.name, "smoke");
    assert_eq!(s.solves, 13, "{s:?}");
    let solve = s.solve.unwrap();
    let srv = s.server.unwrap();
    assert_eq!(solve.count, 13);
    assert!(solve.p50_ms > 0.0 && solve.max_ms >= solve.p99_ms && solve.p99_ms >= solve.p50_ms);
    assert!(srv.p50_ms >= solve.p50_ms, "{srv:?} {solve:?}");
    eprintln!("session stats: {s:?}");

    // Closing the request stream ends the reply stream cleanly.
    stream.close();
    assert!(stream.next().await.unwrap().is_none());
    assert!(
        eventually(Duration::from_secs(5), || async {
            client.stats().await.unwrap().active_sessions == 0
        })
        .await
    );
    let stats = client.stats().await.unwrap();
    assert_eq!(stats.total_sessions, 1);
    assert_eq!(stats.solves, 13, "{stats:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_newest_observation_wins() {
    let server = Server::start(&["--workers", "1"]);
    let client = server.client().await;
    let mut grpc = server.grpc().await;
    let mut s = Stream::session(&mut grpc, goal_session(1000.0, "burst"))
        .await
        .unwrap();
    let model = effective_config(1000.0).model();
    // One observation, then (while it is being planned) 29 more at once:
    // each newer one replaces the waiting one.
    s.send(Msg::Observation(observation(&model, &START, 0.0, 0)))
        .await;
    let first = s.next().await.unwrap().unwrap();
    assert_eq!((first.seq, first.dropped_observations), (0, 0));
    s.send(Msg::Observation(observation(&model, &START, 0.1, 1)))
        .await;
    tokio::time::sleep(Duration::from_millis(1)).await;
    for k in 2..30u64 {
        s.send(Msg::Observation(observation(
            &model,
            &START,
            k as f64 * 0.1,
            k,
        )))
        .await;
    }
    s.close();
    let mut replies = vec![first];
    while let Some(r) = s.next().await.unwrap() {
        replies.push(r);
    }
    let seqs: Vec<u64> = replies.iter().map(|r| r.seq).collect();
    eprintln!("answered {seqs:?}");
    assert!(replies.len() < 30, "{seqs:?}");
    assert_eq!(*seqs.last().unwrap(), 29, "the newest is always answered");
    assert!(seqs.windows(2).all(|w| w[0] < w[1]));
    let last = replies.last().unwrap();
    assert_eq!(last.dropped_observations, 30 - replies.len() as u64);
    let stats = client.stats().await.unwrap();
    assert_eq!(stats.dropped_observations, 30 - replies.len() as u64);
}
