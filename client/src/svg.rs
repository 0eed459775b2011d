//! The picture of a closed-loop push (`freepush demo --svg`): a top view
//! of the robot and object trajectories, with the box outline and robot
//! disc about once per simulated second, the goal and its tolerance, and
//! axes in metres; under it a plot of the commanded v and ω over time.
//! Plain SVG 1.1, written by hand (no dependency).

use std::fmt::Write;

use freepush_model::Model;

use crate::closed_loop::LoopOutcome;

const WIDTH: f64 = 820.0;
const MARGIN_L: f64 = 64.0;
const MARGIN_R: f64 = 24.0;
const TOP_H_MAX: f64 = 560.0;
const PLOT_H: f64 = 170.0;

/// A "nice" tick step for a span of `span` units, about `n` ticks.
fn tick_step(span: f64, n: f64) -> f64 {
    let raw = (span / n).max(1e-9);
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    let nice = if f < 1.5 {
        1.0
    } else if f < 3.5 {
        2.0
    } else if f < 7.5 {
        5.0
    } else {
        10.0
    };
    nice * mag
}

fn fmt_tick(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10()).ceil() as usize
    };
    let v = if v.abs() < step * 1e-6 { 0.0 } else { v };
    format!("{v:.decimals$}")
}

/// Corners of the box at object pose `p`.
fn box_corners(model: &Model, p: [f64; 3]) -> [[f64; 2]; 4] {
    let (hx, hy) = (model.object.depth / 2.0, model.object.width / 2.0);
    let (s, c) = p[2].sin_cos();
    [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]
        .map(|[x, y]| [p[0] + c * x - s * y, p[1] + s * x + c * y])
}

/// The SVG document for `outcome` (pushed with `model`), `tolerance` the
/// goal radius drawn, `title` its caption.
pub fn render(outcome: &LoopOutcome, model: &Model, tolerance: f64, title: &str) -> String {
    let goal = [outcome.goal.x, outcome.goal.y];
    // Every state visited, including the final one.
    let mut states: Vec<_> = outcome.steps.iter().map(|s| (s.time, s.truth)).collect();
    states.push((outcome.sim_time, outcome.final_truth));
    let r = model.robot.radius;

    // Bounds of everything drawn.
    let (mut x0, mut x1, mut y0, mut y1) = (goal[0], goal[0], goal[1], goal[1]);
    let mut grow = |x: f64, y: f64, pad: f64| {
        x0 = x0.min(x - pad);
        x1 = x1.max(x + pad);
        y0 = y0.min(y - pad);
        y1 = y1.max(y + pad);
    };
    for p in outcome.path.iter().flatten() {
        grow(p[0], p[1], 0.0);
    }
    for (_, o) in &states {
        grow(o.robot[0], o.robot[1], r);
        for c in box_corners(model, o.object) {
            grow(c[0], c[1], 0.0);
        }
    }
    grow(goal[0], goal[1], tolerance.max(0.05));
    let pad = 0.15;
    let (x0, x1, y0, y1) = (x0 - pad, x1 + pad, y0 - pad, y1 + pad);
    let plot_w = WIDTH - MARGIN_L - MARGIN_R;
    let scale = (plot_w / (x1 - x0)).min(TOP_H_MAX / (y1 - y0));
    let top_h = (y1 - y0) * scale;
    let top_y = 40.0;
    let px = |x: f64| MARGIN_L + (x - x0) * scale;
    let py = |y: f64| top_y + (y1 - y) * scale;

    let plot_y = top_y + top_h + 80.0;
    let height = plot_y + PLOT_H + 50.0;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH:.0}" height="{height:.0}" viewBox="0 0 {WIDTH:.0} {height:.0}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{MARGIN_L}" y="22" font-size="15" font-weight="bold">{}</text>"#,
        escape(title)
    );

    // Grid and axes of the top view.
    let step = tick_step((x1 - x0).max(y1 - y0), 8.0);
    let _ = writeln!(s, r##"<g stroke="#e4e4e4" stroke-width="1">"##);
    let mut gx = (x0 / step).ceil() * step;
    while gx <= x1 {
        let _ = writeln!(
            s,
            r#"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}"/>"#,
            px(gx),
            py(y0),
            px(gx),
            py(y1)
        );
        gx += step;
    }
    let mut gy = (y0 / step).ceil() * step;
    while gy <= y1 {
        let _ = writeln!(
            s,
            r#"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}"/>"#,
            px(x0),
            py(gy),
            px(x1),
            py(gy)
        );
        gy += step;
    }
    let _ = writeln!(s, "</g>");
    let _ = writeln!(
        s,
        r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="none" stroke="#888"/>"##,
        px(x0),
        py(y1),
        (x1 - x0) * scale,
        top_h
    );
    let _ = writeln!(s, r##"<g fill="#444" font-size="11">"##);
    let mut gx = (x0 / step).ceil() * step;
    while gx <= x1 {
        let _ = writeln!(
            s,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
            px(gx),
            py(y0) + 15.0,
            fmt_tick(gx, step)
        );
        gx += step;
    }
    let mut gy = (y0 / step).ceil() * step;
    while gy <= y1 {
        let _ = writeln!(
            s,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"#,
            px(x0) - 6.0,
            py(gy) + 4.0,
            fmt_tick(gy, step)
        );
        gy += step;
    }
    let _ = writeln!(s, "</g>");
    let _ = writeln!(
        s,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">x [m]</text>"#,
        MARGIN_L + (x1 - x0) * scale / 2.0,
        py(y0) + 32.0
    );
    let _ = writeln!(
        s,
        r#"<text x="16" y="{:.1}" text-anchor="middle" transform="rotate(-90 16 {:.1})">y [m]</text>"#,
        top_y + top_h / 2.0,
        top_y + top_h / 2.0
    );

    // Box outlines and robot discs about once per second, and the final pose.
    let dt = if outcome.steps.len() >= 2 {
        outcome.steps[1].time - outcome.steps[0].time
    } else {
        0.1
    };
    let every = ((1.0 / dt).round() as usize).max(1);
    let last = states.len() - 1;
    for (k, (_, o)) in states.iter().enumerate() {
        if k % every != 0 && k != last {
            continue;
        }
        let final_pose = k == last;
        let corners = box_corners(model, o.object);
        let x = &o.robot;
        let pts: Vec<String> = corners
            .iter()
            .map(|c| format!("{:.1},{:.1}", px(c[0]), py(c[1])))
            .collect();
        let (fill, opacity) = if final_pose {
            ("#e07b00", 0.35)
        } else {
            ("#e07b00", 0.06)
        };
        let _ = writeln!(
            s,
            r##"<polygon points="{}" fill="{fill}" fill-opacity="{opacity}" stroke="#e07b00" stroke-width="{}"/>"##,
            pts.join(" "),
            if final_pose { 2.0 } else { 1.0 }
        );
        let (cx, cy) = (px(x[0]), py(x[1]));
        let _ = writeln!(
            s,
            r##"<circle cx="{cx:.1}" cy="{cy:.1}" r="{:.1}" fill="#1f5fbf" fill-opacity="{}" stroke="#1f5fbf" stroke-opacity="{}"/>"##,
            r * scale,
            if final_pose { 0.2 } else { 0.0 },
            if final_pose { 0.8 } else { 0.3 }
        );
        let hx = px(x[0] + r * x[2].cos());
        let hy = py(x[1] + r * x[2].sin());
        let _ = writeln!(
            s,
            r##"<line x1="{cx:.1}" y1="{cy:.1}" x2="{hx:.1}" y2="{hy:.1}" stroke="#1f5fbf" stroke-opacity="0.6"/>"##
        );
    }

    // The reference path, under the trajectories.
    if let Some(path) = &outcome.path {
        let points: Vec<String> = path
            .iter()
            .map(|p| format!("{:.1},{:.1}", px(p[0]), py(p[1])))
            .collect();
        let _ = writeln!(
            s,
            r##"<polyline points="{}" fill="none" stroke="#2a9d4a" stroke-width="2" stroke-dasharray="6 4"/>"##,
            points.join(" ")
        );
    }
    // Trajectories.
    let robot_path: Vec<String> = states
        .iter()
        .map(|(_, o)| format!("{:.1},{:.1}", px(o.robot[0]), py(o.robot[1])))
        .collect();
    let object_path: Vec<String> = states
        .iter()
        .map(|(_, o)| format!("{:.1},{:.1}", px(o.object[0]), py(o.object[1])))
        .collect();
    let _ = writeln!(
        s,
        r##"<polyline points="{}" fill="none" stroke="#1f5fbf" stroke-width="2"/>"##,
        robot_path.join(" ")
    );
    let _ = writeln!(
        s,
        r##"<polyline points="{}" fill="none" stroke="#e07b00" stroke-width="2"/>"##,
        object_path.join(" ")
    );
    // Goal and its tolerance.
    let _ = writeln!(
        s,
        r##"<circle cx="{:.1}" cy="{:.1}" r="{:.1}" fill="#2a9d4a" fill-opacity="0.15" stroke="#2a9d4a"/>"##,
        px(goal[0]),
        py(goal[1]),
        (tolerance * scale).max(3.0)
    );
    let (gxp, gyp) = (px(goal[0]), py(goal[1]));
    let _ = writeln!(
        s,
        r##"<path d="M{:.1},{:.1}L{:.1},{:.1}M{:.1},{:.1}L{:.1},{:.1}" stroke="#2a9d4a" stroke-width="2"/>"##,
        gxp - 7.0,
        gyp - 7.0,
        gxp + 7.0,
        gyp + 7.0,
        gxp - 7.0,
        gyp + 7.0,
        gxp + 7.0,
        gyp - 7.0
    );
    let _ = writeln!(
        s,
        r##"<text x="{:.1}" y="{:.1}" fill="#2a9d4a">goal</text>"##,
        gxp + 9.0,
        gyp - 9.0
    );

    // Legend.
    let ly = top_y + 12.0;
    let lx = px(x0) + 10.0;
    let _ = writeln!(
        s,
        r##"<g font-size="11"><line x1="{lx:.1}" y1="{ly:.1}" x2="{:.1}" y2="{ly:.1}" stroke="#1f5fbf" stroke-width="2"/><text x="{:.1}" y="{:.1}">robot</text><line x1="{lx:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#e07b00" stroke-width="2"/><text x="{:.1}" y="{:.1}">object (outline every {:.0} s)</text></g>"##,
        lx + 24.0,
        lx + 30.0,
        ly + 4.0,
        ly + 16.0,
        lx + 24.0,
        ly + 16.0,
        lx + 30.0,
        ly + 20.0,
        every as f64 * dt
    );
    if outcome.path.is_some() {
        let _ = writeln!(
            s,
            r##"<g font-size="11"><line x1="{lx:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#2a9d4a" stroke-width="2" stroke-dasharray="6 4"/><text x="{:.1}" y="{:.1}">reference path</text></g>"##,
            ly + 28.0,
            lx + 24.0,
            ly + 28.0,
            lx + 30.0,
            ly + 32.0
        );
    }

    // v and ω over time.
    let t_end = outcome.sim_time.max(dt);
    let (mut lo, mut hi) = (0.0f64, 0.0f64);
    for st in &outcome.steps {
        lo = lo.min(st.reply.v).min(st.reply.omega);
        hi = hi.max(st.reply.v).max(st.reply.omega);
    }
    if hi - lo < 0.1 {
        hi = lo + 0.1;
    }
    let span = hi - lo;
    let (lo, hi) = (lo - 0.05 * span, hi + 0.05 * span);
    let tx = |t: f64| MARGIN_L + t / t_end * plot_w;
    let vy = |v: f64| plot_y + (hi - v) / (hi - lo) * PLOT_H;
    let _ = writeln!(
        s,
        r#"<text x="{MARGIN_L}" y="{:.1}" font-weight="bold">commands</text>"#,
        plot_y - 26.0
    );
    let vstep = tick_step(hi - lo, 4.0);
    let mut g = (lo / vstep).ceil() * vstep;
    while g <= hi {
        let _ = writeln!(
            s,
            r##"<line x1="{MARGIN_L}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{}"/><text x="{:.1}" y="{:.1}" text-anchor="end" font-size="11" fill="#444">{}</text>"##,
            vy(g),
            MARGIN_L + plot_w,
            vy(g),
            if g.abs() < vstep * 1e-6 {
                "#aaa"
            } else {
                "#e4e4e4"
            },
            MARGIN_L - 6.0,
            vy(g) + 4.0,
            fmt_tick(g, vstep)
        );
        g += vstep;
    }
    let tstep = tick_step(t_end, 8.0);
    let mut t = 0.0;
    while t <= t_end + 1e-9 {
        let _ = writeln!(
            s,
            r##"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="11" fill="#444">{}</text>"##,
            tx(t),
            plot_y + PLOT_H + 15.0,
            fmt_tick(t, tstep)
        );
        t += tstep;
    }
    let _ = writeln!(
        s,
        r##"<rect x="{MARGIN_L}" y="{plot_y:.1}" width="{plot_w:.1}" height="{PLOT_H}" fill="none" stroke="#888"/>"##
    );
    let _ = writeln!(
        s,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">t [s]</text>"#,
        MARGIN_L + plot_w / 2.0,
        plot_y + PLOT_H + 32.0
    );
    let v_path: Vec<String> = outcome
        .steps
        .iter()
        .map(|st| format!("{:.1},{:.1}", tx(st.time), vy(st.reply.v)))
        .collect();
    let w_path: Vec<String> = outcome
        .steps
        .iter()
        .map(|st| format!("{:.1},{:.1}", tx(st.time), vy(st.reply.omega)))
        .collect();
    let _ = writeln!(
        s,
        r##"<polyline points="{}" fill="none" stroke="#1f5fbf" stroke-width="1.5"/>"##,
        v_path.join(" ")
    );
    let _ = writeln!(
        s,
        r##"<polyline points="{}" fill="none" stroke="#c0392b" stroke-width="1.5"/>"##,
        w_path.join(" ")
    );
    // Legend above the plot, right of its title.
    let lx = MARGIN_L + 90.0;
    let ly = plot_y - 30.0;
    let _ = writeln!(
        s,
        r##"<g font-size="11"><line x1="{lx:.1}" y1="{ly:.1}" x2="{:.1}" y2="{ly:.1}" stroke="#1f5fbf" stroke-width="2"/><text x="{:.1}" y="{:.1}">v [m/s]</text><line x1="{:.1}" y1="{ly:.1}" x2="{:.1}" y2="{ly:.1}" stroke="#c0392b" stroke-width="2"/><text x="{:.1}" y="{:.1}">ω [rad/s]</text></g>"##,
        lx + 24.0,
        lx + 30.0,
        ly + 4.0,
        lx + 110.0,
        lx + 134.0,
        lx + 140.0,
        ly + 4.0
    );
    let _ = writeln!(s, "</svg>");
    s
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::closed_loop::StepRecord;
    use freepush_model::{ObjectParams, RobotParams, NX};
    use freepush_plant::model::ModelPlant;
    use freepush_plant::Plant;
    use freepush_proto::v1 as pb;

    #[test]
    fn renders_a_well_formed_picture() {
        let model = Model::new(RobotParams::default(), ObjectParams::default());
        let mut plant = ModelPlant::new(model, [0.0; NX], 0.1);
        let mut steps = Vec::new();
        for k in 0..25 {
            let reply = pb::ControlReply {
                seq: k,
                v: 0.2,
                omega: 0.1,
                ..Default::default()
            };
            steps.push(StepRecord {
                time: plant.time(),
                truth: plant.observe(),
                goal_distance: 1.0,
                reply,
                round_trip_ms: 1.0,
                lateral_error: None,
            });
            plant.step(0.2, 0.1);
        }
        let outcome = LoopOutcome {
            reached: false,
            final_error: 1.0,
            sim_time: plant.time(),
            final_truth: plant.observe(),
            goal: pb::Goal {
                x: 1.5,
                y: 0.5,
                theta: 0.0,
            },
            path: None,
            steps,
            reconnects: 0,
            wall_time: 0.1,
            given_up: None,
        };
        let svg = render(&outcome, &model, 0.05, "test <push>");
        assert!(svg.starts_with("<svg"));
        assert!(svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains("&lt;push&gt;"));
        // 3 outlines (t = 0, 1, 2 s) and the final one.
        assert_eq!(svg.matches("<polygon").count(), 4);
        assert!(svg.contains("x [m]") && svg.contains("goal") && svg.contains("v [m/s]"));
        assert!(!svg.contains("NaN"));
        assert!(
            !svg.contains("stroke-dasharray"),
            "no reference path without one"
        );
        let with_path = LoopOutcome {
            path: Some(vec![[0.46, 0.0], [1.0, 0.2], [1.5, 0.5]]),
            ..outcome
        };
        let svg = render(&with_path, &model, 0.05, "path");
        assert_eq!(
            svg.matches("stroke-dasharray").count(),
            2,
            "the path and its legend"
        );
        assert!(svg.contains("reference path"));
    }

    #[test]
    fn nice_ticks() {
        assert_eq!(tick_step(2.0, 8.0), 0.2);
        assert_eq!(tick_step(4.0, 8.0), 0.5);
        assert_eq!(fmt_tick(0.5, 0.5), "0.5");
        assert_eq!(fmt_tick(-0.0, 0.2), "0.0");
    }
}
