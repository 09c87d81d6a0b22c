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
    assert_eq!(PERCENTILES.len(), 11);
}
