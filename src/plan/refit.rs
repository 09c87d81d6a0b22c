//! Plain-Rust latent trajectories of a trained K-UBM's lift, what `kubm
//! refit-koopman` fits and chooses K on ([`crate::model::refit`] holds the fit,
//! the choice and why they exist).

use nalgebra::DMatrix;

use super::Planner;
use crate::model::ModelError;

/// Each sequence's latent trajectory (`steps x d_z`, f64) on `planner`'s lift.
pub fn latent_trajectories(
    planner: &Planner,
    sequences: &[Vec<f32>],
) -> Result<Vec<DMatrix<f64>>, ModelError> {
    let d_xi = planner.d_xi;
    let mut out = Vec::with_capacity(sequences.len());
    for (i, s) in sequences.iter().enumerate() {
        if s.len() % d_xi != 0 {
            return Err(ModelError::Data(format!(
                "sequence {i}: {} values, not whole states of {d_xi}",
                s.len()
            )));
        }
        let steps = s.len() / d_xi;
        let mut m = DMatrix::zeros(steps, planner.d_z);
        for (t, xi) in s.chunks_exact(d_xi).enumerate() {
            let z = planner.latent(xi);
            for (j, v) in z.iter().enumerate() {
                m[(t, j)] = f64::from(*v);
            }
        }
        out.push(m);
    }
    Ok(out)
}
