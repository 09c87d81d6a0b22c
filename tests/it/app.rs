//! The visual debugger driven by `egui_kittest`: load a sample recording and
//! a model, pick an episode, scrub, move the threshold and check the trigger
//! count follows the stored trace, toggle layers, and load in the background.

use crate::common;

use std::path::PathBuf;

use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use kubm::app::data::load_session;
use kubm::app::{Command, Layer, UiState, ViewerApp};
use kubm::monitor::{MonitorConfig, triggers, triggers_shaped};

use crate::common::s;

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

/// The relocate sample loaded with a tiny model trained on it (the folder
/// holding the model lives as long as the returned guard).
fn sample_session() -> (tempfile::TempDir, kubm::app::Session) {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let session = load_session(&[sample()], Some(&model), &MonitorConfig::default()).unwrap();
    (dir, session)
}

#[test]
fn browse_scrub_tune_and_toggle() {
    let (_dir, session) = sample_session();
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

fn app_replans(h: &Harness<'static, ViewerApp>) -> Vec<usize> {
    h.state().current_replans()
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

/// The tuning window's `monitor.toml` is the one the command line runs the
/// opened model with: inside its folder when it is there, else beside it.
#[test]
fn the_tuning_window_names_the_models_own_monitor_toml() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::fixture_model_in(dir.path());
    let inside = model.join("monitor.toml");
    std::fs::write(&inside, "replan_every_steps = 4\n").unwrap();
    let beside = model.parent().unwrap().join("monitor.toml");
    // The viewer with the sample recording and the model, loaded.
    let opened = || {
        let ctx = egui::Context::default();
        let app = ViewerApp::new(
            &ctx,
            UiState::default(),
            vec![sample()],
            Some(model.clone()),
        );
        let mut h = harness(app);
        wait_loaded(&mut h);
        h
    };
    for want in [&inside, &beside] {
        if want == &beside {
            std::fs::remove_file(&inside).unwrap();
        }
        let mut h = opened();
        h.key_press(egui::Key::T);
        h.run();
        let shown = h.get_by_label("monitor.toml").value().unwrap_or_default();
        assert_eq!(shown, want.display().to_string());
    }
    // One in each place: a run in the app is refused as the command line
    // refuses it, naming both.
    std::fs::write(&inside, "replan_every_steps = 4\n").unwrap();
    std::fs::write(&beside, "replan_every_steps = 4\n").unwrap();
    let mut h = opened();
    h.state_mut().push(Command::RunSimulation);
    h.run();
    assert!(!h.state().is_simulating());
    let status = h
        .state()
        .simulation_status()
        .unwrap_or_default()
        .to_string();
    assert!(
        status.contains("two for the model") && status.contains(&beside.display().to_string()),
        "{status}"
    );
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

/// Clicks "write" in the export dialog and waits for the export (at most 4 s).
fn write_and_wait(h: &mut Harness<'static, ViewerApp>) {
    h.get_by_label("write").click();
    h.step();
    for _ in 0..200 {
        if !h.state().is_exporting() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
        h.step();
    }
    h.run();
}

/// Clicks "export MCAP", then "write" in the dialog, and waits for the export.
fn export_via_dialog(h: &mut Harness<'static, ViewerApp>) -> String {
    h.get_by_label("export MCAP").click();
    h.run();
    write_and_wait(h);
    h.state().export_status().unwrap_or_default().to_string()
}

#[test]
fn export_asks_where_never_overwrites_and_names_the_path() {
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
    let status = export_via_dialog(&mut h);
    let out = dir.path().join("demo.ep1.annotated.mcap");
    assert!(
        status.contains("exported") && status.contains(&out.display().to_string()),
        "the full path is named: {status}"
    );
    let rec =
        kubm::recording::read_recording(&out, &kubm::recording::ReadConfig::default()).unwrap();
    assert_eq!(rec.episodes.len(), 1);
    assert_eq!(rec.episodes[0].len(), 100);
    h.get_by_label_contains("exported ");
    assert!(
        h.state().export_dialog().is_none(),
        "the dialog closes once written"
    );
    let first = std::fs::read(&out).unwrap();

    // Again: a new name, the first file untouched.
    let status = export_via_dialog(&mut h);
    let second = dir.path().join("demo.ep1.annotated.2.mcap");
    assert!(status.contains(&second.display().to_string()), "{status}");
    assert!(second.is_file());
    assert_eq!(std::fs::read(&out).unwrap(), first);

    // An existing name typed in is refused until overwrite is ticked.
    h.state_mut().push(Command::ExportTo {
        path: out.clone(),
        overwrite: false,
    });
    h.state_mut().apply_commands();
    let status = h.state().export_status().unwrap().to_string();
    assert!(
        status.contains("exists") && status.contains("demo.ep1.annotated.mcap"),
        "{status}"
    );
    assert!(!h.state().is_exporting());

    // A folder that cannot be written: the error names it, the dialog stays.
    let blocked = dir.path().join("not-a-folder");
    std::fs::write(&blocked, b"a file").unwrap();
    h.get_by_label("export MCAP").click();
    h.run();
    h.state_mut().export_dialog_mut().unwrap().folder = blocked.display().to_string();
    h.run();
    write_and_wait(&mut h);
    let status = h.state().export_status().unwrap().to_string();
    assert!(
        status.contains("cannot write in") && status.contains("not-a-folder"),
        "{status}"
    );
    assert!(
        h.state().export_dialog().is_some(),
        "the dialog stays for another folder"
    );
}

#[test]
fn shortcuts_stay_out_of_text_fields_and_are_listed() {
    let (_dir, session) = sample_session();
    let state = UiState {
        frame: 5,
        ..UiState::default()
    };
    let mut h = harness(ViewerApp::with_session(state, Some(session)));
    h.run();
    h.key_press(egui::Key::ArrowRight);
    h.run();
    assert_eq!(h.state().state.frame, 6);
    h.key_press_modifiers(egui::Modifiers::SHIFT, egui::Key::ArrowRight);
    h.run();
    assert_eq!(h.state().state.frame, 16);
    h.key_press(egui::Key::End);
    h.run();
    assert_eq!(h.state().state.frame, 99);
    h.key_press(egui::Key::Home);
    h.run();
    assert_eq!(h.state().state.frame, 0);
    h.key_press(egui::Key::ArrowDown);
    h.run();
    assert_eq!(h.state().state.episode, 1);
    h.key_press(egui::Key::ArrowUp);
    h.run();
    assert_eq!(h.state().state.episode, 0);
    h.key_press(egui::Key::ArrowRight);
    h.run();
    assert_eq!(h.state().state.frame, 1);

    // In the file dialog's path field the keys edit the text, nothing else.
    h.get_by_label("open...").click();
    h.run();
    let field = h.get_by_role(egui::accesskit::Role::TextInput);
    field.focus();
    h.run();
    field_type(&mut h, "ab");
    for key in [
        egui::Key::ArrowLeft,
        egui::Key::Space,
        egui::Key::ArrowDown,
        egui::Key::End,
        egui::Key::T,
    ] {
        h.key_press(key);
        h.run();
    }
    let app = h.state();
    assert_eq!(
        app.state.frame, 1,
        "Left and End in a text field keep the frame"
    );
    assert!(!app.state.playing, "Space in a text field does not play");
    assert_eq!(app.state.episode, 0);
    assert!(!app.state.show_tuning);
    assert!(app.file_dialog().is_some());

    // The help lists the shortcuts; Escape closes it.
    h.get_by_label("open...").click();
    h.run();
    assert!(h.state().file_dialog().is_none());
    h.get_by_label("?").click();
    h.run();
    h.get_by_label("Shift + Left / Right");
    h.get_by_label_contains("Keys do nothing while a text field");
    h.state_mut().push(Command::CloseHelp);
    h.state_mut().apply_commands();
    h.run();
    assert!(h.query_by_label("Shift + Left / Right").is_none());
}

/// Types into the focused text field.
fn field_type(h: &mut Harness<'static, ViewerApp>, text: &str) {
    h.get_by_role(egui::accesskit::Role::TextInput)
        .type_text(text);
    h.run();
}

#[test]
fn runs_a_simulation_from_the_app_and_shows_it_as_it_runs() {
    let (_dir, session) = sample_session();
    let mut state = UiState::default();
    state.sim.task = "relocate".into();
    state.sim.steps = 20;
    state.sim.at = 5;
    state.sim.realtime = true;
    // Low enough that the monitor replans during the run.
    state.rule.threshold = 0.5;
    let mut h = harness(ViewerApp::with_session(state, Some(session)));
    h.run();
    h.get_by_label("run").click();
    h.step();
    assert!(h.state().is_simulating());
    // Paced at 20 Hz, the run takes about 1 s; watch it grow.
    let mut seen = Vec::new();
    for _ in 0..400 {
        h.step();
        if let Some(e) = h.state().session().unwrap().episodes.get(2) {
            seen.push(e.episode.len());
        }
        if !h.state().is_simulating() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    assert!(!h.state().is_simulating(), "the run did not finish in 4 s");
    h.run();
    assert!(
        seen.iter().any(|&n| n > 0 && n < 20),
        "no partial episode seen: {seen:?}"
    );
    let app = h.state();
    let session = app.session().unwrap();
    assert_eq!(
        session.episodes.len(),
        3,
        "the run joins the loaded episodes"
    );
    let run = &session.episodes[2];
    assert_eq!(run.episode.len(), 20);
    let pred = run.prediction.as_ref().unwrap();
    assert!(pred.closed_loop);
    assert!(!pred.monitor.replans.is_empty(), "no replan at 0.5 px");
    // After the first replan the followed plan's points are there to draw.
    let first = pred.monitor.replans[0].step;
    assert!(pred.replanned_px[first + 1].is_some());
    assert!(pred.replanned_px[..=first].iter().all(Option::is_none));
    // The run is selected and the view followed it to its last frame.
    assert_eq!(app.state.episode, 2);
    assert_eq!(app.state.frame, 19);
    assert_eq!(
        app.current_replans(),
        pred.monitor
            .replans
            .iter()
            .map(|r| r.step)
            .collect::<Vec<_>>()
    );
    let status = app.simulation_status().unwrap().to_string();
    assert!(status.starts_with("run finished"), "{status}");
    let replans = app_replans(&h);
    h.get_by_label_contains(&format!("run: {} replans", replans.len()));
    if !replans.is_empty() {
        h.get_by_label_contains(&format!("replanned at {}", replans[0]));
    }

    // Exported, the run reopens as it ran without any model: its monitor
    // trace, replans, plans, points and the perturbation.
    let out = tempfile::tempdir().unwrap();
    let path = out.path().join("run.mcap");
    let ran = {
        let p = h.state().session().unwrap().episodes[2]
            .prediction
            .as_ref()
            .unwrap();
        (
            p.monitor.replans.clone(),
            p.monitor.plans.clone(),
            p.trace.clone(),
            p.replanned_px.clone(),
            p.points_px.clone(),
        )
    };
    h.state_mut().push(Command::ExportTo {
        path: path.clone(),
        overwrite: false,
    });
    h.state_mut().apply_commands();
    for _ in 0..200 {
        h.step();
        if !h.state().is_exporting() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let status = h.state().export_status().unwrap().to_string();
    assert!(status.starts_with("exported"), "{status}");
    let whole = kubm::recording::read_recording(&path, &Default::default()).unwrap();
    assert!(
        whole.runs[0].is_some(),
        "the whole-file reader reads the stored run"
    );
    let session =
        load_session(std::slice::from_ref(&path), None, &MonitorConfig::default()).unwrap();
    assert!(session.model.is_none());
    let e = &session.episodes[0];
    assert!(e.stored);
    let back = e.prediction.as_ref().unwrap();
    assert!(back.closed_loop);
    assert_eq!(back.monitor.replans, ran.0);
    assert_eq!(back.monitor.plans, ran.1);
    assert_eq!(back.trace, ran.2);
    assert_eq!(back.replanned_px, ran.3);
    assert_eq!(back.points_px, ran.4);
    assert_eq!(back.trace.event_step, Some(5));
    let mut h = harness(ViewerApp::with_session(UiState::default(), Some(session)));
    h.run();
    h.get_by_label_contains(&format!("the run as recorded ({} replans)", ran.0.len()));
    h.get_by_label_contains(&format!("run: {} replans", ran.0.len()));
    assert_eq!(h.state().current_replans(), replans);
}

#[test]
fn a_run_needs_a_model() {
    let session = load_session(&[sample()], None, &MonitorConfig::default()).unwrap();
    let mut h = harness(ViewerApp::with_session(UiState::default(), Some(session)));
    h.get_by_label("run").click();
    h.run();
    assert!(!h.state().is_simulating());
    h.get_by_label("a run needs a model: open a model folder");
}

#[derive(Debug)]
struct Dropped(PathBuf);

impl egui::DroppedFile for Dropped {
    fn path(&self) -> &std::path::Path {
        &self.0
    }
    fn bytes(&self) -> Result<Vec<u8>, String> {
        std::fs::read(&self.0).map_err(|e| e.to_string())
    }
}

#[test]
fn opens_from_the_file_dialog_and_by_drag_and_drop() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let copy = dir.path().join("dropped.mcap");
    std::fs::copy(sample(), &copy).unwrap();
    let mut h = harness(ViewerApp::with_session(UiState::default(), None));
    h.get_by_label_contains("drop .mcap files");

    // The dialog: type the recording's path and open it.
    h.get_by_label("open...").click();
    h.run();
    assert!(h.state().file_dialog().is_some());
    h.get_by_role(egui::accesskit::Role::TextInput)
        .set_text_value_accesskit(&format!("{}", sample().display()));
    h.run();
    h.get_by_label("open path").click();
    h.step();
    wait_loaded(&mut h);
    assert!(
        h.state().file_dialog().is_none(),
        "the dialog closes on open"
    );
    assert_eq!(h.state().session().unwrap().episodes.len(), 2);
    assert!(h.state().session().unwrap().model.is_none());

    // Drop a model folder and a second recording on the window.
    h.input_mut()
        .dropped_files
        .push(std::sync::Arc::new(Dropped(model.clone())));
    h.input_mut()
        .dropped_files
        .push(std::sync::Arc::new(Dropped(copy.clone())));
    h.step();
    wait_loaded(&mut h);
    let (files, model_dir) = h.state().opened();
    assert_eq!(files, [sample(), copy.clone()]);
    assert_eq!(model_dir, Some(model.as_path()));
    let session = h.state().session().unwrap();
    assert_eq!(session.episodes.len(), 4);
    assert!(session.model.is_some());
    assert!(session.episodes.iter().all(|e| e.prediction.is_some()));

    // Anything else is refused with its name.
    h.input_mut()
        .dropped_files
        .push(std::sync::Arc::new(Dropped(dir.path().join("train.toml"))));
    h.step();
    h.run();
    let err = h.state().load_error().unwrap().to_string();
    assert!(err.contains("train.toml"), "{err}");
}

#[test]
fn file_dialog_lists_models_folders_and_recordings() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    std::fs::copy(sample(), dir.path().join("a.mcap")).unwrap();
    std::fs::create_dir(dir.path().join("sub")).unwrap();
    let mut d = kubm::app::browse::FileDialog::new(dir.path().to_path_buf());
    let kinds: Vec<_> = d
        .entries()
        .iter()
        .map(|e| {
            (
                e.path.file_name().unwrap().to_string_lossy().to_string(),
                e.kind,
            )
        })
        .collect();
    use kubm::app::browse::EntryKind;
    assert_eq!(
        kinds,
        [
            ("model".to_string(), EntryKind::Model),
            ("sub".to_string(), EntryKind::Folder),
            ("a.mcap".to_string(), EntryKind::Recording),
        ]
    );
    assert_eq!(model.file_name().unwrap(), "model");
    // Drawn in a real egui pass, clicking a folder enters it.
    let mut h = Harness::builder().build_ui_state(
        |ui, d: &mut kubm::app::browse::FileDialog| {
            d.ui(ui);
        },
        d.clone(),
    );
    h.run();
    h.get_by_label("sub/").click();
    h.run();
    assert_eq!(h.state().dir(), dir.path().join("sub"));
    d = h.state().clone();
    assert!(d.entries().is_empty());
}

#[test]
fn zoom_pan_and_compare_thresholds() {
    let (_dir, session) = sample_session();
    let errors = session.episodes[0]
        .prediction
        .as_ref()
        .unwrap()
        .trace
        .errors
        .clone();
    let mut h = harness(ViewerApp::with_session(UiState::default(), Some(session)));
    h.run();

    // Scrolling over the frame view zooms about the pointer.
    let centre = h.ctx.viewport_rect().center();
    h.hover_at(centre);
    h.run();
    h.event(egui::Event::MouseWheel {
        unit: egui::MouseWheelUnit::Point,
        delta: egui::vec2(0.0, 120.0),
        phase: egui::TouchPhase::Move,
        modifiers: egui::Modifiers::NONE,
        source: egui::MouseWheelSource::Wheel,
    });
    h.run();
    let zoom = h.state().state.zoom;
    assert!(zoom > 1.0, "zoom {zoom}");

    // Zoom keeps the image point under the pointer in place; pan moves the centre.
    let app = h.state_mut();
    app.push(Command::ResetView);
    app.apply_commands();
    assert_eq!(app.view_center(), [80.0, 80.0]);
    app.push(Command::Zoom {
        factor: 2.0,
        about_px: [40.0, 40.0],
    });
    app.apply_commands();
    assert_eq!(app.state.zoom, 2.0);
    assert_eq!(app.view_center(), [60.0, 60.0]);
    app.push(Command::Pan([10.0, -5.0]));
    app.apply_commands();
    assert_eq!(app.view_center(), [50.0, 65.0]);
    app.push(Command::Zoom {
        factor: 1000.0,
        about_px: [0.0, 0.0],
    });
    app.apply_commands();
    assert_eq!(app.state.zoom, kubm::app::ZOOM_RANGE.1, "clamped");
    app.push(Command::ResetView);
    app.apply_commands();
    assert_eq!((app.state.zoom, app.state.view_center_px), (1.0, None));

    // A second threshold: its triggers follow the same trace and rule.
    let values: Vec<f64> = errors.iter().flatten().copied().collect();
    let mid = values.iter().copied().fold(0.0, f64::max) / 2.0;
    app.push(Command::SetCompareThreshold(Some(mid)));
    app.apply_commands();
    let rule_b = kubm::monitor::TriggerRule {
        threshold: mid,
        ..app.state.rule
    };
    let expect = triggers(&errors, &rule_b).len();
    assert_eq!(app.compare_triggers().unwrap().len(), expect);
    assert!(app.compare_summary().is_some());
    h.run();
    h.get_by_label_contains(&format!("B: {expect} triggers"));
    h.state_mut().push(Command::SetCompareThreshold(None));
    h.state_mut().apply_commands();
    assert!(h.state().compare_triggers().is_none());
}

/// The viewer rendered by wgpu (on this machine Mesa's software Vulkan or
/// OpenGL) and compared with the committed picture
/// `tests/snapshots/viewer_relocate_sample.png`; `UPDATE_SNAPSHOTS=1` writes it anew.
#[test]
fn rendered_snapshot_of_the_viewer() {
    let state = UiState {
        episode: 1,
        frame: 40,
        ..UiState::default()
    };
    rendered_snapshot(state, fixture_session(), "viewer_relocate_sample");
}

/// The viewer at 1280 x 800 rendered by wgpu and compared with
/// `tests/snapshots/NAME.png`. Up to 32 of its 1 024 000 pixels may differ by
/// more than the default colour threshold: Mesa's software rasterisers of
/// different machines round a few anti-aliased edges differently (between
/// two machines here 41 pixels differed, by at most 2 of 255 levels, and one
/// of them by more than the threshold), while a moved, missing or resized
/// widget changes thousands.
fn rendered_snapshot(state: UiState, session: kubm::app::Session, name: &str) {
    let mut h = Harness::builder()
        .with_size(egui::Vec2::new(1280.0, 800.0))
        .wgpu()
        .build_ui_state(
            |ui, app: &mut ViewerApp| app.show(ui),
            ViewerApp::with_session(state, Some(session)),
        );
    h.run();
    h.snapshot_options(
        name,
        &egui_kittest::SnapshotOptions::new().max_failed_pixels(32),
    );
}

#[test]
fn compares_two_models_on_the_same_episode() {
    let (da, db) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (a, b) = (common::tiny_model(da.path()), common::tiny_model(db.path()));
    // The second model differs: more K-UBM epochs from the same start.
    common::train_tiny(db.path(), &b, 6);
    let session = kubm::app::data::load_session_compare(
        &[sample()],
        Some(&a),
        Some(&b),
        &MonitorConfig::default(),
    )
    .unwrap();
    assert!(session.compare_model.is_some());
    let ep = &session.episodes[1];
    let (pa, pb) = (
        ep.prediction.as_ref().unwrap(),
        ep.compare.as_ref().unwrap(),
    );
    assert_ne!(
        pa.trace.errors, pb.trace.errors,
        "the two models predict differently"
    );
    let errors_b = pb.trace.errors.clone();
    let state = UiState {
        episode: 1,
        frame: 30,
        ..UiState::default()
    };
    let mut h = harness(ViewerApp::with_session(state, Some(session)));
    h.run();
    let app = h.state();
    let rule = app.compare_rule().expect("a second model makes side B");
    assert_eq!(rule.threshold, app.state.rule.threshold);
    let expect = triggers(&errors_b, &rule).len();
    assert_eq!(app.compare_triggers().unwrap().len(), expect);
    h.get_by_label_contains(&format!("B (comparison model): {expect} triggers"));
    h.get_by_label("comparison model points");
    // Scrubbing moves both: one frame for the whole view.
    h.key_press(egui::Key::ArrowRight);
    h.run();
    assert_eq!(h.state().state.frame, 31);
}

#[test]
fn model_health_shows_losses_modes_and_the_worst_episodes() {
    let (dir, session) = sample_session();
    let model_dir = session.model.as_ref().unwrap().dir.clone();
    // The training log read back: one row per epoch, as training wrote it.
    let log = session.model.as_ref().unwrap().train_log.clone().unwrap();
    assert_eq!(log.len(), 3);
    assert!(
        log.iter()
            .all(|e| e.train_loss.is_finite() && e.train_loss > 0.0)
    );
    let n_test = session
        .episodes
        .iter()
        .filter(|e| e.episode.meta.split == kubm::recording::Split::Test)
        .count();
    assert_eq!(
        log.iter().all(|e| e.val_loss.is_some()),
        n_test > 0,
        "validation loss exactly when there are test episodes"
    );

    // The panel's per-episode figures are what `eval-open-loop` computes.
    let loaded = kubm::model::load_model(&model_dir).unwrap();
    let eval_model = kubm::eval::open_loop::KubmModel::new(&loaded).unwrap();
    let eps: Vec<(usize, &kubm::recording::Episode)> = session
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (i, &e.episode))
        .collect();
    let report = kubm::eval::open_loop::evaluate(&eval_model, &eps).unwrap();
    let mut h = harness(ViewerApp::with_session(UiState::default(), Some(session)));
    let mut finals = Vec::new();
    for (i, want) in report.episodes.iter().enumerate() {
        let got = h.state_mut().health_errors(i).unwrap();
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-3 * b.abs().max(1.0);
        assert!(
            close(got.action_rmse, want.action_rmse),
            "episode {i}: {} vs {}",
            got.action_rmse,
            want.action_rmse
        );
        let end = got.final_point_rmse_px().unwrap();
        let want_end = *want.point_rmse_px.last().unwrap();
        assert!(close(end, want_end), "episode {i}: {end} vs {want_end} px");
        finals.push(end);
    }

    // Shown on demand: the loss curve's figures, the modes, the worst episodes.
    assert!(h.query_by_label_contains("worst episodes").is_none());
    h.get_by_label("model health").click();
    h.run();
    assert!(h.state().state.show_health);
    h.get_by_label_contains("training: loss per epoch");
    h.get_by_label_contains(&format!("epoch 2: train {:.4}", log[2].train_loss));
    h.get_by_label_contains("Koopman modes along this episode's plan");
    assert!(
        h.query_by_label_contains("largest at the end").is_some()
            || h.query_by_label_contains("no mode sizes").is_some()
    );
    if n_test < 2 {
        h.get_by_label_contains(&format!("train: {} episodes", 2 - n_test));
    }
    if n_test > 0 {
        h.get_by_label_contains(&format!("test: {n_test} episodes"));
    }
    // Clicking a listed episode selects it.
    let other = format!("relocate_sample.mcap:1: {:.1}", finals[1]);
    h.get_by_label(&other).scroll_to_me();
    h.run();
    h.get_by_label(&other).click();
    h.run();
    assert_eq!(h.state().state.episode, 1);

    // A malformed log names the file, line and field; the model still loads.
    std::fs::write(
        model_dir.join("train_log.csv"),
        "epoch,train_loss,val_loss,spectral_radius,secs\n0,1.0,,1.0,0.1\n1,abc,,1.0,0.1\n",
    )
    .unwrap();
    let e = kubm::model::read_train_log(&model_dir)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("train_log.csv") && e.contains("line 3, train_loss") && e.contains("`abc`"),
        "{e}"
    );
    let m = kubm::app::data::load_view_model(&model_dir).unwrap();
    assert!(m.train_log.is_err());
    std::fs::remove_file(model_dir.join("train_log.csv")).unwrap();
    assert_eq!(kubm::model::read_train_log(&model_dir).unwrap(), None);
    drop(dir);
}

/// The sample session with episode 1 marked perturbed at step 10.
fn perturbed_sample() -> (tempfile::TempDir, kubm::app::Session) {
    let (dir, session) = sample_session();
    (dir, perturbed(session))
}

/// The sample's second episode marked as moved at step 10.
fn perturbed(mut session: kubm::app::Session) -> kubm::app::Session {
    session.episodes[1]
        .prediction
        .as_mut()
        .unwrap()
        .trace
        .event_step = Some(10);
    session
}

/// The relocate sample with the committed tiny model
/// ([`common::fixture_model`]) for the rendered snapshots: a model trained in
/// the test comes out differently on CPUs whose products take other SIMD paths
/// (AVX2 against AVX-512), enough to move the tuning window's curves by a
/// pixel (350 pixels between two machines here).
fn fixture_session() -> kubm::app::Session {
    let model = common::fixture_model();
    load_session(&[sample()], Some(&model), &MonitorConfig::default()).unwrap()
}

#[test]
fn tuning_window_table_sweep_and_monitor_toml() {
    // Two nominal episodes: no trigger ratio to speak of.
    let (_d, session) = sample_session();
    let mut h = harness(ViewerApp::with_session(UiState::default(), Some(session)));
    h.run();
    h.get_by_label_contains("trigger ratio n/a (0 perturbed)");

    let (dir, session) = perturbed_sample();
    let errors: Vec<Vec<Option<f64>>> = session
        .episodes
        .iter()
        .map(|e| e.prediction.as_ref().unwrap().trace.errors.clone())
        .collect();
    let mut h = harness(ViewerApp::with_session(UiState::default(), Some(session)));
    h.run();
    h.key_press(egui::Key::T);
    h.run();
    assert!(h.state().state.show_tuning);
    h.get_by_label_contains("2 replayed recordings, 0 closed-loop runs");
    h.get_by_label_contains("Replays plan once at the first frame");
    h.get_by_label_contains("sweep over 1 nominal and 1 perturbed episodes");

    // The table's figures are the trigger rule's on each stored trace.
    for threshold in [2.0, 8.0, 25.0] {
        h.state_mut().push(Command::SetThreshold(threshold));
        h.state_mut().apply_commands();
        h.run();
        let rule = h.state().state.rule;
        let stats = h.state_mut().episode_stats().to_vec();
        for (i, e) in errors.iter().enumerate() {
            let trig = triggers(e, &rule);
            let s = stats[i].unwrap();
            assert_eq!(s.triggers, trig.len());
            assert_eq!(s.first_trigger, trig.first().copied());
        }
        let s1 = stats[1].unwrap();
        let detected = triggers(&errors[1], &rule)
            .into_iter()
            .find(|&t| (10..30).contains(&t));
        assert_eq!(s1.delay_steps, detected.map(|t| t - 10));
        assert_eq!(
            s1.false_triggers,
            triggers(&errors[1], &rule)
                .iter()
                .filter(|&&t| t < 10)
                .count()
        );
        // The all-episode line is the sum of the table.
        let summary = h.state_mut().summary().unwrap();
        assert_eq!(
            summary.point.trigger_ratio,
            f64::from(u8::from(detected.is_some()))
        );
        assert_eq!(
            summary.point.false_triggers_per_episode,
            stats[0].unwrap().false_triggers as f64
        );
        h.get_by_label_contains(&format!("{threshold:.2} px, debounce"));
    }
    // The sweep curve: false triggers never rise with the threshold.
    let curve = h.state_mut().sweep_curve().to_vec();
    assert!(curve.len() > 10, "{}", curve.len());
    assert!(curve.windows(2).all(|w| w[0].threshold < w[1].threshold
        && w[1].false_triggers_per_episode <= w[0].false_triggers_per_episode));

    // Clicking a row selects the episode.
    h.get_by_label("relocate_sample.mcap:1").click();
    h.run();
    assert_eq!(h.state().state.episode, 1);

    // Write the rule into a monitor.toml, change it, read it back.
    let toml = dir.path().join("monitor.toml");
    h.get_by_label("monitor.toml")
        .set_text_value_accesskit(&toml.display().to_string());
    h.run();
    h.state_mut().push(Command::SetThreshold(12.5));
    h.state_mut().apply_commands();
    h.run();
    h.get_by_label("save").click();
    h.run();
    h.get_by_label_contains(&format!("wrote {}", toml.display()));
    let cfg = crate::common::read_monitor_toml(&toml);
    assert_eq!(cfg.rule.threshold, 12.5);
    h.state_mut().push(Command::SetThreshold(3.0));
    h.state_mut().apply_commands();
    h.run();
    h.get_by_label("load").click();
    h.run();
    assert_eq!(h.state().state.rule.threshold, 12.5);
    h.get_by_label_contains(&format!("loaded {}", toml.display()));

    // Saving keeps the file's other settings.
    let text = std::fs::read_to_string(&toml)
        .unwrap()
        .replace("replan_every_steps = 0", "replan_every_steps = 7");
    std::fs::write(&toml, text).unwrap();
    h.get_by_label("save").click();
    h.run();
    let cfg = crate::common::read_monitor_toml(&toml);
    assert_eq!(cfg.replan_every_steps, 7);

    // A threshold that grows along the episode: loaded with the rule, the
    // table and summary score it as the live monitor applies it, and saving
    // keeps it.
    let shape: Vec<f64> = (0..40).map(|k| (0.25 + k as f64 / 40.0).min(1.0)).collect();
    let mut with_shape = cfg.clone();
    with_shape.threshold_shape = shape.clone();
    // A threshold at which the shape changes some trigger on these traces.
    let mut values: Vec<f64> = errors.iter().flatten().flatten().copied().collect();
    values.sort_by(f64::total_cmp);
    with_shape.rule.threshold = values
        .iter()
        .map(|v| v * 2.0)
        .find(|&t| {
            let r = kubm::monitor::TriggerRule {
                threshold: t,
                ..with_shape.rule
            };
            errors
                .iter()
                .any(|e| triggers_shaped(e, &r, &shape) != triggers(e, &r))
        })
        .unwrap();
    std::fs::write(&toml, toml::to_string(&with_shape).unwrap()).unwrap();
    h.get_by_label("load").click();
    h.run();
    assert_eq!(h.state().state.threshold_shape, shape);
    h.get_by_label_contains("(threshold_shape)");
    let rule = h.state().state.rule;
    let stats = h.state_mut().episode_stats().to_vec();
    let mut differs = false;
    for (i, e) in errors.iter().enumerate() {
        let trig = triggers_shaped(e, &rule, &shape);
        differs |= trig != triggers(e, &rule);
        assert_eq!(stats[i].unwrap().triggers, trig.len());
        assert_eq!(stats[i].unwrap().first_trigger, trig.first().copied());
    }
    assert!(differs, "the shape changes no trigger on these traces");
    assert_eq!(
        h.state().current_triggers(),
        triggers_shaped(&errors[h.state().state.episode], &rule, &shape)
    );
    h.get_by_label("save").click();
    h.run();
    let cfg = crate::common::read_monitor_toml(&toml);
    assert_eq!(cfg.threshold_shape, shape);
    // A shape with a value that is not finite and > 0 is not taken.
    h.state_mut()
        .push(Command::SetThresholdShape(vec![0.5, f64::NAN]));
    h.state_mut().apply_commands();
    assert_eq!(h.state().state.threshold_shape, shape);

    // A bad file: the error names it and the key; the rule stays.
    std::fs::write(&toml, "[rule]\nthreshold = -1.0\n").unwrap();
    h.get_by_label("load").click();
    h.run();
    h.get_by_label_contains("rule.threshold = -1");
    h.get_by_label_contains(&toml.display().to_string());
    assert_eq!(h.state().state.rule.threshold, with_shape.rule.threshold);
}

#[test]
fn episode_list_sorts_and_filters_and_up_down_follow_it() {
    let (_dir, session) = perturbed_sample();
    let n1 = triggers(
        &session.episodes[1]
            .prediction
            .as_ref()
            .unwrap()
            .trace
            .errors,
        &UiState::default().rule,
    )
    .len();
    let n0 = triggers(
        &session.episodes[0]
            .prediction
            .as_ref()
            .unwrap()
            .trace
            .errors,
        &UiState::default().rule,
    )
    .len();
    assert_ne!(n0, n1, "the two sample episodes trigger differently");
    let mut h = harness(ViewerApp::with_session(UiState::default(), Some(session)));
    h.run();
    // The split is shown.
    h.get_by_label_contains("relocate_sample.mcap:0  train");
    h.get_by_label_contains("relocate_sample.mcap:1  test");
    assert_eq!(h.state_mut().listed_episodes(), vec![0, 1]);
    h.state_mut().state.episode_list.sort = kubm::app::EpisodeSort::Triggers;
    let most_first = if n1 > n0 { vec![1, 0] } else { vec![0, 1] };
    assert_eq!(h.state_mut().listed_episodes(), most_first);
    // Down follows the list's order.
    h.state_mut().push(Command::SelectEpisode(most_first[0]));
    h.state_mut().apply_commands();
    h.key_press(egui::Key::ArrowDown);
    h.run();
    assert_eq!(h.state().state.episode, most_first[1]);
    h.state_mut().state.episode_list.split = Some(kubm::recording::Split::Test);
    h.run();
    assert_eq!(h.state_mut().listed_episodes(), vec![1]);
    h.get_by_label_contains("1 of 2 shown");
    assert!(
        h.query_by_label_contains("relocate_sample.mcap:0")
            .is_none()
    );
    h.state_mut().state.episode_list = kubm::app::EpisodeList {
        success: Some(false),
        ..Default::default()
    };
    assert!(
        h.state_mut().listed_episodes().is_empty(),
        "both samples succeed"
    );
    h.state_mut().state.episode_list = kubm::app::EpisodeList {
        replanned: true,
        ..Default::default()
    };
    assert!(
        h.state_mut().listed_episodes().is_empty(),
        "replays never replan"
    );
}

#[test]
fn hovering_a_point_reads_it_out_and_layers_that_cannot_apply_are_greyed() {
    let (_dir, session) = sample_session();
    let ep = &session.episodes[1];
    let t = 40;
    let tracks = ep.episode.tracks.as_ref().unwrap();
    let k = tracks.visible_at(t).iter().position(|&v| v).unwrap();
    let tracked = tracks.points_at(t)[k];
    let predicted = ep.prediction.as_ref().unwrap().monitored_px(t).unwrap()[k];
    let state = UiState {
        episode: 1,
        frame: t,
        ..UiState::default()
    };
    let mut h = harness(ViewerApp::with_session(state, Some(session)));
    h.run();
    let at = h.state().image_to_screen(tracked).unwrap();
    h.hover_at(at);
    h.run();
    let text = h
        .state()
        .hovered_point()
        .expect("a point under the pointer")
        .to_string();
    // The nearest point of either set is read out; both positions and the error.
    assert!(text.starts_with("point "), "{text}");
    let error = (predicted[0] - tracked[0]).hypot(predicted[1] - tracked[1]);
    if text.starts_with(&format!("point {k}\n")) {
        assert!(
            text.contains(&format!("({:.1}, {:.1}) px", tracked[0], tracked[1])),
            "{text}"
        );
        assert!(text.contains(&format!("error     {error:.2} px")), "{text}");
    }
    assert!(text.contains("tracked") && text.contains("predicted") && text.contains("error"));
    // Away from every point nothing is read out.
    h.hover_at(egui::Pos2::new(700.0, 70.0));
    h.run();
    assert!(h.state().hovered_point().is_none());

    // No comparison model and no replan in a replay: those layers are greyed.
    let before = h.state().state.layers;
    for name in ["comparison model points", "replanned points"] {
        h.get_by_label(name).click();
        h.run();
    }
    assert_eq!(
        h.state().state.layers,
        before,
        "greyed layers do not toggle"
    );
    h.get_by_label("residuals").click();
    h.run();
    assert!(!h.state().state.layers.residuals);
    h.get_by_label("residuals").click();
    h.run();
    // Every residual drawing draws.
    for mode in kubm::app::ResidualMode::ALL {
        h.state_mut().state.residual_mode = mode;
        h.run();
    }
}

/// The tuning window over the perturbed sample with per-point error colours,
/// rendered for the docs (`tests/snapshots/viewer_tuning.png`).
#[test]
fn rendered_snapshot_of_the_tuning_window() {
    let state = UiState {
        episode: 1,
        frame: 40,
        show_tuning: true,
        residual_mode: kubm::app::ResidualMode::ErrorColour,
        ..UiState::default()
    };
    rendered_snapshot(state, perturbed(fixture_session()), "viewer_tuning");
}

#[test]
fn a_model_of_another_task_is_flagged() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let open = sample().with_file_name("open_sample.mcap");
    let session = load_session(&[open, sample()], Some(&model), &MonitorConfig::default()).unwrap();
    let state = UiState {
        show_health: true,
        ..UiState::default()
    };
    let mut h = harness(ViewerApp::with_session(state, Some(session)));
    h.run();
    let why = h
        .state()
        .model_mismatch()
        .expect("relocate model on the open task");
    assert!(
        why.contains("trained on task `relocate`, this episode is `open`"),
        "{why}"
    );
    h.get_by_label_contains("its predictions, plans and spectrum do not apply here");
    h.get_by_label_contains("these figures are the model's, not this episode's");
    h.get_by_label_contains("another task or joint set");
    // On the relocate episodes the model fits: no warning.
    h.state_mut().push(Command::SelectEpisode(2));
    h.state_mut().apply_commands();
    h.run();
    assert!(h.state().model_mismatch().is_none());
    assert!(h.query_by_label_contains("do not apply here").is_none());
}

/// `kubm view --screenshot` renders the real app (eframe, OpenGL on Mesa)
/// under Xvfb once the recording and model are loaded, and exits.
#[test]
fn view_screenshot_renders_the_real_app_and_exits() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model(dir.path());
    let png = dir.path().join("view.png");
    let out = std::process::Command::new("xvfb-run")
        .args(["-a", "-s", "-screen 0 1600x1000x24"])
        .arg(env!("CARGO_BIN_EXE_kubm"))
        .arg("view")
        .arg(sample())
        .arg("--model")
        .arg(&model)
        .args([
            "--episode",
            "1",
            "--frame",
            "40",
            "--size",
            "1100x720",
            "--screenshot",
        ])
        .arg(&png)
        .output()
        .expect("xvfb-run (Debian package xvfb; ./check.sh installs it)");
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("wrote "));
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (1100, 720));
    // The camera frame (the simulator's table) is in the picture.
    let table = img
        .pixels()
        .filter(|p| {
            let [r, g, b] = p.0;
            r.abs_diff(214) <= 4 && g.abs_diff(200) <= 4 && b.abs_diff(170) <= 4
        })
        .count();
    assert!(table > 20_000, "{table} table pixels");
    // A bad size is refused by name.
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_kubm"))
        .args(["view", "--size", "12x12", "--screenshot"])
        .arg(&png)
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("expected WIDTHxHEIGHT"));
}

/// The bottom panel's top edge drags: the plots get the room, the frame view
/// gives it up; the panel cannot shrink below plots of the minimum height.
#[test]
fn the_plot_panel_resizes_by_dragging_its_edge() {
    let (_dir, session) = sample_session();
    let mut h = harness(ViewerApp::with_session(UiState::default(), Some(session)));
    h.run();
    let before = h.state().bottom_panel_rect().unwrap();
    let frame_before = h.state().frame_image_rect().unwrap();
    let drag = |h: &mut Harness<'static, ViewerApp>, from: egui::Pos2, to: egui::Pos2| {
        h.hover_at(from);
        h.run();
        h.drag_at(from);
        h.run();
        for i in 1..=5 {
            h.hover_at(from + (to - from) * (i as f32 / 5.0));
            h.run();
        }
        h.drop_at(to);
        h.run();
    };
    let edge = egui::pos2(700.0, before.top());
    drag(&mut h, edge, edge - egui::vec2(0.0, 150.0));
    let after = h.state().bottom_panel_rect().unwrap();
    assert!(
        (after.height() - before.height() - 150.0).abs() < 8.0,
        "{before:?} -> {after:?}"
    );
    let frame_after = h.state().frame_image_rect().unwrap();
    assert!(frame_after.height() < frame_before.height() - 100.0);
    // Down past the minimum: the panel stops at plots of the minimum height.
    let edge = egui::pos2(700.0, after.top());
    drag(&mut h, edge, egui::pos2(700.0, 790.0));
    let low = h.state().bottom_panel_rect().unwrap();
    assert!(
        low.height() >= 200.0 && low.height() < before.height(),
        "{low:?}"
    );
}

/// The tuning window runs the current rule closed loop (with the
/// `monitor.toml`'s other settings) and its figures are what `kubm eval`
/// then measures on the same scenes; replay figures of the same rule sit
/// beside them.
#[test]
fn tuning_window_runs_the_rule_closed_loop_as_kubm_eval_scores_it() {
    let dir = tempfile::tempdir().unwrap();
    let task_dir = common::tiny_relocate_task(dir.path());
    let root = dir.path().join("models");
    let model = task_dir.join("kubm");
    let session = load_session(&[sample()], Some(&model), &MonitorConfig::default()).unwrap();
    // A setting besides the rule that changes the run: the check uses it, as eval does.
    let toml = task_dir.join("monitor.toml");
    std::fs::write(&toml, "replan_every_steps = 4\n").unwrap();
    let mut state = UiState::default();
    state.rule.threshold = 2.0;
    state.rule.debounce = 2;
    let mut h = harness(ViewerApp::with_session(state, Some(session)));
    h.run();
    h.key_press(egui::Key::T);
    h.run();
    h.get_by_label_contains("Closed loop: what `kubm eval` measures");
    h.get_by_label("monitor.toml")
        .set_text_value_accesskit(&toml.display().to_string());
    h.run();
    // The rule goes into the file eval reads (its other settings kept).
    h.get_by_label("save").click();
    h.run();
    for (label, value) in [
        ("scenes per scenario", 3.0),
        ("scene seed", 1000.0),
        ("object moved at step", 5.0),
        ("steps per scene", 20.0),
    ] {
        h.get_by_label(label).set_value_accesskit(value);
        h.run();
    }
    h.get_by_label("run this rule closed loop").click();
    h.step();
    assert!(h.state().is_checking());
    // A spinner repaints: step rather than run until settled.
    h.step();
    h.get_by_label_contains("running 3 nominal and 3 perturbed relocate scenes from seed 1000");
    assert!(
        h.state_mut()
            .wait_check(std::time::Duration::from_secs(120)),
        "the check did not finish in 120 s"
    );
    h.run();
    h.get_by_label_contains("closed loop at 2.00 px, debounce 2: trigger ratio");
    let checks = h.state().closed_loop_checks().to_vec();
    assert_eq!(checks.len(), 1);
    let c = &checks[0];
    assert_eq!((c.rule.threshold, c.rule.debounce), (2.0, 2));
    assert_eq!(c.task, "relocate");
    assert!(
        c.monitor_from.ends_with("monitor.toml"),
        "{}",
        c.monitor_from
    );
    // The replay figure of the same rule sits beside it.
    let replay = h.state_mut().summary().unwrap().point;
    assert_eq!(c.replay, Some(replay));

    let eval_out = dir.path().join("eval");
    common::ok(&[
        "eval",
        "--model",
        s(&root),
        "--tasks",
        "relocate",
        "--episodes",
        "3",
        "--seed",
        "1000",
        "--at",
        "5",
        "--steps",
        "20",
        "--scenario",
        "nominal,perturb",
        "--no-baselines",
        "--out",
        s(&eval_out),
        "-q",
    ]);
    let scores = std::fs::read_to_string(eval_out.join("scores.csv")).unwrap();
    let field = |scenario: &str, column: usize| {
        crate::common::eval_score(&scores, "relocate", scenario, "kubm + replan", column)
    };
    // scores.csv: success_rate is column 4, trigger_ratio 5, false triggers 7.
    let p = c.point;
    assert!(
        (field("perturb", 5) - p.trigger_ratio).abs() < 1e-9,
        "{scores}\n{p:?}"
    );
    assert!(
        (field("nominal", 7) - p.false_triggers_per_episode).abs() < 1e-9,
        "{scores}\n{p:?}"
    );
    assert!(
        (field("nominal", 4) - p.nominal_success).abs() < 1e-9,
        "{scores}\n{p:?}"
    );
    assert!(
        (field("perturb", 4) - p.perturbed_success).abs() < 1e-9,
        "{scores}\n{p:?}"
    );
    // The period from monitor.toml was in the run: without it the figures
    // may differ, but the run must have used the file's setting.
    let run = std::fs::read_to_string(eval_out.join("run.json")).unwrap();
    assert!(run.contains("\"replan_every_steps\": 4"), "{run}");

    // Without a model of a simulated task there is nothing to run.
    let (_d, session) = sample_session();
    let mut no_model = session;
    no_model.model = None;
    let mut h = harness(ViewerApp::with_session(UiState::default(), Some(no_model)));
    h.run();
    h.key_press(egui::Key::T);
    h.run();
    h.get_by_label_contains("needs a model: open a model folder");
}
