//! Planning with a trained K-UBM: encode the initial behavioral state, roll
//! `z_{t+1} = K z_t` out to any horizon, read actions (the first `d_q` latent
//! coordinates) and predicted features (the next ones, divided by the scale),
//! and decode features to points. Plain `nalgebra` in f32, independent of the
//! training framework; the rollout allocates nothing per step.
//!
//! [`Planner::plan`] is the rollout, the definition. [`Planner::plan_fast`]
//! gives the same plan through K's eigenbasis ([`spectral`]), about 10x
//! cheaper, when the eigenbasis reproduces the rollout; the monitor replans
//! with it.

pub mod flow_net;
pub mod kodex;
pub mod mlp;
pub mod reactive;
pub mod refit;
pub mod spectral;

use std::sync::{Arc, OnceLock};

use nalgebra::{DMatrix, DVector};

use crate::features::FLOW_POINTS;
use crate::model::kubm::KOOPMAN_NAME;
use crate::model::{FeatureSource, LoadedModel, ModelError, ModelMeta};
use crate::recording::Episode;
use flow_net::FlowNet;
use mlp::Mlp;

/// A plan: `horizon` steps of actions and predicted visual features.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Plan {
    pub horizon: usize,
    pub d_q: usize,
    pub d_feat: usize,
    /// `horizon x d_q`; row t is the action for plan step t + 1.
    pub actions: Vec<f32>,
    /// `horizon x d_feat`, unscaled (the feature space of the recording).
    pub features: Vec<f32>,
}

/// A plan holding a value that is not a finite number: the model diverges
/// over this horizon (a Koopman eigenvalue above 1 grows without bound) or its
/// weights are bad. No such plan leaves the process.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "the plan is not finite from plan step {step} on ({what} {index} is {value}): the model diverges over this horizon; try a shorter one, and see its spectrum"
)]
pub struct NonFinitePlan {
    /// Plan step, from 1.
    pub step: usize,
    /// `action` or `feature`.
    pub what: &'static str,
    pub index: usize,
    pub value: f32,
}

impl Plan {
    /// The first value that is not finite, as an error.
    pub fn check_finite(&self) -> Result<(), NonFinitePlan> {
        self.check_actions_finite()?;
        find_non_finite(&self.features, self.d_feat, "feature").map_or(Ok(()), Err)
    }

    /// The first action that is not finite, as an error (the features are
    /// not looked at).
    pub fn check_actions_finite(&self) -> Result<(), NonFinitePlan> {
        find_non_finite(&self.actions, self.d_q, "action").map_or(Ok(()), Err)
    }

    /// The plan with its actions and no features (`features` empty; `d_feat`
    /// kept): what a follower of its actions holds.
    pub fn actions_only(&self) -> Self {
        Self {
            horizon: self.horizon,
            d_q: self.d_q,
            d_feat: self.d_feat,
            actions: self.actions.clone(),
            features: Vec::new(),
        }
    }

    pub fn action(&self, t: usize) -> &[f32] {
        &self.actions[t * self.d_q..(t + 1) * self.d_q]
    }
    pub fn feature(&self, t: usize) -> &[f32] {
        &self.features[t * self.d_feat..(t + 1) * self.d_feat]
    }
}

/// The first value of `values` (rows of `width`) that is not finite.
fn find_non_finite(values: &[f32], width: usize, what: &'static str) -> Option<NonFinitePlan> {
    values
        .iter()
        .position(|v| !v.is_finite())
        .map(|i| NonFinitePlan {
            step: i / width.max(1) + 1,
            what,
            index: i % width.max(1),
            value: values[i],
        })
}

/// The runtime form of a trained model.
#[derive(Debug, Clone)]
pub struct Planner {
    pub d_q: usize,
    pub d_feat: usize,
    pub d_goal: usize,
    pub d_xi: usize,
    pub d_z: usize,
    pub scale: f32,
    lift: Mlp,
    k: DMatrix<f32>,
    flow: Option<FlowNet>,
    image_px: Option<(f32, f32)>,
    /// K's eigenbasis, built on first use; `None` when it does not reproduce
    /// the rollout (see [`Planner::spectral`]).
    spectral: OnceLock<SpectralState>,
}

/// The eigenbasis when usable, and how far it came from the rollout.
type SpectralState = (Option<Arc<spectral::SpectralPlanner>>, Option<f32>);

/// Steps over which the spectral form must match the rollout to be used.
pub const SPECTRAL_CHECK_STEPS: usize = 200;
/// Largest difference allowed between the spectral plan and the rollout over
/// [`SPECTRAL_CHECK_STEPS`], relative to the largest value of the rollout (at
/// least 1).
pub const SPECTRAL_TOLERANCE: f32 = 1e-4;

/// Reusable buffers for [`Planner::rollout_into`].
#[derive(Debug, Clone)]
pub struct Scratch {
    a: DVector<f32>,
    b: DVector<f32>,
}

impl Planner {
    pub fn from_model(m: &LoadedModel) -> Result<Self, ModelError> {
        let meta = &m.meta;
        let lift = Mlp::from_named(
            &meta.kubm.layer_names(),
            &meta.kubm.layer_dims(meta.d_xi),
            |name, _| m.values(name),
        )?;
        let k = DMatrix::from_row_slice(meta.d_z, meta.d_z, &m.values(KOOPMAN_NAME)?);
        let flow = match (&m.flow_ae, &meta.flow_ae) {
            (Some(_), Some(cfg)) => {
                Some(FlowNet::from_values(|n| m.values(n), cfg.hidden_channels)?)
            }
            _ => None,
        };
        let image_px = match (meta.image_width_px, meta.image_height_px) {
            (Some(w), Some(h)) => Some((w as f32, h as f32)),
            _ => None,
        };
        Ok(Self {
            d_q: meta.d_q,
            d_feat: meta.d_feat,
            d_goal: meta.d_goal,
            d_xi: meta.d_xi,
            d_z: meta.d_z,
            scale: meta.scale as f32,
            lift,
            k,
            flow,
            image_px,
            spectral: OnceLock::new(),
        })
    }

    /// A planner from raw weights: lifting layers `(W [out x in], b)` and K.
    pub fn from_parts(
        d_q: usize,
        d_feat: usize,
        d_goal: usize,
        scale: f32,
        layers: Vec<(DMatrix<f32>, DVector<f32>)>,
        k: DMatrix<f32>,
    ) -> Self {
        let d_xi = d_q + d_feat + d_goal;
        Self {
            d_q,
            d_feat,
            d_goal,
            d_xi,
            d_z: k.nrows(),
            scale,
            lift: Mlp::new(layers),
            k,
            flow: None,
            image_px: None,
            spectral: OnceLock::new(),
        }
    }

    /// The planner with a flow network for `image_px` (width, height) images.
    pub fn with_flow(mut self, flow: FlowNet, image_px: (f32, f32)) -> Self {
        self.flow = Some(flow);
        self.image_px = Some(image_px);
        self
    }

    /// The Koopman matrix.
    pub fn koopman(&self) -> &DMatrix<f32> {
        &self.k
    }

    /// `xi = [a, s phi, s goal]`.
    pub fn behavioral_state(&self, action: &[f32], feature: &[f32], goal: &[f32]) -> Vec<f32> {
        let mut xi = Vec::with_capacity(self.d_xi);
        xi.extend_from_slice(action);
        xi.extend(feature.iter().chain(goal).map(|&v| v * self.scale));
        xi
    }

    /// `z = [xi, g(xi)]`.
    pub fn latent(&self, xi: &[f32]) -> DVector<f32> {
        let x = self.lift.forward(xi);
        let mut z = DVector::zeros(self.d_z);
        z.rows_mut(0, self.d_xi).copy_from_slice(xi);
        z.rows_mut(self.d_xi, self.d_z - self.d_xi).copy_from(&x);
        z
    }

    pub fn scratch(&self) -> Scratch {
        Scratch {
            a: DVector::zeros(self.d_z),
            b: DVector::zeros(self.d_z),
        }
    }

    /// Rolls `z0` out for `horizon` steps into `plan` (resized once, no
    /// allocation per step).
    pub fn rollout_into(
        &self,
        z0: &DVector<f32>,
        horizon: usize,
        plan: &mut Plan,
        s: &mut Scratch,
    ) {
        plan.horizon = horizon;
        plan.d_q = self.d_q;
        plan.d_feat = self.d_feat;
        plan.actions.resize(horizon * self.d_q, 0.0);
        plan.features.resize(horizon * self.d_feat, 0.0);
        s.a.copy_from(z0);
        let inv = 1.0 / self.scale;
        for t in 0..horizon {
            s.b.gemv(1.0, &self.k, &s.a, 0.0);
            std::mem::swap(&mut s.a, &mut s.b);
            plan.actions[t * self.d_q..(t + 1) * self.d_q]
                .copy_from_slice(&s.a.as_slice()[..self.d_q]);
            let f = &s.a.as_slice()[self.d_q..self.d_q + self.d_feat];
            for (o, &v) in plan.features[t * self.d_feat..(t + 1) * self.d_feat]
                .iter_mut()
                .zip(f)
            {
                *o = v * inv;
            }
        }
    }

    /// Plans `horizon` steps from a behavioral state.
    pub fn plan(&self, xi0: &[f32], horizon: usize) -> Plan {
        let z0 = self.latent(xi0);
        let mut plan = Plan::default();
        self.rollout_into(&z0, horizon, &mut plan, &mut self.scratch());
        plan
    }

    /// K's eigenbasis, decomposed on the first call (about 0.1 s at the
    /// paper's size; call it before a control loop starts). `None` when K has
    /// no full set of eigenvectors, or when plans in the eigenbasis differ from
    /// the rollout by more than [`SPECTRAL_TOLERANCE`] over
    /// [`SPECTRAL_CHECK_STEPS`] steps from two probe states (an ill-conditioned
    /// basis loses f32 precision).
    pub fn spectral(&self) -> Option<&spectral::SpectralPlanner> {
        self.spectral_state().0.as_deref()
    }

    /// How far plans in K's eigenbasis came from the rollout when
    /// [`Self::spectral`] checked them (largest difference relative to the
    /// largest rollout value); `None` when K could not be decomposed.
    pub fn spectral_mismatch(&self) -> Option<f32> {
        self.spectral_state().1
    }

    fn spectral_state(&self) -> &SpectralState {
        self.spectral.get_or_init(|| {
            let Ok(s) = spectral::SpectralPlanner::from_planner(self) else {
                return (None, None);
            };
            let mismatch = self.spectral_mismatch_of(&s);
            let usable = mismatch <= SPECTRAL_TOLERANCE;
            (usable.then(|| Arc::new(s)), Some(mismatch))
        })
    }

    fn spectral_mismatch_of(&self, s: &spectral::SpectralPlanner) -> f32 {
        let probes = [
            self.latent(&vec![0.0; self.d_xi]),
            self.latent(&vec![1.0; self.d_xi]),
        ];
        let values = |p: &Plan| {
            p.actions
                .iter()
                .chain(&p.features)
                .copied()
                .collect::<Vec<_>>()
        };
        probes
            .iter()
            .map(|z0| {
                let mut reference = Plan::default();
                self.rollout_into(
                    z0,
                    SPECTRAL_CHECK_STEPS,
                    &mut reference,
                    &mut self.scratch(),
                );
                let (r, f) = (
                    values(&reference),
                    values(&s.plan(z0, SPECTRAL_CHECK_STEPS)),
                );
                let scale = r.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                // A value that is not finite on either side counts as no match.
                let worst = r.iter().zip(&f).fold(0.0f32, |m, (a, b)| {
                    let d = (a - b).abs();
                    if d.is_finite() {
                        m.max(d)
                    } else {
                        f32::INFINITY
                    }
                });
                if r.len() == f.len() && scale.is_finite() {
                    worst / scale
                } else {
                    f32::INFINITY
                }
            })
            .fold(0.0, f32::max)
    }

    /// [`Self::plan`] through the spectral form when [`Self::spectral`] has it,
    /// else the rollout.
    pub fn plan_fast(&self, xi0: &[f32], horizon: usize) -> Plan {
        match self.spectral() {
            Some(s) => s.plan(&self.latent(xi0), horizon),
            None => self.plan(xi0, horizon),
        }
    }

    /// [`Self::plan_fast`] with the feature rows left to compute when read:
    /// through the spectral form the actions are whole and the returned
    /// [`spectral::PendingFeatures`] fills the features (NaN until then);
    /// by the rollout the plan is whole and there is nothing pending.
    pub fn plan_actions(
        &self,
        xi0: &[f32],
        horizon: usize,
    ) -> (Plan, Option<spectral::PendingFeatures>) {
        match &self.spectral_state().0 {
            Some(s) => {
                let mut plan = Plan::default();
                let pending = s.plan_actions_into(&self.latent(xi0), horizon, &mut plan);
                (plan, Some(pending))
            }
            None => (self.plan(xi0, horizon), None),
        }
    }

    /// The flow feature of one frame of 256 tracked points (pixels).
    pub fn flow_feature(&self, points_px: &[[f32; 2]]) -> Option<Vec<f32>> {
        let (w, h) = self.image_px?;
        Some(self.flow.as_ref()?.encode_points(points_px, w, h))
    }

    /// The predicted points (pixels) of every step of a plan, decoded from its
    /// features; `None` without a flow autoencoder.
    pub fn plan_points(&self, plan: &Plan) -> Option<Vec<Vec<[f32; 2]>>> {
        (0..plan.horizon)
            .map(|t| self.decode_points(plan.feature(t)))
            .collect()
    }

    /// The 256 points (pixels) a flow feature stands for.
    pub fn decode_points(&self, feature: &[f32]) -> Option<Vec<[f32; 2]>> {
        let (w, h) = self.image_px?;
        Some(self.flow.as_ref()?.decode_points(feature, w, h))
    }
}

/// The initial behavioral state `xi_0 = [q_0, s phi_0, s goal]` of an episode
/// for a trained model (the first row of the modified data set).
pub fn initial_state(
    meta: &ModelMeta,
    planner: &Planner,
    ep: &Episode,
) -> Result<Vec<f32>, ModelError> {
    if ep.d_q() != meta.d_q || ep.is_empty() {
        return Err(ModelError::Data(format!(
            "episode has {} joints and {} steps; the model needs {} joints and at least one step",
            ep.d_q(),
            ep.len(),
            meta.d_q
        )));
    }
    let q0: Vec<f32> = ep.q.row(0).iter().map(|&x| x as f32).collect();
    let phi0 = match meta.features {
        FeatureSource::Flow => {
            let tracks = ep
                .tracks
                .as_ref()
                .ok_or_else(|| ModelError::Data("episode has no tracked points".into()))?;
            if tracks.n_points != FLOW_POINTS {
                return Err(ModelError::Data(format!(
                    "episode has {} points per frame, the model needs {FLOW_POINTS}",
                    tracks.n_points
                )));
            }
            planner.flow_feature(tracks.points_at(0)).ok_or_else(|| {
                ModelError::Data("model has no flow autoencoder or image size".into())
            })?
        }
        FeatureSource::External => {
            let f = ep
                .features
                .as_ref()
                .ok_or_else(|| ModelError::Data("episode has no external features".into()))?;
            f.row(0).iter().map(|&x| x as f32).collect()
        }
    };
    if phi0.len() != meta.d_feat {
        return Err(ModelError::Data(format!(
            "feature of {} values, the model needs {}",
            phi0.len(),
            meta.d_feat
        )));
    }
    let goal: Vec<f32> = ep.meta.goal.iter().flatten().map(|&g| g as f32).collect();
    if goal.len() != meta.d_goal {
        return Err(ModelError::Data(format!(
            "goal of {} values, the model needs {} (a bag's goal comes from its topic map: \
             [episode] goal = [...], or goal in an [[episodes]] entry)",
            goal.len(),
            meta.d_goal
        )));
    }
    Ok(planner.behavioral_state(&q0, &phi0, &goal))
}
