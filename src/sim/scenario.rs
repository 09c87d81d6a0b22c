//! The scenes closed-loop runs play out in: nominal, one perturbation of the
//! object or goal mid-episode, or a camera blackout. Evaluation, rollouts,
//! tuning and the reference bridge all set up their episodes from these.

use serde::{Deserialize, Serialize};

use super::tasks::TaskKind;
use super::{Perturbation, SimConfig};

/// What happens during an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Scenario {
    Nominal,
    /// The object (or, with `goal`, the goal) moves once at `step`.
    Perturb {
        step: usize,
        goal: bool,
    },
    /// The camera goes dark from `step` to the end.
    Blackout {
        step: usize,
    },
}

impl Scenario {
    pub fn name(&self) -> &'static str {
        match self {
            Scenario::Nominal => "nominal",
            Scenario::Perturb { goal: false, .. } => "perturb",
            Scenario::Perturb { goal: true, .. } => "perturb-goal",
            Scenario::Blackout { .. } => "blackout",
        }
    }

    /// Parses `nominal`, `perturb`, `perturb-goal` or `blackout`; `step` is
    /// where perturbations and blackouts start.
    pub fn parse(s: &str, step: usize) -> Option<Self> {
        match s {
            "nominal" => Some(Self::Nominal),
            "perturb" => Some(Self::Perturb { step, goal: false }),
            "perturb-goal" => Some(Self::Perturb { step, goal: true }),
            "blackout" => Some(Self::Blackout { step }),
            _ => None,
        }
    }

    /// The step the scenario's event happens at.
    pub fn event_step(&self) -> Option<usize> {
        match *self {
            Scenario::Nominal => None,
            Scenario::Perturb { step, .. } | Scenario::Blackout { step } => Some(step),
        }
    }

    /// The simulator configuration of `episodes` runs of `task` (no frames).
    pub fn sim_config(
        &self,
        task: TaskKind,
        episodes: usize,
        seed: u64,
        steps: usize,
    ) -> SimConfig {
        let mut cfg = SimConfig::new(task);
        cfg.episodes = episodes;
        cfg.seed = seed;
        cfg.steps = steps;
        cfg.render = false;
        cfg.perturbations = match *self {
            Scenario::Nominal => Vec::new(),
            Scenario::Perturb { step, goal: false } => vec![Perturbation::Object { step }],
            Scenario::Perturb { step, goal: true } => vec![Perturbation::Goal { step }],
            Scenario::Blackout { step } => vec![Perturbation::Blackout { step, until: None }],
        };
        cfg
    }
}
