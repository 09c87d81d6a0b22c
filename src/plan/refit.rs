//! A trained K-UBM's Koopman matrix refitted by least squares on its own
//! lift, from plain-Rust latents ([`crate::model::refit`] holds the fit and
//! why it exists); what `kubm refit-koopman` runs.

use nalgebra::{DMatrix, DVector};

use super::Planner;
use crate::model::ModelError;
use crate::model::refit::NormalEquations;

/// K fitted on `sequences` of behavioural states (each row-major,
/// `steps x d_xi`, in the model's units: features times its scale), with the
/// number of state pairs it saw.
pub fn fit_koopman(
    planner: &Planner,
    sequences: &[Vec<f32>],
    ridge: f64,
) -> Result<(DMatrix<f32>, usize), ModelError> {
    let d_xi = planner.d_xi;
    let mut eq = NormalEquations::new(planner.d_z);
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
            eq.add(z.as_view(), z1.as_view());
            z = z1;
        }
    }
    eq.solve(ridge)
}
