//! The viewer's CPU cost per frame, driven headless by `egui_kittest` (the egui
//! pass and the tessellation of what it painted; no GPU): a
//! 640 x 640 camera frame with 256 tracked, 256 predicted and 256 replanned
//! points (plus residual lines) and the three plots, with 1 and with 500
//! loaded episodes side by side (per-frame work must not grow with the
//! episode count); and the threshold recompute over those episodes (the
//! current episode's triggers, every episode's figures for the list and the
//! all-episode summary), which runs on every slider move.

use criterion::{Criterion, criterion_group};
use egui_kittest::Harness;
use kubm::app::data::{EpisodePrediction, Session, ViewEpisode};
use kubm::app::{Command, UiState, ViewerApp};
use kubm::eval::tune::ErrorTrace;
use kubm::monitor::{MonitorConfig, MonitorTrace, PlanRecord, Replan, ReplanReason};
use kubm::plan::Plan;
use kubm::sim::{self, SimConfig, tasks::TaskKind};

/// Episodes in the large session.
const MANY: usize = 500;

fn session(n: usize) -> Session {
    let mut cfg = SimConfig::new(TaskKind::Relocate);
    cfg.episodes = 1;
    cfg.image_px = 640;
    let shown = sim::generate(&cfg, |_| {}).expect("sim").remove(0);
    cfg.episodes = n - 1;
    cfg.render = false;
    let rest = if n > 1 {
        sim::generate(&cfg, |_| {}).expect("sim")
    } else {
        Vec::new()
    };
    let mut episodes = Vec::new();
    for (i, episode) in std::iter::once(shown).chain(rest).enumerate() {
        let tracks = episode.tracks.clone().expect("tracks");
        let steps = episode.len();
        let points_px: Vec<Vec<[f32; 2]>> = (0..steps)
            .map(|t| {
                tracks
                    .points_at(t)
                    .iter()
                    .map(|p| [p[0] + 3.0, p[1] - 2.0])
                    .collect()
            })
            .collect();
        let errors = (0..steps)
            .map(|t| Some(((t * 7 + i * 13) % 40) as f64 * 0.5))
            .collect();
        let plan = Plan {
            horizon: steps,
            d_q: episode.d_q(),
            d_feat: 0,
            actions: episode.a.data.iter().map(|&v| v as f32 + 0.01).collect(),
            features: Vec::new(),
        };
        // A replan at step 20: from then on a second plan's points show too.
        let replanned_px = points_px
            .iter()
            .enumerate()
            .map(|(t, pts)| (t >= 20).then(|| pts.iter().map(|p| [p[0] - 5.0, p[1]]).collect()))
            .collect();
        let monitor = MonitorTrace {
            config: MonitorConfig::default(),
            steps: Vec::new(),
            replans: vec![Replan {
                step: 20,
                reason: ReplanReason::Monitor,
                error: Some(12.0),
                threshold: 8.0,
                old_plan: 0,
                new_plan: 1,
                splice_index: 2,
                rejected: false,
            }],
            plans: vec![
                PlanRecord {
                    id: 0,
                    step: 0,
                    splice_index: 0,
                    plan: plan.clone(),
                },
                PlanRecord {
                    id: 1,
                    step: 20,
                    splice_index: 2,
                    plan: plan.clone(),
                },
            ],
            commands: episode.a.data.clone(),
            d_q: episode.d_q(),
        };
        episodes.push(ViewEpisode {
            file: "bench.mcap".into(),
            index: i,
            prediction: Some(EpisodePrediction {
                plan,
                points_px,
                replanned_px,
                trace: ErrorTrace {
                    errors,
                    event_step: (i % 2 == 1).then_some(15),
                },
                monitor,
                closed_loop: true,
            }),
            episode,
            compare: None,
            stored: false,
        });
    }
    Session {
        episodes,
        model: None,
        compare_model: None,
        warnings: Vec::new(),
    }
}

fn bench_viewer(c: &mut Criterion) {
    for n in [1, MANY] {
        let state = UiState {
            frame: 50,
            ..UiState::default()
        };
        let app = ViewerApp::with_session(state, Some(session(n)));
        let mut h = Harness::builder()
            .with_size(egui::Vec2::new(1280.0, 800.0))
            .build_ui_state(|ui, app: &mut ViewerApp| app.show(ui), app);
        h.step();
        // One egui pass plus tessellation of everything it painted (what a
        // frame costs on the CPU before the GPU draws the meshes).
        c.bench_function(
            &format!("viewer_frame_768_points_3_plots_{n}_episodes"),
            |b| {
                b.iter(|| {
                    h.step();
                    let out = h.output();
                    let ppp = out.pixels_per_point;
                    h.ctx.tessellate(out.shapes.clone(), ppp).len()
                })
            },
        );
        let mut t = 0.0;
        c.bench_function(&format!("viewer_threshold_recompute_{n}_episodes"), |b| {
            b.iter(|| {
                t = (t + 0.37) % 20.0;
                let app = h.state_mut();
                app.push(Command::SetThreshold(t));
                app.apply_commands();
                let list = app.episode_stats().len();
                (app.current_triggers().len(), list, app.summary())
            })
        });
        // A frame right after a threshold move: the recompute plus the pass.
        c.bench_function(&format!("viewer_threshold_drag_frame_{n}_episodes"), |b| {
            b.iter(|| {
                t = (t + 0.37) % 20.0;
                h.state_mut().push(Command::SetThreshold(t));
                h.step();
                h.output().shapes.len()
            })
        });
    }
}

criterion_group!(benches, bench_viewer);
