//! Starting a `freepush-server serve` as a child process: used by
//! `freepush demo` when no `--server` is given, and by the end-to-end
//! tests.
//!
//! The server is started on `127.0.0.1:0`; its one stdout line
//! `freepush-server listening on 127.0.0.1:PORT` gives the address. Its
//! stderr (the logs) is kept in a bounded buffer, or passed through.
//! [`LocalServer`] stops the process when dropped: SIGTERM (the server
//! drains and exits), then SIGKILL if it is still running after a grace
//! period. On Linux the child also gets SIGTERM if the thread that started
//! it dies (so a killed client leaves no server behind); start it from a
//! thread that lives as long as the server should.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::{Error, Result};

/// Name of the server executable.
pub const SERVER_BIN: &str = "freepush-server";
/// What the server prints once it listens.
pub const LISTENING_PREFIX: &str = "freepush-server listening on ";
/// Lines of the server's stderr kept.
const STDERR_LINES: usize = 400;

/// Finds `freepush-server`: next to the running executable first (and
/// one directory up, for test binaries in `target/*/deps`), then on `PATH`.
pub fn locate_server() -> Result<PathBuf> {
    if let Ok(exe) = std::env::current_exe() {
        if let Some(dir) = exe.parent() {
            for d in [Some(dir), dir.parent()].into_iter().flatten() {
                let candidate = d.join(SERVER_BIN);
                if is_executable(&candidate) {
                    return Ok(candidate);
                }
            }
        }
    }
    if let Some(path) = std::env::var_os("PATH") {
        for dir in std::env::split_paths(&path) {
            let candidate = dir.join(SERVER_BIN);
            if is_executable(&candidate) {
                return Ok(candidate);
            }
        }
    }
    Err(Error::LocalServer(format!(
        "cannot find `{SERVER_BIN}` next to this executable or on PATH \
         (build it with `cargo build --release -p freepush-server`, or pass --server URL)"
    )))
}

/// How to start the server.
#[derive(Debug, Clone)]
pub struct LocalServerOptions {
    pub binary: PathBuf,
    /// The `--listen` address. Default `127.0.0.1:0` (a free port).
    pub listen: String,
    /// Arguments after `serve --listen ADDRESS`.
    pub extra_args: Vec<String>,
    pub env: Vec<(String, String)>,
    /// Wait for the listening line at most this long. Default 30 s.
    pub startup_timeout: Duration,
    /// Pass the server's stderr through instead of buffering it.
    pub inherit_stderr: bool,
    /// SIGTERM → SIGKILL grace when stopping. Default 10 s.
    pub stop_grace: Duration,
}

impl LocalServerOptions {
    pub fn new(binary: impl Into<PathBuf>) -> Self {
        Self {
            binary: binary.into(),
            listen: "127.0.0.1:0".into(),
            extra_args: Vec::new(),
            env: Vec::new(),
            startup_timeout: Duration::from_secs(30),
            inherit_stderr: false,
            stop_grace: Duration::from_secs(10),
        }
    }

    pub fn listen(mut self, address: impl Into<String>) -> Self {
        self.listen = address.into();
        self
    }

    pub fn arg(mut self, arg: impl Into<String>) -> Self {
        self.extra_args.push(arg.into());
        self
    }

    pub fn args<I: IntoIterator<Item = S>, S: Into<String>>(mut self, args: I) -> Self {
        self.extra_args.extend(args.into_iter().map(Into::into));
        self
    }

    pub fn env(mut self, key: impl Into<String>, value: impl Into<String>) -> Self {
        self.env.push((key.into(), value.into()));
        self
    }
}

/// A running `freepush-server serve`, stopped on drop.
#[derive(Debug)]
pub struct LocalServer {
    child: Child,
    addr: String,
    port: u16,
    stderr: Arc<Mutex<VecDeque<String>>>,
    stop_grace: Duration,
    status: Option<ExitStatus>,
}

impl LocalServer {
    /// Starts the server and waits for its listening line.
    pub fn start(options: LocalServerOptions) -> Result<Self> {
        let mut cmd = Command::new(&options.binary);
        cmd.args(["serve", "--listen", &options.listen])
            .args(&options.extra_args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(if options.inherit_stderr {
                Stdio::inherit()
            } else {
                Stdio::piped()
            });
        for (k, v) in &options.env {
            cmd.env(k, v);
        }
        #[cfg(target_os = "linux")]
        {
            use std::os::unix::process::CommandExt;
            // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
            unsafe {
                cmd.pre_exec(|| {
                    libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                    Ok(())
                });
            }
        }
        let mut child = cmd.spawn().map_err(|e| {
            Error::LocalServer(format!("cannot start {}: {e}", options.binary.display()))
        })?;

        let stderr = Arc::new(Mutex::new(VecDeque::new()));
        if let Some(err) = child.stderr.take() {
            let buf = Arc::clone(&stderr);
            std::thread::spawn(move || {
                for line in BufReader::new(err).lines().map_while(|l| l.ok()) {
                    let mut b = buf.lock().unwrap_or_else(|p| p.into_inner());
                    if b.len() == STDERR_LINES {
                        b.pop_front();
                    }
                    b.push_back(line);
                }
            });
        }
        let out = child.stdout.take().expect("stdout is piped");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut lines = BufReader::new(out).lines();
            let mut sent = false;
            // Keep reading after the first line so the server never blocks on a full pipe.
            while let Some(Ok(line)) = lines.next() {
                if !sent {
                    let _ = tx.send(line);
                    sent = true;
                }
            }
        });

        let mut server = Self {
            child,
            addr: String::new(),
            port: 0,
            stderr,
            stop_grace: options.stop_grace,
            status: None,
        };
        let deadline = Instant::now() + options.startup_timeout;
        let line = loop {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(line) => break line,
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                    if let Ok(Some(status)) = server.child.try_wait() {
                        server.status = Some(status);
                        return Err(server.startup_error(format!("exited with {status}")));
                    }
                    if Instant::now() > deadline {
                        return Err(server.startup_error(format!(
                            "no listening line within {:?}",
                            options.startup_timeout
                        )));
                    }
                }
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    let status = server.child.wait().ok();
                    server.status = status;
                    return Err(server.startup_error(format!(
                        "closed stdout before listening (exit: {status:?})"
                    )));
                }
            }
        };
        let bound = parse_listening_line(&line)
            .ok_or_else(|| server.startup_error(format!("unexpected first line `{line}`")))?;
        server.port = bound.port();
        // A wildcard bind is reached through loopback.
        let ip = match bound.ip() {
            ip if ip.is_unspecified() && ip.is_ipv4() => "127.0.0.1".to_string(),
            ip if ip.is_unspecified() => "[::1]".to_string(),
            std::net::IpAddr::V6(ip) => format!("[{ip}]"),
            std::net::IpAddr::V4(ip) => ip.to_string(),
        };
        server.addr = format!("http://{ip}:{}", bound.port());
        Ok(server)
    }

    fn startup_error(&self, what: String) -> Error {
        let tail = self.stderr_tail();
        Error::LocalServer(if tail.is_empty() {
            format!("freepush-server {what}")
        } else {
            format!("freepush-server {what}; its stderr:\n{tail}")
        })
    }

    /// `http://127.0.0.1:PORT`.
    pub fn address(&self) -> &str {
        &self.addr
    }

    pub fn port(&self) -> u16 {
        self.port
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The buffered stderr lines (empty when passed through).
    pub fn stderr_tail(&self) -> String {
        let b = self.stderr.lock().unwrap_or_else(|p| p.into_inner());
        b.iter().cloned().collect::<Vec<_>>().join("\n")
    }

    /// Sends `signal` (for example `libc::SIGTERM`) to the server.
    pub fn signal(&self, signal: i32) -> Result<()> {
        if self.status.is_some() {
            return Ok(());
        }
        // SAFETY: plain syscall on our own child's pid.
        let rc = unsafe { libc::kill(self.child.id() as libc::pid_t, signal) };
        if rc == 0 {
            Ok(())
        } else {
            Err(Error::io("kill", std::io::Error::last_os_error()))
        }
    }

    /// The exit status, if it has exited.
    pub fn try_wait(&mut self) -> Result<Option<ExitStatus>> {
        if self.status.is_none() {
            self.status = self
                .child
                .try_wait()
                .map_err(|e| Error::io("waiting for freepush-server", e))?;
        }
        Ok(self.status)
    }

    /// Waits up to `timeout` for the server to exit.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Result<Option<ExitStatus>> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.try_wait()? {
                return Ok(Some(s));
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// SIGTERM, wait for the grace period, then SIGKILL. Returns the exit
    /// status (a signal death after SIGKILL).
    pub fn stop(&mut self) -> Result<ExitStatus> {
        if let Some(s) = self.try_wait()? {
            return Ok(s);
        }
        self.signal(libc::SIGTERM)?;
        if let Some(s) = self.wait_timeout(self.stop_grace)? {
            return Ok(s);
        }
        let _ = self.child.kill();
        let s = self
            .child
            .wait()
            .map_err(|e| Error::io("waiting for freepush-server", e))?;
        self.status = Some(s);
        Ok(s)
    }
}

impl Drop for LocalServer {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}

/// The address of `freepush-server listening on 127.0.0.1:PORT`.
pub fn parse_listening_line(line: &str) -> Option<std::net::SocketAddr> {
    line.trim().strip_prefix(LISTENING_PREFIX)?.parse().ok()
}

/// Whether `path` looks like an executable file.
pub fn is_executable(path: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    path.metadata()
        .map(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
        .unwrap_or(false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listening_line() {
        assert_eq!(
            parse_listening_line("freepush-server listening on 127.0.0.1:43521\n"),
            Some("127.0.0.1:43521".parse().unwrap())
        );
        assert_eq!(parse_listening_line("listening on 127.0.0.1:1"), None);
        assert_eq!(
            parse_listening_line("freepush-server listening on nowhere"),
            None
        );
    }
}
