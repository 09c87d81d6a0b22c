//! The reactive baseline: a small network from the last two observations
//! (joints and visual feature, plus the goal) to a chunk of the next C joint
//! commands, as action-chunking policies do. It is trained here on the same
//! demonstrations as K-UBM so the closed-loop comparison is like for like; at
//! run time it is a plain `nalgebra` MLP.

use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Module, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use super::ModelError;
use super::checkpoint::{io_err, write_tensors, write_text};
use crate::features::flow::shuffle;
use crate::features::init;
use crate::rng::Rng;

pub const REACTIVE_JSON: &str = "reactive.json";
pub const REACTIVE_WEIGHTS: &str = "reactive.safetensors";

/// Network shape and training recipe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReactiveConfig {
    pub hidden: Vec<usize>,
    /// Commands predicted per query (the chunk size C).
    pub chunk: usize,
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
}

impl Default for ReactiveConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            chunk: 10,
            epochs: 300,
            batch_size: 256,
            lr: 1e-3,
        }
    }
}

impl ReactiveConfig {
    pub fn layer_names(&self) -> Vec<String> {
        (0..=self.hidden.len())
            .map(|i| format!("policy.{}", 2 * i))
            .collect()
    }
    pub fn layer_dims(&self, d_in: usize, d_out: usize) -> Vec<(usize, usize)> {
        let mut dims = Vec::new();
        let mut fan_in = d_in;
        for &h in &self.hidden {
            dims.push((fan_in, h));
            fan_in = h;
        }
        dims.push((fan_in, d_out));
        dims
    }
}

/// One demonstration for the reactive baseline (all row-major, unscaled).
#[derive(Debug, Clone, PartialEq)]
pub struct ReactiveDemo {
    pub steps: usize,
    /// `steps x d_q` measured joints.
    pub q: Vec<f32>,
    /// `steps x d_feat` visual features.
    pub feature: Vec<f32>,
    pub goal: Vec<f32>,
    /// `steps x d_q` commands.
    pub actions: Vec<f32>,
}

/// What the policy network was trained with; saved next to its weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReactiveMeta {
    pub format: u32,
    pub kubm_version: String,
    pub seed: u64,
    pub config: ReactiveConfig,
    pub d_q: usize,
    pub d_feat: usize,
    pub d_goal: usize,
    /// Input standardisation (`(x - mean) / std`), per input value.
    pub input_mean: Vec<f32>,
    pub input_std: Vec<f32>,
    /// Outputs are `(a_{t+k} - q_t) / output_std[joint]`.
    pub output_std: Vec<f32>,
    /// The K-UBM folder whose flow autoencoder gives the features.
    pub flow_model: Option<String>,
    pub joint_names: Vec<String>,
    pub dt_secs: f64,
    pub task: String,
    pub trained_on: Vec<String>,
    pub samples: usize,
    pub final_loss: f64,
}

impl ReactiveMeta {
    pub fn d_in(&self) -> usize {
        2 * (self.d_q + self.d_feat) + self.d_goal
    }
    pub fn d_out(&self) -> usize {
        self.config.chunk * self.d_q
    }
}

/// `[q_{t-1}, f_{t-1}, q_t, f_t, goal]`, the earlier step clamped to 0.
fn raw_input(d: &ReactiveDemo, d_q: usize, d_feat: usize, t: usize) -> Vec<f32> {
    let p = t.saturating_sub(1);
    let mut x = Vec::with_capacity(2 * (d_q + d_feat) + d.goal.len());
    for s in [p, t] {
        x.extend_from_slice(&d.q[s * d_q..(s + 1) * d_q]);
        x.extend_from_slice(&d.feature[s * d_feat..(s + 1) * d_feat]);
    }
    x.extend_from_slice(&d.goal);
    x
}

/// The chunk of commands after step `t`, relative to `q_t`, padded with the last command.
fn raw_target(d: &ReactiveDemo, d_q: usize, chunk: usize, t: usize) -> Vec<f32> {
    let mut y = Vec::with_capacity(chunk * d_q);
    for k in 0..chunk {
        let s = (t + k).min(d.steps - 1);
        for j in 0..d_q {
            y.push(d.actions[s * d_q + j] - d.q[t * d_q + j]);
        }
    }
    y
}

fn mean_std(rows: &[Vec<f32>], width: usize) -> (Vec<f32>, Vec<f32>) {
    let n = rows.len().max(1) as f64;
    let mut mean = vec![0.0f64; width];
    for r in rows {
        for (m, &v) in mean.iter_mut().zip(r) {
            *m += f64::from(v) / n;
        }
    }
    let mut var = vec![0.0f64; width];
    for r in rows {
        for ((s, &v), m) in var.iter_mut().zip(r).zip(&mean) {
            *s += (f64::from(v) - m).powi(2) / n;
        }
    }
    (
        mean.iter().map(|&m| m as f32).collect(),
        var.iter().map(|&v| (v.sqrt() as f32).max(1e-4)).collect(),
    )
}

/// The trained policy network and its normalisation.
pub struct ReactiveFit {
    pub weights: VarMap,
    pub input_mean: Vec<f32>,
    pub input_std: Vec<f32>,
    pub output_std: Vec<f32>,
    pub samples: usize,
    /// Mean training loss per epoch (standardised units).
    pub losses: Vec<f64>,
}

/// Trains the policy on every step of every demonstration.
pub fn fit_reactive(
    demos: &[ReactiveDemo],
    d_q: usize,
    d_feat: usize,
    cfg: &ReactiveConfig,
    seed: u64,
    mut progress: impl FnMut(usize, f64),
) -> Result<ReactiveFit, ModelError> {
    if cfg.chunk == 0 || cfg.batch_size == 0 {
        return Err(ModelError::Config(
            "reactive: chunk and batch size must be at least 1".into(),
        ));
    }
    let d_goal = demos.first().map_or(0, |d| d.goal.len());
    let mut xs = Vec::new();
    let mut ys = Vec::new();
    for (i, d) in demos.iter().enumerate() {
        let ok = d.steps > 0
            && d.q.len() == d.steps * d_q
            && d.actions.len() == d.steps * d_q
            && d.feature.len() == d.steps * d_feat
            && d.goal.len() == d_goal;
        if !ok {
            return Err(ModelError::Data(format!(
                "reactive: demo {i} has inconsistent sizes ({} steps, {d_q} joints, {d_feat} features, {d_goal} goal values expected)",
                d.steps
            )));
        }
        for t in 0..d.steps {
            xs.push(raw_input(d, d_q, d_feat, t));
            ys.push(raw_target(d, d_q, cfg.chunk, t));
        }
    }
    if xs.is_empty() {
        return Err(ModelError::Data("reactive: no demonstrations".into()));
    }
    let d_in = 2 * (d_q + d_feat) + d_goal;
    let d_out = cfg.chunk * d_q;
    let (input_mean, input_std) = mean_std(&xs, d_in);
    // One scale per joint over every chunk position.
    let mut per_joint = vec![0.0f64; d_q];
    for y in &ys {
        for (k, &v) in y.iter().enumerate() {
            per_joint[k % d_q] += f64::from(v).powi(2);
        }
    }
    let count = (ys.len() * cfg.chunk) as f64;
    let output_std: Vec<f32> = per_joint
        .iter()
        .map(|&s| ((s / count).sqrt() as f32).max(1e-4))
        .collect();
    let n = xs.len();
    let x_all: Vec<f32> = xs
        .iter()
        .flat_map(|x| {
            x.iter()
                .zip(input_mean.iter().zip(&input_std))
                .map(|(&v, (&m, &s))| (v - m) / s)
        })
        .collect();
    let y_all: Vec<f32> = ys
        .iter()
        .flat_map(|y| y.iter().enumerate().map(|(k, &v)| v / output_std[k % d_q]))
        .collect();
    let dev = Device::Cpu;
    let x_all = Tensor::from_vec(x_all, (n, d_in), &dev)?;
    let y_all = Tensor::from_vec(y_all, (n, d_out), &dev)?;

    let map = VarMap::new();
    let mut rng = Rng::derive(seed, 0x5245_4143);
    for (name, (fan_in, fan_out)) in cfg.layer_names().iter().zip(cfg.layer_dims(d_in, d_out)) {
        init::torch_default(&map, name, &[fan_out, fan_in], fan_out, fan_in, &mut rng)?;
    }
    let vb = VarBuilder::from_varmap(&map, DType::F32, &dev);
    let layers: Vec<candle_nn::Linear> = cfg
        .layer_names()
        .iter()
        .zip(cfg.layer_dims(d_in, d_out))
        .map(|(name, (i, o))| candle_nn::linear(i, o, vb.pp(name)))
        .collect::<candle_core::Result<_>>()?;
    let vars: Vec<Var> = map.all_vars();
    let mut opt = candle_nn::AdamW::new(
        vars,
        candle_nn::ParamsAdamW {
            lr: cfg.lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    use candle_nn::Optimizer;
    let mut order: Vec<u32> = (0..n as u32).collect();
    let mut losses = Vec::with_capacity(cfg.epochs);
    for epoch in 0..cfg.epochs {
        shuffle(&mut order, &mut rng);
        let (mut sum, mut batches) = (0.0f64, 0usize);
        for idx in order.chunks(cfg.batch_size) {
            let idx = Tensor::from_slice(idx, idx.len(), &dev)?;
            let mut h = x_all.index_select(&idx, 0)?;
            for (i, l) in layers.iter().enumerate() {
                h = l.forward(&h)?;
                if i + 1 < layers.len() {
                    h = h.relu()?;
                }
            }
            let loss = h.sub(&y_all.index_select(&idx, 0)?)?.sqr()?.mean_all()?;
            opt.backward_step(&loss)?;
            sum += f64::from(loss.to_scalar::<f32>()?);
            batches += 1;
        }
        let mean = sum / batches.max(1) as f64;
        if !mean.is_finite() {
            return Err(ModelError::Data(format!(
                "reactive: training diverged at epoch {} (loss {mean})",
                epoch + 1
            )));
        }
        losses.push(mean);
        progress(epoch + 1, mean);
    }
    Ok(ReactiveFit {
        weights: map,
        input_mean,
        input_std,
        output_std,
        samples: n,
        losses,
    })
}

/// Writes `reactive.safetensors` and `reactive.json` into `dir` (atomically).
pub fn save_reactive(dir: &Path, fit: &ReactiveFit, meta: &ReactiveMeta) -> Result<(), ModelError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    super::manifest::clean_stale_temporaries(dir);
    write_tensors(dir, REACTIVE_WEIGHTS, &fit.weights)?;
    let json = serde_json::to_string_pretty(meta).map_err(|e| ModelError::Checkpoint {
        path: dir.join(REACTIVE_JSON),
        reason: e.to_string(),
    })?;
    write_text(dir, REACTIVE_JSON, &json)?;
    super::manifest::write(dir, &[REACTIVE_JSON, REACTIVE_WEIGHTS])
}
