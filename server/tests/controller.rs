//! Controller behaviour that the closed-loop scenarios do not isolate:
//! warm starts, clamping of measured states, fallbacks and their limits.

use freepush_server::{CommandSource, Config, Controller, Status};

const START: [f64; 9] = [0.0; 9];
const GOAL: [f64; 3] = [1.5, 0.3, 0.0];

fn config() -> Config {
    let mut c = Config::default();
    c.mpc.horizon = 30;
    c.mpc.deadline_ms = 5000.0;
    // Converged cold starts: the tests below are about what follows one
    // (warm starts, templates, fallbacks); the cold budget has its own.
    c.mpc.cold_iterations = 0;
    c
}

#[test]
fn warm_start_needs_fewer_iterations_than_the_cold_start() {
    let mut ctl = Controller::new(config()).unwrap();
    let cold = ctl.step(&START, GOAL).unwrap();
    assert!(cold.status == Status::Converged || cold.status == Status::Acceptable);
    assert_eq!(cold.source, CommandSource::Plan);
    // The next measured state is the plan's own prediction.
    let next = cold.plan.states[1];
    assert!(cold.restarted, "the first step solves from guesses");
    let warm = ctl.step(&next, GOAL).unwrap();
    assert_eq!(warm.solves, 1, "a good warm start needs no restart");
    assert!(!warm.restarted);
    assert!(
        warm.iterations < cold.iterations,
        "warm {} vs cold {}",
        warm.iterations,
        cold.iterations
    );
    // The command is the plan's first velocities (docs/model.md section 5).
    let x1 = warm.plan.states[1];
    assert_eq!((warm.command.v, warm.command.omega), (x1[3], x1[4]));
    let u0 = warm.plan.controls[0];
    assert!((x1[3] - (next[3] + u0[0] * 0.1)).abs() < 1e-12);
}

#[test]
fn a_warm_step_stops_at_its_iteration_budget_with_a_usable_plan() {
    // A measured state off the plan's prediction, so that the warm solve
    // needs more than one iteration to converge.
    let step_from_off_state = |warm_iterations: u32, truncate_violation: f64| {
        let mut c = config();
        c.mpc.warm_iterations = warm_iterations;
        c.mpc.truncate_violation = truncate_violation;
        let mut ctl = Controller::new(c).unwrap();
        let cold = ctl.step(&START, GOAL).unwrap();
        let mut next = cold.plan.states[1];
        next[5] += 0.05; // φ
        next[7] += 0.1; // φ̇
        ctl.step(&next, GOAL).unwrap()
    };
    let full = step_from_off_state(0, 0.05);
    assert!(full.status.is_success(), "{:?}", full.status);
    assert!(full.iterations > 1, "{}", full.iterations);

    let cut = step_from_off_state(1, 10.0);
    assert_eq!((cut.status, cut.iterations), (Status::Truncated, 1));
    assert_eq!((cut.source, cut.solves), (CommandSource::Plan, 1));
    assert!(!cut.restarted && !cut.deadline_missed);
    let x1 = cut.plan.states[1];
    assert_eq!((cut.command.v, cut.command.omega), (x1[3], x1[4]));

    // No violation is small enough: the budget never stops it.
    let strict = step_from_off_state(1, 0.0);
    assert_eq!(
        (strict.status, strict.iterations),
        (full.status, full.iterations)
    );
}

#[test]
fn a_cold_step_stops_at_its_budget_and_the_warm_steps_go_on_from_its_plan() {
    let mut c = config();
    c.mpc.cold_iterations = 3;
    c.mpc.truncate_violation = 10.0;
    let mut ctl = Controller::new(c).unwrap();
    let cold = ctl.step(&START, GOAL).unwrap();
    assert_eq!((cold.status, cold.iterations), (Status::Truncated, 3));
    assert_eq!((cold.source, cold.solves), (CommandSource::Plan, 1));
    assert!(cold.restarted);
    // The next step is a warm start from that plan, not another restart.
    let warm = ctl.step(&cold.plan.states[1], GOAL).unwrap();
    assert!(!warm.restarted, "{:?}", warm.status);
    assert_eq!(warm.source, CommandSource::Plan);
}

#[test]
fn out_of_bound_measurements_are_clamped_and_reported() {
    let mut ctl = Controller::new(config()).unwrap();
    let mut x = START;
    x[3] = -0.02; // sensor noise: a small backwards speed
    x[5] = 75f64.to_radians(); // φ beyond the 60° bound
    let out = ctl.step(&x, GOAL).unwrap();
    let fields: Vec<_> = out.adjustments.iter().map(|a| a.field).collect();
    assert_eq!(fields, ["v_r", "phi"]);
    assert_eq!(out.adjustments[0].used, 0.0);
    assert!((out.adjustments[1].used - 60f64.to_radians()).abs() < 1e-12);
    assert_eq!(out.plan.states[0][3], 0.0);
    assert!(out.status == Status::Converged || out.status == Status::Acceptable);
}

#[test]
fn a_missed_deadline_replays_the_previous_plan_then_stops() {
    let mut c = config();
    c.mpc.horizon = 10;
    let mut ctl = Controller::new(c).unwrap();
    let first = ctl.step(&START, GOAL).unwrap();
    assert_eq!(first.source, CommandSource::Plan);
    // From now on every solve is cut before its first iteration.
    ctl.set_deadline_ms(1e-6).unwrap();
    let x = first.plan.states[1];
    for age in 1..=9 {
        let out = ctl.step(&x, GOAL).unwrap();
        assert!(out.deadline_missed);
        assert_eq!(out.status, Status::DeadlineReached);
        assert_eq!(out.source, CommandSource::PreviousPlan, "age {age}");
        let expect = first.plan.states[age + 1];
        assert_eq!((out.command.v, out.command.omega), (expect[3], expect[4]));
    }
    let out = ctl.step(&x, GOAL).unwrap();
    assert_eq!(
        out.source,
        CommandSource::Stop,
        "a 10-interval plan is used up"
    );
    assert_eq!((out.command.v, out.command.omega), (0.0, 0.0));
    // With time again, planning resumes.
    ctl.set_deadline_ms(5000.0).unwrap();
    assert_eq!(ctl.step(&x, GOAL).unwrap().source, CommandSource::Plan);
}

#[test]
fn a_goal_off_the_pushing_axis_gets_the_robot_moving() {
    // Goal 60° to the left under the terminal cost (routes off: a route
    // would plan it as a tight turn): turning in place is a stationary
    // point of the terminal cost; the restarts from rolled-out guesses must
    // find a plan that moves the object.
    let mut c = Config::default();
    c.mpc.deadline_ms = 5000.0;
    c.mpc.routes = false;
    let mut ctl = Controller::new(c).unwrap();
    let model = ctl.config().model();
    let p = model.object_pose(&START);
    let goal = [p[0] + 0.5, p[1] + 0.866, 0.0];
    let out = ctl.step(&START, goal).unwrap();
    assert!(out.restarted && out.solves >= 1, "{out:?}");
    let end = out.plan.object.last().unwrap();
    let moved = (end[0] - p[0]).hypot(end[1] - p[1]);
    assert!(moved > 0.1, "planned object motion {moved} m");
}

#[test]
fn skipped_steps_replay_the_plan_and_keep_the_warm_start_aligned() {
    // The terminal-cost problem, whose iteration counts below were measured
    // (a route's references move with the box as well).
    let mut c = config();
    c.mpc.routes = false;
    let mut ctl = Controller::new(c).unwrap();
    let first = ctl.step(&START, GOAL).unwrap();
    // Two steps are answered without solving (their budget was used up in
    // a queue); the robot follows the replayed plan meanwhile.
    for age in 1..=2 {
        let out = ctl.skip(&first.plan.states[age]);
        assert_eq!(out.source, CommandSource::PreviousPlan);
        assert!(out.deadline_missed);
        assert_eq!(out.solves, 0);
        let expect = first.plan.states[age + 1];
        assert_eq!((out.command.v, out.command.omega), (expect[3], expect[4]));
    }
    // Three intervals after the plan was made, the warm start is shifted by
    // three and needs only a few iterations.
    let out = ctl.step(&first.plan.states[3], GOAL).unwrap();
    assert_eq!(out.source, CommandSource::Plan);
    assert_eq!(out.solves, 1);
    // (3 here; without the extra shifts the misaligned start needs 5.)
    assert!(out.iterations <= 4, "{} iterations", out.iterations);
}

#[test]
fn a_moved_goal_restarts_from_fresh_guesses() {
    let mut ctl = Controller::new(config()).unwrap();
    let first = ctl.step(&START, GOAL).unwrap();
    let x = first.plan.states[1];
    assert_eq!(
        ctl.step(&x, GOAL).unwrap().solves,
        1,
        "same goal: warm start"
    );
    // The old solution belongs to the old goal: the controller drops it and
    // solves from the rolled-out guesses.
    let moved = [GOAL[0] - 0.5, GOAL[1] + 1.0, 0.0];
    let out = ctl.step(&first.plan.states[2], moved).unwrap();
    assert!(out.restarted);
    assert_eq!(out.source, CommandSource::Plan);
    // A goal nudged by less than 5 cm keeps the warm start.
    let nudged = [moved[0] + 0.01, moved[1], 0.0];
    let out = ctl.step(&out.plan.states[1], nudged).unwrap();
    assert!(!out.restarted);
    assert_eq!(out.solves, 1);
}

#[test]
fn a_cold_start_towards_a_goal_seen_before_begins_from_its_template() {
    let mut ctl = Controller::new(config()).unwrap();
    let first = ctl.step(&START, GOAL).unwrap();
    assert_eq!(first.status, Status::Converged);
    assert!(first.restarted && !first.templated);
    ctl.reset();
    // The same push seen from a robot 2 m away, turned by 90°.
    let quarter = std::f64::consts::FRAC_PI_2;
    let mut start = START;
    start[..3].copy_from_slice(&[2.0, 1.0, quarter]);
    let moved = |p: [f64; 3]| [2.0 - p[1], 1.0 + p[0], p[2] + quarter];
    let again = ctl.step(&start, moved(GOAL)).unwrap();
    assert!(again.templated, "a template for the same relative goal");
    assert!(
        again.iterations * 3 <= first.iterations,
        "templated {} vs rollout {} iterations",
        again.iterations,
        first.iterations
    );
    // It is the same plan, moved.
    let (a, b) = (
        first.plan.object.last().unwrap(),
        again.plan.object.last().unwrap(),
    );
    let expected = moved(*a);
    assert!(
        (b[0] - expected[0]).hypot(b[1] - expected[1]) < 1e-3,
        "{b:?} vs {expected:?}"
    );
    // With templates off the cold start is a rollout again.
    ctl.use_templates(false);
    ctl.reset();
    let off = ctl.step(&start, moved(GOAL)).unwrap();
    assert!(!off.templated && off.restarted);
}
