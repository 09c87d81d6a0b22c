//! The built-in simulator: determinism, expert success rates, perturbations,
//! camera frames and the tracker.

use std::collections::BTreeMap;

use kubm::recording::{EventKind, Split, TopicMap, encode_recording};
use kubm::sim::{self, Perturbation, SimConfig, tasks::TaskKind};

fn cfg(task: TaskKind, episodes: usize) -> SimConfig {
    let mut c = SimConfig::new(task);
    c.episodes = episodes;
    c
}

#[test]
fn same_seed_gives_identical_files() {
    for task in TaskKind::ALL {
        let mut c = cfg(task, 2);
        c.steps = 30;
        c.image_px = 64;
        let a = encode_recording(
            &sim::generate(&c, |_| {}).unwrap(),
            &TopicMap::default(),
            &BTreeMap::new(),
        )
        .unwrap();
        let b = encode_recording(
            &sim::generate(&c, |_| {}).unwrap(),
            &TopicMap::default(),
            &BTreeMap::new(),
        )
        .unwrap();
        assert!(a == b, "{}: two runs with seed 0 differ", task.name());
        c.seed = 1;
        let other = encode_recording(
            &sim::generate(&c, |_| {}).unwrap(),
            &TopicMap::default(),
            &BTreeMap::new(),
        )
        .unwrap();
        assert!(
            a != other,
            "{}: seeds 0 and 1 gave the same file",
            task.name()
        );
    }
}

/// The scripted experts must succeed on at least 90% of seeds (50 per task).
#[test]
fn experts_succeed_on_at_least_90_percent_of_50_seeds() {
    for task in TaskKind::ALL {
        let mut c = cfg(task, 50);
        c.render = false;
        let eps = sim::generate(&c, |_| {}).unwrap();
        let ok = eps.iter().filter(|e| e.meta.success).count();
        assert!(ok >= 45, "{}: expert succeeded on {ok}/50", task.name());
    }
}

#[test]
fn episodes_have_the_documented_shape() {
    let mut c = cfg(TaskKind::Relocate, 4);
    c.steps = 20;
    c.test_fraction = 0.25;
    let eps = sim::generate(&c, |_| {}).unwrap();
    for (i, e) in eps.iter().enumerate() {
        e.validate().unwrap();
        assert_eq!(e.len(), 20);
        assert_eq!(e.d_q(), 9);
        assert_eq!(e.frames.len(), 20);
        let t = e.tracks.as_ref().unwrap();
        assert_eq!(t.n_points, 256);
        let img = e.frames[0].decode_rgb().unwrap();
        assert_eq!((img.width(), img.height()), (160, 160));
        assert_eq!(
            e.meta.split,
            if i == 3 { Split::Test } else { Split::Train }
        );
        assert_eq!(e.meta.goal.as_ref().map(Vec::len), Some(2));
        // Steps are 50 ms apart, episodes do not overlap.
        assert!(e.stamps_ns.windows(2).all(|w| w[1] - w[0] == 50_000_000));
        if i > 0 {
            assert!(eps[i - 1].stamps_ns.last() < e.stamps_ns.first());
        }
    }
}

#[test]
fn tracked_points_follow_the_object_and_hide_under_the_hand() {
    let mut c = cfg(TaskKind::Relocate, 3);
    c.noise_px = 0.0;
    let eps = sim::generate(&c, |_| {}).unwrap();
    let mut hidden = 0;
    for e in &eps {
        let t = e.tracks.as_ref().unwrap();
        let start = centroid(t.points_at(0));
        let end = centroid(t.points_at(e.len() - 1));
        let moved_px = ((end[0] - start[0]).powi(2) + (end[1] - start[1]).powi(2)).sqrt();
        // Goals are 0.06 to 0.12 m away: 19 to 38 px at 320 px/m.
        assert!(moved_px > 12.0, "points moved only {moved_px:.1} px");
        hidden += t.visible.iter().filter(|v| !**v).count();
        assert!(
            t.visible_at(0).iter().all(|&v| v),
            "all points visible before the hand arrives"
        );
    }
    assert!(hidden > 0, "the hand never hid a point");
}

/// Point k is grid cell (k / 16, k % 16) for the flow autoencoder; the
/// tracker's order must put neighbouring points in neighbouring cells, on
/// every task and all through the episode.
#[test]
fn tracked_points_are_in_grid_order() {
    for task in TaskKind::ALL {
        let mut c = cfg(task, 2);
        c.noise_px = 0.0;
        for e in sim::generate(&c, |_| {}).unwrap() {
            let t = e.tracks.as_ref().unwrap();
            assert_eq!(t.n_points, 256);
            for step in [0, e.len() - 1] {
                let p = t.points_at(step);
                let d = |a: usize, b: usize| {
                    f64::from(p[a][0] - p[b][0]).hypot(f64::from(p[a][1] - p[b][1]))
                };
                let mean = |pairs: &[(usize, usize)]| {
                    pairs.iter().map(|&(a, b)| d(a, b)).sum::<f64>() / pairs.len() as f64
                };
                let right: Vec<_> = (0..256)
                    .filter(|k| k % 16 != 15)
                    .map(|k| (k, k + 1))
                    .collect();
                let down: Vec<_> = (0..240).map(|k| (k, k + 16)).collect();
                let far: Vec<_> = (0..256).map(|k| (k, (k * 97 + 31) % 256)).collect();
                let (r, dn, f) = (mean(&right), mean(&down), mean(&far));
                assert!(
                    r < 0.5 * f && dn < 0.5 * f,
                    "{task:?} step {step}: neighbours {r:.1} / {dn:.1} px apart, any two points {f:.1} px"
                );
            }
        }
    }
}

fn centroid(p: &[[f32; 2]]) -> [f64; 2] {
    let n = p.len() as f64;
    [
        p.iter().map(|x| f64::from(x[0])).sum::<f64>() / n,
        p.iter().map(|x| f64::from(x[1])).sum::<f64>() / n,
    ]
}

#[test]
fn perturbations_are_applied_and_recorded() {
    let mut c = cfg(TaskKind::Relocate, 2);
    c.steps = 60;
    c.noise_px = 0.0;
    c.perturbations = vec![
        Perturbation::Object { step: 10 },
        Perturbation::Goal { step: 20 },
        Perturbation::Blackout {
            step: 40,
            until: Some(45),
        },
    ];
    let eps = sim::generate(&c, |_| {}).unwrap();
    for e in &eps {
        let kinds: Vec<&str> = e.meta.events.iter().map(|ev| ev.kind.name()).collect();
        assert_eq!(kinds, ["object_moved", "goal_moved", "blackout"]);
        let t = e.tracks.as_ref().unwrap();
        // The object jumped: the centroid moves by the offset (0.03 to 0.06 m in x).
        let before = centroid(t.points_at(9));
        let after = centroid(t.points_at(10));
        let jump = (after[0] - before[0]).abs();
        assert!(jump > 8.0, "centroid jumped {jump:.1} px");
        match &e.meta.events[0].kind {
            EventKind::ObjectMoved { dx_m, .. } => assert!((jump - dx_m.abs() * 320.0).abs() < 2.0),
            other => panic!("{other:?}"),
        }
        // Blackout: black frames, nothing visible, then back.
        for step in 40..45 {
            assert!(t.visible_at(step).iter().all(|v| !v));
            let img = e.frames[step].decode_rgb().unwrap();
            assert!(img.pixels().all(|p| p.0 == [0, 0, 0]));
        }
        assert!(t.visible_at(46).iter().any(|&v| v));
    }
}

#[test]
fn bad_configs_are_refused() {
    let mut c = cfg(TaskKind::Open, 1);
    c.perturbations = vec![Perturbation::Goal { step: 3 }];
    assert!(
        c.validate()
            .unwrap_err()
            .to_string()
            .contains("has no goal")
    );
    let mut c = cfg(TaskKind::Relocate, 1);
    c.perturbations = vec![Perturbation::Object { step: 100 }];
    assert!(c.validate().unwrap_err().to_string().contains("step 100"));
    assert!(Perturbation::parse("blackout@10..5").is_err());
    assert!(Perturbation::parse("wind@3").is_err());
    assert_eq!(
        Perturbation::parse("blackout@10..20").unwrap(),
        Perturbation::Blackout {
            step: 10,
            until: Some(20)
        }
    );
}

#[test]
fn a_smoothed_expert_switches_phases_gradually_and_still_succeeds() {
    let mut cfg = kubm::sim::SimConfig::new(TaskKind::Relocate);
    cfg.render = false;
    // RMS second difference of the commands: how abruptly they change.
    let accel = |ep: &kubm::recording::Episode| {
        let (mut sq, mut n) = (0.0, 0usize);
        for t in 2..ep.len() {
            let (a, b, c) = (ep.a.row(t - 2), ep.a.row(t - 1), ep.a.row(t));
            for j in 0..a.len() {
                sq += (c[j] - 2.0 * b[j] + a[j]).powi(2);
                n += 1;
            }
        }
        (sq / n as f64).sqrt()
    };
    let raw = kubm::sim::generate_episode(&cfg, 0).unwrap();
    cfg.expert_smoothing = 0.7;
    cfg.validate().unwrap();
    let smooth = kubm::sim::generate_episode(&cfg, 0).unwrap();
    assert!(raw.meta.success && smooth.meta.success);
    let (ar, as_) = (accel(&raw), accel(&smooth));
    assert!(
        as_ < 0.6 * ar,
        "RMS second difference {as_} smoothed against {ar} raw"
    );
    for bad in [0.99, -0.1, f64::NAN] {
        cfg.expert_smoothing = bad;
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("expert smoothing"), "{e}");
    }
}

/// `--from-perturbation` records each perturbed episode from the perturbation
/// on: the same streams as the whole episode without its first steps, the
/// event at the new step 0, and the file says how it was made. Without
/// `--perturb` the flag is refused.
#[test]
fn recovery_demonstrations_start_at_the_perturbation() {
    use crate::common::{fails, ok, s};
    let dir = tempfile::tempdir().unwrap();
    let (whole, part) = (dir.path().join("whole.mcap"), dir.path().join("part.mcap"));
    let args = |out: &std::path::Path| {
        vec![
            "sim".to_string(),
            "generate".into(),
            "--task".into(),
            "relocate".into(),
            "--episodes".into(),
            "2".into(),
            "--steps".into(),
            "30".into(),
            "--perturb".into(),
            "object@12".into(),
            "--out".into(),
            s(out).into(),
        ]
    };
    let run = |mut a: Vec<String>, extra: Option<&str>| {
        a.extend(extra.map(String::from));
        ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    };
    run(args(&whole), None);
    run(args(&part), Some("--from-perturbation"));
    let read =
        |p: &std::path::Path| kubm::recording::read_recording(p, &Default::default()).unwrap();
    let (w, p) = (read(&whole), read(&part));
    assert!(
        p.info
            .get("generator")
            .is_some_and(|g| g.contains("--from-perturbation"))
    );
    assert_eq!(w.episodes.len(), 2);
    for (a, b) in w.episodes.iter().zip(&p.episodes) {
        assert_eq!(b.len(), 18);
        assert_eq!(b.stamps_ns, a.stamps_ns[12..]);
        assert_eq!(b.q.data, a.q.data[12 * a.q.dim..]);
        assert_eq!(b.a.data, a.a.data[12 * a.a.dim..]);
        assert_eq!(b.frames, a.frames[12..]);
        let (ta, tb) = (a.tracks.as_ref().unwrap(), b.tracks.as_ref().unwrap());
        assert_eq!(tb.points_at(0), ta.points_at(12));
        assert_eq!(tb.visible_at(17), ta.visible_at(29));
        assert_eq!(b.meta.events.len(), 1);
        assert_eq!(b.meta.events[0].step, 0);
        assert_eq!(b.meta.events[0].kind, a.meta.events[0].kind);
        assert_eq!(b.meta.goal, a.meta.goal);
    }
    let err = fails(&[
        "sim",
        "generate",
        "--task",
        "relocate",
        "--from-perturbation",
        "--out",
        s(&part),
    ]);
    assert!(err.contains("--perturb"), "{err}");
}
