//! Non-maximum suppression as torchvision's `nms` and `batched_nms`: boxes
//! `[N, 4]` (`x1, y1, x2, y2`), visited by decreasing score (a stable sort,
//! so ties keep index order); a box is dropped when its IoU with a kept,
//! higher-scoring one exceeds the threshold. IoU is computed in f32 as
//! torchvision's kernels do: areas `(x2 - x1) * (y2 - y1)`, intersection
//! clamped at 0, `inter / (area_i + area_j - inter)`.
//!
//! The GPU path (shaders/nms.wgsl) is torchvision's CUDA scheme: after the
//! CPU sorts by score, a kernel writes the suppression bitmask `[N,
//! ceil(N / 32)]` (bit `j` of row `i` set where `j > i` and IoU > threshold),
//! and the CPU sweeps it in order.

use crate::engine::{Gpu, GpuTensor, Kernel, Shader};
use crate::error::{Error, Result};
use crate::ops::dispatch_linear;
use crate::tensor::Tensor;

pub const SHADER: Shader = Shader::new("nms.wgsl", include_str!("../../../shaders/nms.wgsl"));
/// NMS suppression bitmask of score-sorted boxes.
pub const NMS_MASK: Kernel = Kernel::new(&SHADER, "nms_mask");
/// Every kernel above, for `ops::all_kernels`.
pub const KERNELS: &[Kernel] = &[NMS_MASK];

fn check(op: &'static str, boxes: &Tensor, scores: &[f32], iou: f32) -> Result<usize> {
    let n = match boxes.shape() {
        [n, 4] => *n,
        s => {
            return Err(Error::op(
                op,
                format!("boxes of shape {s:?}, expected [N, 4]"),
            ))
        }
    };
    if scores.len() != n {
        return Err(Error::op(
            op,
            format!("{} scores for {n} boxes", scores.len()),
        ));
    }
    if let Some(i) = scores.iter().position(|s| s.is_nan()) {
        return Err(Error::op(op, format!("score {i} is NaN")));
    }
    if let Some(i) = boxes.first_non_finite() {
        return Err(Error::op(op, format!("box {} is not finite", i / 4)));
    }
    if iou.is_nan() {
        return Err(Error::op(op, "the IoU threshold is NaN"));
    }
    Ok(n)
}

/// Indices by decreasing score; equal scores keep index order
/// (`scores.sort(stable=True, descending=True)`).
pub fn order_by_score(scores: &[f32]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    order
}

/// Whether IoU(a, b) > `thr`, in torchvision's f32 arithmetic (`a` is the
/// higher-ranked box).
pub fn iou_exceeds(a: &[f32], b: &[f32], thr: f32) -> bool {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let area_a = (a[2] - a[0]) * (a[3] - a[1]);
    let area_b = (b[2] - b[0]) * (b[3] - b[1]);
    inter / (area_a + area_b - inter) > thr
}

/// CPU reference: the kept indices, by decreasing score (torchvision's
/// CPU `nms` loop).
pub fn nms(boxes: &Tensor, scores: &[f32], iou_threshold: f32) -> Result<Vec<usize>> {
    check("nms", boxes, scores, iou_threshold)?;
    let b = boxes.data();
    let row = |i: usize| &b[i * 4..i * 4 + 4];
    let order = order_by_score(scores);
    let mut suppressed = vec![false; order.len()];
    let mut keep = Vec::new();
    for (pi, &i) in order.iter().enumerate() {
        if suppressed[i] {
            continue;
        }
        keep.push(i);
        for &j in &order[pi + 1..] {
            if !suppressed[j] && iou_exceeds(row(i), row(j), iou_threshold) {
                suppressed[j] = true;
            }
        }
    }
    Ok(keep)
}

/// `boxes` shifted by `idx * (max coordinate + 1)`, so that boxes of
/// different categories never overlap (torchvision's coordinate trick).
fn offset_by_category(boxes: &Tensor, idxs: &[usize]) -> Result<Tensor> {
    let max = boxes
        .data()
        .iter()
        .copied()
        .fold(f32::NEG_INFINITY, f32::max);
    let mut shifted = boxes.clone();
    for (r, &c) in shifted.data_mut().chunks_mut(4).zip(idxs) {
        let off = c as f32 * (max + 1.0);
        r.iter_mut().for_each(|v| *v += off);
    }
    Ok(shifted)
}

fn check_idxs(op: &'static str, idxs: &[usize], n: usize) -> Result<()> {
    if idxs.len() != n {
        return Err(Error::op(
            op,
            format!("{} category indices for {n} boxes", idxs.len()),
        ));
    }
    Ok(())
}

/// `batched_nms` with the coordinate-offset trick (what torchvision does
/// for up to 1000 boxes on the CPU and 5000 on CUDA): NMS within each
/// category `idxs[i]`, kept indices by decreasing score.
pub fn batched_nms(
    boxes: &Tensor,
    scores: &[f32],
    idxs: &[usize],
    iou_threshold: f32,
) -> Result<Vec<usize>> {
    per_category(boxes, scores, idxs, iou_threshold, |shifted| {
        nms(shifted, scores, iou_threshold)
    })
}

/// Check the `batched_nms` inputs, then `nms` (on the host or the device)
/// over the boxes shifted apart by category.
fn per_category(
    boxes: &Tensor,
    scores: &[f32],
    idxs: &[usize],
    iou_threshold: f32,
    nms: impl FnOnce(&Tensor) -> Result<Vec<usize>>,
) -> Result<Vec<usize>> {
    let n = check("batched_nms", boxes, scores, iou_threshold)?;
    check_idxs("batched_nms", idxs, n)?;
    if n == 0 {
        return Ok(Vec::new());
    }
    nms(&offset_by_category(boxes, idxs)?)
}

/// `batched_nms` the other way (`_batched_nms_vanilla`, torchvision's
/// choice for more boxes): `nms` per category on the unshifted boxes, the
/// union sorted by decreasing score (stable). The kept set equals the
/// trick's up to the rounding the offset adds.
pub fn batched_nms_per_category(
    boxes: &Tensor,
    scores: &[f32],
    idxs: &[usize],
    iou_threshold: f32,
) -> Result<Vec<usize>> {
    let n = check("batched_nms", boxes, scores, iou_threshold)?;
    check_idxs("batched_nms", idxs, n)?;
    let mut cats: Vec<usize> = idxs.to_vec();
    cats.sort_unstable();
    cats.dedup();
    let mut kept = vec![false; n];
    for c in cats {
        let members: Vec<usize> = (0..n).filter(|&i| idxs[i] == c).collect();
        let sub: Vec<f32> = members
            .iter()
            .flat_map(|&i| boxes.data()[i * 4..i * 4 + 4].to_vec())
            .collect();
        let sub_scores: Vec<f32> = members.iter().map(|&i| scores[i]).collect();
        let sub = Tensor::new(vec![members.len(), 4], sub)?;
        for k in nms(&sub, &sub_scores, iou_threshold)? {
            kept[members[k]] = true;
        }
    }
    Ok(order_by_score(scores)
        .into_iter()
        .filter(|&i| kept[i])
        .collect())
}

/// Words per row of the suppression mask of `n` boxes.
pub fn mask_words(n: usize) -> usize {
    n.div_ceil(32)
}

/// CPU reference of the mask kernel: for boxes already in score order,
/// `[n * mask_words(n)]` words, bit `j % 32` of word `i * words + j / 32`
/// set where `j > i` and IoU(i, j) > `thr`.
pub fn nms_mask_ref(sorted: &Tensor, thr: f32) -> Vec<u32> {
    let n = sorted.shape()[0];
    let words = mask_words(n);
    let b = sorted.data();
    let row = |i: usize| &b[i * 4..i * 4 + 4];
    let mut mask = vec![0u32; n * words];
    for i in 0..n {
        for j in i + 1..n {
            if iou_exceeds(row(i), row(j), thr) {
                mask[i * words + j / 32] |= 1 << (j % 32);
            }
        }
    }
    mask
}

/// The serial sweep over a mask: positions (in the sorted order) kept.
pub fn sweep_mask(mask: &[u32], n: usize) -> Vec<usize> {
    let words = mask_words(n);
    let mut removed = vec![0u32; words];
    let mut keep = Vec::new();
    for i in 0..n {
        if removed[i / 32] & (1 << (i % 32)) != 0 {
            continue;
        }
        keep.push(i);
        for (r, m) in removed.iter_mut().zip(&mask[i * words..(i + 1) * words]) {
            *r |= m;
        }
    }
    keep
}

/// Mirrors `NmsParams` in shaders/nms.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct NmsParams {
    pub n: u32,
    pub words: u32,
    pub iou_threshold: f32,
    pub _pad0: u32,
}

/// The suppression mask of `sorted` (boxes on the device, in score order)
/// as u32 words held in an f32 tensor `[n, mask_words(n)]`; read it back
/// with `f32::to_bits`.
pub fn nms_mask(pass: &mut crate::engine::Pass, sorted: &GpuTensor, thr: f32) -> Result<GpuTensor> {
    let n = match sorted.shape.as_slice() {
        [n, 4] => *n,
        s => {
            return Err(Error::op(
                "nms",
                format!("boxes of shape {s:?}, expected [N, 4]"),
            ))
        }
    };
    let words = mask_words(n);
    let params = NmsParams {
        n: n as u32,
        words: words as u32,
        iou_threshold: thr,
        _pad0: 0,
    };
    let mask = pass.gpu().alloc(&[n, words])?;
    if n > 0 {
        dispatch_linear(pass, NMS_MASK, &params, &[sorted, &mask], n * words)?;
    }
    Ok(mask)
}

/// `nms` with the mask on the device: the same kept indices as the CPU
/// reference, by decreasing score.
pub fn nms_gpu(
    gpu: &Gpu,
    boxes: &Tensor,
    scores: &[f32],
    iou_threshold: f32,
) -> Result<Vec<usize>> {
    let n = check("nms", boxes, scores, iou_threshold)?;
    if n == 0 {
        return Ok(Vec::new());
    }
    let order = order_by_score(scores);
    let sorted: Vec<f32> = order
        .iter()
        .flat_map(|&i| boxes.data()[i * 4..i * 4 + 4].to_vec())
        .collect();
    let sorted = gpu.upload_slice(&[n, 4], &sorted)?;
    let mut pass = gpu.pass();
    let mask = nms_mask(&mut pass, &sorted, iou_threshold)?;
    let mask = pass.finish(&[&mask])?.remove(0);
    let bits: Vec<u32> = mask.data().iter().map(|v| v.to_bits()).collect();
    Ok(sweep_mask(&bits, n).into_iter().map(|p| order[p]).collect())
}

/// `batched_nms` (the coordinate trick) with the mask on the device.
pub fn batched_nms_gpu(
    gpu: &Gpu,
    boxes: &Tensor,
    scores: &[f32],
    idxs: &[usize],
    iou_threshold: f32,
) -> Result<Vec<usize>> {
    per_category(boxes, scores, idxs, iou_threshold, |shifted| {
        nms_gpu(gpu, shifted, scores, iou_threshold)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn boxes(rows: &[[f32; 4]]) -> Tensor {
        Tensor::new(vec![rows.len(), 4], rows.concat()).unwrap()
    }

    #[test]
    fn nms_keeps_by_score_and_drops_overlaps() {
        // Box 1 overlaps box 0 with IoU 50 / 150 = 1/3; box 2 is apart.
        let b = boxes(&[
            [0.0, 0.0, 10.0, 10.0],
            [5.0, 0.0, 15.0, 10.0],
            [20.0, 20.0, 30.0, 30.0],
        ]);
        assert_eq!(nms(&b, &[0.9, 0.8, 0.95], 0.5).unwrap(), vec![2, 0, 1]);
        assert_eq!(nms(&b, &[0.9, 0.8, 0.95], 0.3).unwrap(), vec![2, 0]);
        // Box 1 first: it suppresses box 0.
        assert_eq!(nms(&b, &[0.7, 0.8, 0.95], 0.3).unwrap(), vec![2, 1]);
    }

    #[test]
    fn iou_exactly_at_the_threshold_is_kept_and_ties_keep_index_order() {
        // Box 1 is the left half of box 0: inter 50, union 100, IoU exactly
        // 0.5, which does not exceed a threshold of 0.5.
        let b = boxes(&[[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 5.0, 10.0]]);
        assert_eq!(nms(&b, &[1.0, 1.0], 0.5).unwrap(), vec![0, 1]);
        assert_eq!(nms(&b, &[1.0, 1.0], 0.49).unwrap(), vec![0]);
        // With equal scores the lower index wins.
        assert_eq!(nms(&b, &[0.5, 0.5], 0.49).unwrap(), vec![0]);
        let b = boxes(&[[0.0, 0.0, 5.0, 10.0], [0.0, 0.0, 10.0, 10.0]]);
        assert_eq!(nms(&b, &[0.5, 0.5], 0.49).unwrap(), vec![0]);
    }

    #[test]
    fn batched_nms_suppresses_within_categories_only() {
        let b = boxes(&[
            [0.0, 0.0, 10.0, 10.0],
            [1.0, 1.0, 10.0, 10.0],
            [1.0, 1.0, 10.0, 10.0],
        ]);
        let s = [0.9, 0.8, 0.7];
        assert_eq!(batched_nms(&b, &s, &[0, 0, 1], 0.5).unwrap(), vec![0, 2]);
        assert_eq!(batched_nms(&b, &s, &[0, 1, 1], 0.5).unwrap(), vec![0, 1]);
        assert_eq!(
            batched_nms_per_category(&b, &s, &[0, 0, 1], 0.5).unwrap(),
            vec![0, 2]
        );
        assert_eq!(nms(&b, &s, 0.5).unwrap(), vec![0]);
    }

    #[test]
    fn mask_and_sweep_equal_the_loop() {
        let b = boxes(&[
            [0.0, 0.0, 10.0, 10.0],
            [5.0, 0.0, 15.0, 10.0],
            [9.0, 0.0, 19.0, 10.0],
        ]);
        let m = nms_mask_ref(&b, 0.3);
        assert_eq!(m, vec![0b010, 0b100, 0]);
        // 0 kept, 1 suppressed by 0, 2 kept (1 no longer suppresses it).
        assert_eq!(sweep_mask(&m, 3), vec![0, 2]);
        assert_eq!(nms(&b, &[3.0, 2.0, 1.0], 0.3).unwrap(), vec![0, 2]);
    }

    #[test]
    fn bad_input_is_an_error() {
        let b = boxes(&[[0.0, 0.0, 1.0, 1.0]]);
        assert!(nms(&b, &[f32::NAN], 0.5).is_err());
        assert!(nms(&b, &[1.0, 2.0], 0.5).is_err());
        assert!(batched_nms(&b, &[1.0], &[], 0.5).is_err());
        assert!(nms(&Tensor::zeros(&[2, 3]), &[1.0, 2.0], 0.5).is_err());
    }
}
