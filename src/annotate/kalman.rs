//! DeepSORT's constant-velocity Kalman filter in image space.
//!
//! State (8-D): box centre `cx, cy`, aspect ratio `a = w/h`, height `h`, and
//! their velocities, in pixels (and 1/frame). Measurement (4-D): `cx, cy, a, h`.
//! One predict step is one frame. Process and measurement noise standard
//! deviations are proportional to the current height (a pedestrian close to
//! the camera moves more pixels per frame), with DeepSORT's weights 1/20 for
//! position and 1/160 for velocity; the aspect ratio gets fixed small noise.

// Small fixed-size matrix code reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

/// Squared-Mahalanobis gate: the chi-square 0.95 quantile by degrees of
/// freedom (index = dof, 1..=9), as DeepSORT uses to reject unlikely matches.
pub const CHI2INV95: [f64; 10] = [
    f64::NAN,
    3.8415,
    5.9915,
    7.8147,
    9.4877,
    11.070,
    12.592,
    14.067,
    15.507,
    16.919,
];

const STD_WEIGHT_POSITION: f64 = 1.0 / 20.0;
const STD_WEIGHT_VELOCITY: f64 = 1.0 / 160.0;

pub type Vec4 = [f64; 4];
pub type Vec8 = [f64; 8];
pub type Mat4 = [[f64; 4]; 4];
pub type Mat8 = [[f64; 8]; 8];

/// Filter state: mean and covariance.
#[derive(Clone, Debug, PartialEq)]
pub struct Gaussian {
    pub mean: Vec8,
    pub cov: Mat8,
}

/// Converts a `[x, y, w, h]` (top-left) box to the measurement `[cx, cy, a, h]`.
pub fn tlwh_to_xyah(b: [f64; 4]) -> Vec4 {
    [b[0] + b[2] / 2.0, b[1] + b[3] / 2.0, b[2] / b[3], b[3]]
}

/// Converts `[cx, cy, a, h]` back to `[x, y, w, h]`.
pub fn xyah_to_tlwh(m: &[f64]) -> [f64; 4] {
    let w = m[2] * m[3];
    [m[0] - w / 2.0, m[1] - m[3] / 2.0, w, m[3]]
}

fn diag8(d: &Vec8) -> Mat8 {
    let mut m = [[0.0; 8]; 8];
    for i in 0..8 {
        m[i][i] = d[i] * d[i];
    }
    m
}

/// Starts a track from an unassociated measurement: zero velocity, with
/// uncertainty scaled by the measured height.
pub fn initiate(z: Vec4) -> Gaussian {
    let h = z[3];
    let p = STD_WEIGHT_POSITION * h;
    let v = STD_WEIGHT_VELOCITY * h;
    let std = [
        2.0 * p,
        2.0 * p,
        1e-2,
        2.0 * p,
        10.0 * v,
        10.0 * v,
        1e-5,
        10.0 * v,
    ];
    let mut mean = [0.0; 8];
    mean[..4].copy_from_slice(&z);
    Gaussian {
        mean,
        cov: diag8(&std),
    }
}

/// One frame ahead: `x = F x`, `P = F P F^T + Q`, F the constant-velocity model.
pub fn predict(g: &Gaussian) -> Gaussian {
    let h = g.mean[3];
    let p = STD_WEIGHT_POSITION * h;
    let v = STD_WEIGHT_VELOCITY * h;
    let q = diag8(&[p, p, 1e-2, p, v, v, 1e-5, v]);
    let mut mean = g.mean;
    for i in 0..4 {
        mean[i] += g.mean[i + 4];
    }
    // F = [[I, I], [0, I]]: (F P)[i] = P[i] + P[i+4] for i < 4, then the same on columns.
    let mut fp = g.cov;
    for i in 0..4 {
        for j in 0..8 {
            fp[i][j] += g.cov[i + 4][j];
        }
    }
    let mut cov = fp;
    for row in cov.iter_mut() {
        for j in 0..4 {
            row[j] += row[j + 4];
        }
    }
    for i in 0..8 {
        for j in 0..8 {
            cov[i][j] += q[i][j];
        }
    }
    Gaussian { mean, cov }
}

/// The state in measurement space: mean `H x` and covariance `H P H^T + R`.
pub fn project(g: &Gaussian) -> (Vec4, Mat4) {
    let h = g.mean[3];
    let p = STD_WEIGHT_POSITION * h;
    let r = [p, p, 1e-1, p];
    let mut mean = [0.0; 4];
    mean.copy_from_slice(&g.mean[..4]);
    let mut cov = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            cov[i][j] = g.cov[i][j];
        }
        cov[i][i] += r[i] * r[i];
    }
    (mean, cov)
}

/// Lower Cholesky factor of a symmetric positive definite 4x4 matrix; None
/// when it is not (a degenerate state, treated by callers as "no match").
pub fn cholesky4(a: &Mat4) -> Option<Mat4> {
    let mut l = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..=i {
            let mut s = a[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if i == j {
                if !(s.is_finite() && s > 0.0) {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    Some(l)
}

/// Solves `L y = b` for lower-triangular L.
fn forward_sub(l: &Mat4, b: &Vec4) -> Vec4 {
    let mut y = [0.0; 4];
    for i in 0..4 {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i][k] * y[k];
        }
        y[i] = s / l[i][i];
    }
    y
}

/// Solves `L^T x = y` for lower-triangular L.
fn backward_sub(l: &Mat4, y: &Vec4) -> Vec4 {
    let mut x = [0.0; 4];
    for i in (0..4).rev() {
        let mut s = y[i];
        for k in i + 1..4 {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    x
}

/// Corrects the (predicted) state with measurement `z`. Returns None when the
/// innovation covariance is not positive definite, which only degenerate
/// inputs (zero or non-finite height) produce.
pub fn update(g: &Gaussian, z: Vec4) -> Option<Gaussian> {
    let (pm, s) = project(g);
    let l = cholesky4(&s)?;
    // Gain K = P H^T S^-1 (8x4); row i of K solves S k_i = (P H^T)_i since S is symmetric.
    let mut k = [[0.0; 4]; 8];
    for (i, ki) in k.iter_mut().enumerate() {
        let mut pht = [0.0; 4];
        pht.copy_from_slice(&g.cov[i][..4]);
        *ki = backward_sub(&l, &forward_sub(&l, &pht));
    }
    let innov = [z[0] - pm[0], z[1] - pm[1], z[2] - pm[2], z[3] - pm[3]];
    let mut mean = g.mean;
    for i in 0..8 {
        for j in 0..4 {
            mean[i] += k[i][j] * innov[j];
        }
    }
    // P - K S K^T, and K S = P H^T, so K S K^T = (P H^T) K^T.
    let mut cov = g.cov;
    for i in 0..8 {
        for j in 0..8 {
            let mut s = 0.0;
            for m in 0..4 {
                s += g.cov[i][m] * k[j][m];
            }
            cov[i][j] -= s;
        }
    }
    // Keep P symmetric against rounding drift.
    for i in 0..8 {
        for j in i + 1..8 {
            let v = 0.5 * (cov[i][j] + cov[j][i]);
            cov[i][j] = v;
            cov[j][i] = v;
        }
    }
    Some(Gaussian { mean, cov })
}

/// Squared Mahalanobis distance between the state and each measurement, with
/// the projected covariance; `only_position` uses `cx, cy` alone (2 dof).
/// Infinite where the covariance is degenerate.
pub fn gating_distance(g: &Gaussian, zs: &[Vec4], only_position: bool) -> Vec<f64> {
    let (pm, mut s) = project(g);
    if only_position {
        for (i, row) in s.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                if i >= 2 || j >= 2 {
                    *v = if i == j { 1.0 } else { 0.0 };
                }
            }
        }
    }
    let Some(l) = cholesky4(&s) else {
        return vec![f64::INFINITY; zs.len()];
    };
    zs.iter()
        .map(|z| {
            let mut d = [z[0] - pm[0], z[1] - pm[1], z[2] - pm[2], z[3] - pm[3]];
            if only_position {
                d[2] = 0.0;
                d[3] = 0.0;
            }
            let y = forward_sub(&l, &d);
            let m = y.iter().map(|v| v * v).sum::<f64>();
            if m.is_finite() {
                m
            } else {
                f64::INFINITY
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn update_pulls_towards_measurement_and_shrinks_covariance() {
        let g = predict(&initiate([100.0, 200.0, 0.4, 80.0]));
        let u = update(&g, [104.0, 200.0, 0.4, 80.0]).unwrap();
        assert!(u.mean[0] > 100.0 && u.mean[0] < 104.0);
        assert!(u.cov[0][0] < g.cov[0][0]);
        let d = gating_distance(&u, &[[104.0, 200.0, 0.4, 80.0]], false);
        assert!(d[0] < CHI2INV95[4]);
    }

    #[test]
    fn cholesky_rejects_non_positive() {
        let mut a = [[0.0; 4]; 4];
        a[0][0] = -1.0;
        assert!(cholesky4(&a).is_none());
    }
}
