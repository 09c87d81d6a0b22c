//! The "mean of the training commands" baseline: the same plan whatever the
//! scene, the per-step average of the demonstrations' commands. On tasks
//! whose scenes vary little (Adroit's door) it already succeeds open loop,
//! so a learned planner's result there means something only if it beats it.

use crate::monitor::PlanSource;
use crate::plan::Plan;
use crate::recording::Episode;

/// The per-step mean command of a set of episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct MeanCommands {
    d_q: usize,
    /// `steps x d_q`: step t averages every episode at least t + 1 steps long.
    mean: Vec<f32>,
}

impl MeanCommands {
    /// The mean over `episodes` (all with the same joints); `None` when
    /// there are none, or their joint counts differ.
    pub fn new(episodes: &[&Episode]) -> Option<Self> {
        let d_q = episodes.first()?.d_q();
        if d_q == 0 || episodes.iter().any(|e| e.d_q() != d_q) {
            return None;
        }
        let steps = episodes.iter().map(|e| e.len()).max()?;
        let mut sum = vec![0.0f64; steps * d_q];
        let mut count = vec![0usize; steps];
        for ep in episodes {
            for t in 0..ep.len() {
                for (s, &a) in sum[t * d_q..(t + 1) * d_q].iter_mut().zip(ep.a.row(t)) {
                    *s += a;
                }
                count[t] += 1;
            }
        }
        let mean = sum
            .chunks(d_q)
            .zip(&count)
            .flat_map(|(row, &n)| row.iter().map(move |&s| (s / n.max(1) as f64) as f32))
            .collect();
        Some(Self { d_q, mean })
    }

    /// Steps the mean covers.
    pub fn steps(&self) -> usize {
        self.mean.len() / self.d_q
    }
}

impl PlanSource for MeanCommands {
    fn d_q(&self) -> usize {
        self.d_q
    }
    /// No visual feature: the plan does not depend on the scene.
    fn observe_feature(&self, _points_px: &[[f32; 2]]) -> Option<Vec<f32>> {
        Some(Vec::new())
    }
    /// The mean commands from step 0, the last one held past their end.
    fn plan_from(&self, _q: &[f64], _feature: &[f32], _goal: &[f64], horizon: usize) -> Plan {
        let last = self.steps().saturating_sub(1);
        let actions = (0..horizon)
            .flat_map(|t| {
                let t = t.min(last);
                self.mean[t * self.d_q..(t + 1) * self.d_q].iter().copied()
            })
            .collect();
        Plan {
            horizon,
            d_q: self.d_q,
            d_feat: 0,
            actions,
            features: Vec::new(),
        }
    }
    fn predicted_points(&self, _feature: &[f32]) -> Option<Vec<[f32; 2]>> {
        None
    }
}
