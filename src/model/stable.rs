//! Keeping K's rollouts bounded: the eigenvalues of K outside a circle are
//! moved onto it through the real Schur form `K = Q T Q^T`. Q is orthogonal,
//! so this stays well conditioned for K near the identity (where eigenvectors
//! are not); every other eigenvalue, and the coupling between modes above T's
//! diagonal, stays as it was. A switch beyond the paper (`koopman_max_radius`).

use nalgebra::DMatrix;

/// K with every eigenvalue of modulus above `max_radius` moved onto the
/// circle of that radius (a real eigenvalue keeps its sign, a complex pair
/// its angle), and how many eigenvalues moved; `None` when neither the Schur
/// form nor the eigendecomposition converged.
pub fn project_radius(k: &DMatrix<f64>, max_radius: f64) -> Option<(DMatrix<f64>, usize)> {
    let n = k.nrows();
    let Some(schur) = nalgebra::linalg::Schur::try_new(k.clone(), f64::EPSILON, 200 * n.max(1))
    else {
        return project_by_eigenvectors(k, max_radius);
    };
    let (mut q, mut t) = schur.unpack();
    let mut moved = 0;
    let mut i = 0;
    while i < n {
        if i + 1 < n && t[(i + 1, i)] != 0.0 {
            let (a, b, c, d) = (t[(i, i)], t[(i, i + 1)], t[(i + 1, i)], t[(i + 1, i + 1)]);
            let disc = (a - d) * (a - d) + 4.0 * b * c;
            if disc < 0.0 {
                // A complex pair of modulus sqrt(det): scaling the block scales both.
                let modulus = (a * d - b * c).sqrt();
                if modulus > max_radius {
                    let f = max_radius / modulus;
                    for (r, col) in [(i, i), (i, i + 1), (i + 1, i), (i + 1, i + 1)] {
                        t[(r, col)] *= f;
                    }
                    moved += 2;
                }
                i += 2;
                continue;
            }
            // Two real eigenvalues in one block: rotate it triangular first.
            triangularize(&mut q, &mut t, i, 0.5 * (a + d + disc.sqrt()));
        }
        if t[(i, i)].abs() > max_radius {
            t[(i, i)] = max_radius.copysign(t[(i, i)]);
            moved += 1;
        }
        i += 1;
    }
    Some((&q * t * q.transpose(), moved))
}

/// The same through the eigendecomposition `K = V L V^-1` (faer's, which
/// converges where nalgebra's Schur iteration can cycle): each eigenvalue
/// outside the circle is moved by a rank-one change `(l' - l) v w^H`, `w^H`
/// its row of `V^-1`, and conjugate pairs together keep K real.
pub fn project_by_eigenvectors(k: &DMatrix<f64>, max_radius: f64) -> Option<(DMatrix<f64>, usize)> {
    use faer::linalg::solvers::DenseSolveCore;
    let n = k.nrows();
    let m = faer::Mat::<f64>::from_fn(n, n, |i, j| k[(i, j)]);
    let evd = m.eigen().ok()?;
    let (v, l) = (evd.U(), evd.S().column_vector());
    let w = v.partial_piv_lu().inverse();
    let mut out = k.clone();
    let mut moved = 0;
    for i in 0..n {
        let modulus = l[i].norm();
        if modulus <= max_radius {
            continue;
        }
        let delta = l[i] * (max_radius / modulus) - l[i];
        for a in 0..n {
            let dv = delta * v[(a, i)];
            for b in 0..n {
                out[(a, b)] += (dv * w[(i, b)]).re;
            }
        }
        moved += 1;
    }
    out.iter().all(|x| x.is_finite()).then_some((out, moved))
}

/// Rotates the 2 x 2 block of T at `i` (with real eigenvalue `lambda`) upper
/// triangular with a Givens rotation G: `T <- G^T T G`, `Q <- Q G`.
fn triangularize(q: &mut DMatrix<f64>, t: &mut DMatrix<f64>, i: usize, lambda: f64) {
    let (a, b, c, d) = (t[(i, i)], t[(i, i + 1)], t[(i + 1, i)], t[(i + 1, i + 1)]);
    // An eigenvector for lambda, from whichever row of (B - lambda I) is larger.
    let (x, y) = if (a - lambda).abs() + b.abs() >= c.abs() + (d - lambda).abs() {
        (b, lambda - a)
    } else {
        (lambda - d, c)
    };
    let norm = x.hypot(y);
    if norm == 0.0 {
        return;
    }
    let (cs, sn) = (x / norm, y / norm);
    let n = t.nrows();
    for col in 0..n {
        let (u, v) = (t[(i, col)], t[(i + 1, col)]);
        t[(i, col)] = cs * u + sn * v;
        t[(i + 1, col)] = -sn * u + cs * v;
    }
    for m in [&mut *t, &mut *q] {
        for row in 0..n {
            let (u, v) = (m[(row, i)], m[(row, i + 1)]);
            m[(row, i)] = cs * u + sn * v;
            m[(row, i + 1)] = -sn * u + cs * v;
        }
    }
    t[(i + 1, i)] = 0.0;
}
