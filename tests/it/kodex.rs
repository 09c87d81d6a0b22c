//! KODex: lift dimensions as in the paper, and exact recovery of a nonlinear
//! system whose lift is closed under its dynamics.

use kubm::model::kodex::{Kodex, LiftVariant};
use kubm::rng::Rng;

#[test]
fn lift_dimensions_match_the_paper_table() {
    // Door group: n_h 28, n_o 128; relocation: n_h 30, n_o 256.
    assert_eq!(LiftVariant::V1.dim(28, 128), 846);
    assert_eq!(LiftVariant::V2.dim(28, 128), 718);
    assert_eq!(LiftVariant::V3.dim(28, 128), 1030);
    assert_eq!(LiftVariant::V1.dim(30, 256), 1293);
    assert_eq!(LiftVariant::V2.dim(30, 256), 1037);
    assert_eq!(LiftVariant::V3.dim(30, 256), 1609);
    let mut out = Vec::new();
    LiftVariant::V3.lift(&[1.0, 2.0, 3.0], &[0.5], &mut out);
    assert_eq!(out.len(), LiftVariant::V3.dim(3, 1));
    assert_eq!(&out[..6], &[1.0, 2.0, 3.0, 1.0, 4.0, 9.0]);
}

/// x_h' = a x_h, x_o' = b x_o + c x_h^2: the span of [x_h, x_o, x_h^2] is closed,
/// and every lift contains it, so least squares recovers the dynamics exactly.
#[test]
fn recovers_a_system_with_a_closed_lift() {
    let (a, b, c) = (0.9, 0.8, 0.5);
    let step = |x: [f64; 2]| [a * x[0], b * x[1] + c * x[0] * x[0]];
    let mut rng = Rng::new(3);
    let mut seqs = Vec::new();
    for _ in 0..20 {
        let mut x = [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)];
        let mut s = Vec::new();
        for _ in 0..15 {
            s.extend_from_slice(&x);
            x = step(x);
        }
        seqs.push(s);
    }
    for variant in [LiftVariant::V1, LiftVariant::V2, LiftVariant::V3] {
        let model = Kodex::fit(&seqs, 1, 1, variant, 0.0, 1.0).unwrap();
        let mut x = [0.7, -0.4];
        let plan = kubm::plan::kodex::plan(&model, &x, 40);
        for t in 0..40 {
            x = step(x);
            let (pa, pf) = (f64::from(plan.action(t)[0]), f64::from(plan.feature(t)[0]));
            assert!(
                (pa - x[0]).abs() < 1e-4 && (pf - x[1]).abs() < 1e-4,
                "{variant:?} step {t}: ({pa}, {pf}) vs {x:?}"
            );
        }
        // The rows of the closed coordinates are the true dynamics.
        assert!(
            (model.k[(0, 0)] - a).abs() < 1e-6,
            "{variant:?}: {}",
            model.k[(0, 0)]
        );
        assert!((model.k[(2, 2)] - b).abs() < 1e-6 && (model.k[(2, 1)] - c).abs() < 1e-6);
    }
}

#[test]
fn too_little_data_is_an_error() {
    let e = Kodex::fit(&[vec![1.0, 2.0]], 1, 1, LiftVariant::V2, 0.0, 1.0).unwrap_err();
    assert!(e.to_string().contains("no consecutive state pairs"), "{e}");
}
