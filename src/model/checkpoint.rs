//! Model folders: `flow_ae.safetensors` and `kubm.safetensors` with stable
//! tensor names, `model.json` with dimensions, scale, normalisation and the
//! training config, and the training logs as CSV. Every file is written to a
//! temporary file and renamed into place.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use super::ModelError;
use super::dataset::FeatureSource;
use super::kubm::{KOOPMAN_NAME, KubmConfig};
use super::train::{TrainConfig, TrainOutcome};
use crate::features::flow::FlowAeConfig;

pub const MODEL_JSON: &str = "model.json";
pub const KUBM_WEIGHTS: &str = "kubm.safetensors";
pub const FLOW_WEIGHTS: &str = "flow_ae.safetensors";
pub const TRAIN_LOG: &str = "train_log.csv";
pub const FLOW_LOG: &str = "flow_ae_log.csv";
/// Version of the model folder layout.
pub const MODEL_FORMAT: u32 = 1;

/// What `model.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelMeta {
    pub format: u32,
    pub kubm_version: String,
    pub seed: u64,
    pub features: FeatureSource,
    pub kubm: KubmConfig,
    pub flow_ae: Option<FlowAeConfig>,
    pub d_q: usize,
    pub d_feat: usize,
    pub d_goal: usize,
    pub d_xi: usize,
    pub d_z: usize,
    /// Visual features are multiplied by this before entering the model.
    pub scale: f64,
    /// Tracked points are divided by these to form the flow grid.
    pub image_width_px: Option<u32>,
    pub image_height_px: Option<u32>,
    pub joint_names: Vec<String>,
    pub task: String,
    pub dt_secs: f64,
    /// Recordings the model was trained on, and how it was trained.
    pub trained_on: Vec<String>,
    pub command: String,
    pub epochs_done: usize,
    /// Losses of the epoch whose weights were kept.
    pub final_train_loss: Option<f64>,
    pub final_val_loss: Option<f64>,
    /// The epoch whose weights were kept, when not the last (`keep_best_val`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selected_epoch: Option<usize>,
    /// The flow autoencoder's final loss, and that of reconstructing every
    /// frame as the mean frame (the baseline it beat).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flow_ae_final_mse: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flow_ae_baseline_mse: Option<f64>,
    /// Set when K was refitted by least squares on the trained lift
    /// (`kubm refit-koopman`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub koopman_refit: Option<KoopmanRefit>,
    /// How K was chosen among the trained and least-squares ones
    /// (`kubm.koopman_refit`), with each candidate's held-out error.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub koopman_selection: Option<super::refit::KoopmanSelection>,
}

/// How a model's K was refitted (`kubm refit-koopman`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KoopmanRefit {
    pub ridge: f64,
    /// Eigenvalues above this modulus were moved onto its circle after the fit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_radius: Option<f64>,
    /// State pairs of the fit.
    pub pairs: usize,
    /// Recordings whose train-split episodes it was fitted on.
    pub data: Vec<String>,
    /// The model folder whose lift it kept.
    pub from: String,
}

/// What kind of model a folder holds, told by the file that describes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelKind {
    /// `model.json`: a K-UBM (with its flow autoencoder).
    Kubm,
    /// `kodex.json`: the KODex baseline.
    Kodex,
    /// `reactive.json`: the reactive baseline.
    Reactive,
}

impl ModelKind {
    /// The kind of model in `dir`, or `None` when it holds none.
    pub fn detect(dir: &Path) -> Option<Self> {
        [
            (Self::Kubm, MODEL_JSON),
            (Self::Kodex, super::kodex::KODEX_JSON),
            (Self::Reactive, super::reactive::REACTIVE_JSON),
        ]
        .into_iter()
        .find(|(_, file)| dir.join(file).is_file())
        .map(|(kind, _)| kind)
    }
}

/// Where a model came from, for its `model.json`: the recordings it was
/// trained on and the command that trained it.
#[derive(Debug, Clone, Default)]
pub struct Provenance {
    pub trained_on: Vec<String>,
    pub command: String,
}

impl ModelMeta {
    /// The metadata of a freshly trained model: dimensions and scale from
    /// the outcome, joints, camera, task and rate from the first training
    /// episode, the config and where it came from.
    pub fn new(
        outcome: &TrainOutcome,
        cfg: &TrainConfig,
        first: &crate::recording::EpisodeMeta,
        provenance: Provenance,
    ) -> Self {
        let d_xi = outcome.d_q + outcome.d_feat + outcome.d_goal;
        let last = outcome.kept_epoch();
        let refit_data = provenance.trained_on.clone();
        Self {
            format: MODEL_FORMAT,
            kubm_version: env!("CARGO_PKG_VERSION").into(),
            seed: cfg.seed,
            features: cfg.features,
            kubm: cfg.kubm.clone(),
            flow_ae: (cfg.features == FeatureSource::Flow).then(|| cfg.flow_ae.clone()),
            d_q: outcome.d_q,
            d_feat: outcome.d_feat,
            d_goal: outcome.d_goal,
            d_xi,
            d_z: cfg.kubm.d_z(d_xi),
            scale: outcome.scale,
            image_width_px: first.camera.as_ref().map(|c| c.width_px),
            image_height_px: first.camera.as_ref().map(|c| c.height_px),
            joint_names: first.joints.iter().map(|j| j.name.clone()).collect(),
            task: first.task.clone(),
            dt_secs: first.dt_secs,
            trained_on: provenance.trained_on,
            command: provenance.command,
            epochs_done: outcome.log.len(),
            final_train_loss: last.map(|e| e.train_loss),
            final_val_loss: last.and_then(|e| e.val_loss),
            selected_epoch: outcome
                .selected
                .and_then(|i| outcome.log.get(i))
                .map(|e| e.epoch),
            flow_ae_final_mse: outcome.flow_log.last().map(|e| e.loss),
            flow_ae_baseline_mse: outcome.flow_baseline_mse,
            koopman_refit: outcome.koopman_refit_pairs.map(|pairs| KoopmanRefit {
                ridge: outcome
                    .koopman_selection
                    .as_ref()
                    .and_then(|s| s.kept_ridge)
                    .unwrap_or(super::refit::DEFAULT_RIDGE),
                max_radius: None,
                pairs,
                data: refit_data,
                from: "kubm train (kubm.koopman_refit)".into(),
            }),
            koopman_selection: outcome.koopman_selection.clone(),
        }
    }
}

pub(crate) fn io_err(path: &Path) -> impl Fn(std::io::Error) -> ModelError + '_ {
    move |source| ModelError::Io {
        path: path.to_path_buf(),
        cause: source,
    }
}

/// Writes `dir/name` whole or not at all (see [`crate::files`]).
pub(crate) fn write_text(dir: &Path, name: &str, text: &str) -> Result<(), ModelError> {
    let path = dir.join(name);
    crate::files::write_atomic(&path, text.as_bytes()).map_err(io_err(&path))
}

pub(crate) fn write_tensors(
    dir: &Path,
    name: &str,
    map: &candle_nn::VarMap,
) -> Result<(), ModelError> {
    let data = map
        .data()
        .lock()
        .map_err(|_| ModelError::Config("variable map lock poisoned".into()))?;
    let tensors: HashMap<String, Tensor> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    drop(data);
    write_safetensors(&dir.join(name), &tensors)
}

/// Writes named tensors as safetensors, whole or not at all.
pub(crate) fn write_safetensors(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
) -> Result<(), ModelError> {
    crate::files::write_atomic_path(
        path,
        |tmp| {
            candle_core::safetensors::save(tensors, tmp).map_err(|e| ModelError::Checkpoint {
                path: path.to_path_buf(),
                reason: e.to_string(),
            })
        },
        io_err(path),
    )
}

/// Writes `model.json` whole or not at all.
fn write_meta(dir: &Path, meta: &ModelMeta) -> Result<(), ModelError> {
    let json = serde_json::to_string_pretty(meta).map_err(|e| ModelError::Checkpoint {
        path: dir.join(MODEL_JSON),
        reason: e.to_string(),
    })?;
    write_text(dir, MODEL_JSON, &json)
}

/// Saves a trained model into `dir` (created if needed).
pub fn save_model(dir: &Path, out: &TrainOutcome, meta: &ModelMeta) -> Result<(), ModelError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    super::manifest::clean_stale_temporaries(dir);
    write_tensors(dir, KUBM_WEIGHTS, &out.kubm)?;
    if let Some(f) = &out.flow_ae {
        write_tensors(dir, FLOW_WEIGHTS, f)?;
        let mut csv = String::from("epoch,loss,lr\n");
        for e in &out.flow_log {
            csv.push_str(&format!("{},{},{}\n", e.epoch, e.loss, e.lr));
        }
        write_text(dir, FLOW_LOG, &csv)?;
    }
    let mut csv = String::from("epoch,train_loss,val_loss,spectral_radius,secs\n");
    for e in &out.log {
        let val = e.val_loss.map(|v| v.to_string()).unwrap_or_default();
        csv.push_str(&format!(
            "{},{},{},{},{:.3}\n",
            e.epoch, e.train_loss, val, e.spectral_radius, e.secs
        ));
    }
    write_text(dir, TRAIN_LOG, &csv)?;
    write_meta(dir, meta)?;
    let mut parts = vec![MODEL_JSON, KUBM_WEIGHTS];
    if out.flow_ae.is_some() {
        parts.push(FLOW_WEIGHTS);
    }
    super::manifest::write(dir, &parts)
}

/// The largest training log read back (a log of a million epochs is far
/// beyond any training run; a larger file is not a log).
pub const MAX_TRAIN_LOG_BYTES: u64 = 64 << 20;

/// Reads `dir/train_log.csv` back (`None`: the folder has no log, as a
/// model trained elsewhere may not). A malformed log is an error naming the
/// file, line and column.
pub fn read_train_log(dir: &Path) -> Result<Option<Vec<super::KubmEpoch>>, ModelError> {
    let path = dir.join(TRAIN_LOG);
    let size = match std::fs::metadata(&path) {
        Ok(m) => m.len(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io_err(&path)(e)),
    };
    check_train_log_size(&path, size)?;
    let text = std::fs::read(&path).map_err(io_err(&path))?;
    parse_train_log(&path, &text).map(Some)
}

/// [`read_train_log`] on a model folder's files from wherever they are.
pub fn read_train_log_files(
    files: &super::manifest::ModelFiles,
) -> Result<Option<Vec<super::KubmEpoch>>, ModelError> {
    let path = files.dir().join(TRAIN_LOG);
    match files {
        super::manifest::ModelFiles::Dir(dir) => read_train_log(dir),
        super::manifest::ModelFiles::Memory { .. } => match files.get(TRAIN_LOG)? {
            None => Ok(None),
            Some(bytes) => {
                check_train_log_size(&path, bytes.len() as u64)?;
                parse_train_log(&path, &bytes).map(Some)
            }
        },
    }
}

fn check_train_log_size(path: &Path, size: u64) -> Result<(), ModelError> {
    if size > MAX_TRAIN_LOG_BYTES {
        return Err(ModelError::Checkpoint {
            path: path.to_path_buf(),
            reason: format!(
                "{size} bytes: expected a training log of at most {MAX_TRAIN_LOG_BYTES}"
            ),
        });
    }
    Ok(())
}

/// Parses a training log's bytes (`path` is named in errors).
fn parse_train_log(path: &Path, bytes: &[u8]) -> Result<Vec<super::KubmEpoch>, ModelError> {
    let bad = |reason: String| ModelError::Checkpoint {
        path: path.to_path_buf(),
        reason,
    };
    let text = std::str::from_utf8(bytes).map_err(|e| bad(format!("not UTF-8 text: {e}")))?;
    let mut lines = text.lines();
    const HEADER: &str = "epoch,train_loss,val_loss,spectral_radius,secs";
    match lines.next() {
        Some(h) if h.trim() == HEADER => {}
        other => {
            return Err(bad(format!(
                "line 1 is `{}`: expected the header `{HEADER}`",
                other.unwrap_or("")
            )));
        }
    }
    let mut out = Vec::new();
    for (i, line) in lines.enumerate() {
        let line_no = i + 2;
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').collect();
        if fields.len() != 5 {
            return Err(bad(format!(
                "line {line_no}: {} fields, expected 5",
                fields.len()
            )));
        }
        let number = |col: usize, name: &str| -> Result<f64, ModelError> {
            fields[col].trim().parse::<f64>().map_err(|_| {
                bad(format!(
                    "line {line_no}, {name}: `{}` is not a number",
                    fields[col]
                ))
            })
        };
        let epoch = fields[0].trim().parse::<usize>().map_err(|_| {
            bad(format!(
                "line {line_no}, epoch: `{}` is not a whole number",
                fields[0]
            ))
        })?;
        let val_loss = if fields[2].trim().is_empty() {
            None
        } else {
            Some(number(2, "val_loss")?)
        };
        out.push(super::KubmEpoch {
            epoch,
            train_loss: number(1, "train_loss")?,
            val_loss,
            spectral_radius: number(3, "spectral_radius")?,
            secs: number(4, "secs")?,
        });
    }
    Ok(out)
}

/// Writes `model` into `dir` with its Koopman matrix replaced by `k`
/// (`d_z x d_z`, `z_{t+1} = K z_t`) and `meta` as its description; the flow
/// autoencoder and the training logs are kept. Every file is written whole or
/// not at all, and the manifest last.
pub fn save_with_koopman(
    model: &LoadedModel,
    k: &nalgebra::DMatrix<f32>,
    meta: &ModelMeta,
    dir: &Path,
) -> Result<(), ModelError> {
    let d_z = meta.d_z;
    if k.nrows() != d_z || k.ncols() != d_z {
        return Err(ModelError::Data(format!(
            "K is {} x {}, the model's latent has {d_z} coordinates",
            k.nrows(),
            k.ncols()
        )));
    }
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    super::manifest::clean_stale_temporaries(dir);
    let mut kubm = model.kubm.clone();
    let rows: Vec<f32> = k.transpose().as_slice().to_vec();
    kubm.insert(
        KOOPMAN_NAME.to_string(),
        Tensor::from_vec(rows, (d_z, d_z), &Device::Cpu)?,
    );
    write_safetensors(&dir.join(KUBM_WEIGHTS), &kubm)?;
    let mut parts = vec![MODEL_JSON, KUBM_WEIGHTS];
    if let Some(f) = &model.flow_ae {
        write_safetensors(&dir.join(FLOW_WEIGHTS), f)?;
        parts.push(FLOW_WEIGHTS);
    }
    for log in [TRAIN_LOG, FLOW_LOG] {
        let src = model.dir.join(log);
        if src.exists() && model.dir != dir {
            let text = std::fs::read_to_string(&src).map_err(io_err(&src))?;
            write_text(dir, log, &text)?;
        }
    }
    write_meta(dir, meta)?;
    super::manifest::write(dir, &parts)
}

/// A model folder read back: metadata and named tensors (f32).
#[derive(Debug, Clone)]
pub struct LoadedModel {
    pub dir: PathBuf,
    pub meta: ModelMeta,
    pub kubm: HashMap<String, Tensor>,
    pub flow_ae: Option<HashMap<String, Tensor>>,
}

impl LoadedModel {
    /// A tensor's values, row-major.
    pub fn values(&self, name: &str) -> Result<Vec<f32>, ModelError> {
        let t = self
            .kubm
            .get(name)
            .or_else(|| self.flow_ae.as_ref().and_then(|f| f.get(name)))
            .ok_or_else(|| ModelError::Checkpoint {
                path: self.dir.clone(),
                reason: format!("missing tensor `{name}`"),
            })?;
        Ok(t.flatten_all()?.to_vec1::<f32>()?)
    }
}

/// The values of `model.json` that planning divides by or sizes with.
/// The largest dimension a model's description may give (joints, features,
/// goal, lifted state): far above any model, and small enough that sums and
/// products of dimensions cannot overflow.
pub const MAX_DIM: usize = 1 << 20;

/// Every named dimension from 0 to [`MAX_DIM`] (checked before any
/// arithmetic on them).
pub(crate) fn check_dims(dims: &[(&str, usize)]) -> Result<(), String> {
    match dims.iter().find(|(_, d)| *d > MAX_DIM) {
        Some((key, d)) => Err(format!("{key} {d}: expected at most {MAX_DIM}")),
        None => Ok(()),
    }
}

/// The feature scale every model kind multiplies its inputs by.
pub(crate) fn check_scale(scale: f64) -> Result<(), String> {
    if scale.is_finite() && scale > 0.0 && scale <= 1e6 {
        Ok(())
    } else {
        Err(format!(
            "scale {scale}: expected a number above 0 and at most 1e6"
        ))
    }
}

/// The control period and one name per joint, as every model kind records them.
pub(crate) fn check_rate_and_joints(
    dt_secs: f64,
    joint_names: &[String],
    d_q: usize,
) -> Result<(), String> {
    if !(dt_secs.is_finite() && dt_secs > 0.0) {
        return Err(format!(
            "dt_secs {dt_secs}: expected a number of seconds above 0"
        ));
    }
    if joint_names.len() != d_q {
        return Err(format!(
            "joint_names: {} names for d_q {d_q} joints",
            joint_names.len()
        ));
    }
    Ok(())
}

fn check_meta(meta: &ModelMeta) -> Result<(), String> {
    check_scale(meta.scale)?;
    for (key, v) in [
        ("image_width_px", meta.image_width_px),
        ("image_height_px", meta.image_height_px),
    ] {
        if let Some(px) = v
            && !(1..=65_536).contains(&px)
        {
            return Err(format!("{key} {px}: expected 1 to 65536 pixels"));
        }
    }
    check_rate_and_joints(meta.dt_secs, &meta.joint_names, meta.d_q)
}

/// Named tensors from safetensors `bytes` (read from `path`), as `dtype`:
/// floating-point weights only, and every value finite.
pub(crate) fn tensors_from(
    path: &Path,
    bytes: &[u8],
    dtype: DType,
) -> Result<HashMap<String, Tensor>, ModelError> {
    let bad = |reason: String| ModelError::Checkpoint {
        path: path.to_path_buf(),
        reason,
    };
    let map = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
        .map_err(|e| bad(format!("not a readable safetensors file: {e}")))?;
    let mut out = HashMap::with_capacity(map.len());
    for (name, t) in map {
        if !matches!(
            t.dtype(),
            DType::F16 | DType::BF16 | DType::F32 | DType::F64
        ) {
            return Err(bad(format!(
                "tensor `{name}` holds {:?}: expected floating-point weights (f32, f64, f16 or bf16)",
                t.dtype()
            )));
        }
        let t = t.to_dtype(dtype)?;
        let values = t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!(
                "tensor `{name}`: value {i} is {} (as {dtype:?}): expected finite weights",
                values[i]
            )));
        }
        out.insert(name, t);
    }
    Ok(out)
}

fn expect_shape(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    name: &str,
    shape: &[usize],
) -> Result<(), ModelError> {
    let t = tensors.get(name).ok_or_else(|| ModelError::Checkpoint {
        path: path.to_path_buf(),
        reason: format!("missing tensor `{name}`"),
    })?;
    if t.dims() != shape {
        return Err(ModelError::Checkpoint {
            path: path.to_path_buf(),
            reason: format!(
                "tensor `{name}` has shape {:?}, expected {shape:?}",
                t.dims()
            ),
        });
    }
    Ok(())
}

/// The tensor names and shapes a K-UBM with this config has.
pub fn kubm_shapes(cfg: &KubmConfig, d_xi: usize) -> Vec<(String, Vec<usize>)> {
    let mut out = Vec::new();
    for (name, (fan_in, fan_out)) in cfg.layer_names().into_iter().zip(cfg.layer_dims(d_xi)) {
        out.push((format!("{name}.weight"), vec![fan_out, fan_in]));
        out.push((format!("{name}.bias"), vec![fan_out]));
    }
    let d_z = cfg.d_z(d_xi);
    out.push((KOOPMAN_NAME.to_string(), vec![d_z, d_z]));
    out
}

/// The tensor names and shapes of the flow autoencoder.
pub fn flow_shapes(cfg: &FlowAeConfig) -> Vec<(String, Vec<usize>)> {
    let h = cfg.hidden_channels;
    [
        ("encoder.0", vec![h, 2, 4, 4], h),
        ("encoder.2", vec![2, h, 1, 1], 2),
        ("decoder.0", vec![2, h, 1, 1], h),
        ("decoder.2", vec![h, 2, 4, 4], 2),
    ]
    .into_iter()
    .flat_map(|(n, w, b)| [(format!("{n}.weight"), w), (format!("{n}.bias"), vec![b])])
    .collect()
}

/// Loads a model folder, checking every tensor's presence and shape.
pub fn load_model(dir: &Path) -> Result<LoadedModel, ModelError> {
    load_model_files(super::manifest::ModelFiles::Dir(dir.to_path_buf()))
}

/// [`load_model`] on a model folder's files from wherever they are.
pub fn load_model_files(files: super::manifest::ModelFiles) -> Result<LoadedModel, ModelError> {
    let parts = super::manifest::Parts::from_files(files)?;
    let dir = parts.files().dir().to_path_buf();
    let dir = dir.as_path();
    let meta_path = dir.join(MODEL_JSON);
    let text = parts.read_text(MODEL_JSON)?;
    let meta: ModelMeta = serde_json::from_str(&text).map_err(|e| ModelError::Checkpoint {
        path: meta_path.clone(),
        reason: e.to_string(),
    })?;
    if meta.format != MODEL_FORMAT {
        return Err(ModelError::Checkpoint {
            path: meta_path,
            reason: format!(
                "model format {}, this kubm reads {MODEL_FORMAT}",
                meta.format
            ),
        });
    }
    check_dims(&[
        ("d_q", meta.d_q),
        ("d_feat", meta.d_feat),
        ("d_goal", meta.d_goal),
        ("d_xi", meta.d_xi),
        ("d_z", meta.d_z),
        ("kubm.lift_dim", meta.kubm.lift_dim),
    ])
    .map_err(|reason| ModelError::Checkpoint {
        path: meta_path.clone(),
        reason,
    })?;
    if meta.d_xi != meta.d_q + meta.d_feat + meta.d_goal || meta.d_z != meta.kubm.d_z(meta.d_xi) {
        return Err(ModelError::Checkpoint {
            path: meta_path,
            reason: "inconsistent dimensions d_q, d_feat, d_goal, d_xi, d_z".into(),
        });
    }
    check_meta(&meta).map_err(|reason| ModelError::Checkpoint {
        path: meta_path.clone(),
        reason,
    })?;
    let kpath = dir.join(KUBM_WEIGHTS);
    let kubm = tensors_from(&kpath, &parts.read(KUBM_WEIGHTS)?, DType::F32)?;
    for (name, shape) in kubm_shapes(&meta.kubm, meta.d_xi) {
        expect_shape(&kpath, &kubm, &name, &shape)?;
    }
    let flow_ae = match (&meta.features, &meta.flow_ae) {
        (FeatureSource::Flow, Some(cfg)) => {
            let fpath = dir.join(FLOW_WEIGHTS);
            let f = tensors_from(&fpath, &parts.read(FLOW_WEIGHTS)?, DType::F32)?;
            for (name, shape) in flow_shapes(cfg) {
                expect_shape(&fpath, &f, &name, &shape)?;
            }
            Some(f)
        }
        _ => None,
    };
    Ok(LoadedModel {
        dir: dir.to_path_buf(),
        meta,
        kubm,
        flow_ae,
    })
}

impl TrainConfig {
    /// Reads a TOML training config; unknown keys are errors.
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        let text = std::fs::read_to_string(path).map_err(io_err(path))?;
        Self::from_toml(&text).map_err(|e| match e {
            ModelError::Config(reason) => ModelError::Checkpoint {
                path: path.to_path_buf(),
                reason,
            },
            e => e,
        })
    }

    /// Parses and checks a training config's text.
    pub fn from_toml(text: &str) -> Result<Self, ModelError> {
        let cfg: Self = toml::from_str(text).map_err(|e| ModelError::Config(e.to_string()))?;
        cfg.validate().map_err(ModelError::Config)?;
        Ok(cfg)
    }
}
