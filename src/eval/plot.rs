//! PNG plots of evaluation curves, drawn with plotters and the bundled DejaVu
//! Sans font (assets/fonts), so they render the same on a headless machine.

use std::path::Path;

use plotters::prelude::*;

use super::open_loop::{OpenLoopReport, PERCENTILES};

#[cfg(not(target_arch = "wasm32"))]
static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Why a plot could not be drawn or written.
#[derive(Debug, thiserror::Error)]
#[error("{}: {reason}", path.display())]
pub struct PlotError {
    pub path: std::path::PathBuf,
    pub reason: String,
}

/// Makes the bundled font the `sans-serif` of plotters (idempotent).
pub fn register_font() {
    register();
}

fn register() {
    // Registering twice is harmless; the font is valid TrueType.
    #[cfg(not(target_arch = "wasm32"))]
    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    // plotters registers no fonts in the browser build, which draws no
    // PNG figures.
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

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// Draws into a white `w x h` canvas and writes it as PNG (temp file, rename).
fn render_png(
    path: &Path,
    w: u32,
    h: u32,
    draw: impl FnOnce(&Area) -> Result<(), String>,
) -> Result<(), PlotError> {
    register();
    let err = |reason: String| PlotError {
        path: path.to_path_buf(),
        reason,
    };
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        draw(&root).map_err(err)?;
        root.present().map_err(|e| err(e.to_string()))?;
    }
    let mut png = Vec::new();
    {
        use image::ImageEncoder;
        image::codecs::png::PngEncoder::new(&mut png)
            .write_image(&rgb, w, h, image::ExtendedColorType::Rgb8)
            .map_err(|e| err(e.to_string()))?;
    }
    crate::files::write_atomic(path, &png).map_err(|e| err(e.to_string()))
}

/// Draws flow-point RMSE and feature cosine similarity against the trajectory
/// percentile: every episode faint, the mean bold. Written atomically.
pub fn error_curves_png(
    report: &OpenLoopReport,
    title: &str,
    path: &Path,
) -> Result<(), PlotError> {
    let w = 1000u32;
    render_png(path, w, 420, |root| {
        let root = root
            .titled(title, ("sans-serif", 20))
            .map_err(|e| e.to_string())?;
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
        panel.draw(
            &left,
            &xs,
            &rmse,
            &report.mean_point_rmse_px,
            RGBColor(150, 170, 220),
            BLUE,
        )?;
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
        panel.draw(
            &right,
            &xs,
            &cos,
            &report.mean_feature_cosine,
            RGBColor(230, 170, 150),
            RED,
        )
    })
}

/// A monitor trace: the error per step, the threshold, triggers (red) and
/// replans (green), and steps with nothing to compare (grey band).
pub fn monitor_trace_png(
    trace: &crate::monitor::MonitorTrace,
    event_step: Option<usize>,
    title: &str,
    path: &Path,
) -> Result<(), PlotError> {
    let n = trace.steps.len().max(2) as f64;
    let thr = trace.config.rule.threshold;
    let max_e = trace
        .steps
        .iter()
        .filter_map(|s| s.error)
        .filter(|v| v.is_finite())
        .fold(thr * 1.5, f64::max);
    render_png(path, 900, 380, |root| {
        let mut c = ChartBuilder::on(root)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .caption(title, ("sans-serif", 16))
            .build_cartesian_2d(0f64..n, 0f64..max_e * 1.05)
            .map_err(|e| e.to_string())?;
        c.configure_mesh()
            .x_desc("step")
            .y_desc(trace.config.metric.unit())
            .draw()
            .map_err(|e| e.to_string())?;
        let dark: Vec<usize> = trace
            .steps
            .iter()
            .filter(|s| s.error.is_none())
            .map(|s| s.step)
            .collect();
        c.draw_series(dark.iter().map(|&t| {
            Rectangle::new(
                [(t as f64, 0.0), (t as f64 + 1.0, max_e * 1.05)],
                RGBColor(225, 225, 225).filled(),
            )
        }))
        .map_err(|e| e.to_string())?;
        if let Some(p) = event_step {
            c.draw_series(LineSeries::new(
                [(p as f64, 0.0), (p as f64, max_e * 1.05)],
                RGBColor(120, 60, 160).stroke_width(2),
            ))
            .map_err(|e| e.to_string())?;
        }
        c.draw_series(LineSeries::new(
            [(0.0, thr), (n, thr)],
            RGBColor(200, 120, 0).stroke_width(2),
        ))
        .map_err(|e| e.to_string())?
        .label(format!("threshold {thr:.3}"))
        .legend(|(x, y)| PathElement::new([(x, y), (x + 16, y)], RGBColor(200, 120, 0)));
        // One line per run of steps with a value.
        let mut run: Vec<(f64, f64)> = Vec::new();
        let mut runs = Vec::new();
        for s in &trace.steps {
            match s.error {
                Some(e) if e.is_finite() => run.push((s.step as f64, e)),
                _ => runs.push(std::mem::take(&mut run)),
            }
        }
        runs.push(run);
        for r in runs.into_iter().filter(|r| !r.is_empty()) {
            c.draw_series(LineSeries::new(r, BLUE.stroke_width(2)))
                .map_err(|e| e.to_string())?;
        }
        c.draw_series(
            trace
                .steps
                .iter()
                .filter(|s| s.status == crate::monitor::StepStatus::Trigger)
                .map(|s| Circle::new((s.step as f64, s.error.unwrap_or(thr)), 5, RED.filled())),
        )
        .map_err(|e| e.to_string())?;
        c.draw_series(
            trace.replans.iter().map(|r| {
                TriangleMarker::new((r.step as f64, 0.0), 7, RGBColor(0, 150, 60).filled())
            }),
        )
        .map_err(|e| e.to_string())?;
        c.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| e.to_string())
    })
}

/// A threshold sweep: trigger ratio and false triggers per nominal episode
/// against the threshold, one line pair per debounce value, the chosen point marked.
pub fn sweep_png(
    points: &[super::tune::SweepPoint],
    chosen: Option<&super::tune::SweepPoint>,
    unit: &str,
    title: &str,
    path: &Path,
) -> Result<(), PlotError> {
    let lo = points
        .iter()
        .map(|p| p.threshold)
        .fold(f64::INFINITY, f64::min);
    let hi = points
        .iter()
        .map(|p| p.threshold)
        .fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if lo.is_finite() && hi > lo {
        (lo, hi)
    } else {
        (0.0, 1.0)
    };
    let max_false = points
        .iter()
        .map(|p| p.false_triggers_per_episode)
        .fold(1.0, f64::max);
    let max_delay = points
        .iter()
        .filter_map(|p| p.mean_delay_steps)
        .fold(1.0, f64::max);
    let mut debounces: Vec<usize> = points.iter().map(|p| p.debounce).collect();
    debounces.dedup();
    let colors = [
        BLUE,
        RED,
        RGBColor(0, 150, 60),
        RGBColor(200, 120, 0),
        BLACK,
    ];
    let title = match chosen {
        Some(p) => format!(
            "{title}; recommended (black dot): {:.2} {unit}, debounce {}: ratio {:.2}, false {:.2} / episode, delay {}",
            p.threshold,
            p.debounce,
            p.trigger_ratio,
            p.false_triggers_per_episode,
            p.mean_delay_steps
                .map_or_else(|| "n/a".into(), |d| format!("{d:.1} steps"))
        ),
        None => title.to_string(),
    };
    render_png(path, 1500, 440, |root| {
        let root = root
            .titled(&title, ("sans-serif", 18))
            .map_err(|e| e.to_string())?;
        let areas = root.split_evenly((1, 3));
        let panels: [(&str, &str, f64, SweepValue); 3] = [
            ("trigger ratio (perturbed)", "ratio", 1.05, |p| {
                Some(p.trigger_ratio)
            }),
            (
                "false triggers per nominal episode",
                "per episode",
                max_false * 1.05,
                |p| Some(p.false_triggers_per_episode),
            ),
            (
                "mean delay to detection (detected episodes)",
                "steps",
                max_delay * 1.1,
                |p| p.mean_delay_steps,
            ),
        ];
        for (area, (caption, y_desc, y_max, value)) in areas.iter().zip(panels) {
            let mut c = ChartBuilder::on(area)
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(56)
                .caption(caption, ("sans-serif", 16))
                .build_cartesian_2d(lo..hi, 0f64..y_max)
                .map_err(|e| e.to_string())?;
            c.configure_mesh()
                .x_desc(format!("threshold ({unit})"))
                .y_desc(y_desc)
                .draw()
                .map_err(|e| e.to_string())?;
            for (i, &d) in debounces.iter().enumerate() {
                let color = colors[i % colors.len()];
                // Gaps where a value is undefined (nothing detected: no delay).
                let mut runs: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
                for p in points.iter().filter(|p| p.debounce == d) {
                    match (value(p), runs.last_mut()) {
                        (Some(v), Some(run)) => run.push((p.threshold, v)),
                        _ => runs.push(Vec::new()),
                    }
                }
                let mut first = true;
                for run in runs.into_iter().filter(|r| !r.is_empty()) {
                    let series = c
                        .draw_series(LineSeries::new(run, color.stroke_width(2)))
                        .map_err(|e| e.to_string())?;
                    if first {
                        series
                            .label(format!("debounce {d}"))
                            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], color));
                        first = false;
                    }
                }
            }
            if let Some(p) = chosen
                && let Some(v) = value(p)
            {
                c.draw_series([Circle::new((p.threshold, v), 6, BLACK.filled())])
                    .map_err(|e| e.to_string())?;
            }
            c.configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| e.to_string())?;
        }
        Ok(())
    })
}

/// One sweep panel's value of a point (`None`: undefined there).
type SweepValue = fn(&super::tune::SweepPoint) -> Option<f64>;

/// Success rate per policy, one panel per task, one bar colour per scenario.
pub fn success_png(
    scores: &[super::closed_loop::PolicyScore],
    path: &Path,
) -> Result<(), PlotError> {
    let mut tasks: Vec<&str> = Vec::new();
    let mut scenarios: Vec<&str> = Vec::new();
    let mut policies: Vec<&str> = Vec::new();
    for s in scores {
        for (list, v) in [
            (&mut tasks, s.task.as_str()),
            (&mut scenarios, s.scenario.as_str()),
            (&mut policies, s.policy.as_str()),
        ] {
            if !list.contains(&v) {
                list.push(v);
            }
        }
    }
    let colors = [BLUE, RED, RGBColor(0, 150, 60), RGBColor(200, 120, 0)];
    let n = policies.len().max(1);
    // Horizontal bars: policy names read left of their bars, never over them.
    let row_px = 18 * scenarios.len().max(1) as u32 + 14;
    let h = (row_px * n as u32 + 120).max(260);
    let w = 520 * tasks.len().max(1) as u32;
    // The first policy at the top.
    let row = |i: usize| (n - 1 - i) as f64;
    render_png(path, w, h, |root| {
        let panels = root.split_evenly((1, tasks.len().max(1)));
        for (area, task) in panels.iter().zip(&tasks) {
            let mut c = ChartBuilder::on(area)
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(150)
                .caption(*task, ("sans-serif", 16))
                // Room right of 100 % for the values and the legend.
                .build_cartesian_2d(0f64..1.7, 0f64..n as f64)
                .map_err(|e| e.to_string())?;
            let names = policies.clone();
            c.configure_mesh()
                .y_labels(n * 2 + 1)
                .y_label_formatter(&|y| {
                    let i = y.floor() as usize;
                    if (y - i as f64 - 0.5).abs() < 0.26 && i < n {
                        names
                            .get(n - 1 - i)
                            .map_or(String::new(), |s| (*s).to_string())
                    } else {
                        String::new()
                    }
                })
                .x_labels(12)
                .x_label_formatter(&|x| {
                    if *x <= 1.0 + 1e-9 {
                        format!("{:.0} %", x * 100.0)
                    } else {
                        String::new()
                    }
                })
                .x_desc("success rate")
                .disable_y_mesh()
                .draw()
                .map_err(|e| e.to_string())?;
            let height = 0.8 / scenarios.len().max(1) as f64;
            for (k, sc) in scenarios.iter().enumerate() {
                let color = colors[k % colors.len()];
                let mine: Vec<(f64, f64)> = scores
                    .iter()
                    .filter(|s| s.task == *task && s.scenario == *sc)
                    .filter_map(|s| {
                        let i = policies.iter().position(|p| *p == s.policy)?;
                        // Scenarios top to bottom within a policy's row.
                        let y0 = row(i) + 0.9 - (k + 1) as f64 * height;
                        Some((y0, s.success_rate))
                    })
                    .collect();
                let bars: Vec<Rectangle<(f64, f64)>> = mine
                    .iter()
                    .map(|&(y0, v)| {
                        Rectangle::new([(0.0, y0), (v, y0 + height * 0.9)], color.filled())
                    })
                    .collect();
                let values: Vec<Text<'_, (f64, f64), String>> = mine
                    .iter()
                    .map(|&(y0, v)| {
                        Text::new(
                            format!("{:.0} %", v * 100.0),
                            (v + 0.02, y0 + height * 0.85),
                            ("sans-serif", 11).into_font(),
                        )
                    })
                    .collect();
                c.draw_series(bars)
                    .map_err(|e| e.to_string())?
                    .label(*sc)
                    .legend(move |(x, y)| {
                        Rectangle::new([(x, y - 5), (x + 12, y + 5)], color.filled())
                    });
                c.draw_series(values).map_err(|e| e.to_string())?;
            }
            c.configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.9))
                .border_style(BLACK)
                .draw()
                .map_err(|e| e.to_string())?;
        }
        Ok(())
    })
}

/// One bar of [`bar_chart`]: a labelled value with an error (a standard deviation).
#[derive(Debug, Clone, PartialEq)]
pub struct Bar {
    pub label: String,
    pub value: f64,
    pub error: f64,
}

/// Horizontal bars of rates in [0, 1] with +- error whiskers, labels at the
/// left, the first bar at the top.
pub fn bar_chart(path: &Path, title: &str, bars: &[Bar]) -> Result<(), PlotError> {
    let n = bars.len().max(1);
    let h = (22 * n as u32 + 110).max(200);
    let row = |i: usize| (n - 1 - i) as f64;
    render_png(path, 900, h, |root| {
        let mut c = ChartBuilder::on(root)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(330)
            .caption(title, ("sans-serif", 16))
            .build_cartesian_2d(0f64..1.05, 0f64..n as f64)
            .map_err(|e| e.to_string())?;
        let names: Vec<String> = bars.iter().map(|b| b.label.clone()).collect();
        c.configure_mesh()
            .y_labels(n * 2 + 1)
            .y_label_formatter(&|y| {
                let i = y.floor() as usize;
                if (y - i as f64 - 0.5).abs() < 0.26 && i < n {
                    names.get(n - 1 - i).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .x_labels(11)
            .x_label_formatter(&|x| format!("{:.0} %", x * 100.0))
            .disable_y_mesh()
            .draw()
            .map_err(|e| e.to_string())?;
        for (i, b) in bars.iter().enumerate() {
            let y = row(i);
            let v = b.value.clamp(0.0, 1.05);
            c.draw_series(std::iter::once(Rectangle::new(
                [(0.0, y + 0.15), (v, y + 0.85)],
                BLUE.mix(0.6).filled(),
            )))
            .map_err(|e| e.to_string())?;
            let (lo, hi) = ((b.value - b.error).max(0.0), (b.value + b.error).min(1.05));
            c.draw_series(std::iter::once(PathElement::new(
                vec![(lo, y + 0.5), (hi, y + 0.5)],
                BLACK.stroke_width(2),
            )))
            .map_err(|e| e.to_string())?;
        }
        Ok(())
    })
}
