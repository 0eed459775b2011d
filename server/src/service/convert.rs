//! The service's side of the API boundary: checked requests come from
//! [`freepush_config::convert`] (re-exported here), refusals become
//! `INVALID_ARGUMENT` with a `BadRequest` detail, and the controller's
//! results become proto replies.

pub use freepush_config::convert::*;
use freepush_model::{ParamError, State};
use freepush_proto::v1 as pb;
use tonic::Code;
use tonic_types::{ErrorDetails, StatusExt};

use crate::controller::{CommandSource, Miss, Plan};
use crate::Status as SolverStatus;

/// A refused field as the gRPC status a client gets: `INVALID_ARGUMENT`,
/// the message `field: reason`, and a `BadRequest` field violation.
pub fn invalid_argument(e: ParamError) -> tonic::Status {
    tonic::Status::with_error_details(
        Code::InvalidArgument,
        e.to_string(),
        ErrorDetails::with_bad_request_violation(e.field, e.reason),
    )
}

// ---------- domain → proto ----------

pub fn solve_status(s: SolverStatus) -> pb::SolveStatus {
    match s {
        SolverStatus::Converged => pb::SolveStatus::Converged,
        SolverStatus::Acceptable => pb::SolveStatus::Acceptable,
        SolverStatus::DeadlineReached => pb::SolveStatus::DeadlineReached,
        SolverStatus::IterationLimit => pb::SolveStatus::IterationLimit,
        SolverStatus::Truncated => pb::SolveStatus::Truncated,
        SolverStatus::Infeasible => pb::SolveStatus::Infeasible,
        SolverStatus::Failed => pb::SolveStatus::Failed,
    }
}

pub fn miss_reason(m: Miss) -> pb::MissReason {
    match m {
        Miss::Stopped => pb::MissReason::Stopped,
        Miss::TravelLimit => pb::MissReason::TravelLimit,
        Miss::ReroutesExhausted => pb::MissReason::ReroutesExhausted,
    }
}

pub fn command_source(s: CommandSource) -> pb::CommandSource {
    match s {
        CommandSource::Plan => pb::CommandSource::Plan,
        CommandSource::PreviousPlan => pb::CommandSource::PreviousPlan,
        CommandSource::Stop => pb::CommandSource::Stop,
    }
}

fn pose_msg(p: &[f64; 3]) -> pb::Pose2D {
    pb::Pose2D {
        x: p[0],
        y: p[1],
        theta: p[2],
    }
}

pub fn state_msg(x: &State) -> pb::State {
    pb::State { values: x.to_vec() }
}

pub fn trajectory(plan: &Plan) -> pb::Trajectory {
    pb::Trajectory {
        robot: plan.robot.iter().map(pose_msg).collect(),
        object: plan.object.iter().map(pose_msg).collect(),
        push_force: plan.push_force.clone(),
        states: plan.states.iter().map(state_msg).collect(),
        controls: plan
            .controls
            .iter()
            .map(|u| pb::ControlInput { a: u[0], xi: u[1] })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_names_the_field_and_carries_a_bad_request() {
        let s = pb::SessionConfig {
            config: Some(pb::Config {
                mpc: Some(pb::MpcSettings {
                    horizon: Some(1),
                    ..Default::default()
                }),
                ..Default::default()
            }),
            goal: Some(pb::Goal::default()),
            ..Default::default()
        };
        let status =
            invalid_argument(SessionSetup::from_proto(&s, &ProtoDefaults::default()).unwrap_err());
        assert_eq!(status.code(), Code::InvalidArgument);
        assert_eq!(
            status.message(),
            "config.mpc.horizon: must be in [2, 200], got 1"
        );
        let details = status.get_error_details();
        let bad = details.bad_request().expect("bad request detail");
        assert_eq!(bad.field_violations[0].field, "config.mpc.horizon");
        assert_eq!(
            bad.field_violations[0].description,
            "must be in [2, 200], got 1"
        );
    }

    #[test]
    fn solver_status_names_match_the_wire_names() {
        use freepush_proto::names::ShortName;
        for s in [
            SolverStatus::Converged,
            SolverStatus::Acceptable,
            SolverStatus::DeadlineReached,
            SolverStatus::IterationLimit,
            SolverStatus::Truncated,
            SolverStatus::Infeasible,
            SolverStatus::Failed,
        ] {
            assert_eq!(solve_status(s).short_name(), s.as_str());
        }
    }
}
