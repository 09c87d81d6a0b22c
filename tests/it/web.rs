//! `kubm serve` and the viewer in the browser: what the site answers (without
//! sockets), the server on loopback, and the real page in headless Chromium.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use kubm::recording::{ReadConfig, read_recording, read_recording_bytes};
use kubm::serve::{ServeConfig, Site};

use crate::common::{fails, s, sample_recording, tiny_model};

/// A bundle folder with placeholder files (the site only serves them).
fn fake_bundle(dir: &Path) -> PathBuf {
    let b = dir.join("bundle");
    std::fs::create_dir_all(&b).unwrap();
    std::fs::write(b.join("index.html"), "<!DOCTYPE html><title>kubm</title>").unwrap();
    std::fs::write(b.join("kubm_web.js"), "export default function init() {}").unwrap();
    std::fs::write(b.join("kubm_web_bg.wasm"), b"\0asm\x01\0\0\0").unwrap();
    b
}

/// The browser bundle scripts/web-build.sh made (check.sh builds it first).
fn real_bundle() -> PathBuf {
    let b = Path::new(env!("CARGO_MANIFEST_DIR")).join("web/dist");
    assert!(
        b.join("kubm_web_bg.wasm").is_file(),
        "no browser bundle at {}: run scripts/web-build.sh (./check.sh does)",
        b.display()
    );
    b
}

fn gunzip(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(data)
        .read_to_end(&mut out)
        .expect("a gzip stream");
    out
}

/// A folder of recordings: two real ones (one in a subfolder), a symlink
/// inside the tree, a symlink to a secret file outside it, and a corrupt file.
struct Tree {
    _tmp: tempfile::TempDir,
    root: PathBuf,
    bundle: PathBuf,
    secret: PathBuf,
}

const SECRET: &str = "kubm-serve-secret-8d1f3c";

fn tree() -> Tree {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("recs");
    std::fs::create_dir_all(root.join("sub")).unwrap();
    std::fs::copy(sample_recording(), root.join("a.mcap")).unwrap();
    std::fs::copy(sample_recording(), root.join("sub/b.mcap")).unwrap();
    std::os::unix::fs::symlink(root.join("a.mcap"), root.join("inside.mcap")).unwrap();
    let outside = tmp.path().join("outside");
    std::fs::create_dir_all(&outside).unwrap();
    let secret = outside.join("secret.mcap");
    std::fs::write(&secret, SECRET).unwrap();
    std::os::unix::fs::symlink(&secret, root.join("escape.mcap")).unwrap();
    std::os::unix::fs::symlink(&outside, root.join("escape_dir")).unwrap();
    std::fs::write(root.join("zz_bad.mcap"), b"\x89MCAP0\r\nnot really").unwrap();
    let bundle = fake_bundle(tmp.path());
    Tree {
        root,
        bundle,
        secret,
        _tmp: tmp,
    }
}

/// The site lists exactly the recordings under the folder (symlinks out of
/// it skipped and said so), serves each as an uncompressed MCAP that reads
/// back to the same episodes, gzipped when asked, and answers nothing else:
/// `..`, absolute paths, encoded dots, other numbers and methods.
#[test]
fn serve_answers_only_what_it_was_given() {
    let t = tree();
    let site = Site::new(&ServeConfig {
        inputs: vec![t.root.clone()],
        bundle: t.bundle.clone(),
        ..Default::default()
    })
    .unwrap();
    assert_eq!(
        site.recording_names(),
        vec![
            "recs/a.mcap",
            "recs/inside.mcap",
            "recs/sub/b.mcap",
            "recs/zz_bad.mcap"
        ]
    );
    let skipped = site.skipped.join("\n");
    assert!(
        skipped.contains("escape.mcap") && skipped.contains("a symlink out of"),
        "{skipped}"
    );
    assert!(skipped.contains("escape_dir"), "{skipped}");

    let index = site.respond("GET", "/api/session", false);
    assert_eq!(index.status, 200);
    let index: kubm::app::web::WebIndex = serde_json::from_slice(&index.body).unwrap();
    assert_eq!(index.recordings.len(), 4);
    assert_eq!(index.recordings[0].url, "api/recording/0");
    assert!(index.model.is_none());

    // The served copy holds the same episodes, with no compressed chunk.
    let original = read_recording(&sample_recording(), &ReadConfig::default()).unwrap();
    let plain = site.respond("GET", "/api/recording/0", false);
    assert_eq!((plain.status, plain.gzip), (200, false));
    let summary = mcap::Summary::read(&plain.body)
        .unwrap()
        .expect("a summary");
    assert!(!summary.chunk_indexes.is_empty());
    assert!(
        summary
            .chunk_indexes
            .iter()
            .all(|c| c.compression.is_empty())
    );
    let served =
        read_recording_bytes(&plain.body, Path::new("a.mcap"), &ReadConfig::default()).unwrap();
    assert_eq!(served.episodes.len(), original.episodes.len());
    assert_eq!(served.episodes, original.episodes);
    assert_eq!(served.runs, original.runs);
    let packed = site.respond("GET", "/api/recording/0?x=1", true);
    assert!(packed.gzip);
    assert!(
        packed.body.len() < plain.body.len() / 2,
        "{} vs {}",
        packed.body.len(),
        plain.body.len()
    );
    assert_eq!(gunzip(&packed.body), *plain.body);

    // A corrupt recording is an error naming it.
    let bad = site.respond("GET", "/api/recording/3", false);
    assert_eq!(bad.status, 422);
    let reason = String::from_utf8_lossy(&bad.body);
    assert!(reason.contains("zz_bad.mcap"), "{reason}");

    for url in [
        "/../Cargo.toml",
        "/api/recording/../../Cargo.toml",
        "/api/recording/4",
        "/api/recording/01",
        "/api/recording/-1",
        "/api/recording/+1",
        "/api/recording/0/",
        "/api/model/0/0",
        "//etc/passwd",
        "/etc/passwd",
        "/%2e%2e/%2e%2e/etc/passwd",
        "/index.html/../../Cargo.toml",
        "/recs/escape.mcap",
        &format!("/{}", t.secret.display()),
        "/api/session/../recording/0",
        "/Cargo.toml",
    ] {
        let r = site.respond("GET", url, false);
        assert_eq!(r.status, 404, "{url}");
        assert!(!String::from_utf8_lossy(&r.body).contains(SECRET), "{url}");
    }
    assert_eq!(site.respond("GET", "no-slash", false).status, 400);
    assert_eq!(site.respond("POST", "/api/session", false).status, 405);
    assert_eq!(site.respond("DELETE", "/index.html", false).status, 405);
    let page = site.respond("GET", "/", false);
    assert_eq!(
        (page.status, page.content_type),
        (200, "text/html; charset=utf-8")
    );
    let wasm = site.respond("GET", "/kubm_web_bg.wasm", true);
    assert_eq!(
        (wasm.status, wasm.content_type, wasm.gzip),
        (200, "application/wasm", true)
    );
}

/// Bad set-ups are refused with the reason: no bundle, an address off
/// loopback without --public, a missing recording, a folder that is not a
/// model, a folder without recordings.
#[test]
fn serve_refuses_bad_setups() {
    let t = tree();
    let rec = t.root.join("a.mcap");
    let err = fails(&[
        "serve",
        s(&rec),
        "--bundle",
        "/nonexistent/dist",
        "--listen",
        "127.0.0.1:0",
    ]);
    assert!(
        err.contains("no browser bundle") && err.contains("scripts/web-build.sh"),
        "{err}"
    );
    let err = fails(&[
        "serve",
        s(&rec),
        "--bundle",
        s(&t.bundle),
        "--listen",
        "0.0.0.0:0",
    ]);
    assert!(
        err.contains("not a loopback address") && err.contains("--public"),
        "{err}"
    );
    let missing = t.root.join("missing.mcap");
    let err = fails(&["serve", s(&missing), "--bundle", s(&t.bundle)]);
    assert!(err.contains("missing.mcap"), "{err}");
    let err = fails(&[
        "serve",
        s(&rec),
        "--model",
        s(&t.root),
        "--bundle",
        s(&t.bundle),
    ]);
    assert!(err.contains("not a model folder"), "{err}");
    let empty = t.bundle.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let err = fails(&["serve", s(&empty), "--bundle", s(&t.bundle)]);
    assert!(err.contains("holds no .mcap recording"), "{err}");
}

/// `--public` lets the server listen off loopback, and says what that means.
#[test]
fn serve_warns_when_public() {
    let t = tree();
    let rec = t.root.join("a.mcap");
    let args = [
        s(&rec),
        "--bundle",
        s(&t.bundle),
        "--listen",
        "0.0.0.0:0",
        "--public",
    ];
    let (mut child, line) = spawn_serve(&args, Stdio::piped());
    child.kill().unwrap();
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        line.starts_with("serving 1 recording at http://0.0.0.0:"),
        "{line}"
    );
    assert!(
        err.contains("warning: listening on 0.0.0.0:0 (not loopback)"),
        "{err}"
    );
}

/// `kubm serve` as a process; killed when dropped.
struct Server {
    child: Child,
    addr: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `kubm serve ARGS`, once it said where it listens; that line.
fn spawn_serve(args: &[&str], stderr: Stdio) -> (Child, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_kubm"))
        .arg("serve")
        .args(args)
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .expect("runs kubm serve");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    (child, line)
}

fn start_server(args: &[&str]) -> Server {
    let args: Vec<&str> = args
        .iter()
        .copied()
        .chain(["--listen", "127.0.0.1:0"])
        .collect();
    let (child, line) = spawn_serve(&args, Stdio::inherit());
    let addr = line
        .trim()
        .rsplit("http://")
        .next()
        .and_then(|a| a.strip_suffix('/'))
        .unwrap_or_else(|| panic!("kubm serve said `{line}`"))
        .to_string();
    Server { child, addr }
}

/// One raw HTTP/1.1 request; (status, headers, body).
fn http(addr: &str, request_line: &str, headers: &[&str]) -> (u16, String, Vec<u8>) {
    let mut c = TcpStream::connect(addr).unwrap();
    let mut req = format!("{request_line}\r\nHost: {addr}\r\nConnection: close\r\n");
    for h in headers {
        req.push_str(h);
        req.push_str("\r\n");
    }
    req.push_str("\r\n");
    c.write_all(req.as_bytes()).unwrap();
    let mut raw = Vec::new();
    c.read_to_end(&mut raw).unwrap();
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("a header block");
    let head = String::from_utf8_lossy(&raw[..split]).into_owned();
    let status = head.split(' ').nth(1).and_then(|s| s.parse().ok()).unwrap();
    (status, head, raw[split + 4..].to_vec())
}

/// The server on loopback: the index, gzip when accepted, HEAD, and the
/// traversal attempts a raw socket can make.
#[test]
fn serve_over_http_on_loopback() {
    let t = tree();
    let srv = start_server(&[s(&t.root), "--bundle", s(&t.bundle)]);
    let (status, head, body) = http(&srv.addr, "GET /api/session HTTP/1.1", &[]);
    assert_eq!(status, 200, "{head}");
    assert!(head.contains("application/json"), "{head}");
    let index: kubm::app::web::WebIndex = serde_json::from_slice(&body).unwrap();
    assert_eq!(index.recordings.len(), 4);
    let (status, head, body) = http(
        &srv.addr,
        "GET /api/recording/1 HTTP/1.1",
        &["Accept-Encoding: deflate, gzip;q=0.9"],
    );
    assert_eq!(status, 200);
    assert!(
        head.to_ascii_lowercase().contains("content-encoding: gzip"),
        "{head}"
    );
    let plain = gunzip(&body);
    read_recording_bytes(&plain, Path::new("inside.mcap"), &ReadConfig::default()).unwrap();
    let (status, _, body) = http(&srv.addr, "HEAD /index.html HTTP/1.1", &[]);
    assert_eq!((status, body.len()), (200, 0));
    for target in [
        "/../../etc/passwd",
        "/..%2f..%2fetc%2fpasswd",
        "/recs/escape.mcap",
        "/api/recording/9",
    ] {
        let (status, _, body) = http(&srv.addr, &format!("GET {target} HTTP/1.1"), &[]);
        assert_eq!(status, 404, "{target}");
        assert!(!String::from_utf8_lossy(&body).contains(SECRET), "{target}");
    }
    let (status, _, _) = http(
        &srv.addr,
        "POST /api/session HTTP/1.1",
        &["Content-Length: 0"],
    );
    assert_eq!(status, 405);
}

/// Pixels of `rgb` (within a few levels) in `rect` ([left, top, right,
/// bottom], CSS pixels = screenshot pixels here) of a PNG.
fn count_colour(png: &Path, rect: [f32; 4], rgb: [u8; 3]) -> usize {
    let img = image::open(png).unwrap().to_rgba8();
    let (w, h) = img.dimensions();
    let x0 = rect[0].max(0.0) as u32;
    let y0 = rect[1].max(0.0) as u32;
    let x1 = (rect[2].max(0.0) as u32).min(w);
    let y1 = (rect[3].max(0.0) as u32).min(h);
    let mut n = 0;
    for y in y0..y1 {
        for x in x0..x1 {
            let p = img.get_pixel(x, y);
            if (0..3).all(|c| p[c].abs_diff(rgb[c]) <= 6) {
                n += 1;
            }
        }
    }
    n
}

fn rect(v: &serde_json::Value) -> [f32; 4] {
    let a = v
        .as_array()
        .unwrap_or_else(|| panic!("not a rectangle: {v}"));
    [0, 1, 2, 3].map(|i| a[i].as_f64().unwrap() as f32)
}

/// The real page in headless Chromium (Debian's, driven by playwright-core)
/// against `kubm serve` on loopback: the sample episode renders with its
/// tracked and predicted points (pixels of the screenshot), dragging the
/// threshold slider changes the trigger count the page shows, an unreadable
/// recording is a visible error, and the arrow keys scrub frames.
#[test]
fn browser_shows_the_viewer() {
    let bundle = real_bundle();
    let tmp = tempfile::tempdir().unwrap();
    let model = tiny_model(tmp.path());
    let bad = tmp.path().join("broken.mcap");
    std::fs::write(&bad, b"not an mcap file at all").unwrap();
    let sample = sample_recording();
    let srv = start_server(&[
        s(&sample),
        s(&bad),
        "--model",
        s(&model),
        "--bundle",
        s(&bundle),
    ]);
    let out_dir = tmp.path().join("shots");
    std::fs::create_dir_all(&out_dir).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/web/browser.mjs");
    let out = Command::new("node")
        .arg(&script)
        .arg(format!("http://{}/", srv.addr))
        .arg(&out_dir)
        .args(["--scrub", "20"])
        .output()
        .expect("node (and tests/web/node_modules: ./check.sh runs npm ci there)");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value =
        serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    assert_eq!(r["errors"], serde_json::json!([]), "{r:#}");

    let n_episodes = read_recording(&sample, &ReadConfig::default())
        .unwrap()
        .episodes
        .len();
    let loaded = &r["loaded"];
    assert_eq!(
        loaded["episodes"].as_u64(),
        Some(n_episodes as u64),
        "{loaded}"
    );
    let err = loaded["load_error"].as_str().unwrap_or_default();
    assert!(err.contains("broken.mcap"), "{loaded}");

    // The frame with its points, in the pixels.
    let frame = rect(&loaded["frame_rect"]);
    let shot = out_dir.join("loaded.png");
    let tracked = count_colour(&shot, frame, kubm::palette::TRACKED);
    let predicted = count_colour(&shot, frame, kubm::palette::PREDICTED);
    assert!(
        tracked > 30 && predicted > 30,
        "tracked {tracked}, predicted {predicted} pixels"
    );
    // The error is on the page, in the residual colour, above the frame.
    let status_bar = [0.0, 0.0, 1280.0, frame[1]];
    let red = count_colour(&shot, status_bar, kubm::palette::RESIDUAL);
    assert!(
        red > 40,
        "{red} pixels of the error's colour in the status bar"
    );

    // Dragging the threshold to its low end fires more triggers.
    let after = &r["after_drag"];
    let (t0, t1) = (
        loaded["threshold_px"].as_f64().unwrap(),
        after["threshold_px"].as_f64().unwrap(),
    );
    assert!(t1 < t0 * 0.2, "threshold {t0} -> {t1}");
    let (n0, n1) = (
        loaded["triggers_in_episode"].as_u64().unwrap(),
        after["triggers_in_episode"].as_u64().unwrap(),
    );
    assert!(
        n1 > n0,
        "triggers {n0} -> {n1} after lowering the threshold {t0} -> {t1}"
    );

    // Scrubbing moved the frame.
    let (f0, f1) = (
        r["before_scrub"]["frame"].as_u64().unwrap(),
        r["after_scrub"]["frame"].as_u64().unwrap(),
    );
    assert_eq!(f1, f0 + 20, "{r:#}");
    // M and T opened the model-health panel and the tuning window.
    assert_eq!(r["panels"]["show_health"], serde_json::json!(true), "{r:#}");
    assert_eq!(r["panels"]["show_tuning"], serde_json::json!(true), "{r:#}");
    println!(
        "first episode frame at {} ms; app frame time {:.2} ms mean, {:.2} ms max over {} frames",
        loaded["first_episode_frame_ms"],
        r["after_scrub"]["mean_frame_ms"]
            .as_f64()
            .unwrap_or(f64::NAN),
        r["after_scrub"]["max_frame_ms"]
            .as_f64()
            .unwrap_or(f64::NAN),
        r["after_scrub"]["frames"]
    );
}
