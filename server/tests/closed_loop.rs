//! The reference scenarios (issue 2) in closed loop against the plant:
//! each must bring the object within 5 cm of its goal in 40 s.
//!
//! The tests give each step a 1 s budget, so that their outcome does not
//! depend on how loaded the machine is (test threads share one Ipopt lock);
//! `freepush-server bench` measures the same runs under the real 50 ms
//! deadline.

use freepush_model::{Model, ObjectParams};
use freepush_plant::model::ModelPlant;
use freepush_server::sim::{run, RunLimits, Scenario};
use freepush_server::{Config, Controller, HessianStrategy};

fn config() -> Config {
    let mut c = Config::default();
    c.mpc.deadline_ms = 1000.0;
    c
}

/// Runs the first `count` reference scenarios against the model plant of
/// a box with `truth`'s parameters and asserts that every one is reached.
fn run_all(config: Config, truth: ObjectParams, count: usize) {
    let model = config.model();
    let dt = config.mpc.dt;
    let mut controller = Controller::new(config.clone()).expect("controller");
    let mut failures = Vec::new();
    for scenario in Scenario::reference(&model).into_iter().take(count) {
        let mut plant = ModelPlant::new(Model::new(config.robot, truth), scenario.start, dt);
        let out = run(
            &mut controller,
            &mut plant,
            &scenario,
            RunLimits::default(),
            |_, _| {},
        )
        .unwrap();
        let worst_ms = out
            .steps
            .iter()
            .map(|s| s.output.solve_time.as_secs_f64() * 1e3)
            .fold(0.0, f64::max);
        eprintln!(
            "{:28} reached={} error={:.3} m t={:.1} s steps={} worst={:.1} ms",
            out.name,
            out.reached,
            out.final_error,
            out.sim_time,
            out.steps.len(),
            worst_ms
        );
        if !out.reached {
            failures.push(format!("{} (error {:.3} m)", out.name, out.final_error));
        }
    }
    assert!(failures.is_empty(), "not reached: {failures:?}");
}

#[test]
fn reference_scenarios_reach_their_goals_with_default_settings() {
    let config = config();
    run_all(config.clone(), config.object, 5);
}

#[test]
fn reference_scenarios_reach_their_goals_with_the_other_hessian() {
    let mut config = config();
    config.mpc.hessian = match config.mpc.hessian {
        HessianStrategy::Exact => HessianStrategy::LimitedMemory,
        HessianStrategy::LimitedMemory => HessianStrategy::Exact,
    };
    run_all(config.clone(), config.object, 5);
}

/// The nominal physics plant at `scenario`'s start.
fn physics_plant(config: &Config, scenario: &Scenario) -> Box<dyn freepush_plant::Plant> {
    freepush_plant::PlantSettings::nominal(freepush_plant::PlantKind::Physics)
        .build(
            &config.robot,
            &config.object,
            &scenario.start,
            config.mpc.dt,
        )
        .expect("physics plant")
}

/// Runs `scenario` against the nominal physics plant.
fn run_on_physics(
    controller: &mut Controller,
    config: &Config,
    scenario: &Scenario,
) -> freepush_server::sim::RunOutcome {
    let mut plant = physics_plant(config, scenario);
    run(
        controller,
        plant.as_mut(),
        scenario,
        RunLimits::default(),
        |_, _| {},
    )
    .unwrap()
}

/// The default configuration delivers on the independent physics plant
/// (rapier3d, Coulomb floor friction), where the controller's model is
/// wrong in kind, not only in its parameters.
#[test]
fn pushes_reach_their_goals_on_the_physics_plant() {
    let config = config();
    let model = config.model();
    let mut controller = Controller::new(config.clone()).expect("controller");
    let mut failures = Vec::new();
    for scenario in Scenario::reference(&model)
        .into_iter()
        .filter(|s| ["straight_1.5m", "left30_1.5m", "right60_1.5m"].contains(&s.name.as_str()))
    {
        let out = run_on_physics(&mut controller, &config, &scenario);
        eprintln!(
            "{:28} physics reached={} error={:.3} m t={:.1} s",
            out.name, out.reached, out.final_error, out.sim_time
        );
        if !out.reached {
            failures.push(format!("{} (error {:.3} m)", out.name, out.final_error));
        }
    }
    assert!(
        failures.is_empty(),
        "not reached on the physics plant: {failures:?}"
    );
}

#[test]
fn pushes_reach_their_goals_when_the_plant_differs_from_the_model() {
    // The controller believes the paper's box; the real one has its mass
    // towards the ends (1.5x the uniform inertia), more friction, and a
    // friction law three times as steep. (Mass alone would change nothing
    // of the motion: q̈ is invariant to scaling m and I together.)
    let config = config();
    let mut truth = config.object;
    truth.inertia = Some(1.5 * config.object.inertia());
    truth.mu = 0.6;
    truth.friction_steepness = 3.0 * config.object.friction_steepness;
    run_all(config, truth, 3);
}

/// A pose goal followed along a route (`mpc.routes`) arrives on the
/// physics plant, and sooner than under the terminal cost alone, whose plan
/// always arrives at the end of its receding horizon (docs/decisions/routes.md).
#[test]
fn routes_deliver_sooner_than_the_terminal_cost_on_the_physics_plant() {
    let time_to_goal = |routes: bool, name: &str| {
        let mut config = config();
        config.mpc.routes = routes;
        let model = config.model();
        let scenario = Scenario::reference(&model)
            .into_iter()
            .find(|s| s.name == name)
            .expect("a reference scenario");
        let mut controller = Controller::new(config.clone()).expect("controller");
        let out = run_on_physics(&mut controller, &config, &scenario);
        eprintln!(
            "{name:16} routes={routes} reached={} error={:.3} m t={:.1} s",
            out.reached, out.final_error, out.sim_time
        );
        assert!(out.reached, "{name} with routes {routes}: not reached");
        out.sim_time
    };
    for name in ["straight_1.5m", "left45_2.0m"] {
        let terminal = time_to_goal(false, name);
        let route = time_to_goal(true, name);
        assert!(
            route < 0.8 * terminal,
            "{name}: {route} s along a route against {terminal} s"
        );
    }
}

/// A box that runs on past its goal, which free pushing cannot bring it
/// back to, is given a new route from where it stopped, which loops round
/// to the goal (`rerouted` in the step). At `route_speed` 0.25 the box of
/// `left30_1.5m` passes 6 cm beside its goal on the nominal physics plant
/// and, before the new route existed, stayed there while the robot turned
/// on the spot (docs/decisions/routes.md).
#[test]
fn a_box_that_ran_past_its_goal_is_brought_back_along_a_new_route() {
    let mut config = config();
    // At one speed throughout, the turn's, and undamped, the box swings
    // wide enough to pass beside its goal.
    config.mpc.route_speed = 0.25;
    config.mpc.route_cruise_speed = Some(0.25);
    config.mpc.contact_angle_weight = 0.0;
    let model = config.model();
    let scenario = Scenario::reference(&model)
        .into_iter()
        .find(|s| s.name == "left30_1.5m")
        .expect("a reference scenario");
    let mut plant = physics_plant(&config, &scenario);
    let mut controller = Controller::new(config.clone()).expect("controller");
    let limits = RunLimits {
        tolerance: 0.03,
        time_limit: 60.0,
        ..RunLimits::default()
    };
    let out = run(
        &mut controller,
        plant.as_mut(),
        &scenario,
        limits,
        |_, _| {},
    )
    .unwrap();
    let rerouted: Vec<f64> = out
        .steps
        .iter()
        .filter(|s| s.output.rerouted)
        .map(|s| s.time)
        .collect();
    eprintln!(
        "reached={} error={:.3} m t={:.1} s rerouted at {rerouted:?}",
        out.reached, out.final_error, out.sim_time
    );
    assert!(!rerouted.is_empty(), "the box arrived without a new route");
    assert!(rerouted.len() <= 2, "at most two new routes: {rerouted:?}");
    assert!(
        out.reached,
        "not brought back: {:.3} m from the goal",
        out.final_error
    );
}
