//! The front process's side of the solver workers: spawns N
//! `freepush-server worker` processes, sends them requests, routes their
//! responses back by id, pins sessions to the least-loaded worker, and
//! restarts a worker that dies (failing only the requests and sessions it
//! had).

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Stdio;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use prost::Message;
use tokio::io::AsyncWriteExt;
use tokio::process::{Child, Command};
use tokio::sync::{mpsc, oneshot, watch};

use super::protocol::{self as wire, request, response};
use super::stats::Stats;
use super::worker::WORKER_INDEX_ENV;

/// Why a worker request failed.
#[derive(Debug, Clone, thiserror::Error)]
pub enum WorkerError {
    /// The worker died (or was being restarted) before answering.
    #[error("{0}")]
    Gone(String),
    /// The worker answered with an error.
    #[error("{message}")]
    Failed {
        kind: wire::FailureKind,
        message: String,
        field: String,
    },
}

impl From<WorkerError> for tonic::Status {
    fn from(e: WorkerError) -> Self {
        match e {
            WorkerError::Gone(m) => tonic::Status::unavailable(m),
            WorkerError::Failed {
                kind: wire::FailureKind::InvalidArgument,
                field,
                message,
            } => super::convert::invalid_argument(freepush_model::ParamError::new(
                format!("config.{field}"),
                message
                    .strip_prefix(&format!("{field}: "))
                    .unwrap_or(&message)
                    .to_string(),
            )),
            WorkerError::Failed { message, .. } => tonic::Status::internal(message),
        }
    }
}

type Reply = Result<response::Body, WorkerError>;

/// One running worker process (one "generation" of a slot).
struct Live {
    generation: u64,
    pid: u32,
    tx: mpsc::UnboundedSender<Vec<u8>>,
    pending: HashMap<u64, oneshot::Sender<Reply>>,
}

struct Slot {
    index: usize,
    live: Mutex<Option<Live>>,
    /// The generation that died last and why (sessions of it watch this).
    died: watch::Sender<(u64, String)>,
    /// Sessions pinned to this slot.
    sessions: AtomicUsize,
    /// One-shot calls in flight.
    inflight: AtomicUsize,
}

pub struct Pool {
    slots: Vec<Arc<Slot>>,
    next_id: AtomicU64,
    exe: PathBuf,
    log_env: Vec<(String, String)>,
    shutting_down: AtomicBool,
    shutdown: watch::Sender<bool>,
    supervisors: Mutex<Vec<tokio::task::JoinHandle<()>>>,
    stats: Arc<Stats>,
}

/// A session's place on a worker; unpins on drop.
pub struct Pin {
    pool: Arc<Pool>,
    slot: Arc<Slot>,
    pub generation: u64,
    pub session: u64,
    pub pid: u32,
    died: watch::Receiver<(u64, String)>,
}

impl Pin {
    pub fn worker(&self) -> usize {
        self.slot.index
    }

    /// Resolves when this session's worker process has died.
    pub async fn worker_died(&mut self) -> String {
        let generation = self.generation;
        match self.died.wait_for(|d| d.0 >= generation).await {
            Ok(d) => d.1.clone(),
            Err(_) => format!("solver worker {} is gone", self.slot.index),
        }
    }

    pub async fn call(&self, body: request::Body) -> Reply {
        self.pool
            .call(&self.slot, Some(self.generation), body)
            .await
    }
}

impl Drop for Pin {
    fn drop(&mut self) {
        self.slot.sessions.fetch_sub(1, Ordering::Relaxed);
        // Best effort: a dead or restarted worker has forgotten it anyway.
        self.pool.send_only(
            &self.slot,
            self.generation,
            request::Body::Close(wire::Close {
                session: self.session,
            }),
        );
    }
}

impl Pool {
    /// Starts `n` workers and waits until each answers a ping.
    pub async fn start(
        n: usize,
        log_env: Vec<(String, String)>,
        stats: Arc<Stats>,
    ) -> Result<Arc<Pool>, String> {
        let exe = std::env::current_exe().map_err(|e| format!("locating the executable: {e}"))?;
        let pool = Arc::new(Pool {
            slots: (0..n)
                .map(|index| {
                    Arc::new(Slot {
                        index,
                        live: Mutex::new(None),
                        died: watch::channel((0, String::new())).0,
                        sessions: AtomicUsize::new(0),
                        inflight: AtomicUsize::new(0),
                    })
                })
                .collect(),
            next_id: AtomicU64::new(1),
            exe,
            log_env,
            shutting_down: AtomicBool::new(false),
            shutdown: watch::channel(false).0,
            supervisors: Mutex::new(Vec::new()),
            stats,
        });
        let mut ready = Vec::new();
        for slot in &pool.slots {
            let (tx, rx) = oneshot::channel();
            let handle = tokio::spawn(supervise(pool.clone(), slot.clone(), Some(tx)));
            lock(&pool.supervisors).push(handle);
            ready.push(rx);
        }
        for (i, rx) in ready.into_iter().enumerate() {
            match tokio::time::timeout(Duration::from_secs(30), rx).await {
                Ok(Ok(Ok(()))) => {}
                Ok(Ok(Err(e))) => return Err(format!("solver worker {i}: {e}")),
                _ => return Err(format!("solver worker {i} did not start")),
            }
        }
        Ok(pool)
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// Process ids of the live workers (index, pid).
    pub fn pids(&self) -> Vec<(usize, Option<u32>)> {
        self.slots
            .iter()
            .map(|s| (s.index, lock(&s.live).as_ref().map(|l| l.pid)))
            .collect()
    }

    pub fn alive(&self) -> usize {
        self.slots
            .iter()
            .filter(|s| lock(&s.live).is_some())
            .count()
    }

    /// Opens a session on the least-loaded live worker.
    pub async fn open_session(
        self: &Arc<Self>,
        session: u64,
        config: freepush_proto::v1::Config,
    ) -> Result<Pin, WorkerError> {
        let slot = self
            .least_loaded(|s| {
                s.sessions.load(Ordering::Relaxed) * 4 + s.inflight.load(Ordering::Relaxed)
            })
            .ok_or_else(|| WorkerError::Gone("no solver worker is available".into()))?;
        slot.sessions.fetch_add(1, Ordering::Relaxed);
        let (generation, pid) = match lock(&slot.live).as_ref() {
            Some(l) => (l.generation, l.pid),
            None => (u64::MAX, 0),
        };
        let pin = Pin {
            pool: self.clone(),
            died: slot.died.subscribe(),
            slot,
            generation,
            session,
            pid,
        };
        match pin
            .call(request::Body::Open(wire::Open {
                session,
                config: Some(config),
            }))
            .await?
        {
            response::Body::Opened(_) => Ok(pin),
            other => Err(unexpected(&other)),
        }
    }

    /// A one-shot call on the least-busy live worker.
    pub async fn call_any(&self, body: request::Body) -> Reply {
        let slot = self
            .least_loaded(|s| {
                s.inflight.load(Ordering::Relaxed) * 4 + s.sessions.load(Ordering::Relaxed)
            })
            .ok_or_else(|| WorkerError::Gone("no solver worker is available".into()))?;
        slot.inflight.fetch_add(1, Ordering::Relaxed);
        let out = self.call(&slot, None, body).await;
        slot.inflight.fetch_sub(1, Ordering::Relaxed);
        out
    }

    fn least_loaded(&self, load: impl Fn(&Slot) -> usize) -> Option<Arc<Slot>> {
        self.slots
            .iter()
            .filter(|s| lock(&s.live).is_some())
            .min_by_key(|s| (load(s), s.index))
            .cloned()
    }

    async fn call(&self, slot: &Slot, generation: Option<u64>, body: request::Body) -> Reply {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let (tx, rx) = oneshot::channel();
        {
            let mut live = lock(&slot.live);
            let Some(l) = live
                .as_mut()
                .filter(|l| generation.is_none_or(|g| g == l.generation))
            else {
                return Err(WorkerError::Gone(format!(
                    "solver worker {} died; this session's controller was lost",
                    slot.index
                )));
            };
            let frame = wire::frame(&wire::Request {
                id,
                body: Some(body),
            });
            if l.tx.send(frame).is_err() {
                return Err(WorkerError::Gone(format!(
                    "solver worker {} is not reachable",
                    slot.index
                )));
            }
            l.pending.insert(id, tx);
        }
        match rx.await {
            Ok(reply) => reply,
            Err(_) => Err(WorkerError::Gone(format!(
                "solver worker {} died before answering",
                slot.index
            ))),
        }
    }

    fn send_only(&self, slot: &Slot, generation: u64, body: request::Body) {
        if let Some(l) = lock(&slot.live)
            .as_ref()
            .filter(|l| l.generation == generation)
        {
            let id = self.next_id.fetch_add(1, Ordering::Relaxed);
            let _ = l.tx.send(wire::frame(&wire::Request {
                id,
                body: Some(body),
            }));
        }
    }

    /// Stops every worker: closes their stdin, then kills what has not
    /// exited within `grace`.
    pub async fn shutdown(&self, grace: Duration) {
        self.shutting_down.store(true, Ordering::SeqCst);
        let _ = self.shutdown.send(true);
        let handles = std::mem::take(&mut *lock(&self.supervisors));
        let deadline = tokio::time::Instant::now() + grace;
        for h in handles {
            let abort = h.abort_handle();
            if tokio::time::timeout_at(deadline, h).await.is_err() {
                abort.abort();
            }
        }
    }
}

fn unexpected(body: &response::Body) -> WorkerError {
    WorkerError::Failed {
        kind: wire::FailureKind::Internal,
        message: format!("unexpected worker answer: {body:?}"),
        field: String::new(),
    }
}

pub(crate) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn spawn_worker(pool: &Pool, slot: &Slot) -> std::io::Result<Child> {
    let mut cmd = Command::new(&pool.exe);
    cmd.arg("worker")
        .env(WORKER_INDEX_ENV, slot.index.to_string())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .kill_on_drop(true);
    for (k, v) in &pool.log_env {
        cmd.env(k, v);
    }
    cmd.spawn()
}

/// Runs one slot: spawn, serve until the process dies, fail what it had,
/// respawn (with a back-off when it dies young); on shutdown close its
/// stdin and reap it.
async fn supervise(
    pool: Arc<Pool>,
    slot: Arc<Slot>,
    mut ready: Option<oneshot::Sender<Result<(), String>>>,
) {
    let mut generation = 0u64;
    let mut backoff = Duration::from_millis(100);
    let mut shutdown = pool.shutdown.subscribe();
    loop {
        if pool.shutting_down.load(Ordering::SeqCst) {
            break;
        }
        generation += 1;
        let mut child = match spawn_worker(&pool, &slot) {
            Ok(c) => c,
            Err(e) => {
                tracing::error!(worker = slot.index, error = %e, "cannot start a solver worker");
                if let Some(r) = ready.take() {
                    let _ = r.send(Err(e.to_string()));
                    return;
                }
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
        };
        let pid = child.id().unwrap_or(0);
        let started = Instant::now();
        let mut stdin = child.stdin.take().expect("piped stdin");
        let mut stdout = tokio::io::BufReader::new(child.stdout.take().expect("piped stdout"));
        let (tx, mut rx) = mpsc::unbounded_channel::<Vec<u8>>();
        *lock(&slot.live) = Some(Live {
            generation,
            pid,
            tx,
            pending: HashMap::new(),
        });
        let writer = tokio::spawn(async move {
            while let Some(frame) = rx.recv().await {
                if stdin.write_all(&frame).await.is_err() || stdin.flush().await.is_err() {
                    break;
                }
            }
            // Dropping stdin closes the pipe: the worker exits.
        });
        let reader_slot = slot.clone();
        let mut reader = tokio::spawn(async move {
            loop {
                match wire::read_frame(&mut stdout).await {
                    Ok(Some(body)) => {
                        let Ok(resp) = wire::Response::decode(body.as_slice()) else {
                            return "sent an undecodable frame".to_string();
                        };
                        let waiter = lock(&reader_slot.live)
                            .as_mut()
                            .and_then(|l| l.pending.remove(&resp.id));
                        if let Some(w) = waiter {
                            let reply = match resp.body {
                                Some(response::Body::Error(f)) => Err(WorkerError::Failed {
                                    kind: wire::FailureKind::try_from(f.kind)
                                        .unwrap_or(wire::FailureKind::Internal),
                                    message: f.message,
                                    field: f.field,
                                }),
                                Some(b) => Ok(b),
                                None => Err(WorkerError::Failed {
                                    kind: wire::FailureKind::Internal,
                                    message: "empty worker answer".into(),
                                    field: String::new(),
                                }),
                            };
                            let _ = w.send(reply);
                        }
                    }
                    Ok(None) => return "closed its output".to_string(),
                    Err(e) => return format!("output failed: {e}"),
                }
            }
        });
        // Start-up check.
        if let Some(r) = ready.take() {
            let ping = pool
                .call(
                    &slot,
                    Some(generation),
                    request::Body::Ping(wire::Ping { payload: vec![] }),
                )
                .await;
            let ok = matches!(ping, Ok(response::Body::Pong(_)));
            let _ = r.send(if ok {
                Ok(())
            } else {
                Err(format!("did not answer its start-up ping: {ping:?}"))
            });
        }
        tracing::info!(
            worker = slot.index,
            pid,
            generation,
            "solver worker running"
        );

        let mut shutting_down = false;
        let why = tokio::select! {
            r = &mut reader => r.unwrap_or_else(|e| format!("reader failed: {e}")),
            _ = shutdown.wait_for(|s| *s) => { shutting_down = true; String::new() }
        };
        // No more requests for this generation; fail what it still had.
        let pending = lock(&slot.live)
            .take()
            .map(|l| l.pending)
            .unwrap_or_default();
        if shutting_down {
            slot.died
                .send_replace((generation, "the server is shutting down".into()));
            // The writer ends when the channel's sender (in `Live`) is gone,
            // closing the worker's stdin.
            let _ = writer.await;
            reader.abort();
            match tokio::time::timeout(Duration::from_secs(2), child.wait()).await {
                Ok(_) => {}
                Err(_) => {
                    let _ = child.kill().await;
                }
            }
            for (_, w) in pending {
                let _ = w.send(Err(WorkerError::Gone("the server is shutting down".into())));
            }
            tracing::debug!(worker = slot.index, pid, "solver worker stopped");
            break;
        }
        writer.abort();
        let status = match tokio::time::timeout(Duration::from_secs(2), child.wait()).await {
            Ok(Ok(s)) => s.to_string(),
            Ok(Err(e)) => e.to_string(),
            Err(_) => {
                let _ = child.kill().await;
                "killed after it stopped answering".to_string()
            }
        };
        let message = format!(
            "solver worker {} (pid {pid}) died ({why}; {status}); this session's controller was lost",
            slot.index
        );
        slot.died.send_replace((generation, message.clone()));
        tracing::error!(
            worker = slot.index,
            pid,
            lost_requests = pending.len(),
            "{message}; restarting it"
        );
        for (_, w) in pending {
            let _ = w.send(Err(WorkerError::Gone(message.clone())));
        }
        pool.stats.worker_restarted();
        if pool.shutting_down.load(Ordering::SeqCst) {
            break;
        }
        if started.elapsed() < Duration::from_secs(2) {
            tokio::time::sleep(backoff).await;
            backoff = (backoff * 2).min(Duration::from_secs(5));
        } else {
            backoff = Duration::from_millis(100);
        }
    }
}
