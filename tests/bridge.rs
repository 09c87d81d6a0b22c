//! The safety rules plans pass before they reach a robot: every rule refuses
//! with its name and the step and joint, and the clamp policy reports every
//! change it makes and leaves a plan inside every limit.

use kubm::bridge::safety::*;

fn limits() -> Vec<JointLimits> {
    ["base_x", "finger"]
        .iter()
        .map(|n| JointLimits {
            name: n.to_string(),
            position_min: -1.0,
            position_max: 1.0,
            velocity_max: 2.0,
            acceleration_max: 20.0,
            jerk_max: 1000.0,
        })
        .collect()
}

/// A smooth plan: joint 0 eases from 0 to `to`, joint 1 stays at 0.
fn smooth(steps: usize, to: f64) -> Vec<f64> {
    (0..steps)
        .flat_map(|t| {
            let s = t as f64 / (steps - 1) as f64;
            [to * (3.0 * s * s - 2.0 * s * s * s), 0.0]
        })
        .collect()
}

fn input(p: &[f64]) -> PlanInput<'_> {
    PlanInput {
        positions: p,
        dt_secs: 0.05,
        valid_until_ns: None,
        now_ns: 0,
        measured: Some((&[0.0, 0.0], 0.01)),
    }
}

#[test]
fn a_plan_inside_every_limit_passes_unchanged() {
    let p = smooth(40, 0.5);
    let c = check_plan(&limits(), &SafetyConfig::default(), &input(&p)).unwrap();
    assert_eq!(c.positions, p);
    assert!(c.clamps.is_empty());
}

#[test]
fn each_rule_refuses_with_its_reason() {
    let cfg = SafetyConfig::default();
    let l = limits();
    let refused = |p: &[f64], f: &dyn Fn(&mut PlanInput)| {
        let mut i = input(p);
        f(&mut i);
        check_plan(&l, &cfg, &i).unwrap_err()
    };
    let mut p = smooth(20, 0.5);
    p[7] = f64::NAN;
    let e = refused(&p, &|_| {});
    assert_eq!(e.rule, Rule::Finite);
    assert!(e.reason.contains("step 3 joint finger"), "{e}");

    let p = smooth(40, 1.5);
    let e = refused(&p, &|_| {});
    assert_eq!(e.rule, Rule::Position, "{e}");
    assert!(e.to_string().contains("plan refused (position)"), "{e}");

    // 0.5 in 5 steps of 50 ms: speeds up to 3 units/s.
    let e = refused(&smooth(6, 0.5), &|_| {});
    assert_eq!(e.rule, Rule::Velocity, "{e}");

    // A sudden change of direction within the speed limit.
    let mut p = vec![0.0; 2 * 10];
    for t in 0..10 {
        p[2 * t] = if t < 5 {
            0.09 * t as f64
        } else {
            0.36 - 0.09 * (t - 4) as f64
        };
    }
    let e = refused(&p, &|_| {});
    assert_eq!(e.rule, Rule::Acceleration, "{e}");

    let e = refused(&smooth(40, 0.5), &|i| {
        i.measured = Some((&[0.5, 0.0], 0.01))
    });
    assert_eq!(e.rule, Rule::FirstStep, "{e}");
    assert!(e.reason.contains("joint base_x"), "{e}");

    let e = refused(&smooth(40, 0.5), &|i| i.measured = Some((&[0.0, 0.0], 1.5)));
    assert_eq!(e.rule, Rule::StaleState, "{e}");
    let e = refused(&smooth(40, 0.5), &|i| i.measured = None);
    assert_eq!(e.rule, Rule::StaleState, "{e}");

    let e = refused(&smooth(40, 0.5), &|i| {
        i.valid_until_ns = Some(1_000);
        i.now_ns = 2_000_000;
    });
    assert_eq!(e.rule, Rule::Expired, "{e}");

    let e = refused(&[0.0, 0.0, 0.1], &|_| {});
    assert_eq!(e.rule, Rule::Shape, "{e}");
    let e = refused(&smooth(10, 0.1), &|i| i.dt_secs = 0.0);
    assert_eq!(e.rule, Rule::Shape, "{e}");
}

#[test]
fn jerk_is_refused_even_when_clamping() {
    let mut l = limits();
    // The smooth plan's jerk is about 0.81 units/s^3.
    l[0].jerk_max = 0.5;
    let cfg = SafetyConfig {
        policy: ViolationPolicy::Clamp,
        ..SafetyConfig::default()
    };
    let e = check_plan(&l, &cfg, &input(&smooth(40, 0.5))).unwrap_err();
    assert_eq!(e.rule, Rule::Jerk, "{e}");
}

#[test]
fn clamping_reports_every_change_and_ends_inside_the_limits() {
    let cfg = SafetyConfig {
        policy: ViolationPolicy::Clamp,
        ..SafetyConfig::default()
    };
    let mut l = limits();
    l[0].jerk_max = f64::INFINITY;
    // Too far and too fast: 1.5 in 10 steps.
    let p = smooth(10, 1.5);
    let c = check_plan(&l, &cfg, &input(&p)).unwrap();
    assert!(!c.clamps.is_empty());
    assert!(c.clamps.iter().any(|c| c.rule == Rule::Position));
    assert!(c.clamps.iter().any(|c| c.rule == Rule::Velocity));
    // Every clamp names a step and joint whose value really changed.
    for cl in &c.clamps {
        assert_eq!(cl.joint, "base_x");
        assert_ne!(cl.requested, cl.applied);
    }
    // The result keeps every limit: checking it again with Refuse passes.
    let again = check_plan(&l, &SafetyConfig::default(), &input(&c.positions)).unwrap();
    assert!(again.clamps.is_empty());
    for t in 1..10 {
        let v = (c.positions[2 * t] - c.positions[2 * (t - 1)]) / 0.05;
        assert!(v.abs() <= 2.0 + 1e-9, "step {t}: speed {v}");
    }
}
