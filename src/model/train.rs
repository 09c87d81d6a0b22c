//! Training: the flow autoencoder first, then the lift and K together with two
//! Adam optimisers (separate learning rates), global gradient-norm clipping,
//! validation on held-out demos, and a stop on divergence that keeps the last
//! good weights.

use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use super::ModelError;
use super::dataset::{DemoSet, FeatureSource, batches};
use super::kubm::{KOOPMAN_NAME, Kubm, KubmConfig, RefitMode};
use super::refit::KoopmanSelection;
use super::step::{Trainer, variable};
use crate::features::flow::{
    FlowAeConfig, FlowAeEpoch, FlowAutoencoder, GRID_LEN, mean_grid_mse, train_flow_ae,
};
use crate::recording::Episode;
use crate::rng::Rng;

/// Everything `kubm train` reads from its TOML config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub seed: u64,
    pub features: FeatureSource,
    pub flow_ae: FlowAeConfig,
    pub kubm: KubmConfig,
}

/// The largest layer width (hidden layers, lift output, autoencoder channels)
/// a config may ask for: bounds what training allocates before it allocates.
pub const MAX_WIDTH: usize = 16_384;

impl TrainConfig {
    /// Every value usable before anything is allocated or trained: at least
    /// one epoch and one sample per batch, widths from 1 to [`MAX_WIDTH`],
    /// learning rates finite and above 0, a decay in (0, 1], a clipping norm
    /// finite and >= 0 (0 turns clipping off). The error names the key as
    /// `train.toml` spells it.
    pub fn validate(&self) -> Result<(), String> {
        let k = &self.kubm;
        let count = |key: &str, v: usize, max: usize| {
            if (1..=max).contains(&v) {
                Ok(())
            } else {
                Err(format!("{key} = {v}: expected 1 to {max}"))
            }
        };
        let rate = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("{key} = {v}: expected a finite number above 0"))
            }
        };
        count("kubm.epochs", k.epochs, 1_000_000)?;
        count("kubm.batch_size", k.batch_size, 1 << 20)?;
        count("kubm.horizon", k.horizon, 10_000)?;
        count("kubm.lift_dim", k.lift_dim, MAX_WIDTH)?;
        if k.hidden.len() > 16 {
            return Err(format!(
                "kubm.hidden: {} layers: expected at most 16",
                k.hidden.len()
            ));
        }
        for &h in &k.hidden {
            count("kubm.hidden", h, MAX_WIDTH)?;
        }
        rate("kubm.lr_lift", k.lr_lift)?;
        rate("kubm.lr_koopman", k.lr_koopman)?;
        if !(k.action_weight.is_finite() && k.action_weight > 0.0 && k.action_weight <= 1e6) {
            return Err(format!(
                "kubm.action_weight = {}: expected a number above 0 and at most 1e6 (1: the paper's loss)",
                k.action_weight
            ));
        }
        if !(k.koopman_max_radius.is_finite() && k.koopman_max_radius >= 0.0) {
            return Err(format!(
                "kubm.koopman_max_radius = {}: expected a finite number >= 0 (0 turns it off)",
                k.koopman_max_radius
            ));
        }
        if k.koopman_refit != RefitMode::Off {
            if k.koopman_refit_ridges.is_empty() || k.koopman_refit_ridges.len() > 64 {
                return Err(format!(
                    "kubm.koopman_refit_ridges: {} values: expected 1 to 64 ridges",
                    k.koopman_refit_ridges.len()
                ));
            }
            if let Some(r) = k
                .koopman_refit_ridges
                .iter()
                .find(|r| !(r.is_finite() && **r >= 0.0))
            {
                return Err(format!(
                    "kubm.koopman_refit_ridges: {r}: expected finite numbers >= 0"
                ));
            }
        }
        if !(k.clip_grad_norm.is_finite() && k.clip_grad_norm >= 0.0) {
            return Err(format!(
                "kubm.clip_grad_norm = {}: expected a finite number >= 0 (0 turns clipping off)",
                k.clip_grad_norm
            ));
        }
        if self.features == FeatureSource::Flow {
            let f = &self.flow_ae;
            count("flow_ae.epochs", f.epochs, 1_000_000)?;
            count("flow_ae.batch_size", f.batch_size, 1 << 20)?;
            count("flow_ae.hidden_channels", f.hidden_channels, MAX_WIDTH)?;
            rate("flow_ae.lr", f.lr)?;
            if !(f.lr_decay.is_finite() && f.lr_decay > 0.0 && f.lr_decay <= 1.0) {
                return Err(format!(
                    "flow_ae.lr_decay = {}: expected a number in (0, 1]",
                    f.lr_decay
                ));
            }
        }
        Ok(())
    }
}

/// One K-UBM epoch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct KubmEpoch {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_loss: Option<f64>,
    pub spectral_radius: f64,
    pub secs: f64,
}

/// Progress reported while training.
#[derive(Debug, Clone, Copy)]
pub enum TrainEvent<'a> {
    FlowAe(&'a FlowAeEpoch),
    Kubm(&'a KubmEpoch),
}

/// A trained model (or the last good one, when training diverged).
pub struct TrainOutcome {
    pub config: TrainConfig,
    pub flow_ae: Option<VarMap>,
    pub kubm: VarMap,
    pub d_q: usize,
    pub d_feat: usize,
    pub d_goal: usize,
    pub scale: f64,
    pub flow_log: Vec<FlowAeEpoch>,
    /// The flow autoencoder's baseline: the loss of reconstructing every
    /// frame as the mean frame (its final loss is below it).
    pub flow_baseline_mse: Option<f64>,
    pub log: Vec<KubmEpoch>,
    /// Set when training stopped early: the epoch and loss that diverged.
    pub diverged: Option<(usize, f64)>,
    /// The entry of `log` whose weights were kept, when not the last
    /// (`keep_best_val`).
    pub selected: Option<usize>,
    /// How K was chosen after training (`kubm.koopman_refit`), and the
    /// number of state pairs of the least-squares K when it replaced the
    /// trained one.
    pub koopman_selection: Option<KoopmanSelection>,
    pub koopman_refit_pairs: Option<usize>,
}

/// Largest modulus among the eigenvalues of K.
pub fn spectral_radius(k: &Tensor) -> Result<f64, ModelError> {
    Ok(eigenvalues(k)?.iter().map(|c| c.norm()).fold(0.0, f64::max))
}

/// The eigenvalues of a square matrix tensor (faer, in f64).
pub fn eigenvalues(k: &Tensor) -> Result<Vec<faer::c64>, ModelError> {
    let (n, m) = k.dims2()?;
    if n != m {
        return Err(ModelError::Config(format!("K is {n} x {m}, not square")));
    }
    let data = k.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    let mat = faer::Mat::<f64>::from_fn(n, n, |i, j| data[i * n + j]);
    mat.eigenvalues()
        .map_err(|e| ModelError::Config(format!("eigenvalues of K did not converge: {e:?}")))
}

fn snapshot(map: &VarMap) -> Result<HashMap<String, Tensor>, ModelError> {
    let data = map
        .data()
        .lock()
        .map_err(|_| ModelError::Config("variable map lock poisoned".into()))?;
    let mut out = HashMap::new();
    for (k, v) in data.iter() {
        out.insert(k.clone(), v.as_tensor().copy()?);
    }
    Ok(out)
}

fn restore(map: &VarMap, snap: &HashMap<String, Tensor>) -> Result<(), ModelError> {
    let data = map
        .data()
        .lock()
        .map_err(|_| ModelError::Config("variable map lock poisoned".into()))?;
    for (k, v) in data.iter() {
        if let Some(t) = snap.get(k) {
            v.set(t)?;
        }
    }
    Ok(())
}

/// Clips the global L2 norm of the gradients of `vars` to `max_norm` (as
/// PyTorch's `clip_grad_norm_`). Returns the norm before clipping.
pub fn clip_grad_norm(
    grads: &mut candle_core::backprop::GradStore,
    vars: &[Var],
    max_norm: f64,
) -> Result<f64, ModelError> {
    let mut sq = 0.0f64;
    for v in vars {
        if let Some(g) = grads.get(v) {
            sq += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
        }
    }
    let norm = sq.sqrt();
    if max_norm > 0.0 && norm > max_norm {
        let factor = max_norm / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.get(v) {
                let scaled = (g * factor)?;
                grads.insert(v, scaled);
            }
        }
    }
    Ok(norm)
}

fn mean_loss(model: &Kubm, batches: &[Tensor], stop_grad: bool) -> Result<f64, ModelError> {
    let (mut sum, mut n) = (0.0, 0usize);
    for b in batches {
        let count = b.dim(0)?;
        sum += f64::from(model.loss(b, stop_grad)?.to_scalar::<f32>()?) * count as f64;
        n += count;
    }
    Ok(if n == 0 { f64::NAN } else { sum / n as f64 })
}

/// Trains the flow autoencoder (flow features) and the K-UBM on `train`,
/// validating on `val` (may be empty).
pub fn train(
    train: &[&Episode],
    val: &[&Episode],
    cfg: &TrainConfig,
    mut progress: impl FnMut(TrainEvent<'_>),
) -> Result<TrainOutcome, ModelError> {
    cfg.validate().map_err(ModelError::Config)?;
    let kcfg = &cfg.kubm;
    // 1. Flow autoencoder, checked against the mean frame.
    let mut flow_baseline = None;
    let (flow_map, flow_log) = match cfg.features {
        FeatureSource::Flow => {
            let (mut grids, mut weights) = (Vec::new(), Vec::new());
            for (i, ep) in train.iter().enumerate() {
                grids.extend(super::dataset::episode_grids(ep, i)?);
                if cfg.flow_ae.mask_hidden {
                    weights.extend(super::dataset::episode_visibility(ep, i)?);
                }
            }
            debug_assert_eq!(grids.len() % GRID_LEN, 0);
            let weights = cfg.flow_ae.mask_hidden.then_some(weights.as_slice());
            let (map, log) = train_flow_ae(&grids, weights, &cfg.flow_ae, cfg.seed, |e| {
                progress(TrainEvent::FlowAe(e))
            })?;
            let baseline = mean_grid_mse(&grids, weights);
            if let Some(last) = log.last()
                && cfg.flow_ae.must_beat_mean_frame
                && last.loss >= baseline
            {
                return Err(ModelError::Config(format!(
                    "the flow autoencoder did not learn: its final loss {:.3e} is no better than \
                     replacing every frame by the mean frame ({baseline:.3e}); \
                     try more flow_ae.epochs, a smaller flow_ae.batch_size or a higher flow_ae.lr \
                     (flow_ae.must_beat_mean_frame = false keeps it anyway)",
                    last.loss
                )));
            }
            flow_baseline = Some(baseline);
            (Some(map), log)
        }
        FeatureSource::External => (None, Vec::new()),
    };
    let ae = match &flow_map {
        Some(m) => Some(FlowAutoencoder::new(
            &cfg.flow_ae,
            VarBuilder::from_varmap(m, DType::F32, &Device::Cpu),
        )?),
        None => None,
    };

    // 2. Behavioral states, scale, windows.
    let train_set = DemoSet::from_episodes(train, cfg.features, ae.as_ref())?;
    let scale = train_set.scale();
    let d_xi = train_set.d_xi();
    let len = kcfg.horizon + 1;
    let (count, windows) = train_set.windows(scale, kcfg.horizon);
    if count == 0 {
        return Err(ModelError::Data(format!(
            "no training window of {len} steps: every demo is shorter than horizon + 1"
        )));
    }
    let val_set = if val.is_empty() {
        None
    } else {
        let val_set = DemoSet::from_episodes(val, cfg.features, ae.as_ref())?;
        if val_set.d_xi() != d_xi {
            return Err(ModelError::Data(
                "validation demos have other dimensions than the training demos".into(),
            ));
        }
        Some(val_set)
    };
    let val_batches = match &val_set {
        None => Vec::new(),
        Some(val_set) => {
            let (vc, vw) = val_set.windows(scale, kcfg.horizon);
            if vc == 0 {
                Vec::new()
            } else {
                batches(&vw, vc, len, d_xi, 1024, &mut Rng::new(0))?
            }
        }
    };

    // 3. Lift and K.
    let train_windows = Windows {
        values: &windows,
        count,
        d_xi,
        d_q: train_set.d_q,
    };
    let fit = fit_kubm(train_windows, &val_batches, kcfg, cfg.seed, |e| {
        progress(TrainEvent::Kubm(e))
    })?;
    let (koopman_selection, koopman_refit_pairs) =
        if kcfg.koopman_refit != RefitMode::Off && fit.diverged.is_none() {
            let (selection, pairs) =
                choose_koopman(&fit.map, &train_set, val_set.as_ref(), scale, kcfg)?;
            (Some(selection), pairs)
        } else {
            (None, None)
        };
    Ok(TrainOutcome {
        config: cfg.clone(),
        flow_ae: flow_map,
        kubm: fit.map,
        d_q: train_set.d_q,
        d_feat: train_set.d_feat,
        d_goal: train_set.d_goal,
        scale,
        flow_log,
        flow_baseline_mse: flow_baseline,
        log: fit.log,
        diverged: fit.diverged,
        selected: fit.selected,
        koopman_selection,
        koopman_refit_pairs,
    })
}

/// Chooses K for the trained lift in `map` among the least-squares Ks over
/// the latent states of `set`'s demos and, with `validated`, the trained K
/// ([`super::refit::select_koopman`]); puts the one kept in `map`. Returns the
/// selection and the least-squares fit's number of pairs when it was kept.
fn choose_koopman(
    map: &VarMap,
    set: &DemoSet,
    val: Option<&DemoSet>,
    scale: f64,
    kcfg: &KubmConfig,
) -> Result<(KoopmanSelection, Option<usize>), ModelError> {
    let d_xi = set.d_xi();
    let d_z = kcfg.d_z(d_xi);
    let model = Kubm::new(
        d_xi,
        kcfg,
        VarBuilder::from_varmap(map, DType::F32, &Device::Cpu),
    )?;
    let latents = |set: &DemoSet| -> Result<Vec<nalgebra::DMatrix<f64>>, ModelError> {
        let mut out = Vec::with_capacity(set.demos.len());
        for demo in &set.demos {
            let xi = set.behavioral_states(demo, scale);
            let n = xi.len() / d_xi.max(1);
            if n == 0 {
                continue;
            }
            let z = model
                .latent(&Tensor::from_slice(
                    &xi[..n * d_xi],
                    (n, d_xi),
                    &Device::Cpu,
                )?)?
                .to_dtype(DType::F64)?
                .flatten_all()?
                .to_vec1::<f64>()?;
            out.push(nalgebra::DMatrix::from_row_slice(n, d_z, &z));
        }
        Ok(out)
    };
    let train_latents = latents(set)?;
    let val_latents = match val {
        Some(v) => latents(v)?,
        None => Vec::new(),
    };
    let trained = if kcfg.koopman_refit == RefitMode::Validated {
        let k = model
            .koopman()
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        Some(nalgebra::DMatrix::from_row_slice(d_z, d_z, &k))
    } else {
        None
    };
    let (selection, refit) = super::refit::select_koopman(
        &train_latents,
        &val_latents,
        d_xi,
        trained.as_ref(),
        &kcfg.koopman_refit_ridges,
    )?;
    let Some((k, pairs)) = refit else {
        return Ok((selection, None));
    };
    let var = variable(map, KOOPMAN_NAME)?;
    var.set(&Tensor::from_vec(
        k.transpose().as_slice().to_vec(),
        (d_z, d_z),
        &Device::Cpu,
    )?)?;
    // The least-squares K keeps to the radius training kept to.
    if kcfg.koopman_max_radius > 0.0 && spectral_radius(var.as_tensor())? > kcfg.koopman_max_radius
    {
        project_koopman(&var, kcfg.koopman_max_radius)
            .map_err(|e| ModelError::Config(format!("koopman_max_radius after the refit: {e}")))?;
    }
    Ok((selection, Some(pairs)))
}

impl TrainOutcome {
    /// The log entry of the epoch whose weights were kept.
    pub fn kept_epoch(&self) -> Option<&KubmEpoch> {
        self.selected
            .and_then(|i| self.log.get(i))
            .or(self.log.last())
    }
}

/// K-UBM weights fitted on ready windows.
pub struct KubmFit {
    pub map: VarMap,
    pub log: Vec<KubmEpoch>,
    pub diverged: Option<(usize, f64)>,
    /// The entry of `log` whose weights were kept, when not the last.
    pub selected: Option<usize>,
}

/// The loss weight of each action coordinate: `action_weight`, and with
/// `standardize_actions` times the mean action variance over the coordinate's
/// own variance across every state of the windows (a constant coordinate keeps
/// the plain weight).
pub fn action_weights(windows: &[f32], d_xi: usize, d_q: usize, kcfg: &KubmConfig) -> Vec<f64> {
    let mut w = vec![kcfg.action_weight; d_q];
    if !kcfg.standardize_actions || d_q == 0 || d_xi < d_q {
        return w;
    }
    let (mut sum, mut sq, mut n) = (vec![0.0f64; d_q], vec![0.0f64; d_q], 0usize);
    for state in windows.chunks_exact(d_xi) {
        for j in 0..d_q {
            let v = f64::from(state[j]);
            sum[j] += v;
            sq[j] += v * v;
        }
        n += 1;
    }
    if n == 0 {
        return w;
    }
    let var: Vec<f64> = (0..d_q)
        .map(|j| (sq[j] / n as f64 - (sum[j] / n as f64).powi(2)).max(0.0))
        .collect();
    let mean = var.iter().sum::<f64>() / d_q as f64;
    for (wj, &v) in w.iter_mut().zip(&var) {
        if mean > 0.0 && v > 1e-12 * mean {
            *wj *= mean / v;
        }
    }
    w
}

/// Training windows: `count` windows of `horizon + 1` behavioural states of
/// `d_xi` values each, row-major; the first `d_q` values of a state are the action.
#[derive(Debug, Clone, Copy)]
pub struct Windows<'a> {
    pub values: &'a [f32],
    pub count: usize,
    pub d_xi: usize,
    pub d_q: usize,
}

/// Trains the lift and K on `windows`
/// (`values.len() == count * (horizon + 1) * d_xi`), validating on `val_batches`.
pub fn fit_kubm(
    windows: Windows<'_>,
    val_batches: &[Tensor],
    kcfg: &KubmConfig,
    seed: u64,
    mut on_epoch: impl FnMut(&KubmEpoch),
) -> Result<KubmFit, ModelError> {
    let Windows {
        values: windows,
        count,
        d_xi,
        d_q,
    } = windows;
    let len = kcfg.horizon + 1;
    if count == 0 || windows.len() != count * len * d_xi {
        return Err(ModelError::Data(format!(
            "{} window values, expected {count} windows of {len} x {d_xi}",
            windows.len()
        )));
    }
    let map = Kubm::init(d_xi, kcfg, seed)?;
    let model = Kubm::new(
        d_xi,
        kcfg,
        VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu),
    )?;
    let weights = action_weights(windows, d_xi, d_q, kcfg);
    let model = model.with_action_weights(&weights)?;
    let k_var = variable(&map, KOOPMAN_NAME)?;
    // The steps run on the trainer's own buffers; `map` gets the weights at
    // the end of every epoch, for validation, the eigenvalues and snapshots.
    // Buffers for the largest batch there is: a batch size above the window
    // count would size them for windows that do not exist.
    let sized = KubmConfig {
        batch_size: kcfg.batch_size.clamp(1, count),
        ..kcfg.clone()
    };
    let mut trainer = Trainer::new(
        &map,
        d_xi,
        &sized,
        &weights,
        candle_core::utils::get_num_threads(),
    )?;

    let mut rng = Rng::derive(seed, 0x7472_6169);
    let mut log = Vec::with_capacity(kcfg.epochs);
    let mut last_good = snapshot(&map)?;
    let mut diverged = None;
    let mut first_loss: Option<f64> = None;
    // The lowest validation loss so far: its log entry and weights.
    let mut best: Option<(usize, f64, HashMap<String, Tensor>)> = None;
    for epoch in 0..kcfg.epochs {
        let start = Instant::now();
        let mut sum = 0.0;
        let mut bad = None;
        let mut order: Vec<u32> = (0..count as u32).collect();
        crate::features::flow::shuffle(&mut order, &mut rng);
        for chunk in order.chunks(kcfg.batch_size.max(1)) {
            let value = trainer.step(windows, chunk)?;
            if !value.is_finite() {
                bad = Some(value);
                break;
            }
            sum += value * chunk.len() as f64;
        }
        trainer.write_to(&map)?;
        let train_loss = bad.unwrap_or(sum / count as f64);
        let limit = first_loss.map_or(f64::INFINITY, |f| 1e6 * f.max(1e-12));
        if bad.is_some() || !train_loss.is_finite() || train_loss > limit {
            restore(&map, &last_good)?;
            diverged = Some((epoch, train_loss));
            break;
        }
        first_loss.get_or_insert(train_loss);
        let val_loss = if val_batches.is_empty() {
            None
        } else {
            Some(mean_loss(&model, val_batches, kcfg.stop_gradient_targets)?)
        };
        let mut radius = spectral_radius(model.koopman())?;
        if kcfg.koopman_max_radius > 0.0 && radius > kcfg.koopman_max_radius {
            radius = project_koopman(&k_var, kcfg.koopman_max_radius).map_err(|e| {
                ModelError::Config(format!("epoch {}: koopman_max_radius: {e}", epoch + 1))
            })?;
            trainer.read_koopman(&map)?;
        }
        let e = KubmEpoch {
            epoch,
            train_loss,
            val_loss,
            spectral_radius: radius,
            secs: start.elapsed().as_secs_f64(),
        };
        on_epoch(&e);
        log.push(e);
        last_good = snapshot(&map)?;
        if kcfg.keep_best_val
            && let Some(v) = val_loss
            && best.as_ref().is_none_or(|(_, b, _)| v < *b)
        {
            best = Some((log.len() - 1, v, last_good.clone()));
        }
    }
    let selected = match best {
        Some((i, _, weights)) if i + 1 != log.len() => {
            restore(&map, &weights)?;
            Some(i)
        }
        _ => None,
    };
    Ok(KubmFit {
        map,
        log,
        diverged,
        selected,
    })
}

/// Moves K's eigenvalues outside `max_radius` onto that circle
/// ([`super::stable::project_radius`]); returns the new spectral radius.
fn project_koopman(k: &Var, max_radius: f64) -> Result<f64, ModelError> {
    let t = k.as_tensor();
    let (n, _) = t.dims2()?;
    let data = t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    let mat = nalgebra::DMatrix::from_row_slice(n, n, &data);
    let (projected, _) = super::stable::project_radius(&mat, max_radius)
        .ok_or_else(|| ModelError::Config("the Schur form of K did not converge".into()))?;
    let values: Vec<f32> = projected.transpose().iter().map(|&v| v as f32).collect();
    let new_k = Tensor::from_vec(values, (n, n), t.device())?.to_dtype(t.dtype())?;
    k.set(&new_k)?;
    spectral_radius(&new_k)
}
