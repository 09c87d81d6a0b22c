//! The runtime monitor: error metrics, trigger rule, plan splicing, replanning,
//! and the threshold sweep over stored traces.

use kubm::eval::tune::{
    ErrorTrace, SweepPoint, candidates, recommend, sweep, sweep_shaped, threshold_grid,
    threshold_grid_shaped,
};
use kubm::monitor::{
    BlendShape, ErrorMetric, Follower, Monitor, MonitorConfig, MonitorInput, PlanSource, PointsAt,
    ReplanReason, SHAPE_FLOOR, SpliceConfig, StepStatus, TriggerRule, TriggerState, closest_index,
    cosine_error, motion_error, point_errors, threshold_shape, triggers, triggers_shaped,
};
use kubm::plan::Plan;

fn rule(threshold: f64, debounce: usize, cooldown_steps: usize) -> TriggerRule {
    TriggerRule {
        threshold,
        debounce,
        cooldown_steps,
    }
}

fn trace(values: &[f64]) -> Vec<Option<f64>> {
    values
        .iter()
        .map(|&v| if v < 0.0 { None } else { Some(v) })
        .collect()
}

#[test]
fn debounce_needs_consecutive_steps_above() {
    // -1 stands for a step with nothing to compare.
    let e = trace(&[0.0, 5.0, 0.0, 5.0, 5.0, 0.0, 5.0, 5.0, 5.0]);
    assert_eq!(triggers(&e, &rule(1.0, 1, 0)), vec![1, 3, 4, 6, 7, 8]);
    assert_eq!(triggers(&e, &rule(1.0, 2, 0)), vec![4, 7]);
    assert_eq!(triggers(&e, &rule(1.0, 3, 0)), vec![8]);
    // Exactly at the threshold is not above it.
    assert!(triggers(&trace(&[1.0, 1.0, 1.0]), &rule(1.0, 1, 0)).is_empty());
}

#[test]
fn cooldown_holds_off_new_triggers() {
    let e = trace(&[5.0; 12]);
    assert_eq!(triggers(&e, &rule(1.0, 1, 3)), vec![0, 4, 8]);
    assert_eq!(triggers(&e, &rule(1.0, 2, 3)), vec![1, 6, 11]);
    let mut s = TriggerState::default();
    let r = rule(1.0, 1, 2);
    let statuses: Vec<StepStatus> = [5.0, 5.0, 5.0, 0.0, 5.0]
        .iter()
        .map(|&v| s.update(&r, Some(v)))
        .collect();
    assert_eq!(
        statuses,
        vec![
            StepStatus::Trigger,
            StepStatus::Cooldown,
            StepStatus::Cooldown,
            StepStatus::Below,
            StepStatus::Trigger
        ]
    );
}

#[test]
fn blackout_never_triggers_and_breaks_a_run() {
    let dark = trace(&[-1.0; 30]);
    assert!(triggers(&dark, &rule(0.0, 1, 0)).is_empty());
    let mut s = TriggerState::default();
    assert_eq!(s.update(&rule(0.0, 1, 0), None), StepStatus::NoTracks);
    // Two above, a dark step, two above: debounce 3 never completes.
    let e = trace(&[5.0, 5.0, -1.0, 5.0, 5.0]);
    assert!(triggers(&e, &rule(1.0, 3, 0)).is_empty());
    assert_eq!(triggers(&e, &rule(1.0, 2, 0)), vec![1, 4]);
}

#[test]
fn point_errors_use_only_visible_points() {
    let pred = [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [100.0, 100.0]];
    let obs = [[3.0, 4.0], [13.0, 4.0], [3.0, 14.0], [0.0, 0.0]];
    let mut vis = [true, true, true, false];
    let e = point_errors(&pred, &obs, &vis, 1);
    assert_eq!((e.visible, e.excluded), (3, 1));
    assert!((e.centroid_px.unwrap() - 5.0).abs() < 1e-9);
    assert!((e.mean_point_px.unwrap() - 5.0).abs() < 1e-9);
    // The hidden point's huge offset would count if it were visible.
    vis[3] = true;
    let e = point_errors(&pred, &obs, &vis, 1);
    assert!(e.mean_point_px.unwrap() > 30.0);
    // Too few visible points: no value.
    let e = point_errors(&pred, &obs, &[false, true, false, false], 2);
    assert_eq!((e.centroid_px, e.visible, e.excluded), (None, 1, 3));
    assert!(cosine_error(&[1.0, 0.0], &[1.0, 0.0]).abs() < 1e-12);
    assert!((cosine_error(&[1.0, 0.0], &[0.0, 2.0]) - 1.0).abs() < 1e-12);
    assert_eq!(
        ErrorMetric::parse("mean-point"),
        Some(ErrorMetric::MeanPoint)
    );
}

fn ramp_plan(horizon: usize, d_q: usize, from: f32, step: f32) -> Plan {
    Plan {
        horizon,
        d_q,
        d_feat: 2,
        actions: (0..horizon * d_q)
            .map(|i| from + step * (i / d_q) as f32)
            .collect(),
        features: vec![0.0; horizon * 2],
    }
}

#[test]
fn closest_index_finds_the_nearest_plan_step() {
    let p = ramp_plan(30, 2, 0.0, 0.1);
    assert_eq!(closest_index(&p, &[1.02, 1.02], 30), 10);
    assert_eq!(closest_index(&p, &[1.02, 1.02], 5), 4, "search is bounded");
    assert_eq!(closest_index(&p, &[-5.0, -5.0], 30), 0);
}

#[test]
fn splice_never_jumps_more_than_the_limit() {
    let limit = 0.05;
    let cfg = SpliceConfig {
        blend_steps: 5,
        search_steps: 20,
        max_step_delta: vec![limit],
        blend: BlendShape::Linear,
    };
    let mut f = Follower::new(ramp_plan(100, 3, 0.0, 0.01), 0, 0, &cfg);
    let mut cmds: Vec<Vec<f64>> = (0..20).map(|t| f.command(t)).collect();
    // A new plan far from the current command (a jump of ~2).
    f.switch(ramp_plan(100, 3, 2.0, 0.01), 1, 20, 0, &cfg);
    cmds.extend((20..100).map(|t| f.command(t)));
    let max_jump = cmds
        .windows(2)
        .flat_map(|w| w[0].iter().zip(&w[1]).map(|(a, b)| (b - a).abs()))
        .fold(0.0, f64::max);
    assert!(max_jump <= limit + 1e-12, "jump {max_jump}");
    // It does reach the new plan and then follows it.
    let last = &cmds[99];
    assert!((last[0] - (2.0 + 0.01 * 79.0)).abs() < 1e-5, "{last:?}");

    // Without a step limit, the blend alone spreads the gap over the blend steps.
    let free = SpliceConfig {
        max_step_delta: Vec::new(),
        ..cfg.clone()
    };
    let mut f = Follower::new(ramp_plan(100, 1, 0.0, 0.0), 0, 0, &free);
    let c0 = f.command(0)[0];
    f.switch(ramp_plan(100, 1, 1.0, 0.0), 1, 1, 0, &free);
    let steps: Vec<f64> = (1..8).map(|t| f.command(t)[0]).collect();
    assert!(
        (steps[0] - c0 - 0.2).abs() < 1e-6,
        "first blend step is 1/5 of the gap: {steps:?}"
    );
    assert!((steps[4] - 1.0).abs() < 1e-6 && (steps[6] - 1.0).abs() < 1e-6);
    // Per-joint limits.
    let per_joint = SpliceConfig {
        blend_steps: 0,
        max_step_delta: vec![0.1, 0.5],
        ..cfg
    };
    let mut f = Follower::new(ramp_plan(10, 2, 0.0, 0.0), 0, 0, &per_joint);
    f.command(0);
    f.switch(ramp_plan(10, 2, 1.0, 0.0), 1, 1, 0, &per_joint);
    let c = f.command(1);
    assert!(
        (c[0] - 0.1).abs() < 1e-9 && (c[1] - 0.5).abs() < 1e-9,
        "{c:?}"
    );
}

/// Largest third difference of a command sequence (joint 0).
fn max_jerk(cmds: &[Vec<f64>]) -> f64 {
    cmds.windows(4)
        .map(|w| (w[3][0] - 3.0 * w[2][0] + 3.0 * w[1][0] - w[0][0]).abs())
        .fold(0.0, f64::max)
}

/// Sum of squared third differences of a command sequence (joint 0).
fn jerk_energy(cmds: &[Vec<f64>]) -> f64 {
    cmds.windows(4)
        .map(|w| (w[3][0] - 3.0 * w[2][0] + 3.0 * w[1][0] - w[0][0]).powi(2))
        .sum()
}

#[test]
fn min_jerk_splice_turns_the_motion_without_keeping_the_old_course() {
    // The robot moves at +0.02 per step; after a perturbation the new plan
    // starts 0.1 behind and moves the other way. A replan at step 30.
    let blend_steps = 8;
    let run = |blend: BlendShape| {
        let cfg = SpliceConfig {
            blend_steps,
            search_steps: 1,
            max_step_delta: Vec::new(),
            blend,
        };
        let mut f = Follower::new(ramp_plan(100, 1, 0.0, 0.02), 0, 0, &cfg);
        let mut cmds: Vec<Vec<f64>> = (0..30).map(|t| f.command(t)).collect();
        f.switch(ramp_plan(100, 1, 0.5, -0.02), 1, 30, 0, &cfg);
        cmds.extend((30..60).map(|t| f.command(t)));
        cmds
    };
    let (mj, smooth) = (run(BlendShape::MinJerk), run(BlendShape::Smooth));
    assert_eq!(mj[..30], smooth[..30]);
    let new_plan = |t: usize| 0.5 - 0.02 * (t - 30) as f64;
    // From the blend's last step on, exactly the new plan.
    for (t, c) in mj.iter().enumerate().skip(30 + blend_steps - 1) {
        assert!((c[0] - new_plan(t)).abs() < 1e-6, "step {t}: {c:?}");
    }
    // It leaves with the motion the commands had: no stop, no kick.
    let v = |c: &[Vec<f64>], t: usize| c[t][0] - c[t - 1][0];
    assert!((v(&mj, 30) - 0.02).abs() < 0.01, "{}", v(&mj, 30));
    // The old plan's course is not kept: the smooth blend goes on past where
    // the commands were and the least-jerk path turns back sooner.
    let peak = |c: &[Vec<f64>]| c[30..].iter().map(|x| x[0]).fold(f64::MIN, f64::max);
    assert!(
        peak(&mj) < peak(&smooth),
        "{} vs {}",
        peak(&mj),
        peak(&smooth)
    );
    // Less jerk over the splice than the crossfade between the two courses.
    let window = |c: &[Vec<f64>]| c[26..30 + blend_steps + 3].to_vec();
    let (em, es) = (jerk_energy(&window(&mj)), jerk_energy(&window(&smooth)));
    assert!(em < es, "min-jerk {em:.3e} vs smooth {es:.3e}");
    // Without a command yet there is nothing to leave from: the plan at once.
    let cfg = SpliceConfig {
        blend: BlendShape::MinJerk,
        ..SpliceConfig::default()
    };
    let mut f = Follower::new(ramp_plan(10, 1, 0.0, 0.1), 0, 0, &cfg);
    f.switch(ramp_plan(10, 1, 3.0, 0.1), 1, 0, 0, &cfg);
    assert!((f.command(0)[0] - 3.0).abs() < 1e-6);
}

#[test]
fn smooth_splice_keeps_the_motion_going() {
    // The robot moves at 0.02 per step; the new plan moves the same way but
    // 0.06 further on. A replan at step 30.
    let run = |blend: BlendShape| {
        let cfg = SpliceConfig {
            blend_steps: 5,
            search_steps: 1,
            max_step_delta: Vec::new(),
            blend,
        };
        let mut f = Follower::new(ramp_plan(100, 1, 0.0, 0.02), 0, 0, &cfg);
        let mut cmds: Vec<Vec<f64>> = (0..30).map(|t| f.command(t)).collect();
        f.switch(ramp_plan(100, 1, 30.0 * 0.02 + 0.06, 0.02), 1, 30, 0, &cfg);
        cmds.extend((30..60).map(|t| f.command(t)));
        cmds
    };
    let (smooth, linear) = (run(BlendShape::Smooth), run(BlendShape::Linear));
    for cmds in [&smooth, &linear] {
        // Both end on the new plan.
        assert!(
            (cmds[59][0] - (0.66 + 0.02 * 29.0)).abs() < 1e-5,
            "{:?}",
            cmds[59]
        );
    }
    // Before the splice both follow the first plan exactly.
    assert_eq!(smooth[..30], linear[..30]);
    // The linear blend from the held command stops the motion for a step:
    // its velocity falls from 0.02 per step at the splice.
    let v = |c: &[Vec<f64>], t: usize| c[t][0] - c[t - 1][0];
    assert!(v(&linear, 30) < 0.02, "{}", v(&linear, 30));
    assert!(v(&smooth, 30) >= 0.02 - 1e-6, "{}", v(&smooth, 30));
    let (js, jl) = (max_jerk(&smooth), max_jerk(&linear));
    assert!(js < 0.5 * jl, "smooth {js:.4} vs linear {jl:.4}");
}

#[test]
fn a_replan_during_a_blend_continues_from_the_blended_commands() {
    // Plans 0.5 apart, one every 3 steps while each blend takes 10: every
    // switch lands inside the previous blend. Leaving the bare plan there
    // (what the outgoing plan alone gives) jumps by about half the gap; the
    // blend from what was being commanded stays within the smooth ramp.
    let cfg = SpliceConfig {
        blend_steps: 10,
        search_steps: 1,
        max_step_delta: Vec::new(),
        blend: BlendShape::Smooth,
    };
    let mut f = Follower::new(ramp_plan(100, 1, 0.0, 0.0), 0, 0, &cfg);
    let mut cmds: Vec<Vec<f64>> = (0..10).map(|t| f.command(t)).collect();
    for (k, at) in [10usize, 13, 16, 19].into_iter().enumerate() {
        let level = 0.5 * (k + 1) as f32;
        f.switch(ramp_plan(100, 1, level, 0.0), k + 1, at, 0, &cfg);
        cmds.extend((at..at + 3).map(|t| f.command(t)));
    }
    cmds.extend((22..40).map(|t| f.command(t)));
    let steps: Vec<f64> = cmds.windows(2).map(|w| (w[1][0] - w[0][0]).abs()).collect();
    let largest = steps.iter().copied().fold(0.0, f64::max);
    // Blending from the bare outgoing plan jumped 0.44 at each of these
    // switches; from the blended commands no step exceeds 0.17.
    assert!(largest < 0.2, "largest step {largest}: {steps:?}");
    assert!(
        (cmds[39][0] - 2.0).abs() < 1e-6,
        "ends on the last plan: {:?}",
        cmds[39]
    );
    // Monotone: never back towards an older plan.
    assert!(
        cmds.windows(2).all(|w| w[1][0] >= w[0][0] - 1e-12),
        "{cmds:?}"
    );
}

/// Step `t` of four points at (10, 10) that are moved 20 px along x from
/// step `at` on, seen by a 2-joint robot standing at 0.
fn moved_at(at: usize, t: usize) -> MonitorInput<'static> {
    static START: [[f32; 2]; 4] = [[10.0, 10.0]; 4];
    static MOVED: [[f32; 2]; 4] = [[30.0, 10.0]; 4];
    MonitorInput {
        step: t,
        q: &[0.0, 0.0],
        points_px: if t < at { &START } else { &MOVED },
        visible: &[true; 4],
        feature: None,
        goal: &[],
    }
}

/// A toy model: the feature is the centroid (x, y) of the points, the plan
/// keeps it constant and moves every joint by +0.01 per step from `q`; a
/// predicted feature stands for 4 points at that centroid.
struct Toy;

impl PlanSource for Toy {
    fn d_q(&self) -> usize {
        2
    }
    fn observe_feature(&self, points_px: &[[f32; 2]]) -> Option<Vec<f32>> {
        let n = points_px.len() as f32;
        let (sx, sy) = points_px
            .iter()
            .fold((0.0, 0.0), |(x, y), p| (x + p[0], y + p[1]));
        Some(vec![sx / n, sy / n])
    }
    fn plan_from(&self, q: &[f64], feature: &[f32], _goal: &[f64], horizon: usize) -> Plan {
        Plan {
            horizon,
            d_q: 2,
            d_feat: 2,
            actions: (0..horizon)
                .flat_map(|t| q.iter().map(move |&v| (v + 0.01 * (t + 1) as f64) as f32))
                .collect(),
            features: (0..horizon).flat_map(|_| feature.to_vec()).collect(),
        }
    }
    fn predicted_points(&self, feature: &[f32]) -> Option<Vec<[f32; 2]>> {
        Some(vec![[feature[0], feature[1]]; 4])
    }
}

#[test]
fn a_threshold_shape_follows_the_nominal_error_quantile_and_scales_the_rule() {
    // Ten nominal traces whose error grows by 1 per step, trace i by (1 + i/10).
    let traces: Vec<Vec<Option<f64>>> = (0..10)
        .map(|i| {
            (0..20)
                .map(|t| {
                    let v = t as f64 * (1.0 + i as f64 / 10.0);
                    (t != 3).then_some(v)
                })
                .collect()
        })
        .collect();
    let shape = threshold_shape(traces.iter().map(|t| t.as_slice()));
    assert_eq!(shape.len(), 20);
    // The 90 % quantile (rounded index 8 of 10) is trace 8: t * 1.8, so the
    // shape is t / 19 raised to the floor; step 3 has no value and keeps step 2's.
    for (t, v) in shape.iter().enumerate() {
        let level = if t == 3 { 2.0 } else { t as f64 } / 19.0;
        assert!((v - level.max(SHAPE_FLOOR)).abs() < 1e-12, "step {t}: {v}");
    }
    assert_eq!(*shape.last().unwrap(), 1.0);
    assert!(shape.windows(2).all(|w| w[1] >= w[0]));
    assert!(threshold_shape(std::iter::empty()).is_empty());
    assert!(threshold_shape([&[None, Some(0.0)][..]]).is_empty());

    // The rule at step k fires above threshold * shape[k], past the end at
    // the last value; the live monitor uses the same thresholds.
    let e = trace(&[3.0, 3.0, 3.0, 7.0, 7.0, 11.0, 11.0]);
    let sh = [0.25, 0.25, 0.5, 0.5, 1.0];
    assert_eq!(
        triggers_shaped(&e, &rule(10.0, 1, 0), &sh),
        vec![0, 1, 3, 5, 6]
    );
    assert_eq!(triggers_shaped(&e, &rule(10.0, 1, 0), &[]), vec![5, 6]);
    let cfg = MonitorConfig {
        rule: rule(10.0, 1, 0),
        threshold_shape: sh.to_vec(),
        ..MonitorConfig::default()
    };
    assert_eq!(
        (0..7).map(|k| cfg.threshold_at(k)).collect::<Vec<_>>(),
        vec![2.5, 2.5, 5.0, 5.0, 10.0, 10.0, 10.0]
    );
    // Sweeping `rule.threshold` with a shape: the grid is over error / shape.
    let tr = ErrorTrace {
        errors: e.clone(),
        event_step: None,
    };
    let grid = threshold_grid_shaped(&[&tr], 200, &sh);
    assert!(grid.iter().all(|g| {
        [6.0, 7.0, 11.0, 12.0, 14.0]
            .iter()
            .any(|v| (g - v).abs() < 1e-12)
    }));
    let per = ErrorTrace {
        errors: e,
        event_step: Some(3),
    };
    let pts = sweep_shaped(&[&tr], &[&per], &[10.0], &[1], 0, &sh);
    assert_eq!(pts[0].trigger_ratio, 1.0);
    assert_eq!(pts[0].early_triggers_per_episode, 2.0);

    // A shape that is not finite and positive is refused, naming the key.
    for bad in [vec![0.5, 0.0], vec![f64::NAN], vec![-1.0]] {
        let c = MonitorConfig {
            threshold_shape: bad,
            ..MonitorConfig::default()
        };
        let err = c.validate(2).unwrap_err().to_string();
        assert!(err.contains("threshold_shape"), "{err}");
    }
    let text = toml::to_string(&cfg).unwrap();
    assert_eq!(MonitorConfig::from_toml(&text, 2).unwrap(), cfg);
    assert!(
        !toml::to_string(&MonitorConfig::default())
            .unwrap()
            .contains("threshold_shape")
    );
}

#[test]
fn a_shaped_threshold_runs_live_as_the_stored_trace_rule_says() {
    // The object drifts 0.25 px per step and jumps 3 px at step 17: one
    // threshold of 8 px sees the jump only at step 26, when drift and jump
    // add up; a shape that follows the drift (counted in steps since the
    // monitor's first, step 5) sees the jump at once.
    let sh: Vec<f64> = (0..30)
        .map(|k| ((k as f64 + 2.0) / 31.0).min(1.0))
        .collect();
    let run = |shape: Vec<f64>| {
        let cfg = MonitorConfig {
            rule: rule(8.0, 1, 100),
            horizon: 40,
            min_visible: 2,
            replan: false,
            threshold_shape: shape,
            ..MonitorConfig::default()
        };
        let mut m: Option<Monitor<Toy>> = None;
        for t in 5..35 {
            let x = 10.0 + (t - 5) as f32 * 0.25 + if t >= 17 { 3.0 } else { 0.0 };
            let pts = [[x, 10.0]; 4];
            let input = MonitorInput {
                step: t,
                q: &[0.0, 0.0],
                points_px: &pts,
                visible: &[true; 4],
                feature: None,
                goal: &[],
            };
            let mon = match m.as_mut() {
                Some(mon) => mon,
                None => m.insert(Monitor::start(&Toy, cfg.clone(), &input).unwrap()),
            };
            mon.step(&input).unwrap();
        }
        m.unwrap().into_trace()
    };
    let flat = run(Vec::new());
    let shaped = run(sh.clone());
    let errors = shaped.errors();
    // Live and stored-trace rules agree (trace step k is the k-th since the first).
    assert_eq!(
        shaped
            .steps
            .iter()
            .filter(|s| s.status == StepStatus::Trigger)
            .count(),
        triggers_shaped(&errors, &rule(8.0, 1, 100), &sh).len()
    );
    let at: Vec<usize> = triggers_shaped(&errors, &rule(8.0, 1, 100), &sh)
        .into_iter()
        .map(|k| k + 5)
        .collect();
    assert_eq!(shaped.trigger_steps(), at);
    for (k, s) in shaped.steps.iter().enumerate() {
        assert!((s.threshold - 8.0 * sh[k]).abs() < 1e-12);
    }
    assert!(flat.steps.iter().all(|s| s.threshold == 8.0));
    assert_eq!(shaped.trigger_steps(), vec![17]);
    assert_eq!(flat.trigger_steps(), vec![26]);
}

#[test]
fn monitor_replans_when_the_object_moves_and_not_in_the_dark() {
    let cfg = MonitorConfig {
        rule: rule(5.0, 2, 5),
        horizon: 50,
        min_visible: 2,
        ..MonitorConfig::default()
    };
    // The object sits at (10, 10), jumps to (30, 10) at step 10; the camera
    // is dark at steps 25..30.
    let trace = run_toy(&cfg, [0.0; 2], 40, |t| {
        (
            [[if t < 10 { 10.0 } else { 30.0 }, 10.0]; 4],
            !(25..30).contains(&t),
        )
    });
    assert_eq!(trace.steps.len(), 40);
    assert_eq!(trace.replans.len(), 1, "{:?}", trace.replans);
    let r = &trace.replans[0];
    // Debounce 2: steps 10 and 11 are above, the trigger fires at 11.
    assert_eq!(
        (r.step, r.reason, r.old_plan, r.new_plan),
        (11, ReplanReason::Monitor, 0, 1)
    );
    assert!((r.error.unwrap() - 20.0).abs() < 1e-4 && r.threshold == 5.0);
    assert_eq!(trace.plans.len(), 2);
    assert_eq!(trace.steps[10].status, StepStatus::Above { run: 1 });
    assert_eq!(trace.steps[11].status, StepStatus::Trigger);
    // After the replan the new plan predicts the moved object.
    assert!(trace.steps[12].error.unwrap() < 1e-4);
    for s in &trace.steps[25..30] {
        assert_eq!(s.status, StepStatus::NoTracks);
        assert_eq!((s.error, s.visible, s.excluded), (None, 0, 4));
    }
    assert_eq!(trace.trigger_steps(), vec![11]);
    // The commands follow the plan: +0.01 per step.
    assert!((trace.command(5)[0] - 0.06).abs() < 1e-6);

    // Monitor only: the triggers are recorded (every cooldown + debounce
    // steps while the error stays high), no replan is made.
    let only = MonitorConfig {
        replan: false,
        ..cfg
    };
    let input = |t: usize| moved_at(10, t);
    let mut m = Monitor::start(&Toy, only, &input(0)).unwrap();
    for t in 0..20 {
        m.step(&input(t)).unwrap();
    }
    let tr = m.into_trace();
    assert!(tr.replans.is_empty());
    assert_eq!(tr.trigger_steps(), vec![11, 18]);
}

/// [`Toy`], counting how often the tracked points are encoded.
struct Counting {
    encodes: std::cell::Cell<usize>,
    every_step: bool,
}

impl PlanSource for Counting {
    fn d_q(&self) -> usize {
        Toy.d_q()
    }
    fn observe_feature(&self, points_px: &[[f32; 2]]) -> Option<Vec<f32>> {
        self.encodes.set(self.encodes.get() + 1);
        Toy.observe_feature(points_px)
    }
    fn plan_from(&self, q: &[f64], feature: &[f32], goal: &[f64], horizon: usize) -> Plan {
        Toy.plan_from(q, feature, goal, horizon)
    }
    fn predicted_points(&self, feature: &[f32]) -> Option<Vec<[f32; 2]>> {
        Toy.predicted_points(feature)
    }
    fn observes_every_step(&self) -> bool {
        self.every_step
    }
}

#[test]
fn a_step_encodes_the_tracked_points_only_when_it_reads_them() {
    let input = |t: usize| moved_at(10, t);
    // (metric, threshold, source observes every step) -> encodings in 20
    // steps after the first plan's, and the replans made.
    let run = |metric, threshold, every_step| {
        let source = Counting {
            encodes: std::cell::Cell::new(0),
            every_step,
        };
        let cfg = MonitorConfig {
            metric,
            rule: rule(threshold, 1, 100),
            min_visible: 1,
            ..MonitorConfig::default()
        };
        let mut m = Monitor::start(&source, cfg, &input(0)).unwrap();
        let at_start = source.encodes.get();
        for t in 1..=20 {
            m.step(&input(t)).unwrap();
        }
        let trace = m.into_trace();
        assert!(
            trace
                .steps
                .iter()
                .all(|s| s.cosine_error.is_some() == (metric == ErrorMetric::Cosine))
        );
        (
            at_start,
            source.encodes.get() - at_start,
            trace.replans.len(),
        )
    };
    // The first plan is made from an encoding; then the centroid reads none
    // until the move at step 10 triggers the one replan.
    assert_eq!(run(ErrorMetric::Centroid, 5.0, false), (1, 1, 1));
    assert_eq!(run(ErrorMetric::Centroid, 1e9, false), (1, 0, 0));
    // The cosine metric and a source that observes every step encode every step.
    assert_eq!(run(ErrorMetric::Cosine, 1e9, false), (1, 20, 0));
    assert_eq!(run(ErrorMetric::Centroid, 5.0, true), (1, 20, 1));
}

#[test]
fn motion_error_compares_motions_of_points_visible_at_both_steps() {
    let at = |predicted_px, observed_px, visible| PointsAt {
        predicted_px,
        observed_px,
        visible,
    };
    // Point 0 moved 3 px right as predicted plus 4 px down unpredicted: 4.
    // Point 1 moved 5 px more than predicted along x: 5. Point 2 is hidden
    // then, point 3 now: neither counts, whatever they did.
    let then_pred = [[0.0, 0.0], [10.0, 0.0], [0.0, 0.0], [0.0, 0.0]];
    let then_obs = [[1.0, 1.0], [10.0, 0.0], [50.0, 50.0], [0.0, 0.0]];
    let now_pred = [[3.0, 0.0], [10.0, 0.0], [0.0, 0.0], [0.0, 0.0]];
    let now_obs = [[4.0, 5.0], [15.0, 0.0], [0.0, 0.0], [90.0, 90.0]];
    let then = at(&then_pred, &then_obs, &[true, true, false, true]);
    let now = at(&now_pred, &now_obs, &[true, true, true, false]);
    let e = motion_error(now, then, 2).unwrap();
    assert!((e - 4.5).abs() < 1e-9, "{e}");
    assert_eq!(
        motion_error(now, then, 3),
        None,
        "two points count, three needed"
    );
    // A constant offset between plan and scene is no motion at all.
    let off = [[7.0, -2.0], [17.0, -2.0], [7.0, -2.0], [7.0, -2.0]];
    let same = at(&then_pred, &off, &[true; 4]);
    assert_eq!(motion_error(same, same, 1), Some(0.0));
    assert_eq!(ErrorMetric::parse("motion"), Some(ErrorMetric::Motion));
    assert_eq!(ErrorMetric::Motion.unit(), "px");
}

/// Runs the Toy model under `cfg` over steps `0..steps` from joints `q0`,
/// following its own commands; `scene(t)` gives step t's four points and
/// whether they are seen.
fn run_toy(
    cfg: &MonitorConfig,
    q0: [f64; 2],
    steps: usize,
    scene: impl Fn(usize) -> ([[f32; 2]; 4], bool),
) -> kubm::monitor::MonitorTrace {
    let mut q = q0.to_vec();
    let mut monitor: Option<Monitor<Toy>> = None;
    for t in 0..steps {
        let (pts, seen) = scene(t);
        let input = MonitorInput {
            step: t,
            q: &q,
            points_px: &pts,
            visible: &[seen; 4],
            feature: None,
            goal: &[],
        };
        let m = match monitor.as_mut() {
            Some(m) => m,
            None => monitor.insert(Monitor::start(&Toy, cfg.clone(), &input).unwrap()),
        };
        q = m.step(&input).unwrap();
    }
    monitor.unwrap().into_trace()
}

/// Four points around `x`, creeping 0.4 px a step and jumping 15 px at `jump`.
fn creeping(t: usize, jump: usize) -> [[f32; 2]; 4] {
    let x = 10.0 + 0.4 * t as f32 + if t >= jump { 15.0 } else { 0.0 };
    [[x - 1.0, 10.0], [x + 1.0, 10.0], [x, 9.0], [x, 11.0]]
}

/// The `motion` metric against the plan's slow drift and a sudden move: the
/// Toy plan predicts a still object while the scene creeps 0.4 px a step, so
/// the centroid error passes 10 px at step 26 while the motion error stays at
/// 5 x 0.4 = 2 px; the 15 px move at step 30 shows for five steps. After the
/// replan the window starts at the new plan, so the move is not seen again.
#[test]
fn the_motion_metric_ignores_drift_and_sees_a_move() {
    let cfg = |metric, replan, motion_steps| MonitorConfig {
        metric,
        replan,
        rule: rule(10.0, 1, 0),
        horizon: 60,
        min_visible: 2,
        motion_steps,
        ..MonitorConfig::default()
    };
    let run = |metric, replan| {
        run_toy(&cfg(metric, replan, 5), [0.0; 2], 45, |t| {
            (creeping(t, 30), !(38..40).contains(&t))
        })
    };
    let centroid = run(ErrorMetric::Centroid, false);
    assert_eq!(centroid.trigger_steps().first(), Some(&26));
    assert!(centroid.steps.iter().all(|s| s.motion_px.is_none()));

    let only = run(ErrorMetric::Motion, false);
    assert_eq!(only.trigger_steps(), vec![30, 31, 32, 33, 34]);
    let e = only.errors();
    assert_eq!(e[0], Some(0.0), "no motion at the first step");
    assert!((e[3].unwrap() - 1.2).abs() < 1e-4, "{:?}", e[3]);
    assert!((e[20].unwrap() - 2.0).abs() < 1e-4, "{:?}", e[20]);
    assert!((e[30].unwrap() - 17.0).abs() < 1e-4, "{:?}", e[30]);
    assert!((e[36].unwrap() - 2.0).abs() < 1e-4, "{:?}", e[36]);
    assert_eq!(
        &e[38..40],
        &[None, None],
        "nothing visible, nothing compared"
    );
    assert_eq!(only.steps[30].motion_px, e[30]);

    // A move in the dark shows on the first step seen again, against the
    // last step seen before: 15 px plus six steps of creep, 2.4 px.
    assert_eq!(MonitorConfig::default().motion_steps, 1);
    let dark = run_toy(&cfg(ErrorMetric::Motion, false, 1), [0.0; 2], 30, |t| {
        (creeping(t, 22), !(20..25).contains(&t))
    });
    assert_eq!(dark.trigger_steps(), vec![25]);
    let e = dark.errors();
    assert!((e[10].unwrap() - 0.4).abs() < 1e-4, "{:?}", e[10]);
    assert!((e[25].unwrap() - 17.4).abs() < 1e-4, "{:?}", e[25]);
    assert!((e[26].unwrap() - 0.4).abs() < 1e-4, "{:?}", e[26]);

    let live = run(ErrorMetric::Motion, true);
    assert_eq!(live.trigger_steps(), vec![30]);
    assert_eq!(live.replans.len(), 1);
    let e = live.errors();
    // One step under the new plan: the creep since the replan, 0.4 px.
    assert!((e[31].unwrap() - 0.4).abs() < 1e-4, "{:?}", e[31]);
    assert!((e[34].unwrap() - 1.6).abs() < 1e-4, "{:?}", e[34]);
}

#[test]
fn a_rejected_replan_goes_back_to_the_plan_that_runs() {
    let cfg = MonitorConfig {
        rule: rule(5.0, 1, 3),
        horizon: 50,
        min_visible: 2,
        ..MonitorConfig::default()
    };
    let input = |t: usize| moved_at(5, t);
    let mut m = Monitor::start(&Toy, cfg, &input(0)).unwrap();
    assert!(!m.reject_last_replan(), "nothing to undo yet");
    for t in 0..5 {
        m.step(&input(t)).unwrap();
    }
    // The object moves at step 5: a replan, which a safety check refuses.
    m.step(&input(5)).unwrap();
    assert_eq!(m.trace().replans.len(), 1);
    let before = m.trace().plans[0].plan.clone();
    assert!(m.reject_last_replan());
    assert!(!m.reject_last_replan(), "only the last replan, once");
    assert_eq!(m.current_plan(), &before);
    // The next steps follow (and compare against) plan 0 again, and the
    // monitor triggers again after its cooldown.
    let cmd = m.step(&input(6)).unwrap();
    assert!((cmd[0] - 0.07).abs() < 1e-6, "{cmd:?}");
    for t in 7..12 {
        m.step(&input(t)).unwrap();
    }
    let tr = m.into_trace();
    assert!(tr.replans[0].rejected);
    assert_eq!(tr.steps[6].plan_id, 0);
    assert!(tr.steps[6].error.unwrap() > 19.0);
    assert!(
        tr.replans.len() >= 2 && !tr.replans[1].rejected,
        "{:?}",
        tr.replans
    );
}

#[test]
fn goal_change_replans_at_once() {
    let cfg = MonitorConfig {
        horizon: 20,
        min_visible: 1,
        ..MonitorConfig::default()
    };
    let pts = [[1.0f32, 1.0]; 4];
    let vis = [true; 4];
    let q = [0.0, 0.0];
    let mk = |t: usize, goal: &'static [f64]| MonitorInput {
        step: t,
        q: &q,
        points_px: &pts,
        visible: &vis,
        feature: None,
        goal,
    };
    let mut m = Monitor::start(&Toy, cfg, &mk(0, &[1.0])).unwrap();
    for t in 0..10 {
        m.step(&mk(t, if t < 6 { &[1.0] } else { &[2.0] })).unwrap();
    }
    let tr = m.into_trace();
    assert_eq!(tr.replans.len(), 1);
    assert_eq!(
        (tr.replans[0].step, tr.replans[0].reason),
        (6, ReplanReason::GoalChanged)
    );
}

#[test]
fn sweep_counts_detections_false_triggers_and_delay() {
    // Perturbed at step 10: errors jump to 6 at step 12 (delay 2).
    let mut pert = vec![Some(1.0); 40];
    for v in pert.iter_mut().skip(12) {
        *v = Some(6.0);
    }
    // A nominal episode with one spike to 4 at step 5, and a late drift past
    // the scored window (10 + 20 steps) that must not count.
    let mut nom = vec![Some(1.0); 40];
    nom[5] = Some(4.0);
    for v in nom.iter_mut().skip(35) {
        *v = Some(50.0);
    }
    let nominal = vec![ErrorTrace {
        errors: nom,
        event_step: None,
    }];
    let perturbed = vec![
        ErrorTrace {
            errors: pert.clone(),
            event_step: Some(10),
        },
        ErrorTrace {
            errors: vec![Some(1.0); 40],
            event_step: Some(10),
        },
    ];
    let pts = sweep(&nominal, &perturbed, &[3.0, 5.0], &[1, 2], 100);
    assert_eq!(pts.len(), 4);
    let at = |thr: f64, d: usize| {
        *pts.iter()
            .find(|p| p.threshold == thr && p.debounce == d)
            .unwrap()
    };
    let p = at(3.0, 1);
    assert_eq!((p.trigger_ratio, p.false_triggers_per_episode), (0.5, 1.0));
    assert_eq!(p.mean_delay_steps, Some(2.0));
    let p = at(5.0, 2);
    assert_eq!((p.trigger_ratio, p.false_triggers_per_episode), (0.5, 0.0));
    assert_eq!(p.mean_delay_steps, Some(3.0));
    let best = recommend(&pts, 0.0).unwrap();
    assert_eq!((best.threshold, best.debounce), (5.0, 1));
    // Nothing under budget: fewest false triggers.
    let best = recommend(&pts[..1], -1.0).unwrap();
    assert_eq!(best.threshold, 3.0);

    let grid = threshold_grid(&perturbed, 10);
    assert!(!grid.is_empty() && grid.windows(2).all(|w| w[0] < w[1]));
    assert!(grid[0] >= 1.0 && *grid.last().unwrap() <= 6.0);
}

#[test]
fn sweep_of_a_hundred_episodes_is_fast_enough_to_measure() {
    // Correctness at scale; the speed itself is measured by `cargo bench --bench monitor`.
    let traces: Vec<ErrorTrace> = (0..100)
        .map(|i| ErrorTrace {
            errors: (0..100)
                .map(|t| Some(((t * 7 + i * 13) % 50) as f64 * 0.2))
                .collect(),
            event_step: Some(15),
        })
        .collect();
    let grid = threshold_grid(&traces, 60);
    let pts = sweep(&traces, &traces, &grid, &[1, 2, 3, 5], 10);
    assert_eq!(pts.len(), grid.len() * 4);
    assert!(pts.iter().all(|p| (0.0..=1.0).contains(&p.trigger_ratio)));
}

#[test]
fn closed_loop_candidates_start_at_the_plan_once_budget_and_reach_the_top() {
    let point = |threshold: f64, debounce: usize, false_rate: f64| SweepPoint {
        threshold,
        debounce,
        trigger_ratio: 0.5,
        false_triggers_per_episode: false_rate,
        early_triggers_per_episode: 0.0,
        mean_delay_steps: None,
    };
    // Debounce 1: within the budget from 5 px on; debounce 3: from 3 px on.
    let mut points = Vec::new();
    for t in 1..=10 {
        let t = f64::from(t);
        points.push(point(t, 1, if t < 5.0 { 1.0 } else { 0.05 }));
        points.push(point(t, 3, if t < 3.0 { 1.0 } else { 0.0 }));
    }
    let c = candidates(&points, 0.1, 3);
    let of = |d: usize| -> Vec<f64> { c.iter().filter(|r| r.1 == d).map(|r| r.0).collect() };
    assert_eq!(of(1), [5.0, 7.0, 10.0]);
    assert_eq!(of(3), [3.0, 6.0, 10.0]);
    // Fewer thresholds above the budget than asked for: all of them, once.
    assert_eq!(
        candidates(&points, 0.1, 20)
            .iter()
            .filter(|r| r.1 == 1)
            .count(),
        6
    );
    // Nothing within the budget: the highest thresholds.
    let c = candidates(&points, -1.0, 3);
    assert_eq!(
        c.iter()
            .filter(|r| r.1 == 1)
            .map(|r| r.0)
            .collect::<Vec<_>>(),
        [8.0, 9.0, 10.0]
    );
}

/// `replan_every_steps`: a new plan whenever the one followed is that old,
/// counted from the last plan of any reason, with no trigger counted for it.
#[test]
fn periodic_replans_come_on_time_and_are_not_triggers() {
    let input = |t: usize| moved_at(12, t);
    let cfg = MonitorConfig {
        rule: rule(5.0, 1, 5),
        horizon: 50,
        min_visible: 2,
        replan_every_steps: 5,
        ..MonitorConfig::default()
    };
    let mut m = Monitor::start(&Toy, cfg.clone(), &input(0)).unwrap();
    for t in 0..20 {
        m.step(&input(t)).unwrap();
    }
    let tr = m.into_trace();
    let got: Vec<(usize, ReplanReason)> = tr.replans.iter().map(|r| (r.step, r.reason)).collect();
    // Every 5 steps from the first plan at 0; the object's move at 12 triggers
    // at once, and the period restarts from there.
    assert_eq!(
        got,
        vec![
            (5, ReplanReason::Periodic),
            (10, ReplanReason::Periodic),
            (12, ReplanReason::Monitor),
            (17, ReplanReason::Periodic),
        ]
    );
    assert_eq!(tr.trigger_steps(), vec![12]);
    // Monitor only: no periodic replans either.
    let only = MonitorConfig {
        replan: false,
        ..cfg.clone()
    };
    let mut m = Monitor::start(&Toy, only, &input(0)).unwrap();
    for t in 0..20 {
        m.step(&input(t)).unwrap();
    }
    assert!(m.into_trace().replans.is_empty());
    // In the dark (no point visible from step 3 on) no periodic replan comes.
    let dark = |t: usize| MonitorInput {
        visible: if t < 3 { &[true; 4] } else { &[false; 4] },
        ..input(t)
    };
    let mut m = Monitor::start(&Toy, cfg.clone(), &dark(0)).unwrap();
    for t in 0..20 {
        m.step(&dark(t)).unwrap();
    }
    assert!(m.into_trace().replans.is_empty());
    // A period beyond the longest plan is refused, naming the key.
    let bad = MonitorConfig {
        replan_every_steps: 1_000_000,
        ..cfg
    };
    let err = Monitor::start(&Toy, bad, &input(0))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("replan_every_steps"), "{err}");
}

#[test]
fn a_regrasp_replan_plans_from_the_first_joints_and_joins_where_it_comes_closest() {
    let run = |from_start: bool| {
        let cfg = MonitorConfig {
            rule: rule(5.0, 2, 5),
            horizon: 50,
            min_visible: 2,
            replan_from_start: from_start,
            ..MonitorConfig::default()
        };
        run_toy(&cfg, [0.5, -0.5], 20, |t| {
            ([[if t < 10 { 10.0 } else { 30.0 }, 10.0]; 4], true)
        })
    };
    let mid = run(false);
    let regrasp = run(true);
    for tr in [&mid, &regrasp] {
        assert_eq!(tr.replans.len(), 1);
        assert_eq!(tr.replans[0].step, 11);
        // Both re-encode the moved object.
        assert_eq!(tr.plans[1].plan.feature(0), &[30.0, 10.0]);
    }
    // Mid-skill: from the last command (0.5 + 0.11 after 11 steps), joined at its start.
    let p = &mid.plans[1].plan;
    assert!((p.action(0)[0] - 0.62).abs() < 1e-5, "{:?}", p.action(0));
    assert_eq!(mid.replans[0].splice_index, 0);
    // Regrasp: from the joints of step 0, joined after the plan step that
    // reaches the measured joints of step 11 (0.5 + 0.11: plan step 10).
    let p = &regrasp.plans[1].plan;
    assert!((p.action(0)[0] - 0.51).abs() < 1e-5, "{:?}", p.action(0));
    assert!((p.action(0)[1] + 0.49).abs() < 1e-5, "{:?}", p.action(0));
    assert_eq!(regrasp.replans[0].splice_index, 11);
    // Same commands either way for this toy: the regrasp joins its own path.
    for t in 0..20 {
        assert!(
            (mid.command(t)[0] - regrasp.command(t)[0]).abs() < 1e-5,
            "step {t}"
        );
    }
}

/// A planner that plans through the eigenbasis, every plan whole at once:
/// the monitor's path before it computed feature rows when read.
struct Whole<'a>(&'a kubm::plan::Planner);

impl PlanSource for Whole<'_> {
    fn d_q(&self) -> usize {
        self.0.d_q()
    }
    fn observe_feature(&self, points_px: &[[f32; 2]]) -> Option<Vec<f32>> {
        self.0.observe_feature(points_px)
    }
    fn plan_from(&self, q: &[f64], feature: &[f32], goal: &[f64], horizon: usize) -> Plan {
        self.0.plan_from(q, feature, goal, horizon)
    }
    fn predicted_points(&self, feature: &[f32]) -> Option<Vec<[f32; 2]>> {
        self.0.predicted_points(feature)
    }
}

/// Replays recorded episode 1 of the sample through a monitor over
/// `source`; `during(t, monitor)` looks at it after each step.
fn replay_sample<S: PlanSource + ?Sized>(
    source: &S,
    cfg: &MonitorConfig,
    mut during: impl FnMut(usize, &Monitor<S>),
) -> kubm::monitor::MonitorTrace {
    let rec =
        kubm::recording::read_recording(&crate::common::sample_recording(), &Default::default())
            .unwrap();
    let ep = &rec.episodes[1];
    let tracks = ep.tracks.as_ref().unwrap();
    let goal = ep.meta.goal.clone().unwrap_or_default();
    let input = |t: usize| MonitorInput {
        step: t,
        q: ep.q.row(t),
        points_px: tracks.points_at(t),
        visible: tracks.visible_at(t),
        feature: None,
        goal: &goal,
    };
    let mut m = Monitor::start(source, cfg.clone(), &input(0)).unwrap();
    for t in 0..ep.len() {
        m.step(&input(t)).unwrap();
        during(t, &m);
    }
    m.into_trace()
}

/// A replan computes its plan's actions and leaves the feature rows for
/// the steps that read them: the trace so far holds the row of every step
/// and NaN where no step has read yet, and the finished trace is the one
/// the monitor gives with every plan made whole at once, to the bit.
#[test]
fn replans_compute_the_feature_rows_they_read_and_the_trace_comes_whole() {
    let m = kubm::model::load_model(&crate::common::fixture_model()).unwrap();
    let planner = kubm::plan::Planner::from_model(&m).unwrap();
    assert!(
        planner.spectral().is_some(),
        "the fixture plans in its eigenbasis"
    );
    for metric in [
        ErrorMetric::Motion,
        ErrorMetric::Centroid,
        ErrorMetric::Cosine,
    ] {
        let cfg = MonitorConfig {
            metric,
            rule: rule(0.0, 1, 4),
            replan_every_steps: 7,
            motion_steps: 3,
            horizon: 60,
            ..MonitorConfig::default()
        };
        let mut pending_seen = false;
        let lazy = replay_sample(&planner, &cfg, |t, m| {
            let tr = m.trace();
            for s in &tr.steps {
                let plan = &tr.plans[s.plan_id].plan;
                let row = plan.feature(s.plan_index.min(plan.horizon - 1));
                assert!(
                    row.iter().all(|v| v.is_finite()),
                    "step {t}: row of step {}",
                    s.step
                );
            }
            assert!(
                tr.plans[0].plan.check_finite().is_ok(),
                "the first plan is whole"
            );
            let last = &tr.plans.last().unwrap().plan;
            assert!(last.check_actions_finite().is_ok());
            pending_seen |= last.features.iter().any(|v| v.is_nan());
        });
        assert!(pending_seen, "{metric:?}: some rows wait to be read");
        assert!(
            lazy.replans.len() >= 5,
            "{metric:?}: {} replans",
            lazy.replans.len()
        );
        for r in &lazy.plans {
            assert!(
                r.plan.check_finite().is_ok(),
                "{metric:?}: plan {} whole",
                r.id
            );
        }
        let whole = replay_sample(&Whole(&planner), &cfg, |_, _| {});
        assert_eq!(lazy, whole, "{metric:?}");
    }
}
