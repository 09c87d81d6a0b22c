//! Object flow features: 256 tracked points as a 2x16x16 grid, compressed to a
//! 128-d feature by the paper's convolutional autoencoder.
//!
//! Grid order: point k goes to row k / 16, column k % 16; channel 0 holds
//! x / image width, channel 1 holds y / image height, so targets are in [0, 1]
//! (the decoder ends in a ReLU).

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{
    Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig, Optimizer, VarBuilder, VarMap,
};
use serde::{Deserialize, Serialize};

use super::{FeatureError, init};
use crate::rng::Rng;

/// Points per frame the flow features expect.
pub const FLOW_POINTS: usize = 256;
/// Side of the point grid.
pub const GRID_SIDE: usize = 16;
/// Dimension of a flow feature (2 x 8 x 8).
pub const FLOW_FEATURE_DIM: usize = 128;
/// Values in one grid (2 x 16 x 16).
pub const GRID_LEN: usize = 2 * FLOW_POINTS;

/// The order in which to list `points` so the grid is spatially meaningful
/// (point k is cell `(k / 16, k % 16)`): rows of 16 along the set's longer
/// extent, each row sorted across it, so neighbouring cells hold neighbouring
/// points and the autoencoder's 4x4 convolutions see local patches. Returns
/// indices into `points`; ties keep their order.
pub fn grid_order(points: &[[f64; 2]]) -> Vec<usize> {
    let spread = |axis: usize| {
        let (lo, hi) = points
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p[axis]), hi.max(p[axis]))
            });
        hi - lo
    };
    let (rows, across) = if spread(0) >= spread(1) {
        (0, 1)
    } else {
        (1, 0)
    };
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| points[a][rows].total_cmp(&points[b][rows]));
    for row in order.chunks_mut(GRID_SIDE) {
        row.sort_by(|&a, &b| points[a][across].total_cmp(&points[b][across]));
    }
    order
}

/// Writes one frame's points into a normalised grid (`out.len() == 512`).
pub fn grid_from_points(points_px: &[[f32; 2]], width_px: f32, height_px: f32, out: &mut [f32]) {
    for (k, p) in points_px.iter().take(FLOW_POINTS).enumerate() {
        out[k] = p[0] / width_px;
        out[FLOW_POINTS + k] = p[1] / height_px;
    }
}

/// Reads points (pixels) back out of a grid.
pub fn points_from_grid(grid: &[f32], width_px: f32, height_px: f32) -> Vec<[f32; 2]> {
    (0..FLOW_POINTS)
        .map(|k| [grid[k] * width_px, grid[FLOW_POINTS + k] * height_px])
        .collect()
}

/// Autoencoder shape and training settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FlowAeConfig {
    pub hidden_channels: usize,
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    /// Learning rate multiplier per epoch (exponential decay).
    pub lr_decay: f64,
    /// Refuse a trained autoencoder whose loss is no better than replacing
    /// every frame by the mean frame (off only for throwaway models).
    pub must_beat_mean_frame: bool,
    /// Leave points the tracker marks hidden out of the loss (and out of the
    /// mean-frame baseline): for trackers that report a hidden point at a
    /// stale or made-up position, which is no target. Off: every point
    /// counts, as in the paper (kubm's simulator reports hidden points where
    /// they are).
    pub mask_hidden: bool,
    /// Start the decoder's output bias at each channel's mean value over the
    /// training grids instead of PyTorch's random draw, so no output starts
    /// below its ReLU (an output that does never learns: on some data and
    /// seeds the autoencoder then stays worse than the mean frame). On by
    /// default; off is the paper's initialisation.
    pub output_bias_from_data: bool,
}

impl Default for FlowAeConfig {
    fn default() -> Self {
        Self {
            hidden_channels: 8,
            epochs: 300,
            batch_size: 256,
            lr: 3e-3,
            lr_decay: 0.995,
            must_beat_mean_frame: true,
            mask_hidden: false,
            output_bias_from_data: true,
        }
    }
}

/// The flow autoencoder. Tensor names follow a PyTorch `nn.Sequential` for
/// encoder and decoder (`encoder.0` conv, `encoder.2` 1x1 conv, `decoder.0` 1x1
/// transposed conv, `decoder.2` transposed conv), so weights move between the two.
pub struct FlowAutoencoder {
    enc0: Conv2d,
    enc2: Conv2d,
    dec0: ConvTranspose2d,
    dec2: ConvTranspose2d,
}

const DOWN: Conv2dConfig = Conv2dConfig {
    padding: 1,
    stride: 2,
    dilation: 1,
    groups: 1,
    cudnn_fwd_algo: None,
};
const UP: ConvTranspose2dConfig = ConvTranspose2dConfig {
    padding: 1,
    output_padding: 0,
    stride: 2,
    dilation: 1,
};

impl FlowAutoencoder {
    pub fn new(cfg: &FlowAeConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let h = cfg.hidden_channels;
        let enc = vb.pp("encoder");
        let dec = vb.pp("decoder");
        Ok(Self {
            enc0: candle_nn::conv2d(2, h, 4, DOWN, enc.pp("0"))?,
            enc2: candle_nn::conv2d(h, 2, 1, Conv2dConfig::default(), enc.pp("2"))?,
            dec0: candle_nn::conv_transpose2d(
                2,
                h,
                1,
                ConvTranspose2dConfig::default(),
                dec.pp("0"),
            )?,
            dec2: candle_nn::conv_transpose2d(h, 2, 4, UP, dec.pp("2"))?,
        })
    }

    /// Seeded initial weights, as PyTorch would draw them.
    pub fn init(cfg: &FlowAeConfig, seed: u64) -> candle_core::Result<VarMap> {
        let map = VarMap::new();
        let mut rng = Rng::derive(seed, 0xAE);
        let h = cfg.hidden_channels;
        // Conv2d fan_in = in * k * k; ConvTranspose2d fan_in (PyTorch) = out * k * k.
        init::torch_default(&map, "encoder.0", &[h, 2, 4, 4], h, 2 * 16, &mut rng)?;
        init::torch_default(&map, "encoder.2", &[2, h, 1, 1], 2, h, &mut rng)?;
        init::torch_default(&map, "decoder.0", &[2, h, 1, 1], h, h, &mut rng)?;
        init::torch_default(&map, "decoder.2", &[h, 2, 4, 4], 2, 2 * 16, &mut rng)?;
        Ok(map)
    }

    /// Grids `[B, 2, 16, 16]` to features `[B, 128]`.
    pub fn encode(&self, grid: &Tensor) -> candle_core::Result<Tensor> {
        let x = self.enc0.forward(grid)?.relu()?;
        let z = self.enc2.forward(&x)?;
        z.flatten_from(1)
    }

    /// Features `[B, 128]` to grids `[B, 2, 16, 16]`.
    pub fn decode(&self, feature: &Tensor) -> candle_core::Result<Tensor> {
        let b = feature.dim(0)?;
        let z = feature.reshape((b, 2, GRID_SIDE / 2, GRID_SIDE / 2))?;
        let x = self.dec0.forward(&z)?.relu()?;
        self.dec2.forward(&x)?.relu()
    }

    pub fn reconstruct(&self, grid: &Tensor) -> candle_core::Result<Tensor> {
        self.decode(&self.encode(grid)?)
    }
}

/// One epoch of autoencoder training.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlowAeEpoch {
    pub epoch: usize,
    /// Mean squared error on normalised grids.
    pub loss: f64,
    pub lr: f64,
}

/// Trains the autoencoder on grids (`grids.len() == n * 512`), every frame on its
/// own, shuffled with `seed`. With `weights` (one per grid value, 1 for a
/// visible point and 0 for a hidden one), the loss is the mean squared error
/// over the weighted values only. Calls `progress` after each epoch.
pub fn train_flow_ae(
    grids: &[f32],
    weights: Option<&[f32]>,
    cfg: &FlowAeConfig,
    seed: u64,
    mut progress: impl FnMut(&FlowAeEpoch),
) -> Result<(VarMap, Vec<FlowAeEpoch>), FeatureError> {
    let n = grids.len() / GRID_LEN;
    if n == 0 {
        return Err(FeatureError::Config(
            "flow autoencoder: no frames to train on".into(),
        ));
    }
    if weights.is_some_and(|w| w.len() != grids.len()) {
        return Err(FeatureError::Config(
            "flow autoencoder: one weight per grid value is needed".into(),
        ));
    }
    if cfg.batch_size == 0 || cfg.epochs == 0 {
        return Err(FeatureError::Config(
            "flow autoencoder: epochs and batch_size must be positive".into(),
        ));
    }
    let map = FlowAutoencoder::init(cfg, seed)?;
    if cfg.output_bias_from_data {
        let mut sums = [0.0f64; 2];
        let mut counts = [0.0f64; 2];
        for (i, &v) in grids.iter().enumerate() {
            let c = (i % GRID_LEN) / FLOW_POINTS;
            let w = weights.map_or(1.0, |w| f64::from(w[i]));
            sums[c] += w * f64::from(v);
            counts[c] += w;
        }
        let means: Vec<f32> = (0..2)
            .map(|c| (sums[c] / counts[c].max(1.0)) as f32)
            .collect();
        let vars = map.data().lock().map_err(|_| {
            FeatureError::Config(
                "flow autoencoder: its variables are locked by a failed thread".into(),
            )
        })?;
        if let Some(bias) = vars.get("decoder.2.bias") {
            bias.set(&Tensor::from_slice(&means, 2, &Device::Cpu)?)?;
        }
    }
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    let model = FlowAutoencoder::new(cfg, vb)?;
    let params = candle_nn::ParamsAdamW {
        lr: cfg.lr,
        weight_decay: 0.0,
        ..Default::default()
    };
    let mut opt = candle_nn::AdamW::new(map.all_vars(), params)?;
    let all = Tensor::from_slice(grids, (n, 2, GRID_SIDE, GRID_SIDE), &Device::Cpu)?;
    let all_w = weights
        .map(|w| Tensor::from_slice(w, (n, 2, GRID_SIDE, GRID_SIDE), &Device::Cpu))
        .transpose()?;
    // Weight of each frame (its visible values, or all 512), summed once.
    let frame_weight: Vec<f64> = match weights {
        Some(w) => w
            .chunks_exact(GRID_LEN)
            .map(|f| f.iter().map(|&v| f64::from(v)).sum())
            .collect(),
        None => vec![GRID_LEN as f64; n],
    };
    let total_weight: f64 = frame_weight.iter().sum();
    let mut rng = Rng::derive(seed, 0xAE_5EED);
    let mut order: Vec<u32> = (0..n as u32).collect();
    let mut log = Vec::with_capacity(cfg.epochs);
    let mut lr = cfg.lr;
    for epoch in 0..cfg.epochs {
        shuffle(&mut order, &mut rng);
        let mut sum = 0.0;
        for batch in order.chunks(cfg.batch_size) {
            let idx = Tensor::from_slice(batch, batch.len(), &Device::Cpu)?;
            let x = all.index_select(&idx, 0)?;
            let sq = model.reconstruct(&x)?.sub(&x)?.sqr()?;
            let (loss, weight) = match &all_w {
                Some(w) => {
                    let weight: f64 = batch.iter().map(|&i| frame_weight[i as usize]).sum();
                    if weight == 0.0 {
                        continue; // every point of the batch hidden: nothing to learn
                    }
                    let w = w.index_select(&idx, 0)?;
                    (sq.mul(&w)?.sum_all()?.affine(1.0 / weight, 0.0)?, weight)
                }
                None => (sq.mean_all()?, (batch.len() * GRID_LEN) as f64),
            };
            opt.backward_step(&loss)?;
            sum += f64::from(loss.to_scalar::<f32>()?) * weight;
        }
        let e = FlowAeEpoch {
            epoch,
            loss: sum / total_weight.max(1.0),
            lr,
        };
        if !e.loss.is_finite() {
            return Err(FeatureError::Config(format!(
                "flow autoencoder diverged at epoch {epoch} (loss {}); lower flow_ae.lr",
                e.loss
            )));
        }
        progress(&e);
        log.push(e);
        lr *= cfg.lr_decay;
        opt.set_learning_rate(lr);
    }
    Ok((map, log))
}

/// The mean squared error of the plainest reconstruction: every frame replaced
/// by the mean grid over all frames (each point at its mean position). An
/// autoencoder that does not beat it has learnt nothing about the frames.
/// With `weights` (as for [`train_flow_ae`]) both the mean and the error are
/// over the weighted values only.
pub fn mean_grid_mse(grids: &[f32], weights: Option<&[f32]>) -> f64 {
    let w = |i: usize| weights.map_or(1.0, |w| f64::from(w[i]));
    let mut mean = vec![0.0f64; GRID_LEN];
    let mut count = vec![0.0f64; GRID_LEN];
    for (i, &v) in grids.iter().enumerate() {
        mean[i % GRID_LEN] += w(i) * f64::from(v);
        count[i % GRID_LEN] += w(i);
    }
    for (m, &c) in mean.iter_mut().zip(&count) {
        *m /= c.max(f64::MIN_POSITIVE);
    }
    let (mut sq, mut total) = (0.0, 0.0);
    for (i, &v) in grids.iter().enumerate() {
        sq += w(i) * (f64::from(v) - mean[i % GRID_LEN]).powi(2);
        total += w(i);
    }
    if total > 0.0 { sq / total } else { 0.0 }
}

/// Fisher-Yates shuffle with our generator.
pub fn shuffle<T>(v: &mut [T], rng: &mut Rng) {
    for i in (1..v.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        v.swap(i, j);
    }
}
