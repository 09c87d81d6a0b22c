//! A trained K-UBM's Koopman matrix refitted by least squares on its own
//! lift: the lift stays as trained and K becomes the one-step operator that
//! best maps each latent state of the demonstrations to the next,
//! `K = C (G + ridge I)^-1` with `G = sum z_t z_t^T`, `C = sum z_{t+1} z_t^T`
//! (KODex's fit, with the learned lift in place of a polynomial one). It
//! separates what the lift learned from what the jointly trained K carries:
//! the least-squares K is unbiased over one step on the data it is fitted to.

use nalgebra::{DMatrix, DVector};

use super::Planner;
use crate::model::ModelError;

/// K fitted on `sequences` of behavioural states (each row-major,
/// `steps x d_xi`, in the model's units: features times its scale), with the
/// number of state pairs it saw.
pub fn fit_koopman(
    planner: &Planner,
    sequences: &[Vec<f32>],
    ridge: f64,
) -> Result<(DMatrix<f32>, usize), ModelError> {
    if !(ridge.is_finite() && ridge >= 0.0) {
        return Err(ModelError::Config(format!(
            "ridge {ridge}: expected a finite number >= 0"
        )));
    }
    let (d_xi, d_z) = (planner.d_xi, planner.d_z);
    let mut g = DMatrix::<f64>::zeros(d_z, d_z);
    let mut c = DMatrix::<f64>::zeros(d_z, d_z);
    let mut pairs = 0usize;
    let lift = |xi: &[f32]| -> DVector<f64> { planner.latent(xi).map(f64::from) };
    for (i, s) in sequences.iter().enumerate() {
        if s.len() % d_xi != 0 {
            return Err(ModelError::Data(format!(
                "sequence {i}: {} values, not whole states of {d_xi}",
                s.len()
            )));
        }
        let mut states = s.chunks_exact(d_xi);
        let Some(first) = states.next() else {
            continue;
        };
        let mut z = lift(first);
        for next in states {
            let z1 = lift(next);
            g.ger(1.0, &z, &z, 1.0);
            c.ger(1.0, &z1, &z, 1.0);
            pairs += 1;
            z = z1;
        }
    }
    if pairs == 0 {
        return Err(ModelError::Data(
            "no consecutive state pairs to fit K on".into(),
        ));
    }
    for i in 0..d_z {
        g[(i, i)] += ridge;
    }
    // K G = C with G symmetric: K^T = G^-1 C^T.
    let kt = match g.clone().cholesky() {
        Some(ch) => ch.solve(&c.transpose()),
        None => g.lu().solve(&c.transpose()).ok_or_else(|| {
            ModelError::Data("the lifted states are degenerate; use a ridge above 0".into())
        })?,
    };
    let k = kt.transpose().map(|v| v as f32);
    if k.iter().any(|v| !v.is_finite()) {
        return Err(ModelError::Data(
            "the refitted K is not finite; use a larger ridge".into(),
        ));
    }
    Ok((k, pairs))
}
