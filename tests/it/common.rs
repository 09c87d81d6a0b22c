//! Helpers shared by the integration tests.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Output};

use kubm::recording::{Episode, Series};
use kubm::sim::{self, SimConfig, tasks::TaskKind};

/// A few short simulated episodes with frames and tracks.
pub fn small_episodes(task: TaskKind, n: usize, steps: usize) -> Vec<Episode> {
    let mut cfg = SimConfig::new(task);
    cfg.episodes = n;
    cfg.steps = steps;
    cfg.image_px = 64;
    cfg.n_points = 16;
    cfg.test_fraction = 0.5;
    sim::generate(&cfg, |_| {}).expect("sim generates")
}

/// Adds a deterministic external feature stream to an episode.
pub fn with_features(mut ep: Episode, dim: usize) -> Episode {
    let mut f = Series::new(dim);
    for t in 0..ep.len() {
        let row: Vec<f64> = (0..dim)
            .map(|k| (t * dim + k) as f64 * 0.25 - 3.0)
            .collect();
        f.push(&row);
    }
    ep.features = Some(f);
    ep
}

/// Copies an MCAP file message by message through `edit`, which may change or
/// drop messages (return None). Schemas, channels and metadata are kept.
pub fn rewrite(
    input: &[u8],
    mut edit: impl FnMut(&str, u32, Vec<u8>) -> Option<Vec<u8>>,
) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .create(&mut out)
            .unwrap();
        for rec in mcap::read::LinearReader::new(input).unwrap() {
            if let mcap::records::Record::Metadata(m) = rec.unwrap() {
                w.write_metadata(&m).unwrap();
            }
        }
        let mut ids: BTreeMap<String, u16> = BTreeMap::new();
        for msg in mcap::MessageStream::new(input).unwrap() {
            let msg = msg.unwrap();
            let ch = &msg.channel;
            let id = match ids.get(&ch.topic) {
                Some(&id) => id,
                None => {
                    let s = ch.schema.as_ref().unwrap();
                    let sid = w.add_schema(&s.name, &s.encoding, &s.data).unwrap();
                    let id = w
                        .add_channel(sid, &ch.topic, &ch.message_encoding, &ch.metadata)
                        .unwrap();
                    ids.insert(ch.topic.clone(), id);
                    id
                }
            };
            if let Some(data) = edit(&ch.topic, msg.sequence, msg.data.into_owned()) {
                let header = mcap::records::MessageHeader {
                    channel_id: id,
                    sequence: msg.sequence,
                    log_time: msg.log_time,
                    publish_time: msg.publish_time,
                };
                w.write_to_known_channel(&header, &data).unwrap();
            }
        }
        w.finish().unwrap();
    }
    out.into_inner()
}

pub fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Runs the `kubm` binary.
pub fn kubm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_kubm"))
        .args(args)
        .output()
        .expect("runs kubm")
}

/// Runs `kubm`, expecting success; returns its stdout.
pub fn ok(args: &[&str]) -> String {
    let out = kubm(args);
    assert!(
        out.status.success(),
        "kubm {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Runs `kubm`, expecting a clean failure (no panic); returns its stderr.
pub fn fails(args: &[&str]) -> String {
    let out = kubm(args);
    assert!(!out.status.success(), "kubm {args:?} should fail");
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(!err.contains("panicked"), "kubm {args:?} panicked: {err}");
    err
}

/// A path as a command-line argument.
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The relocate sample recording in the repository.
pub fn sample_recording() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("recordings/relocate_sample.mcap")
}

/// A tiny K-UBM trained as [`train_tiny`] trains it (3 epochs), committed in
/// `tests/fixtures/tiny_relocate_model` for tests whose figures must not
/// depend on the CPU that trains. Made anew by `kubm train` with
/// `train_tiny`'s config and arguments, then `UPDATE_SNAPSHOTS=1` for the
/// rendered snapshots that read it.
pub fn fixture_model() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_relocate_model")
}

/// The `monitor.toml` at `path`, read and checked for the sim tasks' 9 joints.
pub fn read_monitor_toml(path: &Path) -> kubm::monitor::MonitorConfig {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    kubm::monitor::MonitorConfig::from_toml(&text, 9)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A copy of [`fixture_model`] at `dir/relocate/kubm`, the layout `kubm
/// eval --model dir` reads (settings beside it go in `dir/relocate`).
pub fn fixture_model_in(dir: &Path) -> std::path::PathBuf {
    let model = dir.join("relocate").join("kubm");
    std::fs::create_dir_all(&model).unwrap();
    for f in std::fs::read_dir(fixture_model()).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, model.join(f.file_name().unwrap())).unwrap();
    }
    model
}

/// A tiny K-UBM trained in a few seconds on the relocate sample, in `dir/model`.
pub fn tiny_model(dir: &Path) -> std::path::PathBuf {
    let out = dir.join("model");
    train_tiny(dir, &out, 3);
    out
}

/// A models folder as `kubm eval --model` reads it, `dir/models/relocate/kubm`
/// holding a tiny K-UBM (3 epochs); returns `dir/models/relocate`.
pub fn tiny_relocate_task(dir: &Path) -> std::path::PathBuf {
    let task_dir = dir.join("models").join("relocate");
    std::fs::create_dir_all(&task_dir).unwrap();
    train_tiny(dir, &task_dir.join("kubm"), 3);
    task_dir
}

/// Trains a tiny K-UBM (`epochs` K-UBM epochs) on the relocate sample into
/// `out`, with its config in `dir`.
pub fn train_tiny(dir: &Path, out: &Path, epochs: usize) {
    let cfg = dir.join("train.toml");
    std::fs::write(
        &cfg,
        "[kubm]\nhidden = [32]\nlift_dim = 16\nkoopman_refit = \"off\"\n[flow_ae]\nbatch_size = 8\nlr = 0.01\n",
    )
    .unwrap();
    let sample = sample_recording();
    ok(&[
        "train",
        "--config",
        s(&cfg),
        "--data",
        s(&sample),
        "--out",
        s(out),
        "--epochs",
        &epochs.to_string(),
        "--ae-epochs",
        "20",
        "--horizon",
        "5",
        "--quiet",
    ]);
}

/// Runs the `rerun` CLI; returns stdout and stderr.
pub fn rerun(args: &[&str]) -> String {
    let out = Command::new("rerun")
        .args(args)
        .output()
        .expect("the rerun CLI runs (pip install rerun-sdk==0.36.3; ./check.sh installs it)");
    assert!(
        out.status.success(),
        "rerun {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr)
}

/// Checks an .rrd with `rerun rrd verify` and returns `rerun rrd print`.
pub fn verified_rrd(rrd: &Path) -> String {
    let rrd = rrd.to_str().unwrap();
    let verify = rerun(&["rrd", "verify", rrd]);
    assert!(verify.contains("verified without error"), "{verify}");
    rerun(&["rrd", "print", rrd])
}

/// The replan count a command printed as `(N replans)`.
pub fn replan_count(out: &str) -> usize {
    out.split(" replans")
        .next()
        .and_then(|m| m.rsplit('(').next())
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("no replan count in {out}"))
}

/// A hand edit: sets `key` of the JSON file at `path` to `value`; returns the
/// text it had.
pub fn edit_json(path: &Path, key: &str, value: serde_json::Value) -> String {
    let original = std::fs::read_to_string(path).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&original).unwrap();
    json[key] = value;
    std::fs::write(path, json.to_string()).unwrap();
    original
}

/// A numeric CSV such as tune's `closed_loop.csv`: its header and rows, a
/// cell that is not a number read as NaN.
pub fn numeric_csv(text: &str) -> (Vec<String>, Vec<Vec<f64>>) {
    let mut lines = text.lines();
    let header = lines
        .next()
        .unwrap_or_default()
        .split(',')
        .map(String::from)
        .collect();
    let rows = lines
        .map(|l| {
            l.split(',')
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    (header, rows)
}

/// A figure of `kubm eval`'s `scores.csv`: column `column` (success_rate 4,
/// trigger_ratio 5, false_triggers_per_episode 7) of the row of `task`,
/// `scenario` and `policy`.
pub fn eval_score(scores: &str, task: &str, scenario: &str, policy: &str, column: usize) -> f64 {
    let row = scores
        .lines()
        .find(|l| l.starts_with(&format!("{task},{scenario},{policy},")))
        .unwrap_or_else(|| panic!("no row {task},{scenario},{policy} in\n{scores}"));
    row.split(',')
        .nth(column)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("column {column} of `{row}` is not a number"))
}

/// `kubm bridge eval --clamp` of `model` through the bridge at `endpoint`
/// (token `secret`), `episodes` scenes from `seed`, with `extra` flags, into
/// `out`; returns what it printed.
pub fn bridge_eval(
    model: &Path,
    endpoint: &str,
    episodes: &str,
    seed: &str,
    extra: &[&str],
    out: &Path,
) -> String {
    let mut args = vec![
        "bridge",
        "eval",
        "--model",
        s(model),
        "--endpoint",
        endpoint,
        "--token",
        "secret",
        "--episodes",
        episodes,
        "--seed",
        seed,
        "--clamp",
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    ok(&args)
}
