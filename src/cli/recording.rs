//! `kubm info` (what a recording holds: episodes, topics, joints, camera,
//! success), `kubm import-tracks` (point tracks from a tracker attached to
//! an episode) and `kubm merge` (several recordings or bags as one).

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use kubm::recording::{self, Recording};

use super::common::read_config;

#[derive(Args)]
pub struct InfoArgs {
    /// Recordings to summarise.
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
    /// Print one line per episode as well.
    #[arg(long)]
    episodes: bool,
}

#[derive(Args)]
pub struct ImportArgs {
    /// Recording to read.
    #[arg(long)]
    recording: PathBuf,
    /// Topic map (TOML) for bags recorded with other topic names.
    #[arg(long)]
    topic_map: Option<PathBuf>,
    /// Episode index to attach the tracks to.
    #[arg(long, default_value_t = 0)]
    episode: usize,
    /// .npz with `tracks` [T, N, 2] (or [1, T, N, 2]) and `visibility` [T, N], or a .npy of tracks.
    #[arg(long)]
    tracks: PathBuf,
    /// Separate .npy of visibility [T, N] (boolean or score; > 0.5 is visible).
    #[arg(long)]
    visibility: Option<PathBuf>,
    /// Output MCAP file (all episodes, in kubm's layout).
    #[arg(long)]
    out: PathBuf,
    /// Reorder the points into the flow grid's order by where they are in
    /// the first frame (rows of 16 along the longer extent), for trackers
    /// whose points come in no spatial order.
    #[arg(long)]
    grid_order: bool,
}

#[derive(Args)]
pub struct MergeArgs {
    /// Recordings or bags to merge, in order.
    #[arg(required = true, num_args = 1..)]
    files: Vec<PathBuf>,
    /// Topic map (TOML) for bags recorded with other topic names (and how to
    /// cut each into episodes).
    #[arg(long)]
    topic_map: Option<PathBuf>,
    /// Output MCAP file.
    #[arg(long)]
    out: PathBuf,
}

pub fn merge(a: MergeArgs, quiet: bool) -> Result<()> {
    let cfg = read_config(a.topic_map.as_deref())?;
    let mut episodes: Vec<recording::Episode> = Vec::new();
    let mut restamped = 0;
    for f in &a.files {
        let rec = recording::read_recording(f, &cfg)?;
        for mut ep in rec.episodes {
            // Episodes must follow each other in time: one that starts before
            // the last one ended is moved to start a second after it.
            if let (Some(prev_end), Some(&first)) = (
                episodes.last().and_then(|e| e.stamps_ns.last().copied()),
                ep.stamps_ns.first(),
            ) && first <= prev_end
            {
                let shift = prev_end + 1_000_000_000 - first;
                for t in &mut ep.stamps_ns {
                    *t += shift;
                }
                restamped += 1;
            }
            episodes.push(ep);
        }
    }
    let info = BTreeMap::from([
        ("generator".to_string(), super::common::command_line()),
        (
            "merged_from".to_string(),
            a.files
                .iter()
                .map(|f| f.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
        ),
    ]);
    recording::write_recording(&a.out, &episodes, &recording::TopicMap::default(), &info)
        .with_context(|| format!("writing {}", a.out.display()))?;
    if !quiet {
        outln!(
            "merged {} episodes from {} files into {} ({restamped} moved in time to follow the one before)",
            episodes.len(),
            a.files.len(),
            a.out.display()
        )?;
    }
    Ok(())
}

pub fn info(a: InfoArgs) -> Result<()> {
    let cfg = read_config(a.topic_map.as_deref())?;
    for f in &a.files {
        let rec = recording::read_recording(f, &cfg)?;
        print_info(&rec, a.episodes)?;
    }
    Ok(())
}

fn print_info(rec: &Recording, per_episode: bool) -> std::io::Result<()> {
    let size = std::fs::metadata(&rec.path).map(|m| m.len()).unwrap_or(0);
    outln!(
        "{} ({:.2} MB, {})",
        rec.path.display(),
        size as f64 / 1e6,
        if rec.native {
            "kubm recording"
        } else {
            "ROS 2 bag"
        }
    )?;
    if let Some(g) = rec.info.get("generator") {
        outln!("  made by: {g}")?;
    }
    let eps = &rec.episodes;
    let steps: usize = eps.iter().map(|e| e.len()).sum();
    let duration: f64 = eps.iter().map(|e| e.duration_secs()).sum();
    outln!(
        "  episodes: {}   steps: {}   duration: {:.1} s",
        eps.len(),
        steps,
        duration
    )?;
    let mut by_task: BTreeMap<&str, (usize, usize, usize, usize)> = BTreeMap::new();
    for e in eps {
        let entry = by_task.entry(&e.meta.task).or_default();
        entry.0 += 1;
        entry.1 += usize::from(e.meta.success);
        match e.meta.split {
            recording::Split::Train => entry.2 += 1,
            recording::Split::Test => entry.3 += 1,
        }
    }
    for (task, (n, ok, train, test)) in &by_task {
        outln!(
            "  task {task}: {n} episodes ({train} train, {test} test), success {ok}/{n} ({:.1}%)",
            100.0 * *ok as f64 / (*n).max(1) as f64
        )?;
    }
    if let Some(e) = eps.first() {
        outln!(
            "  robot: {}   dt: {:.3} s   joints ({}):",
            e.meta.robot,
            e.meta.dt_secs,
            e.d_q()
        )?;
        for j in &e.meta.joints {
            let lim = match (j.lower, j.upper) {
                (Some(lo), Some(hi)) => format!("[{lo:.3}, {hi:.3}]"),
                _ => "no limits".into(),
            };
            outln!("    {:<12} {lim}", j.name)?;
        }
        if let Some(c) = &e.meta.camera {
            outln!(
                "  camera: {}x{} px, fx {:.1} fy {:.1} cx {:.1} cy {:.1}",
                c.width_px,
                c.height_px,
                c.fx_px,
                c.fy_px,
                c.cx_px,
                c.cy_px
            )?;
        }
    }
    outln!("  topics:")?;
    for t in &rec.topics {
        outln!(
            "    {:<32} {:<36} {:>7} msgs",
            t.topic,
            t.schema,
            t.messages
        )?;
    }
    if per_episode {
        outln!(
            "  {:>4} {:<9} {:<5} {:>5} {:>7} {:>7} {:>6} {:>6}  events",
            "idx",
            "task",
            "split",
            "steps",
            "secs",
            "success",
            "frames",
            "points"
        )?;
        for (i, e) in eps.iter().enumerate() {
            let events: Vec<String> = e
                .meta
                .events
                .iter()
                .map(|ev| format!("{}@{}", ev.kind.name(), ev.step))
                .collect();
            outln!(
                "  {:>4} {:<9} {:<5} {:>5} {:>7.2} {:>7} {:>6} {:>6}  {}",
                i,
                e.meta.task,
                e.meta.split,
                e.len(),
                e.duration_secs(),
                e.meta.success,
                e.frames.len(),
                e.tracks.as_ref().map_or(0, |t| t.n_points),
                events.join(" ")
            )?;
        }
    }
    Ok(())
}

pub fn import_tracks(a: ImportArgs, quiet: bool) -> Result<()> {
    let cfg = read_config(a.topic_map.as_deref())?;
    let mut rec = recording::read_recording(&a.recording, &cfg)?;
    let n = rec.episodes.len();
    let Some(ep) = rec.episodes.get_mut(a.episode) else {
        bail!(
            "--episode {}: {} has {n} episodes (0 to {})",
            a.episode,
            a.recording.display(),
            n.saturating_sub(1)
        );
    };
    let mut tracks = recording::tracks::load_point_tracks(&a.tracks, a.visibility.as_deref())?;
    // The flow autoencoder reads point k as grid cell (k / 16, k % 16): say
    // so when the points come in another order.
    let out_of_order = if a.grid_order {
        tracks = tracks.grid_ordered();
        0
    } else if tracks.steps() > 0 {
        let first: Vec<[f64; 2]> = tracks
            .points_at(0)
            .iter()
            .map(|p| [f64::from(p[0]), f64::from(p[1])])
            .collect();
        kubm::features::flow::grid_order(&first)
            .iter()
            .enumerate()
            .filter(|(k, i)| k != *i)
            .count()
    } else {
        0
    };
    let (steps, points) = (tracks.steps(), tracks.n_points);
    recording::tracks::attach_tracks(ep, tracks, &a.tracks)?;
    let mut info = rec.info.clone();
    info.insert(
        "imported_tracks".into(),
        format!(
            "episode {} from {}{}",
            a.episode,
            a.tracks.display(),
            if a.grid_order { " (grid order)" } else { "" }
        ),
    );
    recording::write_recording(
        &a.out,
        &rec.episodes,
        &recording::TopicMap::default(),
        &info,
    )
    .with_context(|| format!("writing {}", a.out.display()))?;
    if !quiet {
        outln!(
            "attached {points} points x {steps} steps to episode {} and wrote {}",
            a.episode,
            a.out.display()
        )?;
        if out_of_order > 0 {
            outln!(
                "  note: {out_of_order} of {points} points are not where the flow grid expects them \
                 (point k is cell (k / 16, k % 16), rows along the longer extent); pass --grid-order to reorder them"
            )?;
        }
    }
    Ok(())
}
