//! Tracking perturbed JAAD ground truth recovers the tracks (a few training
//! videos; `cargo run --example jaad_tracking` runs all 249).

mod common;
mod jaad_common;

use dtp::annotate::tracker::MotionCost;
use jaad_common::{annotations_dir, run, Perturbation};

#[test]
fn perturbed_jaad_ground_truth_is_recovered() {
    if !annotations_dir().exists() {
        common::missing_fixture(&format!(
            "no JAAD annotations at {}",
            annotations_dir().display()
        ));
        return;
    }
    let p = Perturbation {
        noise: 0.05,
        drop: 0.1,
        seed: 0,
    };
    let costs = [MotionCost::Gate, MotionCost::Constant];
    let ex = run(
        &(1..=8).collect::<Vec<_>>(),
        &["pedestrian", "ped"],
        &p,
        &costs,
        None,
    );
    assert!(ex.videos > 0);
    for (cost, acc) in costs.iter().zip(&ex.results) {
        eprintln!("{} videos, {cost:?}: {}", ex.videos, acc.total.summary());
    }
    let ours = &ex.results[0].total;
    // With 10% of boxes dropped and 5% jitter the tracker still covers most
    // boxes under one id each.
    assert!(ours.mota() > 0.75, "{}", ours.summary());
    assert!(ours.idf1() > 0.75, "{}", ours.summary());
}
