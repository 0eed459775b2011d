use freepush_model::*;
fn main() {
    let m = Model::new(RobotParams::default(), ObjectParams::default());
    let x = [0.1, 0.2, 0.3, 0.2, 0.1, 0.1, 0.05, 0.02, 0.01];
    let u = [0.1, 0.2];
    let l = [1.0; 9];
    let n = 3000;
    let t = std::time::Instant::now();
    let mut acc = 0.0;
    for _ in 0..n {
        acc += m.step_hessian(&x, &u, 0.1, 1, &l)[0][0];
    }
    println!("fast hess {:?}/call", t.elapsed() / n);
    let t = std::time::Instant::now();
    for _ in 0..n {
        acc += m.step_hessian_reference(&x, &u, 0.1, 1, &l)[0][0];
    }
    println!("ref hess {:?}/call", t.elapsed() / n);
    let t = std::time::Instant::now();
    for _ in 0..n {
        acc += m.step_jacobian(&x, &u, 0.1, 1).jac[0][2];
    }
    println!("jac {:?}/call {acc}", t.elapsed() / n);
}
