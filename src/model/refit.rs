//! The one-step least-squares Koopman matrix over pairs of latent states,
//! `K = C (G + ridge I)^-1` with `G = sum z_t z_t^T` and `C = sum z_{t+1} z_t^T`:
//! what `kubm refit-koopman` and the training option `kubm.koopman_refit` put in
//! place of the jointly trained K (KODex's fit, with the learned lift), and
//! the choice between the two on demos neither was fitted on
//! ([`select_koopman`]).

use nalgebra::{DMatrix, DVectorView};
use serde::{Deserialize, Serialize};

use super::ModelError;

/// The ridge both the command and the training option use unless told otherwise.
pub const DEFAULT_RIDGE: f64 = 1e-6;

/// A ridge the fit can use: finite and at least 0.
pub fn check_ridge(ridge: f64) -> Result<(), ModelError> {
    if ridge.is_finite() && ridge >= 0.0 {
        Ok(())
    } else {
        Err(ModelError::Config(format!(
            "ridge {ridge}: expected a finite number >= 0"
        )))
    }
}

/// Sums of the normal equations, filled pair by pair.
#[derive(Clone)]
pub struct NormalEquations {
    g: DMatrix<f64>,
    c: DMatrix<f64>,
    pairs: usize,
}

impl NormalEquations {
    pub fn new(d_z: usize) -> Self {
        Self {
            g: DMatrix::zeros(d_z, d_z),
            c: DMatrix::zeros(d_z, d_z),
            pairs: 0,
        }
    }

    /// Adds the pair `z_t -> z_{t+1}` (both `d_z` long).
    pub fn add(&mut self, z: DVectorView<'_, f64>, next: DVectorView<'_, f64>) {
        self.g.ger(1.0, &z, &z, 1.0);
        self.c.ger(1.0, &next, &z, 1.0);
        self.pairs += 1;
    }

    pub fn pairs(&self) -> usize {
        self.pairs
    }

    /// K (`d_z x d_z`, `z_{t+1} = K z_t`) and the number of pairs.
    pub fn solve(mut self, ridge: f64) -> Result<(DMatrix<f32>, usize), ModelError> {
        check_ridge(ridge)?;
        if self.pairs == 0 {
            return Err(ModelError::Data(
                "no consecutive state pairs to fit K on".into(),
            ));
        }
        for i in 0..self.g.nrows() {
            self.g[(i, i)] += ridge;
        }
        // K G = C with G symmetric: K^T = G^-1 C^T.
        let ct = self.c.transpose();
        let kt = match self.g.clone().cholesky() {
            Some(ch) => ch.solve(&ct),
            None => self.g.lu().solve(&ct).ok_or_else(|| {
                ModelError::Data("the lifted states are degenerate; use a ridge above 0".into())
            })?,
        };
        let k = kt.transpose().map(|v| v as f32);
        if k.iter().any(|v| !v.is_finite()) {
            return Err(ModelError::Data(
                "the least-squares K is not finite; use a larger ridge".into(),
            ));
        }
        Ok((k, self.pairs))
    }
}

impl NormalEquations {
    /// Adds every consecutive pair of a latent trajectory (`steps x d_z`, a
    /// state per row).
    pub fn add_trajectory(&mut self, latent: &DMatrix<f64>) {
        for t in 1..latent.nrows() {
            let z = latent.row(t - 1).transpose();
            let next = latent.row(t).transpose();
            self.add(z.as_view(), next.as_view());
        }
    }

    /// Both sets of pairs together.
    fn merged(&self, other: &Self) -> Self {
        Self {
            g: &self.g + &other.g,
            c: &self.c + &other.c,
            pairs: self.pairs + other.pairs,
        }
    }
}

/// The ridges `kubm.koopman_refit_ridges` tries unless told otherwise.
pub const DEFAULT_RIDGES: [f64; 4] = [1e-6, 1e-4, 1e-2, 1.0];

/// One candidate K and its open-loop error on the demos that score it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefitCandidate {
    /// The least-squares K at this ridge; `None`: the jointly trained K.
    pub ridge: Option<f64>,
    /// Mean squared error of the behavioural state over the held-out demos'
    /// open-loop rollouts (every step from the first state), in the model's
    /// units; infinite when the rollout leaves f64.
    pub holdout_mse: f64,
}

/// How K was chosen: each candidate's open-loop error on the validation
/// demos (or on train demos held out of the fit), and the one kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KoopmanSelection {
    /// Demos the candidates were scored on: the validation demos, or every
    /// fifth train demo held out of the fits when there were none.
    pub holdout_demos: usize,
    /// Whether those were validation demos (not held-out train demos).
    #[serde(default)]
    pub on_validation: bool,
    pub candidates: Vec<RefitCandidate>,
    /// The ridge of the K kept; `None`: the jointly trained K.
    pub kept_ridge: Option<f64>,
}

/// Mean squared error of the first `d_xi` latent coordinates (the behavioural
/// state) when `k` rolls `latent`'s first row out over all its rows.
pub fn open_loop_mse(k: &DMatrix<f64>, latent: &DMatrix<f64>, d_xi: usize) -> f64 {
    let steps = latent.nrows();
    if steps < 2 || d_xi == 0 {
        return 0.0;
    }
    let mut z = latent.row(0).transpose();
    let mut sum = 0.0;
    for t in 1..steps {
        z = k * z;
        for i in 0..d_xi {
            let e = z[i] - latent[(t, i)];
            sum += e * e;
        }
        if !sum.is_finite() {
            return f64::INFINITY;
        }
    }
    sum / ((steps - 1) * d_xi) as f64
}

/// Chooses K for a trained lift: the least-squares K at each of `ridges`
/// fitted on the train demos' `latents` (each `steps x d_z`), and the jointly
/// `trained` K when given, all scored open loop on the `validation` demos'
/// latents or, without any, on every fifth train demo held out of the fit
/// (the lift has seen those, so they flatter a small ridge). With one
/// candidate there is nothing to choose: it is fitted on every train demo.
/// Returns the selection and, unless the trained K won, the least-squares K
/// fitted on every train demo at the ridge kept, with its number of pairs.
#[allow(clippy::type_complexity)]
pub fn select_koopman(
    latents: &[DMatrix<f64>],
    validation: &[DMatrix<f64>],
    d_xi: usize,
    trained: Option<&DMatrix<f64>>,
    ridges: &[f64],
) -> Result<(KoopmanSelection, Option<(DMatrix<f32>, usize)>), ModelError> {
    let Some(&first_ridge) = ridges.first() else {
        return Err(ModelError::Config(
            "kubm.koopman_refit_ridges is empty: expected at least one ridge".into(),
        ));
    };
    for &r in ridges {
        check_ridge(r)?;
    }
    let d_z = latents.first().map_or(0, DMatrix::ncols);
    if let Some(i) = latents.iter().position(|l| l.ncols() != d_z) {
        return Err(ModelError::Data(format!(
            "demo {i}: latent states of {} coordinates, the first demo's have {d_z}",
            latents[i].ncols()
        )));
    }
    let usable: Vec<&DMatrix<f64>> = latents.iter().filter(|l| l.nrows() >= 2).collect();
    let candidates = ridges.len() + usize::from(trained.is_some());
    let mut all = NormalEquations::new(d_z);
    if candidates == 1 {
        for l in &usable {
            all.add_trajectory(l);
        }
        let selection = KoopmanSelection {
            holdout_demos: 0,
            on_validation: false,
            candidates: Vec::new(),
            kept_ridge: Some(first_ridge),
        };
        return Ok((selection, Some(all.solve(first_ridge)?)));
    }
    let validation: Vec<&DMatrix<f64>> = validation.iter().filter(|l| l.nrows() >= 2).collect();
    if let Some(l) = validation.iter().find(|l| l.ncols() != d_z) {
        return Err(ModelError::Data(format!(
            "validation latent states of {} coordinates, the train demos' have {d_z}",
            l.ncols()
        )));
    }
    if validation.is_empty() && usable.len() < 2 {
        return Err(ModelError::Data(format!(
            "choosing K needs validation demos or at least 2 train demos of 2 or more steps (one to hold out), got {}",
            usable.len()
        )));
    }
    // Without validation demos every fifth train demo is held out; with
    // fewer than five, the last one.
    let held = |i: usize| {
        if !validation.is_empty() {
            false
        } else if usable.len() < 5 {
            i == usable.len() - 1
        } else {
            i % 5 == 4
        }
    };
    let (mut fit, mut out) = (NormalEquations::new(d_z), NormalEquations::new(d_z));
    let mut holdout = Vec::new();
    for (i, l) in usable.iter().enumerate() {
        if held(i) {
            out.add_trajectory(l);
            holdout.push(*l);
        } else {
            fit.add_trajectory(l);
        }
    }
    let on_validation = !validation.is_empty();
    if on_validation {
        holdout = validation;
    }
    let score = |k: &DMatrix<f64>| -> f64 {
        let (mut sum, mut n) = (0.0, 0usize);
        for l in &holdout {
            let steps = l.nrows() - 1;
            sum += open_loop_mse(k, l, d_xi) * steps as f64;
            n += steps;
        }
        let mse = sum / n.max(1) as f64;
        if mse.is_finite() { mse } else { f64::INFINITY }
    };
    let mut scored = Vec::new();
    if let Some(k) = trained {
        scored.push(RefitCandidate {
            ridge: None,
            holdout_mse: score(k),
        });
    }
    for &ridge in ridges {
        let holdout_mse = match fit.clone().solve(ridge) {
            Ok((k, _)) => score(&k.map(f64::from)),
            // A ridge too small for these states loses; the others may not.
            Err(_) => f64::INFINITY,
        };
        scored.push(RefitCandidate {
            ridge: Some(ridge),
            holdout_mse,
        });
    }
    // Ties go to the first candidate: the trained K, then the smaller ridge.
    let best = scored.iter().enumerate().fold(0, |b, (i, c)| {
        if c.holdout_mse < scored[b].holdout_mse {
            i
        } else {
            b
        }
    });
    if !scored[best].holdout_mse.is_finite() {
        return Err(ModelError::Data(
            "every candidate K diverges on the held-out demos".into(),
        ));
    }
    let kept_ridge = scored[best].ridge;
    let selection = KoopmanSelection {
        holdout_demos: holdout.len(),
        on_validation,
        candidates: scored,
        kept_ridge,
    };
    let refit = match kept_ridge {
        Some(r) => Some(fit.merged(&out).solve(r)?),
        None => None,
    };
    Ok((selection, refit))
}

impl std::fmt::Display for KoopmanSelection {
    /// "kept the least-squares K at ridge 1e-2 of 5 on 8 held-out demos
    /// (open-loop mse: trained 2.1e-2, ridge 1e-6 inf, ...)".
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.kept_ridge {
            Some(r) => write!(f, "K: the least-squares K at ridge {r:e}")?,
            None => write!(f, "K: the trained K")?,
        }
        if self.candidates.is_empty() {
            return Ok(());
        }
        write!(
            f,
            " of {} candidates, by open-loop mse on {} {} (",
            self.candidates.len(),
            self.holdout_demos,
            if self.on_validation {
                "validation demos"
            } else {
                "held-out train demos"
            }
        )?;
        for (i, c) in self.candidates.iter().enumerate() {
            if i > 0 {
                write!(f, ", ")?;
            }
            match c.ridge {
                Some(r) => write!(f, "ridge {r:e} {:.3e}", c.holdout_mse)?,
                None => write!(f, "trained {:.3e}", c.holdout_mse)?,
            }
        }
        write!(f, ")")
    }
}
