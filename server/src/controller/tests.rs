//! The controller's stages together, on its own solver.

use super::reference::{straight_at, SpeedProfile};
use super::tuning::StraightTuning;
use super::*;
use freepush_config::{BoxPath, PathFinish};
use freepush_model::state::ix;
use freepush_model::State;
use freepush_model::NX;
use std::f64::consts::FRAC_PI_4;

#[test]
fn seeded_templates_start_a_first_step_from_rest_and_keep_its_outcome() {
    let mut config = Config::default();
    // No deadline cuts a solve, whatever else the machine runs.
    config.mpc.deadline_ms = 10_000.0;
    let mut seeded = Controller::new(config.clone()).unwrap();
    let kept = seeded.seed_templates().unwrap();
    // Most of the grid converges without the cold budget; what is not
    // kept is left to the rollouts.
    let grid = crate::template::seed_goals(&seeded.tuning().templates).len();
    assert!(kept * 2 > grid, "kept {kept} of {grid}");
    // A goal between the grid's points, from another pose: the moved
    // template starts the step, and the step's plan moves the box.
    let mut state: State = [0.0; NX];
    state[ix::X] = 1.0;
    state[ix::Y] = -2.0;
    state[ix::THETA] = 0.7;
    let object = seeded.solve.problem().model().object_pose(&state);
    let (s, c) = state[ix::THETA].sin_cos();
    let (ahead, left) = (1.6, 0.6);
    let goal = [
        object[0] + c * ahead - s * left,
        object[1] + s * ahead + c * left,
        1.0,
    ];
    let out = seeded.step(&state, goal).unwrap();
    assert!(out.templated);
    assert_eq!(out.source, CommandSource::Plan);
    let mut rollout = Controller::new(config).unwrap();
    let cold = rollout.step(&state, goal).unwrap();
    assert!(!cold.templated);
    // Fewer iterations to a plan that pushes the box the same way (the
    // same first command up to what the cut cold start leaves open).
    assert!(out.iterations < cold.iterations, "{out:?} {cold:?}");
    assert!(
        (out.command.v - cold.command.v).abs() < 0.05,
        "{out:?} {cold:?}"
    );
    assert!(
        (out.command.omega - cold.command.omega).abs() < 0.2,
        "{out:?} {cold:?}"
    );
}

#[test]
fn steps_report_the_friction_they_planned_with_only_when_adapting() {
    let state: State = [0.0; NX];
    let goal = [1.5, 0.0, 0.0];
    let mut off = Controller::new(Config::default()).unwrap();
    assert_eq!(off.step(&state, goal).unwrap().friction_mu, None);
    assert_eq!(off.friction_mu(), None);
    let mut config = Config::default();
    config.adaptation.enabled = true;
    let mut on = Controller::new(config.clone()).unwrap();
    // At rest nothing is learnt: the configured μ.
    let out = on.step(&state, goal).unwrap();
    assert_eq!(out.friction_mu, Some(config.object.mu));
    assert_eq!(on.solve.problem().model().object.mu, config.object.mu);
}

#[test]
fn a_delayed_robot_is_planned_from_where_the_commands_in_flight_take_it() {
    let mut config = Config::default();
    config.mpc.delay_periods = 1;
    config.mpc.estimate_delay = false;
    let mut c = Controller::new(config.clone()).unwrap();
    let model = config.model();
    let (dt, substeps) = (config.mpc.dt, config.mpc.substeps);
    let mut state: State = [0.0; NX];
    state[ix::V] = 0.2;
    state[ix::OMEGA] = -0.1;
    // Before any command: the robot's velocity loop holds its velocity.
    let held = model.track_velocity(&state, 0.2, -0.1, dt, substeps);
    assert_eq!(c.observer.predict(&model, &state), held);
    assert!(held[ix::X] > 0.015, "{held:?}");
    // Only the last `delay_periods` commands are still in flight.
    let older = Command { v: 0.3, omega: 0.5 };
    let last = Command { v: 0.1, omega: 0.3 };
    c.set_in_flight(&[older, last]);
    assert_eq!(
        c.observer.predict(&model, &state),
        model.track_velocity(&state, last.v, last.omega, dt, substeps)
    );
    // A step's command is the next one in flight.
    let out = c.step(&state, [1.5, 0.0, 0.0]).unwrap();
    assert_eq!(out.delay_periods, 1);
    assert_eq!(c.observer.last_sent(), Some(&out.command));
    assert_eq!(
        c.observer.predict(&model, &state),
        model.track_velocity(&state, out.command.v, out.command.omega, dt, substeps)
    );
    // Without a delay the measured state is planned from as it is.
    config.mpc.delay_periods = 0;
    let mut none = Controller::new(config).unwrap();
    none.set_in_flight(&[last]);
    assert_eq!(none.observer.predict(&model, &state), state);
    assert_eq!(none.step(&state, [1.5, 0.0, 0.0]).unwrap().delay_periods, 0);
}

#[test]
fn the_delay_is_planned_for_as_estimated() {
    let mut c = Controller::new(Config::default()).unwrap();
    assert_eq!(c.delay_periods(), 0);
    // A robot whose velocity reports lag the commands by two periods.
    let command = |k: usize| Command {
        v: 0.15 + 0.1 * (k as f64 * 0.4).sin(),
        omega: 0.4 * (k as f64 * 0.3).cos(),
    };
    let mut sent = Vec::new();
    for k in 0..c.tuning().delay.window + 10 {
        let applied = k.checked_sub(3).map_or(Command::default(), command);
        let mut state: State = [0.0; NX];
        state[ix::V] = applied.v;
        state[ix::OMEGA] = applied.omega;
        // The estimate is fed the commands the caller sent, not the
        // controller's own (a session's record overrides them).
        c.set_in_flight(&sent);
        c.skip(&state);
        sent.push(command(k));
    }
    c.set_in_flight(&sent);
    assert_eq!(c.delay_periods(), 2);
    // A reset (the next run may be another robot) starts again from the
    // configured delay, with no commands in flight: the bench runs
    // every scenario on one controller, and a nominal row after a
    // delayed one was planned for that delay.
    c.reset();
    assert_eq!(c.delay_periods(), 0);
    assert!(c.observer.in_flight_is_empty());
}

/// A route from the origin, facing +x, to a goal 45° to the left and
/// 1.5 m away, at 0.2 m/s: an arc of 0.6 m radius (about 0.57 m
/// long), then a line of about 0.99 m. Also the arc's length.
fn left45_route() -> (BoxPath, f64) {
    let goal = [1.5 * FRAC_PI_4.cos(), 1.5 * FRAC_PI_4.sin()];
    let points = super::route::route([0.0; 3], goal, 0.6, 1.0).unwrap();
    let path = BoxPath::new(points, None, 0.2, PathFinish::Stop).unwrap();
    let arc = 0.6 * path.heading_at(path.length());
    (path, arc)
}

#[test]
fn a_route_is_straight_on_its_line_and_not_on_its_arc() {
    let (path, arc) = left45_route();
    assert!((0.5..0.65).contains(&arc), "{arc}");
    for s in [0.1, 0.3, arc - 0.15] {
        assert!(
            !straight_at(&path, s, &StraightTuning::default()),
            "on the arc at {s}"
        );
    }
    for s in [
        arc + 0.15,
        arc + 0.5,
        path.length() - 0.05,
        path.length() + 1.0,
    ] {
        assert!(
            straight_at(&path, s, &StraightTuning::default()),
            "on the line at {s}"
        );
    }
}

#[test]
fn a_route_cruises_on_its_line_and_slows_on_its_arc_and_its_approach() {
    let (path, arc) = left45_route();
    let profile = SpeedProfile::route(&path, 0.3, 0.5);
    let step = |s: f64| profile.speed_at(s, straight_at(&path, s, &StraightTuning::default()));
    for s in [0.05, 0.3, arc - 0.15] {
        assert!((step(s) - 0.2).abs() < 1e-12, "on the arc at {s}");
    }
    for s in [arc + 0.15, path.length() - 0.55] {
        assert!((step(s) - 0.3).abs() < 1e-12, "on the line at {s}");
    }
    for s in [path.length() - 0.45, path.length(), path.length() + 0.5] {
        assert!((step(s) - 0.2).abs() < 1e-12, "on the approach at {s}");
    }
    // A path keeps its own speed everywhere.
    let constant = SpeedProfile::constant(&path);
    for s in [0.05, arc + 0.15, path.length()] {
        let speed = constant.speed_at(s, straight_at(&path, s, &StraightTuning::default()));
        assert!((speed * 0.1 - 0.02).abs() < 1e-12);
    }
}

#[test]
fn a_box_off_its_line_at_the_end_of_its_route_is_brought_in_slowly() {
    // A straight route 0.3 m ahead, then the box 0.1 m from its end and
    // 3 cm off the line: slowed within 0.03 m of tolerance (3 cm is
    // more than 0.73 of it), not within the default 0.05 m.
    let state: State = [0.0; NX];
    let spacing = |tolerance: f64| -> Vec<f64> {
        let mut c = Controller::new(Config::default()).unwrap();
        c.set_goal_tolerance(tolerance).unwrap();
        let box_at = c.config().model().object_pose(&state);
        let goal = [box_at[0] + 0.3, box_at[1], 0.0];
        c.step(&state, goal).unwrap();
        let mut near = state;
        near[ix::X] = 0.2;
        near[ix::Y] = 0.03;
        c.step(&near, goal).unwrap();
        c.solve
            .problem()
            .references()
            .windows(2)
            .map(|w| (w[1].point[0] - w[0].point[0]).hypot(w[1].point[1] - w[0].point[1]))
            .collect()
    };
    let slow = spacing(0.03);
    assert!(slow.iter().all(|&d| (d - 0.008).abs() < 1e-9), "{slow:?}");
    let approach = spacing(0.05);
    assert!(
        approach.iter().all(|&d| (d - 0.02).abs() < 1e-9),
        "{approach:?}"
    );
    let mut c = Controller::new(Config::default()).unwrap();
    assert!(c.set_goal_tolerance(0.0).is_err());
}

#[test]
fn a_path_is_finished_as_a_pose_goal_on_its_end_over_its_last_metres_only_when_asked() {
    let config = Config::default();
    let start: State = [0.0; NX];
    let object = config.model().object_pose(&start);
    let end = [object[0] + 0.4, object[1]];
    let path = Arc::new(
        BoxPath::new(
            vec![[object[0], object[1]], end],
            None,
            0.15,
            PathFinish::Stop,
        )
        .unwrap(),
    );
    for (finish_length, routed) in [(0.0, None), (0.5, Some([end[0], end[1], 0.0]))] {
        let mut tuning = ControllerTuning::default();
        tuning.path.finish_length = finish_length;
        let mut c = Controller::with_tuning(config.clone(), tuning).unwrap();
        c.set_path(Some(path.clone()));
        let status = freepush_config::PathTracker::new()
            .observe(&path, Controller::path_box(&config.model(), &start));
        let out = c.step_path(&start, status).unwrap();
        assert_eq!(c.goals.route_goal(), routed, "{finish_length}");
        assert!(out.path.is_some_and(|s| (s.remaining - 0.4).abs() < 1e-9));
    }
}

#[test]
fn a_step_whose_caller_has_gone_starts_no_more_solves() {
    use std::sync::atomic::AtomicBool;
    use std::sync::Arc;
    let state: State = [0.0; NX];
    let goal = [1.5, 0.0, 0.0];
    let mut c = Controller::new(Config::default()).unwrap();
    let out = c.step(&state, goal).unwrap();
    assert!(out.solves >= 1, "{out:?}");
    // The worker's flag, set by a cancel: the warm solve stops at its
    // first iteration, and no restart follows it.
    freepush_ipopt::watch_cancel_flag(Some(Arc::new(AtomicBool::new(true))));
    let cancelled = c.step(&state, goal);
    freepush_ipopt::watch_cancel_flag(None);
    let cancelled = cancelled.unwrap();
    assert_eq!(
        cancelled.solves, 1,
        "{} solves in {:?}",
        cancelled.solves, cancelled.solve_time
    );
    assert_ne!(cancelled.source, CommandSource::Plan);
    // A cold step cancelled from the start solves nothing.
    let mut cold = Controller::new(Config::default()).unwrap();
    freepush_ipopt::watch_cancel_flag(Some(Arc::new(AtomicBool::new(true))));
    let out = cold.step(&state, goal);
    freepush_ipopt::watch_cancel_flag(None);
    assert_eq!(out.unwrap().solves, 0);
}
