//! The reactive baseline at run time: the trained network evaluated with
//! nalgebra, from the last two observations to a chunk of commands
//! (training lives in `model::reactive`).

use std::path::Path;

use candle_core::DType;

use super::mlp::Mlp;
use crate::model::ModelError;
use crate::model::reactive::{REACTIVE_JSON, REACTIVE_WEIGHTS, ReactiveFit, ReactiveMeta};

/// The policy at run time.
#[derive(Debug, Clone)]
pub struct ReactivePolicy {
    pub meta: ReactiveMeta,
    net: Mlp,
}

impl ReactivePolicy {
    /// Loads a folder written by [`crate::model::reactive::save_reactive`], checking every shape.
    pub fn load(dir: &Path) -> Result<Self, ModelError> {
        let parts = crate::model::manifest::Parts::open(dir)?;
        let jp = dir.join(REACTIVE_JSON);
        let text = parts.read_text(REACTIVE_JSON)?;
        let meta: ReactiveMeta =
            serde_json::from_str(&text).map_err(|e| ModelError::Checkpoint {
                path: jp.clone(),
                reason: e.to_string(),
            })?;
        let bad = |reason: String| ModelError::Checkpoint {
            path: jp.clone(),
            reason,
        };
        use crate::model::checkpoint::{check_dims, check_rate_and_joints};
        check_dims(&[
            ("d_q", meta.d_q),
            ("d_feat", meta.d_feat),
            ("d_goal", meta.d_goal),
            ("config.chunk", meta.config.chunk),
        ])
        .and_then(|()| check_rate_and_joints(meta.dt_secs, &meta.joint_names, meta.d_q))
        .map_err(bad)?;
        if meta.config.chunk == 0 {
            return Err(bad(
                "config.chunk 0: expected at least 1 command per query".into()
            ));
        }
        let (d_in, d_out) = (meta.d_in(), meta.d_out());
        if meta.input_mean.len() != d_in || meta.input_std.len() != d_in {
            return Err(bad(format!(
                "input_mean/input_std: expected {d_in} values each"
            )));
        }
        if meta.output_std.len() != meta.d_q {
            return Err(bad(format!("output_std: expected {} values", meta.d_q)));
        }
        let finite = |key: &str, values: &[f32], positive: bool| match values
            .iter()
            .position(|&v| !v.is_finite() || (positive && v <= 0.0))
        {
            Some(i) => Err(bad(format!(
                "{key}[{i}] {}: expected a finite number{}",
                values[i],
                if positive { " above 0" } else { "" }
            ))),
            None => Ok(()),
        };
        finite("input_mean", &meta.input_mean, false)?;
        finite("input_std", &meta.input_std, true)?;
        finite("output_std", &meta.output_std, true)?;
        let wp = dir.join(REACTIVE_WEIGHTS);
        let tensors = crate::model::checkpoint::tensors_from(
            &wp,
            &parts.read(REACTIVE_WEIGHTS)?,
            DType::F32,
        )?;
        let dims = meta.config.layer_dims(d_in, d_out);
        let names = meta.config.layer_names();
        let net = Mlp::from_named(&names, &dims, |name, want| {
            let t = tensors.get(name).ok_or_else(|| ModelError::Checkpoint {
                path: wp.clone(),
                reason: format!("missing tensor `{name}`"),
            })?;
            if t.dims() != want {
                return Err(ModelError::Checkpoint {
                    path: wp.clone(),
                    reason: format!(
                        "tensor `{name}` has shape {:?}, expected {want:?}",
                        t.dims()
                    ),
                });
            }
            Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
        })?;
        Ok(Self { meta, net })
    }

    /// From a fresh fit, without a round trip through files.
    pub fn from_fit(fit: &ReactiveFit, meta: ReactiveMeta) -> Result<Self, ModelError> {
        let data = fit
            .weights
            .data()
            .lock()
            .map_err(|_| ModelError::Config("variable map lock poisoned".into()))?;
        let dims = meta.config.layer_dims(meta.d_in(), meta.d_out());
        let net = Mlp::from_named(&meta.config.layer_names(), &dims, |name, _| {
            let v = data
                .get(name)
                .ok_or_else(|| ModelError::Config(format!("missing variable `{name}`")))?;
            Ok::<_, ModelError>(v.as_tensor().flatten_all()?.to_vec1::<f32>()?)
        })?;
        drop(data);
        Ok(Self { meta, net })
    }

    pub fn chunk(&self) -> usize {
        self.meta.config.chunk
    }

    /// The next `chunk` commands (`chunk x d_q`, absolute) from the previous
    /// and current joints and features.
    pub fn predict(
        &self,
        q_prev: &[f64],
        f_prev: &[f32],
        q: &[f64],
        f: &[f32],
        goal: &[f64],
    ) -> Vec<f64> {
        let m = &self.meta;
        let mut x = Vec::with_capacity(m.d_in());
        x.extend(q_prev.iter().map(|&v| v as f32));
        x.extend_from_slice(f_prev);
        x.extend(q.iter().map(|&v| v as f32));
        x.extend_from_slice(f);
        x.extend(goal.iter().map(|&v| v as f32));
        for ((v, &mu), &s) in x.iter_mut().zip(&m.input_mean).zip(&m.input_std) {
            *v = (*v - mu) / s;
        }
        let y = self.net.forward(&x);
        y.iter()
            .enumerate()
            .map(|(k, &v)| f64::from(v * m.output_std[k % m.d_q]) + q[k % m.d_q])
            .collect()
    }
}
