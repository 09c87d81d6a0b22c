//! The flow autoencoder's forward passes in plain Rust, so planning and
//! monitoring need no tensor framework: encoder Conv(2->h, 4x4, stride 2, pad 1),
//! ReLU, Conv(h->2, 1x1); decoder ConvT(2->h, 1x1), ReLU, ConvT(h->2, 4x4,
//! stride 2, pad 1), ReLU. Weight layouts are PyTorch's (Conv `[out, in, kh, kw]`,
//! ConvTranspose `[in, out, kh, kw]`).
//!
//! The monitor encodes the tracked points and decodes the predicted ones on
//! every control step, so [`FlowNet::encode`] and [`FlowNet::decode`] are
//! written as small dense products over contiguous rows (the 4x4 windows
//! gathered once, the transposed conv's taps scattered once) that the compiler
//! vectorises. [`FlowNet::encode_direct`] and [`FlowNet::decode_direct`] are
//! the convolutions spelled out loop by loop: the readable definition the fast
//! forms are tested and benchmarked against.

use crate::features::flow::{
    FLOW_FEATURE_DIM, GRID_LEN, GRID_SIDE, grid_from_points, points_from_grid,
};
use crate::model::ModelError;

const S: usize = GRID_SIDE; // 16
const L: usize = GRID_SIDE / 2; // 8
/// Entries of one 2-channel 4x4 kernel.
const TAPS: usize = 2 * 4 * 4;

#[derive(Debug, Clone)]
pub struct FlowNet {
    h: usize,
    e0_w: Vec<f32>,
    e0_b: Vec<f32>,
    e2_w: Vec<f32>,
    e2_b: Vec<f32>,
    d0_w: Vec<f32>,
    d0_b: Vec<f32>,
    d2_w: Vec<f32>,
    d2_b: Vec<f32>,
}

impl FlowNet {
    /// The network from its weights, row-major f32 in PyTorch's layouts,
    /// read by name (`encoder.0.weight`, ...) through `values`.
    pub fn from_values(
        mut values: impl FnMut(&str) -> Result<Vec<f32>, ModelError>,
        hidden: usize,
    ) -> Result<Self, ModelError> {
        Ok(Self {
            h: hidden,
            e0_w: values("encoder.0.weight")?,
            e0_b: values("encoder.0.bias")?,
            e2_w: values("encoder.2.weight")?,
            e2_b: values("encoder.2.bias")?,
            d0_w: values("decoder.0.weight")?,
            d0_b: values("decoder.0.bias")?,
            d2_w: values("decoder.2.weight")?,
            d2_b: values("decoder.2.bias")?,
        })
    }

    /// Grid `[2, 16, 16]` to feature `[2, 8, 8]` (flattened, 128 values).
    pub fn encode(&self, grid: &[f32]) -> Vec<f32> {
        let h = self.h;
        // The grid with its one-pixel zero border, so every window is in bounds.
        const P: usize = S + 2;
        let mut padded = [0.0f32; 2 * P * P];
        for c in 0..2 {
            for iy in 0..S {
                padded[(c * P + iy + 1) * P + 1..][..S]
                    .copy_from_slice(&grid[(c * S + iy) * S..][..S]);
            }
        }
        // windows[k][p]: entry k (the weight's (c, ky, kx) order) of the 2x4x4
        // window of output pixel p.
        let mut windows = [0.0f32; TAPS * L * L];
        for (k, row) in windows.chunks_exact_mut(L * L).enumerate() {
            let (c, ky, kx) = (k / 16, (k / 4) % 4, k % 4);
            for (p, v) in row.iter_mut().enumerate() {
                let (y, x) = (p / L, p % L);
                *v = padded[(c * P + 2 * y + ky) * P + 2 * x + kx];
            }
        }
        let mut hid = vec![0.0f32; h * L * L];
        for (o, out) in hid.chunks_exact_mut(L * L).enumerate() {
            out.fill(self.e0_b[o]);
            for (&w, row) in self.e0_w[o * TAPS..][..TAPS]
                .iter()
                .zip(windows.chunks_exact(L * L))
            {
                for (v, &x) in out.iter_mut().zip(row) {
                    *v += w * x;
                }
            }
            out.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        let mut out = vec![0.0f32; FLOW_FEATURE_DIM];
        for (o, dst) in out.chunks_exact_mut(L * L).enumerate() {
            dst.fill(self.e2_b[o]);
            for (c, src) in hid.chunks_exact(L * L).enumerate() {
                let w = self.e2_w[o * h + c];
                for (d, &s) in dst.iter_mut().zip(src) {
                    *d += w * s;
                }
            }
        }
        out
    }

    /// Feature (128 values) to grid `[2, 16, 16]`.
    pub fn decode(&self, feature: &[f32]) -> Vec<f32> {
        let h = self.h;
        let (f0, f1) = feature[..2 * L * L].split_at(L * L);
        // taps[j][p] = sum_c w[c][j] hid[c][p]: what input pixel p adds through
        // kernel entry j = (o, ky, kx).
        let mut taps = [0.0f32; TAPS * L * L];
        let mut hid = [0.0f32; L * L];
        for c in 0..h {
            let (a0, a1, b) = (self.d0_w[c], self.d0_w[h + c], self.d0_b[c]);
            for ((v, &x0), &x1) in hid.iter_mut().zip(f0).zip(f1) {
                *v = (b + a0 * x0 + a1 * x1).max(0.0);
            }
            let wc = &self.d2_w[c * TAPS..][..TAPS];
            for (row, &w) in taps.chunks_exact_mut(L * L).zip(wc) {
                for (t, &v) in row.iter_mut().zip(&hid) {
                    *t += w * v;
                }
            }
        }
        let mut grid = vec![0.0f32; GRID_LEN];
        for o in 0..2 {
            grid[o * S * S..(o + 1) * S * S].fill(self.d2_b[o]);
        }
        // Each input pixel (y, x) lands at (2y + ky - 1, 2x + kx - 1).
        for o in 0..2 {
            let plane = &mut grid[o * S * S..][..S * S];
            for ky in 0..4 {
                for kx in 0..4 {
                    let row = &taps[((o * 4 + ky) * 4 + kx) * L * L..][..L * L];
                    for y in 0..L {
                        let Some(oy) = (2 * y + ky).checked_sub(1).filter(|&v| v < S) else {
                            continue;
                        };
                        for x in 0..L {
                            if let Some(ox) = (2 * x + kx).checked_sub(1).filter(|&v| v < S) {
                                plane[oy * S + ox] += row[y * L + x];
                            }
                        }
                    }
                }
            }
        }
        grid.iter_mut().for_each(|g| *g = g.max(0.0));
        grid
    }

    /// [`Self::encode`] as the convolution is written, one output at a time.
    pub fn encode_direct(&self, grid: &[f32]) -> Vec<f32> {
        let h = self.h;
        let mut hid = vec![0.0f32; h * L * L];
        for o in 0..h {
            for y in 0..L {
                for x in 0..L {
                    let mut acc = self.e0_b[o];
                    for c in 0..2 {
                        for ky in 0..4 {
                            let iy = (2 * y + ky) as isize - 1;
                            if !(0..S as isize).contains(&iy) {
                                continue;
                            }
                            for kx in 0..4 {
                                let ix = (2 * x + kx) as isize - 1;
                                if !(0..S as isize).contains(&ix) {
                                    continue;
                                }
                                acc += self.e0_w[((o * 2 + c) * 4 + ky) * 4 + kx]
                                    * grid[(c * S + iy as usize) * S + ix as usize];
                            }
                        }
                    }
                    hid[(o * L + y) * L + x] = acc.max(0.0);
                }
            }
        }
        let mut out = vec![0.0f32; FLOW_FEATURE_DIM];
        for o in 0..2 {
            for p in 0..L * L {
                let mut acc = self.e2_b[o];
                for c in 0..h {
                    acc += self.e2_w[o * h + c] * hid[c * L * L + p];
                }
                out[o * L * L + p] = acc;
            }
        }
        out
    }

    /// [`Self::decode`] as the transposed convolution is written.
    pub fn decode_direct(&self, feature: &[f32]) -> Vec<f32> {
        let h = self.h;
        let mut hid = vec![0.0f32; h * L * L];
        for o in 0..h {
            for p in 0..L * L {
                let mut acc = self.d0_b[o];
                for c in 0..2 {
                    // ConvTranspose weight [in=2, out=h, 1, 1].
                    acc += self.d0_w[c * h + o] * feature[c * L * L + p];
                }
                hid[o * L * L + p] = acc.max(0.0);
            }
        }
        let mut grid = vec![0.0f32; GRID_LEN];
        for o in 0..2 {
            grid[o * S * S..(o + 1) * S * S].fill(self.d2_b[o]);
        }
        // Transposed conv: each input pixel scatters a 4x4 kernel at stride 2, offset -1.
        for c in 0..h {
            for y in 0..L {
                for x in 0..L {
                    let v = hid[(c * L + y) * L + x];
                    if v == 0.0 {
                        continue;
                    }
                    for o in 0..2 {
                        for ky in 0..4 {
                            let oy = (2 * y + ky) as isize - 1;
                            if !(0..S as isize).contains(&oy) {
                                continue;
                            }
                            for kx in 0..4 {
                                let ox = (2 * x + kx) as isize - 1;
                                if !(0..S as isize).contains(&ox) {
                                    continue;
                                }
                                grid[(o * S + oy as usize) * S + ox as usize] +=
                                    v * self.d2_w[((c * 2 + o) * 4 + ky) * 4 + kx];
                            }
                        }
                    }
                }
            }
        }
        grid.iter_mut().for_each(|g| *g = g.max(0.0));
        grid
    }

    pub fn encode_points(&self, points_px: &[[f32; 2]], width_px: f32, height_px: f32) -> Vec<f32> {
        let mut grid = vec![0.0f32; GRID_LEN];
        grid_from_points(points_px, width_px, height_px, &mut grid);
        self.encode(&grid)
    }

    pub fn decode_points(&self, feature: &[f32], width_px: f32, height_px: f32) -> Vec<[f32; 2]> {
        points_from_grid(&self.decode(feature), width_px, height_px)
    }
}
