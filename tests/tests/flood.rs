//! Floods cost the flooder only: four Control streams on one HTTP/2
//! connection each send 5,000 observations with `include_plan` and read no
//! reply until they have sent them all, while a fifth, well-behaved robot
//! on the same connection steps at 10 Hz. Every flooded observation is
//! answered or counted in `dropped_observations`, the newest is answered
//! last, each flooding stream ends OK, and the robot misses no reply.
//! Each flooded observation travels in a DATA frame of its own, as
//! grpcio sends them: that used up h2's budget of small unread frames and
//! closed the whole connection (GOAWAY ENHANCE_YOUR_CALM) while the server
//! read streams at a capped rate.

use std::time::{Duration, Instant};

use freepush_client::pb;
use freepush_e2e::{effective, goal_ahead, model_plant, observation, observe, session_config};
use freepush_e2e::{Server, Stream, START};
use freepush_plant::Plant;
use freepush_proto::v1::free_push_client::FreePushClient;
use pb::control_request::Msg;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

/// Observations each flooding stream sends.
const FLOOD: u64 = 5_000;
const FLOODERS: usize = 4;

/// N = 20 (about a millisecond a step here), so that admission takes
/// all five sessions on two workers and the test is about the transport.
fn short_horizon() -> pb::Config {
    pb::Config {
        mpc: Some(pb::MpcSettings {
            horizon: Some(20),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// What one flooding stream saw.
#[derive(Debug)]
struct Flooded {
    sent: u64,
    /// Sequence numbers of the replies, in order.
    answered: Vec<u64>,
    /// `dropped_observations` of the last reply.
    dropped: u64,
    /// How the stream ended (`None`: OK).
    ended: Option<tonic::Status>,
}

/// Sends [`FLOOD`] observations with `include_plan`, as fast as the
/// transport takes them, reading nothing; then reads every reply.
async fn flood(mut grpc: FreePushClient<Channel>, k: usize) -> Flooded {
    let config = pb::Config::default();
    let model = effective(&config).model();
    let mut setup = session_config(&config, goal_ahead(&config, 20.0, 0.0), "flooder");
    setup.include_plan = true;
    // As fast as the transport takes them, each observation in a DATA
    // frame of its own (as grpcio sends them): the producer yields after
    // each, so the request stream is found empty and each message flushed.
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    tx.send(pb::ControlRequest {
        msg: Some(Msg::Config(setup)),
    })
    .await
    .unwrap();
    let producer = tokio::spawn(async move {
        for seq in 0..FLOOD {
            let o = observation(&model, &START, seq as f64 * 1e-3, seq);
            let msg = pb::ControlRequest {
                msg: Some(Msg::Observation(o)),
            };
            if tx.send(msg).await.is_err() {
                return seq;
            }
            tokio::task::yield_now().await;
        }
        FLOOD
    });
    let mut replies = grpc
        .control(ReceiverStream::new(rx))
        .await
        .expect("the flooder's stream opens")
        .into_inner();
    // Replies are read only once every observation is sent.
    let sent = producer.await.unwrap();
    eprintln!("flooder {k}: sent {sent}");
    let mut run = Flooded {
        sent,
        answered: Vec::new(),
        dropped: 0,
        ended: None,
    };
    loop {
        match tokio::time::timeout(Duration::from_secs(30), replies.message()).await {
            Err(_) => panic!("flooder {k}: no reply for 30 s: {run:?}"),
            Ok(Ok(Some(r))) => {
                run.answered.push(r.seq);
                run.dropped = r.dropped_observations;
            }
            Ok(Ok(None)) => break,
            Ok(Err(status)) => {
                run.ended = Some(status);
                break;
            }
        }
    }
    run
}

/// The well-behaved robot: 10 Hz on the model plant, every reply read
/// before the next observation, for `seconds`. Its replies' sequence
/// numbers and server times (ms).
async fn robot(mut grpc: FreePushClient<Channel>, seconds: f64) -> Vec<(u64, f64, bool)> {
    let config = short_horizon();
    let mut plant = model_plant(&config);
    let goal = goal_ahead(&config, 30.0, 0.0);
    let mut s = Stream::session(&mut grpc, session_config(&config, goal, "robot"))
        .await
        .expect("the robot's session");
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(plant.dt()));
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    let mut seen = Vec::new();
    let mut seq = 0;
    while Instant::now() < end {
        ticker.tick().await;
        s.send(Msg::Observation(observe(&plant, seq))).await;
        let r = s
            .next()
            .await
            .unwrap_or_else(|e| panic!("robot step {seq}: {e:?}"))
            .expect("the robot's stream stays open");
        assert_eq!(r.seq, seq);
        seen.push((r.seq, r.server_time_us as f64 / 1e3, r.deadline_missed));
        plant.step(r.v, r.omega);
        seq += 1;
    }
    s.close();
    assert!(s.next().await.expect("a clean end").is_none());
    seen
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn four_flooding_streams_cost_only_themselves() {
    let server = Server::start(&["--workers", "5"]);
    // One channel: every stream below shares one HTTP/2 connection.
    let grpc = server.grpc().await;
    let good = tokio::spawn(robot(grpc.clone(), 12.0));
    tokio::time::sleep(Duration::from_millis(500)).await;
    let floods: Vec<_> = (0..FLOODERS)
        .map(|k| tokio::spawn(flood(grpc.clone(), k)))
        .collect();
    for (k, f) in floods.into_iter().enumerate() {
        let run = f.await.unwrap();
        eprintln!(
            "flooder {k}: sent {}, {} answered, {} dropped, last {:?}, ended {:?}",
            run.sent,
            run.answered.len(),
            run.dropped,
            run.answered.last(),
            run.ended
        );
        assert_eq!(run.sent, FLOOD, "flooder {k}");
        // Nothing here breaks a limit of the server's: every stream ends OK.
        assert!(run.ended.is_none(), "flooder {k}: {:?}", run.ended);
        assert_eq!(
            run.answered.len() as u64 + run.dropped,
            FLOOD,
            "flooder {k}: every observation answered or counted dropped"
        );
        assert_eq!(run.answered.last(), Some(&(FLOOD - 1)), "flooder {k}");
        assert!(
            run.answered.windows(2).all(|w| w[0] < w[1]),
            "flooder {k}: replies in order"
        );
    }
    let seen = good.await.unwrap();
    let misses = seen.iter().filter(|s| s.2).count();
    let max_ms = seen.iter().map(|s| s.1).fold(0.0, f64::max);
    eprintln!(
        "robot: {} replies, {misses} missed, server time max {max_ms:.2} ms",
        seen.len()
    );
    // Every observation answered (checked as it went), each by its budget.
    assert!(seen.len() >= 100, "{}", seen.len());
    assert!(max_ms <= 50.0 + 2.0, "{max_ms} ms");
    let panics = server.panics();
    assert!(panics.is_empty(), "{panics:#?}");
}
