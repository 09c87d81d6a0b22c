//! The visual debugger driven by `egui_kittest`: load a sample recording and
//! a model, pick an episode, scrub, move the threshold and check the trigger
//! count follows the stored trace, toggle layers, and load in the background.

mod common;

use std::path::PathBuf;

use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use kubm::app::data::load_session;
use kubm::app::{Command, Layer, UiState, ViewerApp};
use kubm::monitor::{MonitorConfig, triggers};

use common::s;

fn sample() -> PathBuf {
    common::sample_recording()
}

fn harness(app: ViewerApp) -> Harness<'static, ViewerApp> {
    let mut h = Harness::builder()
        .with_size(egui::Vec2::new(1280.0, 800.0))
        .build_ui_state(|ui, app: &mut ViewerApp| app.show(ui), app);
    h.step();
    h
}

#[test]
fn browse_scrub_tune_and_toggle() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let session = load_session(&[sample()], Some(&model), &MonitorConfig::default()).unwrap();
    assert_eq!(session.episodes.len(), 2);
    assert!(session.episodes.iter().all(|e| e.prediction.is_some()));
    let errors = session.episodes[1]
        .prediction
        .as_ref()
        .unwrap()
        .trace
        .errors
        .clone();
    let mut h = harness(ViewerApp::with_session(UiState::default(), Some(session)));
    h.run();

    // The browser lists both episodes; pick the second.
    h.get_by_label_contains("relocate_sample.mcap:0").click();
    h.get_by_label_contains("relocate_sample.mcap:1").click();
    h.run();
    assert_eq!(h.state().state.episode, 1);

    // Scrub: arrow keys step the frame, the step buttons too.
    for _ in 0..3 {
        h.key_press(egui::Key::ArrowRight);
        h.run();
    }
    assert_eq!(h.state().state.frame, 3);
    h.get_by_label("<").click();
    h.run();
    assert_eq!(h.state().state.frame, 2);

    // Moving the threshold changes the trigger count exactly as the stored trace says.
    let values: Vec<f64> = errors.iter().flatten().copied().collect();
    let max = values.iter().copied().fold(0.0, f64::max);
    let low = 0.0;
    let high = max + 1.0;
    for threshold in [high, low] {
        h.get_by_role_and_label(egui::accesskit::Role::SpinButton, "threshold (px)")
            .set_value_accesskit(threshold);
        h.run();
        let rule = h.state().state.rule;
        assert!(
            (rule.threshold - threshold).abs() < 1e-9,
            "{}",
            rule.threshold
        );
        let expect = triggers(&errors, &rule).len();
        assert_eq!(h.state().current_triggers().len(), expect);
        h.get_by_label_contains(&format!("triggers in episode: {expect}"));
    }
    assert!(
        !h.state().current_triggers().is_empty(),
        "a zero threshold triggers on this trace"
    );
    h.get_by_label_contains("all episodes: trigger ratio");

    // Layers toggle.
    assert!(h.state().state.layers.predicted);
    h.get_by_label("predicted points").click();
    h.run();
    assert!(!h.state().state.layers.predicted);

    // Frames are decoded on demand into the bounded cache.
    assert!(h.state().cached_frames() >= 1);

    // Commands applied directly behave the same.
    let app = h.state_mut();
    app.push(Command::ToggleLayer(Layer::Predicted));
    app.push(Command::SetFrame(10_000));
    app.apply_commands();
    assert!(app.state.layers.predicted);
    assert_eq!(app.state.frame, 99, "clamped to the last frame");
}

/// Steps the harness until the background loader has answered (at most 4 s).
fn wait_loaded(h: &mut Harness<'static, ViewerApp>) {
    for _ in 0..200 {
        if !h.state().is_loading() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
        h.step();
    }
    assert!(
        !h.state().is_loading(),
        "the loader did not answer within 4 s"
    );
    h.run();
}

#[test]
fn loads_in_the_background_and_reports_errors() {
    let ctx = egui::Context::default();
    let app = ViewerApp::new(&ctx, UiState::default(), vec![sample()], None);
    let mut h = harness(app);
    wait_loaded(&mut h);
    assert_eq!(h.state().session().unwrap().episodes.len(), 2);
    h.get_by_label("no model predictions loaded");

    let missing = PathBuf::from("/nonexistent/file.mcap");
    let app = ViewerApp::new(&ctx, UiState::default(), vec![missing], None);
    let mut h = harness(app);
    wait_loaded(&mut h);
    let err = h.state().load_error().unwrap().to_string();
    assert!(err.contains("/nonexistent/file.mcap"), "{err}");
    h.get_by_label_contains("error: ");
}

#[test]
fn without_a_display_view_says_so() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_kubm"))
        .args(["view", s(&sample())])
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no display"), "{err}");
}

#[test]
fn export_button_writes_an_annotated_recording() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let copy = dir.path().join("demo.mcap");
    std::fs::copy(sample(), &copy).unwrap();
    let session = load_session(
        std::slice::from_ref(&copy),
        Some(&model),
        &MonitorConfig::default(),
    )
    .unwrap();
    let state = UiState {
        episode: 1,
        ..UiState::default()
    };
    let mut h = harness(ViewerApp::with_session(state, Some(session)));
    h.run();
    h.get_by_label("export MCAP").click();
    h.step();
    for _ in 0..200 {
        if !h.state().is_exporting() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
        h.step();
    }
    h.run();
    let status = h.state().export_status().unwrap().to_string();
    let out = dir.path().join("demo.ep1.annotated.mcap");
    assert!(
        status.contains("exported") && status.contains("demo.ep1.annotated.mcap"),
        "{status}"
    );
    let rec =
        kubm::recording::read_recording(&out, &kubm::recording::ReadConfig::default()).unwrap();
    assert_eq!(rec.episodes.len(), 1);
    assert_eq!(rec.episodes[0].len(), 100);
    h.get_by_label_contains("exported ");
}
