//! The spectral form of a plan. With `K = V diag(lambda) V^-1`,
//! `z_t = V diag(lambda^t) c` where `c = V^-1 z_0`: any step evaluates directly,
//! and a whole plan is one real matrix product over only the latent coordinates
//! that are read out (actions, features).
//!
//! K is real, so its eigenvalues are real or come in conjugate pairs. A real
//! mode (eigenvector rotated to be real) contributes `v c lambda^t`; a pair
//! contributes `2 Re(v c lambda^t)` and is stored once. Both become real
//! columns, laid out as `[real modes | pair real parts | pair imaginary parts]`:
//! `d_z` columns in all, so the coefficients are one real `d_z x d_z` product
//! with `z_0`, the powers advance as straight vector loops, and the plan is one
//! `T x d_z` by `d_z x d_out` product.

use faer::c64;
use nalgebra::{DMatrix, DVector};

use super::{Plan, Planner};
use crate::model::ModelError;

/// The eigenvalues (re, im) of the `n x n` matrix with entries `at(i, j)`, computed
/// in f64 with faer; empty when the solver does not converge.
pub fn eigenvalues(n: usize, at: impl Fn(usize, usize) -> f64) -> Vec<(f64, f64)> {
    let m = faer::Mat::<f64>::from_fn(n, n, at);
    m.eigenvalues()
        .map(|v| v.iter().map(|c| (c.re, c.im)).collect())
        .unwrap_or_default()
}

/// `out = a b` for column-major f32 matrices, with the `gemm` crate's
/// kernels (AVX-512 where the CPU has it, chosen at run time; nalgebra's own
/// product uses AVX2 at most), single-threaded: a plan is made inside a
/// control step.
fn matmul<R, C, S1, S2, S3, K>(
    out: &mut nalgebra::Matrix<f32, R, C, S1>,
    a: &nalgebra::Matrix<f32, R, K, S2>,
    b: &nalgebra::Matrix<f32, K, C, S3>,
) where
    R: nalgebra::Dim,
    C: nalgebra::Dim,
    K: nalgebra::Dim,
    S1: nalgebra::StorageMut<f32, R, C>,
    S2: nalgebra::Storage<f32, R, K>,
    S3: nalgebra::Storage<f32, K, C>,
{
    let (m, n, k) = (a.nrows(), b.ncols(), a.ncols());
    assert!(
        out.nrows() == m && out.ncols() == n && b.nrows() == k,
        "matmul: {}x{} = {m}x{k} * {}x{n}",
        out.nrows(),
        out.ncols(),
        b.nrows()
    );
    let (out_rs, out_cs) = out.strides();
    let (a_rs, a_cs) = a.strides();
    let (b_rs, b_cs) = b.strides();
    // SAFETY: the shapes were checked above and the strides are the matrices'
    // own, so every index gemm forms is inside the three buffers; `out` is
    // borrowed mutably, so it aliases neither input. With `read_dst` false,
    // `out` is only written.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            out_cs as isize,
            out_rs as isize,
            false,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// One mode's size along a plan ([`SpectralPlanner::mode_sizes`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ModeSize {
    /// The eigenvalue (the upper member of a conjugate pair).
    pub eigenvalue: c64,
    /// The norm of the mode's part of the read-out in `z_t`, `t = 0..=horizon`.
    pub size: Vec<f64>,
}

/// A planner in K's eigenbasis.
#[derive(Debug, Clone)]
pub struct SpectralPlanner {
    pub d_q: usize,
    pub d_feat: usize,
    pub d_z: usize,
    scale: f32,
    eigenvalues: Vec<c64>,
    /// Real eigenvalues, one per leading column.
    real: Vec<f32>,
    /// Upper members of conjugate pairs (real and imaginary parts).
    pair_re: Vec<f32>,
    pair_im: Vec<f32>,
    /// Real rows mapping `z_0` to the column coefficients: `d_z x d_z`.
    coef: DMatrix<f32>,
    /// Real basis: `d_out` read-out coordinates by `d_z` columns.
    basis: DMatrix<f32>,
}

/// Reusable buffers for [`SpectralPlanner::plan_into`].
#[derive(Debug, Clone)]
pub struct SpectralScratch {
    state: DVector<f32>,
    /// `d_z x T`: column t holds the column values at plan step t + 1.
    powers: DMatrix<f32>,
    /// `d_out x T`: column t is plan step t + 1.
    out: DMatrix<f32>,
}

impl SpectralPlanner {
    /// Decomposes K (in f64). Fails if K has no full set of eigenvectors.
    pub fn new(
        k: &DMatrix<f32>,
        d_q: usize,
        d_feat: usize,
        scale: f32,
    ) -> Result<Self, ModelError> {
        let n = k.nrows();
        let mat = faer::Mat::<f64>::from_fn(n, n, |i, j| f64::from(k[(i, j)]));
        let evd = mat
            .eigen()
            .map_err(|e| ModelError::Config(format!("eigendecomposition of K failed: {e:?}")))?;
        let u = evd.U();
        let s = evd.S();
        let eigenvalues: Vec<c64> = (0..n).map(|i| s[i]).collect();
        let v = faer::Mat::<c64>::from_fn(n, n, |i, j| u[(i, j)]);
        let inv = faer::linalg::solvers::DenseSolveCore::inverse(&v.partial_piv_lu());
        let d_out = d_q + d_feat;
        let (mut real, mut pair) = (Vec::new(), Vec::new());
        // (coefficient row, basis column) for each real column, in layout order.
        let (mut real_cols, mut pair_re_cols, mut pair_im_cols) =
            (Vec::new(), Vec::new(), Vec::new());
        for (i, &lambda) in eigenvalues.iter().enumerate() {
            let tol = 1e-10 * lambda.norm().max(1.0);
            if lambda.im.abs() <= tol {
                // Rotate the eigenvector so its largest entry is real; the row of V^-1 turns the other way.
                let kmax = (0..n)
                    .max_by(|&a, &b| u[(a, i)].norm().total_cmp(&u[(b, i)].norm()))
                    .unwrap_or(0);
                let phase = u[(kmax, i)] / u[(kmax, i)].norm().max(f64::MIN_POSITIVE);
                let rot = phase.conj();
                real.push(lambda.re as f32);
                real_cols.push((
                    (0..n)
                        .map(|j| (inv[(i, j)] * phase).re)
                        .collect::<Vec<f64>>(),
                    (0..d_out)
                        .map(|o| (u[(o, i)] * rot).re)
                        .collect::<Vec<f64>>(),
                ));
            } else if lambda.im > 0.0 {
                pair.push(lambda);
                pair_re_cols.push((
                    (0..n).map(|j| inv[(i, j)].re).collect(),
                    (0..d_out).map(|o| 2.0 * u[(o, i)].re).collect(),
                ));
                pair_im_cols.push((
                    (0..n).map(|j| inv[(i, j)].im).collect(),
                    (0..d_out).map(|o| -2.0 * u[(o, i)].im).collect(),
                ));
            }
        }
        let cols: Vec<(Vec<f64>, Vec<f64>)> = real_cols
            .into_iter()
            .chain(pair_re_cols)
            .chain(pair_im_cols)
            .collect();
        if cols.len() != n
            || cols
                .iter()
                .any(|(r, b)| r.iter().chain(b).any(|x| !x.is_finite()))
        {
            return Err(ModelError::Config(
                "K has no full set of eigenvectors in conjugate pairs (defective or ill-conditioned)".into(),
            ));
        }
        let coef = DMatrix::from_fn(n, n, |r, j| cols[r].0[j] as f32);
        let basis = DMatrix::from_fn(d_out, n, |o, c| cols[c].1[o] as f32);
        let pair_re = pair.iter().map(|l| l.re as f32).collect();
        let pair_im = pair.iter().map(|l| l.im as f32).collect();
        Ok(Self {
            d_q,
            d_feat,
            d_z: n,
            scale,
            eigenvalues,
            real,
            pair_re,
            pair_im,
            coef,
            basis,
        })
    }

    pub fn from_planner(p: &Planner) -> Result<Self, ModelError> {
        Self::new(p.koopman(), p.d_q, p.d_feat, p.scale)
    }

    pub fn eigenvalues(&self) -> &[c64] {
        &self.eigenvalues
    }

    pub fn scratch(&self, horizon: usize) -> SpectralScratch {
        SpectralScratch {
            state: DVector::zeros(self.d_z),
            powers: DMatrix::zeros(self.d_z, horizon),
            out: DMatrix::zeros(self.d_q + self.d_feat, horizon),
        }
    }

    /// Column coefficients for `z0`.
    pub fn coefficients(&self, z0: &DVector<f32>) -> DVector<f32> {
        let mut c = DVector::zeros(self.d_z);
        c.gemv(1.0, &self.coef, z0, 0.0);
        c
    }

    /// Advances the column values one step: real modes scale, pairs rotate.
    fn advance(&self, state: &mut [f32]) {
        let nr = self.real.len();
        let np = self.pair_re.len();
        for (x, &l) in state[..nr].iter_mut().zip(&self.real) {
            *x *= l;
        }
        let (re, im) = state[nr..].split_at_mut(np);
        for (((xr, xi), &lr), &li) in re
            .iter_mut()
            .zip(im.iter_mut())
            .zip(&self.pair_re)
            .zip(&self.pair_im)
        {
            let r = *xr * lr - *xi * li;
            *xi = *xr * li + *xi * lr;
            *xr = r;
        }
    }

    /// Fills `row` (length `d_z`) with the column values at step `t` (`z_t = K^t z_0`),
    /// by powers in f64 (direct, for any t).
    fn powers_at(&self, coeffs: &DVector<f32>, t: usize, row: &mut [f32]) {
        let nr = self.real.len();
        let np = self.pair_re.len();
        for (k, &l) in self.real.iter().enumerate() {
            row[k] = (f64::from(coeffs[k]) * f64::from(l).powi(t as i32)) as f32;
        }
        for k in 0..np {
            let l = c64::new(f64::from(self.pair_re[k]), f64::from(self.pair_im[k]));
            let c = c64::new(f64::from(coeffs[nr + k]), f64::from(coeffs[nr + np + k]))
                * l.powi(t as i32);
            row[nr + k] = c.re as f32;
            row[nr + np + k] = c.im as f32;
        }
    }

    /// Actions and features (unscaled) at plan step `t` (1-based: `z_t = K^t z_0`).
    pub fn at(&self, coeffs: &DVector<f32>, t: usize, action: &mut [f32], feature: &mut [f32]) {
        let mut row = vec![0.0f32; self.d_z];
        self.powers_at(coeffs, t, &mut row);
        let inv = 1.0 / self.scale;
        for o in 0..self.d_q + self.d_feat {
            let acc: f64 = row
                .iter()
                .enumerate()
                .map(|(c, &p)| f64::from(p) * f64::from(self.basis[(o, c)]))
                .sum();
            if o < self.d_q {
                action[o] = acc as f32;
            } else {
                feature[o - self.d_q] = acc as f32 * inv;
            }
        }
    }

    /// A whole plan of `horizon` steps from `z0` into `plan`, reusing `s` (sized by
    /// [`Self::scratch`] for this horizon).
    pub fn plan_into(
        &self,
        z0: &DVector<f32>,
        horizon: usize,
        plan: &mut Plan,
        s: &mut SpectralScratch,
    ) {
        if s.powers.ncols() != horizon || s.powers.nrows() != self.d_z {
            *s = self.scratch(horizon);
        }
        matmul(&mut s.state, &self.coef, z0);
        for t in 0..horizon {
            self.advance(s.state.as_mut_slice());
            s.powers.column_mut(t).copy_from(&s.state);
        }
        matmul(&mut s.out, &self.basis, &s.powers);
        plan.horizon = horizon;
        plan.d_q = self.d_q;
        plan.d_feat = self.d_feat;
        plan.actions.resize(horizon * self.d_q, 0.0);
        plan.features.resize(horizon * self.d_feat, 0.0);
        let inv = 1.0 / self.scale;
        for t in 0..horizon {
            let col = s.out.column(t);
            plan.actions[t * self.d_q..(t + 1) * self.d_q]
                .copy_from_slice(&col.as_slice()[..self.d_q]);
            for (f, &v) in plan.features[t * self.d_feat..(t + 1) * self.d_feat]
                .iter_mut()
                .zip(&col.as_slice()[self.d_q..])
            {
                *f = v * inv;
            }
        }
    }

    /// How large each mode (a real eigenvalue, or a conjugate pair) is in
    /// the plan from `z0`, at `z_t = K^t z_0` for `t = 0..=horizon`: the norm of its part of
    /// the read-out (actions and features times the scale, the units the loss
    /// balances). Largest at the last step first. A mode whose eigenvalue has
    /// modulus above 1 grows along the plan; what it does to the plan depends
    /// on how much of it `z0` holds, which this shows.
    pub fn mode_sizes(&self, z0: &DVector<f32>, horizon: usize) -> Vec<ModeSize> {
        let c = self.coefficients(z0);
        let nr = self.real.len();
        let np = self.pair_re.len();
        let col = |k: usize| self.basis.column(k);
        let mut out = Vec::with_capacity(nr + np);
        for (k, &l) in self.real.iter().enumerate() {
            let b = f64::from(col(k).norm());
            let c0 = f64::from(c[k]).abs() * b;
            let l = f64::from(l).abs();
            out.push(ModeSize {
                eigenvalue: c64::new(f64::from(self.real[k]), 0.0),
                size: (0..=horizon).map(|t| c0 * l.powi(t as i32)).collect(),
            });
        }
        for k in 0..np {
            let (re, im) = (col(nr + k), col(nr + np + k));
            let (g_rr, g_ri, g_ii) = (
                f64::from(re.dot(&re)),
                f64::from(re.dot(&im)),
                f64::from(im.dot(&im)),
            );
            let l = c64::new(f64::from(self.pair_re[k]), f64::from(self.pair_im[k]));
            let mut x = c64::new(f64::from(c[nr + k]), f64::from(c[nr + np + k]));
            let mut size = Vec::with_capacity(horizon + 1);
            for _ in 0..=horizon {
                let sq = x.re * x.re * g_rr + 2.0 * x.re * x.im * g_ri + x.im * x.im * g_ii;
                size.push(sq.max(0.0).sqrt());
                x *= l;
            }
            out.push(ModeSize {
                eigenvalue: l,
                size,
            });
        }
        let last = |m: &ModeSize| m.size.last().copied().unwrap_or(0.0);
        out.sort_by(|a, b| last(b).total_cmp(&last(a)));
        out
    }

    /// A whole plan of `horizon` steps from `z0`.
    pub fn plan(&self, z0: &DVector<f32>, horizon: usize) -> Plan {
        let mut plan = Plan::default();
        self.plan_into(z0, horizon, &mut plan, &mut self.scratch(horizon));
        plan
    }
}
