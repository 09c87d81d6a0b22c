//! The training set K-UBM learns from: per demonstration, the modified action
//! sequence `[q_0, a_0, ..., a_{T-1}]` (the paper's `a_0 = q_1`) and the visual
//! state `[phi_t, goal]` with the first frame duplicated, plus the feature scale
//! `s` and the windows of length H+1 the multi-step loss is computed on.

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use super::ModelError;
use crate::features::flow::{GRID_LEN, grid_from_points};
use crate::features::{FLOW_POINTS, FlowAutoencoder};
use crate::recording::Episode;
use crate::rng::Rng;

/// Where the visual feature `phi_t` comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum FeatureSource {
    /// The flow autoencoder's 128-d feature of the tracked points.
    #[default]
    Flow,
    /// The per-step feature vectors stored in the recording.
    External,
}

/// One demonstration, ready for training (modified data set, unscaled).
#[derive(Debug, Clone, PartialEq)]
pub struct Demo {
    /// `(T+1) x d_q`: `[q_0, a_0, ..., a_{T-1}]`.
    pub actions: Vec<f32>,
    /// `(T+1) x d_v`: `[phi_t, goal]` with `phi_{-1} = phi_0` first.
    pub visual: Vec<f32>,
    pub steps: usize,
}

/// Demonstrations with their dimensions.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoSet {
    pub d_q: usize,
    pub d_feat: usize,
    pub d_goal: usize,
    pub demos: Vec<Demo>,
}

/// The grids of every frame of an episode (`T x 512`), for the flow features.
pub fn episode_grids(ep: &Episode, index: usize) -> Result<Vec<f32>, ModelError> {
    let tracks = ep.tracks.as_ref().ok_or_else(|| {
        ModelError::Data(format!(
            "episode {index}: no tracked points (flow features need them)"
        ))
    })?;
    if tracks.n_points != FLOW_POINTS {
        return Err(ModelError::Data(format!(
            "episode {index}: {} tracked points per frame, flow features need {FLOW_POINTS}",
            tracks.n_points
        )));
    }
    let cam = ep.meta.camera.as_ref().ok_or_else(|| {
        ModelError::Data(format!(
            "episode {index}: no camera size to normalise points by"
        ))
    })?;
    let mut out = vec![0.0f32; ep.len() * GRID_LEN];
    for t in 0..ep.len() {
        grid_from_points(
            tracks.points_at(t),
            cam.width_px as f32,
            cam.height_px as f32,
            &mut out[t * GRID_LEN..(t + 1) * GRID_LEN],
        );
    }
    Ok(out)
}

/// Per grid value of [`episode_grids`]: 1 where the tracker saw the point, 0
/// where it marked it hidden (both coordinates alike).
pub fn episode_visibility(ep: &Episode, index: usize) -> Result<Vec<f32>, ModelError> {
    let tracks = ep.tracks.as_ref().ok_or_else(|| {
        ModelError::Data(format!(
            "episode {index}: no tracked points (flow features need them)"
        ))
    })?;
    let mut out = vec![0.0f32; ep.len() * GRID_LEN];
    for (t, frame) in out.chunks_exact_mut(GRID_LEN).enumerate() {
        for (k, &v) in tracks.visible_at(t).iter().take(FLOW_POINTS).enumerate() {
            let w = if v { 1.0 } else { 0.0 };
            frame[k] = w;
            frame[FLOW_POINTS + k] = w;
        }
    }
    Ok(out)
}

/// Encodes grids (`n x 512`) to flow features (`n x 128`).
pub fn encode_grids(ae: &FlowAutoencoder, grids: &[f32]) -> Result<Vec<f32>, ModelError> {
    let n = grids.len() / GRID_LEN;
    let x = Tensor::from_slice(grids, (n, 2, 16, 16), &Device::Cpu)?;
    Ok(ae.encode(&x)?.flatten_all()?.to_vec1::<f32>()?)
}

impl DemoSet {
    /// Builds the set from episodes. `flow` encodes tracked points when the source
    /// is [`FeatureSource::Flow`].
    pub fn from_episodes(
        episodes: &[&Episode],
        source: FeatureSource,
        flow: Option<&FlowAutoencoder>,
    ) -> Result<Self, ModelError> {
        let first = episodes
            .first()
            .ok_or_else(|| ModelError::Data("no episodes to learn from".into()))?;
        let d_q = first.d_q();
        let d_goal = first.meta.goal.as_ref().map_or(0, Vec::len);
        let mut d_feat = 0;
        let mut demos = Vec::with_capacity(episodes.len());
        for (i, ep) in episodes.iter().enumerate() {
            if ep.d_q() != d_q {
                return Err(ModelError::Data(format!(
                    "episode {i}: {} joints, the first episode has {d_q}",
                    ep.d_q()
                )));
            }
            let goal: Vec<f32> = ep.meta.goal.iter().flatten().map(|&g| g as f32).collect();
            if goal.len() != d_goal {
                return Err(ModelError::Data(format!(
                    "episode {i}: goal of {} values, the first episode's has {d_goal}",
                    goal.len()
                )));
            }
            let feats: Vec<f32> = match source {
                FeatureSource::Flow => {
                    let ae = flow.ok_or_else(|| {
                        ModelError::Config("flow features need a flow autoencoder".into())
                    })?;
                    encode_grids(ae, &episode_grids(ep, i)?)?
                }
                FeatureSource::External => {
                    let f = ep.features.as_ref().ok_or_else(|| {
                        ModelError::Data(format!(
                            "episode {i}: no external features (use the flow features)"
                        ))
                    })?;
                    f.data.iter().map(|&x| x as f32).collect()
                }
            };
            let t = ep.len();
            let df = feats.len() / t.max(1);
            if i == 0 {
                d_feat = df;
            } else if df != d_feat {
                return Err(ModelError::Data(format!(
                    "episode {i}: features of {df} values, expected {d_feat}"
                )));
            }
            let mut actions = Vec::with_capacity((t + 1) * d_q);
            actions.extend(ep.q.row(0).iter().map(|&x| x as f32));
            actions.extend(ep.a.data.iter().map(|&x| x as f32));
            let d_v = d_feat + d_goal;
            let mut visual = Vec::with_capacity((t + 1) * d_v);
            for row in std::iter::once(0).chain(0..t) {
                visual.extend_from_slice(&feats[row * d_feat..(row + 1) * d_feat]);
                visual.extend_from_slice(&goal);
            }
            demos.push(Demo {
                actions,
                visual,
                steps: t + 1,
            });
        }
        Ok(Self {
            d_q,
            d_feat,
            d_goal,
            demos,
        })
    }

    pub fn d_v(&self) -> usize {
        self.d_feat + self.d_goal
    }

    pub fn d_xi(&self) -> usize {
        self.d_q + self.d_v()
    }

    /// The feature scale `s = mean ||a_t|| / mean ||v_t||` over every row.
    pub fn scale(&self) -> f64 {
        let (mut na, mut nv, mut n) = (0.0f64, 0.0f64, 0usize);
        for d in &self.demos {
            for t in 0..d.steps {
                na += norm(&d.actions[t * self.d_q..(t + 1) * self.d_q]);
                nv += norm(&d.visual[t * self.d_v()..(t + 1) * self.d_v()]);
                n += 1;
            }
        }
        if nv <= 0.0 || n == 0 { 1.0 } else { na / nv }
    }

    /// `xi_t = [a_t, s v_t]` for one demo, `steps x d_xi`.
    pub fn behavioral_states(&self, demo: &Demo, scale: f64) -> Vec<f32> {
        let (dq, dv) = (self.d_q, self.d_v());
        let mut out = Vec::with_capacity(demo.steps * (dq + dv));
        for t in 0..demo.steps {
            out.extend_from_slice(&demo.actions[t * dq..(t + 1) * dq]);
            out.extend(
                demo.visual[t * dv..(t + 1) * dv]
                    .iter()
                    .map(|&v| v * scale as f32),
            );
        }
        out
    }

    /// Every window of `horizon + 1` consecutive states inside one demo:
    /// `(count, data)` with data `count x (H+1) x d_xi`.
    pub fn windows(&self, scale: f64, horizon: usize) -> (usize, Vec<f32>) {
        let d_xi = self.d_xi();
        let len = horizon + 1;
        let mut data = Vec::new();
        let mut count = 0;
        for demo in &self.demos {
            if demo.steps < len {
                continue;
            }
            let xi = self.behavioral_states(demo, scale);
            for start in 0..=demo.steps - len {
                data.extend_from_slice(&xi[start * d_xi..(start + len) * d_xi]);
                count += 1;
            }
        }
        (count, data)
    }
}

fn norm(v: &[f32]) -> f64 {
    v.iter()
        .map(|&x| f64::from(x) * f64::from(x))
        .sum::<f64>()
        .sqrt()
}

/// Windows as a tensor `[n, H+1, d_xi]`, in a seeded order, split into batches.
pub fn batches(
    windows: &[f32],
    count: usize,
    len: usize,
    d_xi: usize,
    batch_size: usize,
    rng: &mut Rng,
) -> Result<Vec<Tensor>, ModelError> {
    let all = Tensor::from_slice(windows, (count, len, d_xi), &Device::Cpu)?;
    let mut order: Vec<u32> = (0..count as u32).collect();
    crate::features::flow::shuffle(&mut order, rng);
    let mut out = Vec::new();
    for chunk in order.chunks(batch_size.max(1)) {
        let idx = Tensor::from_slice(chunk, chunk.len(), &Device::Cpu)?;
        out.push(all.index_select(&idx, 0)?.to_dtype(DType::F32)?);
    }
    Ok(out)
}
