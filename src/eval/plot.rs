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
        let mut c = ChartBuilder::on(&left)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .caption("flow-point RMSE (px, visible points)", ("sans-serif", 16))
            .build_cartesian_2d(0f64..100f64, 0f64..max_px * 1.05)
            .map_err(|e| err(e.to_string()))?;
        c.configure_mesh()
            .x_desc("trajectory %")
            .y_desc("px")
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for e in &report.episodes {
            let pts: Vec<(f64, f64)> = xs
                .iter()
                .copied()
                .zip(e.point_rmse_px.iter().copied())
                .filter(|p| p.1.is_finite())
                .collect();
            c.draw_series(LineSeries::new(pts, RGBColor(150, 170, 220)))
                .map_err(|e| err(e.to_string()))?;
        }
        let mean: Vec<(f64, f64)> = xs
            .iter()
            .copied()
            .zip(report.mean_point_rmse_px.iter().copied())
            .collect();
        c.draw_series(LineSeries::new(mean, BLUE.stroke_width(3)))
            .map_err(|e| err(e.to_string()))?;

        let mut c = ChartBuilder::on(&right)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .caption("feature cosine similarity", ("sans-serif", 16))
            .build_cartesian_2d(0f64..100f64, -1f64..1.05f64)
            .map_err(|e| err(e.to_string()))?;
        c.configure_mesh()
            .x_desc("trajectory %")
            .y_desc("cos")
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for e in &report.episodes {
            let pts: Vec<(f64, f64)> = xs
                .iter()
                .copied()
                .zip(e.feature_cosine.iter().copied())
                .collect();
            c.draw_series(LineSeries::new(pts, RGBColor(230, 170, 150)))
                .map_err(|e| err(e.to_string()))?;
        }
        let mean: Vec<(f64, f64)> = xs
            .iter()
            .copied()
            .zip(report.mean_feature_cosine.iter().copied())
            .collect();
        c.draw_series(LineSeries::new(mean, RED.stroke_width(3)))
            .map_err(|e| err(e.to_string()))?;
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
