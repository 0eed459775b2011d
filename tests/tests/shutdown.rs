//! Graceful shutdown of the real server: on SIGTERM it takes no new
//! sessions and reports NOT_SERVING, lets an open stream go on until the
//! client ends it, exits 0 as soon as it did (within the drain timeout),
//! takes its worker processes with it and prints nothing on stdout but its
//! listening line; on SIGINT a stream left open is ended with UNAVAILABLE
//! at the drain timeout.

use std::time::{Duration, Instant};

use freepush_client::config::ConfigBuilder;
use freepush_client::ServingStatus;
use freepush_e2e::{alive, eventually, goal_ahead, model_plant, observe, session_config, Server};
use freepush_plant::Plant;
use tonic::Code;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_drains_the_open_stream_and_exits_zero() {
    let drain_s = 8.0;
    let mut server = Server::start(&["--workers", "2", "--drain-timeout-s", "8"]);
    let port = server.port();
    let workers = server.workers();
    assert_eq!(workers.len(), 2, "{workers:?}");
    let client = server.client().await;
    let cfg = ConfigBuilder::new().mpc(|m| m.deadline_ms(2000.0)).build();
    let mut plant = model_plant(&cfg);
    let goal = goal_ahead(&cfg, 1.0, 0.0);
    let mut session = client
        .session(session_config(&cfg, goal, "drained"))
        .await
        .unwrap();
    session.set_reconnect(false);
    let mut seq = 0;
    for _ in 0..3 {
        let r = session.step(observe(&plant, seq)).await.unwrap();
        plant.step(r.v, r.omega);
        seq += 1;
    }

    let signalled = Instant::now();
    server.signal(libc::SIGTERM);
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(server.try_wait().is_none(), "exited with a stream open");

    // Draining: health says NOT_SERVING and new sessions are refused.
    assert!(
        eventually(Duration::from_secs(3), || async {
            matches!(client.health("").await, Ok(ServingStatus::NotServing))
        })
        .await,
        "health did not turn NOT_SERVING"
    );
    assert_eq!(
        client.health("freepush.v1.FreePush").await.unwrap(),
        ServingStatus::NotServing
    );
    let refused = match client.session(session_config(&cfg, goal, "too late")).await {
        Err(e) => e,
        Ok(mut s) => {
            s.set_reconnect(false);
            s.step(observe(&plant, 0))
                .await
                .expect_err("a new session while draining")
        }
    };
    assert_eq!(refused.code(), Some(Code::Unavailable), "{refused}");

    // The open stream still gets answers while draining.
    for _ in 0..5 {
        let r = session
            .step(observe(&plant, seq))
            .await
            .expect("the open stream is served while draining");
        assert_eq!(r.seq, seq);
        plant.step(r.v, r.omega);
        seq += 1;
    }
    // The client ends it; the stream finishes cleanly.
    let rest = session.finish().await.expect("a clean end of the stream");
    assert!(rest.is_empty());

    let exit = server
        .wait_exit(Duration::from_secs_f64(drain_s + 3.0))
        .await
        .expect("the server did not exit within the drain timeout");
    eprintln!("exited {exit} {:?} after SIGTERM", signalled.elapsed());
    assert!(exit.success(), "exit status {exit}");
    assert!(
        signalled.elapsed() < Duration::from_secs_f64(drain_s),
        "took {:?}: should end as soon as the last stream did",
        signalled.elapsed()
    );
    // It no longer accepts connections, its workers are gone, and it
    // printed nothing on stdout but the listening line.
    assert!(std::net::TcpStream::connect(("127.0.0.1", port)).is_err());
    tokio::time::sleep(Duration::from_millis(100)).await;
    for w in workers {
        assert!(!alive(w), "worker {w} outlived the server");
    }
    assert_eq!(server.stdout_after_listening().await, "");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_left_open_ends_with_unavailable_at_the_drain_timeout() {
    let mut server = Server::start(&["--workers", "1", "--drain-timeout-s", "0.5"]);
    let client = server.client().await;
    let cfg = ConfigBuilder::new().mpc(|m| m.deadline_ms(2000.0)).build();
    let plant = model_plant(&cfg);
    let goal = goal_ahead(&cfg, 1.0, 0.0);
    let mut session = client
        .session(session_config(&cfg, goal, "left open"))
        .await
        .unwrap();
    session.set_reconnect(false);
    session.step(observe(&plant, 0)).await.unwrap();

    let signalled = Instant::now();
    server.signal(libc::SIGINT);
    // Nothing more is sent; the server ends the stream at the drain timeout.
    let end = tokio::time::timeout(Duration::from_secs(10), session.next_reply())
        .await
        .expect("the stream was not ended");
    match end {
        Err(e) => assert_eq!(e.code(), Some(Code::Unavailable), "{e}"),
        Ok(r) => panic!("expected UNAVAILABLE, got {r:?}"),
    }
    let exit = server
        .wait_exit(Duration::from_secs(10))
        .await
        .expect("the server did not exit");
    eprintln!("exited {exit} {:?} after SIGINT", signalled.elapsed());
    assert!(exit.success(), "exit status {exit}");
    assert!(signalled.elapsed() < Duration::from_secs(5));
}
