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
//!
//! Most of that product is the feature rows (128 of the 137 read-out rows at
//! the sim tasks' size), which a monitor reads one step at a time, and after a
//! replan only until the next one. [`SpectralPlanner::plan_actions_into`]
//! makes the actions whole and leaves the feature rows to a
//! [`PendingFeatures`], which computes a few at a time when they are read,
//! and the rest when the plan is complete; a bound from the eigenvalues says
//! at once whether any of them could fail to be finite.

use std::sync::Arc;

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

/// How [`matmul`] hands its product to `gemm`.
#[derive(Clone, Copy, PartialEq)]
enum Operands {
    /// As it is.
    AsGiven,
    /// For an `a` of few rows: as the transposed product `out^T = b^T a^T`,
    /// whose kernels tile the long side by 16 and the short by 6 (AVX2),
    /// where 9 action rows would fill 9 of 16.
    Transposed,
}

/// `out = a b` for column-major f32 matrices, with the `gemm` crate's
/// kernels (AVX-512 where the CPU has it, chosen at run time; nalgebra's own
/// product uses AVX2 at most), single-threaded: a plan is made inside a
/// control step.
fn matmul<R, C, S1, S2, S3, K>(
    out: &mut nalgebra::Matrix<f32, R, C, S1>,
    a: &nalgebra::Matrix<f32, R, K, S2>,
    b: &nalgebra::Matrix<f32, K, C, S3>,
    operands: Operands,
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
    // (rows, columns, column stride, row stride) of the destination and the
    // two operands as gemm sees them: the transpose of a matrix is the same
    // buffer with its strides swapped.
    let (rows, cols, dst, lhs, rhs) = if operands == Operands::Transposed {
        (
            n,
            m,
            (out_rs, out_cs),
            (b.as_ptr(), b_rs, b_cs),
            (a.as_ptr(), a_rs, a_cs),
        )
    } else {
        (
            m,
            n,
            (out_cs, out_rs),
            (a.as_ptr(), a_cs, a_rs),
            (b.as_ptr(), b_cs, b_rs),
        )
    };
    // SAFETY: the shapes were checked above and the strides are the matrices'
    // own (swapped for a transpose, which describes the transpose over the same
    // buffer), so every index gemm forms is inside the three buffers; `out` is
    // borrowed mutably, so it aliases neither input. With `read_dst` false,
    // `out` is only written.
    unsafe {
        gemm::gemm(
            rows,
            cols,
            k,
            out.as_mut_ptr(),
            dst.0 as isize,
            dst.1 as isize,
            false,
            lhs.0,
            lhs.1 as isize,
            lhs.2 as isize,
            rhs.0,
            rhs.1 as isize,
            rhs.2 as isize,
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
    /// Per column, the sum of the absolute values of its feature rows (f64).
    feature_abs: Vec<f64>,
    /// Per column, its eigenvalue's modulus (f64).
    modulus: Vec<f64>,
}

/// Largest value a column or a feature may reach for
/// [`PendingFeatures::bounded`] to vouch that the plan's features are finite
/// (far below `f32::MAX`, 3.4e38, so rounding cannot cross it).
const FEATURE_BOUND: f64 = 1e30;

/// Feature rows a [`PendingFeatures`] computes at once when one is read: one
/// product of `d_feat x d_z` by `d_z x FEATURE_BLOCK`. Six is the width of
/// `gemm`'s AVX2 kernel, so the product wastes none of it; rows computed
/// ahead and not read before the next replan are wasted, so more costs more.
pub const FEATURE_BLOCK: usize = 6;

/// The feature rows of a plan made by [`SpectralPlanner::plan_actions_into`]
/// that have not been computed yet. Until [`Self::complete`], the plan's
/// unfilled feature values are NaN, so a row read without [`Self::fill`] can
/// never pass for a prediction.
#[derive(Debug, Clone)]
pub struct PendingFeatures {
    planner: Arc<SpectralPlanner>,
    columns: Columns,
    filled: Vec<bool>,
    remaining: usize,
    /// Whether every feature is finite by [`SpectralPlanner::features_bounded`].
    bounded: bool,
}

/// The column values of one plan at every step, which its actions were
/// computed from and its feature rows are.
#[derive(Debug, Clone)]
struct Columns {
    /// Before the first step (`coef z_0`).
    coefficients: Vec<f32>,
    /// `d_z x T`: column t holds the column values at plan step t + 1.
    powers: DMatrix<f32>,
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
        let feature_abs = (0..n)
            .map(|c| (d_q..d_out).map(|o| f64::from(basis[(o, c)]).abs()).sum())
            .collect();
        let pair_re: Vec<f32> = pair.iter().map(|l| l.re as f32).collect();
        let pair_im: Vec<f32> = pair.iter().map(|l| l.im as f32).collect();
        let pair_modulus = pair_re
            .iter()
            .zip(&pair_im)
            .map(|(&re, &im)| f64::from(re).hypot(f64::from(im)));
        let modulus = real
            .iter()
            .map(|&l: &f32| f64::from(l).abs())
            .chain(pair_modulus.clone())
            .chain(pair_modulus)
            .collect();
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
            feature_abs,
            modulus,
        })
    }

    pub fn from_planner(p: &Planner) -> Result<Self, ModelError> {
        Self::new(p.koopman(), p.d_q, p.d_feat, p.scale)
    }

    pub fn eigenvalues(&self) -> &[c64] {
        &self.eigenvalues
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

    /// A whole plan of `horizon` steps from `z0` into `plan`: the actions,
    /// then every feature row.
    pub fn plan_into(&self, z0: &DVector<f32>, horizon: usize, plan: &mut Plan) {
        let columns = self.actions_into(z0, horizon, plan);
        self.features_into(&columns, plan, 0, horizon);
    }

    /// A plan of `horizon` steps from `z0` with its actions whole and its
    /// feature rows left to the returned [`PendingFeatures`] (NaN until
    /// filled). The actions, and the features once filled, are those of
    /// [`Self::plan_into`], to the bit.
    pub fn plan_actions_into(
        self: &Arc<Self>,
        z0: &DVector<f32>,
        horizon: usize,
        plan: &mut Plan,
    ) -> PendingFeatures {
        let columns = self.actions_into(z0, horizon, plan);
        let bounded = self.features_bounded(&columns.coefficients, horizon);
        PendingFeatures {
            planner: Arc::clone(self),
            columns,
            filled: vec![false; horizon],
            remaining: horizon,
            bounded,
        }
    }

    /// The column values of every step from `z0` and the plan's actions;
    /// the features NaN.
    fn actions_into(&self, z0: &DVector<f32>, horizon: usize, plan: &mut Plan) -> Columns {
        let mut state = DVector::zeros(self.d_z);
        matmul(&mut state, &self.coef, z0, Operands::AsGiven);
        let coefficients = state.as_slice().to_vec();
        // Filled as it is computed (no zeroing first): column after column.
        let mut values = Vec::with_capacity(self.d_z * horizon);
        for _ in 0..horizon {
            self.advance(state.as_mut_slice());
            values.extend_from_slice(state.as_slice());
        }
        let powers = DMatrix::from_vec(self.d_z, horizon, values);
        plan.horizon = horizon;
        plan.d_q = self.d_q;
        plan.d_feat = self.d_feat;
        plan.actions.resize(horizon * self.d_q, 0.0);
        plan.features.clear();
        plan.features.resize(horizon * self.d_feat, f32::NAN);
        // The plan's actions, `d_q x T` column-major.
        let mut out = nalgebra::DMatrixViewMut::from_slice(&mut plan.actions, self.d_q, horizon);
        matmul(
            &mut out,
            &self.basis.rows(0, self.d_q),
            &powers,
            Operands::Transposed,
        );
        Columns {
            coefficients,
            powers,
        }
    }

    /// Feature rows `t0..t1` of `plan` from its columns.
    fn features_into(&self, c: &Columns, plan: &mut Plan, t0: usize, t1: usize) {
        let (d_q, d_feat) = (self.d_q, self.d_feat);
        let n = t1.saturating_sub(t0);
        if n == 0 || t1 > c.powers.ncols() || plan.features.len() < t1 * d_feat {
            return;
        }
        // Rows t0..t1 of the plan's features, `d_feat x n` column-major.
        let rows = &mut plan.features[t0 * d_feat..t1 * d_feat];
        let mut out = nalgebra::DMatrixViewMut::from_slice(rows, d_feat, n);
        matmul(
            &mut out,
            &self.basis.rows(d_q, d_feat),
            &c.powers.columns(t0, n),
            Operands::AsGiven,
        );
        let inv = 1.0 / self.scale;
        for f in &mut plan.features[t0 * d_feat..t1 * d_feat] {
            *f *= inv;
        }
    }

    /// Whether every feature of a `horizon`-step plan from these column
    /// values is sure to be finite: each column's value `|c| |lambda|^t`,
    /// and the sum over the columns of that times the column's feature
    /// weights, stay below [`FEATURE_BOUND`] for `t` up to `horizon`.
    /// False when it cannot say (a value that is not finite, or one that
    /// grows past the bound): the caller then computes the rows and looks.
    pub fn features_bounded(&self, coefficients: &[f32], horizon: usize) -> bool {
        let nr = self.real.len();
        let np = self.pair_re.len();
        let t = i32::try_from(horizon.max(1)).unwrap_or(i32::MAX);
        // The largest power of each column's modulus over the plan.
        let largest = |m: f64| if m >= 1.0 { m.powi(t) } else { m };
        let mut total = 0.0f64;
        let mut column = |size: f64, col: usize| {
            total += size * self.feature_abs[col];
            // `<=` is false for NaN.
            size <= FEATURE_BOUND
        };
        for (k, (&c, &m)) in coefficients[..nr].iter().zip(&self.modulus).enumerate() {
            if !column(f64::from(c).abs() * largest(m), k) {
                return false;
            }
        }
        for k in 0..np {
            let (re, im) = (
                f64::from(coefficients[nr + k]),
                f64::from(coefficients[nr + np + k]),
            );
            let size = (re * re + im * im).sqrt() * largest(self.modulus[nr + k]);
            if !(column(size, nr + k) && column(size, nr + np + k)) {
                return false;
            }
        }
        total / f64::from(self.scale).abs() <= FEATURE_BOUND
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
        self.plan_into(z0, horizon, &mut plan);
        plan
    }
}

impl PendingFeatures {
    /// Whether every feature row has been computed.
    pub fn is_complete(&self) -> bool {
        self.remaining == 0
    }

    /// Whether every feature is sure to be finite before any is computed
    /// ([`SpectralPlanner::features_bounded`]).
    pub fn bounded(&self) -> bool {
        self.bounded
    }

    /// Computes feature row `t` of `plan` (the plan this was made with), with
    /// the unfilled rows after it up to [`FEATURE_BLOCK`] in the same
    /// product, if it is not there yet.
    pub fn fill(&mut self, plan: &mut Plan, t: usize) {
        if self.filled.get(t) != Some(&false) {
            return;
        }
        let end = (t..self.filled.len().min(t + FEATURE_BLOCK))
            .find(|&k| self.filled[k])
            .unwrap_or_else(|| self.filled.len().min(t + FEATURE_BLOCK));
        self.fill_range(plan, t, end);
    }

    /// Computes every feature row not computed yet.
    pub fn complete(&mut self, plan: &mut Plan) {
        let mut t = 0;
        while t < self.filled.len() {
            if self.filled[t] {
                t += 1;
                continue;
            }
            let end = (t..self.filled.len())
                .find(|&k| self.filled[k])
                .unwrap_or(self.filled.len());
            self.fill_range(plan, t, end);
            t = end;
        }
    }

    /// Rows `t0..t1`, none computed yet.
    fn fill_range(&mut self, plan: &mut Plan, t0: usize, t1: usize) {
        self.planner.features_into(&self.columns, plan, t0, t1);
        for f in &mut self.filled[t0..t1] {
            *f = true;
        }
        self.remaining -= t1 - t0;
    }
}
