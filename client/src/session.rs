//! A control session: one `Control` stream per robot.
//!
//! [`Session`] sends the [`pb::SessionConfig`] first, then observations
//! ([`Session::send`]) and goal updates ([`Session::set_goal`]), and reads
//! the replies ([`Session::next_reply`]); [`Session::step`] does one
//! lock-step exchange (send an observation, wait for its reply).
//!
//! # Reconnects
//!
//! When the stream breaks with a transport failure (server gone,
//! connection reset: `UNAVAILABLE`, `UNKNOWN`, `CANCELLED`), the session
//! opens a new stream on the same client, with the retries and backoff of
//! its [`ConnectOptions`](crate::ConnectOptions), sends the session config
//! again (with the latest goal) and re-sends the observation that was
//! still waiting for a reply. The reply then comes from the new stream,
//! so callers of `step`/`next_reply` see a longer round trip, not an error.
//! [`Session::reconnects`] counts how often that happened.
//!
//! Each stream owns its warm start: the server keeps the previous plan per
//! stream, so **after a reconnect the first solve is cold** (slower, and it
//! may miss its deadline), and the server's per-session statistics and
//! `dropped_observations` count start again from zero.
//!
//! Answers are never retried: a status such as `INVALID_ARGUMENT`
//! (bad config), `FAILED_PRECONDITION` or `RESOURCE_EXHAUSTED` is returned
//! as an [`Error::Status`] with the server's code and message. A stream the
//! server ends cleanly (for example while it drains on shutdown) makes
//! `next_reply` return `Ok(None)` without a reconnect.
//!
//! For full-duplex use (observations at a fixed rate while replies arrive
//! on their own time) [`Session::split`] gives a sender and a receiver
//! half; those do not reconnect.
//!
//! # Several servers
//!
//! [`place`] opens a session on the first of several servers that takes
//! it: a server that refuses it with `RESOURCE_EXHAUSTED` (full) or cannot
//! be reached is skipped, and the next one is sent the configuration, the
//! goal and the first observation again.

use std::time::Duration;

use freepush_proto::v1 as pb;
use pb::control_request::Msg;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Streaming;

use crate::client::Client;
use crate::{Error, Result};

/// Messages buffered towards the server before `send` waits.
const OUTBOUND_BUFFER: usize = 64;

fn request(msg: Msg) -> pb::ControlRequest {
    pb::ControlRequest { msg: Some(msg) }
}

/// One open control stream plus what is needed to open it again.
pub struct Session {
    client: Client,
    config: pb::SessionConfig,
    tx: Option<mpsc::Sender<pb::ControlRequest>>,
    inbound: Streaming<pb::ControlReply>,
    /// The last observation sent and not answered yet.
    pending: Option<pb::Observation>,
    reconnect: bool,
    reconnects: u32,
    reply_timeout: Option<Duration>,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("address", &self.client.address())
            .field("name", &self.config.session_name)
            .field("reconnects", &self.reconnects)
            .finish_non_exhaustive()
    }
}

/// Opens a stream: queues `config` first so the server finds it as soon as
/// it reads, then starts the call.
async fn open_stream(
    client: &Client,
    config: &pb::SessionConfig,
) -> Result<(
    mpsc::Sender<pb::ControlRequest>,
    Streaming<pb::ControlReply>,
)> {
    let (tx, rx) = mpsc::channel(OUTBOUND_BUFFER);
    tx.send(request(Msg::Config(config.clone())))
        .await
        .map_err(|_| Error::StreamClosed)?;
    let timeout = client.options().timeout;
    let mut raw = client.raw();
    let call = raw.control(ReceiverStream::new(rx));
    let response = tokio::time::timeout(timeout, call)
        .await
        .map_err(|_| Error::Timeout(timeout))??;
    Ok((tx, response.into_inner()))
}

/// Whether a session that failed with `e` before its first reply may be
/// placed on another server: this one is full (RESOURCE_EXHAUSTED: its
/// admission control or `--max-sessions`), or could not be reached. Any
/// other answer (a bad configuration) would be the same everywhere.
pub fn try_elsewhere(e: &Error) -> bool {
    e.code() == Some(tonic::Code::ResourceExhausted)
        || e.is_transport()
        || matches!(e, Error::Timeout(_))
}

/// Places a session on one of several servers: opens it with `config` on
/// `clients[first]`, and while a server refuses it with
/// RESOURCE_EXHAUSTED or cannot be reached ([`try_elsewhere`]), on the
/// next one (wrapping around), sending the configuration and goal again
/// and `observation` as the first step. Returns the session, the reply to
/// `observation`, and the index of the client that took it; the last
/// server's error when none did.
pub async fn place(
    clients: &[Client],
    first: usize,
    config: pb::SessionConfig,
    observation: pb::Observation,
) -> Result<(Session, pb::ControlReply, usize)> {
    let mut last = Error::Input("no server to place the session on".into());
    for k in 0..clients.len() {
        let index = (first + k) % clients.len();
        let attempt = async {
            let mut session = Session::open(clients[index].clone(), config.clone()).await?;
            // A refusal must move the session, not reconnect it here.
            session.set_reconnect(false);
            let reply = session.step(observation).await?;
            session.set_reconnect(true);
            Ok::<_, Error>((session, reply))
        };
        match attempt.await {
            Ok((session, reply)) => return Ok((session, reply, index)),
            Err(e) if try_elsewhere(&e) => last = e,
            Err(e) => return Err(e),
        }
    }
    Err(last)
}

impl Session {
    /// Opens a control stream on `client` with `config` as its first message.
    /// A bad config is reported by the server on the stream: it shows up as
    /// the error of the first `next_reply`/`step` (or of this call, if the
    /// server refuses before answering the call).
    pub async fn open(client: Client, config: pb::SessionConfig) -> Result<Self> {
        let (tx, inbound) = open_stream(&client, &config).await?;
        Ok(Self {
            client,
            config,
            tx: Some(tx),
            inbound,
            pending: None,
            reconnect: true,
            reconnects: 0,
            reply_timeout: None,
        })
    }

    /// Turns reconnecting on broken streams on or off (default on).
    pub fn set_reconnect(&mut self, on: bool) {
        self.reconnect = on;
    }

    /// A limit on the wait in `next_reply` and `step` (default none).
    pub fn set_reply_timeout(&mut self, timeout: Option<Duration>) {
        self.reply_timeout = timeout;
    }

    /// How often the stream was re-opened after breaking.
    pub fn reconnects(&self) -> u32 {
        self.reconnects
    }

    /// The session config as it would be sent now (with the latest goal).
    pub fn config(&self) -> &pb::SessionConfig {
        &self.config
    }

    pub fn client(&self) -> &Client {
        &self.client
    }

    /// Sends one observation. Replies come from `next_reply`.
    pub async fn send(&mut self, observation: pb::Observation) -> Result<()> {
        self.pending = Some(observation);
        self.push(Msg::Observation(observation)).await
    }

    /// Changes the goal of the running session (kept for reconnects).
    pub async fn set_goal(&mut self, goal: pb::Goal) -> Result<()> {
        self.config.goal = Some(goal);
        self.config.path = None;
        self.push(Msg::Goal(goal)).await
    }

    /// Changes the running session to follow `path` (kept for reconnects).
    pub async fn set_path(&mut self, path: pb::Path) -> Result<()> {
        self.config.path = Some(path.clone());
        self.config.goal = None;
        self.push(Msg::Path(path)).await
    }

    async fn push(&mut self, msg: Msg) -> Result<()> {
        let Some(tx) = &self.tx else {
            return Err(Error::Input("the session was closed for sending".into()));
        };
        if tx.send(request(msg)).await.is_ok() {
            return Ok(());
        }
        // The call is over; its status says why.
        let err = match self.inbound.message().await {
            Err(status) => Error::from(status),
            Ok(_) => Error::StreamClosed,
        };
        if self.reconnect && err.is_transport() {
            // The new stream gets the config (with the latest goal) and the
            // pending observation.
            self.reopen(err).await
        } else {
            Err(err)
        }
    }

    /// The next reply; `Ok(None)` when the server ended the stream cleanly.
    pub async fn next_reply(&mut self) -> Result<Option<pb::ControlReply>> {
        match self.reply_timeout {
            None => self.next_reply_inner().await,
            Some(t) => tokio::time::timeout(t, self.next_reply_inner())
                .await
                .map_err(|_| Error::Timeout(t))?,
        }
    }

    async fn next_reply_inner(&mut self) -> Result<Option<pb::ControlReply>> {
        loop {
            match self.inbound.message().await {
                Ok(Some(reply)) => {
                    if self.pending.as_ref().is_some_and(|p| reply.seq >= p.seq) {
                        self.pending = None;
                    }
                    return Ok(Some(reply));
                }
                Ok(None) => return Ok(None),
                Err(status) => {
                    let err = Error::from(status);
                    if self.reconnect && err.is_transport() {
                        self.reopen(err).await?;
                    } else {
                        return Err(err);
                    }
                }
            }
        }
    }

    /// One lock-step exchange: sends `observation` and returns the reply
    /// to it (older replies still in flight are skipped).
    pub async fn step(&mut self, observation: pb::Observation) -> Result<pb::ControlReply> {
        let seq = observation.seq;
        self.send(observation).await?;
        loop {
            match self.next_reply().await? {
                Some(reply) if reply.seq >= seq => return Ok(reply),
                Some(_) => continue,
                None => return Err(Error::StreamClosed),
            }
        }
    }

    /// Re-opens the stream after `cause`, with the client's retries and
    /// backoff; re-sends the pending observation.
    async fn reopen(&mut self, cause: Error) -> Result<()> {
        let options = self.client.options().clone();
        let mut last = cause;
        for attempt in 1..=options.retries.max(1) {
            tokio::time::sleep(options.backoff_for(attempt)).await;
            match open_stream(&self.client, &self.config).await {
                Ok((tx, inbound)) => {
                    if let Some(obs) = &self.pending {
                        if tx.send(request(Msg::Observation(*obs))).await.is_err() {
                            last = Error::StreamClosed;
                            continue;
                        }
                    }
                    self.tx = Some(tx);
                    self.inbound = inbound;
                    self.reconnects += 1;
                    return Ok(());
                }
                Err(e) if e.is_transport() || matches!(e, Error::Timeout(_)) => last = e,
                Err(e) => return Err(e),
            }
        }
        Err(Error::Connect {
            address: self.client.address().to_string(),
            attempts: options.retries.max(1),
            reason: format!("control stream broke and could not be re-opened: {last}"),
        })
    }

    /// Half-closes the stream (no more observations) and returns the
    /// replies still to come, until the server ends the stream.
    pub async fn finish(mut self) -> Result<Vec<pb::ControlReply>> {
        self.tx = None;
        self.reconnect = false;
        let mut rest = Vec::new();
        while let Some(reply) = self.next_reply().await? {
            rest.push(reply);
        }
        Ok(rest)
    }

    /// Splits into independent sender and receiver halves (no reconnects).
    pub fn split(self) -> (SessionSender, SessionReceiver) {
        (
            SessionSender { tx: self.tx },
            SessionReceiver {
                inbound: self.inbound,
            },
        )
    }
}

/// The sending half of a split [`Session`].
#[derive(Debug, Clone)]
pub struct SessionSender {
    tx: Option<mpsc::Sender<pb::ControlRequest>>,
}

impl SessionSender {
    async fn push(&self, msg: Msg) -> Result<()> {
        match &self.tx {
            Some(tx) => tx.send(request(msg)).await.map_err(|_| Error::StreamClosed),
            None => Err(Error::StreamClosed),
        }
    }

    pub async fn send(&self, observation: pb::Observation) -> Result<()> {
        self.push(Msg::Observation(observation)).await
    }

    pub async fn set_goal(&self, goal: pb::Goal) -> Result<()> {
        self.push(Msg::Goal(goal)).await
    }

    pub async fn set_path(&self, path: pb::Path) -> Result<()> {
        self.push(Msg::Path(path)).await
    }

    /// Half-closes the stream: the server answers what it has and ends it.
    pub fn close(&mut self) {
        self.tx = None;
    }
}

/// The receiving half of a split [`Session`].
#[derive(Debug)]
pub struct SessionReceiver {
    inbound: Streaming<pb::ControlReply>,
}

impl SessionReceiver {
    /// The next reply; `Ok(None)` when the server ended the stream.
    pub async fn next_reply(&mut self) -> Result<Option<pb::ControlReply>> {
        Ok(self.inbound.message().await?)
    }
}
