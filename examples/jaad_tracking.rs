//! The JAAD tracking experiment on all training videos:
//!
//! ```text
//! cargo run --example jaad_tracking -- [--videos 1-249] [--noise 0.05]
//!     [--drop 0.1] [--seed 0] [--labels pedestrian,ped] [--per-video]
//!     [--write DIR]
//! ```
//!
//! Prints MOTA, IDF1 and ID switches summed over the videos for DeepSORT with
//! our gate-distance cascade cost, the IoU cost, and the constant cost that
//! reproduces DeepSORT without appearance features. `--write DIR` keeps each
//! video's files for tools/jaad_deepsort_compare.py (the Python reference
//! DeepSORT and py-motmetrics on the same detections).

#[path = "../tests/jaad_common/mod.rs"]
mod jaad_common;

use dtp::annotate::tracker::MotionCost;
use jaad_common::{annotations_dir, run, Perturbation};

fn main() {
    let mut videos = (1u32, 249u32);
    let mut p = Perturbation {
        noise: 0.05,
        drop: 0.1,
        seed: 0,
    };
    let mut labels = "pedestrian,ped".to_string();
    let mut per_video = false;
    let mut write: Option<std::path::PathBuf> = None;
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut i = 0;
    let usage = "usage: jaad_tracking [--videos A-B] [--noise F] [--drop F] [--seed N] [--labels a,b] [--per-video] [--write DIR]";
    while i < args.len() {
        if args[i] == "--per-video" {
            per_video = true;
            i += 1;
            continue;
        }
        let value = args.get(i + 1).unwrap_or_else(|| panic!("{usage}"));
        match args[i].as_str() {
            "--videos" => {
                let (a, b) = value.split_once('-').unwrap_or_else(|| panic!("{usage}"));
                videos = (a.parse().expect(usage), b.parse().expect(usage));
            }
            "--noise" => p.noise = value.parse().expect(usage),
            "--drop" => p.drop = value.parse().expect(usage),
            "--seed" => p.seed = value.parse().expect(usage),
            "--labels" => labels = value.clone(),
            "--write" => write = Some(value.into()),
            _ => panic!("{usage}"),
        }
        i += 2;
    }
    let labels: Vec<&str> = labels.split(',').collect();
    let costs = [MotionCost::Gate, MotionCost::Iou, MotionCost::Constant];
    let list: Vec<u32> = (videos.0..=videos.1).collect();
    let ex = run(&list, &labels, &p, &costs, write.as_deref());
    println!(
        "JAAD videos {}-{} ({} found in {}), labels {labels:?}, centre and size noise {} \
         (x box height / log-scale), {}% of boxes dropped, seed {}",
        videos.0,
        videos.1,
        ex.videos,
        annotations_dir().display(),
        p.noise,
        100.0 * p.drop,
        p.seed
    );
    if per_video {
        for (v, line) in &ex.per_video {
            let cells: Vec<String> = line
                .iter()
                .map(|m| {
                    format!(
                        "MOTA {:5.1} IDF1 {:5.1} IDsw {:2}",
                        100.0 * m.mota(),
                        100.0 * m.idf1(),
                        m.id_switches
                    )
                })
                .collect();
            println!("video {v:04}: {}", cells.join(" | "));
        }
    }
    for (cost, acc) in costs.iter().zip(&ex.results) {
        println!("{cost:?}: {}", acc.total.summary());
    }
}
