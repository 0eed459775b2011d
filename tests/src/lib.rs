//! Helpers for the end-to-end tests: find the built binaries, start the
//! real `freepush-server serve` on `127.0.0.1:0` behind a guard that stops
//! it on drop, connect a client, run a closed-loop push.
//!
//! The binaries are looked up in the target directory of the running test
//! (`target/release/deps/<test>` → `target/release/freepush-server`).
//! `cargo test` builds the test's own dependencies, not other packages'
//! binaries: build them first with `cargo build --release --bins`.

use std::path::PathBuf;
use std::time::Duration;

use freepush_client::closed_loop::{self, LoopOptions, LoopOutcome};
use freepush_client::config::{self, SessionConfigBuilder};
use freepush_client::local_server::{LocalServer, LocalServerOptions};
use freepush_client::plant::{relative_goal, Plant};
use freepush_client::{connect, pb, Client, ConnectOptions};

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

/// A running `freepush-server serve --listen 127.0.0.1:0`; stopped when
/// dropped, and its log printed when the test is failing.
pub struct Server {
    pub inner: LocalServer,
}

impl Server {
    /// Starts the server with `serve`'s extra flags `args`.
    pub fn start(args: &[&str]) -> Self {
        Self::start_on("127.0.0.1:0", args)
    }

    /// Starts the server on `listen` (for example an address a previous
    /// server of the test had).
    pub fn start_on(listen: &str, args: &[&str]) -> Self {
        let options = LocalServerOptions::new(server_binary())
            .listen(listen)
            .args(args.iter().copied())
            .env("FREEPUSH_LOG", "info,freepush_server=debug")
            .env("NO_COLOR", "1");
        let inner = LocalServer::start(options).unwrap_or_else(|e| panic!("{e}"));
        Server { inner }
    }

    /// `http://127.0.0.1:PORT`.
    pub fn address(&self) -> &str {
        self.inner.address()
    }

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
}

impl Drop for Server {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!(
                "---- freepush-server log (pid {}) ----\n{}\n---- end of log ----",
                self.inner.pid(),
                self.inner.stderr_tail()
            );
        }
    }
}

/// A session config pushing to `goal` with `config`.
pub fn session_config(config: &pb::Config, goal: pb::Goal, name: &str) -> pb::SessionConfig {
    SessionConfigBuilder::new(goal.x, goal.y)
        .config(config.clone())
        .session_name(name)
        .build()
}

/// A closed-loop push of `distance` m at `bearing_deg` from the standard
/// start, with `config`, through a session of `client`.
pub async fn push(
    client: &Client,
    config: &pb::Config,
    distance: f64,
    bearing_deg: f64,
    options: LoopOptions,
    name: &str,
) -> LoopOutcome {
    let model = config::model(config);
    let mut plant = Plant::at_origin(model, config::dt(config));
    let goal = relative_goal(&model, &plant.state, distance, bearing_deg);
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
