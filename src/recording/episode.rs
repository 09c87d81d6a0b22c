//! The episode data model: one demonstration or rollout, its metadata and its
//! per-step streams, and the checks every episode passes before it is used.

use serde::{Deserialize, Serialize};

/// One robot joint: its name and position limits (radians or metres).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointSpec {
    pub name: String,
    /// Lower position limit; `None` where the source did not say.
    pub lower: Option<f64>,
    pub upper: Option<f64>,
}

/// A pinhole camera without distortion: image size and intrinsics in pixels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraSpec {
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
}

/// Train or test.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    #[default]
    Train,
    Test,
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Split::Train => "train",
            Split::Test => "test",
        })
    }
}

/// What happened to an episode at a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EventKind {
    /// The object was moved by hand (world frame, metres and radians).
    ObjectMoved {
        dx_m: f64,
        dy_m: f64,
        /// Zero on the planar tasks; older recordings have no such field.
        #[serde(default)]
        dz_m: f64,
        dtheta_rad: f64,
    },
    /// The goal changed; `goal` is the new goal vector.
    GoalMoved { goal: Vec<f64> },
    /// From this step on the camera is black and the tracker reports nothing.
    Blackout { until_step: Option<usize> },
}

impl EventKind {
    pub fn name(&self) -> &'static str {
        match self {
            EventKind::ObjectMoved { .. } => "object_moved",
            EventKind::GoalMoved { .. } => "goal_moved",
            EventKind::Blackout { .. } => "blackout",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEvent {
    pub step: usize,
    #[serde(flatten)]
    pub kind: EventKind,
}

/// Everything about an episode that is not a per-step stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub task: String,
    pub robot: String,
    pub joints: Vec<JointSpec>,
    /// Control period in seconds.
    pub dt_secs: f64,
    pub camera: Option<CameraSpec>,
    /// Task goal (e.g. goal position in metres, or goal angle in radians).
    pub goal: Option<Vec<f64>>,
    pub split: Split,
    pub seed: u64,
    pub success: bool,
    pub events: Vec<EpisodeEvent>,
}

/// How a frame's bytes are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    Png,
    Jpeg,
}

impl ImageFormat {
    pub fn as_str(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Jpeg => "jpeg",
        }
    }

    /// Parses a `sensor_msgs/CompressedImage` format string (`png`, `jpeg`,
    /// `bgr8; jpeg compressed bgr8`, ...).
    pub fn from_ros(format: &str) -> Option<Self> {
        let f = format.to_ascii_lowercase();
        if f.contains("png") {
            Some(ImageFormat::Png)
        } else if f.contains("jpeg") || f.contains("jpg") {
            Some(ImageFormat::Jpeg)
        } else {
            None
        }
    }
}

/// One encoded camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub format: ImageFormat,
    pub data: Vec<u8>,
}

impl Frame {
    /// Encodes RGB8 pixels as a PNG frame (fast compression: frames are many).
    pub fn png_from_rgb(
        rgb: &[u8],
        width_px: u32,
        height_px: u32,
    ) -> Result<Frame, image::ImageError> {
        use image::ImageEncoder;
        let mut data = Vec::with_capacity(rgb.len() / 4);
        image::codecs::png::PngEncoder::new_with_quality(
            &mut data,
            image::codecs::png::CompressionType::Fast,
            image::codecs::png::FilterType::Adaptive,
        )
        .write_image(rgb, width_px, height_px, image::ExtendedColorType::Rgb8)?;
        Ok(Frame {
            format: ImageFormat::Png,
            data,
        })
    }

    /// Decodes the frame to RGB8.
    pub fn decode_rgb(&self) -> Result<image::RgbImage, image::ImageError> {
        let fmt = match self.format {
            ImageFormat::Png => image::ImageFormat::Png,
            ImageFormat::Jpeg => image::ImageFormat::Jpeg,
        };
        Ok(image::load_from_memory_with_format(&self.data, fmt)?.to_rgb8())
    }
}

/// Tracked object points for every step: `points_px[t * n + k]` is point k at step t.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Tracks {
    pub n_points: usize,
    pub points_px: Vec<[f32; 2]>,
    pub visible: Vec<bool>,
}

impl Tracks {
    pub fn steps(&self) -> usize {
        self.points_px.len().checked_div(self.n_points).unwrap_or(0)
    }
    pub fn points_at(&self, t: usize) -> &[[f32; 2]] {
        &self.points_px[t * self.n_points..(t + 1) * self.n_points]
    }
    pub fn visible_at(&self, t: usize) -> &[bool] {
        &self.visible[t * self.n_points..(t + 1) * self.n_points]
    }

    /// The same tracks with the points listed in the flow grid's order
    /// ([`crate::features::flow::grid_order`]) by where they are in the first
    /// step; every step is permuted alike.
    pub fn grid_ordered(&self) -> Tracks {
        if self.steps() == 0 {
            return self.clone();
        }
        let first: Vec<[f64; 2]> = self
            .points_at(0)
            .iter()
            .map(|p| [f64::from(p[0]), f64::from(p[1])])
            .collect();
        let order = crate::features::flow::grid_order(&first);
        let mut out = Tracks {
            n_points: self.n_points,
            points_px: Vec::with_capacity(self.points_px.len()),
            visible: Vec::with_capacity(self.visible.len()),
        };
        for t in 0..self.steps() {
            let (p, v) = (self.points_at(t), self.visible_at(t));
            out.points_px.extend(order.iter().map(|&k| p[k]));
            out.visible.extend(order.iter().map(|&k| v[k]));
        }
        out
    }
}

/// A vector per step, stored flat: `data[t * dim .. (t + 1) * dim]`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Series {
    pub dim: usize,
    pub data: Vec<f64>,
}

impl Series {
    pub fn new(dim: usize) -> Self {
        Self {
            dim,
            data: Vec::new(),
        }
    }
    pub fn push(&mut self, row: &[f64]) {
        debug_assert_eq!(row.len(), self.dim);
        self.data.extend_from_slice(row);
    }
    pub fn len(&self) -> usize {
        self.data.len().checked_div(self.dim).unwrap_or(0)
    }
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
    pub fn row(&self, t: usize) -> &[f64] {
        &self.data[t * self.dim..(t + 1) * self.dim]
    }
}

/// One episode: metadata and aligned per-step streams (one entry per control step).
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub meta: EpisodeMeta,
    /// Time of each step, nanoseconds since the Unix epoch; strictly increasing.
    pub stamps_ns: Vec<u64>,
    /// Measured joint positions `q_t`, ordered as `meta.joints`.
    pub q: Series,
    /// Commanded joint targets `a_t`, same order and dimension as `q`.
    pub a: Series,
    /// Camera frames; empty when the recording has none.
    pub frames: Vec<Frame>,
    pub tracks: Option<Tracks>,
    /// External per-step feature vectors, if the recording carries them.
    pub features: Option<Series>,
}

/// An episode that breaks a rule of the data model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("field `{field}`: expected {expected}")]
pub struct InvalidEpisode {
    pub field: String,
    pub expected: String,
}

fn invalid(field: impl Into<String>, expected: impl Into<String>) -> InvalidEpisode {
    InvalidEpisode {
        field: field.into(),
        expected: expected.into(),
    }
}

fn check_finite(field: &str, data: &[f64], dim: usize) -> Result<(), InvalidEpisode> {
    match data.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(invalid(
            format!("{field}[step {}][{}]", i / dim.max(1), i % dim.max(1)),
            format!("a finite number, found {}", data[i]),
        )),
    }
}

/// How far (in image sizes) tracked points may lie outside the image.
pub const TRACK_MARGIN: f32 = 10.0;

impl Episode {
    pub fn len(&self) -> usize {
        self.stamps_ns.len()
    }
    pub fn is_empty(&self) -> bool {
        self.stamps_ns.is_empty()
    }
    pub fn d_q(&self) -> usize {
        self.meta.joints.len()
    }
    pub fn duration_secs(&self) -> f64 {
        match (self.stamps_ns.first(), self.stamps_ns.last()) {
            (Some(a), Some(b)) => (b - a) as f64 * 1e-9,
            _ => 0.0,
        }
    }

    /// The episode from step `start` on: every stream without its first `start`
    /// steps, events re-indexed to the new first step (those before it dropped).
    /// A recovery demonstration is the part of a perturbed episode from the
    /// perturbation on: the expert's answer to the new scene, without the jump
    /// that no model can predict. `None` when `start` leaves no step.
    pub fn from_step(mut self, start: usize) -> Option<Episode> {
        if start >= self.len() {
            return None;
        }
        let drop_rows = |s: &mut Series| {
            let n = (start * s.dim).min(s.data.len());
            s.data.drain(..n);
        };
        self.meta.events.retain(|e| e.step >= start);
        for e in &mut self.meta.events {
            e.step -= start;
        }
        self.stamps_ns.drain(..start);
        drop_rows(&mut self.q);
        drop_rows(&mut self.a);
        if let Some(f) = &mut self.features {
            drop_rows(f);
        }
        self.frames.drain(..start.min(self.frames.len()));
        if let Some(t) = &mut self.tracks {
            t.points_px
                .drain(..(start * t.n_points).min(t.points_px.len()));
            t.visible.drain(..(start * t.n_points).min(t.visible.len()));
        }
        Some(self)
    }

    /// Checks lengths, dimensions, finiteness and time order.
    pub fn validate(&self) -> Result<(), InvalidEpisode> {
        let t = self.len();
        let d = self.d_q();
        if t == 0 {
            return Err(invalid("stamps", "at least one step"));
        }
        if d == 0 {
            return Err(invalid("meta.joints", "at least one joint"));
        }
        // Times first: a period derived from repeated times is a symptom.
        if self.stamps_ns[0] == 0 {
            return Err(invalid("stamps[0]", "a non-zero time"));
        }
        if let Some(i) = self.stamps_ns.windows(2).position(|w| w[1] <= w[0]) {
            let (before, at) = (self.stamps_ns[i], self.stamps_ns[i + 1]);
            let what = if at == before {
                format!("strictly increasing times, found {at} ns twice (duplicate messages?)")
            } else {
                format!("strictly increasing times, found {at} ns after {before} ns")
            };
            return Err(invalid(format!("stamps[{}]", i + 1), what));
        }
        if !(self.meta.dt_secs.is_finite() && self.meta.dt_secs > 0.0) {
            return Err(invalid(
                "meta.dt_secs",
                format!("a positive period, found {}", self.meta.dt_secs),
            ));
        }
        for (name, s) in [("q", &self.q), ("a", &self.a)] {
            if s.dim != d {
                return Err(invalid(
                    name,
                    format!("{d} values per step (one per joint), found {}", s.dim),
                ));
            }
            if s.data.len() != t * d {
                return Err(invalid(
                    name,
                    format!("{t} steps of {d} values, found {} values", s.data.len()),
                ));
            }
            check_finite(name, &s.data, d)?;
        }
        for (i, j) in self.meta.joints.iter().enumerate() {
            if let (Some(lo), Some(hi)) = (j.lower, j.upper)
                && !(lo.is_finite() && hi.is_finite() && lo <= hi)
            {
                return Err(invalid(
                    format!("meta.joints[{i}] ({})", j.name),
                    "finite limits with lower <= upper",
                ));
            }
        }
        if !self.frames.is_empty() && self.frames.len() != t {
            return Err(invalid(
                "frames",
                format!("{t} frames (one per step), found {}", self.frames.len()),
            ));
        }
        if !self.frames.is_empty() && self.meta.camera.is_none() {
            return Err(invalid(
                "meta.camera",
                "camera intrinsics for an episode with frames",
            ));
        }
        if let Some(tr) = &self.tracks {
            if tr.n_points == 0 {
                return Err(invalid("tracks", "at least one point"));
            }
            if tr.points_px.len() != t * tr.n_points || tr.visible.len() != t * tr.n_points {
                return Err(invalid(
                    "tracks",
                    format!(
                        "{t} steps of {} points, found {} points and {} visibility flags",
                        tr.n_points,
                        tr.points_px.len(),
                        tr.visible.len()
                    ),
                ));
            }
            if let Some(i) = tr
                .points_px
                .iter()
                .position(|p| !(p[0].is_finite() && p[1].is_finite()))
            {
                return Err(invalid(
                    format!(
                        "tracks[step {}][point {}]",
                        i / tr.n_points,
                        i % tr.n_points
                    ),
                    "finite pixel coordinates",
                ));
            }
            // Points may leave the image, but not by more than ten image
            // sizes: beyond that they are a tracker's garbage, not a place.
            if let Some(c) = &self.meta.camera {
                let (w, h) = (c.width_px as f32, c.height_px as f32);
                let inside = |p: &[f32; 2]| {
                    (-TRACK_MARGIN * w..=(1.0 + TRACK_MARGIN) * w).contains(&p[0])
                        && (-TRACK_MARGIN * h..=(1.0 + TRACK_MARGIN) * h).contains(&p[1])
                };
                if let Some(i) = tr.points_px.iter().position(|p| !inside(p)) {
                    let p = tr.points_px[i];
                    return Err(invalid(
                        format!(
                            "tracks[step {}][point {}]",
                            i / tr.n_points,
                            i % tr.n_points
                        ),
                        format!(
                            "a point within {TRACK_MARGIN} image sizes of the {}x{} image, found ({}, {})",
                            c.width_px, c.height_px, p[0], p[1]
                        ),
                    ));
                }
            }
        }
        if let Some(f) = &self.features {
            if f.dim == 0 || f.data.len() != t * f.dim {
                return Err(invalid(
                    "features",
                    format!("{t} steps of {} values, found {}", f.dim, f.data.len()),
                ));
            }
            check_finite("features", &f.data, f.dim)?;
        }
        for (i, e) in self.meta.events.iter().enumerate() {
            if e.step >= t {
                return Err(invalid(
                    format!("meta.events[{i}].step"),
                    format!("a step below {t}, found {}", e.step),
                ));
            }
        }
        if let Some(g) = &self.meta.goal
            && g.iter().any(|x| !x.is_finite())
        {
            return Err(invalid("meta.goal", "finite values"));
        }
        Ok(())
    }
}
