//! The bench's scenarios and row sets: which scenarios run, and the
//! plant (nominal or a realistic draw) each meets.

use freepush_plant::{Plant, PlantKind, PlantSettings};

use super::CliError;
use crate::sim::Scenario;
use crate::Config;

/// The scenarios `names` asks for (none: every reference, path and
/// sideways one), each with its number in the full list, which its
/// realistic rows draw their box by ([`Row::seed`]): a scenario run alone
/// meets the box and noise it meets in a run of them all.
pub(super) fn select_scenarios(
    config: &Config,
    names: &[String],
) -> Result<Vec<(usize, Scenario)>, CliError> {
    let model = config.model();
    let mut all = Scenario::reference(&model);
    all.extend(Scenario::paths(&model));
    all.extend(Scenario::sideways(&model));
    if names.is_empty() {
        return Ok(all.into_iter().enumerate().collect());
    }
    // Goals between the reference distances only when named.
    all.extend(Scenario::between(&model));
    all.extend(Scenario::tight_paths(&model));
    names
        .iter()
        .map(|n| {
            all.iter()
                .position(|s| &s.name == n)
                .map(|i| (i, all[i].clone()))
                .ok_or_else(|| {
                    let known: Vec<_> = all.iter().map(|s| s.name.as_str()).collect();
                    CliError::Input(format!(
                        "scenario: unknown `{n}`, expected one of {}",
                        known.join(", ")
                    ))
                })
        })
        .collect()
}

/// One row set of the bench: a plant, with nominal or realistic sensing
/// and parameters.
#[derive(Debug, Clone)]
pub struct Row {
    pub plant: PlantKind,
    pub realistic: bool,
    /// The first seed of the realistic rows' draws: scenario number `i`
    /// draws its box and noise with seed `seed + i` (0: the recorded
    /// benchmarks').
    pub seed: u64,
    /// The physics plant's robot-face friction instead of its default
    /// (`bench --plant-contact-mu`).
    pub contact_mu: Option<f64>,
    /// Which draw of `bench --draws` this row belongs to (0 for the first;
    /// each draw runs on a controller of its own, as a separate run would).
    pub draw: usize,
}

impl Row {
    pub(super) fn rows(&self) -> &'static str {
        if self.realistic {
            "realistic"
        } else {
            "nominal"
        }
    }

    /// The plant of scenario number `index`: the true box differs from the
    /// controller's by a draw of ±20 % mass and friction in realistic rows
    /// (seeded by the row's seed and the index, so every build and run sees
    /// the same boxes).
    pub(super) fn plant(
        &self,
        config: &Config,
        scenario: &Scenario,
        index: usize,
    ) -> Result<Box<dyn Plant>, CliError> {
        self.settings(index)
            .build(
                &config.robot,
                &config.object,
                &scenario.start,
                config.mpc.dt,
            )
            .map_err(|e| CliError::field(e, "plant"))
    }

    pub(super) fn settings(&self, index: usize) -> PlantSettings {
        let mut settings = if self.realistic {
            PlantSettings::realistic(self.plant, self.seed.wrapping_add(index as u64))
        } else {
            PlantSettings::nominal(self.plant)
        };
        if let Some(mu) = self.contact_mu {
            settings.physics.contact_mu = mu;
        }
        settings
    }

    /// The true box's floor friction in scenario number `index`.
    pub(super) fn plant_mu(&self, config: &Config, index: usize) -> f64 {
        self.settings(index).mismatch.apply(&config.object).mu
    }

    /// The physics plant's robot-face friction (the same in every
    /// scenario); `None` on the model plant, which has none.
    pub(super) fn plant_contact_mu(&self) -> Option<f64> {
        (self.plant == PlantKind::Physics).then(|| self.settings(0).physics.contact_mu)
    }
}

/// Seeds between the draws of `bench --draws`: draw `d` of the realistic
/// rows starts at `seed + DRAW_SPACING · d`, so no two draws share a box
/// (a draw's scenarios use the seeds after its first).
pub const DRAW_SPACING: u64 = 100;

/// Rows of `bench`: every plant asked for, each nominal and realistic,
/// the realistic ones drawn from `seed` on ([`Row::seed`]), `draws` times
/// ([`DRAW_SPACING`] apart; the nominal rows, which draw nothing, once).
pub fn rows(plants: &[PlantKind], realistic: Option<bool>, seed: u64, draws: usize) -> Vec<Row> {
    let mut out = Vec::new();
    for draw in 0..draws.max(1) {
        for &plant in plants {
            for r in [false, true] {
                if realistic.is_none_or(|want| want == r) && (r || draw == 0) {
                    out.push(Row {
                        plant,
                        realistic: r,
                        seed: seed.wrapping_add(DRAW_SPACING * draw as u64),
                        contact_mu: None,
                        draw,
                    });
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenarios_of(config: &Config, names: &[String]) -> Vec<Scenario> {
        let numbered = select_scenarios(config, names).unwrap();
        numbered.into_iter().map(|(_, s)| s).collect()
    }

    #[test]
    fn a_named_scenario_keeps_its_number_in_the_full_list() {
        let config = Config::default();
        let all = select_scenarios(&config, &[]).unwrap();
        assert!(all.iter().enumerate().all(|(i, (n, _))| i == *n));
        let named = ["quarter_circle", "straight_1.5m", "s_curve"].map(String::from);
        let numbers: Vec<_> = select_scenarios(&config, &named)
            .unwrap()
            .into_iter()
            .map(|(n, s)| (n, s.name))
            .collect();
        let expect = |name: &str| all.iter().find(|(_, s)| s.name == name).unwrap().0;
        assert_eq!(
            numbers,
            named.map(|n| (expect(&n), n)).to_vec(),
            "the box of a scenario run alone is the one of the full run"
        );
        // Goals between the reference distances come after the full list.
        let between = select_scenarios(&config, &["straight_1.75m".to_string()]).unwrap();
        assert!(between[0].0 >= all.len());
    }

    #[test]
    fn goals_between_the_reference_distances_run_only_when_named() {
        let config = Config::default();
        let all = scenarios_of(&config, &[]);
        assert_eq!(all.len(), 18);
        assert!(all
            .iter()
            .all(|s| !s.name.ends_with("_1.75m") && !s.name.ends_with("_2.25m")));
        let named = scenarios_of(
            &config,
            &["right45_2.25m".to_string(), "straight_1.75m".to_string()],
        );
        let model = config.model();
        assert!((named[0].distance(&model) - 2.25).abs() < 1e-9);
        assert!((named[1].distance(&model) - 1.75).abs() < 1e-9);
        // To the right: the goal lies at negative y from the box.
        let start = model.object_pose(&named[0].start);
        assert!(named[0].goal[1] < start[1] - 1.0, "{:?}", named[0].goal);
    }

    #[test]
    fn the_sideways_goals_come_last_and_sit_beside_the_box() {
        let config = Config::default();
        let all = scenarios_of(&config, &[]);
        let names: Vec<_> = all.iter().map(|s| s.name.as_str()).collect();
        // The reference scenarios keep their places (realistic rows draw
        // their box by the index).
        assert_eq!(names[0], "straight_1.5m");
        assert_eq!(names[4], "offset_d0.25_straight_1.0m");
        assert_eq!(
            &names[13..],
            [
                "s_curve",
                "quarter_circle",
                "sideways_0.6m_left",
                "sideways_0.6m_right",
                "behind_1.5m"
            ]
        );
        let start = config.model().object_pose(&all[15].start);
        for (scenario, side) in [(&all[15], 1.0), (&all[16], -1.0)] {
            let g = scenario.goal;
            assert!((g[0] - start[0]).abs() < 1e-12, "{g:?}");
            assert!((g[1] - start[1] - side * 0.6).abs() < 1e-12, "{g:?}");
        }
        let g = all[17].goal;
        assert!((g[0] - (start[0] - 1.5)).abs() < 1e-12 && (g[1] - start[1]).abs() < 1e-12);
    }

    #[test]
    fn rows_cover_each_plant_nominal_then_realistic() {
        let r = rows(&[PlantKind::Physics, PlantKind::Model], None, 0, 1);
        let names: Vec<_> = r.iter().map(|r| (r.plant.as_str(), r.rows())).collect();
        assert_eq!(
            names,
            [
                ("physics", "nominal"),
                ("physics", "realistic"),
                ("model", "nominal"),
                ("model", "realistic")
            ]
        );
        assert_eq!(rows(&[PlantKind::Model], Some(true), 0, 1).len(), 1);
    }

    #[test]
    fn draws_repeat_the_realistic_rows_100_seeds_apart_and_the_nominal_ones_not() {
        let r = rows(&[PlantKind::Physics, PlantKind::Model], None, 5, 3);
        let got: Vec<_> = r
            .iter()
            .map(|r| (r.draw, r.plant.as_str(), r.rows(), r.seed))
            .collect();
        assert_eq!(
            got,
            [
                (0, "physics", "nominal", 5),
                (0, "physics", "realistic", 5),
                (0, "model", "nominal", 5),
                (0, "model", "realistic", 5),
                (1, "physics", "realistic", 105),
                (1, "model", "realistic", 105),
                (2, "physics", "realistic", 205),
                (2, "model", "realistic", 205),
            ]
        );
    }

    #[test]
    fn realistic_rows_draw_each_scenario_from_the_seed_on() {
        let config = Config::default();
        let realistic = |seed| rows(&[PlantKind::Model], Some(true), seed, 1).remove(0);
        let (a, b) = (realistic(0), realistic(100));
        assert_eq!(a.settings(3).mismatch.seed, 3);
        assert_eq!(b.settings(3).mismatch.seed, 103);
        assert_eq!(b.settings(3).sensing.seed, 103);
        // Another seed, another box; the same seed, the same box.
        assert_ne!(a.plant_mu(&config, 3), b.plant_mu(&config, 3));
        assert_eq!(b.plant_mu(&config, 3), realistic(100).plant_mu(&config, 3));
        // Nominal rows draw nothing.
        let nominal = rows(&[PlantKind::Model], Some(false), 100, 1).remove(0);
        assert_eq!(nominal.plant_mu(&config, 3), config.object.mu);
    }

    #[test]
    fn a_plant_contact_mu_reaches_every_row_s_physics_plant() {
        let default = freepush_plant::PhysicsSettings::default().contact_mu;
        for mut row in rows(&[PlantKind::Physics], None, 0, 1) {
            assert_eq!(row.settings(2).physics.contact_mu, default);
            row.contact_mu = Some(0.3);
            assert_eq!(row.settings(2).physics.contact_mu, 0.3);
            assert_eq!(row.plant_contact_mu(), Some(0.3), "and the report says so");
            // The rest of the row's plant stays as it was.
            let (mut with, without) = (row.settings(2), {
                row.contact_mu = None;
                row.settings(2)
            });
            with.physics.contact_mu = without.physics.contact_mu;
            assert_eq!(with, without);
        }
        assert_eq!(
            rows(&[PlantKind::Model], None, 0, 1)[0].plant_contact_mu(),
            None
        );
    }
}
