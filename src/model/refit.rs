//! The one-step least-squares Koopman matrix over pairs of latent states,
//! `K = C (G + ridge I)^-1` with `G = sum z_t z_t^T` and `C = sum z_{t+1} z_t^T`:
//! what `kubm refit-koopman` and the training option `kubm.koopman_refit` put in
//! place of the jointly trained K (KODex's fit, with the learned lift).

use nalgebra::{DMatrix, DVectorView};

use super::ModelError;

/// The ridge both the command and the training option use unless told otherwise.
pub const DEFAULT_RIDGE: f64 = 1e-6;

/// A ridge the fit can use: finite and at least 0.
pub fn check_ridge(ridge: f64) -> Result<(), ModelError> {
    if ridge.is_finite() && ridge >= 0.0 {
        Ok(())
    } else {
        Err(ModelError::Config(format!(
            "ridge {ridge}: expected a finite number >= 0"
        )))
    }
}

/// Sums of the normal equations, filled pair by pair.
pub struct NormalEquations {
    g: DMatrix<f64>,
    c: DMatrix<f64>,
    pairs: usize,
}

impl NormalEquations {
    pub fn new(d_z: usize) -> Self {
        Self {
            g: DMatrix::zeros(d_z, d_z),
            c: DMatrix::zeros(d_z, d_z),
            pairs: 0,
        }
    }

    /// Adds the pair `z_t -> z_{t+1}` (both `d_z` long).
    pub fn add(&mut self, z: DVectorView<'_, f64>, next: DVectorView<'_, f64>) {
        self.g.ger(1.0, &z, &z, 1.0);
        self.c.ger(1.0, &next, &z, 1.0);
        self.pairs += 1;
    }

    pub fn pairs(&self) -> usize {
        self.pairs
    }

    /// K (`d_z x d_z`, `z_{t+1} = K z_t`) and the number of pairs.
    pub fn solve(mut self, ridge: f64) -> Result<(DMatrix<f32>, usize), ModelError> {
        check_ridge(ridge)?;
        if self.pairs == 0 {
            return Err(ModelError::Data(
                "no consecutive state pairs to fit K on".into(),
            ));
        }
        for i in 0..self.g.nrows() {
            self.g[(i, i)] += ridge;
        }
        // K G = C with G symmetric: K^T = G^-1 C^T.
        let ct = self.c.transpose();
        let kt = match self.g.clone().cholesky() {
            Some(ch) => ch.solve(&ct),
            None => self.g.lu().solve(&ct).ok_or_else(|| {
                ModelError::Data("the lifted states are degenerate; use a ridge above 0".into())
            })?,
        };
        let k = kt.transpose().map(|v| v as f32);
        if k.iter().any(|v| !v.is_finite()) {
            return Err(ModelError::Data(
                "the least-squares K is not finite; use a larger ridge".into(),
            ));
        }
        Ok((k, self.pairs))
    }
}
