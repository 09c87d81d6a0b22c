//! The KODex baseline at run time: its fixed lift and K rolled out into a
//! plan (fitting lives in `model::kodex`).

use nalgebra::DVector;

use super::Plan;
use crate::model::kodex::Kodex;

/// Plans `horizon` steps from `[x_h, x_o]` (x_o already scaled); actions are
/// `x_h`, features `x_o / scale`.
pub fn plan(model: &Kodex, x0: &[f64], horizon: usize) -> Plan {
    let mut psi = Vec::new();
    model.variant.lift(
        &x0[..model.n_h],
        &x0[model.n_h..model.n_h + model.n_o],
        &mut psi,
    );
    let mut z = DVector::from_vec(psi);
    let mut nz = DVector::zeros(z.len());
    let mut plan = Plan {
        horizon,
        d_q: model.n_h,
        d_feat: model.n_o,
        ..Plan::default()
    };
    let o = 2 * model.n_h;
    for _ in 0..horizon {
        nz.gemv(1.0, &model.k, &z, 0.0);
        std::mem::swap(&mut z, &mut nz);
        plan.actions
            .extend(z.iter().take(model.n_h).map(|&v| v as f32));
        plan.features.extend(
            z.iter()
                .skip(o)
                .take(model.n_o)
                .map(|&v| (v / model.scale) as f32),
        );
    }
    plan
}
