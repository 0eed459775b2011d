//! Hostile input and hostile load against the real server, while one
//! well-behaved robot streams at 10 Hz in closed loop on the model plant:
//! a corpus of bad requests (NaN, infinities and huge values in every kind
//! of numeric field, wrong lengths, missing messages, messages out of
//! order, the largest budgets, oversized messages, Simulate at the edges
//! of its bounds) each gets its documented status code; clients that
//! flood observations, streams that open and are abandoned, Plans with the
//! longest budget and Simulates that are cancelled or too long for their
//! compute budget run beside it. Afterwards the server is alive, its log
//! has no panic, its books agree with the truth, its memory has not grown
//! much, and nothing is solved for clients that have gone.
//!
//! The good robot is judged by the server's own account, so that the test
//! fails for a defect and not for a busy machine: every observation is
//! answered, every reply leaves within its budget (plus 2 ms) of receipt
//! by its `server_time_us`, and its missed deadlines (fallbacks) while the
//! hostile load runs are no more than the same run's baseline, the robot
//! alone, explains ([`misses_explained`]). With `FREEPUSH_TEST_HOG=1` the
//! whole test runs beside a busy neighbour (a `yes > /dev/null` per core,
//! [`Hog`]).

use std::future::Future;
use std::time::{Duration, Instant};

use freepush_client::config::{ConfigBuilder, Hessian};
use freepush_client::pb;
use freepush_e2e::{
    assert_invalid_argument, effective, eventually, goal_ahead, model_plant, observation, observe,
    pose, session_config, Server, Stream, START,
};
use freepush_plant::Plant;
use freepush_proto::v1::free_push_client::FreePushClient;
use pb::control_request::Msg;
use tokio::task::JoinHandle;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::Code;

/// How long the good robot streams, s (the hostile corpus runs within).
const GOOD_SECONDS: f64 = 48.0;
/// How long it streams alone first, s: the baseline it is judged against.
const BASELINE_SECONDS: f64 = 8.0;
/// Its step budget (the default `mpc.deadline_ms`) and how late past it a
/// reply may leave, ms.
const GOOD_BUDGET_MS: f64 = 50.0;
const REPLY_SLACK_MS: f64 = 2.0;
/// The good robot's misses under the hostile load that its baseline
/// explains: its baseline rate over `replies`, plus three standard
/// deviations of that count (binomial, the rate taken as at least 1 %:
/// a baseline of 80 replies without a miss does not show a rate of 0).
fn misses_explained(replies: usize, base_misses: usize, base_replies: usize) -> f64 {
    let p = base_misses as f64 / base_replies.max(1) as f64;
    let n = replies as f64;
    n * p + 3.0 * (n * p.max(0.01) * (1.0 - p)).sqrt()
}
/// The good robot's horizon (see [`good_robot`]).
const GOOD_HORIZON: u32 = 20;
const WORKERS: &str = "2";
const MAX_SESSIONS: usize = 24;

/// What the well-behaved robot saw.
struct GoodRun {
    replies: usize,
    misses: usize,
    server_ms: Vec<f64>,
    /// Per reply: when its observation was sent (since the robot's start)
    /// and whether it missed its deadline.
    timeline: Vec<(Duration, bool)>,
}

impl GoodRun {
    /// Replies and misses of the observations sent in `[from, to)`.
    fn window(&self, from: Duration, to: Duration) -> (usize, usize) {
        let inside: Vec<_> = self
            .timeline
            .iter()
            .filter(|(t, _)| *t >= from && *t < to)
            .collect();
        (inside.len(), inside.iter().filter(|(_, m)| *m).count())
    }
}

/// A busy neighbour: one `yes > /dev/null` per core for as long as it
/// lives (killed when dropped, and with the test process if that dies).
struct Hog(Vec<std::process::Child>);

impl Hog {
    fn start() -> Self {
        use std::os::unix::process::CommandExt;
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        Hog((0..cores)
            .map(|_| {
                let mut cmd = std::process::Command::new("yes");
                cmd.stdout(std::process::Stdio::null());
                // SAFETY: prctl is async-signal-safe; nothing else runs
                // between fork and exec.
                unsafe {
                    cmd.pre_exec(|| {
                        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                        Ok(())
                    });
                }
                cmd.spawn().expect("start a CPU hog")
            })
            .collect())
    }
}

impl Drop for Hog {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A 10 Hz closed loop on the model plant with the default 50 ms budget,
/// pushing towards a goal too far to reach, for `seconds` of wall time.
/// Its horizon is short (N = 20, about a millisecond a step here) so
/// that its misses measure how the server shares the workers, not how
/// fast a machine shared with other jobs happens to solve.
async fn good_robot(mut grpc: FreePushClient<Channel>, seconds: f64) -> GoodRun {
    let config = mpc(pb::MpcSettings {
        horizon: Some(GOOD_HORIZON),
        ..Default::default()
    });
    let mut plant = model_plant(&config);
    let goal = goal_ahead(&config, 30.0, 0.0);
    let mut s = Stream::session(&mut grpc, session_config(&config, goal, "good robot"))
        .await
        .expect("the good robot's session");
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(plant.dt()));
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let started = Instant::now();
    let end = started + Duration::from_secs_f64(seconds);
    let mut run = GoodRun {
        replies: 0,
        misses: 0,
        server_ms: Vec::new(),
        timeline: Vec::new(),
    };
    let mut seq = 0;
    while Instant::now() < end {
        ticker.tick().await;
        let sent = started.elapsed();
        s.send(Msg::Observation(observe(&plant, seq))).await;
        let r = s
            .next()
            .await
            .unwrap_or_else(|e| panic!("good robot step {seq}: {e:?}"))
            .expect("the good robot's stream stays open");
        assert_eq!(r.seq, seq);
        assert!(r.v.is_finite() && r.omega.is_finite(), "{r:?}");
        assert!(!r.contact_lost && !r.goal_reached, "step {seq}: {r:?}");
        run.replies += 1;
        if r.deadline_missed {
            run.misses += 1;
            eprintln!(
                "good robot step {seq} missed at {:?}: server {} µs, solve {} µs, status {}",
                started.elapsed(),
                r.server_time_us,
                r.solve_time_us,
                r.status
            );
        }
        run.server_ms.push(r.server_time_us as f64 / 1e3);
        run.timeline.push((sent, r.deadline_missed));
        plant.step(r.v, r.omega);
        seq += 1;
    }
    s.close();
    assert!(s.next().await.expect("a clean end").is_none());
    run
}

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn mpc(m: pb::MpcSettings) -> pb::Config {
    pb::Config {
        mpc: Some(m),
        ..Default::default()
    }
}

fn robot(r: pb::RobotParams) -> pb::Config {
    pb::Config {
        robot: Some(r),
        ..Default::default()
    }
}

fn object(o: pb::ObjectParams) -> pb::Config {
    pb::Config {
        object: Some(o),
        ..Default::default()
    }
}

fn goal(x: f64) -> pb::Goal {
    pb::Goal {
        x,
        y: 0.0,
        theta: 0.0,
    }
}

fn state(values: Vec<f64>) -> Option<pb::State> {
    Some(pb::State { values })
}

/// The configurations of the corpus, each refused naming its field
/// (relative to `config`): every kind of numeric field with NaN, an
/// infinity, a huge, a tiny or a negative value, wrong lengths, unknown
/// enum numbers, the largest integers.
fn bad_configs() -> Vec<(&'static str, pb::Config, &'static str)> {
    let nan = f64::NAN;
    let inf = f64::INFINITY;
    vec![
        (
            "radius NaN",
            robot(pb::RobotParams {
                radius: Some(nan),
                ..Default::default()
            }),
            "robot.radius",
        ),
        (
            "radius 1e300",
            robot(pb::RobotParams {
                radius: Some(1e300),
                ..Default::default()
            }),
            "robot.radius",
        ),
        (
            "v_max -inf",
            robot(pb::RobotParams {
                v_max: Some(-inf),
                ..Default::default()
            }),
            "robot.v_max",
        ),
        (
            "xi_max 0",
            robot(pb::RobotParams {
                xi_max: Some(0.0),
                ..Default::default()
            }),
            "robot.xi_max",
        ),
        (
            "mass 1e-300",
            object(pb::ObjectParams {
                mass: Some(1e-300),
                ..Default::default()
            }),
            "object.mass",
        ),
        (
            "inertia inf",
            object(pb::ObjectParams {
                inertia: Some(inf),
                ..Default::default()
            }),
            "object.inertia",
        ),
        (
            "width -1",
            object(pb::ObjectParams {
                width: Some(-1.0),
                ..Default::default()
            }),
            "object.width",
        ),
        (
            "friction model 77",
            object(pb::ObjectParams {
                friction_model: 77,
                ..Default::default()
            }),
            "object.friction_model",
        ),
        (
            "horizon u32::MAX",
            mpc(pb::MpcSettings {
                horizon: Some(u32::MAX),
                ..Default::default()
            }),
            "mpc.horizon",
        ),
        (
            "substeps 0",
            mpc(pb::MpcSettings {
                substeps: Some(0),
                ..Default::default()
            }),
            "mpc.substeps",
        ),
        (
            "max_iter 4294967295",
            mpc(pb::MpcSettings {
                max_iter: Some(u32::MAX),
                ..Default::default()
            }),
            "mpc.max_iter",
        ),
        (
            "deadline 1e30",
            mpc(pb::MpcSettings {
                deadline_ms: Some(1e30),
                ..Default::default()
            }),
            "mpc.deadline_ms",
        ),
        (
            "deadline NaN",
            mpc(pb::MpcSettings {
                deadline_ms: Some(nan),
                ..Default::default()
            }),
            "mpc.deadline_ms",
        ),
        (
            "dt 1e300",
            mpc(pb::MpcSettings {
                dt: Some(1e300),
                ..Default::default()
            }),
            "mpc.dt",
        ),
        (
            "q with a NaN",
            mpc(pb::MpcSettings {
                q: vec![1.0, nan, 0.0],
                ..Default::default()
            }),
            "mpc.q[1]",
        ),
        (
            "q with 4 elements",
            mpc(pb::MpcSettings {
                q: vec![1.0; 4],
                ..Default::default()
            }),
            "mpc.q",
        ),
        (
            "r with 1 element",
            mpc(pb::MpcSettings {
                r: vec![1.0],
                ..Default::default()
            }),
            "mpc.r",
        ),
        (
            "tol 0",
            mpc(pb::MpcSettings {
                tol: Some(0.0),
                ..Default::default()
            }),
            "mpc.tol",
        ),
        (
            "hessian -3",
            mpc(pb::MpcSettings {
                hessian: -3,
                ..Default::default()
            }),
            "mpc.hessian",
        ),
        (
            "min push force inf",
            mpc(pb::MpcSettings {
                min_push_force: Some(inf),
                ..Default::default()
            }),
            "mpc.min_push_force",
        ),
    ]
}

/// The hardest Plan there is: the largest horizon and iteration limit,
/// no iteration budget, a tolerance out of reach and the longest deadline.
fn hardest_plan() -> pb::PlanRequest {
    pb::PlanRequest {
        config: Some(
            ConfigBuilder::new()
                .mpc(|m| {
                    m.horizon(200)
                        .hessian(Hessian::LimitedMemory)
                        .tol(1e-15)
                        .max_iter(10_000)
                        .cold_iterations(0)
                        .deadline_ms(freepush_config::mpc::MAX_DEADLINE_MS)
                })
                .build(),
        ),
        state: state(vec![0.0; 9]),
        goal: Some(pb::Goal {
            x: 30.0,
            y: 20.0,
            theta: 3.0,
        }),
    }
}

/// A Simulate that takes tens of seconds of computation: the stiffest
/// friction on the default box, the most controls of 0.1 s.
fn long_simulation() -> pb::SimulateRequest {
    pb::SimulateRequest {
        config: Some(object(pb::ObjectParams {
            mu: Some(5.0),
            friction_steepness: Some(1000.0),
            ..Default::default()
        })),
        x0: state(vec![0.0; 9]),
        controls: (0..freepush_config::convert::MAX_SIMULATE_CONTROLS)
            .map(|k| pb::ControlInput {
                a: if k % 2 == 0 { 100.0 } else { -100.0 },
                xi: 1000.0 * if k % 3 == 0 { 1.0 } else { -1.0 },
            })
            .collect(),
        dt: 0.06,
    }
}

async fn unary_corpus(server: &Server) {
    let mut grpc = server.grpc().await;
    // Plan: every bad configuration, bad states and goals.
    for (what, config, field) in bad_configs() {
        let err = grpc
            .plan(pb::PlanRequest {
                config: Some(config),
                state: state(vec![0.0; 9]),
                goal: Some(goal(1.5)),
            })
            .await
            .expect_err(what);
        assert_invalid_argument(&format!("Plan {what}"), &err, &format!("config.{field}"));
    }
    let plan = |state, goal| pb::PlanRequest {
        config: None,
        state,
        goal,
    };
    let nan = f64::NAN;
    for (what, request, field) in [
        ("no state", plan(None, Some(goal(1.5))), "state.values"),
        (
            "8 values",
            plan(state(vec![0.0; 8]), Some(goal(1.5))),
            "state.values",
        ),
        (
            "10 000 values",
            plan(state(vec![0.0; 10_000]), Some(goal(1.5))),
            "state.values",
        ),
        (
            "NaN value",
            plan(
                state(vec![0.0, 0.0, 0.0, nan, 0.0, 0.0, 0.0, 0.0, 0.0]),
                Some(goal(1.5)),
            ),
            "state.values[3]",
        ),
        (
            "1e300 value",
            plan(
                state(vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1e300]),
                Some(goal(1.5)),
            ),
            "state.values[8]",
        ),
        ("no goal", plan(state(vec![0.0; 9]), None), "goal"),
        (
            "goal -inf",
            plan(state(vec![0.0; 9]), Some(goal(f64::NEG_INFINITY))),
            "goal.x",
        ),
    ] {
        let err = grpc.plan(request).await.expect_err(what);
        assert_invalid_argument(&format!("Plan {what}"), &err, field);
    }
    // Extreme but accepted: answered, with finite commands.
    let huge = freepush_config::convert::MAX_MAGNITUDE;
    let reply = grpc
        .plan(plan(
            state(vec![
                huge, -huge, huge, huge, -huge, huge, -huge, huge, -huge,
            ]),
            Some(pb::Goal {
                x: -huge,
                y: huge,
                theta: huge,
            }),
        ))
        .await
        .expect("an extreme but accepted Plan is answered")
        .into_inner();
    assert!(reply.v.is_finite() && reply.omega.is_finite(), "{reply:?}");

    // Simulate: bad configurations, bad steps and states, and the limits.
    let sim = |config, x0, controls: Vec<(f64, f64)>, dt| pb::SimulateRequest {
        config,
        x0,
        controls: controls
            .into_iter()
            .map(|(a, xi)| pb::ControlInput { a, xi })
            .collect(),
        dt,
    };
    for (what, config, field) in bad_configs() {
        let err = grpc
            .simulate(sim(
                Some(config),
                state(vec![0.0; 9]),
                vec![(0.1, 0.0)],
                0.1,
            ))
            .await
            .expect_err(what);
        assert_invalid_argument(
            &format!("Simulate {what}"),
            &err,
            &format!("config.{field}"),
        );
    }
    let limit = freepush_config::convert::MAX_SIMULATE_CONTROLS;
    for (what, request, field) in [
        (
            "v = ω = 1e6",
            sim(
                None,
                state(vec![0.0, 0.0, 0.0, 1e6, 1e6, 0.0, 0.0, 0.0, 0.0]),
                vec![(0.0, 0.0)],
                0.1,
            ),
            "x0.values[3]",
        ),
        (
            "a control of 1e5",
            sim(None, state(vec![0.0; 9]), vec![(0.0, 1e5)], 0.1),
            "controls[0].xi",
        ),
        (
            "a NaN control",
            sim(None, state(vec![0.0; 9]), vec![(0.0, 0.0), (nan, 0.0)], 0.1),
            "controls[1].a",
        ),
        (
            "dt 0",
            sim(None, state(vec![0.0; 9]), vec![(0.0, 0.0)], 0.0),
            "dt",
        ),
        (
            "dt NaN",
            sim(None, state(vec![0.0; 9]), vec![(0.0, 0.0)], nan),
            "dt",
        ),
        (
            "dt 1e300",
            sim(None, state(vec![0.0; 9]), vec![(0.0, 0.0)], 1e300),
            "dt",
        ),
        (
            "too many controls",
            sim(None, state(vec![0.0; 9]), vec![(0.0, 0.0); limit + 1], 0.01),
            "controls",
        ),
        (
            "too long",
            sim(None, state(vec![0.0; 9]), vec![(0.0, 0.0); 700], 1.0),
            "controls",
        ),
        (
            "inertia 1e-6",
            sim(
                Some(object(pb::ObjectParams {
                    inertia: Some(1e-6),
                    ..Default::default()
                })),
                state(vec![0.0; 9]),
                vec![(0.0, 0.0)],
                0.1,
            ),
            "config.object.inertia",
        ),
        (
            "no start state",
            sim(None, None, vec![(0.0, 0.0)], 0.1),
            "x0.values",
        ),
    ] {
        let err = grpc.simulate(request).await.expect_err(what);
        assert_invalid_argument(&format!("Simulate {what}"), &err, field);
    }
    // At the edges of the accepted bounds: answered, every value finite.
    let fast = freepush_config::convert::MAX_SIMULATE_SPEED;
    let strong = freepush_config::convert::MAX_SIMULATE_CONTROL;
    for config in [
        None,
        Some(robot(pb::RobotParams {
            radius: Some(5.0),
            ..Default::default()
        })),
        Some(object(pb::ObjectParams {
            depth: Some(0.01),
            width: Some(0.05),
            mass: Some(1e4),
            mu: Some(5.0),
            friction_steepness: Some(1000.0),
            ..Default::default()
        })),
    ] {
        let reply = grpc
            .simulate(sim(
                config.clone(),
                state(vec![huge, -huge, 3.0, fast, -fast, 1.0, 0.1, fast, -fast]),
                vec![(strong, -strong), (-strong, strong), (0.0, 0.0)],
                0.1,
            ))
            .await;
        match reply {
            Ok(r) => {
                let r = r.into_inner();
                assert_eq!(r.states.len(), 3);
                for s in &r.states {
                    assert!(
                        s.values.iter().all(|v| v.is_finite()),
                        "a Simulate reply with a non-finite value: {s:?} ({config:?})"
                    );
                }
            }
            // The documented answer when the model diverges.
            Err(e) => assert_invalid_argument("diverging simulation", &e, "controls[0]"),
        }
    }
    // A message over the 1 MiB limit.
    let err = grpc
        .plan(plan(state(vec![0.5; 200_000]), Some(goal(1.5))))
        .await
        .expect_err("an oversized Plan");
    assert_eq!(err.code(), Code::OutOfRange, "{err:?}");
}

/// What the server must answer a stream that sends `messages`: the
/// first error status, within 10 s.
async fn stream_refusal(grpc: &mut FreePushClient<Channel>, messages: Vec<Msg>) -> tonic::Status {
    let (tx, rx) = tokio::sync::mpsc::channel(messages.len().max(1));
    for m in messages {
        tx.send(pb::ControlRequest { msg: Some(m) }).await.unwrap();
    }
    let refused = async {
        let mut replies = match grpc.control(ReceiverStream::new(rx)).await {
            Ok(r) => r.into_inner(),
            Err(status) => return status,
        };
        loop {
            match replies.message().await {
                Ok(Some(_)) => continue,
                Ok(None) => panic!("the stream ended without an error"),
                Err(status) => return status,
            }
        }
    };
    let status = tokio::time::timeout(Duration::from_secs(10), refused)
        .await
        .expect("a refusal within 10 s");
    drop(tx);
    status
}

async fn stream_corpus(server: &Server) {
    let mut grpc = server.grpc().await;
    let config = pb::Config::default();
    let model = effective(&config).model();
    let good_config = || {
        Msg::Config(session_config(
            &config,
            goal_ahead(&config, 1.0, 0.0),
            "corpus",
        ))
    };
    let obs = |t: f64, seq| Msg::Observation(observation(&model, &START, t, seq));

    // Every bad configuration, on a stream.
    for (what, bad, field) in bad_configs() {
        let status = stream_refusal(
            &mut grpc,
            vec![Msg::Config(session_config(&bad, goal(1.0), what))],
        )
        .await;
        assert_invalid_argument(
            &format!("Control {what}"),
            &status,
            &format!("config.{field}"),
        );
    }
    let nan = f64::NAN;
    let mut no_goal = session_config(&config, goal(1.0), "no goal");
    no_goal.goal = None;
    let mut bad_tolerance = session_config(&config, goal(1.0), "tolerance");
    bad_tolerance.contact_tolerance = Some(f64::INFINITY);
    let mut nan_robot = observation(&model, &START, 0.1, 1);
    nan_robot.robot = pose([0.0, nan, 0.0]);
    let mut no_object = observation(&model, &START, 0.1, 1);
    no_object.object = None;
    let mut huge_twist = observation(&model, &START, 0.1, 1);
    huge_twist.object_twist = Some(pb::Twist2D {
        vx: 1e300,
        vy: 0.0,
        omega: 0.0,
    });
    let mut inf_time = observation(&model, &START, 0.1, 1);
    inf_time.client_time = f64::INFINITY;
    let tiny = f64::from_bits(1);
    for (what, messages, field) in [
        ("no goal", vec![Msg::Config(no_goal)], "goal"),
        (
            "contact tolerance inf",
            vec![Msg::Config(bad_tolerance)],
            "contact_tolerance",
        ),
        (
            "a NaN robot pose",
            vec![good_config(), Msg::Observation(nan_robot)],
            "observation.robot.y",
        ),
        (
            "no object pose",
            vec![good_config(), Msg::Observation(no_object)],
            "observation.object",
        ),
        (
            "a twist of 1e300",
            vec![good_config(), Msg::Observation(huge_twist)],
            "observation.object_twist.vx",
        ),
        (
            "an infinite time",
            vec![good_config(), Msg::Observation(inf_time)],
            "observation.client_time",
        ),
        (
            "observations a few ulps apart",
            vec![
                good_config(),
                obs(0.0, 0),
                Msg::Observation({
                    let mut o = observation(&model, &START, tiny, 1);
                    o.object = o.object.map(|p| pb::Pose2D { y: p.y + 0.01, ..p });
                    o
                }),
            ],
            "observation.client_time",
        ),
        (
            "a NaN goal",
            vec![
                good_config(),
                Msg::Goal(pb::Goal {
                    x: nan,
                    y: 0.0,
                    theta: 0.0,
                }),
            ],
            "goal.x",
        ),
    ] {
        let status = stream_refusal(&mut grpc, messages).await;
        assert_invalid_argument(&format!("Control {what}"), &status, field);
    }
    // Empty messages, messages out of order.
    let empty = {
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        tx.send(pb::ControlRequest { msg: None }).await.unwrap();
        let mut replies = grpc
            .control(ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        replies.message().await.expect_err("an empty message")
    };
    assert_invalid_argument("Control empty message", &empty, "msg");
    for (what, messages) in [
        ("an observation first", vec![obs(0.0, 0)]),
        ("a goal first", vec![Msg::Goal(goal(1.0))]),
        ("a second config", vec![good_config(), good_config()]),
    ] {
        let status = stream_refusal(&mut grpc, messages).await;
        assert_eq!(
            status.code(),
            Code::FailedPrecondition,
            "{what}: {status:?}"
        );
    }
    // Time running backwards and repeated sequence numbers are answered.
    let mut s = Stream::session(
        &mut grpc,
        session_config(&config, goal_ahead(&config, 1.0, 0.0), "backwards"),
    )
    .await
    .unwrap();
    for (t, seq) in [(5.0, 7), (4.0, 7), (-1e6, 3), (4.0, 3)] {
        s.send(obs(t, seq)).await;
        let r = s.next().await.unwrap().unwrap();
        assert_eq!(r.seq, seq);
        assert!(r.v.is_finite() && r.omega.is_finite());
    }
    s.close();
    assert!(s.next().await.unwrap().is_none());
    // An oversized message on a stream.
    let mut big = session_config(&config, goal(1.0), "big");
    big.session_name = "x".repeat(2 << 20);
    let status = stream_refusal(&mut grpc, vec![Msg::Config(big)]).await;
    assert_eq!(status.code(), Code::OutOfRange, "{status:?}");
}

/// A client that floods its stream with observations for `seconds` (of
/// the start state, or of random states that are hard to plan for) and
/// reads the replies, then goes away without closing.
async fn flooder(server: &Server, seconds: f64, hard: bool, seed: u64) -> (u64, u64) {
    let mut grpc = server.grpc().await;
    let config = pb::Config::default();
    let model = effective(&config).model();
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    let goal = goal_ahead(&config, 20.0, 0.0);
    tx.send(pb::ControlRequest {
        msg: Some(Msg::Config(session_config(&config, goal, "flooder"))),
    })
    .await
    .unwrap();
    let mut replies = grpc
        .control(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let answered = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let count = answered.clone();
    let reader = tokio::spawn(async move {
        loop {
            match replies.message().await {
                Ok(Some(r)) => {
                    assert!(r.v.is_finite() && r.omega.is_finite());
                    count.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
                Ok(None) => break,
                Err(e) => {
                    eprintln!("flooder {seed}: {e:?}");
                    break;
                }
            }
        }
    });
    let mut rng = seed | 1;
    let mut uniform = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    let mut seq = 0u64;
    while Instant::now() < end && seq < 2_000_000 {
        let x = if hard {
            let mut u = || uniform();
            [
                0.0,
                0.0,
                6.0 * u(),
                0.15 + 0.3 * u(),
                u(),
                2.0 * u(),
                0.5 * u(),
                2.0 * u(),
                u(),
            ]
        } else {
            START
        };
        let o = observation(&model, &x, seq as f64 * 1e-3, seq);
        if tx
            .send(pb::ControlRequest {
                msg: Some(Msg::Observation(o)),
            })
            .await
            .is_err()
        {
            break;
        }
        seq += 1;
        if seq.is_multiple_of(32) {
            tokio::task::yield_now().await;
        }
    }
    // Gone without a goodbye: the reply stream is dropped (RST_STREAM).
    reader.abort();
    let _ = reader.await;
    drop(tx);
    (seq, answered.load(std::sync::atomic::Ordering::Relaxed))
}

/// `n` streams that open and are abandoned in the middle: before the
/// config, after it, after an observation, or with their requests closed
/// and their replies never read.
async fn abandoners(server: &Server, n: usize) {
    let mut grpc = server.grpc().await;
    let config = pb::Config::default();
    let model = effective(&config).model();
    for k in 0..n {
        let mut s = match Stream::open(&mut grpc).await {
            Ok(s) => s,
            // Over --max-sessions while the others are still going away.
            Err(e) => {
                assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
                tokio::time::sleep(Duration::from_millis(20)).await;
                continue;
            }
        };
        if k % 4 >= 1 {
            s.send(Msg::Config(session_config(
                &config,
                goal_ahead(&config, 1.0, 0.0),
                "abandoned",
            )))
            .await;
        }
        if k % 4 >= 2 {
            s.send(Msg::Observation(observation(&model, &START, 0.0, 0)))
                .await;
        }
        if k % 4 == 3 {
            s.close();
        }
        tokio::time::sleep(Duration::from_millis(5 * (k % 7) as u64)).await;
        drop(s);
    }
}

/// Cancelled Simulates: each long one is given up by its client after
/// 200 ms; then as many short ones as there are Simulate slots must go
/// through at once, so the cancelled ones neither kept their slots nor
/// their work.
async fn cancelled_simulates(server: &Server, n: usize) {
    let client = server.client().await;
    let mut cancelled = Vec::new();
    for _ in 0..n {
        let c = client.clone();
        cancelled.push(tokio::spawn(async move {
            tokio::time::timeout(Duration::from_millis(200), c.simulate(long_simulation())).await
        }));
    }
    for h in cancelled {
        assert!(
            h.await.unwrap().is_err(),
            "a long Simulate finished in 200 ms"
        );
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let started = Instant::now();
    let short = pb::SimulateRequest {
        config: None,
        x0: state(vec![0.0; 9]),
        controls: vec![pb::ControlInput { a: 0.1, xi: 0.0 }; 10],
        dt: 0.1,
    };
    let mut quick = Vec::new();
    for _ in 0..WORKERS.parse::<usize>().unwrap() {
        let c = client.clone();
        let r = short.clone();
        quick.push(tokio::spawn(async move { c.simulate(r).await }));
    }
    for h in quick {
        h.await
            .unwrap()
            .expect("a short Simulate after the cancelled ones");
    }
    let took = started.elapsed();
    eprintln!("short Simulates after {n} cancelled long ones: {took:?}");
    assert!(
        took < Duration::from_secs(2),
        "the cancelled Simulates still held their slots: {took:?}"
    );
}

/// Runs `f` on the runtime and returns its handle.
fn spawn<F: Future + Send + 'static>(f: F) -> JoinHandle<F::Output>
where
    F::Output: Send + 'static,
{
    tokio::spawn(f)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_requests_and_load_leave_the_server_and_a_good_robot_unharmed() {
    // Beside a busy neighbour when asked (FREEPUSH_TEST_HOG=1).
    let _hog = std::env::var("FREEPUSH_TEST_HOG")
        .is_ok_and(|v| v == "1")
        .then(Hog::start);
    let test_started = Instant::now();
    let max_sessions = MAX_SESSIONS.to_string();
    let server = std::sync::Arc::new(Server::start(&[
        "--workers",
        WORKERS,
        "--max-sessions",
        &max_sessions,
    ]));
    let client = server.client().await;
    let workers_before = server.workers();
    let good_started = Instant::now();
    let good = spawn(good_robot(server.grpc().await, GOOD_SECONDS));
    // Warmed up: the good robot's session is there and solving.
    assert!(
        eventually(Duration::from_secs(10), || async {
            client.stats().await.unwrap().solves >= 5
        })
        .await
    );
    let rss_before = server.rss_bytes();
    // The baseline: the robot alone.
    tokio::time::sleep(
        Duration::from_secs_f64(BASELINE_SECONDS).saturating_sub(good_started.elapsed()),
    )
    .await;
    let hostile_from = good_started.elapsed();

    // 1. The corpus of bad requests.
    let t = Instant::now();
    eprintln!("corpus from {:?}", test_started.elapsed());
    unary_corpus(&server).await;
    eprintln!("unary corpus: {:?}", t.elapsed());
    stream_corpus(&server).await;
    eprintln!("corpus: {:?}", t.elapsed());

    // 2. Hostile load, all at once: floods, abandoned streams, Plans with
    // the longest budget, cancelled Simulates, a Simulate over its budget.
    let t = Instant::now();
    let flood_seconds = 8.0;
    let floods: Vec<_> = (0..4u64)
        .map(|k| {
            let server = server.clone();
            spawn(async move { flooder(&server, flood_seconds, k % 2 == 1, 7 + k).await })
        })
        .collect();
    let abandon = {
        let server = server.clone();
        spawn(async move { abandoners(&server, 40).await })
    };
    // The first may find a worker without sessions and keep its whole
    // budget (new sessions then go elsewhere), the second finds every
    // worker shared and is cut to a slice.
    let plans: Vec<_> = (0..2)
        .map(|k| {
            let c = client.clone();
            spawn(async move {
                tokio::time::sleep(Duration::from_millis(1500 * k)).await;
                let started = Instant::now();
                let r = c
                    .plan(hardest_plan())
                    .await
                    .expect("the hardest Plan is answered");
                (started.elapsed(), r.status, r.solve_time_us)
            })
        })
        .collect();
    let plan_cancelled = {
        let mut grpc = server.grpc().await;
        spawn(async move {
            let mut request = tonic::Request::new(pb::PlanRequest {
                config: None,
                state: state(vec![0.0; 9]),
                goal: Some(goal(1.5)),
            });
            // Gone before any solve could answer it.
            request.set_timeout(Duration::from_millis(1));
            grpc.plan(request)
                .await
                .expect_err("a Plan past its client's deadline")
        })
    };
    let cancels = {
        let server = server.clone();
        spawn(async move { cancelled_simulates(&server, 4).await })
    };
    let over_budget = {
        let mut grpc = server.grpc().await;
        spawn(async move {
            tokio::time::sleep(Duration::from_secs(1)).await;
            let started = Instant::now();
            let status = grpc
                .simulate(long_simulation())
                .await
                .expect_err("a Simulate over its compute budget");
            (started.elapsed(), status)
        })
    };
    for (k, f) in floods.into_iter().enumerate() {
        let (sent, answered) = f.await.unwrap();
        eprintln!("flooder {k}: sent {sent} observations, {answered} answered");
    }
    abandon.await.unwrap();
    for p in plans {
        let (took, status, solve_us) = p.await.unwrap();
        eprintln!("hardest Plan: {took:?}, status {status}, solve {solve_us} µs");
    }
    // tonic answers a request past its grpc-timeout with CANCELLED.
    let status = plan_cancelled.await.unwrap();
    assert_eq!(status.code(), Code::Cancelled, "{status:?}");
    cancels.await.unwrap();
    let (took, status) = over_budget.await.unwrap();
    eprintln!("Simulate over budget: {took:?}: {status:?}");
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(took < Duration::from_secs(20), "{took:?}");
    eprintln!("hostile load: {:?}", t.elapsed());
    let hostile_to = good_started.elapsed();

    // 3. The books: only the good robot is left, and nothing is solved for
    // the clients that have gone.
    assert!(
        eventually(Duration::from_secs(10), || async {
            client.stats().await.unwrap().active_sessions == 1
        })
        .await,
        "sessions left over: {:?}",
        client.stats().await.unwrap().sessions
    );
    let before = client.stats().await.unwrap();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let after = client.stats().await.unwrap();
    let solved = after.solves - before.solves;
    assert!(
        solved <= 25,
        "{solved} solves in 2 s with only a 10 Hz robot left"
    );

    // 4. --max-sessions: the places are all free again. (The fillers
    // are cheap, N = 2 at 1 Hz, so that admission control, which counts
    // a prior for each until it is measured, takes them all.)
    {
        let mut grpc = server.grpc().await;
        let config = pb::Config {
            mpc: Some(pb::MpcSettings {
                horizon: Some(2),
                dt: Some(1.0),
                ..Default::default()
            }),
            ..Default::default()
        };
        let mut open = Vec::new();
        let refused = loop {
            assert!(
                open.len() <= MAX_SESSIONS,
                "no refusal beyond --max-sessions"
            );
            match Stream::open(&mut grpc).await {
                Ok(s) => {
                    s.send(Msg::Config(session_config(
                        &config,
                        goal_ahead(&config, 1.0, 0.0),
                        "filler",
                    )))
                    .await;
                    open.push(s);
                }
                Err(e) => break e,
            }
            if open.len() + 1 == MAX_SESSIONS {
                // The next one is one too many.
                break Stream::refusal(&mut grpc).await;
            }
        };
        assert_eq!(refused.code(), Code::ResourceExhausted, "{refused:?}");
        assert_eq!(open.len() + 1, MAX_SESSIONS, "refused too early");
        drop(open);
    }

    // 5. The good robot, and the server after all this.
    let run = good.await.unwrap();
    eprintln!(
        "good robot: {} replies, {} misses, server p50 {:.1} p99 {:.1} max {:.1} ms",
        run.replies,
        run.misses,
        quantile(&run.server_ms, 0.5),
        quantile(&run.server_ms, 0.99),
        quantile(&run.server_ms, 1.0)
    );
    assert!(
        run.replies >= (GOOD_SECONDS * 10.0 * 0.9) as usize,
        "{}",
        run.replies
    );
    // By the server's own account: every reply on time...
    let late: Vec<_> = run
        .server_ms
        .iter()
        .filter(|ms| **ms > GOOD_BUDGET_MS + REPLY_SLACK_MS)
        .collect();
    assert!(
        late.is_empty(),
        "good robot replies past {GOOD_BUDGET_MS} + {REPLY_SLACK_MS} ms of receipt: {late:?}"
    );
    // ...and no more fallbacks under the hostile load than alone.
    let (base_replies, base_misses) = run.window(Duration::ZERO, hostile_from);
    let (load_replies, load_misses) = run.window(hostile_from, hostile_to);
    let rate = |m: usize, n: usize| 100.0 * m as f64 / n.max(1) as f64;
    eprintln!(
        "good robot misses: baseline {base_misses} of {base_replies} ({:.1} %), \
         under hostile load {load_misses} of {load_replies} ({:.1} %)",
        rate(base_misses, base_replies),
        rate(load_misses, load_replies)
    );
    assert!(base_replies >= 50, "{base_replies}");
    let explained = misses_explained(load_replies, base_misses, base_replies);
    assert!(
        load_misses as f64 <= explained,
        "the hostile load cost the good robot deadlines: {load_misses} of {load_replies} \
         (the baseline, {base_misses} of {base_replies} alone, explains {explained:.1})"
    );
    let rss_after = server.rss_bytes();
    eprintln!(
        "front RSS: {:.1} MiB before, {:.1} MiB after",
        rss_before as f64 / 1048576.0,
        rss_after as f64 / 1048576.0
    );
    assert!(
        rss_after < rss_before + (50 << 20),
        "RSS grew from {rss_before} to {rss_after} bytes"
    );
    assert!(
        eventually(Duration::from_secs(5), || async {
            client.stats().await.unwrap().active_sessions == 0
        })
        .await
    );
    assert!(freepush_e2e::alive(server.pid()), "the server is gone");
    assert_eq!(server.workers(), workers_before, "a worker died");
    let reply = client
        .plan_from(pb::Config::default(), &[0.0; 9], goal(1.5))
        .await
        .expect("still serving");
    assert!(reply.v.is_finite());
    let panics = server.panics();
    assert!(panics.is_empty(), "the server panicked: {panics:#?}");
    eprintln!("hostile test: {:?}", test_started.elapsed());
    assert!(test_started.elapsed() < Duration::from_secs(120));
}
