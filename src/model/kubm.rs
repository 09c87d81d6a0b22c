//! The K-UBM itself: a lifting MLP `g`, the state-inclusive latent
//! `z = [xi, g(xi)]`, a square Koopman matrix `K` with `z_{t+1} = K z_t`, and the
//! multi-step coherence loss `mean_t sum_{l=1..H} ||K^l z_t - z_{t+l}||^2`.

use candle_core::{DType, Device, Tensor};
use candle_nn::{Linear, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::features::init;
use crate::rng::Rng;

/// Model shape and training recipe; defaults are the paper's, except that K
/// is chosen after training (`koopman_refit`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KubmConfig {
    /// Hidden layer widths of the lifting MLP.
    pub hidden: Vec<usize>,
    /// Output size of the lifting MLP.
    pub lift_dim: usize,
    /// Prediction horizon H of the multi-step loss.
    pub horizon: usize,
    pub lr_lift: f64,
    pub lr_koopman: f64,
    /// Use `lr_koopman` for K (otherwise K learns at `lr_lift`).
    pub separate_koopman_lr: bool,
    /// Start K at the identity (otherwise PyTorch's nn.Linear default).
    pub identity_init: bool,
    /// Clip the global gradient norm over lift and K to this value; 0 turns it off.
    pub clip_grad_norm: f64,
    /// Detach the targets z_{t+l} (the paper trains through them).
    pub stop_gradient_targets: bool,
    pub epochs: usize,
    pub batch_size: usize,
    /// After every epoch, move K's eigenvalues of modulus above this onto the
    /// circle of this radius ([`super::stable`]); 0 turns it off (the paper).
    pub koopman_max_radius: f64,
    /// Keep the weights of the epoch with the lowest validation loss instead
    /// of the last epoch's (the paper keeps the last).
    pub keep_best_val: bool,
    /// Weight of the action coordinates (the first `d_q` of `z`) in the loss;
    /// every other coordinate counts once. 1 is the paper's loss, where the
    /// few action coordinates are a small part of `d_z`.
    pub action_weight: f64,
    /// Weigh each action coordinate's error by the mean variance of the
    /// action coordinates over its own variance in the training windows (times
    /// `action_weight`), so a joint that moves little (a base in metres beside
    /// fingers in radians) counts as much as one that moves a lot. Off: the
    /// paper's loss.
    pub standardize_actions: bool,
    /// After training, choose K for the trained lift ([`super::refit`]):
    /// `"off"` (or `false`) keeps the jointly trained K, the paper's recipe;
    /// `"on"` (or `true`) replaces it by the one-step least-squares K over
    /// the train demos' latent states (what `kubm refit-koopman` does), at the
    /// ridge of `koopman_refit_ridges` that predicts the held-out train demos
    /// best; `"validated"` (the default) does the same but keeps the trained
    /// K when it predicts them better.
    pub koopman_refit: RefitMode,
    /// The ridges the least-squares K is fitted with, scored on every fifth
    /// train demo held out of the fit.
    pub koopman_refit_ridges: Vec<f64>,
}

/// What training does with K once the lift is trained (`kubm.koopman_refit`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RefitMode {
    /// The jointly trained K (the paper).
    Off,
    /// The least-squares K on the trained lift.
    On,
    /// Whichever of the two predicts held-out train demos better.
    Validated,
}

impl<'de> Deserialize<'de> for RefitMode {
    /// `"off"`, `"on"`, `"validated"`, or the booleans earlier configs wrote
    /// (`false`: off, `true`: on).
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = RefitMode;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("\"off\", \"on\", \"validated\", true or false")
            }
            fn visit_bool<E: serde::de::Error>(self, v: bool) -> Result<RefitMode, E> {
                Ok(if v { RefitMode::On } else { RefitMode::Off })
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<RefitMode, E> {
                match v {
                    "off" => Ok(RefitMode::Off),
                    "on" => Ok(RefitMode::On),
                    "validated" => Ok(RefitMode::Validated),
                    _ => Err(E::invalid_value(serde::de::Unexpected::Str(v), &self)),
                }
            }
        }
        d.deserialize_any(Visitor)
    }
}

impl Default for KubmConfig {
    fn default() -> Self {
        Self {
            hidden: vec![128, 256],
            lift_dim: 256,
            horizon: 15,
            lr_lift: 5e-4,
            lr_koopman: 5e-5,
            separate_koopman_lr: true,
            identity_init: true,
            clip_grad_norm: 1.0,
            stop_gradient_targets: false,
            epochs: 200,
            batch_size: 128,
            koopman_max_radius: 0.0,
            keep_best_val: false,
            action_weight: 1.0,
            standardize_actions: false,
            koopman_refit: RefitMode::Validated,
            koopman_refit_ridges: super::refit::DEFAULT_RIDGES.to_vec(),
        }
    }
}

impl KubmConfig {
    pub fn d_z(&self, d_xi: usize) -> usize {
        d_xi + self.lift_dim
    }

    /// Names of the lifting layers: `lift.0`, `lift.2`, ... as in a PyTorch
    /// `nn.Sequential` with ReLUs between the linear layers.
    pub fn layer_names(&self) -> Vec<String> {
        (0..=self.hidden.len())
            .map(|i| format!("lift.{}", 2 * i))
            .collect()
    }

    /// `(fan_in, fan_out)` of every lifting layer.
    pub fn layer_dims(&self, d_xi: usize) -> Vec<(usize, usize)> {
        let mut dims = Vec::new();
        let mut fan_in = d_xi;
        for &h in self.hidden.iter().chain(std::iter::once(&self.lift_dim)) {
            dims.push((fan_in, h));
            fan_in = h;
        }
        dims
    }
}

/// Tensor name of the Koopman matrix.
pub const KOOPMAN_NAME: &str = "koopman.weight";

/// The lifting network and Koopman matrix.
pub struct Kubm {
    layers: Vec<Linear>,
    koopman: Tensor,
    d_xi: usize,
    /// Per-coordinate weights of the loss (`[d_z]`); `None`: all 1.
    loss_weights: Option<Tensor>,
}

impl Kubm {
    /// Seeded initial weights: PyTorch's nn.Linear default for the lift; K the
    /// identity (or nn.Linear's default when `identity_init` is off).
    pub fn init(d_xi: usize, cfg: &KubmConfig, seed: u64) -> candle_core::Result<VarMap> {
        let map = VarMap::new();
        let mut rng = Rng::derive(seed, 0x4B55_424D);
        for (name, (fan_in, fan_out)) in cfg.layer_names().iter().zip(cfg.layer_dims(d_xi)) {
            init::torch_default(&map, name, &[fan_out, fan_in], fan_out, fan_in, &mut rng)?;
        }
        let d_z = cfg.d_z(d_xi);
        if cfg.identity_init {
            init::insert(
                &map,
                KOOPMAN_NAME,
                Tensor::eye(d_z, DType::F32, &Device::Cpu)?,
            )?;
        } else {
            init::uniform(
                &map,
                KOOPMAN_NAME,
                &[d_z, d_z],
                1.0 / (d_z as f64).sqrt(),
                &mut rng,
            )?;
        }
        Ok(map)
    }

    pub fn new(d_xi: usize, cfg: &KubmConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let mut layers = Vec::new();
        for (name, (fan_in, fan_out)) in cfg.layer_names().iter().zip(cfg.layer_dims(d_xi)) {
            layers.push(candle_nn::linear(fan_in, fan_out, vb.pp(name))?);
        }
        let d_z = cfg.d_z(d_xi);
        let koopman = vb.get((d_z, d_z), KOOPMAN_NAME)?;
        Ok(Self {
            layers,
            koopman,
            d_xi,
            loss_weights: None,
        })
    }

    /// Weighs the first `d_q` latent coordinates (the actions) by
    /// `action_weight` in the loss ([`KubmConfig::action_weight`]).
    pub fn with_action_weight(self, d_q: usize, action_weight: f64) -> candle_core::Result<Self> {
        self.with_action_weights(&vec![action_weight; d_q])
    }

    /// Weighs latent coordinate `j < weights.len()` (an action) by
    /// `weights[j]` in the loss; every other coordinate counts once.
    pub fn with_action_weights(mut self, weights: &[f64]) -> candle_core::Result<Self> {
        let d_z = self.koopman.dim(0)?;
        self.loss_weights = if weights.iter().all(|&w| w == 1.0) {
            None
        } else {
            let w: Vec<f32> = (0..d_z)
                .map(|i| weights.get(i).map_or(1.0, |&w| w as f32))
                .collect();
            Some(Tensor::from_vec(w, d_z, &Device::Cpu)?)
        };
        Ok(self)
    }

    pub fn koopman(&self) -> &Tensor {
        &self.koopman
    }

    /// `g(xi)`: `[N, d_xi]` to `[N, lift_dim]`. Each layer is one fused
    /// linear(+ReLU) operation with a hand-written backward pass.
    pub fn lift(&self, xi: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = xi.clone();
        for (i, l) in self.layers.iter().enumerate() {
            let relu = i + 1 < self.layers.len();
            x = match l.bias() {
                Some(b) => super::fused::linear(&x, l.weight(), b, relu)?,
                None => {
                    let y = x.matmul(&l.weight().t()?)?;
                    if relu { y.relu()? } else { y }
                }
            };
        }
        Ok(x)
    }

    /// `z = [xi, g(xi)]`: `[N, d_xi]` to `[N, d_z]`.
    pub fn latent(&self, xi: &Tensor) -> candle_core::Result<Tensor> {
        Tensor::cat(&[xi, &self.lift(xi)?], 1)
    }

    /// The multi-step loss over windows `[B, H+1, d_xi]`: the mean over windows
    /// of the sum over steps l = 1..H and latent coordinates of the squared error.
    pub fn loss(
        &self,
        windows: &Tensor,
        stop_gradient_targets: bool,
    ) -> candle_core::Result<Tensor> {
        let (b, len, d) = windows.dims3()?;
        debug_assert_eq!(d, self.d_xi);
        // Time-major latents [len, B, d_z], so each step's slice is contiguous.
        let z = self
            .latent(&windows.reshape((b * len, d))?)?
            .reshape((b, len, ()))?
            .transpose(0, 1)?
            .contiguous()?;
        z.apply_op2(
            &self.koopman,
            super::fused::MultiStepLoss::weighted(stop_gradient_targets, self.loss_weights.clone()),
        )
    }
}
