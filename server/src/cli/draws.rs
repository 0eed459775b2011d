//! `bench --draws N`: the figures of each row over several draws of the
//! realistic rows (seeds `seed`, `seed + 100`, …), as the median and the
//! worst over draws, so that a default is chosen on what holds across
//! boxes and noise rather than on one seed's luck.

use serde::Serialize;

use super::{RowSummary, ScenarioReport};

/// The median and the worst of a figure over draws (the worst is the
/// largest: every figure here is better smaller).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Spread {
    pub median: f64,
    pub worst: f64,
}

impl Spread {
    /// Of `values`; `None` if there are none.
    pub fn of(values: &[f64]) -> Option<Self> {
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        let n = v.len();
        (n > 0).then(|| Spread {
            median: 0.5 * (v[(n - 1) / 2] + v[n / 2]),
            worst: v[n - 1],
        })
    }
}

/// One scenario of one plant, rows and mode over the draws.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ScenarioOverDraws {
    pub name: String,
    pub draws: usize,
    /// Draws on which it was reached.
    pub reached: usize,
    /// The seeds of the draws on which it was not.
    pub missed_seeds: Vec<u64>,
    /// Time ratio over the draws on which it was reached (null if none).
    pub time_ratio: Option<Spread>,
    pub final_error_m: Spread,
    pub reroutes: usize,
    /// Box travel over the distance it had to go, over all draws.
    pub travel_ratio: Spread,
    /// Draws on which the goal was given up after a miss.
    pub given_up: usize,
    /// Path scenarios: the lateral RMSE and maximum, m, over the draws.
    pub lateral_rmse_m: Option<Spread>,
    pub lateral_max_m: Option<Spread>,
}

/// One plant, rows and mode over the draws: each scenario, and the row
/// summary's figures (pose goals within the summary's bearing).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OverDraws {
    pub plant: String,
    pub rows: String,
    pub mode: String,
    pub draws: usize,
    /// Scenarios reached on every draw, of all.
    pub reached_every_draw: usize,
    pub scenarios: usize,
    /// The summary's median time ratio, over the draws.
    pub median_time_ratio: Option<Spread>,
    /// The summary's largest time ratio, over the draws.
    pub max_time_ratio: Option<Spread>,
    /// Fewest summary goals reached on a draw, of how many.
    pub summary_reached_min: usize,
    pub summary_scenarios: usize,
    pub per_scenario: Vec<ScenarioOverDraws>,
}

/// [`OverDraws`] of each plant, rows and mode of `reports` and their
/// per-draw `summaries`, in the order they first appear.
pub fn over_draws(reports: &[ScenarioReport], summaries: &[RowSummary]) -> Vec<OverDraws> {
    let mut groups: Vec<(&str, &str, &str)> = Vec::new();
    for r in reports {
        let g = (r.plant.as_str(), r.rows.as_str(), r.mode.as_str());
        if !groups.contains(&g) {
            groups.push(g);
        }
    }
    groups
        .into_iter()
        .map(|(plant, rows, mode)| {
            let of_group: Vec<&ScenarioReport> = reports
                .iter()
                .filter(|r| {
                    (r.plant.as_str(), r.rows.as_str(), r.mode.as_str()) == (plant, rows, mode)
                })
                .collect();
            let mut names: Vec<&str> = Vec::new();
            for r in &of_group {
                if !names.contains(&r.name.as_str()) {
                    names.push(&r.name);
                }
            }
            let per_scenario: Vec<ScenarioOverDraws> = names
                .iter()
                .map(|&name| {
                    let runs: Vec<&&ScenarioReport> =
                        of_group.iter().filter(|r| r.name == name).collect();
                    let ratios: Vec<f64> = runs
                        .iter()
                        .filter(|r| r.reached)
                        .map(|r| r.time_ratio)
                        .collect();
                    let errors: Vec<f64> = runs.iter().map(|r| r.final_error_m).collect();
                    let of = |f: fn(&ScenarioReport) -> Option<f64>| {
                        Spread::of(&runs.iter().filter_map(|r| f(r)).collect::<Vec<_>>())
                    };
                    ScenarioOverDraws {
                        name: name.to_string(),
                        draws: runs.len(),
                        reached: ratios.len(),
                        missed_seeds: runs
                            .iter()
                            .filter(|r| !r.reached)
                            .map(|r| r.seed.unwrap_or(0))
                            .collect(),
                        time_ratio: Spread::of(&ratios),
                        final_error_m: Spread::of(&errors).expect("at least one run"),
                        reroutes: runs.iter().map(|r| r.reroutes).sum(),
                        travel_ratio: of(|r| Some(r.travel_ratio)).expect("at least one run"),
                        given_up: runs.iter().filter(|r| r.miss.is_some()).count(),
                        lateral_rmse_m: of(|r| r.lateral_rmse_m),
                        lateral_max_m: of(|r| r.lateral_max_m),
                    }
                })
                .collect();
            let rows_summaries: Vec<&RowSummary> = summaries
                .iter()
                .filter(|s| {
                    (s.plant.as_str(), s.rows.as_str(), s.mode.as_str()) == (plant, rows, mode)
                })
                .collect();
            let medians: Vec<f64> = rows_summaries
                .iter()
                .filter_map(|s| s.median_time_ratio)
                .collect();
            let maxima: Vec<f64> = rows_summaries
                .iter()
                .filter_map(|s| s.max_time_ratio)
                .collect();
            OverDraws {
                plant: plant.to_string(),
                rows: rows.to_string(),
                mode: mode.to_string(),
                draws: per_scenario.iter().map(|s| s.draws).max().unwrap_or(0),
                reached_every_draw: per_scenario.iter().filter(|s| s.reached == s.draws).count(),
                scenarios: per_scenario.len(),
                median_time_ratio: Spread::of(&medians),
                max_time_ratio: Spread::of(&maxima),
                summary_reached_min: rows_summaries.iter().map(|s| s.reached).min().unwrap_or(0),
                summary_scenarios: rows_summaries.first().map_or(0, |s| s.scenarios),
                per_scenario,
            }
        })
        .collect()
}

/// The over-draws table of `bench --draws` (without `--json`).
pub fn print_table(groups: &[OverDraws]) {
    let spread = |s: Option<Spread>| {
        s.map_or("-".to_string(), |s| {
            format!("{:.2} / {:.2}", s.median, s.worst)
        })
    };
    for g in groups {
        println!(
            "{} {} {} over {} draws: {}/{} scenarios reached on every draw; pose goals: at least {}/{} reached, median time ratio (median / worst over draws) {}, max {}",
            g.plant,
            g.rows,
            g.mode,
            g.draws,
            g.reached_every_draw,
            g.scenarios,
            g.summary_reached_min,
            g.summary_scenarios,
            spread(g.median_time_ratio),
            spread(g.max_time_ratio),
        );
        println!(
            "  {:28} {:>7} {:>15} {:>15} {:>8} {:>15} {:>8} {:>15} {:>15}  missed on seeds",
            "scenario",
            "reached",
            "ratio med/worst",
            "error med/worst",
            "reroutes",
            "travel med/wst",
            "given_up",
            "lat_rms med/wst",
            "lat_max med/wst"
        );
        let metres = |s: Option<Spread>| {
            s.map_or("-".to_string(), |s| {
                format!("{:.3} / {:.3}", s.median, s.worst)
            })
        };
        for s in &g.per_scenario {
            println!(
                "  {:28} {:>3}/{:<3} {:>15} {:>15} {:>8} {:>15} {:>8} {:>15} {:>15}  {:?}",
                s.name,
                s.reached,
                s.draws,
                spread(s.time_ratio),
                metres(Some(s.final_error_m)),
                s.reroutes,
                spread(Some(s.travel_ratio)),
                s.given_up,
                metres(s.lateral_rmse_m),
                metres(s.lateral_max_m),
                s.missed_seeds
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_median_of_an_even_count_is_between_the_middle_two_and_the_worst_the_largest() {
        assert_eq!(
            Spread::of(&[3.0, 1.0, 2.0, 10.0]),
            Some(Spread {
                median: 2.5,
                worst: 10.0
            })
        );
        assert_eq!(
            Spread::of(&[2.0]),
            Some(Spread {
                median: 2.0,
                worst: 2.0
            })
        );
        assert_eq!(Spread::of(&[]), None);
    }
}
