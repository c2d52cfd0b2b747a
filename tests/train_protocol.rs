//! The paper's training regime on a small synthetic JAAD-like set (videos
//! made here with the crate's encoder, with their JAAD XML): `dtp train
//! --jaad-annotations --fold K` for the five folds, `dtp train summary` over
//! them against a direct computation, and a weights file of each input and
//! target variant through `dtp eval`, `dtp forecast` and `dtp train score`.

mod common;

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use common::{dtp_json, dtp_output, jaad_xml, JaadBoxes};
use dtp::data::video_writer::VideoWriter;
use dtp::models::weights::SaveDtype;
use dtp::models::{DtpInput, DtpModel, DtpTarget, ResNet18};
use dtp::tensor::Tensor;
use image::{Rgb, RgbImage};

/// One video per fold's validation range and one test video.
const VIDEOS: [u32; 6] = [10, 60, 120, 170, 220, 300];
const FRAMES: u32 = 64;
const W: u32 = 160;
const H: u32 = 90;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The synthetic set: `DIR/annotations/video_NNNN.xml` and
/// `DIR/videos/video_NNNN.mp4`, 64 frames at 30 fps, two walkers each
/// (every frame annotated, so each track gives 32 - 24 = 8 samples).
fn jaad_set(dir: &Path) -> (PathBuf, PathBuf) {
    let (ann, vids) = (dir.join("annotations"), dir.join("videos"));
    std::fs::create_dir_all(&ann).unwrap();
    std::fs::create_dir_all(&vids).unwrap();
    for (i, &n) in VIDEOS.iter().enumerate() {
        let name = format!("video_{n:04}");
        let mut v = VideoWriter::create(vids.join(format!("{name}.mp4")), W, H, 30).unwrap();
        for f in 0..FRAMES {
            v.write(&RgbImage::from_fn(W, H, |x, y| {
                Rgb([
                    (x * 3 + f * 2) as u8,
                    (y * 5 + i as u32 * 40) as u8,
                    (x ^ y) as u8,
                ])
            }))
            .unwrap();
        }
        v.finish().unwrap();
        // Walkers whose speed and acceleration differ per video.
        let walk = |x0: f32, y0: f32, v: f32, a: f32| -> JaadBoxes {
            (0..FRAMES)
                .map(|f| {
                    let t = f as f32;
                    let x = x0 + v * t + a * t * t;
                    (f, x, y0 + 0.05 * t, x + 12.0, y0 + 30.0 + 0.1 * t, false)
                })
                .collect()
        };
        let k = i as f32;
        let tracks = [
            (
                "pedestrian",
                format!("0_{n}_1"),
                walk(8.0, 20.0, 0.3 + 0.05 * k, 0.004),
            ),
            (
                "pedestrian",
                format!("0_{n}_2"),
                walk(90.0, 30.0, -0.4, 0.002 * k),
            ),
        ];
        let tracks: Vec<(&str, &str, JaadBoxes)> = tracks
            .iter()
            .map(|(l, id, b)| (*l, id.as_str(), b.clone()))
            .collect();
        std::fs::write(
            ann.join(format!("{name}.xml")),
            jaad_xml(&name, FRAMES, W, H, &tracks),
        )
        .unwrap();
    }
    (ann, vids)
}

/// The `video` column's values of a samples CSV.
fn videos_of(csv: &Path) -> BTreeSet<String> {
    std::fs::read_to_string(csv)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().to_string())
        .collect()
}

fn row<'a>(report: &'a serde_json::Value, method: &str) -> &'a serde_json::Value {
    report["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["method"] == method)
        .unwrap_or_else(|| panic!("no {method} row in {report}"))
}

fn close(what: &str, got: f64, want: f64, tol: f64) {
    assert!(
        (got - want).abs() <= tol * want.abs().max(1.0),
        "{what}: {got} vs {want}"
    );
}

#[test]
fn five_folds_then_summary_match_a_direct_computation() {
    let dir = common::temp_dir("train-protocol", "folds");
    let (ann, vids) = jaad_set(&dir);
    let cache = dir.join("cache");
    let mut runs = Vec::new();
    for k in 1..=5u32 {
        let out = dir.join(format!("fold{k}"));
        let o = dtp_output(&[
            "train",
            "--jaad-annotations",
            s(&ann),
            "--fold",
            &k.to_string(),
            "--videos",
            s(&vids),
            "--input",
            "rgb",
            "--init",
            "random",
            "--bn",
            "train",
            "--input-size",
            "16",
            "--augment",
            "none",
            "--batch",
            "16",
            "--epochs",
            "1",
            "--lr",
            "1e-3",
            "--seed",
            &k.to_string(),
            "--cache",
            s(&cache),
            "--backend",
            "cpu",
            "-o",
            s(&out),
        ]);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "fold {k}: {stderr}");
        // The fold's videos (SPEC.md): validation 200-249, 151-200, 101-150,
        // 51-100, 1-50 for folds 1..=5; the rest of 1-249 trains; 250-346 tests.
        let val_video = format!("video_{:04}", VIDEOS[5 - k as usize]);
        assert_eq!(
            videos_of(&out.join("val.csv")),
            BTreeSet::from([val_video.clone()])
        );
        let train = videos_of(&out.join("train.csv"));
        assert_eq!(train.len(), 4, "fold {k}: {train:?}");
        assert!(!train.contains(&val_video) && !train.contains("video_0300"));
        assert_eq!(
            videos_of(&out.join("test.csv")),
            BTreeSet::from(["video_0300".to_string()])
        );
        runs.push(out);
    }

    // The test set is the protocol's: CV and CA as `dtp baselines` gives
    // them on the test split (CA with the mean velocity, SPEC.md's).
    let reports: Vec<serde_json::Value> = runs
        .iter()
        .map(|r| {
            serde_json::from_str(&std::fs::read_to_string(r.join("test.json")).unwrap()).unwrap()
        })
        .collect();
    let base = dtp_json(&[
        "baselines",
        "--jaad",
        s(&ann),
        "--split",
        "test",
        "--ca-velocity",
        "mean",
        "--json",
    ]);
    for method in ["CV", "CA"] {
        let b = row(&base, method);
        for r in &reports {
            let t = row(r, method);
            assert_eq!(t["samples"], b["samples"], "{method}");
            for key in ["mse", "de15"] {
                close(
                    &format!("{method} {key}"),
                    t[key].as_f64().unwrap(),
                    b[key].as_f64().unwrap(),
                    1e-4,
                );
            }
        }
    }

    let args: Vec<&str> = ["train", "summary"]
        .into_iter()
        .chain(runs.iter().map(|r| s(r)))
        .chain(["--json"])
        .collect();
    let summary = dtp_json(&args);
    // Directly: the mean over the folds and t(0.975, 4) s / sqrt(5).
    for method in ["DTP", "CV", "CA"] {
        let got = summary
            .as_array()
            .unwrap()
            .iter()
            .find(|m| m["method"] == method)
            .unwrap();
        assert_eq!(got["runs"], 5);
        for key in ["mse", "de5", "de10", "de15"] {
            let v: Vec<f64> = reports
                .iter()
                .map(|r| row(r, method)[key].as_f64().unwrap())
                .collect();
            let mean = v.iter().sum::<f64>() / 5.0;
            let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 4.0).sqrt();
            let ci = 2.776 * sd / 5f64.sqrt();
            close(
                &format!("{method} {key} mean"),
                got[key]["mean"].as_f64().unwrap(),
                mean,
                1e-12,
            );
            close(
                &format!("{method} {key} ci"),
                got[key]["ci95"].as_f64().unwrap(),
                ci,
                1e-12,
            );
        }
    }
    // Five different models: DTP's interval is not empty.
    let dtp_row = summary
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["method"] == "DTP")
        .unwrap();
    assert!(dtp_row["mse"]["ci95"].as_f64().unwrap() > 0.0, "{dtp_row}");

    // The table form prints the same figures.
    let table_args: Vec<&str> = args[..args.len() - 1].to_vec();
    let o = dtp_output(&table_args);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && text.contains("t = 2.776") && text.contains("DTP"),
        "{text}"
    );

    // One run has no interval; a missing report names its file.
    let o = dtp_output(&["train", "summary", s(&runs[0])]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("at least two"));
    let o = dtp_output(&["train", "summary", s(&runs[0]), s(&dir)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("test.json"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The test split's samples as `dtp dataset` writes them: per sample the
/// last centroid, the CV forecast and the truth, each 15 points.
struct Expected {
    last: Vec<[f64; 2]>,
    cv: Vec<Vec<[f64; 2]>>,
    future: Vec<Vec<[f64; 2]>>,
}

fn expected(csv: &Path) -> Expected {
    let text = std::fs::read_to_string(csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col: HashMap<&str, usize> = header.iter().enumerate().map(|(i, h)| (*h, i)).collect();
    let mut e = Expected {
        last: vec![],
        cv: vec![],
        future: vec![],
    };
    for l in lines {
        let c: Vec<f64> = l
            .split(',')
            .map(|v| v.parse().unwrap_or(f64::NAN))
            .collect();
        let pt = |p: &str, k: usize| {
            [
                c[col[&*format!("{p}_x_{k}")]],
                c[col[&*format!("{p}_y_{k}")]],
            ]
        };
        e.last.push(pt("past", 9));
        e.cv.push((1..=15).map(|k| pt("cv", k)).collect());
        e.future.push((1..=15).map(|k| pt("future", k)).collect());
    }
    e
}

/// MSE and DE@15 of forecasts `pred` against the truth.
fn metrics(pred: &[Vec<[f64; 2]>], truth: &[Vec<[f64; 2]>]) -> (f64, f64) {
    let sq = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
    let n = pred.len() as f64;
    let mse = pred
        .iter()
        .zip(truth)
        .map(|(p, t)| p.iter().zip(t).map(|(a, b)| sq(*a, *b)).sum::<f64>() / 15.0)
        .sum::<f64>()
        / n;
    let de15 = pred
        .iter()
        .zip(truth)
        .map(|(p, t)| sq(p[14], t[14]).sqrt())
        .sum::<f64>()
        / n;
    (mse, de15)
}

#[test]
fn every_input_and_target_variant_runs_in_eval_forecast_and_score() {
    let dir = common::temp_dir("train-protocol", "variants");
    let (ann, vids) = jaad_set(&dir);
    let seed = common::seed(11);
    let test_csv = dir.join("test.csv");
    let o = dtp_output(&[
        "dataset",
        "--jaad",
        s(&ann),
        "--split",
        "test",
        "--out",
        s(&test_csv),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e = expected(&test_csv);
    // fc = 0 and a random bias: the network outputs the bias whatever it
    // sees, so each variant's forecast is known exactly from its target.
    let bias: Vec<f32> = Tensor::random(&[30], seed, -4.0, 4.0).data().to_vec();
    let b = |k: usize| [bias[k] as f64, bias[15 + k] as f64];
    for (input, target) in [
        (DtpInput::Flow(2), DtpTarget::Correction),
        (DtpInput::Flow(2), DtpTarget::Displacement),
        (DtpInput::Rgb, DtpTarget::Correction),
        (DtpInput::Rgb, DtpTarget::Displacement),
    ] {
        let what = format!("{input} {}", target.name());
        let mut net = ResNet18::random(input.channels(), seed);
        net.fc.weight = Tensor::zeros(&[30, 512]);
        net.fc.bias = Tensor::new(vec![30], bias.clone()).unwrap();
        let model = DtpModel {
            net,
            input,
            target,
            input_size: 32,
        };
        let weights = dir.join(format!("{input}-{}.safetensors", target.name()));
        model.save(&weights, SaveDtype::F32, &[]).unwrap();
        let loaded = DtpModel::load(&weights).unwrap();
        assert_eq!(
            (loaded.input, loaded.target, loaded.input_size),
            (input, target, 32)
        );

        let want: Vec<Vec<[f64; 2]>> = (0..e.last.len())
            .map(|i| {
                (0..15)
                    .map(|k| {
                        let base = match target {
                            DtpTarget::Correction => e.cv[i][k],
                            DtpTarget::Displacement => e.last[i],
                        };
                        [base[0] + b(k)[0], base[1] + b(k)[1]]
                    })
                    .collect()
            })
            .collect();
        let (mse, de15) = metrics(&want, &e.future);

        let eval = dtp_json(&[
            "eval",
            "--jaad-annotations",
            s(&ann),
            "--videos",
            s(&vids),
            "--dtp-weights",
            s(&weights),
            "--json",
        ]);
        assert_eq!(
            eval["samples"], eval["forecast"],
            "{what}: every sample forecast"
        );
        let d = row(&eval, "DTP");
        assert_eq!(
            d["samples"].as_u64().unwrap() as usize,
            e.last.len(),
            "{what}"
        );
        close(
            &format!("{what} eval MSE"),
            d["mse"].as_f64().unwrap(),
            mse,
            1e-4,
        );
        close(
            &format!("{what} eval DE@15"),
            d["de15"].as_f64().unwrap(),
            de15,
            1e-4,
        );

        let score_out = dir.join(format!("{input}-{}.json", target.name()));
        let o = dtp_output(&[
            "train",
            "score",
            "--weights",
            s(&weights),
            "--samples",
            s(&test_csv),
            "--videos",
            s(&vids),
            "--cache",
            s(&dir.join("cache")),
            "-o",
            s(&score_out),
        ]);
        assert!(
            o.status.success(),
            "{what}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&score_out).unwrap()).unwrap();
        close(
            &format!("{what} score MSE"),
            row(&report, "DTP")["mse"].as_f64().unwrap(),
            mse,
            1e-4,
        );

        // `dtp forecast` with the JAAD XML as tracks: the DTP columns of a
        // row follow the target too (CV columns are Lcv, L[t] is x, y).
        let csv = dir.join(format!("{input}-{}.csv", target.name()));
        let o = dtp_output(&[
            "forecast",
            "--video",
            s(&vids.join("video_0300.mp4")),
            "--tracks",
            s(&ann.join("video_0300.xml")),
            "--dtp-weights",
            s(&weights),
            "-o",
            s(&csv),
        ]);
        assert!(
            o.status.success(),
            "{what}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let text = std::fs::read_to_string(&csv).unwrap();
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let col = |n: &str| header.iter().position(|h| *h == n).unwrap();
        let mut with_dtp = 0;
        for l in lines {
            let c: Vec<f64> = l
                .split(',')
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect();
            if c[col("dtp_x1")].is_nan() {
                continue;
            }
            with_dtp += 1;
            for k in 1..=15 {
                let base = match target {
                    DtpTarget::Correction => {
                        [c[col(&format!("cv_x{k}"))], c[col(&format!("cv_y{k}"))]]
                    }
                    DtpTarget::Displacement => [c[col("x")], c[col("y")]],
                };
                for (axis, v) in ["x", "y"]
                    .iter()
                    .zip([base[0] + b(k - 1)[0], base[1] + b(k - 1)[1]])
                {
                    let got = c[col(&format!("dtp_{axis}{k}"))];
                    // The CSV rounds to 3 decimals.
                    assert!(
                        (got - v).abs() < 5e-3,
                        "{what}: dtp_{axis}{k} {got} vs {v} in {l}"
                    );
                }
            }
        }
        assert!(with_dtp > 0, "{what}: no DTP forecast in\n{text}");
    }

    // Metadata that contradicts the network is refused, naming the file.
    let bad = dir.join("bad.safetensors");
    let model = DtpModel {
        net: ResNet18::random(4, seed),
        input: DtpInput::Flow(2),
        target: DtpTarget::Correction,
        input_size: 32,
    };
    model
        .save(&bad, SaveDtype::F32, &[("input", "rgb".into())])
        .unwrap();
    let err = DtpModel::load(&bad).unwrap_err().to_string();
    assert!(
        err.contains("bad.safetensors") && err.contains("conv1.weight") && err.contains("rgb"),
        "{err}"
    );
    model
        .save(&bad, SaveDtype::F32, &[("target", "speed".into())])
        .unwrap();
    let err = DtpModel::load(&bad).unwrap_err().to_string();
    assert!(
        err.contains("bad.safetensors") && err.contains("target"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn protocol_options_that_exclude_each_other_are_refused() {
    let base = ["train", "--videos", "v", "--init", "random", "-o", "o"];
    for (extra, needle) in [
        (
            &[
                "--samples",
                "a.csv",
                "--val-samples",
                "b.csv",
                "--val-fraction",
                "0.2",
            ][..],
            "--val-fraction",
        ),
        (&["--fold", "1"][..], "--jaad-annotations"),
        (&["--jaad-annotations", "j"][..], "--fold"),
        (
            &[
                "--jaad-annotations",
                "j",
                "--fold",
                "2",
                "--samples",
                "a.csv",
            ][..],
            "--samples",
        ),
        (&["--samples", "a.csv", "--input", "flow10"][..], "flow10"),
        (&["--samples", "a.csv", "--target", "speed"][..], "speed"),
    ] {
        let args: Vec<&str> = base.iter().chain(extra).copied().collect();
        let o = dtp_output(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(needle),
            "{args:?}: {err}"
        );
    }
}
