//! Small dense solvers on fixed 6x6 storage using only the leading n x n block: no allocation.

use nalgebra::{SMatrix, SymmetricEigen};

use super::MAX_TUBES;

pub(crate) type Mat = [[f64; MAX_TUBES]; MAX_TUBES];
pub(crate) type Vect = [f64; MAX_TUBES];

/// Solves `a x = b` for a symmetric positive definite `a` (leading n x n of N x N); `None` if
/// not positive definite.
pub(crate) fn cholesky_solve<const N: usize>(
    a: &[[f64; N]; N],
    n: usize,
    b: &[f64; N],
) -> Option<[f64; N]> {
    let mut l = [[0.0; N]; N];
    for i in 0..n {
        for j in 0..=i {
            let mut s = a[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if i == j {
                if s <= 0.0 || !s.is_finite() {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut y = [0.0; N];
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i][k] * y[k];
        }
        y[i] = s / l[i][i];
    }
    let mut x = [0.0; N];
    for i in (0..n).rev() {
        let mut s = y[i];
        for k in i + 1..n {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    Some(x)
}

/// Gaussian elimination with partial pivoting for a general square system of size `n <= N`,
/// solving for several right-hand sides at once (columns of `b`, `cols` of them).
pub(crate) fn lu_solve<const N: usize, const C: usize>(
    a: &[[f64; N]; N],
    n: usize,
    b: &[[f64; C]; N],
    cols: usize,
) -> Option<[[f64; C]; N]> {
    let mut a = *a;
    let mut b = *b;
    for k in 0..n {
        let mut p = k;
        for r in k + 1..n {
            if a[r][k].abs() > a[p][k].abs() {
                p = r;
            }
        }
        if a[p][k] == 0.0 || !a[p][k].is_finite() {
            return None;
        }
        a.swap(k, p);
        b.swap(k, p);
        for r in k + 1..n {
            let f = a[r][k] / a[k][k];
            if f != 0.0 {
                for c in k..n {
                    a[r][c] -= f * a[k][c];
                }
                for c in 0..cols {
                    b[r][c] -= f * b[k][c];
                }
            }
        }
    }
    let mut x = [[0.0; C]; N];
    for c in 0..cols {
        for i in (0..n).rev() {
            let mut s = b[i][c];
            for k in i + 1..n {
                s -= a[i][k] * x[k][c];
            }
            x[i][c] = s / a[i][i];
        }
    }
    Some(x)
}

macro_rules! min_eig_of {
    ($h:expr, $n:literal) => {{
        let m = SMatrix::<f64, $n, $n>::from_fn(|i, k| $h[i][k]);
        SymmetricEigen::new(m).eigenvalues.min()
    }};
}

/// Smallest eigenvalue of a symmetric 3 x 3 block: the trigonometric solution of the
/// characteristic cubic, polished by Newton steps on `det(A - lambda I)`.
fn min_eigenvalue_3(h: &Mat) -> f64 {
    let (a, b, c) = (h[0][0], h[1][1], h[2][2]);
    let (d, e, f) = (h[0][1], h[0][2], h[1][2]);
    let off = d * d + e * e + f * f;
    let q = (a + b + c) / 3.0;
    let p2 = (a - q).powi(2) + (b - q).powi(2) + (c - q).powi(2) + 2.0 * off;
    if p2 <= 0.0 {
        return q;
    }
    let p = (p2 / 6.0).sqrt();
    let (ba, bb, bc) = ((a - q) / p, (b - q) / p, (c - q) / p);
    let (bd, be, bf) = (d / p, e / p, f / p);
    let det_b = ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be);
    let phi = (0.5 * det_b).clamp(-1.0, 1.0).acos() / 3.0;
    let mut lambda = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    for _ in 0..2 {
        let (x, y, z) = (a - lambda, b - lambda, c - lambda);
        let det = x * (y * z - f * f) - d * (d * z - f * e) + e * (d * f - y * e);
        // d/dlambda det(A - lambda I) = -(sum of the principal 2x2 minors).
        let slope = -((y * z - f * f) + (x * z - e * e) + (x * y - d * d));
        if slope.abs() > 1e-300 {
            let next = lambda - det / slope;
            if (next - lambda).abs() < 1e-6 * p {
                lambda = next;
            }
        }
    }
    lambda
}

/// Smallest eigenvalue of the symmetric leading n x n block.
pub(crate) fn min_eigenvalue(h: &Mat, n: usize) -> f64 {
    match n {
        0 => f64::INFINITY,
        1 => h[0][0],
        2 => {
            let (a, b, c) = (h[0][0], h[0][1], h[1][1]);
            let mean = 0.5 * (a + c);
            let r = (0.25 * (a - c) * (a - c) + b * b).sqrt();
            mean - r
        }
        3 => min_eigenvalue_3(h),
        4 => min_eig_of!(h, 4),
        5 => min_eig_of!(h, 5),
        _ => min_eig_of!(h, 6),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solvers_agree_on_a_spd_system() {
        let mut a = [[0.0; MAX_TUBES]; MAX_TUBES];
        let n = 4;
        for i in 0..n {
            for k in 0..n {
                a[i][k] = 1.0 / (1.0 + i as f64 + k as f64);
            }
            a[i][i] += 2.0;
        }
        let b = [1.0, -2.0, 0.5, 3.0, 0.0, 0.0];
        let x = cholesky_solve(&a, n, &b).unwrap();
        let bm: [[f64; 1]; MAX_TUBES] = std::array::from_fn(|i| [b[i]]);
        let y = lu_solve(&a, n, &bm, 1).unwrap();
        for i in 0..n {
            let r: f64 = (0..n).map(|k| a[i][k] * x[k]).sum::<f64>() - b[i];
            assert!(r.abs() < 1e-12);
            assert!((x[i] - y[i][0]).abs() < 1e-12);
        }
        let mut neg = a;
        neg[0][0] = -5.0;
        assert!(cholesky_solve(&neg, n, &b).is_none());
    }

    #[test]
    fn closed_form_3x3_matches_the_symmetric_eigen_solver() {
        let mut state = 7u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for k in 0..500 {
            let mut a = [[0.0; MAX_TUBES]; MAX_TUBES];
            for i in 0..3 {
                for j in 0..=i {
                    let v = 20.0 * next();
                    a[i][j] = v;
                    a[j][i] = v;
                }
            }
            if k % 5 == 0 {
                a[0][1] = 0.0; // near-degenerate cases too
                a[1][0] = 0.0;
                a[1][1] = a[0][0];
            }
            let reference = min_eig_of!(a, 3);
            let fast = min_eigenvalue_3(&a);
            assert!(
                (reference - fast).abs() < 1e-9 * (1.0 + reference.abs()),
                "{reference} vs {fast}"
            );
        }
    }

    #[test]
    fn min_eigenvalue_of_diagonal_blocks() {
        for n in 1..=6 {
            let mut a = [[0.0; MAX_TUBES]; MAX_TUBES];
            for i in 0..n {
                a[i][i] = 10.0 - i as f64;
            }
            a[MAX_TUBES - 1][MAX_TUBES - 1] = if n < MAX_TUBES { -100.0 } else { 4.0 };
            let expect = if n == MAX_TUBES { 4.0 } else { 11.0 - n as f64 };
            assert!((min_eigenvalue(&a, n) - expect).abs() < 1e-12, "n = {n}");
        }
    }
}
