//! The ROS 2 message types kubm writes and reads, with their complete `ros2msg`
//! schema text, so Foxglove, Rerun and ROS 2 tools open our files unchanged.
//!
//! Standard types (`sensor_msgs`, `foxglove_msgs`) follow their upstream
//! definitions field for field; `kubm_msgs` holds the two small types the
//! standard set lacks: tracked points with visibility, and episode events.

use super::cdr::{CdrError, CdrReader, CdrWriter};

const SEP: &str =
    "================================================================================\n";

const TIME_MSG: &str = "int32 sec\nuint32 nanosec\n";
const HEADER_MSG: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";

fn with_deps(main: &str, deps: &[(&str, &str)]) -> String {
    let mut s = main.to_string();
    for (name, text) in deps {
        s.push_str(SEP);
        s.push_str("MSG: ");
        s.push_str(name);
        s.push('\n');
        s.push_str(text);
    }
    s
}

fn header_deps() -> [(&'static str, &'static str); 2] {
    [
        ("std_msgs/Header", HEADER_MSG),
        ("builtin_interfaces/Time", TIME_MSG),
    ]
}

/// A ROS 2 message type we know: its name and how to build its schema text.
pub trait RosMessage: Sized {
    const NAME: &'static str;
    fn schema_text() -> String;
    fn encode(&self) -> Vec<u8>;
    fn decode(data: &[u8]) -> Result<Self, CdrError>;
}

/// `std_msgs/Header`, with the stamp held as nanoseconds since the Unix epoch.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Header {
    pub stamp_ns: u64,
    pub frame_id: String,
}

impl Header {
    pub fn new(stamp_ns: u64, frame_id: &str) -> Self {
        Self {
            stamp_ns,
            frame_id: frame_id.to_string(),
        }
    }

    fn write(&self, w: &mut CdrWriter) {
        write_time(w, self.stamp_ns);
        w.string(&self.frame_id);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let stamp_ns = read_time(r.field("header.stamp"))?;
        let frame_id = r.field("header.frame_id").string()?;
        Ok(Self { stamp_ns, frame_id })
    }
}

fn write_time(w: &mut CdrWriter, ns: u64) {
    let sec = i32::try_from(ns / 1_000_000_000).unwrap_or(i32::MAX);
    w.i32(sec);
    w.u32((ns % 1_000_000_000) as u32);
}

fn read_time(r: &mut CdrReader<'_>) -> Result<u64, CdrError> {
    let sec = r.i32()?;
    let nanosec = r.u32()?;
    if sec < 0 || nanosec >= 1_000_000_000 {
        return Err(CdrError {
            field: "stamp".into(),
            expected: format!("a non-negative time, found sec {sec} nanosec {nanosec}"),
        });
    }
    Ok(sec as u64 * 1_000_000_000 + u64::from(nanosec))
}

/// `sensor_msgs/msg/JointState`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

impl RosMessage for JointState {
    const NAME: &'static str = "sensor_msgs/msg/JointState";
    fn schema_text() -> String {
        with_deps(
            "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
            &header_deps(),
        )
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::with_capacity(64 + self.name.len() * 40);
        self.header.write(&mut w);
        w.string_seq(&self.name);
        w.f64_seq(&self.position);
        w.f64_seq(&self.velocity);
        w.f64_seq(&self.effort);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            name: r.field("name").string_seq()?,
            position: r.field("position").f64_seq()?,
            velocity: r.field("velocity").f64_seq()?,
            effort: r.field("effort").f64_seq()?,
        })
    }
}

/// `sensor_msgs/msg/CompressedImage`: `format` is `png` or `jpeg`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    pub data: Vec<u8>,
}

impl RosMessage for CompressedImage {
    const NAME: &'static str = "sensor_msgs/msg/CompressedImage";
    fn schema_text() -> String {
        with_deps(
            "std_msgs/Header header\nstring format\nuint8[] data\n",
            &header_deps(),
        )
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::with_capacity(64 + self.data.len());
        self.header.write(&mut w);
        w.string(&self.format);
        w.bytes(&self.data);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            format: r.field("format").string()?,
            data: r.field("data").bytes()?,
        })
    }
}

/// `sensor_msgs/msg/CameraInfo` for an undistorted pinhole camera.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    /// x_offset, y_offset, height, width.
    pub roi: [u32; 4],
    pub do_rectify: bool,
}

const CAMERA_INFO_MSG: &str = "std_msgs/Header header
uint32 height
uint32 width
string distortion_model
float64[] d
float64[9] k
float64[9] r
float64[12] p
uint32 binning_x
uint32 binning_y
sensor_msgs/RegionOfInterest roi
";
const ROI_MSG: &str =
    "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n";

impl RosMessage for CameraInfo {
    const NAME: &'static str = "sensor_msgs/msg/CameraInfo";
    fn schema_text() -> String {
        let [h, t] = header_deps();
        with_deps(
            CAMERA_INFO_MSG,
            &[h, t, ("sensor_msgs/RegionOfInterest", ROI_MSG)],
        )
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::with_capacity(400);
        self.header.write(&mut w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.distortion_model);
        w.f64_seq(&self.d);
        self.k.iter().for_each(|&x| w.f64(x));
        self.r.iter().for_each(|&x| w.f64(x));
        self.p.iter().for_each(|&x| w.f64(x));
        w.u32(self.binning_x);
        w.u32(self.binning_y);
        self.roi.iter().for_each(|&x| w.u32(x));
        w.bool(self.do_rectify);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        let header = Header::read(&mut r)?;
        let height = r.field("height").u32()?;
        let width = r.field("width").u32()?;
        let distortion_model = r.field("distortion_model").string()?;
        let d = r.field("d").f64_seq()?;
        let mut k = [0.0; 9];
        for x in &mut k {
            *x = r.field("k").f64()?;
        }
        let mut rr = [0.0; 9];
        for x in &mut rr {
            *x = r.field("r").f64()?;
        }
        let mut p = [0.0; 12];
        for x in &mut p {
            *x = r.field("p").f64()?;
        }
        let binning_x = r.field("binning_x").u32()?;
        let binning_y = r.field("binning_y").u32()?;
        let mut roi = [0u32; 4];
        for x in &mut roi {
            *x = r.field("roi").u32()?;
        }
        let do_rectify = r.field("roi.do_rectify").bool()?;
        Ok(Self {
            header,
            height,
            width,
            distortion_model,
            d,
            k,
            r: rr,
            p,
            binning_x,
            binning_y,
            roi,
            do_rectify,
        })
    }
}

/// `kubm_msgs/msg/TrackedPoints`: N object points in pixels, with visibility.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TrackedPoints {
    pub header: Header,
    pub x_px: Vec<f32>,
    pub y_px: Vec<f32>,
    pub visible: Vec<bool>,
}

const TRACKED_POINTS_MSG: &str =
    "# Object points tracked in the camera image (e.g. segmentation + a point tracker).
# Pixel coordinates: origin at the top-left corner of the top-left pixel, x right, y down.
std_msgs/Header header
float32[] x_px
float32[] y_px
# False where the tracker reports the point hidden (occluded, or no tracks at all).
bool[] visible
";

impl RosMessage for TrackedPoints {
    const NAME: &'static str = "kubm_msgs/msg/TrackedPoints";
    fn schema_text() -> String {
        with_deps(TRACKED_POINTS_MSG, &header_deps())
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::with_capacity(64 + self.x_px.len() * 9);
        self.header.write(&mut w);
        w.f32_seq(&self.x_px);
        w.f32_seq(&self.y_px);
        w.bool_seq(&self.visible);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            x_px: r.field("x_px").f32_seq()?,
            y_px: r.field("y_px").f32_seq()?,
            visible: r.field("visible").bool_seq()?,
        })
    }
}

/// `kubm_msgs/msg/FeatureVector`: an external per-step feature (e.g. an embedding).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FeatureVector {
    pub header: Header,
    pub data: Vec<f64>,
}

const FEATURE_VECTOR_MSG: &str = "# A per-step visual feature computed outside kubm.
std_msgs/Header header
float64[] data
";

impl RosMessage for FeatureVector {
    const NAME: &'static str = "kubm_msgs/msg/FeatureVector";
    fn schema_text() -> String {
        with_deps(FEATURE_VECTOR_MSG, &header_deps())
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::with_capacity(64 + self.data.len() * 8);
        self.header.write(&mut w);
        w.f64_seq(&self.data);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            data: r.field("data").f64_seq()?,
        })
    }
}

/// `std_msgs/msg/Float64MultiArray`: a vector with a layout, as robots
/// publish goals and targets. Read for a bag's goal topic; the layout is kept
/// but only `data` is used.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Float64MultiArray {
    /// `(label, size, stride)` of each dimension.
    pub dim: Vec<(String, u32, u32)>,
    pub data_offset: u32,
    pub data: Vec<f64>,
}

const FLOAT64_MULTI_ARRAY_MSG: &str = "MultiArrayLayout layout
float64[] data
";
const MULTI_ARRAY_LAYOUT_MSG: &str = "MultiArrayDimension[] dim
uint32 data_offset
";
const MULTI_ARRAY_DIMENSION_MSG: &str = "string label
uint32 size
uint32 stride
";

impl RosMessage for Float64MultiArray {
    const NAME: &'static str = "std_msgs/msg/Float64MultiArray";
    fn schema_text() -> String {
        with_deps(
            FLOAT64_MULTI_ARRAY_MSG,
            &[
                ("std_msgs/MultiArrayLayout", MULTI_ARRAY_LAYOUT_MSG),
                ("std_msgs/MultiArrayDimension", MULTI_ARRAY_DIMENSION_MSG),
            ],
        )
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::with_capacity(32 + self.data.len() * 8);
        w.len(self.dim.len());
        for (label, size, stride) in &self.dim {
            w.string(label);
            w.u32(*size);
            w.u32(*stride);
        }
        w.u32(self.data_offset);
        w.f64_seq(&self.data);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        // A dimension is at least a length, a size and a stride.
        let n = r.field("layout.dim").len(12)?;
        let mut dim = Vec::with_capacity(n);
        for _ in 0..n {
            let label = r.field("layout.dim.label").string()?;
            let size = r.field("layout.dim.size").u32()?;
            let stride = r.field("layout.dim.stride").u32()?;
            dim.push((label, size, stride));
        }
        Ok(Self {
            dim,
            data_offset: r.field("layout.data_offset").u32()?,
            data: r.field("data").f64_seq()?,
        })
    }
}

/// `kubm_msgs/msg/EpisodeEvent`: a perturbation or blackout inside an episode.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct EpisodeEventMsg {
    pub header: Header,
    pub step: u32,
    pub kind: String,
    pub detail_json: String,
}

const EPISODE_EVENT_MSG: &str =
    "# Something that happened to an episode at a step: object_moved, goal_moved, blackout.
std_msgs/Header header
uint32 step
string kind
# The event's parameters as JSON.
string detail_json
";

impl RosMessage for EpisodeEventMsg {
    const NAME: &'static str = "kubm_msgs/msg/EpisodeEvent";
    fn schema_text() -> String {
        with_deps(EPISODE_EVENT_MSG, &header_deps())
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::with_capacity(128);
        self.header.write(&mut w);
        w.u32(self.step);
        w.string(&self.kind);
        w.string(&self.detail_json);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            step: r.field("step").u32()?,
            kind: r.field("kind").string()?,
            detail_json: r.field("detail_json").string()?,
        })
    }
}

/// An RGBA colour in 0..1, `foxglove_msgs/Color`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Color {
    pub r: f64,
    pub g: f64,
    pub b: f64,
    pub a: f64,
}

/// `kubm_msgs/msg/MonitorState`: the runtime monitor at one step, for plots.
#[derive(Debug, Clone, PartialEq)]
pub struct MonitorState {
    pub header: Header,
    /// The monitor's error (NaN when there was nothing to compare).
    pub error: f64,
    pub has_error: bool,
    pub threshold: f64,
    pub visible: u32,
    pub triggered: bool,
}

const MONITOR_STATE_MSG: &str = "# The runtime monitor at one step.
std_msgs/Header header
# Error between predicted and tracked points (NaN when has_error is false).
float64 error
bool has_error
float64 threshold
# Tracked points visible this step.
uint32 visible
# The trigger rule fired at this step.
bool triggered
";

impl RosMessage for MonitorState {
    const NAME: &'static str = "kubm_msgs/msg/MonitorState";
    fn schema_text() -> String {
        with_deps(MONITOR_STATE_MSG, &header_deps())
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::with_capacity(64);
        self.header.write(&mut w);
        w.f64(self.error);
        w.bool(self.has_error);
        w.f64(self.threshold);
        w.u32(self.visible);
        w.bool(self.triggered);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            error: r.field("error").f64()?,
            has_error: r.field("has_error").bool()?,
            threshold: r.field("threshold").f64()?,
            visible: r.field("visible").u32()?,
            triggered: r.field("triggered").bool()?,
        })
    }
}

/// `foxglove_msgs/msg/ImageAnnotations` with one `POINTS` annotation per point set.
/// Written only: Foxglove draws it over the image with the same stamp.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ImageAnnotations {
    pub points: Vec<PointsAnnotation>,
}

/// One `foxglove_msgs/PointsAnnotation`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PointsAnnotation {
    pub stamp_ns: u64,
    /// [`PointsAnnotation::POINTS`] or [`PointsAnnotation::LINE_LIST`] (pairs of points).
    pub kind: u8,
    pub points_px: Vec<[f64; 2]>,
    pub outline_color: Color,
    pub outline_colors: Vec<Color>,
    pub fill_color: Color,
    pub thickness: f64,
}

impl PointsAnnotation {
    pub const POINTS: u8 = 1;
    pub const LINE_LIST: u8 = 4;
}

const IMAGE_ANNOTATIONS_MSG: &str = "foxglove_msgs/CircleAnnotation[] circles
foxglove_msgs/PointsAnnotation[] points
foxglove_msgs/TextAnnotation[] texts
";
const CIRCLE_MSG: &str = "builtin_interfaces/Time timestamp
foxglove_msgs/Point2 position
float64 diameter
float64 thickness
foxglove_msgs/Color fill_color
foxglove_msgs/Color outline_color
";
const POINTS_MSG: &str = "builtin_interfaces/Time timestamp
uint8 UNKNOWN=0
uint8 POINTS=1
uint8 LINE_LOOP=2
uint8 LINE_STRIP=3
uint8 LINE_LIST=4
uint8 type
foxglove_msgs/Point2[] points
foxglove_msgs/Color outline_color
foxglove_msgs/Color[] outline_colors
foxglove_msgs/Color fill_color
float64 thickness
";
const TEXT_MSG: &str = "builtin_interfaces/Time timestamp
foxglove_msgs/Point2 position
string text
float64 font_size
foxglove_msgs/Color text_color
foxglove_msgs/Color background_color
";
const POINT2_MSG: &str = "float64 x\nfloat64 y\n";
const COLOR_MSG: &str = "float64 r\nfloat64 g\nfloat64 b\nfloat64 a\n";

fn write_color(w: &mut CdrWriter, c: Color) {
    w.f64(c.r);
    w.f64(c.g);
    w.f64(c.b);
    w.f64(c.a);
}

impl ImageAnnotations {
    pub const NAME: &'static str = "foxglove_msgs/msg/ImageAnnotations";

    pub fn schema_text() -> String {
        with_deps(
            IMAGE_ANNOTATIONS_MSG,
            &[
                ("foxglove_msgs/CircleAnnotation", CIRCLE_MSG),
                ("builtin_interfaces/Time", TIME_MSG),
                ("foxglove_msgs/Point2", POINT2_MSG),
                ("foxglove_msgs/Color", COLOR_MSG),
                ("foxglove_msgs/PointsAnnotation", POINTS_MSG),
                ("foxglove_msgs/TextAnnotation", TEXT_MSG),
            ],
        )
    }

    pub fn encode(&self) -> Vec<u8> {
        let n: usize = self.points.iter().map(|p| p.points_px.len()).sum();
        let mut w = CdrWriter::with_capacity(64 + n * 48);
        w.len(0); // circles
        w.len(self.points.len());
        for p in &self.points {
            write_time(&mut w, p.stamp_ns);
            w.u8(p.kind);
            w.len(p.points_px.len());
            for &[x, y] in &p.points_px {
                w.f64(x);
                w.f64(y);
            }
            write_color(&mut w, p.outline_color);
            w.len(p.outline_colors.len());
            for &c in &p.outline_colors {
                write_color(&mut w, c);
            }
            write_color(&mut w, p.fill_color);
            w.f64(p.thickness);
        }
        w.len(0); // texts
        w.finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joint_state_round_trip() {
        let m = JointState {
            header: Header::new(1_700_000_000_123_456_789, "base"),
            name: vec!["a".into(), "bb".into()],
            position: vec![0.5, -1.0],
            velocity: vec![],
            effort: vec![],
        };
        assert_eq!(JointState::decode(&m.encode()).unwrap(), m);
    }

    #[test]
    fn camera_info_round_trip() {
        let m = CameraInfo {
            header: Header::new(5, "camera"),
            height: 128,
            width: 160,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [1.0, 0.0, 2.0, 0.0, 3.0, 4.0, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [1.0; 12],
            binning_x: 0,
            binning_y: 0,
            roi: [0, 0, 0, 0],
            do_rectify: false,
        };
        assert_eq!(CameraInfo::decode(&m.encode()).unwrap(), m);
    }

    #[test]
    fn monitor_state_round_trip() {
        let m = MonitorState {
            header: Header::new(9, "camera"),
            error: 3.5,
            has_error: true,
            threshold: 8.0,
            visible: 200,
            triggered: false,
        };
        assert_eq!(MonitorState::decode(&m.encode()).unwrap(), m);
    }

    #[test]
    fn schema_text_lists_dependencies() {
        let s = ImageAnnotations::schema_text();
        assert!(s.contains("MSG: foxglove_msgs/PointsAnnotation\n"));
        assert!(JointState::schema_text().contains("MSG: std_msgs/Header\n"));
    }
}
