//! Open-loop evaluation metrics.

use kubm::eval::open_loop::{PERCENTILES, is_arm_joint, rms_jerk};

#[test]
fn jerk_of_a_cubic_is_six() {
    let dt = 0.05;
    // Column 0: x = t^3 (jerk 6); column 1: a straight line (jerk 0).
    let traj: Vec<f32> = (0..20)
        .flat_map(|i| {
            let t = i as f64 * dt;
            [(t * t * t) as f32, (2.0 * t) as f32]
        })
        .collect();
    let j = rms_jerk(&traj, 2, &[0], dt);
    assert!((j - 6.0).abs() < 0.05, "{j}");
    assert!(rms_jerk(&traj, 2, &[1], dt) < 0.05);
    assert_eq!(rms_jerk(&traj[..6], 2, &[0], dt), 0.0, "fewer than 4 steps");
}

#[test]
fn arm_and_hand_joints_are_told_apart() {
    assert!(is_arm_joint("base_x") && is_arm_joint("shoulder_pan") && is_arm_joint("Wrist_2"));
    assert!(!is_arm_joint("left_j1") && !is_arm_joint("thumb_tip"));
    // Adroit's arm and wrist; its fingers are the hand.
    assert!(is_arm_joint("ARTz") && is_arm_joint("ARRx") && is_arm_joint("WRJ0"));
    assert!(!is_arm_joint("FFJ3") && !is_arm_joint("THJ0") && !is_arm_joint("LFJ4"));
    assert_eq!(PERCENTILES.len(), 11);
}

#[test]
fn the_mean_of_the_training_commands_plans_the_same_whatever_the_scene() {
    use kubm::eval::mean_plan::MeanCommands;
    use kubm::monitor::PlanSource;
    let mut eps = crate::common::small_episodes(kubm::sim::tasks::TaskKind::Open, 2, 6);
    let d = eps[0].d_q();
    for (k, ep) in eps.iter_mut().enumerate() {
        for v in ep.a.data.iter_mut() {
            *v = k as f64; // episode 0 commands 0, episode 1 commands 1
        }
    }
    eps[1].a.data.truncate(4 * d);
    eps[1].q.data.truncate(4 * d);
    eps[1].stamps_ns.truncate(4);
    let refs: Vec<_> = eps.iter().collect();
    let mean = MeanCommands::new(&refs).unwrap();
    assert_eq!((mean.d_q(), mean.steps()), (d, 6));
    let q = vec![9.0; d];
    let plan = mean.plan_from(&q, &[], &[], 8);
    assert_eq!(plan.horizon, 8);
    // Steps 0-3 average both episodes, 4-5 only the longer one, then held.
    assert!(plan.action(0).iter().all(|&v| (v - 0.5).abs() < 1e-6));
    assert!(plan.action(4).iter().all(|&v| v == 0.0));
    assert_eq!(plan.action(7), plan.action(5));
    assert_eq!(
        plan,
        mean.plan_from(&[0.0; 1], &[], &[1.0], 8),
        "the scene does not matter"
    );
    assert!(MeanCommands::new(&[]).is_none());
}
