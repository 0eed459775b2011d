//! `bench` (the reference scenarios in closed loop on each row set, with
//! latency figures) and `demo` (one scenario with its progress).

use std::time::Instant;

use freepush_proto::latency::Latencies;

use super::report::write_trace;
use super::rows::select_scenarios;
use super::{
    draws, mode_name, ms, print_json, report_of, summaries, BenchReport, CliError, Row, Seeding,
    SUMMARY_BEARING_DEG,
};
use crate::config::MpcMode;
use crate::controller::{Controller, ControllerTuning};
use crate::sim::{run, RunLimits};
use crate::Config;

/// Where `bench` reports: a table or one JSON object on stdout, and
/// optionally every step to `trace` (one JSON object per
/// line).
pub struct BenchOutput<'a> {
    pub json: bool,
    pub trace: Option<&'a mut dyn std::io::Write>,
}

/// Whether `bench` starts cold steps from templates, and whether it seeds
/// them first ([`Controller::seed_templates`]).
#[derive(Debug, Clone, Copy)]
pub struct TemplateUse {
    pub on: bool,
    pub seeded: bool,
}

/// The controller `bench` runs: its configuration, its tuning (`--tuning`)
/// and its use of templates.
#[derive(Debug, Clone)]
pub struct BenchController {
    pub config: Config,
    pub tuning: ControllerTuning,
    pub templates: TemplateUse,
}

/// `bench`: the reference scenarios in closed loop on each row set, with
/// latency figures, in each of `modes` (none: the configuration's own).
pub fn bench(
    controller: BenchController,
    rows: &[Row],
    names: &[String],
    modes: &[MpcMode],
    limits: RunLimits,
    output: BenchOutput<'_>,
) -> Result<(), CliError> {
    let BenchController {
        config,
        tuning,
        templates,
    } = controller;
    let BenchOutput { json, mut trace } = output;
    let scenarios = select_scenarios(&config, names)?;
    let modes = if modes.is_empty() {
        vec![config.mpc.mode]
    } else {
        modes.to_vec()
    };
    let mut reports = Vec::new();
    let mut cold = Latencies::new();
    let (mut cold_rollout, mut cold_template) = (Latencies::new(), Latencies::new());
    let mut seeding = Vec::new();
    let draws = rows.iter().map(|r| r.draw + 1).max().unwrap_or(0);
    for (draw, &mode) in (0..draws).flat_map(|d| modes.iter().map(move |m| (d, m))) {
        let mut config = config.clone();
        config.mpc.mode = mode;
        // A setting the mode refuses is the caller's (--mode with --config).
        config
            .validate()
            .map_err(|e| CliError::Input(format!("--mode {}: {e}", mode_name(mode))))?;
        let mut controller = Controller::with_tuning(config.clone(), tuning)
            .map_err(|e| CliError::Runtime(e.to_string()))?;
        controller.use_templates(templates.on);
        if templates.seeded {
            let started = Instant::now();
            let kept = controller
                .seed_templates()
                .map_err(|e| CliError::Runtime(e.to_string()))?;
            let took_ms = ms(started.elapsed());
            seeding.push(Seeding { kept, took_ms });
            if !json {
                eprintln!("seeded {kept} templates in {took_ms:.0} ms");
            }
        }
        for row in rows.iter().filter(|r| r.draw == draw) {
            for &(index, ref scenario) in &scenarios {
                if !json {
                    eprintln!(
                        "running {} on the {} plant ({}), {} pushing …",
                        scenario.name,
                        row.plant.as_str(),
                        row.rows(),
                        mode_name(mode)
                    );
                }
                let mut plant = row.plant(&config, scenario, index)?;
                let out = run(&mut controller, plant.as_mut(), scenario, limits, |_, _| {})
                    .map_err(|e| CliError::Runtime(e.to_string()))?;
                if let Some(trace) = trace.as_deref_mut() {
                    write_trace(trace, &out, row, mode)?;
                }
                let report = report_of(
                    &out,
                    row,
                    mode,
                    scenario,
                    &config,
                    row.plant_mu(&config, index),
                );
                cold.record_ms(report.cold_solve_ms);
                if report.cold_templated {
                    cold_template.record_ms(report.cold_solve_ms);
                } else {
                    cold_rollout.record_ms(report.cold_solve_ms);
                }
                reports.push(report);
            }
        }
    }
    let median = |l: &Latencies| (l.count() > 0).then(|| l.quantile_ms(0.5));
    let row_summaries = summaries(&reports);
    let over_draws = draws::over_draws(&reports, &row_summaries);
    let report = BenchReport {
        cold_solve_ms: cold.quantile_ms(0.5),
        cold_rollout_ms: median(&cold_rollout),
        cold_template_ms: median(&cold_template),
        seeded_templates: seeding,
        scenarios: reports,
        horizon: config.mpc.horizon,
        hessian: config.mpc.hessian,
        linear_solver: config.mpc.linear_solver,
        seed: rows.first().map_or(0, |r| r.seed),
        draws,
        summaries: row_summaries,
        over_draws,
    };
    if json {
        return print_json(&report);
    }
    println!(
        "horizon {}, hessian {:?}, linear solver {:?}; warm-started solve times in ms",
        report.horizon, report.hessian, report.linear_solver
    );
    println!(
        "{:28} {:>7} {:>9} {:>6} {:>7} {:>8} {:>7} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>5} {:>5} {:>7} {:>7} {:>7} {:>7} {:>6} {:>6}",
        "scenario",
        "plant",
        "rows",
        "mode",
        "reached",
        "error_m",
        "time_s",
        "ratio",
        "steps",
        "p50",
        "p99",
        "max",
        "it_p50",
        "it_mx",
        "miss",
        "srv_max",
        "lat_rms",
        "lat_max",
        "travel",
        "mu",
        "mu_est"
    );
    for r in &report.scenarios {
        let metres = |m: Option<f64>| m.map_or("-".to_string(), |m| format!("{m:.3}"));
        println!(
            "{:28} {:>7} {:>9} {:>6} {:>7} {:>8.3} {:>7.1} {:>6.2} {:>6} {:>6.2} {:>6.2} {:>6.2} {:>6} {:>5} {:>5} {:>7.1} {:>7} {:>7} {:>7.3} {:>6.3} {:>6}",
            r.name,
            r.plant,
            r.rows,
            r.mode,
            r.reached,
            r.final_error_m,
            r.sim_time_s,
            r.time_ratio,
            r.solves,
            r.solve_ms.p50,
            r.solve_ms.p99,
            r.solve_ms.max,
            r.iterations.p50,
            r.iterations.max,
            r.deadline_misses,
            r.max_server_time_ms,
            metres(r.lateral_rmse_m),
            metres(r.lateral_max_m),
            r.box_travel_m,
            r.plant_mu,
            metres(r.friction_mu_estimate)
        );
    }
    let part =
        |m: Option<f64>, n: u64| m.map_or("none".to_string(), |m| format!("{m:.2} ms ({n})"));
    println!(
        "cold first step (median over scenarios): {:.2} ms; from a rollout {}, from a template {}",
        report.cold_solve_ms,
        part(report.cold_rollout_ms, cold_rollout.count()),
        part(report.cold_template_ms, cold_template.count()),
    );
    if !report.summaries.is_empty() {
        println!("pose goals within {SUMMARY_BEARING_DEG}° of the box's heading:");
    }
    for s in &report.summaries {
        let ratio = |r: Option<f64>| r.map_or("-".to_string(), |r| format!("{r:.2}"));
        let seed = s.seed.map_or(String::new(), |d| format!(" seed {d}"));
        println!(
            "  {} {} {}{}: {}/{} reached, time ratio median {} max {}, new routes {}, longest step {:.1} ms",
            s.plant,
            s.rows,
            s.mode,
            seed,
            s.reached,
            s.scenarios,
            ratio(s.median_time_ratio),
            ratio(s.max_time_ratio),
            s.reroutes,
            s.max_server_time_ms
        );
    }
    if report.draws > 1 {
        draws::print_table(&report.over_draws);
    }
    Ok(())
}

/// `demo`: one closed-loop scenario on `row`'s plant, with progress and
/// the outcome.
pub fn demo(config: Config, row: &Row, scenario: &str) -> Result<bool, CliError> {
    let (_, scenario) = select_scenarios(&config, &[scenario.to_string()])?.remove(0);
    let mut plant = row.plant(&config, &scenario, 0)?;
    let mut controller =
        Controller::new(config.clone()).map_err(|e| CliError::Runtime(e.to_string()))?;
    println!(
        "demo `{}` on the {} plant ({}): push the {:.3} x {:.3} m box to ({:.2}, {:.2}); MPC N = {}, dt = {} s",
        scenario.name,
        row.plant.as_str(),
        row.rows(),
        config.object.depth,
        config.object.width,
        scenario.goal[0],
        scenario.goal[1],
        config.mpc.horizon,
        config.mpc.dt
    );
    let limits = RunLimits::default();
    let steps_per_report = (1.0 / config.mpc.dt).round().max(1.0) as usize;
    let out = run(&mut controller, plant.as_mut(), &scenario, limits, |r, error| {
        let k = (r.time / config.mpc.dt).round() as usize;
        if k.is_multiple_of(steps_per_report) {
            println!(
                "t = {:5.1} s  object ({:6.3}, {:6.3})  to goal {:.3} m  v {:.3} m/s  ω {:+.3} rad/s  f_n {:5.2} N  {} in {:.1} ms{}{}",
                r.time,
                r.object[0],
                r.object[1],
                error,
                r.output.command.v,
                r.output.command.omega,
                r.push_force(),
                r.output.status,
                ms(r.output.solve_time),
                if r.output.stalled { "  stalled" } else { "" },
                r.lateral_error
                    .map(|e| format!("  lateral {e:.3} m"))
                    .unwrap_or_default()
            );
        }
    })
    .map_err(|e| CliError::Runtime(e.to_string()))?;
    let report = report_of(
        &out,
        row,
        config.mpc.mode,
        &scenario,
        &config,
        row.plant_mu(&config, 0),
    );
    println!(
        "{}: final error {:.3} m after {:.1} s simulated (time ratio {:.2}); {} steps, warm solve p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms; {} deadline misses",
        if out.reached { "REACHED" } else { "NOT REACHED" },
        out.final_error,
        out.sim_time,
        report.time_ratio,
        report.solves,
        report.solve_ms.p50,
        report.solve_ms.p99,
        report.solve_ms.max,
        report.deadline_misses
    );
    if let (Some(rmse), Some(max)) = (report.lateral_rmse_m, report.lateral_max_m) {
        println!("lateral error to the path: RMSE {rmse:.3} m, max {max:.3} m");
    }
    println!(
        "actuation delay planned for: {} period(s) (mpc.delay_periods, estimated online unless mpc.estimate_delay is false)",
        report.delay_periods
    );
    Ok(out.reached)
}
