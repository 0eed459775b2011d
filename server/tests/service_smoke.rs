//! The gRPC service end to end against the real binary: Control streams,
//! Plan, Simulate, stats, health, reflection, validation errors, limits,
//! worker processes (pinning, death and restart) and graceful shutdown.

use std::io::{BufRead, BufReader, Read};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use freepush_model::{Model, State};
use freepush_proto::v1::{self as pb, control_request::Msg, free_push_client::FreePushClient};
use freepush_server::controller::Command as VelocityCommand;
use freepush_server::sim::Plant;
use freepush_server::{Config, Controller};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::Code;
use tonic_types::StatusExt;

struct Server {
    child: Child,
    stdout: BufReader<ChildStdout>,
    addr: String,
}

impl Server {
    fn start(args: &[&str]) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_freepush-server"))
            .args(["serve", "--listen", "127.0.0.1:0"])
            .args(args)
            .env("FREEPUSH_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn freepush-server");
        let mut stdout = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        stdout
            .read_line(&mut line)
            .expect("read the listening line");
        let addr = line
            .trim()
            .strip_prefix("freepush-server listening on ")
            .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
            .to_string();
        Server {
            child,
            stdout,
            addr,
        }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    async fn client(&self) -> FreePushClient<Channel> {
        FreePushClient::connect(format!("http://{}", self.addr))
            .await
            .expect("connect")
    }

    async fn channel(&self) -> Channel {
        Channel::from_shared(format!("http://{}", self.addr))
            .unwrap()
            .connect()
            .await
            .unwrap()
    }

    fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child.
        unsafe {
            libc::kill(self.child.id() as i32, sig);
        }
    }

    fn wait_exit(&mut self, within: Duration) -> Option<std::process::ExitStatus> {
        let end = Instant::now() + within;
        while Instant::now() < end {
            if let Some(s) = self.child.try_wait().unwrap() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Process ids whose parent is `pid`.
fn children(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(child) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{child}/stat")) else {
            continue;
        };
        // pid (comm) state ppid ...
        let after = &stat[stat.rfind(')').unwrap() + 2..];
        let ppid: u32 = after.split(' ').nth(1).unwrap().parse().unwrap();
        if ppid == pid && !after.starts_with('Z') {
            out.push(child);
        }
    }
    out.sort();
    out
}

fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| !s[s.rfind(')').unwrap() + 2..].starts_with('Z'))
        .unwrap_or(false)
}

fn goal_msg(g: [f64; 3]) -> pb::Goal {
    pb::Goal {
        x: g[0],
        y: g[1],
        theta: g[2],
    }
}

fn pose(p: [f64; 3]) -> Option<pb::Pose2D> {
    Some(pb::Pose2D {
        x: p[0],
        y: p[1],
        theta: p[2],
    })
}

fn observation(model: &Model, x: &State, t: f64, seq: u64) -> pb::Observation {
    pb::Observation {
        client_time: t,
        seq,
        robot: pose([x[0], x[1], x[2]]),
        v: x[3],
        omega: x[4],
        object: pose(model.object_pose(x)),
        object_twist: None,
    }
}

fn observation_domain(model: &Model, x: &State, t: f64) -> freepush_model::Observation {
    freepush_model::Observation {
        time: t,
        robot: [x[0], x[1], x[2]],
        v: x[3],
        omega: x[4],
        object: model.object_pose(x),
        object_twist: None,
    }
}

const START: State = [0.0; 9];
const GOAL: [f64; 3] = [1.8, 0.3, 0.0];

fn session_config(deadline_ms: f64, name: &str) -> pb::SessionConfig {
    pb::SessionConfig {
        config: Some(pb::Config {
            mpc: Some(pb::MpcSettings {
                deadline_ms: Some(deadline_ms),
                ..Default::default()
            }),
            ..Default::default()
        }),
        goal: Some(goal_msg(GOAL)),
        include_plan: true,
        session_name: name.to_string(),
        ..Default::default()
    }
}

struct Stream {
    tx: mpsc::Sender<pb::ControlRequest>,
    rx: tonic::Streaming<pb::ControlReply>,
}

impl Stream {
    async fn open(client: &mut FreePushClient<Channel>) -> Result<Stream, tonic::Status> {
        let (tx, rx) = mpsc::channel(64);
        let replies = client.control(ReceiverStream::new(rx)).await?.into_inner();
        Ok(Stream { tx, rx: replies })
    }

    async fn send(&self, msg: Msg) {
        // The server may have ended the stream already; its status comes with `next`.
        let _ = self.tx.send(pb::ControlRequest { msg: Some(msg) }).await;
    }

    async fn next(&mut self) -> Result<Option<pb::ControlReply>, tonic::Status> {
        tokio::time::timeout(Duration::from_secs(20), self.rx.message())
            .await
            .expect("reply within 20 s")
    }
}

/// Runs `steps` closed-loop steps through the stream and checks each reply
/// against an in-process controller fed the same observations.
async fn closed_loop(stream: &mut Stream, steps: usize, deadline_ms: f64) -> Vec<pb::ControlReply> {
    let mut config = Config::default();
    config.mpc.deadline_ms = deadline_ms;
    let model = config.model();
    let plant = Plant::new(model);
    let mut local = Controller::new(config.clone()).unwrap();
    let mut previous: Option<(freepush_model::Observation, freepush_model::ContactEstimate)> = None;
    let mut x = START;
    let mut replies = Vec::new();
    for k in 0..steps {
        let t = k as f64 * config.mpc.dt;
        stream
            .send(Msg::Observation(observation(&model, &x, t, 100 + k as u64)))
            .await;
        let reply = stream.next().await.expect("reply").expect("open stream");
        assert_eq!(reply.seq, 100 + k as u64);
        if reply.goal_reached {
            assert_eq!((reply.v, reply.omega), (0.0, 0.0));
            replies.push(reply);
            break;
        }
        // The same step in process.
        let obs = observation_domain(&model, &x, t);
        let est = model.estimate(&obs, previous.as_ref().map(|(o, e)| (o, e)));
        previous = Some((obs, est));
        let out = local.step(&est.state, GOAL).unwrap();
        assert_eq!(
            (reply.v, reply.omega),
            (out.command.v, out.command.omega),
            "step {k}: the server and the in-process controller disagree"
        );
        assert_eq!(
            reply.source,
            pb::CommandSource::Plan as i32,
            "step {k}: {reply:?}"
        );
        x = plant.step(
            &x,
            VelocityCommand {
                v: reply.v,
                omega: reply.omega,
            },
            config.mpc.dt,
        );
        replies.push(reply);
    }
    replies
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn control_plan_simulate_stats_health_and_reflection() {
    let server = Server::start(&["--workers", "2"]);
    let mut client = server.client().await;

    // Control: config, then a closed loop.
    let mut stream = Stream::open(&mut client).await.unwrap();
    stream
        .send(Msg::Config(session_config(1000.0, "smoke")))
        .await;
    let replies = closed_loop(&mut stream, 12, 1000.0).await;
    let first = &replies[0];
    assert!(first.iterations > 0, "{first:?}");
    assert!(first.solve_time_us > 0);
    assert!(first.server_time_us >= first.solve_time_us, "{first:?}");
    assert!(!first.contact_lost && !first.goal_reached);
    assert!(first.contact_separation.abs() < 1e-9);
    let plan = first.plan.as_ref().expect("include_plan");
    let n = Config::default().mpc.horizon;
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
                || r.status == pb::SolveStatus::Acceptable as i32,
            "{r:?}"
        );
    }

    // A new goal mid-session changes the distance reported.
    stream.send(Msg::Goal(goal_msg([1.8, -0.3, 0.0]))).await;
    let model = Config::default().model();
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

    // Stats while the session is live.
    let stats = client
        .get_stats(pb::StatsRequest {})
        .await
        .unwrap()
        .into_inner();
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
    drop(stream.tx);
    assert!(stream.rx.message().await.unwrap().is_none());

    // Plan: the same as an in-process cold solve.
    let state: State = [0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.05, 0.0, 0.0];
    let reply = client
        .plan(pb::PlanRequest {
            config: Some(pb::Config {
                mpc: Some(pb::MpcSettings {
                    deadline_ms: Some(1000.0),
                    ..Default::default()
                }),
                ..Default::default()
            }),
            state: Some(pb::State {
                values: state.to_vec(),
            }),
            goal: Some(goal_msg(GOAL)),
        })
        .await
        .unwrap()
        .into_inner();
    let mut config = Config::default();
    config.mpc.deadline_ms = 1000.0;
    let out = Controller::new(config).unwrap().step(&state, GOAL).unwrap();
    assert_eq!((reply.v, reply.omega), (out.command.v, out.command.omega));
    assert_eq!(reply.status, pb::SolveStatus::Converged as i32, "{reply:?}");
    assert_eq!(reply.plan.unwrap().states.len(), n + 1);
    assert!(reply.cost.is_finite());

    // Simulate: exactly the model's accurate integrator.
    let controls = [[0.2, 0.0], [0.1, 0.3], [0.0, -0.2]];
    let reply = client
        .simulate(pb::SimulateRequest {
            config: None,
            x0: Some(pb::State {
                values: state.to_vec(),
            }),
            controls: controls
                .iter()
                .map(|u| pb::ControlInput { a: u[0], xi: u[1] })
                .collect(),
            dt: 0.1,
        })
        .await
        .unwrap()
        .into_inner();
    let mut x = state;
    assert_eq!(reply.states.len(), 3);
    for (u, got) in controls.iter().zip(&reply.states) {
        x = model.integrate(&x, u, 0.1, freepush_server::cli::SIMULATE_TOLERANCE);
        assert_eq!(got.values, x.to_vec());
    }

    let stats = client
        .get_stats(pb::StatsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(stats.active_sessions, 0);
    assert_eq!(stats.total_sessions, 1);
    assert_eq!(stats.solves, 14, "{stats:?}");

    // Health.
    let mut health = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    for service in ["", "freepush.v1.FreePush"] {
        let r = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            r.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32,
            "{service:?}"
        );
    }

    // Reflection v1 lists the service.
    use tonic_reflection::pb::v1 as refl;
    let mut reflection =
        refl::server_reflection_client::ServerReflectionClient::new(server.channel().await);
    let (rtx, rrx) = mpsc::channel(1);
    rtx.send(refl::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            refl::server_reflection_request::MessageRequest::ListServices(String::new()),
        ),
    })
    .await
    .unwrap();
    drop(rtx);
    let mut answers = reflection
        .server_reflection_info(ReceiverStream::new(rrx))
        .await
        .unwrap()
        .into_inner();
    let answer = answers.message().await.unwrap().unwrap();
    let Some(refl::server_reflection_response::MessageResponse::ListServicesResponse(list)) =
        answer.message_response
    else {
        panic!("unexpected reflection answer {answer:?}");
    };
    let names: Vec<_> = list.service.iter().map(|s| s.name.as_str()).collect();
    assert!(names.contains(&"freepush.v1.FreePush"), "{names:?}");
    assert!(names.contains(&"grpc.health.v1.Health"), "{names:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_are_refused_naming_the_field() {
    let server = Server::start(&["--workers", "1"]);
    let mut client = server.client().await;

    // A bad config.
    let mut stream = Stream::open(&mut client).await.unwrap();
    let mut config = session_config(50.0, "bad");
    config
        .config
        .as_mut()
        .unwrap()
        .mpc
        .as_mut()
        .unwrap()
        .horizon = Some(1);
    stream.send(Msg::Config(config)).await;
    let err = stream.next().await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert_eq!(
        err.message(),
        "config.mpc.horizon: must be in [2, 200], got 1"
    );
    let details = err.get_error_details();
    let bad = details.bad_request().expect("BadRequest detail");
    assert_eq!(bad.field_violations[0].field, "config.mpc.horizon");

    // An observation before the config.
    let mut stream = Stream::open(&mut client).await.unwrap();
    let model = Config::default().model();
    stream
        .send(Msg::Observation(observation(&model, &START, 0.0, 1)))
        .await;
    let err = stream.next().await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");

    // A non-finite observation ends the session with INVALID_ARGUMENT.
    let mut stream = Stream::open(&mut client).await.unwrap();
    stream.send(Msg::Config(session_config(50.0, "nan"))).await;
    let mut o = observation(&model, &START, 0.0, 1);
    o.object = pose([f64::NAN, 0.0, 0.0]);
    stream.send(Msg::Observation(o)).await;
    let err = stream.next().await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("observation.object.x: "),
        "{err:?}"
    );

    // Plan and Simulate.
    let err = client
        .plan(pb::PlanRequest {
            config: None,
            state: Some(pb::State {
                values: vec![0.0; 8],
            }),
            goal: Some(goal_msg(GOAL)),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().starts_with("state.values: "), "{err:?}");
    let err = client
        .simulate(pb::SimulateRequest {
            config: Some(pb::Config {
                object: Some(pb::ObjectParams {
                    mu: Some(-1.0),
                    ..Default::default()
                }),
                ..Default::default()
            }),
            x0: Some(pb::State {
                values: vec![0.0; 9],
            }),
            controls: vec![],
            dt: 0.1,
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().starts_with("config.object.mu: "), "{err:?}");
    let err = client
        .simulate(pb::SimulateRequest {
            config: None,
            x0: Some(pb::State {
                values: vec![0.0; 9],
            }),
            controls: vec![],
            dt: 0.0,
        })
        .await
        .unwrap_err();
    assert!(err.message().starts_with("dt: "), "{err:?}");

    // Extreme but finite values are answered, not crashed on.
    let huge = 1e6;
    let reply = client
        .plan(pb::PlanRequest {
            config: None,
            state: Some(pb::State {
                values: vec![huge, -huge, huge, huge, -huge, huge, huge, -huge, huge],
            }),
            goal: Some(goal_msg([-huge, huge, 0.0])),
        })
        .await;
    eprintln!(
        "extreme plan: {:?}",
        reply.as_ref().map(|r| r.get_ref().status)
    );
    let reply = client
        .simulate(pb::SimulateRequest {
            config: None,
            x0: Some(pb::State {
                values: vec![huge, -huge, huge, huge, -huge, huge, huge, -huge, huge],
            }),
            controls: vec![pb::ControlInput { a: huge, xi: -huge }; 3],
            dt: 1.0,
        })
        .await;
    eprintln!(
        "extreme simulate: {:?}",
        reply.as_ref().map(|r| r.get_ref().states.len())
    );
    // The server and its worker are still there.
    let mut stream = Stream::open(&mut client).await.unwrap();
    stream
        .send(Msg::Config(session_config(1000.0, "after")))
        .await;
    closed_loop(&mut stream, 2, 1000.0).await;
    assert_eq!(children(server.pid()).len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_spread_over_worker_processes_and_survive_a_worker_death() {
    let server = Server::start(&["--workers", "2"]);
    let workers = children(server.pid());
    assert_eq!(workers.len(), 2, "{workers:?}");
    let mut client = server.client().await;
    let mut a = Stream::open(&mut client).await.unwrap();
    a.send(Msg::Config(session_config(1000.0, "a"))).await;
    closed_loop(&mut a, 2, 1000.0).await;
    let mut b = Stream::open(&mut client).await.unwrap();
    b.send(Msg::Config(session_config(1000.0, "b"))).await;
    closed_loop(&mut b, 2, 1000.0).await;
    let stats = client
        .get_stats(pb::StatsRequest {})
        .await
        .unwrap()
        .into_inner();
    let mut on: Vec<u32> = stats.sessions.iter().map(|s| s.worker).collect();
    on.sort();
    assert_eq!(on, vec![0, 1], "{stats:?}");
    let worker_of_a = stats
        .sessions
        .iter()
        .find(|s| s.name == "a")
        .unwrap()
        .worker;

    // Which pid is worker `worker_of_a`? The one that did a's solves: find
    // it by CPU time is fragile, so kill each candidate in turn only once:
    // kill one worker and see which session fails.
    let victim = workers[0];
    // SAFETY: kill(2) on a worker process of our server.
    unsafe {
        libc::kill(victim as i32, libc::SIGKILL);
    }
    let model = Config::default().model();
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
    let _ = worker_of_a;

    // The dead worker is replaced.
    let end = Instant::now() + Duration::from_secs(10);
    loop {
        let now = children(server.pid());
        if now.len() == 2 && !now.contains(&victim) {
            break;
        }
        assert!(Instant::now() < end, "worker not restarted: {now:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // And a new session works (on the restarted worker: the least loaded).
    let mut c = Stream::open(&mut client).await.unwrap();
    c.send(Msg::Config(session_config(1000.0, "c"))).await;
    closed_loop(&mut c, 2, 1000.0).await;
    let stats = client
        .get_stats(pb::StatsRequest {})
        .await
        .unwrap()
        .into_inner();
    let workers_used: Vec<u32> = stats.sessions.iter().map(|s| s.worker).collect();
    assert_eq!(stats.active_sessions, 2, "{stats:?}");
    assert_ne!(workers_used[0], workers_used[1], "{stats:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn newest_observation_wins() {
    let server = Server::start(&["--workers", "1"]);
    let mut client = server.client().await;
    let mut s = Stream::open(&mut client).await.unwrap();
    s.send(Msg::Config(session_config(1000.0, "burst"))).await;
    let model = Config::default().model();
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
    drop(s.tx);
    let mut replies = vec![first];
    while let Some(r) = s.rx.message().await.unwrap() {
        replies.push(r);
    }
    let seqs: Vec<u64> = replies.iter().map(|r| r.seq).collect();
    eprintln!("answered {seqs:?}");
    assert!(replies.len() < 30, "{seqs:?}");
    assert_eq!(*seqs.last().unwrap(), 29, "the newest is always answered");
    assert!(seqs.windows(2).all(|w| w[0] < w[1]));
    let last = replies.last().unwrap();
    assert_eq!(last.dropped_observations, 30 - replies.len() as u64);
    let stats = client
        .get_stats(pb::StatsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(stats.dropped_observations, 30 - replies.len() as u64);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn limits_sessions_and_message_size_and_serves_metrics() {
    let metrics_port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let metrics = format!("127.0.0.1:{metrics_port}");
    let mut server = Server::start(&[
        "--workers",
        "1",
        "--max-sessions",
        "1",
        "--max-message-bytes",
        "4096",
        "--metrics-listen",
        &metrics,
    ]);
    let mut client = server.client().await;
    let mut a = Stream::open(&mut client).await.unwrap();
    let mut config = session_config(1000.0, "only");
    config.include_plan = false; // a plan is larger than 4 KiB
    a.send(Msg::Config(config)).await;
    closed_loop(&mut a, 2, 1000.0).await;
    let err = match Stream::open(&mut client).await {
        Err(e) => e,
        Ok(mut s) => s.next().await.unwrap_err(),
    };
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    drop(a);
    tokio::time::sleep(Duration::from_millis(200)).await;

    // A message over 4 KiB is refused.
    let mut big = Stream::open(&mut client).await.unwrap();
    let mut config = session_config(1000.0, "big");
    config.session_name = "x".repeat(10_000);
    big.send(Msg::Config(config)).await;
    let err = big.next().await.unwrap_err();
    assert!(
        matches!(
            err.code(),
            Code::ResourceExhausted | Code::OutOfRange | Code::Internal
        ),
        "{err:?}"
    );

    // Prometheus text.
    let text = tokio::task::spawn_blocking(move || {
        use std::io::Write;
        let mut c = std::net::TcpStream::connect(&metrics).unwrap();
        c.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
            .unwrap();
        let mut s = String::new();
        c.read_to_string(&mut s).unwrap();
        s
    })
    .await
    .unwrap();
    assert!(text.starts_with("HTTP/1.1 200 OK"), "{text}");
    assert!(text.contains("\nfreepush_solves_total 2\n"), "{text}");
    assert!(
        text.contains("\nfreepush_sessions_rejected_total 1\n"),
        "{text}"
    );
    assert!(
        text.contains("freepush_solve_duration_seconds_count 2"),
        "{text}"
    );
    assert!(text.contains("\nfreepush_active_sessions "), "{text}");
    let transport = |what: &str| -> f64 {
        let key = format!("\nfreepush_worker_transport_seconds_{what} ");
        let i = text.find(&key).unwrap() + key.len();
        text[i..]
            .split_whitespace()
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    eprintln!(
        "worker transport overhead: mean {:.1} µs over {} round trips",
        transport("sum") / transport("count") * 1e6,
        transport("count")
    );

    // Nothing but the listening line on stdout.
    server.signal(libc::SIGTERM);
    let status = server.wait_exit(Duration::from_secs(10)).expect("exit");
    assert!(status.success(), "{status:?}");
    let mut rest = String::new();
    server.stdout.read_to_string(&mut rest).unwrap();
    assert_eq!(rest, "");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_drains_open_streams_then_exits_zero() {
    let mut server = Server::start(&["--workers", "2", "--drain-timeout-s", "10"]);
    let workers = children(server.pid());
    let mut client = server.client().await;
    let mut s = Stream::open(&mut client).await.unwrap();
    s.send(Msg::Config(session_config(1000.0, "drain"))).await;
    closed_loop(&mut s, 2, 1000.0).await;

    server.signal(libc::SIGTERM);
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(
        server.child.try_wait().unwrap().is_none(),
        "exited with a stream open"
    );
    // Health says NOT_SERVING; new sessions are refused; the open one goes on.
    let mut health = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    let r = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "freepush.v1.FreePush".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        r.status,
        tonic_health::pb::health_check_response::ServingStatus::NotServing as i32
    );
    let err = match Stream::open(&mut client).await {
        Err(e) => e,
        Ok(mut s) => s.next().await.unwrap_err(),
    };
    assert_eq!(err.code(), Code::Unavailable, "{err:?}");
    let model = Config::default().model();
    s.send(Msg::Observation(observation(&model, &START, 1.0, 77)))
        .await;
    assert_eq!(s.next().await.unwrap().unwrap().seq, 77);
    drop(s.tx);
    assert!(s.rx.message().await.unwrap().is_none());

    let status = server
        .wait_exit(Duration::from_secs(10))
        .expect("exit after the drain");
    assert!(status.success(), "{status:?}");
    tokio::time::sleep(Duration::from_millis(100)).await;
    for w in workers {
        assert!(!alive(w), "worker {w} outlived the server");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drain_timeout_ends_sessions_that_do_not_finish() {
    let mut server = Server::start(&["--workers", "1", "--drain-timeout-s", "0.5"]);
    let mut client = server.client().await;
    let mut s = Stream::open(&mut client).await.unwrap();
    s.send(Msg::Config(session_config(1000.0, "stuck"))).await;
    closed_loop(&mut s, 1, 1000.0).await;
    let started = Instant::now();
    server.signal(libc::SIGINT);
    let err = s.next().await.unwrap_err();
    assert_eq!(err.code(), Code::Unavailable, "{err:?}");
    let status = server.wait_exit(Duration::from_secs(10)).expect("exit");
    assert!(status.success(), "{status:?}");
    assert!(started.elapsed() < Duration::from_secs(5));
}

/// Measures the worker hop: `cargo test --release -p freepush-server --test
/// service_smoke transport_overhead -- --ignored --nocapture`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "a measurement, run by hand"]
async fn transport_overhead() {
    let metrics_port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let metrics = format!("127.0.0.1:{metrics_port}");
    let server = Server::start(&["--workers", "1", "--metrics-listen", &metrics]);
    let mut client = server.client().await;
    let mut s = Stream::open(&mut client).await.unwrap();
    let mut config = session_config(1000.0, "overhead");
    config.include_plan = false;
    s.send(Msg::Config(config)).await;
    let replies = closed_loop(&mut s, 150, 1000.0).await;
    let mut extra: Vec<f64> = replies
        .iter()
        .map(|r| (r.server_time_us - r.solve_time_us) as f64)
        .collect();
    extra.sort_by(f64::total_cmp);
    let text = tokio::task::spawn_blocking(move || {
        use std::io::Write;
        let mut c = std::net::TcpStream::connect(&metrics).unwrap();
        c.write_all(b"GET /metrics HTTP/1.1\r\n\r\n").unwrap();
        let mut s = String::new();
        c.read_to_string(&mut s).unwrap();
        s
    })
    .await
    .unwrap();
    let lines: Vec<&str> = text
        .lines()
        .filter(|l| l.starts_with("freepush_worker_transport_seconds"))
        .collect();
    let solve: Vec<f64> = replies.iter().map(|r| r.solve_time_us as f64).collect();
    eprintln!(
        "solve p50 {:.0} µs; server_time - solve_time: p50 {:.0} µs, p90 {:.0} µs, max {:.0} µs\n{}",
        {
            let mut s = solve.clone();
            s.sort_by(f64::total_cmp);
            s[s.len() / 2]
        },
        extra[extra.len() / 2],
        extra[extra.len() * 9 / 10],
        extra[extra.len() - 1],
        lines.join("\n")
    );
}
