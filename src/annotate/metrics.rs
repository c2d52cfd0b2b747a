//! Multi-object tracking metrics: CLEAR MOT (MOTA, MOTP, ID switches) and the
//! identity measures IDF1/IDP/IDR (Ristani et al. 2016), as MOTChallenge
//! computes them with a box matching threshold of IoU >= 0.5.
//!
//! CLEAR MOT, per frame: a ground-truth object keeps the hypothesis it was
//! last matched to (in any earlier frame) if they still overlap enough; the
//! rest are paired by a Hungarian assignment on 1 - IoU. A match to another
//! hypothesis than the object's last one is an ID switch.
//! `MOTA = 1 - (FN + FP + IDSW) / GT boxes`; MOTP here is the mean IoU of the
//! matched pairs (MOTChallenge's convention; py-motmetrics reports 1 - IoU).
//!
//! IDF1: one global one-to-one assignment between ground-truth and hypothesis
//! ids maximising the number of frames in which the paired boxes overlap
//! enough (IDTP); `IDF1 = 2 IDTP / (GT boxes + hypothesis boxes)`.

use std::collections::HashMap;

use super::assignment;
use super::iou_tlwh;
use crate::data::mot::MotRecord;

/// The MOTChallenge matching threshold.
pub const IOU_THRESHOLD: f64 = 0.5;

/// Counts summed over sequences, and the metrics computed from them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MotMetrics {
    pub frames: u64,
    pub gt_boxes: u64,
    pub pred_boxes: u64,
    pub gt_ids: u64,
    pub pred_ids: u64,
    /// Matched pairs (CLEAR MOT true positives).
    pub matches: u64,
    pub false_positives: u64,
    pub misses: u64,
    pub id_switches: u64,
    /// Sum of IoU over matched pairs.
    pub iou_sum: f64,
    /// Boxes agreeing under the global identity assignment.
    pub idtp: u64,
    /// Ground-truth tracks covered for >= 80% / <= 20% of their boxes.
    pub mostly_tracked: u64,
    pub mostly_lost: u64,
}

impl MotMetrics {
    pub fn mota(&self) -> f64 {
        if self.gt_boxes == 0 {
            return f64::NAN;
        }
        1.0 - (self.misses + self.false_positives + self.id_switches) as f64 / self.gt_boxes as f64
    }

    /// Mean IoU of the matched pairs.
    pub fn motp(&self) -> f64 {
        self.iou_sum / self.matches as f64
    }

    pub fn idf1(&self) -> f64 {
        2.0 * self.idtp as f64 / (self.gt_boxes + self.pred_boxes) as f64
    }

    pub fn idp(&self) -> f64 {
        self.idtp as f64 / self.pred_boxes as f64
    }

    pub fn idr(&self) -> f64 {
        self.idtp as f64 / self.gt_boxes as f64
    }

    pub fn recall(&self) -> f64 {
        self.matches as f64 / self.gt_boxes as f64
    }

    pub fn precision(&self) -> f64 {
        self.matches as f64 / self.pred_boxes as f64
    }

    /// Adds another sequence's counts.
    pub fn merge(&mut self, o: &MotMetrics) {
        self.frames += o.frames;
        self.gt_boxes += o.gt_boxes;
        self.pred_boxes += o.pred_boxes;
        self.gt_ids += o.gt_ids;
        self.pred_ids += o.pred_ids;
        self.matches += o.matches;
        self.false_positives += o.false_positives;
        self.misses += o.misses;
        self.id_switches += o.id_switches;
        self.iou_sum += o.iou_sum;
        self.idtp += o.idtp;
        self.mostly_tracked += o.mostly_tracked;
        self.mostly_lost += o.mostly_lost;
    }

    /// One-line summary, percentages as MOTChallenge prints them; a metric
    /// whose denominator is zero (no ground truth, no predictions or no
    /// matches) shows as `n/a`, never NaN.
    pub fn summary(&self) -> String {
        let pct = |v: f64| {
            if v.is_finite() {
                format!("{:.1}%", 100.0 * v)
            } else {
                "n/a".to_string()
            }
        };
        let motp = self.motp();
        let motp = if motp.is_finite() {
            format!("{motp:.3}")
        } else {
            "n/a".to_string()
        };
        format!(
            "MOTA {}  IDF1 {}  IDsw {}  MOTP {}  FP {}  FN {}  recall {}  \
             precision {}  IDP {}  IDR {}  MT {}  ML {}  GT {} ids / {} boxes  \
             pred {} ids / {} boxes  frames {}",
            pct(self.mota()),
            pct(self.idf1()),
            self.id_switches,
            motp,
            self.false_positives,
            self.misses,
            pct(self.recall()),
            pct(self.precision()),
            pct(self.idp()),
            pct(self.idr()),
            self.mostly_tracked,
            self.mostly_lost,
            self.gt_ids,
            self.gt_boxes,
            self.pred_ids,
            self.pred_boxes,
            self.frames
        )
    }
}

/// Sums metrics over sequences (each evaluated on its own, ids are per sequence).
#[derive(Clone, Debug, Default)]
pub struct MotAccumulator {
    pub total: MotMetrics,
    pub sequences: usize,
}

impl MotAccumulator {
    pub fn add_sequence(&mut self, gt: &[MotRecord], pred: &[MotRecord]) -> MotMetrics {
        let m = evaluate(gt, pred, IOU_THRESHOLD);
        self.total.merge(&m);
        self.sequences += 1;
        m
    }
}

/// One frame's boxes of one side: (dense id index, `[x, y, w, h]`).
type Boxes = Vec<(usize, [f64; 4])>;

fn tlwh(r: &MotRecord) -> [f64; 4] {
    [r.x as f64, r.y as f64, r.w as f64, r.h as f64]
}

/// Evaluates one sequence: `pred` against ground truth `gt`, boxes matching
/// when IoU >= `iou_threshold`. Frames are the union of both files' frames.
pub fn evaluate(gt: &[MotRecord], pred: &[MotRecord], iou_threshold: f64) -> MotMetrics {
    // Dense indices for ids, in order of first appearance.
    let mut gt_index: HashMap<i64, usize> = HashMap::new();
    let mut pred_index: HashMap<i64, usize> = HashMap::new();
    let mut frames: HashMap<u32, (Boxes, Boxes)> = HashMap::new();
    for r in gt {
        let n = gt_index.len();
        let i = *gt_index.entry(r.id).or_insert(n);
        frames.entry(r.frame).or_default().0.push((i, tlwh(r)));
    }
    for r in pred {
        let n = pred_index.len();
        let i = *pred_index.entry(r.id).or_insert(n);
        frames.entry(r.frame).or_default().1.push((i, tlwh(r)));
    }
    let (n_gt, n_pred) = (gt_index.len(), pred_index.len());
    let mut order: Vec<u32> = frames.keys().copied().collect();
    order.sort_unstable();

    let mut m = MotMetrics {
        frames: order.len() as u64,
        gt_boxes: gt.len() as u64,
        pred_boxes: pred.len() as u64,
        gt_ids: n_gt as u64,
        pred_ids: n_pred as u64,
        ..Default::default()
    };
    let mut last_match: Vec<Option<usize>> = vec![None; n_gt];
    let mut gt_len = vec![0u64; n_gt];
    let mut gt_matched = vec![0u64; n_gt];
    // Frames in which gt id g and pred id p overlap enough (for IDF1).
    let mut overlap: HashMap<(usize, usize), u64> = HashMap::new();

    for f in order {
        let (g, p) = &frames[&f];
        let ok = |i: usize, j: usize| {
            let v = iou_tlwh(g[i].1, p[j].1);
            (v >= iou_threshold).then_some(v)
        };
        let ious: Vec<Option<f64>> = (0..g.len())
            .flat_map(|i| (0..p.len()).map(move |j| (i, j)))
            .map(|(i, j)| ok(i, j))
            .collect();
        let iou = |i: usize, j: usize| ious[i * p.len() + j];
        for (i, gi) in g.iter().enumerate() {
            gt_len[gi.0] += 1;
            for (j, pj) in p.iter().enumerate() {
                if iou(i, j).is_some() {
                    *overlap.entry((gi.0, pj.0)).or_default() += 1;
                }
            }
        }

        let mut g_used = vec![false; g.len()];
        let mut p_used = vec![false; p.len()];
        let mut matched = 0u64;
        // 1. Keep last correspondences that still hold.
        for (i, gi) in g.iter().enumerate() {
            let Some(prev) = last_match[gi.0] else {
                continue;
            };
            if let Some(j) = (0..p.len()).find(|&j| !p_used[j] && p[j].0 == prev) {
                if let Some(v) = iou(i, j) {
                    g_used[i] = true;
                    p_used[j] = true;
                    matched += 1;
                    m.iou_sum += v;
                    gt_matched[gi.0] += 1;
                }
            }
        }
        // 2. Hungarian on the rest; forbidden pairs are infinite.
        let rows: Vec<usize> = (0..g.len()).filter(|&i| !g_used[i]).collect();
        let cols: Vec<usize> = (0..p.len()).filter(|&j| !p_used[j]).collect();
        if !rows.is_empty() && !cols.is_empty() {
            let cost: Vec<f64> = rows
                .iter()
                .flat_map(|&i| cols.iter().map(move |&j| (i, j)))
                .map(|(i, j)| iou(i, j).map_or(f64::INFINITY, |v| 1.0 - v))
                .collect();
            for (a, b) in assignment::solve(&cost, rows.len(), cols.len()) {
                let (i, j) = (rows[a], cols[b]);
                let Some(v) = iou(i, j) else { continue };
                let (gid, pid) = (g[i].0, p[j].0);
                if last_match[gid].is_some_and(|prev| prev != pid) {
                    m.id_switches += 1;
                }
                last_match[gid] = Some(pid);
                matched += 1;
                m.iou_sum += v;
                gt_matched[gid] += 1;
            }
        }
        m.matches += matched;
        m.misses += g.len() as u64 - matched;
        m.false_positives += p.len() as u64 - matched;
    }

    for g in 0..n_gt {
        let r = gt_matched[g] as f64 / gt_len[g] as f64;
        if r >= 0.8 {
            m.mostly_tracked += 1;
        } else if r <= 0.2 {
            m.mostly_lost += 1;
        }
    }

    // Global identity assignment: maximise agreeing frames. Ids that never
    // overlap anything add nothing, so only the others enter the (cubic) solver.
    let mut rows: Vec<usize> = overlap.keys().map(|k| k.0).collect();
    let mut cols: Vec<usize> = overlap.keys().map(|k| k.1).collect();
    rows.sort_unstable();
    rows.dedup();
    cols.sort_unstable();
    cols.dedup();
    if !rows.is_empty() {
        let col_of: HashMap<usize, usize> = cols.iter().enumerate().map(|(k, &c)| (c, k)).collect();
        let row_of: HashMap<usize, usize> = rows.iter().enumerate().map(|(k, &r)| (r, k)).collect();
        let mut cost = vec![0.0; rows.len() * cols.len()];
        for (&(g, p), &c) in &overlap {
            cost[row_of[&g] * cols.len() + col_of[&p]] = -(c as f64);
        }
        m.idtp = assignment::solve(&cost, rows.len(), cols.len())
            .into_iter()
            .map(|(a, b)| overlap.get(&(rows[a], cols[b])).copied().unwrap_or(0))
            .sum();
    }
    m
}
