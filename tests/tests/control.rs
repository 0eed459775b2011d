//! Control streams end to end against the real server: a closed-loop push
//! reaches its goal, concurrent sessions compute exactly what the same
//! sessions compute one after the other, and a client that goes away in
//! the middle of a solve frees its session.

use std::time::{Duration, Instant};

use freepush_client::closed_loop::LoopOptions;
use freepush_client::config::{self, ConfigBuilder, Hessian};
use freepush_client::plant::{relative_goal, Plant};
use freepush_client::{pb, Client};
use freepush_e2e::{eventually, push, session_config, Server};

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
        out.round_trip().brief(),
        out.server().brief(),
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

/// `steps` lock-step exchanges of a push at `bearing_deg`; the commands.
async fn commands(
    client: &Client,
    config: &pb::Config,
    distance: f64,
    bearing_deg: f64,
    steps: usize,
    name: &str,
) -> Vec<(f64, f64)> {
    let model = config::model(config);
    let mut plant = Plant::at_origin(model, config::dt(config));
    let goal = relative_goal(&model, &plant.state, distance, bearing_deg);
    let mut session = client
        .session(session_config(config, goal, name))
        .await
        .expect("session");
    session.set_reconnect(false);
    let mut out = Vec::with_capacity(steps);
    for k in 0..steps {
        let reply = session
            .step(plant.observation(k as u64))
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
                .tol(1e-14)
                .max_iter(100_000)
                .deadline_ms(deadline_ms)
        })
        .build();
    let model = config::model(&config);
    let plant = Plant::at_origin(model, config::dt(&config));
    let goal = relative_goal(&model, &plant.state, 3.0, 0.0);
    let mut session = client
        .session(session_config(&config, goal, "goes away"))
        .await
        .unwrap();
    session.send(plant.observation(0)).await.unwrap();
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
    let port = first.inner.port();
    let client = first.client().await;
    let config = ConfigBuilder::new().mpc(|m| m.deadline_ms(5000.0)).build();
    let model = config::model(&config);
    let mut plant = Plant::at_origin(model, config::dt(&config));
    let goal = relative_goal(&model, &plant.state, 1.0, 0.0);
    let mut session = client
        .session(session_config(&config, goal, "survivor"))
        .await
        .unwrap();
    for seq in 0..5 {
        let r = session.step(plant.observation(seq)).await.unwrap();
        plant.step(r.v, r.omega);
    }
    // The server dies hard; another one comes up on the same port.
    first.inner.signal(libc::SIGKILL).unwrap();
    drop(first);
    let second = Server::start_on(&format!("127.0.0.1:{port}"), &[]);
    assert_eq!(second.inner.port(), port);
    for seq in 5..10 {
        let r = session
            .step(plant.observation(seq))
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
