//! Video files through ffmpeg: the size of a file (ffprobe), an episode's
//! frames decoded from its span of a shared file, and frames encoded into
//! one file (AV1 by SVT-AV1 as LeRobot does, or H.264).

use std::io::{Read, Write};
use std::path::Path;
use std::process::{Command, Stdio};

use super::LeRobotError;

fn spawn_err(program: &'static str) -> impl FnOnce(std::io::Error) -> LeRobotError {
    move |cause| LeRobotError::NoFfmpeg { program, cause }
}

fn failed(
    path: &Path,
    program: &'static str,
    status: std::process::ExitStatus,
    stderr: &[u8],
) -> LeRobotError {
    let text = String::from_utf8_lossy(stderr);
    let last: Vec<&str> = text.lines().rev().take(3).collect();
    LeRobotError::Ffmpeg {
        path: path.to_path_buf(),
        program,
        status: status.to_string(),
        stderr: last.into_iter().rev().collect::<Vec<_>>().join(" / "),
    }
}

/// Width and height of a video file's first video stream.
pub(super) fn probe_size(path: &Path) -> Result<(u32, u32), LeRobotError> {
    if !path.is_file() {
        return Err(LeRobotError::invalid(
            path,
            "video file",
            "a file the episodes metadata points to",
        ));
    }
    let out = Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v:0", "-show_entries"])
        .args(["stream=width,height", "-of", "csv=p=0:s=x"])
        .arg(path)
        .output()
        .map_err(spawn_err("ffprobe"))?;
    if !out.status.success() {
        return Err(failed(path, "ffprobe", out.status, &out.stderr));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    text.trim()
        .split_once('x')
        .and_then(|(w, h)| Some((w.trim().parse().ok()?, h.trim().parse().ok()?)))
        .filter(|&(w, h): &(u32, u32)| w > 0 && h > 0)
        .ok_or_else(|| {
            LeRobotError::invalid(
                path,
                "video stream",
                format!("a video stream with a size, ffprobe said `{}`", text.trim()),
            )
        })
}

/// Reads a child's stderr on a thread, so that a chatty ffmpeg cannot fill
/// the pipe while its output is read.
fn drain(child: &mut std::process::Child) -> std::thread::JoinHandle<Vec<u8>> {
    let stderr = child.stderr.take();
    std::thread::spawn(move || {
        let mut buf = Vec::new();
        if let Some(mut e) = stderr {
            let _ = e.read_to_end(&mut buf);
        }
        buf
    })
}

/// Decodes up to `frames` RGB8 frames of `width_px` x `height_px` starting
/// at `from_secs` of a video at `fps`; returns the frames it got (fewer when
/// the file ends first).
pub(super) fn decode_rgb(
    path: &Path,
    from_secs: f64,
    fps: f64,
    frames: usize,
    (width_px, height_px): (u32, u32),
) -> Result<Vec<Vec<u8>>, LeRobotError> {
    // Seeking before `-i` decodes from the key frame before the seek point
    // and drops the frames before it: frame-accurate. Half a frame early
    // absorbs rounding in the stored timestamps.
    let mut child = Command::new("ffmpeg")
        .args(["-nostdin", "-v", "error", "-ss"])
        .arg(format!("{:.6}", (from_secs - 0.5 / fps).max(0.0)))
        .arg("-i")
        .arg(path)
        .args(["-map", "0:v:0", "-frames:v"])
        .arg(frames.to_string())
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(spawn_err("ffmpeg"))?;
    let frame_bytes = width_px as usize * height_px as usize * 3;
    let mut raw = Vec::with_capacity(frames * frame_bytes);
    let errors = drain(&mut child);
    let read = child
        .stdout
        .take()
        .map(|mut s| s.read_to_end(&mut raw))
        .transpose();
    let status = child.wait().map_err(LeRobotError::io(path))?;
    let stderr = errors.join().unwrap_or_default();
    read.map_err(LeRobotError::io(path))?;
    if !status.success() {
        return Err(failed(path, "ffmpeg", status, &stderr));
    }
    Ok(raw
        .chunks_exact(frame_bytes.max(1))
        .map(<[u8]>::to_vec)
        .collect())
}

/// SVT-AV1 refuses frames narrower or shorter than this.
pub(super) const AV1_MIN_SIDE_PX: u32 = 64;

/// Which encoder writes the dataset's videos.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VideoCodec {
    /// AV1 by SVT-AV1 (LeRobot's default), `yuv420p`, two frames per key frame.
    #[default]
    Av1,
    /// H.264 by x264, `yuv420p`, two frames per key frame.
    H264,
}

impl VideoCodec {
    /// The name `info.json` records (`video.codec`).
    pub fn name(self) -> &'static str {
        match self {
            VideoCodec::Av1 => "av1",
            VideoCodec::H264 => "h264",
        }
    }
}

/// Encodes RGB8 frames (`next` gives each, `None` at the end) of an even
/// size into `path` at `fps`.
pub(super) fn encode_rgb(
    path: &Path,
    codec: VideoCodec,
    fps: f64,
    (width_px, height_px): (u32, u32),
    mut next: impl FnMut() -> Result<Option<Vec<u8>>, LeRobotError>,
) -> Result<usize, LeRobotError> {
    let mut cmd = Command::new("ffmpeg");
    cmd.args([
        "-nostdin", "-y", "-v", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
    ])
    .arg("-s")
    .arg(format!("{width_px}x{height_px}"))
    .arg("-r")
    .arg(format!("{fps}"))
    .args(["-i", "-"]);
    match codec {
        VideoCodec::Av1 => cmd.args(["-c:v", "libsvtav1", "-crf", "30", "-preset", "10"]),
        VideoCodec::H264 => cmd.args(["-c:v", "libx264", "-crf", "18", "-preset", "veryfast"]),
    };
    cmd.args(["-g", "2", "-pix_fmt", "yuv420p", "-f", "mp4"])
        .arg(path)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    let mut child = cmd.spawn().map_err(spawn_err("ffmpeg"))?;
    let errors = drain(&mut child);
    let fed: Result<usize, LeRobotError> = (|| {
        let stdin = child
            .stdin
            .as_mut()
            .ok_or_else(|| LeRobotError::invalid(path, "ffmpeg", "an input pipe"))?;
        let mut n = 0;
        while let Some(frame) = next()? {
            stdin.write_all(&frame).map_err(LeRobotError::io(path))?;
            n += 1;
        }
        Ok(n)
    })();
    drop(child.stdin.take());
    let status = child.wait().map_err(LeRobotError::io(path))?;
    let stderr = errors.join().unwrap_or_default();
    if !status.success() {
        return Err(failed(path, "ffmpeg", status, &stderr));
    }
    fed
}
