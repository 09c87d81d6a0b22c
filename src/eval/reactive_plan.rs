//! The reactive baseline as a plan source, so that it runs through the same
//! streaming client as K-UBM (a bridge, or a robot): every `chunk` steps it
//! is asked for a plan, which is the network's next chunk of commands from
//! the last two observations (measured joints and flow feature). It predicts
//! no feature, so the monitor never fires for it; replanning is periodic.

use std::cell::RefCell;

use crate::monitor::{MonitorConfig, PlanSource};
use crate::plan::reactive::ReactivePolicy;
use crate::plan::{Plan, Planner};

/// The last two observations seen.
#[derive(Debug, Default, Clone)]
struct History {
    previous: Option<(Vec<f64>, Vec<f32>)>,
    current: Option<(Vec<f64>, Vec<f32>)>,
}

/// A reactive policy with the flow encoder that gives its features.
pub struct ReactivePlans<'a> {
    policy: &'a ReactivePolicy,
    flow: &'a Planner,
    history: RefCell<History>,
}

impl<'a> ReactivePlans<'a> {
    /// `None` when the flow model's feature or joint count differs from the
    /// policy's.
    pub fn new(policy: &'a ReactivePolicy, flow: &'a Planner) -> Option<Self> {
        if flow.d_feat != policy.meta.d_feat || flow.d_q != policy.meta.d_q {
            return None;
        }
        Some(Self {
            policy,
            flow,
            history: RefCell::default(),
        })
    }

    /// The monitor settings that run it: a new chunk every `chunk` steps,
    /// from the measured joints, taken from its first command.
    pub fn monitor_config(&self, base: &MonitorConfig) -> MonitorConfig {
        let mut cfg = base.clone();
        cfg.replan = true;
        cfg.replan_on_goal_change = true;
        cfg.replan_every_steps = self.policy.chunk();
        cfg.replan_from_command = false;
        cfg.splice_from_command = false;
        cfg.splice.search_steps = 0;
        cfg
    }
}

impl PlanSource for ReactivePlans<'_> {
    fn d_q(&self) -> usize {
        self.policy.meta.d_q
    }
    fn observe_feature(&self, points_px: &[[f32; 2]]) -> Option<Vec<f32>> {
        self.flow.flow_feature(points_px)
    }
    fn observe(&self, first: bool, q: &[f64], feature: &[f32]) {
        let mut h = self.history.borrow_mut();
        if first {
            h.previous = None;
        } else {
            h.previous = h.current.take();
        }
        h.current = Some((q.to_vec(), feature.to_vec()));
    }
    fn observes_every_step(&self) -> bool {
        true
    }
    /// The next chunk from the previous and current observations (the
    /// current one twice at the first step, as in training), the last
    /// command held to `horizon`. `q` and `feature` stand in for the current
    /// observation when none was seen.
    fn plan_from(&self, q: &[f64], feature: &[f32], goal: &[f64], horizon: usize) -> Plan {
        let h = self.history.borrow();
        let current = h
            .current
            .clone()
            .unwrap_or_else(|| (q.to_vec(), feature.to_vec()));
        let previous = h.previous.clone().unwrap_or_else(|| current.clone());
        let chunk = self
            .policy
            .predict(&previous.0, &previous.1, &current.0, &current.1, goal);
        let d_q = self.d_q();
        let steps = chunk.len() / d_q.max(1);
        let actions = (0..horizon)
            .flat_map(|t| {
                let t = t.min(steps.saturating_sub(1));
                chunk[t * d_q..(t + 1) * d_q].iter().map(|&v| v as f32)
            })
            .collect();
        Plan {
            horizon,
            d_q,
            d_feat: 0,
            actions,
            features: Vec::new(),
        }
    }
    fn predicted_points(&self, _feature: &[f32]) -> Option<Vec<[f32; 2]>> {
        None
    }
}
