//! JSON renderings of the service's replies for the command line
//! (`freepush plan`, `freepush stats`), with enum values as short
//! snake-case names (`converged`, `plan`).

use freepush_proto::names::short_name_of;
use freepush_proto::v1 as pb;
use serde_json::{json, Value};

/// `SOLVE_STATUS_CONVERGED` → `converged`; unknown numbers as `unknown`.
pub fn status_name(status: i32) -> String {
    short_name_of::<pb::SolveStatus>(status)
}

/// `COMMAND_SOURCE_PLAN` → `plan`.
pub fn source_name(source: i32) -> String {
    short_name_of::<pb::CommandSource>(source)
}

/// A finite number, or `null` (JSON has no NaN).
fn num(v: f64) -> Value {
    if v.is_finite() {
        json!(v)
    } else {
        Value::Null
    }
}

fn pose(p: &pb::Pose2D) -> Value {
    json!([num(p.x), num(p.y), num(p.theta)])
}

/// A planned trajectory: poses, push forces, states and controls.
pub fn trajectory(t: &pb::Trajectory) -> Value {
    json!({
        "robot": t.robot.iter().map(pose).collect::<Vec<_>>(),
        "object": t.object.iter().map(pose).collect::<Vec<_>>(),
        "push_force": t.push_force.iter().copied().map(num).collect::<Vec<_>>(),
        "x": t.states.iter().map(|s| s.values.iter().copied().map(num).collect::<Vec<_>>()).collect::<Vec<_>>(),
        "u": t.controls.iter().map(|u| json!([num(u.a), num(u.xi)])).collect::<Vec<_>>(),
    })
}

/// `PlanReply` as printed by `freepush plan`.
pub fn plan_reply(r: &pb::PlanReply) -> Value {
    json!({
        "v": num(r.v),
        "omega": num(r.omega),
        "status": status_name(r.status),
        "iterations": r.iterations,
        "solve_ms": r.solve_time_us as f64 / 1e3,
        "cost": num(r.cost),
        "plan": r.plan.as_ref().map(trajectory),
    })
}

/// A `ControlReply` without its plan (for logs).
pub fn control_reply(r: &pb::ControlReply) -> Value {
    json!({
        "seq": r.seq,
        "v": num(r.v),
        "omega": num(r.omega),
        "status": status_name(r.status),
        "source": source_name(r.source),
        "iterations": r.iterations,
        "solve_ms": r.solve_time_us as f64 / 1e3,
        "server_ms": r.server_time_us as f64 / 1e3,
        "deadline_missed": r.deadline_missed,
        "push_force": num(r.push_force),
        "goal_reached": r.goal_reached,
        "goal_distance": num(r.goal_distance),
        "contact_separation": num(r.contact_separation),
        "contact_lost": r.contact_lost,
        "adjusted_fields": r.adjusted_fields,
        "dropped_observations": r.dropped_observations,
    })
}

fn latency(l: &Option<pb::LatencySummary>) -> Value {
    match l {
        None => Value::Null,
        Some(l) => json!({
            "count": l.count,
            "p50_ms": num(l.p50_ms),
            "p90_ms": num(l.p90_ms),
            "p99_ms": num(l.p99_ms),
            "max_ms": num(l.max_ms),
        }),
    }
}

/// `StatsReply` as printed by `freepush stats`.
pub fn stats_reply(s: &pb::StatsReply) -> Value {
    json!({
        "solves": s.solves,
        "failures": s.failures,
        "deadline_misses": s.deadline_misses,
        "dropped_observations": s.dropped_observations,
        "solve": latency(&s.solve),
        "server": latency(&s.server),
        "active_sessions": s.active_sessions,
        "total_sessions": s.total_sessions,
        "sessions": s.sessions.iter().map(|x| json!({
            "id": x.id,
            "name": x.name,
            "caller": x.caller,
            "solves": x.solves,
            "failures": x.failures,
            "deadline_misses": x.deadline_misses,
            "dropped_observations": x.dropped_observations,
            "solve": latency(&x.solve),
            "server": latency(&x.server),
            "worker": x.worker,
            "demand": x.demand,
            "demand_measured": x.demand_measured,
        })).collect::<Vec<_>>(),
        "workers": s.workers.iter().map(|w| json!({
            "index": w.index,
            "alive": w.alive,
            "utilisation": w.utilisation,
            "demand": w.demand,
            "sessions": w.sessions,
        })).collect::<Vec<_>>(),
        "target_utilisation": s.target_utilisation,
        "refused_at_capacity": s.refused_at_capacity,
        "refused_max_sessions": s.refused_max_sessions,
        "step_ms_per_interval": s.step_ms_per_interval,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn enum_names() {
        assert_eq!(status_name(pb::SolveStatus::Converged as i32), "converged");
        assert_eq!(status_name(99), "unknown");
        assert_eq!(
            source_name(pb::CommandSource::PreviousPlan as i32),
            "previous_plan"
        );
    }

    #[test]
    fn nan_becomes_null() {
        let v = plan_reply(&pb::PlanReply {
            cost: f64::NAN,
            ..Default::default()
        });
        assert!(v["cost"].is_null());
        assert_eq!(v["status"], "unspecified");
        assert!(v["plan"].is_null());
    }
}
