//! The flow autoencoder's forward passes in plain Rust, so planning and
//! monitoring need no tensor framework: encoder Conv(2->h, 4x4, stride 2, pad 1),
//! ReLU, Conv(h->2, 1x1); decoder ConvT(2->h, 1x1), ReLU, ConvT(h->2, 4x4,
//! stride 2, pad 1), ReLU. Weight layouts are PyTorch's (Conv `[out, in, kh, kw]`,
//! ConvTranspose `[in, out, kh, kw]`).
//!
//! The monitor encodes the tracked points and decodes the predicted ones on
//! every control step, so [`FlowNet::encode`] and [`FlowNet::decode`] are
//! written as products over rows of 8 contiguous values, a few output
//! channels at a time so that the sums stay in registers and each row read
//! serves them all: the encoder reads its stride-2 windows from a padded grid
//! split into even and odd columns, the decoder gathers each output row from
//! the taps that reach it. [`FlowNet::encode_direct`] and [`FlowNet::decode_direct`] are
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
/// Output channels (encoder) or taps (decoder) computed together.
const BLOCK: usize = 4;
// The decoder takes the 32 taps in whole blocks.
const _: () = assert!(TAPS.is_multiple_of(BLOCK));
/// Rows of the padded grid, and values in each half of a split padded row.
const SPLIT_ROWS: usize = S + 2;
const SPLIT_W: usize = L + 1;

/// Where the even (`parity` 0) or odd half of padded row `row` of channel
/// `c` starts in the encoder's split grid.
#[inline(always)]
fn split_at(c: usize, row: usize, parity: usize) -> usize {
    ((c * SPLIT_ROWS + row) * 2 + parity) * SPLIT_W
}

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

    /// Grid `[2, 16, 16]` to feature `[2, 8, 8]` (flattened, 128 values),
    /// one output row (8 values) at a time, [`BLOCK`] output channels
    /// together so that each input row read serves all of them.
    pub fn encode(&self, grid: &[f32]) -> Vec<f32> {
        let h = self.h;
        // The grid with its one-pixel zero border, each padded row split into
        // its even and odd columns: the stride-2 window's row at tap kx is
        // then 8 contiguous values, `split[split_at(c, row, kx % 2) + kx / 2..][..8]`.
        let mut split = [0.0f32; 2 * SPLIT_ROWS * 2 * SPLIT_W];
        for c in 0..2 {
            for iy in 0..S {
                let src = &grid[(c * S + iy) * S..][..S];
                for (ix, &v) in src.iter().enumerate() {
                    let pc = ix + 1;
                    split[split_at(c, iy + 1, pc % 2) + pc / 2] = v;
                }
            }
        }
        let mut hid = vec![0.0f32; h * L * L];
        let mut o = 0;
        while o + BLOCK <= h {
            self.encode_block::<BLOCK>(o, &split, &mut hid);
            o += BLOCK;
        }
        while o < h {
            self.encode_block::<1>(o, &split, &mut hid);
            o += 1;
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

    /// Hidden channels `o0..o0 + B` of the encoder's first convolution, after its ReLU.
    #[inline(always)]
    fn encode_block<const B: usize>(&self, o0: usize, split: &[f32], hid: &mut [f32]) {
        for y in 0..L {
            let mut acc = [[0.0f32; L]; B];
            for (b, a) in acc.iter_mut().enumerate() {
                *a = [self.e0_b[o0 + b]; L];
            }
            for c in 0..2 {
                for ky in 0..4 {
                    for kx in 0..4 {
                        let row = &split[split_at(c, 2 * y + ky, kx % 2) + kx / 2..][..L];
                        let tap = (c * 4 + ky) * 4 + kx;
                        for (b, a) in acc.iter_mut().enumerate() {
                            let w = self.e0_w[(o0 + b) * TAPS + tap];
                            for (v, &x) in a.iter_mut().zip(row) {
                                *v += w * x;
                            }
                        }
                    }
                }
            }
            for (b, a) in acc.iter().enumerate() {
                for (dst, &v) in hid[((o0 + b) * L + y) * L..][..L].iter_mut().zip(a) {
                    *dst = v.max(0.0);
                }
            }
        }
    }

    /// Feature (128 values) to grid `[2, 16, 16]`: the transposed
    /// convolution's 32 taps per input pixel as products over rows of 8
    /// ([`BLOCK`] taps together), then each output row gathered from the two
    /// input rows, and the two taps per column, that reach it.
    pub fn decode(&self, feature: &[f32]) -> Vec<f32> {
        let h = self.h;
        let (f0, f1) = feature[..2 * L * L].split_at(L * L);
        let mut hid = vec![0.0f32; h * L * L];
        for (c, dst) in hid.chunks_exact_mut(L * L).enumerate() {
            let (a0, a1, b) = (self.d0_w[c], self.d0_w[h + c], self.d0_b[c]);
            for ((v, &x0), &x1) in dst.iter_mut().zip(f0).zip(f1) {
                *v = (b + a0 * x0 + a1 * x1).max(0.0);
            }
        }
        // taps[j][y][x] = sum_c w[c][j] hid[c][y][x]: what input pixel (y, x)
        // adds through kernel entry j = (o, ky, kx).
        let mut taps = [0.0f32; TAPS * L * L];
        for j0 in (0..TAPS).step_by(BLOCK) {
            for y in 0..L {
                let mut acc = [[0.0f32; L]; BLOCK];
                for c in 0..h {
                    let row = &hid[(c * L + y) * L..][..L];
                    let w = &self.d2_w[c * TAPS + j0..][..BLOCK];
                    for (a, &wj) in acc.iter_mut().zip(w) {
                        for (v, &x) in a.iter_mut().zip(row) {
                            *v += wj * x;
                        }
                    }
                }
                for (b, a) in acc.iter().enumerate() {
                    taps[((j0 + b) * L + y) * L..][..L].copy_from_slice(a);
                }
            }
        }
        let tap_row = |o: usize, ky: usize, kx: usize, y: usize| -> &[f32] {
            &taps[(((o * 4 + ky) * 4 + kx) * L + y) * L..][..L]
        };
        let mut grid = vec![0.0f32; GRID_LEN];
        for o in 0..2 {
            for oy in 0..S {
                // Input pixel (y, x) lands at (2y + ky - 1, 2x + kx - 1): row
                // oy = 2m takes (y, ky) = (m, 1) and (m - 1, 3); oy = 2m + 1
                // takes (m + 1, 0) and (m, 2). Columns likewise.
                let m = oy / 2;
                let rows: [Option<(usize, usize)>; 2] = if oy % 2 == 0 {
                    [Some((m, 1)), m.checked_sub(1).map(|y| (y, 3))]
                } else {
                    [(m + 1 < L).then_some((m + 1, 0)), Some((m, 2))]
                };
                let mut even = [self.d2_b[o]; L];
                let mut odd = [self.d2_b[o]; L];
                for (y, ky) in rows.into_iter().flatten() {
                    let (t0, t1, t2, t3) = (
                        tap_row(o, ky, 0, y),
                        tap_row(o, ky, 1, y),
                        tap_row(o, ky, 2, y),
                        tap_row(o, ky, 3, y),
                    );
                    for n in 0..L {
                        // Column 2n takes (x, kx) = (n, 1) and (n - 1, 3);
                        // column 2n + 1 takes (n + 1, 0) and (n, 2).
                        even[n] += t1[n];
                        odd[n] += t2[n];
                    }
                    for n in 1..L {
                        even[n] += t3[n - 1];
                        odd[n - 1] += t0[n];
                    }
                }
                let dst = &mut grid[(o * S + oy) * S..][..S];
                for n in 0..L {
                    dst[2 * n] = even[n].max(0.0);
                    dst[2 * n + 1] = odd[n].max(0.0);
                }
            }
        }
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
