//! The model-health panel: what a trained model's own figures say before any
//! closed-loop run. Its training and validation loss per epoch with K's
//! spectral radius (does validation follow training, does K leave the unit
//! circle), how large each Koopman mode grows along the current episode's plan
//! (which mode makes a plan drift), and every loaded episode's open-loop error
//! against its recording, split by train and test, worst first (where the model
//! fails). Figures are computed once per episode, on first view, and kept.

use std::collections::HashMap;

use egui::Color32;
use egui_plot::{Bar, BarChart, Legend, Line, Plot, PlotPoints, VLine};

use super::Command;
use super::data::{Session, ViewEpisode, ViewModel};
use super::panels::{HIDDEN, PREDICTED, RESIDUAL, TRACKED};
use crate::eval::open_loop::{PlanErrors, plan_errors};
use crate::plan::spectral::ModeSize;
use crate::recording::Split;

/// Modes drawn in the mode plot (the largest at the end of the plan).
pub const MODES_SHOWN: usize = 6;
/// Episodes listed as the worst.
pub const WORST_LISTED: usize = 5;

/// What identifies one state of an episode's figures: its index, its length
/// and the plans it holds (a run still going grows).
type Key = (usize, usize, usize);

fn key(i: usize, e: &ViewEpisode) -> Key {
    let plans = e.prediction.as_ref().map_or(0, |p| p.monitor.plans.len());
    (i, e.episode.len(), plans)
}

/// Open-loop figures of one split.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SplitSummary {
    pub episodes: usize,
    pub mean_action_rmse: f64,
    /// Mean over the episodes that have points.
    pub mean_final_point_rmse_px: Option<f64>,
}

/// The panel's runtime state: figures computed so far.
#[derive(Default)]
pub struct HealthPanel {
    errors: HashMap<usize, (Key, Option<PlanErrors>)>,
    modes: Option<(Key, Result<Vec<ModeSize>, String>)>,
}

impl HealthPanel {
    /// Forgets every figure (a new session).
    pub fn clear(&mut self) {
        self.errors.clear();
        self.modes = None;
    }

    /// Episode `i`'s first plan against its recording (`None`: no prediction).
    pub fn episode_errors(&mut self, session: &Session, i: usize) -> Option<&PlanErrors> {
        let e = session.episodes.get(i)?;
        let k = key(i, e);
        let fresh = self.errors.get(&i).is_some_and(|(old, _)| *old == k);
        if !fresh {
            let v = e
                .prediction
                .as_ref()
                .map(|p| plan_errors(&p.plan, &p.points_px, &e.episode));
            self.errors.insert(i, (k, v));
        }
        self.errors.get(&i).and_then(|(_, v)| v.as_ref())
    }

    /// Mean figures per split over the loaded episodes with predictions.
    pub fn split_summary(&mut self, session: &Session, split: Split) -> Option<SplitSummary> {
        let (mut n, mut action, mut points, mut n_points) = (0usize, 0.0, 0.0, 0usize);
        for i in 0..session.episodes.len() {
            if session.episodes[i].episode.meta.split != split {
                continue;
            }
            let Some(e) = self.episode_errors(session, i) else {
                continue;
            };
            n += 1;
            action += e.action_rmse;
            if let Some(p) = e.final_point_rmse_px() {
                points += p;
                n_points += 1;
            }
        }
        (n > 0).then(|| SplitSummary {
            episodes: n,
            mean_action_rmse: action / n as f64,
            mean_final_point_rmse_px: (n_points > 0).then(|| points / n_points as f64),
        })
    }

    /// The episodes with the largest open-loop point error at the end of the
    /// plan (action error without points), worst first: (index, error).
    pub fn worst(&mut self, session: &Session, n: usize) -> Vec<(usize, f64)> {
        let mut all: Vec<(usize, f64)> = (0..session.episodes.len())
            .filter_map(|i| {
                let e = self.episode_errors(session, i)?;
                Some((i, e.final_point_rmse_px().unwrap_or(e.action_rmse)))
            })
            .collect();
        all.sort_by(|a, b| b.1.total_cmp(&a.1));
        all.truncate(n);
        all
    }

    /// The modes of episode `i`'s first plan, largest at its end first.
    pub fn modes(&mut self, session: &Session, i: usize) -> Option<&Result<Vec<ModeSize>, String>> {
        let e = session.episodes.get(i)?;
        let model = session.model.as_ref()?;
        let k = key(i, e);
        if self.modes.as_ref().is_none_or(|(old, _)| *old != k) {
            self.modes = Some((k, mode_sizes(model, e)));
        }
        self.modes.as_ref().map(|(_, m)| m)
    }

    /// Draws the panel; the episode to select, if one was clicked.
    pub fn ui(
        &mut self,
        session: Option<&Session>,
        current: usize,
        ui: &mut egui::Ui,
    ) -> Option<Command> {
        ui.heading("model health");
        let Some(session) = session else {
            ui.label("nothing loaded");
            return None;
        };
        let Some(model) = session.model.as_ref() else {
            ui.label("no model loaded");
            return None;
        };
        if let Some(why) = session
            .episodes
            .get(current)
            .and_then(|e| super::data::model_mismatch(model, &e.episode))
        {
            ui.colored_label(
                RESIDUAL,
                format!("{why}: these figures are the model's, not this episode's"),
            );
        }
        let width = ui.available_width();
        training_plot(model, ui, width);
        ui.separator();
        self.mode_plot(session, current, ui, width);
        ui.separator();
        self.episode_plot(session, current, ui, width)
    }

    fn mode_plot(&mut self, session: &Session, current: usize, ui: &mut egui::Ui, width: f32) {
        ui.label("Koopman modes along this episode's plan (log10 size)")
            .on_hover_text(
                "the norm of each mode's part of the planned actions and scaled features; a mode whose eigenvalue lies outside the unit circle grows",
            );
        match self.modes(session, current) {
            None => {
                ui.label("no episode");
            }
            Some(Err(e)) => {
                ui.colored_label(HIDDEN, e.as_str());
            }
            Some(Ok(modes)) => {
                let growth = modes.first().and_then(|m| {
                    let (first, last) = (*m.size.first()?, *m.size.last()?);
                    (first > 0.0).then(|| last / first)
                });
                Plot::new("health_modes")
                    .width(width)
                    .height(130.0)
                    .legend(Legend::default())
                    .show(ui, |p| {
                        for m in modes.iter().take(MODES_SHOWN) {
                            let pts: Vec<[f64; 2]> = m
                                .size
                                .iter()
                                .enumerate()
                                .filter(|(_, s)| **s > 0.0 && s.is_finite())
                                .map(|(t, s)| [t as f64, s.log10()])
                                .collect();
                            p.line(Line::new(mode_name(m), PlotPoints::from(pts)));
                        }
                    });
                if let (Some(m), Some(g)) = (modes.first(), growth) {
                    ui.label(format!(
                        "largest at the end: {} ({:.2}x its start over {} steps)",
                        mode_name(m),
                        g,
                        m.size.len().saturating_sub(1)
                    ));
                }
            }
        }
    }

    fn episode_plot(
        &mut self,
        session: &Session,
        current: usize,
        ui: &mut egui::Ui,
        width: f32,
    ) -> Option<Command> {
        ui.label("open-loop error per episode (point RMSE at the end, px)");
        let mut bars = Vec::new();
        for i in 0..session.episodes.len() {
            let split = session.episodes[i].episode.meta.split;
            let Some(v) = self
                .episode_errors(session, i)
                .and_then(PlanErrors::final_point_rmse_px)
            else {
                continue;
            };
            let fill: Color32 = if split == Split::Test {
                PREDICTED
            } else {
                TRACKED
            };
            bars.push(Bar::new(i as f64, v).width(0.8).fill(fill));
        }
        Plot::new("health_episodes")
            .width(width)
            .height(90.0)
            .show(ui, |p| {
                p.bar_chart(BarChart::new("episodes", bars));
                p.vline(VLine::new("current", current as f64).color(HIDDEN));
            });
        for (split, name, c) in [
            (Split::Train, "train", TRACKED),
            (Split::Test, "test", PREDICTED),
        ] {
            if let Some(s) = self.split_summary(session, split) {
                let points = s
                    .mean_final_point_rmse_px
                    .map_or_else(|| "-".into(), |p| format!("{p:.1} px"));
                ui.colored_label(
                    c,
                    format!(
                        "{name}: {} episodes, action RMSE {:.3}, point RMSE at the end {points}",
                        s.episodes, s.mean_action_rmse
                    ),
                );
            }
        }
        ui.label("worst episodes:");
        let mut pick = None;
        for (i, v) in self.worst(session, WORST_LISTED) {
            let e = &session.episodes[i];
            let label = format!("{}: {v:.1}", e.label());
            if ui.selectable_label(i == current, label).clicked() {
                pick = Some(Command::SelectEpisode(i));
            }
        }
        pick
    }
}

/// Loss per epoch (log10) with the final figures and K's spectral radius.
fn training_plot(model: &ViewModel, ui: &mut egui::Ui, width: f32) {
    ui.label("training: loss per epoch (log10)");
    if let Some(r) = &model.meta.koopman_refit {
        let radius = model
            .eigenvalues
            .iter()
            .map(|(re, im)| re.hypot(*im))
            .fold(0.0, f64::max);
        ui.colored_label(
            PREDICTED,
            format!(
                "K refitted by least squares on {} pairs (ridge {:e}) after this training; its spectral radius is now {radius:.4}",
                r.pairs, r.ridge
            ),
        );
    }
    if let Some(s) = &model.meta.koopman_selection {
        ui.label(s.to_string());
    }
    let log = match &model.train_log {
        Err(e) => {
            ui.colored_label(RESIDUAL, format!("training log: {e}"));
            return;
        }
        Ok(log) if log.is_empty() => {
            ui.label("the model folder has no training log");
            return;
        }
        Ok(log) => log,
    };
    let line = |f: &dyn Fn(&crate::model::KubmEpoch) -> Option<f64>| -> PlotPoints<'static> {
        let pts: Vec<[f64; 2]> = log
            .iter()
            .filter_map(|e| {
                let v = f(e)?;
                (v > 0.0 && v.is_finite()).then(|| [e.epoch as f64, v.log10()])
            })
            .collect();
        PlotPoints::from(pts)
    };
    Plot::new("health_training")
        .width(width)
        .height(130.0)
        .legend(Legend::default())
        .show(ui, |p| {
            p.line(Line::new("train", line(&|e| Some(e.train_loss))).color(TRACKED));
            p.line(Line::new("validation", line(&|e| e.val_loss)).color(PREDICTED));
        });
    if let Some(last) = log.last() {
        let worst = log
            .iter()
            .max_by(|a, b| a.spectral_radius.total_cmp(&b.spectral_radius));
        let val = last
            .val_loss
            .map_or_else(|| "-".into(), |v| format!("{v:.4}"));
        ui.label(format!(
            "epoch {}: train {:.4}, validation {val}; spectral radius {:.4}",
            last.epoch, last.train_loss, last.spectral_radius
        ));
        if let (Some(v), Some(w)) = (last.val_loss, worst) {
            let gap = v / last.train_loss.max(f64::MIN_POSITIVE);
            let c = if gap > 1.5 || last.spectral_radius > 1.0 + 1e-3 {
                RESIDUAL
            } else {
                HIDDEN
            };
            ui.colored_label(
                c,
                format!(
                    "validation / train {gap:.2}; largest radius {:.4} at epoch {}",
                    w.spectral_radius, w.epoch
                ),
            );
        }
    }
}

/// `|lambda|` and its angle, as the mode plot names a mode.
fn mode_name(m: &ModeSize) -> String {
    let (r, a) = (m.eigenvalue.norm(), m.eigenvalue.im.atan2(m.eigenvalue.re));
    if m.eigenvalue.im == 0.0 {
        format!("{:.4}", m.eigenvalue.re)
    } else {
        format!("{r:.4} at {:.1} deg", a.to_degrees())
    }
}

/// The modes of an episode's first plan (from its first frame).
fn mode_sizes(model: &ViewModel, e: &ViewEpisode) -> Result<Vec<ModeSize>, String> {
    let planner = &model.planner;
    let Some(s) = planner.spectral() else {
        return Err(match planner.spectral_mismatch() {
            Some(m) => format!(
                "K's eigenbasis is ill-conditioned (plans in it differ from the rollout by {m:.1e}); no mode sizes"
            ),
            None => "K has no full set of eigenvectors; no mode sizes".into(),
        });
    };
    let xi0 =
        crate::plan::initial_state(&model.meta, planner, &e.episode).map_err(|e| e.to_string())?;
    Ok(s.mode_sizes(&planner.latent(&xi0), e.episode.len()))
}
