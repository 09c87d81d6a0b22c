//! PNG plots of evaluation curves, drawn with plotters and the bundled DejaVu
//! Sans font (assets/fonts), so they render the same on a headless machine.

use std::path::Path;

use plotters::prelude::*;

use super::open_loop::{OpenLoopReport, PERCENTILES};

static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Why a plot could not be drawn or written.
#[derive(Debug, thiserror::Error)]
#[error("{}: {reason}", path.display())]
pub struct PlotError {
    pub path: std::path::PathBuf,
    pub reason: String,
}

fn register() {
    // Registering twice is harmless; the font is valid TrueType.
    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
}

/// One chart: every episode's curve faint, the mean bold.
struct Panel {
    caption: &'static str,
    y_desc: &'static str,
    y: std::ops::Range<f64>,
}

impl Panel {
    fn draw<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, plotters::coord::Shift>,
        xs: &[f64],
        curves: &[&[f64]],
        mean: &[f64],
        faint: RGBColor,
        bold: RGBColor,
    ) -> Result<(), String> {
        let mut c = ChartBuilder::on(area)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .caption(self.caption, ("sans-serif", 16))
            .build_cartesian_2d(0f64..100f64, self.y.clone())
            .map_err(|e| e.to_string())?;
        c.configure_mesh()
            .x_desc("trajectory %")
            .y_desc(self.y_desc)
            .draw()
            .map_err(|e| e.to_string())?;
        for curve in curves {
            let pts: Vec<(f64, f64)> = xs
                .iter()
                .copied()
                .zip(curve.iter().copied())
                .filter(|p| p.1.is_finite())
                .collect();
            c.draw_series(LineSeries::new(pts, faint))
                .map_err(|e| e.to_string())?;
        }
        let pts: Vec<(f64, f64)> = xs
            .iter()
            .copied()
            .zip(mean.iter().copied())
            .filter(|p| p.1.is_finite())
            .collect();
        c.draw_series(LineSeries::new(pts, bold.stroke_width(3)))
            .map_err(|e| e.to_string())?;
        Ok(())
    }
}

/// Draws flow-point RMSE and feature cosine similarity against the trajectory
/// percentile: every episode faint, the mean bold. Written atomically.
pub fn error_curves_png(
    report: &OpenLoopReport,
    title: &str,
    path: &Path,
) -> Result<(), PlotError> {
    register();
    let err = |reason: String| PlotError {
        path: path.to_path_buf(),
        reason,
    };
    let (w, h) = (1000u32, 420u32);
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let root = root
            .titled(title, ("sans-serif", 20))
            .map_err(|e| err(e.to_string()))?;
        let (left, right) = root.split_horizontally(w / 2);
        let xs: Vec<f64> = PERCENTILES.iter().map(|&p| p as f64).collect();

        let max_px = report
            .episodes
            .iter()
            .flat_map(|e| e.point_rmse_px.iter().copied())
            .filter(|v| v.is_finite())
            .fold(1.0f64, f64::max);
        let rmse: Vec<&[f64]> = report
            .episodes
            .iter()
            .map(|e| e.point_rmse_px.as_slice())
            .collect();
        let panel = Panel {
            caption: "flow-point RMSE (px, visible points)",
            y_desc: "px",
            y: 0.0..max_px * 1.05,
        };
        panel
            .draw(
                &left,
                &xs,
                &rmse,
                &report.mean_point_rmse_px,
                RGBColor(150, 170, 220),
                BLUE,
            )
            .map_err(err)?;
        let cos: Vec<&[f64]> = report
            .episodes
            .iter()
            .map(|e| e.feature_cosine.as_slice())
            .collect();
        let panel = Panel {
            caption: "feature cosine similarity",
            y_desc: "cos",
            y: -1.0..1.05,
        };
        panel
            .draw(
                &right,
                &xs,
                &cos,
                &report.mean_feature_cosine,
                RGBColor(230, 170, 150),
                RED,
            )
            .map_err(err)?;
        root.present().map_err(|e| err(e.to_string()))?;
    }
    let mut png = Vec::new();
    {
        use image::ImageEncoder;
        image::codecs::png::PngEncoder::new(&mut png)
            .write_image(&rgb, w, h, image::ExtendedColorType::Rgb8)
            .map_err(|e| err(e.to_string()))?;
    }
    let tmp = path.with_extension("png.tmp");
    std::fs::write(&tmp, &png).map_err(|e| err(e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| err(e.to_string()))
}
