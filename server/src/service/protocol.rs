//! The private protocol between the front process and its solver workers
//! (`freepush-server worker`): frames of a 4-byte little-endian length and a
//! prost-encoded message, requests on the worker's stdin, responses on its
//! stdout. Every request carries an id echoed by its response; a worker
//! answers its requests in order, one at a time. `Close` has no response.
//!
//! What the front checked crosses as the checked domain value itself, not
//! as a message to check again: a session's [`crate::Config`] and
//! [`freepush_config::SessionSettings`] once, when it opens, a Plan's
//! configuration with the call, and a path ([`freepush_config::BoxPath`])
//! once per change, each as the bytes of [`freepush_config::to_wire`]
//! (read back by [`freepush_config::from_wire`], unchecked). States,
//! goals and results travel as packed doubles. Doubles keep their bits.

use freepush_config::PathStatus;
use freepush_proto::v1 as pb;

/// Frames larger than this are a protocol error (a plan at the largest
/// horizon is ~20 kB).
pub const MAX_FRAME: usize = 64 << 20;

#[derive(Clone, PartialEq, prost::Message)]
pub struct Request {
    #[prost(uint64, tag = "1")]
    pub id: u64,
    #[prost(oneof = "request::Body", tags = "2, 3, 4, 5, 6, 7")]
    pub body: Option<request::Body>,
}

pub mod request {
    #[derive(Clone, PartialEq, prost::Oneof)]
    pub enum Body {
        /// Create the controller of a session.
        #[prost(message, tag = "2")]
        Open(super::Open),
        /// One control step of a session.
        #[prost(message, tag = "3")]
        Step(super::Step),
        /// Drop a session's controller (no response).
        #[prost(message, tag = "4")]
        Close(super::Close),
        /// A one-shot cold-started solve.
        #[prost(message, tag = "5")]
        Plan(super::PlanCall),
        /// Answered at once by `Pong` (start-up check, overhead measurement).
        #[prost(message, tag = "6")]
        Ping(super::Ping),
        /// Stop request `id` at its solver's next iteration if it is the
        /// one running (its caller has gone); no response of its own: the
        /// request answers as a deadline cut. Read while a request runs.
        #[prost(message, tag = "7")]
        Cancel(super::Cancel),
    }
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Cancel {
    /// The id of the request to stop.
    #[prost(uint64, tag = "1")]
    pub id: u64,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Open {
    #[prost(uint64, tag = "1")]
    pub session: u64,
    /// The session's checked [`crate::Config`] ([`freepush_config::to_wire`]).
    #[prost(bytes = "vec", tag = "2")]
    pub config: Vec<u8>,
    /// The session's checked [`freepush_config::SessionSettings`] (its goal
    /// tolerance and miss rule are the controller's).
    #[prost(bytes = "vec", tag = "3")]
    pub settings: Vec<u8>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Step {
    #[prost(uint64, tag = "1")]
    pub session: u64,
    /// The 9 state values.
    #[prost(double, repeated, tag = "2")]
    pub state: Vec<f64>,
    /// `[x, y, θ]`.
    #[prost(double, repeated, tag = "3")]
    pub goal: Vec<f64>,
    #[prost(bool, tag = "4")]
    pub include_plan: bool,
    /// When the step's budget ends, on the machine-wide monotonic clock
    /// ([`monotonic_ns`]): the observation's receipt plus `mpc.deadline_ms`,
    /// so time spent queued for the worker is taken from the solve.
    #[prost(uint64, tag = "5")]
    pub deadline_monotonic_ns: u64,
    /// The commands the session sent for its last observations (up to
    /// `MAX_DELAY_PERIODS`), oldest first, as `[v, ω]` pairs (its stops
    /// too, which the worker never sees).
    #[prost(double, repeated, tag = "6")]
    pub in_flight: Vec<f64>,
    /// The worker answered the observation just before this one: no
    /// period went by that the session answered itself (a stop) or whose
    /// observation was dropped, so the controller's own record of periods
    /// is unbroken (the delay estimate compares consecutive ones).
    #[prost(bool, tag = "7")]
    pub contiguous: bool,
    /// Set for a step along the session's path (instead of to `goal`):
    /// where the box is on it, as the front tracks it.
    #[prost(message, optional, tag = "32")]
    pub path_status: Option<PathProgress>,
    /// A new path for the session, the checked [`freepush_config::BoxPath`]
    /// ([`freepush_config::to_wire`]), sent with the first step after it
    /// changes (empty: no change).
    #[prost(bytes = "vec", tag = "31")]
    pub path: Vec<u8>,
}

/// A [`PathStatus`] on the wire: the session's progress on its path,
/// which the front tracks (the one tracker of a session) and the
/// controller plans from.
#[derive(Clone, PartialEq, prost::Message)]
pub struct PathProgress {
    #[prost(double, tag = "1")]
    pub progress: f64,
    #[prost(double, tag = "2")]
    pub remaining: f64,
    #[prost(double, tag = "3")]
    pub lateral_error: f64,
    #[prost(double, tag = "4")]
    pub end_distance: f64,
}

impl From<PathStatus> for PathProgress {
    fn from(s: PathStatus) -> Self {
        Self {
            progress: s.progress,
            remaining: s.remaining,
            lateral_error: s.lateral_error,
            end_distance: s.end_distance,
        }
    }
}

impl From<&PathProgress> for PathStatus {
    fn from(p: &PathProgress) -> Self {
        Self {
            progress: p.progress,
            remaining: p.remaining,
            lateral_error: p.lateral_error,
            end_distance: p.end_distance,
        }
    }
}

/// `CLOCK_MONOTONIC` in nanoseconds: one clock for the front and the workers
/// (`std::time::Instant` cannot cross a process boundary).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Close {
    #[prost(uint64, tag = "1")]
    pub session: u64,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct PlanCall {
    /// The checked [`crate::Config`] ([`freepush_config::to_wire`]).
    #[prost(bytes = "vec", tag = "1")]
    pub config: Vec<u8>,
    /// The solve's budget, ms: the configuration's `mpc.deadline_ms`, or
    /// less when the pool cuts it to a slice of a shared worker.
    #[prost(double, tag = "4")]
    pub budget_ms: f64,
    #[prost(double, repeated, tag = "2")]
    pub state: Vec<f64>,
    #[prost(double, repeated, tag = "3")]
    pub goal: Vec<f64>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Ping {
    #[prost(bytes = "vec", tag = "1")]
    pub payload: Vec<u8>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Response {
    #[prost(uint64, tag = "1")]
    pub id: u64,
    #[prost(oneof = "response::Body", tags = "2, 3, 4, 5")]
    pub body: Option<response::Body>,
}

pub mod response {
    // Nearly every answer is a `StepResult`; boxing it would only add an
    // allocation per step to keep the rare small answers small.
    #[allow(clippy::large_enum_variant)]
    #[derive(Clone, PartialEq, prost::Oneof)]
    pub enum Body {
        #[prost(message, tag = "2")]
        Opened(super::Opened),
        /// The result of a `Step` or a `Plan`.
        #[prost(message, tag = "3")]
        Stepped(super::StepResult),
        #[prost(message, tag = "4")]
        Error(super::Failure),
        #[prost(message, tag = "5")]
        Pong(super::Ping),
    }
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Opened {
    /// The worker's process id.
    #[prost(uint32, tag = "1")]
    pub pid: u32,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Adjustment {
    #[prost(string, tag = "1")]
    pub field: String,
    #[prost(double, tag = "2")]
    pub measured: f64,
    #[prost(double, tag = "3")]
    pub used: f64,
}

/// A [`crate::StepOutput`] on the wire; enums as their `freepush.v1` values.
#[derive(Clone, PartialEq, prost::Message)]
pub struct StepResult {
    #[prost(double, tag = "1")]
    pub v: f64,
    #[prost(double, tag = "2")]
    pub omega: f64,
    #[prost(enumeration = "pb::CommandSource", tag = "3")]
    pub source: i32,
    #[prost(enumeration = "pb::SolveStatus", tag = "4")]
    pub status: i32,
    #[prost(uint32, tag = "5")]
    pub iterations: u32,
    #[prost(uint32, tag = "6")]
    pub solves: u32,
    #[prost(uint64, tag = "7")]
    pub solve_time_ns: u64,
    #[prost(bool, tag = "8")]
    pub deadline_missed: bool,
    #[prost(double, tag = "9")]
    pub cost: f64,
    /// The plan's first push force (0 without a plan).
    #[prost(double, tag = "10")]
    pub push_force: f64,
    #[prost(message, repeated, tag = "11")]
    pub adjustments: Vec<Adjustment>,
    /// The plan, when asked for.
    #[prost(message, optional, tag = "12")]
    pub plan: Option<pb::Trajectory>,
    /// Time the worker spent on the request, from decoding it to encoding
    /// the answer, ns (what the transport adds is the rest).
    #[prost(uint64, tag = "13")]
    pub handle_time_ns: u64,
    /// The observed box came no closer to the goal over the last second.
    #[prost(bool, tag = "14")]
    pub stalled: bool,
    /// The floor friction the plan was made with, when online adaptation
    /// is on (0 when off).
    #[prost(double, tag = "15")]
    pub friction_mu_estimate: f64,
    /// The actuation delay the plan was made for, periods.
    #[prost(uint32, tag = "16")]
    pub delay_periods: u32,
    /// The pose goal got a new route after a stall.
    #[prost(bool, tag = "17")]
    pub rerouted: bool,
    /// The commands the session's fallback gives for its next steps if
    /// they are not answered in time, oldest first, as `[v, ω]` pairs: the
    /// rest of the plan the worker would fall back on (empty: a stop).
    /// The front answers from these when a step's budget ends before the
    /// worker has ([`super::session`]).
    #[prost(double, repeated, tag = "18")]
    pub ahead: Vec<f64>,
    /// CPU time the worker's thread spent on the request, ns: unlike the
    /// wall time, it does not grow when the machine's other work takes the
    /// core (the start-up calibration prices steps by it).
    #[prost(uint64, tag = "19")]
    pub cpu_time_ns: u64,
    /// The pose goal was given up after a miss (a `pb::MissReason`; none: 0).
    #[prost(int32, tag = "20")]
    pub miss: i32,
    /// New routes the pose goal has been given, and their length, m.
    #[prost(uint32, tag = "21")]
    pub reroutes: u32,
    #[prost(double, tag = "22")]
    pub reroute_travel: f64,
}

/// The calling thread's CPU time (`CLOCK_THREAD_CPUTIME_ID`), ns.
pub fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer; the clock exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[derive(Clone, Copy, PartialEq, Eq, Debug, prost::Enumeration)]
#[repr(i32)]
pub enum FailureKind {
    /// A bug, a caught panic, or a request that does not read. (What
    /// users send the front has checked: a worker refuses nothing of it.)
    Internal = 0,
    /// The session is unknown to this worker.
    UnknownSession = 2,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Failure {
    #[prost(enumeration = "FailureKind", tag = "1")]
    pub kind: i32,
    #[prost(string, tag = "2")]
    pub message: String,
}

/// `len (u32 LE) ‖ message` in one buffer.
pub fn frame<M: prost::Message>(m: &M) -> Vec<u8> {
    let len = m.encoded_len();
    let mut buf = Vec::with_capacity(4 + len);
    buf.extend_from_slice(&(len as u32).to_le_bytes());
    m.encode(&mut buf).expect("a Vec grows as needed");
    buf
}

/// Reads one frame's body; `Ok(None)` on a clean end of stream.
pub fn read_frame_sync(r: &mut impl std::io::Read) -> std::io::Result<Option<Vec<u8>>> {
    let mut len = [0u8; 4];
    match r.read_exact(&mut len) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e),
    }
    let len = u32::from_le_bytes(len) as usize;
    if len > MAX_FRAME {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("frame of {len} bytes exceeds {MAX_FRAME}"),
        ));
    }
    let mut body = vec![0u8; len];
    r.read_exact(&mut body)?;
    Ok(Some(body))
}

/// Async counterpart of [`read_frame_sync`].
pub async fn read_frame<R: tokio::io::AsyncRead + Unpin>(
    r: &mut R,
) -> std::io::Result<Option<Vec<u8>>> {
    use tokio::io::AsyncReadExt;
    let mut len = [0u8; 4];
    match r.read_exact(&mut len).await {
        Ok(_) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e),
    }
    let len = u32::from_le_bytes(len) as usize;
    if len > MAX_FRAME {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("frame of {len} bytes exceeds {MAX_FRAME}"),
        ));
    }
    let mut body = vec![0u8; len];
    r.read_exact(&mut body).await?;
    Ok(Some(body))
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    #[test]
    fn frames_round_trip() {
        let req = Request {
            id: 42,
            body: Some(request::Body::Step(Step {
                session: 3,
                state: vec![0.5; 9],
                goal: vec![1.0, 2.0, -0.1],
                include_plan: true,
                deadline_monotonic_ns: 123_456_789,
                in_flight: vec![0.2, -0.1],
                contiguous: true,
                path_status: Some(PathProgress {
                    progress: 0.5,
                    remaining: 1.25,
                    lateral_error: 0.01,
                    end_distance: 1.2,
                }),
                path: vec![1, 2, 3],
            })),
        };
        let bytes = frame(&req);
        let mut cursor = std::io::Cursor::new(bytes);
        let body = read_frame_sync(&mut cursor).unwrap().unwrap();
        assert_eq!(Request::decode(body.as_slice()).unwrap(), req);
        assert!(read_frame_sync(&mut cursor).unwrap().is_none());
    }

    #[test]
    fn oversized_frames_are_refused() {
        let mut bytes = ((MAX_FRAME + 1) as u32).to_le_bytes().to_vec();
        bytes.extend_from_slice(&[0; 16]);
        let err = read_frame_sync(&mut std::io::Cursor::new(bytes)).unwrap_err();
        assert_eq!(err.kind(), std::io::ErrorKind::InvalidData);
    }
}
