//! Open-loop evaluation: plan once from each episode's initial state and compare
//! the whole plan with the demonstration: action RMSE, flow-point RMSE and
//! feature cosine similarity at normalised trajectory percentiles, RMS jerk of
//! the plan (arm/base and hand joints separately), and K's spectrum.

use serde::Serialize;

use crate::model::kodex::{Kodex, KodexMeta};
use crate::model::{FeatureSource, LoadedModel, ModelError, ModelMeta};
use crate::plan::{Plan, Planner, initial_state};
use crate::recording::Episode;

/// Percentiles of the trajectory at which curves are sampled (0, 10, ..., 100).
pub const PERCENTILES: [usize; 11] = [0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100];

/// One episode's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeEval {
    pub index: usize,
    pub steps: usize,
    pub action_rmse: f64,
    /// RMSE of plan against demonstration per joint (the joints of `joint_names`).
    pub joint_rmse: Vec<f64>,
    /// Mean of plan minus demonstration per joint: a bias that RMSE alone hides.
    pub joint_mean_error: Vec<f64>,
    /// RMS jerk (third difference over dt^3) of the plan, arm/base joints.
    pub plan_jerk_arm: f64,
    pub plan_jerk_hand: f64,
    /// The same for the demonstrated commands.
    pub demo_jerk_arm: f64,
    pub demo_jerk_hand: f64,
    /// Flow-point RMSE in pixels (visible points) at each percentile; empty without flow features.
    pub point_rmse_px: Vec<f64>,
    /// Cosine similarity of predicted and observed features at each percentile.
    pub feature_cosine: Vec<f64>,
}

/// The whole evaluation.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OpenLoopReport {
    pub episodes: Vec<EpisodeEval>,
    pub mean_action_rmse: f64,
    /// The model's joints, in plan order.
    pub joint_names: Vec<String>,
    /// Per joint, the RMSE over every step of every episode (units of the
    /// joint: metres for a base's x and y, radians for angles), and the mean error.
    pub joint_rmse: Vec<f64>,
    pub joint_mean_error: Vec<f64>,
    pub mean_point_rmse_px: Vec<f64>,
    pub mean_feature_cosine: Vec<f64>,
    pub spectral_radius: f64,
    /// Eigenvalues of K as (re, im), largest modulus first.
    pub eigenvalues: Vec<(f64, f64)>,
    /// Joints counted as arm/base for the jerk split.
    pub arm_joints: Vec<String>,
    /// How far plans in K's eigenbasis came from the rollout (relative); the
    /// monitor replans in the eigenbasis when this is within
    /// [`crate::plan::SPECTRAL_TOLERANCE`].
    pub spectral_form_mismatch: Option<f64>,
}

/// Joints whose names mark them as arm or base (`base*`, `arm*`, `shoulder*`,
/// `elbow*`, `wrist*`); every other joint is a hand joint.
pub fn is_arm_joint(name: &str) -> bool {
    let n = name.to_ascii_lowercase();
    // The built-in hand's base; common arm names; Adroit's arm (ARTx..ARRz)
    // and wrist (WRJ1, WRJ0).
    [
        "base", "arm", "shoulder", "elbow", "wrist", "art", "arr", "wrj",
    ]
    .iter()
    .any(|p| n.starts_with(p))
}

/// RMS jerk of a `steps x d` trajectory over the selected columns.
pub fn rms_jerk(traj: &[f32], d: usize, cols: &[usize], dt_secs: f64) -> f64 {
    let steps = traj.len() / d.max(1);
    if steps < 4 || cols.is_empty() {
        return 0.0;
    }
    let dt3 = dt_secs.powi(3);
    let (mut sum, mut n) = (0.0, 0usize);
    for t in 0..steps - 3 {
        for &j in cols {
            let x = |k: usize| f64::from(traj[(t + k) * d + j]);
            let jerk = (x(3) - 3.0 * x(2) + 3.0 * x(1) - x(0)) / dt3;
            sum += jerk * jerk;
            n += 1;
        }
    }
    (sum / n as f64).sqrt()
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| f64::from(*x) * f64::from(*y))
        .sum();
    let na: f64 = a.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
    if na == 0.0 || nb == 0.0 {
        0.0
    } else {
        dot / (na * nb)
    }
}

fn mean_columns(rows: &[&Vec<f64>]) -> Vec<f64> {
    let Some(first) = rows.first() else {
        return Vec::new();
    };
    (0..first.len())
        .map(|i| rows.iter().map(|r| r[i]).sum::<f64>() / rows.len() as f64)
        .collect()
}

/// What the evaluator needs from a model: K-UBM and KODex both provide it.
pub trait OpenLoopModel {
    fn joint_names(&self) -> &[String];
    fn dt_secs(&self) -> f64;
    /// The plan from the episode's initial state, one step per episode step.
    fn plan_episode(&self, ep: &Episode) -> Result<Plan, ModelError>;
    /// The observed feature of frame `t`, in the plan's feature space.
    fn observed_feature(&self, ep: &Episode, t: usize) -> Option<Vec<f32>>;
    /// Points (pixels) a predicted feature stands for, with flow features.
    fn decode_points(&self, feature: &[f32]) -> Option<Vec<[f32; 2]>>;
    /// Eigenvalues of K as (re, im).
    fn eigenvalues(&self) -> Vec<(f64, f64)>;
    /// How far plans in K's eigenbasis come from the rollout (see
    /// [`Planner::spectral_mismatch`]); `None` for models planned otherwise.
    fn spectral_mismatch(&self) -> Option<f64> {
        None
    }
}

/// A K-UBM model folder, ready to evaluate.
pub struct KubmModel {
    pub meta: ModelMeta,
    pub planner: Planner,
}

impl KubmModel {
    pub fn new(model: &LoadedModel) -> Result<Self, ModelError> {
        Ok(Self {
            meta: model.meta.clone(),
            planner: Planner::from_model(model)?,
        })
    }
}

impl OpenLoopModel for KubmModel {
    fn joint_names(&self) -> &[String] {
        &self.meta.joint_names
    }
    fn dt_secs(&self) -> f64 {
        self.meta.dt_secs
    }
    fn plan_episode(&self, ep: &Episode) -> Result<Plan, ModelError> {
        let xi0 = initial_state(&self.meta, &self.planner, ep)?;
        let plan = self.planner.plan(&xi0, ep.len());
        plan.check_finite()?;
        Ok(plan)
    }
    fn observed_feature(&self, ep: &Episode, t: usize) -> Option<Vec<f32>> {
        match self.meta.features {
            FeatureSource::Flow => ep
                .tracks
                .as_ref()
                .and_then(|tr| self.planner.flow_feature(tr.points_at(t))),
            FeatureSource::External => ep
                .features
                .as_ref()
                .map(|f| f.row(t).iter().map(|&x| x as f32).collect()),
        }
    }
    fn decode_points(&self, feature: &[f32]) -> Option<Vec<[f32; 2]>> {
        self.planner.decode_points(feature)
    }
    fn eigenvalues(&self) -> Vec<(f64, f64)> {
        let k = self.planner.koopman();
        crate::plan::spectral::eigenvalues(k.nrows(), |i, j| f64::from(k[(i, j)]))
    }
    fn spectral_mismatch(&self) -> Option<f64> {
        self.planner.spectral_mismatch().map(f64::from)
    }
}

/// A KODex model folder, with the K-UBM folder whose autoencoder made its flow features.
pub struct KodexModel {
    pub meta: KodexMeta,
    pub kodex: Kodex,
    pub flow: Option<Planner>,
}

impl KodexModel {
    pub fn load(dir: &std::path::Path) -> Result<Self, ModelError> {
        let (kodex, meta) = crate::model::kodex::load_kodex(dir)?;
        let flow = match &meta.flow_model {
            Some(d) => Some(Planner::from_model(&crate::model::load_model(
                std::path::Path::new(d),
            )?)?),
            None => None,
        };
        Ok(Self { meta, kodex, flow })
    }

    /// The initial state `[q_0, s phi_0, s goal]`.
    pub fn initial_state(&self, ep: &Episode) -> Result<Vec<f64>, ModelError> {
        if ep.is_empty() {
            return Err(ModelError::Data("episode has no steps".into()));
        }
        let phi0 = kodex_feature(self.flow.as_ref(), ep, 0)?;
        let mut x: Vec<f64> = ep.q.row(0).to_vec();
        x.extend(
            phi0.iter()
                .map(|&v| f64::from(v))
                .chain(ep.meta.goal.iter().flatten().copied())
                .map(|v| v * self.meta.scale),
        );
        if x.len() != self.meta.n_h + self.meta.n_o {
            return Err(ModelError::Data(format!(
                "episode gives a state of {} values, the KODex model needs {}",
                x.len(),
                self.meta.n_h + self.meta.n_o
            )));
        }
        Ok(x)
    }
}

/// Frame `t`'s feature for KODex: the flow model's encoding of the tracked
/// points, or the recording's external feature.
pub fn kodex_feature(
    flow: Option<&Planner>,
    ep: &Episode,
    t: usize,
) -> Result<Vec<f32>, ModelError> {
    match flow {
        Some(p) => {
            let tracks = ep
                .tracks
                .as_ref()
                .ok_or_else(|| ModelError::Data("episode has no tracked points".into()))?;
            p.flow_feature(tracks.points_at(t))
                .ok_or_else(|| ModelError::Data("the flow model has no flow autoencoder".into()))
        }
        None => ep
            .features
            .as_ref()
            .map(|f| f.row(t).iter().map(|&x| x as f32).collect())
            .ok_or_else(|| {
                ModelError::Data("episode has no external features; fit with a flow model".into())
            }),
    }
}

impl OpenLoopModel for KodexModel {
    fn joint_names(&self) -> &[String] {
        &self.meta.joint_names
    }
    fn dt_secs(&self) -> f64 {
        self.meta.dt_secs
    }
    fn plan_episode(&self, ep: &Episode) -> Result<Plan, ModelError> {
        let plan = crate::plan::kodex::plan(&self.kodex, &self.initial_state(ep)?, ep.len());
        plan.check_finite()?;
        Ok(plan)
    }
    fn observed_feature(&self, ep: &Episode, t: usize) -> Option<Vec<f32>> {
        let mut f = kodex_feature(self.flow.as_ref(), ep, t).ok()?;
        f.extend(ep.meta.goal.iter().flatten().map(|&g| g as f32));
        Some(f)
    }
    fn decode_points(&self, feature: &[f32]) -> Option<Vec<[f32; 2]>> {
        self.flow
            .as_ref()?
            .decode_points(feature.get(..self.meta.d_feat)?)
    }
    fn eigenvalues(&self) -> Vec<(f64, f64)> {
        crate::plan::spectral::eigenvalues(self.kodex.dim(), |i, j| self.kodex.k[(i, j)])
    }
}

/// RMS distance in pixels between predicted and tracked points over the
/// points the tracker sees (`None`: it sees none).
pub fn visible_rmse_px(
    predicted_px: &[[f32; 2]],
    tracked_px: &[[f32; 2]],
    visible: &[bool],
) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for ((p, o), &v) in predicted_px.iter().zip(tracked_px).zip(visible) {
        if v {
            s += f64::from(p[0] - o[0]).powi(2) + f64::from(p[1] - o[1]).powi(2);
            n += 1;
        }
    }
    (n > 0).then(|| (s / n as f64).sqrt())
}

/// RMS difference between a plan's actions and an episode's commands over the
/// steps both have (plan step t, `z_{t+1}`, is the command `a_t`).
pub fn action_rmse(plan: &Plan, ep: &Episode) -> f64 {
    let steps = ep.len().min(plan.horizon);
    let d_q = plan.d_q.min(ep.d_q());
    let mut sq = 0.0;
    for t in 0..steps {
        for (p, d) in plan.action(t).iter().zip(ep.a.row(t)).take(d_q) {
            sq += (f64::from(*p) - d).powi(2);
        }
    }
    (sq / (steps * d_q).max(1) as f64).sqrt()
}

/// Per joint, the sum over the episode's steps of the squared and of the
/// plain error of plan against demonstration.
fn joint_errors(plan: &Plan, ep: &Episode, d_q: usize) -> (Vec<f64>, Vec<f64>) {
    let (mut sq, mut sum) = (vec![0.0; d_q], vec![0.0; d_q]);
    for t in 0..ep.len().min(plan.horizon) {
        for (j, (p, d)) in plan.action(t).iter().zip(ep.a.row(t)).enumerate().take(d_q) {
            let e = f64::from(*p) - d;
            sq[j] += e * e;
            sum[j] += e;
        }
    }
    (sq, sum)
}

/// How far one plan is from one episode, step by step.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanErrors {
    pub action_rmse: f64,
    /// Point RMSE over visible points at each step (`None`: no points to compare).
    pub point_rmse_px: Vec<Option<f64>>,
}

impl PlanErrors {
    /// The point error at the last step that has one.
    pub fn final_point_rmse_px(&self) -> Option<f64> {
        self.point_rmse_px.iter().rev().find_map(|e| *e)
    }
}

/// A plan (and the points it predicts per step, pixels) against an episode:
/// the figures `kubm eval-open-loop` reports, at every step.
pub fn plan_errors(plan: &Plan, points_px: &[Vec<[f32; 2]>], ep: &Episode) -> PlanErrors {
    let point_rmse_px = (0..ep.len())
        .map(|t| {
            let tr = ep.tracks.as_ref()?;
            if t >= tr.steps() {
                return None;
            }
            visible_rmse_px(points_px.get(t)?, tr.points_at(t), tr.visible_at(t))
        })
        .collect();
    PlanErrors {
        action_rmse: action_rmse(plan, ep),
        point_rmse_px,
    }
}

/// Evaluates a model on episodes.
pub fn evaluate(
    model: &dyn OpenLoopModel,
    episodes: &[(usize, &Episode)],
) -> Result<OpenLoopReport, ModelError> {
    let names = model.joint_names();
    let d_q = names.len();
    let dt = model.dt_secs();
    let arm: Vec<usize> = (0..d_q).filter(|&j| is_arm_joint(&names[j])).collect();
    let hand: Vec<usize> = (0..d_q).filter(|j| !arm.contains(j)).collect();
    let mut out = Vec::new();
    let (mut all_sq, mut all_sum, mut all_steps) = (vec![0.0; d_q], vec![0.0; d_q], 0usize);
    for &(index, ep) in episodes {
        let plan = model.plan_episode(ep)?;
        let t_len = ep.len();
        if plan.d_q != d_q || ep.d_q() != d_q {
            return Err(ModelError::Data(format!(
                "episode {index}: {} joints, the model plans {d_q}",
                ep.d_q()
            )));
        }
        let action_rmse = action_rmse(&plan, ep);
        let (joint_sq, joint_sum) = joint_errors(&plan, ep, d_q);
        for j in 0..d_q {
            all_sq[j] += joint_sq[j];
            all_sum[j] += joint_sum[j];
        }
        all_steps += t_len;
        let per = |v: &[f64]| {
            v.iter()
                .map(|x| x / t_len.max(1) as f64)
                .collect::<Vec<_>>()
        };
        let joint_rmse = per(&joint_sq).into_iter().map(f64::sqrt).collect();
        let joint_mean_error = per(&joint_sum);
        let demo: Vec<f32> = ep.a.data.iter().map(|&x| x as f32).collect();
        let at = |p: usize| ((p as f64 / 100.0) * (t_len - 1) as f64).round() as usize;
        let mut point_rmse_px = Vec::new();
        let mut feature_cosine = Vec::new();
        for &p in &PERCENTILES {
            let t = at(p);
            let observed = model.observed_feature(ep, t);
            if let Some(obs) = observed {
                feature_cosine.push(cosine(plan.feature(t), &obs));
            }
            if let (Some(pred), Some(tr)) =
                (model.decode_points(plan.feature(t)), ep.tracks.as_ref())
            {
                point_rmse_px.push(
                    visible_rmse_px(&pred, tr.points_at(t), tr.visible_at(t)).unwrap_or(f64::NAN),
                );
            }
        }
        out.push(EpisodeEval {
            index,
            steps: t_len,
            action_rmse,
            joint_rmse,
            joint_mean_error,
            plan_jerk_arm: rms_jerk(&plan.actions, d_q, &arm, dt),
            plan_jerk_hand: rms_jerk(&plan.actions, d_q, &hand, dt),
            demo_jerk_arm: rms_jerk(&demo, d_q, &arm, dt),
            demo_jerk_hand: rms_jerk(&demo, d_q, &hand, dt),
            point_rmse_px,
            feature_cosine,
        });
    }
    let n = out.len().max(1) as f64;
    let mut eig = model.eigenvalues();
    eig.sort_by(|a, b| (b.0.hypot(b.1)).total_cmp(&a.0.hypot(a.1)));
    Ok(OpenLoopReport {
        mean_action_rmse: out.iter().map(|e| e.action_rmse).sum::<f64>() / n,
        joint_names: names.to_vec(),
        joint_rmse: all_sq
            .iter()
            .map(|v| (v / all_steps.max(1) as f64).sqrt())
            .collect(),
        joint_mean_error: all_sum
            .iter()
            .map(|v| v / all_steps.max(1) as f64)
            .collect(),
        mean_point_rmse_px: mean_columns(&out.iter().map(|e| &e.point_rmse_px).collect::<Vec<_>>()),
        mean_feature_cosine: mean_columns(
            &out.iter().map(|e| &e.feature_cosine).collect::<Vec<_>>(),
        ),
        spectral_radius: eig.first().map_or(0.0, |e| e.0.hypot(e.1)),
        eigenvalues: eig,
        arm_joints: arm.iter().map(|&j| names[j].clone()).collect(),
        spectral_form_mismatch: model.spectral_mismatch(),
        episodes: out,
    })
}

impl crate::monitor::PlanSource for KodexModel {
    fn d_q(&self) -> usize {
        self.meta.n_h
    }
    fn observe_feature(&self, points_px: &[[f32; 2]]) -> Option<Vec<f32>> {
        self.flow.as_ref()?.flow_feature(points_px)
    }
    fn plan_from(&self, q: &[f64], feature: &[f32], goal: &[f64], horizon: usize) -> Plan {
        let mut x: Vec<f64> = q.to_vec();
        x.extend(
            feature
                .iter()
                .map(|&v| f64::from(v))
                .chain(goal.iter().copied())
                .map(|v| v * self.meta.scale),
        );
        crate::plan::kodex::plan(&self.kodex, &x, horizon)
    }
    fn predicted_points(&self, feature: &[f32]) -> Option<Vec<[f32; 2]>> {
        self.flow
            .as_ref()?
            .decode_points(feature.get(..self.meta.d_feat)?)
    }
}
