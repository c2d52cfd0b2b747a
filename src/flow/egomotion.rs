//! FPL's ego-motion feature from optical flow (docs/fpl.md, "Ego-motion"):
//! the mean flow (dx, dy) in each cell of a 4x3 grid over the whole frame,
//! 24 numbers per frame pair. The camera's own motion moves the whole
//! image, pedestrians only a small part of it, so the cell means describe
//! the ego-motion coarsely, as FPL's `gridflow_24` feature does.
//!
//! Cells are row-major (top row first, left to right) and each holds
//! (dx, dy): index `2 * (row * GRID_COLS + col) + {0: dx, 1: dy}`, so the
//! even indices are horizontal, which a horizontal flip negates.

use crate::error::{Error, Result};
use crate::tensor::Tensor;

pub const GRID_COLS: usize = 4;
pub const GRID_ROWS: usize = 3;
/// Numbers per frame pair: a (dx, dy) mean per cell.
pub const EGO_DIM: usize = 2 * GRID_COLS * GRID_ROWS;
// FPL's ego stream is this feature.
const _: () = assert!(EGO_DIM == crate::models::fpl::EGO_DIM);

/// The column names of the feature, in order (`r0c0_dx`, `r0c0_dy`, ...).
pub fn ego_columns() -> Vec<String> {
    let mut names = Vec::with_capacity(EGO_DIM);
    for r in 0..GRID_ROWS {
        for c in 0..GRID_COLS {
            for axis in ["dx", "dy"] {
                names.push(format!("r{r}c{c}_{axis}"));
            }
        }
    }
    names
}

/// The cell means of a planar flow `[2, H, W]` (u plane, then v). Cell
/// (r, c) covers rows `r*H/3 .. (r+1)*H/3` and columns `c*W/4 .. (c+1)*W/4`
/// (integer division, so the cells tile the frame exactly).
pub fn grid_flow(flow: &Tensor) -> Result<[f32; EGO_DIM]> {
    let &[2, h, w] = flow.shape() else {
        return Err(Error::Invalid(format!(
            "grid flow: the flow is {:?}, not [2, H, W]",
            flow.shape()
        )));
    };
    if h < GRID_ROWS || w < GRID_COLS {
        return Err(Error::Invalid(format!(
            "grid flow: a {w}x{h} flow has fewer pixels than the {GRID_COLS}x{GRID_ROWS} grid"
        )));
    }
    let d = flow.data();
    let mut out = [0f32; EGO_DIM];
    for r in 0..GRID_ROWS {
        let (y0, y1) = (r * h / GRID_ROWS, (r + 1) * h / GRID_ROWS);
        for c in 0..GRID_COLS {
            let (x0, x1) = (c * w / GRID_COLS, (c + 1) * w / GRID_COLS);
            let mut sum = [0f64; 2];
            for (plane, s) in sum.iter_mut().enumerate() {
                for y in y0..y1 {
                    let row = &d[(plane * h + y) * w..][x0..x1];
                    *s += row.iter().map(|&v| v as f64).sum::<f64>();
                }
            }
            let n = ((y1 - y0) * (x1 - x0)) as f64;
            let i = 2 * (r * GRID_COLS + c);
            out[i] = (sum[0] / n) as f32;
            out[i + 1] = (sum[1] / n) as f32;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_cell_is_the_mean_of_its_own_pixels() {
        // 9x7: neither side a multiple of the grid, so cells differ in size.
        let (h, w) = (7, 9);
        let flow = Tensor::from_fn(&[2, h, w], |i| {
            let (p, y, x) = (i / (h * w), (i / w) % h, i % w);
            // u marks the cell's column, v its row, plus a pixel-dependent
            // part that averages differently in every cell.
            let (c, r) = (x * GRID_COLS / w, y * GRID_ROWS / h);
            if p == 0 {
                10.0 * c as f32 + 0.01 * (x + y) as f32
            } else {
                -10.0 * r as f32 - 0.01 * (x * y) as f32
            }
        });
        let g = grid_flow(&flow).unwrap();
        for r in 0..GRID_ROWS {
            for c in 0..GRID_COLS {
                let (ys, xs) = (r * h / 3..(r + 1) * h / 3, c * w / 4..(c + 1) * w / 4);
                let (mut su, mut sv, mut n) = (0.0, 0.0, 0.0);
                for y in ys.clone() {
                    for x in xs.clone() {
                        su += flow.data()[y * w + x] as f64;
                        sv += flow.data()[h * w + y * w + x] as f64;
                        n += 1.0;
                    }
                }
                let i = 2 * (r * GRID_COLS + c);
                assert!((g[i] as f64 - su / n).abs() < 1e-5, "cell {r},{c} dx");
                assert!((g[i + 1] as f64 - sv / n).abs() < 1e-5, "cell {r},{c} dy");
            }
        }
        assert_eq!(ego_columns()[2], "r0c1_dx");
        assert_eq!(ego_columns().len(), EGO_DIM);
    }

    #[test]
    fn a_flow_that_is_not_planar_is_an_error() {
        assert!(grid_flow(&Tensor::zeros(&[3, 8, 8])).is_err());
        assert!(grid_flow(&Tensor::zeros(&[2, 2, 8])).is_err());
    }
}
