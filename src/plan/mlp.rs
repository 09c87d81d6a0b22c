//! A ReLU multilayer perceptron evaluated with `nalgebra` in f32: the lift of
//! the planner and the reactive baseline's policy both run on it, free of the
//! training framework.

use nalgebra::{DMatrix, DVector};

/// Linear layers `(W [out x in], b)` with ReLUs between them (none after the last).
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    pub layers: Vec<(DMatrix<f32>, DVector<f32>)>,
}

impl Mlp {
    pub fn new(layers: Vec<(DMatrix<f32>, DVector<f32>)>) -> Self {
        Self { layers }
    }

    /// The network's output for `x`.
    pub fn forward(&self, x: &[f32]) -> DVector<f32> {
        let mut h = DVector::from_column_slice(x);
        for (i, (w, b)) in self.layers.iter().enumerate() {
            let mut y = b.clone();
            y.gemv(1.0, w, &h, 1.0);
            if i + 1 < self.layers.len() {
                y.apply(|v| *v = v.max(0.0));
            }
            h = y;
        }
        h
    }

    /// Builds the layers from row-major weights and biases read by name;
    /// `values` gets each tensor's name and expected shape.
    pub fn from_named<E>(
        names: &[String],
        dims: &[(usize, usize)],
        mut values: impl FnMut(&str, &[usize]) -> Result<Vec<f32>, E>,
    ) -> Result<Self, E> {
        let mut layers = Vec::with_capacity(names.len());
        for (name, &(fan_in, fan_out)) in names.iter().zip(dims) {
            let w = values(&format!("{name}.weight"), &[fan_out, fan_in])?;
            let b = values(&format!("{name}.bias"), &[fan_out])?;
            layers.push((
                DMatrix::from_row_slice(fan_out, fan_in, &w),
                DVector::from_vec(b),
            ));
        }
        Ok(Self { layers })
    }
}
