//! The spectral form of a plan. With `K = V diag(lambda) V^-1`,
//! `z_t = V diag(lambda^t) c` where `c = V^-1 z_0`: any step evaluates directly,
//! and a whole plan is two real matrix products
//! `Re(P V_out^T) = P_re V_re^T - P_im V_im^T` with `P[t, i] = c_i lambda_i^(t+1)`,
//! over only the latent coordinates that are read out (actions, features).

use faer::c64;
use nalgebra::{DMatrix, DVector};

use super::{Plan, Planner};
use crate::model::ModelError;

/// A planner in K's eigenbasis.
#[derive(Debug, Clone)]
pub struct SpectralPlanner {
    pub d_q: usize,
    pub d_feat: usize,
    pub d_z: usize,
    scale: f32,
    eigenvalues: Vec<c64>,
    /// `V^-1`, row-major `d_z x d_z`.
    v_inv: Vec<c64>,
    /// Rows of V for the read-out coordinates, transposed: `d_z x d_out`, real and imaginary parts.
    vt_re: DMatrix<f32>,
    vt_im: DMatrix<f32>,
    /// `max |V| * max |V^-1|`-style bound on how far the spectral form may drift from the rollout.
    pub conditioning: f64,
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
        let lu = v.partial_piv_lu();
        let inv = faer::linalg::solvers::DenseSolveCore::inverse(&lu);
        let mut v_inv = Vec::with_capacity(n * n);
        let mut max_inv = 0.0f64;
        for i in 0..n {
            for j in 0..n {
                let x = inv[(i, j)];
                if !(x.re.is_finite() && x.im.is_finite()) {
                    return Err(ModelError::Config(
                        "K is defective: its eigenvectors are not invertible".into(),
                    ));
                }
                max_inv = max_inv.max(x.norm());
                v_inv.push(x);
            }
        }
        let d_out = d_q + d_feat;
        let vt_re = DMatrix::from_fn(n, d_out, |i, o| u[(o, i)].re as f32);
        let vt_im = DMatrix::from_fn(n, d_out, |i, o| u[(o, i)].im as f32);
        let max_v = (0..n)
            .flat_map(|i| (0..n).map(move |j| (i, j)))
            .map(|(i, j)| u[(i, j)].norm())
            .fold(0.0, f64::max);
        Ok(Self {
            d_q,
            d_feat,
            d_z: n,
            scale,
            eigenvalues,
            v_inv,
            vt_re,
            vt_im,
            conditioning: max_v * max_inv * n as f64,
        })
    }

    pub fn from_planner(p: &Planner) -> Result<Self, ModelError> {
        Self::new(p.koopman(), p.d_q, p.d_feat, p.scale)
    }

    pub fn eigenvalues(&self) -> &[c64] {
        &self.eigenvalues
    }

    /// `c = V^-1 z_0`.
    pub fn coefficients(&self, z0: &DVector<f32>) -> Vec<c64> {
        let n = self.d_z;
        (0..n)
            .map(|i| {
                let row = &self.v_inv[i * n..(i + 1) * n];
                row.iter()
                    .zip(z0.iter())
                    .fold(c64::new(0.0, 0.0), |acc, (a, &z)| acc + *a * f64::from(z))
            })
            .collect()
    }

    /// Actions and features at plan step `t` (1-based: `z_t = K^t z_0`), written to
    /// `action` (`d_q`) and `feature` (`d_feat`, unscaled).
    pub fn at(&self, coeffs: &[c64], t: usize, action: &mut [f32], feature: &mut [f32]) {
        let p: Vec<c64> = coeffs
            .iter()
            .zip(&self.eigenvalues)
            .map(|(c, l)| *c * l.powi(t as i32))
            .collect();
        let inv = 1.0 / self.scale;
        for o in 0..self.d_q + self.d_feat {
            let mut acc = 0.0f64;
            for (i, pi) in p.iter().enumerate() {
                acc +=
                    pi.re * f64::from(self.vt_re[(i, o)]) - pi.im * f64::from(self.vt_im[(i, o)]);
            }
            if o < self.d_q {
                action[o] = acc as f32;
            } else {
                feature[o - self.d_q] = acc as f32 * inv;
            }
        }
    }

    /// A whole plan of `horizon` steps from `z0`.
    pub fn plan(&self, z0: &DVector<f32>, horizon: usize) -> Plan {
        let coeffs = self.coefficients(z0);
        let n = self.d_z;
        let mut p_re = DMatrix::<f32>::zeros(horizon, n);
        let mut p_im = DMatrix::<f32>::zeros(horizon, n);
        for (i, (c, l)) in coeffs.iter().zip(&self.eigenvalues).enumerate() {
            let mut x = *c;
            for t in 0..horizon {
                x *= *l;
                p_re[(t, i)] = x.re as f32;
                p_im[(t, i)] = x.im as f32;
            }
        }
        let d_out = self.d_q + self.d_feat;
        let mut out = DMatrix::<f32>::zeros(horizon, d_out);
        out.gemm(1.0, &p_re, &self.vt_re, 0.0);
        out.gemm(-1.0, &p_im, &self.vt_im, 1.0);
        let inv = 1.0 / self.scale;
        let mut plan = Plan {
            horizon,
            d_q: self.d_q,
            d_feat: self.d_feat,
            actions: Vec::with_capacity(horizon * self.d_q),
            features: Vec::with_capacity(horizon * self.d_feat),
        };
        for t in 0..horizon {
            for o in 0..d_out {
                if o < self.d_q {
                    plan.actions.push(out[(t, o)]);
                } else {
                    plan.features.push(out[(t, o)] * inv);
                }
            }
        }
        plan
    }
}
