//! Deterministic weight initialisation. candle's CPU generator cannot be seeded,
//! so weights are drawn from our seeded generator, with PyTorch's default
//! schemes, and placed in a `VarMap` before the model is built from it.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;

use crate::rng::Rng;

/// Adds a variable drawn from U(-bound, bound) under `name`.
pub fn uniform(
    map: &VarMap,
    name: &str,
    shape: &[usize],
    bound: f64,
    rng: &mut Rng,
) -> candle_core::Result<()> {
    let n: usize = shape.iter().product();
    let data: Vec<f32> = (0..n).map(|_| rng.uniform(-bound, bound) as f32).collect();
    insert(map, name, Tensor::from_vec(data, shape, &Device::Cpu)?)
}

/// Adds a variable holding `value` under `name`.
pub fn insert(map: &VarMap, name: &str, value: Tensor) -> candle_core::Result<()> {
    let var = Var::from_tensor(&value.to_dtype(DType::F32)?)?;
    map.data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("variable map lock poisoned".into()))?
        .insert(name.to_string(), var);
    Ok(())
}

/// PyTorch's default for `nn.Linear(fan_in, fan_out)` and convolutions:
/// weight and bias from U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
pub fn torch_default(
    map: &VarMap,
    prefix: &str,
    weight_shape: &[usize],
    bias_len: usize,
    fan_in: usize,
    rng: &mut Rng,
) -> candle_core::Result<()> {
    let bound = 1.0 / (fan_in as f64).sqrt();
    uniform(map, &format!("{prefix}.weight"), weight_shape, bound, rng)?;
    uniform(map, &format!("{prefix}.bias"), &[bias_len], bound, rng)
}
