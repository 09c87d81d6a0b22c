//! K-UBM training steps on flat buffers: the lift's forward and backward
//! passes, the multi-step loss and its gradient, global-norm clipping and
//! Adam, as `gemm` products into buffers allocated once per training run.
//!
//! Why it exists: the same step through candle's tensors allocates a fresh
//! buffer for every intermediate, copies the latents in and out of the custom
//! ops, and asks for the CPU count before every product (on Linux without
//! `RAYON_NUM_THREADS`, candle reads `/proc/cpuinfo` each time: about 40 us
//! a product, and a step has about 50). Here every step is the products the
//! maths needs and a few passes over the latents. The gradients are those of
//! [`super::fused`] (derivation there) and are checked against candle's
//! autodiff and PyTorch in the tests.

use candle_core::{DType, Tensor};
use candle_nn::VarMap;

use super::ModelError;
use super::kubm::{KOOPMAN_NAME, KubmConfig};

/// A parameter's name and its gradient, flattened row-major.
pub type NamedGradient = (String, Vec<f32>);

/// Adam's constants, as candle's `ParamsAdamW` defaults.
const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPS: f64 = 1e-8;

/// A read-only strided matrix inside a slice: element `(i, j)` is
/// `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
struct View<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    /// Rows `rows` x `cols`, row-major with row stride `rs`.
    fn rows(data: &'a [f32], rows: usize, cols: usize, rs: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs,
            cs: 1,
        }
    }

    fn t(self) -> Self {
        Self {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }

    /// Whether every element is inside `data`.
    fn fits(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len()
    }
}

/// `dst = a b` (or `dst += a b` when `accumulate`), `dst` row-major with row
/// stride `dst_rs` inside `dst`.
///
/// # Panics
/// When the shapes disagree or a matrix does not fit its slice: the callers
/// size every buffer from the model's own dimensions, so either is a bug here.
fn product(
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    a: View<'_>,
    b: View<'_>,
    parallelism: gemm::Parallelism,
) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    let out = View::rows(dst, m, n, dst_rs);
    assert!(
        b.rows == k && a.fits() && b.fits() && out.fits(),
        "training step: {m}x{k} by {}x{n} into {} values",
        b.rows,
        dst.len()
    );
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: all three matrices were checked above to lie inside their
    // slices with the strides passed here; `dst` is borrowed mutably, so it
    // aliases neither input. With `accumulate` false, gemm does not read `dst`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// A parameter with its gradient and Adam moments.
struct Param {
    name: String,
    value: Vec<f32>,
    grad: Vec<f32>,
    m: Vec<f32>,
    v: Vec<f32>,
    lr: f64,
}

impl Param {
    fn new(name: &str, value: Vec<f32>, lr: f64) -> Self {
        let n = value.len();
        Self {
            name: name.to_string(),
            value,
            grad: vec![0.0; n],
            m: vec![0.0; n],
            v: vec![0.0; n],
            lr,
        }
    }
}

/// The lift and K of one training run, their Adam states and the step's
/// buffers, sized for batches of up to `batch_size` windows.
pub struct Trainer {
    d_xi: usize,
    d_z: usize,
    horizon: usize,
    /// `(fan_in, fan_out)` of every lifting layer.
    dims: Vec<(usize, usize)>,
    /// Layer `i`'s weight is `params[2 i]`, its bias `params[2 i + 1]`; K last.
    params: Vec<Param>,
    /// Per-coordinate loss weights `[d_z]`.
    weights: Vec<f32>,
    stop_gradient_targets: bool,
    clip_grad_norm: f64,
    step_t: i32,
    /// The windows, time-major: `[H+1, B, d_xi]`.
    x: Vec<f32>,
    /// Time-major latents `[H+1, B, d_z]`; the first `d_xi` columns are `x`.
    z: Vec<f32>,
    /// Hidden activations (after the ReLU), `[(H+1) B, width]` each.
    acts: Vec<Vec<f32>>,
    /// Gradients of the hidden activations, shaped as `acts`.
    dacts: Vec<Vec<f32>>,
    /// Predictions `K^l z_0`, `[H, B, d_z]`.
    preds: Vec<f32>,
    /// Scaled errors, then the gradient chain `G_l`, `[H, B, d_z]`.
    chain: Vec<f32>,
    /// Gradient of the lift's output, `[(H+1) B, lift_dim]`.
    dlift: Vec<f32>,
    parallelism: gemm::Parallelism,
}

impl Trainer {
    /// Takes the lift and K from `map` (as [`super::Kubm::init`] names them);
    /// `loss_weights[j]` weighs latent coordinate `j` (the rest count once).
    pub fn new(
        map: &VarMap,
        d_xi: usize,
        kcfg: &KubmConfig,
        loss_weights: &[f64],
        threads: usize,
    ) -> Result<Self, ModelError> {
        let d_z = kcfg.d_z(d_xi);
        let dims = kcfg.layer_dims(d_xi);
        let k_lr = if kcfg.separate_koopman_lr {
            kcfg.lr_koopman
        } else {
            kcfg.lr_lift
        };
        let values = |name: &str, len: usize| -> Result<Vec<f32>, ModelError> {
            let v = variable(map, name)?
                .as_tensor()
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?;
            if v.len() != len {
                return Err(ModelError::Config(format!(
                    "{name} has {} values, expected {len}",
                    v.len()
                )));
            }
            Ok(v)
        };
        let mut params = Vec::new();
        for (name, &(fan_in, fan_out)) in kcfg.layer_names().iter().zip(&dims) {
            let w = format!("{name}.weight");
            let b = format!("{name}.bias");
            params.push(Param::new(&w, values(&w, fan_in * fan_out)?, kcfg.lr_lift));
            params.push(Param::new(&b, values(&b, fan_out)?, kcfg.lr_lift));
        }
        params.push(Param::new(
            KOOPMAN_NAME,
            values(KOOPMAN_NAME, d_z * d_z)?,
            k_lr,
        ));
        let weights = (0..d_z)
            .map(|j| loss_weights.get(j).map_or(1.0, |&w| w as f32))
            .collect();
        let rows = (kcfg.horizon + 1) * kcfg.batch_size.max(1);
        let preds_len = kcfg.horizon * kcfg.batch_size.max(1) * d_z;
        let hidden = &dims[..dims.len() - 1];
        Ok(Self {
            d_xi,
            d_z,
            horizon: kcfg.horizon,
            acts: hidden.iter().map(|&(_, w)| vec![0.0; rows * w]).collect(),
            dacts: hidden.iter().map(|&(_, w)| vec![0.0; rows * w]).collect(),
            dims,
            params,
            weights,
            stop_gradient_targets: kcfg.stop_gradient_targets,
            clip_grad_norm: kcfg.clip_grad_norm,
            step_t: 0,
            x: vec![0.0; rows * d_xi],
            z: vec![0.0; rows * d_z],
            preds: vec![0.0; preds_len],
            chain: vec![0.0; preds_len],
            dlift: vec![0.0; rows * kcfg.lift_dim],
            parallelism: if threads > 1 {
                gemm::Parallelism::Rayon(threads)
            } else {
                gemm::Parallelism::None
            },
        })
    }

    /// One step on the windows `indices` of `windows` (`[count, H+1, d_xi]`
    /// row-major): the loss, then, if it is finite, the gradient, clipping and
    /// Adam's update. Returns the loss before the update.
    pub fn step(&mut self, windows: &[f32], indices: &[u32]) -> Result<f64, ModelError> {
        let loss = self.loss_and_gradient(windows, indices)?;
        if loss.is_finite() {
            self.update();
        }
        Ok(loss)
    }

    /// The loss on the windows `indices`, with every gradient left in the
    /// parameters' `grad` buffers.
    fn loss_and_gradient(&mut self, windows: &[f32], indices: &[u32]) -> Result<f64, ModelError> {
        let (d_xi, d_z, h) = (self.d_xi, self.d_z, self.horizon);
        let len = h + 1;
        let b = indices.len();
        let rows = len * b;
        if b == 0 || rows * d_z > self.z.len() {
            return Err(ModelError::Data(format!(
                "a batch of {b} windows; this trainer takes 1 to {}",
                self.z.len() / (len * d_z)
            )));
        }
        let count = windows.len() / (len * d_xi);
        // Gather the windows time-major into the latents' first columns.
        for (j, &idx) in indices.iter().enumerate() {
            let idx = idx as usize;
            if idx >= count {
                return Err(ModelError::Data(format!(
                    "window {idx} of {count} in a batch"
                )));
            }
            for l in 0..len {
                let src = &windows[(idx * len + l) * d_xi..][..d_xi];
                let row = l * b + j;
                self.x[row * d_xi..][..d_xi].copy_from_slice(src);
                self.z[row * d_z..][..d_xi].copy_from_slice(src);
            }
        }
        self.forward_lift(rows);
        let loss = self.forward_loss(b);
        if !loss.is_finite() {
            return Ok(loss);
        }
        self.backward_loss(b);
        self.backward_lift(rows);
        Ok(loss)
    }

    /// The lift over `rows` latents: hidden layers into `acts`, the last into
    /// the latents' columns after `d_xi`.
    fn forward_lift(&mut self, rows: usize) {
        let (d_xi, d_z) = (self.d_xi, self.d_z);
        let layers = self.dims.len();
        for i in 0..layers {
            let (fan_in, fan_out) = self.dims[i];
            let w = View::rows(&self.params[2 * i].value, fan_out, fan_in, fan_in).t();
            let bias = &self.params[2 * i + 1].value;
            let (below, this) = self.acts.split_at_mut(i);
            let input = match i {
                0 => View::rows(&self.x, rows, d_xi, d_xi),
                _ => View::rows(&below[i - 1], rows, fan_in, fan_in),
            };
            let (out, out_rs) = if i + 1 < layers {
                (&mut this[0][..rows * fan_out], fan_out)
            } else {
                (&mut self.z[d_xi..rows * d_z], d_z)
            };
            fill_rows(out, out_rs, bias);
            product(out, out_rs, true, input, w, self.parallelism);
            if i + 1 < layers {
                for v in out.iter_mut() {
                    *v = v.max(0.0);
                }
            }
        }
    }

    /// Predictions and the loss over a batch of `b`; leaves the scaled errors
    /// `c w e_l` in `chain`.
    fn forward_loss(&mut self, b: usize) -> f64 {
        let (d_z, h) = (self.d_z, self.horizon);
        let step = b * d_z;
        let kt = View::rows(&self.params[self.params.len() - 1].value, d_z, d_z, d_z).t();
        product(
            &mut self.preds[..step],
            d_z,
            false,
            View::rows(&self.z[..step], b, d_z, d_z),
            kt,
            self.parallelism,
        );
        for l in 1..h {
            let (done, rest) = self.preds.split_at_mut(l * step);
            product(
                &mut rest[..step],
                d_z,
                false,
                View::rows(&done[(l - 1) * step..], b, d_z, d_z),
                kt,
                self.parallelism,
            );
        }
        let c = 2.0 / b as f32;
        let mut loss = 0.0f64;
        let preds = &self.preds[..h * step];
        let targets = &self.z[step..(h + 1) * step];
        for ((s, p), t) in self.chain[..h * step]
            .chunks_exact_mut(d_z)
            .zip(preds.chunks_exact(d_z))
            .zip(targets.chunks_exact(d_z))
        {
            let mut row = 0.0f32;
            for (((s, &p), &t), &w) in s.iter_mut().zip(p).zip(t).zip(&self.weights) {
                let e = p - t;
                row += w * e * e;
                *s = c * w * e;
            }
            loss += f64::from(row);
        }
        loss / b as f64
    }

    /// The gradients of K and of the lift's output from the scaled errors.
    fn backward_loss(&mut self, b: usize) {
        let (d_xi, d_z, h) = (self.d_xi, self.d_z, self.horizon);
        let lift = d_z - d_xi;
        let step = b * d_z;
        // The targets' part: dz_l = -c w e_l (l >= 1), before `chain` becomes G.
        for (l, rows) in self.dlift[b * lift..(h + 1) * b * lift]
            .chunks_exact_mut(lift)
            .enumerate()
        {
            if self.stop_gradient_targets {
                rows.fill(0.0);
            } else {
                let s = &self.chain[l * d_z + d_xi..][..lift];
                for (d, &s) in rows.iter_mut().zip(s) {
                    *d = -s;
                }
            }
        }
        let Some(k) = self.params.last_mut() else {
            return;
        };
        let kv = View::rows(&k.value, d_z, d_z, d_z);
        // G_l = c w e_l + G_{l+1} K, from l = H-1 down to 1.
        for l in (0..h - 1).rev() {
            let (lower, upper) = self.chain.split_at_mut((l + 1) * step);
            product(
                &mut lower[l * step..],
                d_z,
                true,
                View::rows(&upper[..step], b, d_z, d_z),
                kv,
                self.parallelism,
            );
        }
        // dK = sum_l G_l^T pred_{l-1}, pred_0 = z_0.
        product(
            &mut k.grad,
            d_z,
            false,
            View::rows(&self.chain[..step], b, d_z, d_z).t(),
            View::rows(&self.z[..step], b, d_z, d_z),
            self.parallelism,
        );
        if h > 1 {
            product(
                &mut k.grad,
                d_z,
                true,
                View::rows(&self.chain[step..h * step], (h - 1) * b, d_z, d_z).t(),
                View::rows(&self.preds[..(h - 1) * step], (h - 1) * b, d_z, d_z),
                self.parallelism,
            );
        }
        // dz_0 = G_1 K, its lift columns.
        product(
            &mut self.dlift[..b * lift],
            lift,
            false,
            View::rows(&self.chain[..step], b, d_z, d_z),
            View::rows(&k.value[d_xi..], d_z, lift, d_z),
            self.parallelism,
        );
    }

    /// The lift's parameter gradients from `dlift`.
    fn backward_lift(&mut self, rows: usize) {
        let d_xi = self.d_xi;
        let layers = self.dims.len();
        for i in (0..layers).rev() {
            let (fan_in, fan_out) = self.dims[i];
            let (w, bias) = self.params[2 * i..2 * i + 2].split_at_mut(1);
            let (w, bias) = (&mut w[0], &mut bias[0]);
            let (below, this) = self.dacts.split_at_mut(i);
            let g: &[f32] = if i + 1 == layers {
                &self.dlift[..rows * fan_out]
            } else {
                &this[0][..rows * fan_out]
            };
            bias.grad.fill(0.0);
            for row in g.chunks_exact(fan_out) {
                for (s, &v) in bias.grad.iter_mut().zip(row) {
                    *s += v;
                }
            }
            let gv = View::rows(g, rows, fan_out, fan_out);
            let input = match i {
                0 => View::rows(&self.x, rows, d_xi, d_xi),
                _ => View::rows(&self.acts[i - 1], rows, fan_in, fan_in),
            };
            product(&mut w.grad, fan_in, false, gv.t(), input, self.parallelism);
            if i > 0 {
                // The gradient of the layer's input, through the ReLU before it.
                let din = &mut below[i - 1][..rows * fan_in];
                let wv = View::rows(&w.value, fan_out, fan_in, fan_in);
                product(din, fan_in, false, gv, wv, self.parallelism);
                for (d, &a) in din.iter_mut().zip(&self.acts[i - 1][..rows * fan_in]) {
                    if a <= 0.0 {
                        *d = 0.0;
                    }
                }
            }
        }
    }

    /// Clips the global gradient norm and takes one Adam step on every
    /// parameter (candle's `AdamW` with no weight decay).
    fn update(&mut self) {
        let sq: f64 = self
            .params
            .iter()
            .map(|p| {
                p.grad
                    .iter()
                    .map(|&g| f64::from(g) * f64::from(g))
                    .sum::<f64>()
            })
            .sum();
        let norm = sq.sqrt();
        let factor = if self.clip_grad_norm > 0.0 && norm > self.clip_grad_norm {
            (self.clip_grad_norm / (norm + 1e-6)) as f32
        } else {
            1.0
        };
        self.step_t += 1;
        let scale_m = (1.0 / (1.0 - BETA1.powi(self.step_t))) as f32;
        let scale_v = (1.0 / (1.0 - BETA2.powi(self.step_t))) as f32;
        let (b1, b2, eps) = (BETA1 as f32, BETA2 as f32, EPS as f32);
        for p in &mut self.params {
            let lr = p.lr as f32;
            for (((x, &g), m), v) in p.value.iter_mut().zip(&p.grad).zip(&mut p.m).zip(&mut p.v) {
                let g = g * factor;
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *x -= lr * (*m * scale_m) / ((*v * scale_v).sqrt() + eps);
            }
        }
    }

    /// Writes the parameters into `map`'s variables.
    pub fn write_to(&self, map: &VarMap) -> Result<(), ModelError> {
        for p in &self.params {
            let var = variable(map, &p.name)?;
            let t = Tensor::from_slice(&p.value, var.shape(), var.device())?;
            var.set(&t)?;
        }
        Ok(())
    }

    /// Reads K back from `map` (after it was changed there, as by the
    /// eigenvalue projection).
    pub fn read_koopman(&mut self, map: &VarMap) -> Result<(), ModelError> {
        let v = variable(map, KOOPMAN_NAME)?
            .as_tensor()
            .flatten_all()?
            .to_vec1::<f32>()?;
        if let Some(k) = self.params.last_mut()
            && k.value.len() == v.len()
        {
            k.value = v;
        }
        Ok(())
    }

    /// The loss on the windows `indices` and every gradient, by name (the
    /// tests compare them with candle's autodiff); no update.
    pub fn gradients(
        &mut self,
        windows: &[f32],
        indices: &[u32],
    ) -> Result<(f64, Vec<NamedGradient>), ModelError> {
        let loss = self.loss_and_gradient(windows, indices)?;
        Ok((
            loss,
            self.params
                .iter()
                .map(|p| (p.name.clone(), p.grad.clone()))
                .collect(),
        ))
    }
}

/// The variable `name` of `map`.
pub(super) fn variable(map: &VarMap, name: &str) -> Result<candle_core::Var, ModelError> {
    map.data()
        .lock()
        .map_err(|_| ModelError::Config("variable map lock poisoned".into()))?
        .get(name)
        .cloned()
        .ok_or_else(|| ModelError::Config(format!("no variable {name}")))
}

/// Sets every row of `out` (row stride `rs`) to `bias`.
fn fill_rows(out: &mut [f32], rs: usize, bias: &[f32]) {
    for row in out.chunks_mut(rs) {
        let n = bias.len().min(row.len());
        row[..n].copy_from_slice(&bias[..n]);
    }
}
