//! The K-UBM loss's two operations as candle ops with hand-derived backward
//! passes: a linear layer with optional ReLU, and the multi-step coherence loss
//! `sum_{l=1..H} ||z_0 K^l^T - z_l||^2 / B`. [`super::Kubm::loss`] uses them
//! (the validation loss, and the reference the training step of
//! [`super::step`] is checked against); autodiff through their elementary ops
//! spends more time allocating, zeroing and accumulating gradient buffers than
//! multiplying. Gradients are checked against PyTorch (tests/parity.rs) and
//! against plain autodiff (tests/model.rs).
//!
//! Multi-step loss: with `pred_l = pred_{l-1} K^T` (`pred_0 = z_0`), `e_l = pred_l - z_l` and
//! `c = 2 / B` (times the coordinate's weight, when weighted): `G_H = c e_H`, `G_l = c e_l + G_{l+1} K`; then
//! `dK = sum_l G_l^T pred_{l-1}`, `dz_0 = G_1 K`, `dz_l = -c e_l` (0 with
//! stop-gradient targets).

use std::sync::Mutex;

use candle_core::{
    CpuStorage, CustomOp2, CustomOp3, DType, Device, Layout, Shape, Storage, Tensor,
};

/// The loss op over time-major latents `[H+1, B, d]` and K `[d, d]`.
pub struct MultiStepLoss {
    pub stop_gradient_targets: bool,
    /// Per-coordinate weights `[d]` of the squared errors; `None`: all 1.
    weights: Option<Tensor>,
    /// Predictions and errors kept from the forward pass for the backward one.
    saved: Mutex<Option<(Tensor, Tensor)>>,
}

impl MultiStepLoss {
    pub fn new(stop_gradient_targets: bool) -> Self {
        Self::weighted(stop_gradient_targets, None)
    }

    /// The loss `sum_l sum_j w_j (e_l)_j^2 / B` with per-coordinate weights `w`.
    pub fn weighted(stop_gradient_targets: bool, weights: Option<Tensor>) -> Self {
        Self {
            stop_gradient_targets,
            weights,
            saved: Mutex::new(None),
        }
    }
}

fn tensor_of(s: &CpuStorage, l: &Layout) -> candle_core::Result<Tensor> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Tensor::from_slice(&data[a..b], l.shape(), &Device::Cpu),
        None => Err(candle_core::Error::Msg(
            "multi-step loss: inputs must be contiguous".into(),
        )),
    }
}

/// Predictions `[H, B, d]` and errors against the targets.
fn predict(z: &Tensor, k: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
    let len = z.dim(0)?;
    let kt = k.t()?;
    let mut pred = z.get(0)?;
    let mut preds = Vec::with_capacity(len - 1);
    for _ in 1..len {
        pred = pred.matmul(&kt)?;
        preds.push(pred.clone());
    }
    let preds = Tensor::stack(&preds, 0)?;
    let errors = preds.sub(&z.narrow(0, 1, len - 1)?)?;
    Ok((preds, errors))
}

impl CustomOp2 for MultiStepLoss {
    fn name(&self) -> &'static str {
        "kubm-multistep-loss"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let z = tensor_of(s1, l1)?;
        let k = tensor_of(s2, l2)?;
        let (len, b, _) = z.dims3()?;
        let loss = if len < 2 {
            0.0
        } else {
            let (preds, errors) = predict(&z, &k)?;
            let sq = errors.sqr()?;
            let sq = match &self.weights {
                Some(w) => sq.broadcast_mul(w)?,
                None => sq,
            };
            let v = sq.sum_all()?.to_scalar::<f32>()? / b as f32;
            if let Ok(mut saved) = self.saved.lock() {
                *saved = Some((preds, errors));
            }
            v
        };
        Ok((CpuStorage::F32(vec![loss]), Shape::from(())))
    }

    fn bwd(
        &self,
        z: &Tensor,
        k: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let z = z.detach();
        let k = k.detach();
        let (len, b, d) = z.dims3()?;
        if len < 2 {
            return Ok((Some(z.zeros_like()?), Some(k.zeros_like()?)));
        }
        let h = len - 1;
        let saved = self.saved.lock().ok().and_then(|mut s| s.take());
        let (preds, errors) = match saved {
            Some(s) => s,
            None => predict(&z, &k)?,
        };
        let c = f64::from(grad_res.to_dtype(DType::F32)?.to_scalar::<f32>()?) * 2.0 / b as f64;
        let scaled = (&errors * c)?;
        let scaled = match &self.weights {
            Some(w) => scaled.broadcast_mul(w)?,
            None => scaled,
        };
        let mut gs = vec![scaled.get(h - 1)?];
        for l in (0..h - 1).rev() {
            let next = gs.last().map_or_else(
                || Err(candle_core::Error::Msg("empty gradient chain".into())),
                |g| g.matmul(&k),
            )?;
            gs.push(scaled.get(l)?.add(&next)?);
        }
        gs.reverse();
        let g_all = Tensor::stack(&gs, 0)?.reshape((h * b, d))?;
        let prev = Tensor::cat(&[z.narrow(0, 0, 1)?, preds.narrow(0, 0, h - 1)?], 0)?
            .reshape((h * b, d))?;
        let dk = g_all.t()?.matmul(&prev)?;
        let dz0 = gs[0].matmul(&k)?.unsqueeze(0)?;
        let rest = if self.stop_gradient_targets {
            Tensor::zeros((h, b, d), DType::F32, &Device::Cpu)?
        } else {
            scaled.neg()?
        };
        Ok((Some(Tensor::cat(&[dz0, rest], 0)?), Some(dk)))
    }
}

/// Runs `f` on a tensor's values as one contiguous f32 slice.
fn with_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let (a, b) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg("fused op: tensor not contiguous".into()))?;
    match &*storage {
        Storage::Cpu(cpu) => Ok(f(&cpu.as_slice::<f32>()?[a..b])),
        _ => Err(candle_core::Error::Msg("fused op: CPU tensors only".into())),
    }
}

/// Adds every row of `rows` (`out` wide) into `sums`.
fn add_rows(rows: &[f32], sums: &mut [f32]) {
    for row in rows.chunks_exact(sums.len()) {
        for (s, &v) in sums.iter_mut().zip(row) {
            *s += v;
        }
    }
}

/// `y = x W^T + b`, then ReLU when `relu`: `x [N, in]`, `W [out, in]`, `b [out]`.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor, relu: bool) -> candle_core::Result<Tensor> {
    let mut y = x
        .detach()
        .matmul(&w.detach().t()?)?
        .broadcast_add(&b.detach())?;
    if relu {
        y = y.relu()?;
    }
    let op = LinearOp {
        relu,
        output: Mutex::new(Some(y)),
    };
    x.apply_op3(w, b, op)
}

/// The op behind [`linear`]; its forward result is computed before the op is
/// applied and handed over here.
struct LinearOp {
    relu: bool,
    output: Mutex<Option<Tensor>>,
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "kubm-linear"
    }

    fn cpu_fwd(
        &self,
        _s1: &CpuStorage,
        l1: &Layout,
        _s2: &CpuStorage,
        l2: &Layout,
        _s3: &CpuStorage,
        _l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let y = self
            .output
            .lock()
            .ok()
            .and_then(|mut o| o.take())
            .ok_or_else(|| candle_core::Error::Msg("kubm-linear: forward result missing".into()))?;
        let shape = Shape::from((l1.dims()[0], l2.dims()[0]));
        let values = with_values(&y, <[f32]>::to_vec)?;
        Ok((CpuStorage::F32(values), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, out) = y.dims2()?;
        let mut db = vec![0.0f32; out];
        // The gradient before the ReLU and the bias gradient (its column sums).
        let g = if self.relu {
            let masked = with_values(grad, |g| {
                with_values(y, |yv| {
                    g.iter()
                        .zip(yv)
                        .map(|(&gv, &v)| if v > 0.0 { gv } else { 0.0 })
                        .collect::<Vec<f32>>()
                })
            })??;
            add_rows(&masked, &mut db);
            Tensor::from_vec(masked, (n, out), &Device::Cpu)?
        } else {
            with_values(grad, |g| add_rows(g, &mut db))?;
            grad.contiguous()?
        };
        let dx = if x.track_op() {
            Some(g.matmul(&w.detach())?)
        } else {
            None
        };
        let dw = g.t()?.matmul(&x.detach())?;
        Ok((dx, Some(dw), Some(Tensor::from_vec(db, out, &Device::Cpu)?)))
    }
}
