//! The KODex baseline: fixed polynomial (and trigonometric) lifts of the robot
//! state `x_h` and visual state `x_o`, and K by (ridge) least squares on
//! one-step pairs (EDMD). Lifts V1, V2, V3 follow the paper's appendix:
//!
//! - base: `[x_h, x_h^2, x_o, x_o^2]` (element-wise powers)
//! - V1: base, `x_o^3`, `{x_h,i x_h,j}_{i<j}`, `x_h^3`
//! - V2: base, `{x_h,i x_h,j}_{i<j}`, `x_h^3`
//! - V3: V2, `cos x_h`, `sin x_h`, `cos x_o`, `sin x_o`
//!
//! Every lift starts with `x_h` and then `x_h^2`, `x_o`, so actions and features
//! read straight out of the lifted state.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::ModelError;

/// Which polynomial basis to lift with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LiftVariant {
    V1,
    V2,
    V3,
}

impl LiftVariant {
    pub fn parse(s: &str) -> Option<Self> {
        match s.to_ascii_lowercase().as_str() {
            "v1" => Some(Self::V1),
            "v2" => Some(Self::V2),
            "v3" => Some(Self::V3),
            _ => None,
        }
    }

    /// Dimension of the lifted state.
    pub fn dim(self, n_h: usize, n_o: usize) -> usize {
        let base = 2 * n_h + 2 * n_o;
        let v2 = base + n_h * n_h.saturating_sub(1) / 2 + n_h;
        match self {
            Self::V1 => v2 + n_o,
            Self::V2 => v2,
            Self::V3 => v2 + 2 * n_h + 2 * n_o,
        }
    }

    /// Lifts `[x_h, x_o]` into `out` (cleared first).
    pub fn lift(self, x_h: &[f64], x_o: &[f64], out: &mut Vec<f64>) {
        out.clear();
        out.extend_from_slice(x_h);
        out.extend(x_h.iter().map(|x| x * x));
        out.extend_from_slice(x_o);
        out.extend(x_o.iter().map(|x| x * x));
        if self == Self::V1 {
            out.extend(x_o.iter().map(|x| x * x * x));
        }
        for i in 0..x_h.len() {
            for j in i + 1..x_h.len() {
                out.push(x_h[i] * x_h[j]);
            }
        }
        out.extend(x_h.iter().map(|x| x * x * x));
        if self == Self::V3 {
            out.extend(x_h.iter().map(|x| x.cos()));
            out.extend(x_h.iter().map(|x| x.sin()));
            out.extend(x_o.iter().map(|x| x.cos()));
            out.extend(x_o.iter().map(|x| x.sin()));
        }
    }
}

/// A fitted KODex model.
#[derive(Debug, Clone, PartialEq)]
pub struct Kodex {
    pub variant: LiftVariant,
    pub n_h: usize,
    pub n_o: usize,
    /// Visual states are multiplied by this before lifting (as in K-UBM).
    pub scale: f64,
    /// `d x d`, `psi_{t+1} = K psi_t`.
    pub k: DMatrix<f64>,
}

impl Kodex {
    /// Fits K on sequences of states `[x_h, x_o]` (`len x (n_h + n_o)` each):
    /// `K = Psi' Psi^T (Psi Psi^T + ridge I)^-1`.
    pub fn fit(
        sequences: &[Vec<f64>],
        n_h: usize,
        n_o: usize,
        variant: LiftVariant,
        ridge: f64,
        scale: f64,
    ) -> Result<Self, ModelError> {
        let n = n_h + n_o;
        let d = variant.dim(n_h, n_o);
        let pairs: usize = sequences
            .iter()
            .map(|s| (s.len() / n).saturating_sub(1))
            .sum();
        if pairs == 0 {
            return Err(ModelError::Data(
                "KODex: no consecutive state pairs to fit".into(),
            ));
        }
        let mut g = DMatrix::<f64>::zeros(d, d); // Psi Psi^T
        let mut c = DMatrix::<f64>::zeros(d, d); // Psi' Psi^T
        let mut psi = Vec::with_capacity(d);
        let mut next = Vec::with_capacity(d);
        for s in sequences {
            let steps = s.len() / n;
            for t in 0..steps.saturating_sub(1) {
                variant.lift(
                    &s[t * n..t * n + n_h],
                    &s[t * n + n_h..(t + 1) * n],
                    &mut psi,
                );
                variant.lift(
                    &s[(t + 1) * n..(t + 1) * n + n_h],
                    &s[(t + 1) * n + n_h..(t + 2) * n],
                    &mut next,
                );
                let p = DVector::from_column_slice(&psi);
                let q = DVector::from_column_slice(&next);
                g.ger(1.0, &p, &p, 1.0);
                c.ger(1.0, &q, &p, 1.0);
            }
        }
        for i in 0..d {
            g[(i, i)] += ridge;
        }
        // K G = C, G symmetric: K^T = G^-1 C^T.
        let kt = match g.clone().cholesky() {
            Some(ch) => ch.solve(&c.transpose()),
            None => g.lu().solve(&c.transpose()).ok_or_else(|| {
                ModelError::Data(
                    "KODex: the lifted states are degenerate; add a ridge (--ridge)".into(),
                )
            })?,
        };
        Ok(Self {
            variant,
            n_h,
            n_o,
            scale,
            k: kt.transpose(),
        })
    }

    pub fn dim(&self) -> usize {
        self.variant.dim(self.n_h, self.n_o)
    }
}

/// What a KODex model folder's `kodex.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KodexMeta {
    pub variant: LiftVariant,
    /// Robot state (action) dimension.
    pub n_h: usize,
    /// Visual state dimension: features then goal.
    pub n_o: usize,
    pub d_feat: usize,
    pub d_goal: usize,
    pub scale: f64,
    pub ridge: f64,
    pub features: super::FeatureSource,
    /// K-UBM model folder whose flow autoencoder made the features.
    pub flow_model: Option<String>,
    pub joint_names: Vec<String>,
    pub dt_secs: f64,
    pub task: String,
    pub trained_on: Vec<String>,
    pub pairs: usize,
}

pub const KODEX_JSON: &str = "kodex.json";
pub const KODEX_WEIGHTS: &str = "kodex.safetensors";

/// Saves K (`koopman.weight`, f64) and `kodex.json` into `dir`.
pub fn save_kodex(
    dir: &std::path::Path,
    model: &Kodex,
    meta: &KodexMeta,
) -> Result<(), ModelError> {
    let io = |path: &std::path::Path| {
        let path = path.to_path_buf();
        move |source| ModelError::Io {
            path,
            cause: source,
        }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    super::manifest::clean_stale_temporaries(dir);
    let d = model.dim();
    let k = candle_core::Tensor::from_slice(
        model.k.transpose().as_slice(),
        (d, d),
        &candle_core::Device::Cpu,
    )?;
    let map = std::collections::HashMap::from([("koopman.weight".to_string(), k)]);
    super::checkpoint::write_safetensors(&dir.join(KODEX_WEIGHTS), &map)?;
    let json = serde_json::to_string_pretty(meta).map_err(|e| ModelError::Checkpoint {
        path: dir.join(KODEX_JSON),
        reason: e.to_string(),
    })?;
    super::checkpoint::write_text(dir, KODEX_JSON, &json)?;
    super::manifest::write(dir, &[KODEX_JSON, KODEX_WEIGHTS])
}

/// Loads a KODex model folder, checking K's shape against the lift.
pub fn load_kodex(dir: &std::path::Path) -> Result<(Kodex, KodexMeta), ModelError> {
    let parts = super::manifest::Parts::open(dir)?;
    let jp = dir.join(KODEX_JSON);
    let text = parts.read_text(KODEX_JSON)?;
    let meta: KodexMeta = serde_json::from_str(&text).map_err(|e| ModelError::Checkpoint {
        path: jp.clone(),
        reason: e.to_string(),
    })?;
    use super::checkpoint::{check_dims, check_rate_and_joints, check_scale};
    check_dims(&[
        ("n_h", meta.n_h),
        ("n_o", meta.n_o),
        ("d_feat", meta.d_feat),
        ("d_goal", meta.d_goal),
    ])
    .and_then(|()| {
        if meta.n_o == meta.d_feat + meta.d_goal {
            Ok(())
        } else {
            Err(format!(
                "n_o {}: expected d_feat + d_goal = {}",
                meta.n_o,
                meta.d_feat + meta.d_goal
            ))
        }
    })
    .and_then(|()| check_scale(meta.scale))
    .and_then(|()| check_rate_and_joints(meta.dt_secs, &meta.joint_names, meta.n_h))
    .map_err(|reason| ModelError::Checkpoint {
        path: jp.clone(),
        reason,
    })?;
    let wp = dir.join(KODEX_WEIGHTS);
    let t =
        super::checkpoint::tensors_from(&wp, &parts.read(KODEX_WEIGHTS)?, candle_core::DType::F64)?;
    let k = t
        .get("koopman.weight")
        .ok_or_else(|| ModelError::Checkpoint {
            path: wp.clone(),
            reason: "missing tensor `koopman.weight`".into(),
        })?;
    let d = meta.variant.dim(meta.n_h, meta.n_o);
    if k.dims() != [d, d] {
        return Err(ModelError::Checkpoint {
            path: wp,
            reason: format!(
                "tensor `koopman.weight` has shape {:?}, expected [{d}, {d}]",
                k.dims()
            ),
        });
    }
    let data = k
        .to_dtype(candle_core::DType::F64)?
        .flatten_all()?
        .to_vec1::<f64>()?;
    let model = Kodex {
        variant: meta.variant,
        n_h: meta.n_h,
        n_o: meta.n_o,
        scale: meta.scale,
        k: DMatrix::from_row_slice(d, d, &data),
    };
    Ok((model, meta))
}
