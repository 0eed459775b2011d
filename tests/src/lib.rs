//! Helpers for the end-to-end tests: find the built binaries, start the
//! real `freepush-server serve` on `127.0.0.1:0` behind a guard that stops
//! it on drop, connect a client (the client library's, or the raw gRPC
//! stubs), drive a Control stream message by message, run a closed-loop
//! push, look at the server's worker processes and its metrics.
//!
//! The binaries are looked up in the target directory of the running test
//! (`target/release/deps/<test>` → `target/release/freepush-server`).
//! `cargo test` builds the test's own dependencies, not other packages'
//! binaries: build them first with `cargo build --release --bins`.
//!
//! Nothing here links the server's library or a solver: where a test needs
//! what the controller computes in process, it asks the binary's offline
//! `freepush-server plan` ([`offline_plan`]); the model and the settings
//! come from `freepush-model` and `freepush-config`.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use freepush_client::closed_loop::{self, LoopOptions, LoopOutcome};
use freepush_client::{connect, Client, ConnectOptions};
use freepush_model::{Model, State, NX};
use freepush_plant::model::ModelPlant;
use freepush_plant::Plant;
use freepush_proto::v1::free_push_client::FreePushClient;
use freepush_proto::v1::{self as pb, control_request::Msg};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

pub mod pki;

/// `target/<profile>/`, the directory of the workspace's binaries.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current_exe");
    let deps = exe.parent().expect("test binary has a directory");
    if deps.file_name().is_some_and(|n| n == "deps") {
        deps.parent().expect("target/<profile>").to_path_buf()
    } else {
        deps.to_path_buf()
    }
}

/// The path of workspace binary `name`; panics with the build command when missing.
pub fn binary(name: &str) -> PathBuf {
    let path = bin_dir().join(name);
    assert!(
        path.is_file(),
        "{} is missing: build the binaries first with `cargo build --release --bins` \
         (the e2e tests run the real {name})",
        path.display()
    );
    path
}

pub fn server_binary() -> PathBuf {
    binary("freepush-server")
}

pub fn cli_binary() -> PathBuf {
    binary("freepush")
}

/// What the server prints on stdout once it listens (its only output there).
pub const LISTENING_PREFIX: &str = "freepush-server listening on ";
/// Lines of the server's stderr kept for the failure report.
const STDERR_LINES: usize = 2000;

/// A running `freepush-server serve --listen 127.0.0.1:0`; stopped when
/// dropped (SIGTERM, then SIGKILL after 5 s), and its log printed when the
/// test is failing. Everything it prints on stdout after the listening
/// line is kept ([`Server::stdout_after_listening`]).
pub struct Server {
    child: Child,
    address: String,
    port: u16,
    stdout: Option<JoinHandle<String>>,
    stderr: Arc<Mutex<VecDeque<String>>>,
    /// Every log line that mentions a panic, however long the log grows.
    panics: Arc<Mutex<Vec<String>>>,
    status: Option<ExitStatus>,
}

impl Server {
    /// Starts the server with `serve`'s extra flags `args`, its workers not
    /// seeding templates (`--no-seed-templates`): a session's first reply is
    /// then the in-process cold solve ([`offline_plan`]), which the tests
    /// check, and the server is up in a fraction of a second.
    pub fn start(args: &[&str]) -> Self {
        Self::start_on("127.0.0.1:0", args)
    }

    /// Starts the server as deployed: its workers seed the default
    /// configuration's templates (1–2 s before it answers).
    pub fn start_seeded(args: &[&str]) -> Self {
        Self::spawn("127.0.0.1:0", args, true)
    }

    /// Starts the server on `listen` (for example an address a previous
    /// server of the test had), without seeding, as [`Server::start`].
    pub fn start_on(listen: &str, args: &[&str]) -> Self {
        Self::spawn(listen, args, false)
    }

    fn spawn(listen: &str, args: &[&str], seeded: bool) -> Self {
        let mut cmd = Command::new(server_binary());
        cmd.args(["serve", "--listen", listen]);
        if !seeded {
            cmd.arg("--no-seed-templates");
        }
        cmd.args(args)
            .env("FREEPUSH_LOG", "info,freepush_server=debug")
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        {
            use std::os::unix::process::CommandExt;
            // SAFETY: prctl is async-signal-safe; nothing else runs between
            // fork and exec. A test process that dies leaves no server behind.
            unsafe {
                cmd.pre_exec(|| {
                    libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                    Ok(())
                });
            }
        }
        let mut child = cmd.spawn().expect("spawn freepush-server");

        let stderr = Arc::new(Mutex::new(VecDeque::new()));
        let panics = Arc::new(Mutex::new(Vec::new()));
        let err = child.stderr.take().expect("stderr is piped");
        let buf = Arc::clone(&stderr);
        let panic_lines = Arc::clone(&panics);
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                if line.contains("panicked") {
                    panic_lines
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .push(line.clone());
                }
                let mut b = buf.lock().unwrap_or_else(|p| p.into_inner());
                if b.len() == STDERR_LINES {
                    b.pop_front();
                }
                b.push_back(line);
            }
        });
        let out = child.stdout.take().expect("stdout is piped");
        let (tx, rx) = std::sync::mpsc::channel();
        let stdout = std::thread::spawn(move || {
            let mut out = BufReader::new(out);
            let mut first = String::new();
            let _ = out.read_line(&mut first);
            let _ = tx.send(first);
            let mut rest = String::new();
            let _ = out.read_to_string(&mut rest);
            rest
        });

        let mut server = Server {
            child,
            address: String::new(),
            port: 0,
            stdout: Some(stdout),
            stderr,
            panics,
            status: None,
        };
        let line = match rx.recv_timeout(Duration::from_secs(30)) {
            Ok(line) => line,
            Err(e) => panic!(
                "freepush-server printed no listening line ({e}); exit: {:?}",
                server.try_wait()
            ),
        };
        let bound: std::net::SocketAddr = line
            .trim()
            .strip_prefix(LISTENING_PREFIX)
            .and_then(|a| a.parse().ok())
            .unwrap_or_else(|| panic!("unexpected first line {line:?}"));
        server.port = bound.port();
        server.address = format!("http://{bound}");
        server
    }

    /// `http://127.0.0.1:PORT`.
    pub fn address(&self) -> &str {
        &self.address
    }

    pub fn port(&self) -> u16 {
        self.port
    }

    /// `https://localhost:PORT`, for a server started with TLS
    /// ([`pki::Pki::serve_flags`]).
    pub fn https_address(&self) -> String {
        format!("https://localhost:{}", self.port)
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The client library connected to the server.
    pub async fn client(&self) -> Client {
        connect(
            self.address(),
            ConnectOptions {
                timeout: Duration::from_secs(10),
                ..Default::default()
            },
        )
        .await
        .expect("connect to the test server")
    }

    /// The generated gRPC stub connected to the server.
    pub async fn grpc(&self) -> FreePushClient<Channel> {
        FreePushClient::new(self.channel().await)
    }

    /// A channel to the server (for the health and reflection stubs).
    pub async fn channel(&self) -> Channel {
        Channel::from_shared(self.address.clone())
            .expect("a valid address")
            .connect()
            .await
            .expect("connect to the test server")
    }

    /// Sends `signal` (for example `libc::SIGTERM`) to the server.
    pub fn signal(&self, signal: i32) {
        if self.status.is_some() {
            return;
        }
        // SAFETY: kill(2) on our own child.
        let rc = unsafe { libc::kill(self.child.id() as libc::pid_t, signal) };
        assert_eq!(rc, 0, "kill: {}", std::io::Error::last_os_error());
    }

    /// The exit status, once it has exited.
    pub fn try_wait(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            self.status = self.child.try_wait().expect("waitpid");
        }
        self.status
    }

    /// Waits up to `within` for the server to exit (without blocking the runtime).
    pub async fn wait_exit(&mut self, within: Duration) -> Option<ExitStatus> {
        let end = Instant::now() + within;
        loop {
            if let Some(s) = self.try_wait() {
                return Some(s);
            }
            if Instant::now() >= end {
                return None;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// The server's worker processes, by pid (ascending).
    pub fn workers(&self) -> Vec<u32> {
        children(self.pid())
    }

    /// What the server printed on stdout after its listening line, read to
    /// the end of the pipe: call it once the server has exited.
    pub async fn stdout_after_listening(&mut self) -> String {
        let handle = self.stdout.take().expect("stdout read once");
        let end = Instant::now() + Duration::from_secs(5);
        while !handle.is_finished() {
            assert!(
                Instant::now() < end,
                "the server's stdout stayed open after it exited"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        handle.join().expect("stdout reader")
    }

    /// Every line of the server's log (front and workers) so far that
    /// contains "panicked", from the start (not only the buffered tail).
    pub fn panics(&self) -> Vec<String> {
        self.panics
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// The front process's resident set size (`VmRSS`), bytes.
    pub fn rss_bytes(&self) -> u64 {
        rss_bytes(self.pid())
    }

    /// The buffered stderr lines (the log).
    pub fn stderr_tail(&self) -> String {
        let b = self.stderr.lock().unwrap_or_else(|p| p.into_inner());
        b.iter().cloned().collect::<Vec<_>>().join("\n")
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if self.try_wait().is_none() {
            // SAFETY: kill(2) on our own child (not yet reaped).
            unsafe {
                libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
            }
            let end = Instant::now() + Duration::from_secs(5);
            while self.try_wait().is_none() && Instant::now() < end {
                std::thread::sleep(Duration::from_millis(20));
            }
            if self.try_wait().is_none() {
                let _ = self.child.kill();
                let _ = self.child.wait();
            }
        }
        if std::thread::panicking() {
            // Give the reader a moment to collect the last lines.
            std::thread::sleep(Duration::from_millis(100));
            eprintln!(
                "---- freepush-server log (pid {}) ----\n{}\n---- end of log ----",
                self.child.id(),
                self.stderr_tail()
            );
        }
    }
}

/// Process ids whose parent is `pid` (zombies excluded), ascending.
pub fn children(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir("/proc").expect("/proc").flatten() {
        let Ok(child) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{child}/stat")) else {
            continue;
        };
        // pid (comm) state ppid ...
        let after = &stat[stat.rfind(')').expect("(comm)") + 2..];
        let ppid: u32 = after
            .split(' ')
            .nth(1)
            .and_then(|p| p.parse().ok())
            .expect("ppid");
        if ppid == pid && !after.starts_with('Z') {
            out.push(child);
        }
    }
    out.sort();
    out
}

/// `VmRSS` of process `pid` from `/proc/<pid>/status`, bytes.
pub fn rss_bytes(pid: u32) -> u64 {
    let status =
        std::fs::read_to_string(format!("/proc/{pid}/status")).expect("/proc/<pid>/status");
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS in /proc/<pid>/status");
    kb * 1024
}

/// Whether process `pid` exists and is not a zombie.
pub fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| !s[s.rfind(')').expect("(comm)") + 2..].starts_with('Z'))
        .unwrap_or(false)
}

/// A free TCP port on 127.0.0.1 (for `--metrics-listen`).
pub fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind 127.0.0.1:0");
    l.local_addr().expect("local_addr").port()
}

/// `GET /metrics` from the Prometheus listener at `address`: the whole
/// HTTP response, status line first.
pub async fn metrics(address: &str) -> String {
    let address = address.to_string();
    tokio::task::spawn_blocking(move || {
        use std::io::Write;
        let mut c = std::net::TcpStream::connect(&address).expect("connect to the metrics");
        c.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
            .expect("send the request");
        let mut s = String::new();
        c.read_to_string(&mut s).expect("read the metrics");
        s
    })
    .await
    .expect("metrics task")
}

/// Where the robot starts: everything zero, in contact at the face centre.
pub const START: State = [0.0; NX];
/// The object goal of the lock-step sessions, `[x, y, θ]`.
pub const GOAL: [f64; 3] = [1.8, 0.3, 0.0];

pub fn goal_msg(g: [f64; 3]) -> pb::Goal {
    pb::Goal {
        x: g[0],
        y: g[1],
        theta: g[2],
    }
}

pub fn pose(p: [f64; 3]) -> Option<pb::Pose2D> {
    Some(pb::Pose2D {
        x: p[0],
        y: p[1],
        theta: p[2],
    })
}

/// What a sensor without object twist sees of state `x` at time `t`.
pub fn observed(model: &Model, x: &State, t: f64) -> freepush_model::Observation {
    freepush_model::Observation {
        time: t,
        robot: [x[0], x[1], x[2]],
        v: x[3],
        omega: x[4],
        object: model.object_pose(x),
        object_twist: None,
    }
}

/// The observation message of state `x` at time `t`, numbered `seq`
/// (no object twist).
pub fn observation(model: &Model, x: &State, t: f64, seq: u64) -> pb::Observation {
    freepush_config::convert::observation_msg(seq, &observed(model, x, t))
}

/// The defaults with a solve deadline of `deadline_ms`.
pub fn deadline_config(deadline_ms: f64) -> pb::Config {
    pb::Config {
        mpc: Some(pb::MpcSettings {
            deadline_ms: Some(deadline_ms),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// The effective configuration of [`deadline_config`].
pub fn effective_config(deadline_ms: f64) -> freepush_config::Config {
    effective(&deadline_config(deadline_ms))
}

/// A session config pushing to `goal` with `config`.
pub fn session_config(config: &pb::Config, goal: pb::Goal, name: &str) -> pb::SessionConfig {
    pb::SessionConfig {
        config: Some(config.clone()),
        goal: Some(goal),
        session_name: name.to_string(),
        ..Default::default()
    }
}

/// The session of the lock-step tests: to [`GOAL`] with the defaults and
/// `deadline_ms`, replies carrying the plan.
pub fn goal_session(deadline_ms: f64, name: &str) -> pb::SessionConfig {
    pb::SessionConfig {
        include_plan: true,
        ..session_config(&deadline_config(deadline_ms), goal_msg(GOAL), name)
    }
}

/// One Control stream on the raw gRPC stub, message by message.
pub struct Stream {
    tx: Option<mpsc::Sender<pb::ControlRequest>>,
    rx: tonic::Streaming<pb::ControlReply>,
}

impl Stream {
    pub async fn open(client: &mut FreePushClient<Channel>) -> Result<Stream, tonic::Status> {
        let (tx, rx) = mpsc::channel(64);
        let replies = client.control(ReceiverStream::new(rx)).await?.into_inner();
        Ok(Stream {
            tx: Some(tx),
            rx: replies,
        })
    }

    /// Opens a stream and sends `config` first.
    pub async fn session(
        client: &mut FreePushClient<Channel>,
        config: pb::SessionConfig,
    ) -> Result<Stream, tonic::Status> {
        let s = Self::open(client).await?;
        s.send(Msg::Config(config)).await;
        Ok(s)
    }

    /// The status a stream that the server refuses ends with (at the open,
    /// or as its first answer).
    pub async fn refusal(client: &mut FreePushClient<Channel>) -> tonic::Status {
        match Self::open(client).await {
            Err(e) => e,
            Ok(mut s) => s.next().await.expect_err("the stream to be refused"),
        }
    }

    pub async fn send(&self, msg: Msg) {
        // The server may have ended the stream already; its status comes with `next`.
        if let Some(tx) = &self.tx {
            let _ = tx.send(pb::ControlRequest { msg: Some(msg) }).await;
        }
    }

    /// The next reply: `Ok(None)` when the stream ended cleanly, the
    /// status when the server ended it. Panics after 20 s of silence.
    pub async fn next(&mut self) -> Result<Option<pb::ControlReply>, tonic::Status> {
        tokio::time::timeout(Duration::from_secs(20), self.rx.message())
            .await
            .expect("reply within 20 s")
    }

    /// Ends the request stream (the client is done).
    pub fn close(&mut self) {
        self.tx = None;
    }
}

/// `freepush-server plan` (the controller in process, one cold solve)
/// of `state` to `goal` with `config`: its JSON output, and the command
/// read exactly from the text (a JSON parser may round the last bit).
pub async fn offline_plan(config: &pb::Config, state: &State, goal: [f64; 3]) -> OfflinePlan {
    let input = serde_json::json!({
        "config": config,
        "state": state,
        "goal": goal,
    })
    .to_string();
    let out = tokio::task::spawn_blocking(move || {
        use std::io::Write;
        let mut child = Command::new(server_binary())
            .arg("plan")
            .env("FREEPUSH_LOG", "warn")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("run freepush-server plan");
        child
            .stdin
            .take()
            .expect("stdin is piped")
            .write_all(input.as_bytes())
            .expect("write the plan input");
        child.wait_with_output().expect("freepush-server plan")
    })
    .await
    .expect("plan task");
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "freepush-server plan: {}\n{text}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_str(&text).expect("plan prints JSON");
    OfflinePlan {
        v: top_level_number(&text, "v"),
        omega: top_level_number(&text, "omega"),
        json,
    }
}

/// What `freepush-server plan` printed.
#[derive(Debug, Clone)]
pub struct OfflinePlan {
    pub v: f64,
    pub omega: f64,
    pub json: serde_json::Value,
}

/// The number after the first `"key":` of compact JSON `text`, parsed by
/// the standard library (correctly rounded).
fn top_level_number(text: &str, key: &str) -> f64 {
    let tag = format!("\"{key}\":");
    let i = text
        .find(&tag)
        .unwrap_or_else(|| panic!("no {tag} in {text}"))
        + tag.len();
    let number: String = text[i..]
        .chars()
        .take_while(|c| c.is_ascii_digit() || matches!(c, '-' | '+' | '.' | 'e' | 'E'))
        .collect();
    number
        .parse()
        .unwrap_or_else(|e| panic!("{key} = {number:?} in {text}: {e}"))
}

/// Runs up to `steps` lock-step exchanges of a session opened with
/// [`goal_session`]`(deadline_ms, ..)` from [`START`] (sequence numbers
/// from 100), the model plant applying each command. Checks every reply:
/// its sequence number, a planned command (or a stop at the goal, which
/// ends the run), and the first one equal to the in-process cold solve of
/// the state estimated from the first observation ([`offline_plan`]).
pub async fn lock_step(
    stream: &mut Stream,
    steps: usize,
    deadline_ms: f64,
) -> Vec<pb::ControlReply> {
    let config = effective_config(deadline_ms);
    let model = config.model();
    let dt = config.mpc.dt;
    let mut x = START;
    let mut replies = Vec::new();
    for k in 0..steps {
        let t = k as f64 * dt;
        let seq = 100 + k as u64;
        stream
            .send(Msg::Observation(observation(&model, &x, t, seq)))
            .await;
        let reply = stream
            .next()
            .await
            .unwrap_or_else(|e| panic!("step {k}: {e:?}"))
            .expect("an open stream");
        assert_eq!(reply.seq, seq);
        if reply.goal_reached {
            assert_eq!((reply.v, reply.omega), (0.0, 0.0));
            replies.push(reply);
            break;
        }
        if k == 0 {
            let est = model.estimate(&observed(&model, &x, t), None);
            let cold = offline_plan(&deadline_config(deadline_ms), &est.state, GOAL).await;
            assert_eq!(
                (reply.v, reply.omega),
                (cold.v, cold.omega),
                "the first reply and the in-process cold solve disagree: {:?}",
                cold.json
            );
        }
        assert_eq!(
            reply.source,
            pb::CommandSource::Plan as i32,
            "step {k}: {reply:?}"
        );
        x = model.track_velocity(&x, reply.v, reply.omega, dt, 10);
        replies.push(reply);
    }
    replies
}

/// The effective configuration `config` means (the defaults filled in).
pub fn effective(config: &pb::Config) -> freepush_config::Config {
    freepush_client::config::effective(config).expect("a valid configuration")
}

/// The model plant (the controller's model, integrated finely) at
/// [`START`], with `config`'s model and control period.
pub fn model_plant(config: &pb::Config) -> ModelPlant {
    let c = effective(config);
    ModelPlant::new(c.model(), START, c.mpc.dt)
}

/// What `plant`'s sensor reports now, as the message numbered `seq`.
pub fn observe(plant: &dyn Plant, seq: u64) -> pb::Observation {
    freepush_config::convert::observation_msg(seq, &plant.observe())
}

/// The goal `distance` m from the object at [`START`], at `bearing_deg`
/// (positive to the left) in the object's frame, with `config`'s model.
pub fn goal_ahead(config: &pb::Config, distance: f64, bearing_deg: f64) -> pb::Goal {
    let model = effective(config).model();
    goal_msg(freepush_plant::relative_goal(
        &model,
        &START,
        distance,
        bearing_deg,
    ))
}

/// A closed-loop push of `distance` m at `bearing_deg` from [`START`] on
/// the model plant, with `config`, through a session of `client`.
pub async fn push(
    client: &Client,
    config: &pb::Config,
    distance: f64,
    bearing_deg: f64,
    options: LoopOptions,
    name: &str,
) -> LoopOutcome {
    let mut plant = model_plant(config);
    let goal = goal_ahead(config, distance, bearing_deg);
    let mut session = client
        .session(session_config(config, goal, name))
        .await
        .expect("open a session");
    let outcome = closed_loop::run(&mut session, &mut plant, goal, options, |_| {})
        .await
        .expect("closed loop");
    session.finish().await.expect("clean end of the session");
    outcome
}

/// Polls `f` every 20 ms until it returns true or `timeout` passes.
pub async fn eventually<F, Fut>(timeout: Duration, mut f: F) -> bool
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let end = tokio::time::Instant::now() + timeout;
    loop {
        if f().await {
            return true;
        }
        if tokio::time::Instant::now() >= end {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// `status` is INVALID_ARGUMENT, its message `field: reason`, and its
/// `BadRequest` detail names `field`; `what` says which request it was.
pub fn assert_invalid_argument(what: &str, status: &tonic::Status, field: &str) {
    use tonic_types::StatusExt;
    assert_eq!(
        status.code(),
        tonic::Code::InvalidArgument,
        "{what}: {status:?}"
    );
    assert!(
        status.message().starts_with(&format!("{field}: ")),
        "{what}: the message should name `{field}`: {status:?}"
    );
    let details = status.get_error_details();
    let bad = details
        .bad_request()
        .unwrap_or_else(|| panic!("{what}: no BadRequest detail: {status:?}"));
    assert_eq!(bad.field_violations[0].field, field, "{what}: {status:?}");
}
