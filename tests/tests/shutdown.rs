//! Graceful shutdown of the real server: on SIGTERM it takes no new
//! sessions and reports NOT_SERVING, lets an open stream go on until the
//! client ends it (or ends it cleanly with UNAVAILABLE at the drain
//! timeout), and exits 0 within the drain timeout.

use std::time::{Duration, Instant};

use freepush_client::config::ConfigBuilder;
use freepush_client::plant::{relative_goal, Plant};
use freepush_client::{config, ServingStatus};
use freepush_e2e::{eventually, session_config, Server};
use tonic::Code;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_drains_the_open_stream_and_exits_zero() {
    let drain_s = 8.0;
    let mut server = Server::start(&["--drain-timeout-s", "8"]);
    let port = server.inner.port();
    let client = server.client().await;
    let cfg = ConfigBuilder::new().mpc(|m| m.deadline_ms(2000.0)).build();
    let model = config::model(&cfg);
    let mut plant = Plant::at_origin(model, config::dt(&cfg));
    let goal = relative_goal(&model, &plant.state, 1.0, 0.0);
    let mut session = client
        .session(session_config(&cfg, goal, "drained"))
        .await
        .unwrap();
    session.set_reconnect(false);
    let mut seq = 0;
    for _ in 0..3 {
        let r = session.step(plant.observation(seq)).await.unwrap();
        plant.step(r.v, r.omega);
        seq += 1;
    }

    let signalled = Instant::now();
    server.inner.signal(libc::SIGTERM).unwrap();

    // Draining: health says NOT_SERVING and new sessions are refused.
    assert!(
        eventually(Duration::from_secs(3), || async {
            matches!(client.health("").await, Ok(ServingStatus::NotServing))
        })
        .await,
        "health did not turn NOT_SERVING"
    );
    let refused = match client.session(session_config(&cfg, goal, "too late")).await {
        Err(e) => e,
        Ok(mut s) => {
            s.set_reconnect(false);
            s.step(plant.observation(0))
                .await
                .expect_err("a new session while draining")
        }
    };
    assert_eq!(refused.code(), Some(Code::Unavailable), "{refused}");

    // The open stream still gets answers while draining.
    for _ in 0..5 {
        let r = session
            .step(plant.observation(seq))
            .await
            .expect("the open stream is served while draining");
        assert_eq!(r.seq, seq);
        plant.step(r.v, r.omega);
        seq += 1;
    }
    // The client ends it; the stream finishes cleanly.
    let rest = session.finish().await.expect("a clean end of the stream");
    assert!(rest.is_empty());

    let status = tokio::task::spawn_blocking(move || {
        let s = server
            .inner
            .wait_timeout(Duration::from_secs_f64(drain_s + 3.0))
            .unwrap();
        (s, server)
    })
    .await
    .unwrap();
    let (exit, _server) = status;
    let exit = exit.expect("the server did not exit within the drain timeout");
    eprintln!("exited {exit} {:?} after SIGTERM", signalled.elapsed());
    assert!(exit.success(), "exit status {exit}");
    assert!(
        signalled.elapsed() < Duration::from_secs_f64(drain_s),
        "took {:?}: should end as soon as the last stream did",
        signalled.elapsed()
    );
    // And it no longer accepts connections.
    assert!(std::net::TcpStream::connect(("127.0.0.1", port)).is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_left_open_ends_cleanly_at_the_drain_timeout() {
    let drain_s = 1.0;
    let mut server = Server::start(&["--drain-timeout-s", "1"]);
    let client = server.client().await;
    let cfg = ConfigBuilder::new().mpc(|m| m.deadline_ms(2000.0)).build();
    let model = config::model(&cfg);
    let plant = Plant::at_origin(model, config::dt(&cfg));
    let goal = relative_goal(&model, &plant.state, 1.0, 0.0);
    let mut session = client
        .session(session_config(&cfg, goal, "left open"))
        .await
        .unwrap();
    session.set_reconnect(false);
    session.step(plant.observation(0)).await.unwrap();

    let signalled = Instant::now();
    server.inner.signal(libc::SIGTERM).unwrap();
    // Nothing more is sent; the server ends the stream at the drain timeout.
    let end = tokio::time::timeout(Duration::from_secs(10), session.next_reply())
        .await
        .expect("the stream was not ended");
    match end {
        Ok(None) => {}
        Err(e) => assert_eq!(e.code(), Some(Code::Unavailable), "{e}"),
        Ok(Some(r)) => panic!("unexpected reply {r:?}"),
    }
    let (exit, _server) = tokio::task::spawn_blocking(move || {
        let s = server.inner.wait_timeout(Duration::from_secs(10)).unwrap();
        (s, server)
    })
    .await
    .unwrap();
    let exit = exit.expect("the server did not exit");
    eprintln!("exited {exit} {:?} after SIGTERM", signalled.elapsed());
    assert!(exit.success(), "exit status {exit}");
    assert!(signalled.elapsed() < Duration::from_secs_f64(drain_s + 5.0));
}
