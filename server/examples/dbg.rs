use freepush_server::sim::{run, Plant, RunLimits, Scenario};
use freepush_server::{Config, Controller, HessianStrategy};
fn main() {
    let name = std::env::args().nth(1).unwrap();
    let mut config = Config::default();
    if std::env::args().nth(2).as_deref() == Some("exact") {
        config.mpc.hessian = HessianStrategy::Exact;
    }
    if let Some(n) = std::env::args().nth(3) {
        config.mpc.horizon = n.parse().unwrap();
    }
    let model = config.model();
    let plant = Plant::new(model);
    let mut c = Controller::new(config).unwrap();
    let sc = Scenario::reference(&model)
        .into_iter()
        .find(|s| s.name == name)
        .unwrap();
    println!("goal {:?}", sc.goal);
    let out = run(&mut c, &plant, &sc, RunLimits::default(), |r, e| {
        let k = (r.time * 10.0).round() as usize;
        if k % 5 == 0 || k < 5 {
        println!("t={:5.1} obj=({:.3},{:.3},{:.2}) err={:.3} v={:.3} w={:.3} phi={:.2} d={:.3} {:?} {:?} it={} solves={} {:.1}ms fn={:.2}",
            r.time, r.object[0], r.object[1], r.object[2], e, r.command.v, r.command.omega, r.state[5], r.state[6], r.status, r.source, r.iterations, r.solves, r.solve_time.as_secs_f64()*1e3, r.push_force);
        }
    }).unwrap();
    println!(
        "reached {} err {:.3} t {:.1}",
        out.reached, out.final_error, out.sim_time
    );
}
