//! `dtp train`'s parts on their own: the samples CSV (values read back, and
//! each bad cell named by file, line and column), the flow-crop cache (round
//! trip, a crop of another box or flow method is a miss, no file left by a
//! failed write), `--init` (torchvision's random init, the TSN ImageNet init,
//! errors naming file and tensor) and the lr-free random choices.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use dtp::data::atomic::write_atomic;
use dtp::data::csv::csv_header;
use dtp::flow::FlowBackend;
use dtp::models::{DtpInput, ResNet18};
use dtp::tensor::Tensor;
use dtp::train::cache::{CropCache, CropKey, Stored};
use dtp::train::checkpoint::Plateau;
use dtp::train::data::{find_videos, read_samples};
use dtp::train::init::{init_model, InitSpec};
use dtp::train::run::{crop_window, epoch_order};
use dtp::trajectory::BBox;

/// A samples CSV row: value `i` for numeric column `i`, boxes inside the
/// image, the video name given (quoted when it needs to be).
fn row(video: &str, step: u64, seed: u64) -> String {
    let names: Vec<String> = csv_header().split(',').map(String::from).collect();
    let mut cells = Vec::new();
    for (i, n) in names.iter().enumerate() {
        let v = match n.as_str() {
            "video" => video.to_string(),
            "track_id" => "7".into(),
            "step" => step.to_string(),
            "frame" => (step * 2).to_string(),
            n if n.starts_with("box_") => {
                let corner = if n.ends_with("1") { 100.0 } else { 300.0 };
                format!("{}", corner + (seed % 17) as f64)
            }
            _ => format!("{}", i as f64 * 0.5 + seed as f64),
        };
        cells.push(v);
    }
    cells.join(",")
}

fn write_csv(dir: &Path, rows: &[String]) -> PathBuf {
    let p = dir.join("samples.csv");
    std::fs::write(&p, format!("{}\n{}\n", csv_header(), rows.join("\n"))).unwrap();
    p
}

/// 1-based character column where field `name` starts on `line`.
fn column_of(line: &str, name: &str) -> usize {
    let i = csv_header().split(',').position(|n| n == name).unwrap();
    line.split(',')
        .take(i)
        .map(|f| f.chars().count() + 1)
        .sum::<usize>()
        + 1
}

#[test]
fn samples_read_back_with_targets_and_boxes() {
    let dir = common::temp_dir("train-data", "read");
    let s = common::seed(1) % 1000;
    let p = write_csv(&dir, &[row("\"a,b\"", 20, s), row("clip", 9, s + 1)]);
    let samples = read_samples(&p, DtpInput::Flow(9)).unwrap();
    assert_eq!(samples.len(), 2);
    let header = csv_header();
    let names: Vec<&str> = header.split(',').collect();
    let e_x_1 = names.iter().position(|n| *n == "e_x_1").unwrap();
    let e_y_15 = names.iter().position(|n| *n == "e_y_15").unwrap();
    assert_eq!(samples[0].video, "a,b");
    assert_eq!(samples[0].track, "7");
    assert_eq!((samples[0].line, samples[1].line), (2, 3));
    assert_eq!(samples[0].target[0], e_x_1 as f32 * 0.5 + s as f32);
    assert_eq!(samples[0].target[29], e_y_15 as f32 * 0.5 + s as f32);
    let b = 100.0 + (s % 17) as f32;
    assert_eq!(samples[0].boxes[3], BBox::new(b, b, b + 200.0, b + 200.0));
    // Crops t-m+1..=t, oldest first, with the boxes of those steps.
    let steps: Vec<u64> = samples[1].crop_steps(3).map(|(s, _)| s).collect();
    assert_eq!(steps, [7, 8, 9]);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_cells_are_named_by_line_and_column() {
    let dir = common::temp_dir("train-data", "bad");
    let good = row("clip", 20, 3);
    let header = csv_header();

    // A missing column.
    let dropped = header.replace(",e_x_3", "");
    let p = dir.join("missing.csv");
    std::fs::write(&p, format!("{dropped}\n")).unwrap();
    let err = read_samples(&p, DtpInput::Flow(9)).unwrap_err().to_string();
    assert!(
        err.contains("missing.csv:1:") && err.contains("`e_x_3`"),
        "{err}"
    );

    // A NaN and a word, each named by its column.
    for (col, bad) in [("cv_y_4", "NaN"), ("past_x_2", "abc"), ("box_9_x2", "inf")] {
        let i = header.split(',').position(|n| n == col).unwrap();
        let mut cells: Vec<String> = good.split(',').map(String::from).collect();
        cells[i] = bad.into();
        let line = cells.join(",");
        let p = write_csv(&dir, &[good.clone(), line.clone()]);
        let err = read_samples(&p, DtpInput::Flow(9)).unwrap_err().to_string();
        let at = format!("samples.csv:3:{}:", column_of(&line, col));
        assert!(
            err.contains(&at) && err.contains(col) && err.contains(bad),
            "{err}"
        );
    }

    // A cropped box wholly outside the 1280x720 image.
    let i = header.split(',').position(|n| n == "box_5_x1").unwrap();
    let mut cells: Vec<String> = good.split(',').map(String::from).collect();
    cells[i] = "1300".into();
    cells[i + 2] = "1400".into();
    let line = cells.join(",");
    let p = write_csv(&dir, std::slice::from_ref(&line));
    let err = read_samples(&p, DtpInput::Flow(9)).unwrap_err().to_string();
    let at = format!("samples.csv:2:{}:", column_of(&line, "box_5_x1"));
    assert!(err.contains(&at) && err.contains("outside"), "{err}");
    // box_0 gets no crop, so it may lie anywhere; with --m 3 box_5 neither.
    assert_eq!(read_samples(&p, DtpInput::Flow(3)).unwrap().len(), 1);

    // A row with a field too few.
    let short = good.rsplit_once(',').unwrap().0.to_string();
    let p = write_csv(&dir, &[short]);
    let err = read_samples(&p, DtpInput::Flow(9)).unwrap_err().to_string();
    assert!(
        err.contains("samples.csv:2:") && err.contains("fields"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn videos_are_found_by_name_or_the_sample_is_named() {
    let dir = common::temp_dir("train-data", "videos");
    let p = write_csv(&dir, &[row("here", 20, 0), row("gone", 21, 0)]);
    let samples = read_samples(&p, DtpInput::Flow(9)).unwrap();
    std::fs::write(dir.join("here.mkv"), b"").unwrap();
    let err = find_videos(&samples, &p, &dir).unwrap_err().to_string();
    assert!(
        err.contains("samples.csv:3:") && err.contains("`gone`"),
        "{err}"
    );
    std::fs::write(dir.join("gone.mp4"), b"").unwrap();
    let found = find_videos(&samples, &p, &dir).unwrap();
    assert_eq!(found["here"], dir.join("here.mkv"));
    assert_eq!(found["gone"], dir.join("gone.mp4"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn cache_round_trips_and_misses_other_boxes_and_flows() {
    let dir = common::temp_dir("train-data", "cache");
    let s = common::seed(2);
    let cache = CropCache::open(&dir, DtpInput::Flow(9), &FlowBackend::Farneback).unwrap();
    let key = CropKey {
        video: "../v 1",
        track: "0_1_3b",
        step: 12,
        size: 9,
        bbox: BBox::new(1.5, 2.0, 30.0, 40.25),
    };
    assert!(cache.get(&key).unwrap().is_none());
    let crop = Tensor::random(&[2, 9, 9], s, 0.0, 1.0);
    cache.put(&key, &crop).unwrap();
    // The name stays inside the cache directory.
    assert!(cache.path(&key).starts_with(&dir));
    assert!(matches!(cache.load(&key).unwrap(), Stored::Valid(_)));
    assert_eq!(cache.get(&key).unwrap().unwrap(), crop);
    let moved = CropKey {
        bbox: BBox::new(1.5, 2.0, 30.0, 41.0),
        ..key
    };
    assert!(cache.get(&moved).unwrap().is_none());
    assert_eq!(cache.load(&moved).unwrap(), Stored::Missing);
    let other_flow = CropCache::open(
        &dir,
        DtpInput::Flow(9),
        &FlowBackend::FlowNet2Css {
            weights: "w.safetensors".into(),
        },
    )
    .unwrap();
    assert!(other_flow.get(&key).unwrap().is_none());
    let wrong = Tensor::zeros(&[2, 8, 8]);
    assert!(cache
        .put(&key, &wrong)
        .unwrap_err()
        .to_string()
        .contains("crop_cache"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn corrupt_crops_are_found_by_checksum_and_range() {
    let dir = common::temp_dir("train-data", "corrupt");
    let cache = CropCache::open(&dir, DtpInput::Flow(9), &FlowBackend::Farneback).unwrap();
    let key = CropKey {
        video: "v",
        track: "0_1_3b",
        step: 5,
        size: 7,
        bbox: BBox::new(1.0, 2.0, 30.0, 40.0),
    };
    let crop = Tensor::random(&[2, 7, 7], common::seed(3), 0.0, 1.0);
    cache.put(&key, &crop).unwrap();
    let path = cache.path(&key);
    // A value overwritten with 1e30 under an intact header: the checksum.
    let mut bytes = std::fs::read(&path).unwrap();
    let header = 8 + 4 + 16 + 4 + "farneback".len();
    bytes[header + 4 * 10..header + 4 * 11].copy_from_slice(&1e30f32.to_le_bytes());
    std::fs::write(&path, &bytes).unwrap();
    let Stored::Corrupt(why) = cache.load(&key).unwrap() else {
        panic!("not found corrupt")
    };
    assert!(why.contains("checksum"), "{why}");
    let err = cache.get(&key).unwrap_err().to_string();
    assert!(
        err.contains(path.to_str().unwrap()) && err.contains("corrupt"),
        "{err}"
    );
    // Values outside flow's 0..1 with a right checksum (NaN too): the range.
    for bad in [1e30, -0.5, f32::NAN] {
        let mut t = crop.clone();
        t.data_mut()[60] = bad;
        cache.put(&key, &t).unwrap();
        let Stored::Corrupt(why) = cache.load(&key).unwrap() else {
            panic!("{bad} not found")
        };
        assert!(why.contains("value 60") && why.contains("outside"), "{why}");
    }
    // RGB crops hold ImageNet-normalised values: 2.5 is in range, 3 is not.
    let rgb = CropCache::open(&dir, DtpInput::Rgb, &FlowBackend::Farneback).unwrap();
    let mut t = Tensor::zeros(&[3, 7, 7]);
    t.data_mut()[0] = 2.0;
    t.data_mut()[100] = 2.5;
    rgb.put(&key, &t).unwrap();
    assert!(matches!(rgb.load(&key).unwrap(), Stored::Valid(_)));
    t.data_mut()[100] = 3.0;
    rgb.put(&key, &t).unwrap();
    assert!(matches!(rgb.load(&key).unwrap(), Stored::Corrupt(_)));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_failed_write_leaves_no_file() {
    // The temporary file cannot be made (its directory is a file): the
    // error names the target and nothing appears. A full disk in the middle
    // of a write is tested through the CLI in tests/train_cli.rs.
    let dir = common::temp_dir("train-data", "full");
    let blocker = dir.join("not-a-dir");
    std::fs::write(&blocker, b"x").unwrap();
    let target = blocker.join("x.crop");
    let err = write_atomic(&target, b"data").unwrap_err().to_string();
    assert!(err.contains("x.crop"), "{err}");
    assert!(!target.exists());
    let files: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
    assert_eq!(files.len(), 1);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn random_init_follows_torchvision() {
    let s = common::seed(3);
    let m = DtpInput::Flow(2);
    let model = init_model(&InitSpec::Random, m, s).unwrap();
    let again = init_model(&InitSpec::Random, m, s).unwrap();
    let named: HashMap<String, &Tensor> = model.named_tensors().into_iter().collect();
    for (name, t) in again.named_tensors() {
        assert_eq!(
            named[&name], t,
            "{name} differs between two inits of one seed"
        );
    }
    let std = |t: &Tensor| {
        let n = t.len() as f64;
        let mean = t.data().iter().map(|&v| v as f64).sum::<f64>() / n;
        (t.data()
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / n)
            .sqrt()
    };
    // kaiming_normal_(fan_out): std sqrt(2 / (cout k k)).
    for (name, k, cout) in [("layer3.0.conv2.weight", 3, 256), ("conv1.weight", 7, 64)] {
        let got = std(named[name]);
        let want = (2.0 / (cout * k * k) as f64).sqrt();
        assert!(
            (got / want - 1.0).abs() < 0.05,
            "{name}: std {got}, want {want}"
        );
    }
    let max = |t: &Tensor| t.data().iter().fold(0f32, |a, v| a.max(v.abs())) as f64;
    let b = 1.0 / ((m.channels() * 49) as f64).sqrt();
    assert!(max(named["conv1.bias"]) <= b && max(named["conv1.bias"]) > b / 2.0);
    let b = 1.0 / 512f64.sqrt();
    assert!(max(named["fc.weight"]) <= b && max(named["fc.weight"]) > 0.9 * b);
    // The batch norms: the 1-D tensors other than the two layer biases.
    let mut norms = 0;
    for (name, t) in &named {
        if t.shape().len() != 1 || *name == "conv1.bias" || *name == "fc.bias" {
            continue;
        }
        let one = name.ends_with(".weight") || name.ends_with("running_var");
        let v = if one { 1.0 } else { 0.0 };
        assert!(t.data().iter().all(|&x| x == v), "{name} is not {v}");
        norms += 1;
    }
    assert_eq!(norms, 20 * 4, "20 batch norms of 4 tensors each");
}

/// A torchvision ImageNet ResNet-18 state dict: RGB conv1 without bias,
/// the 1000-class fc, num_batches_tracked.
fn imagenet_file(dir: &Path, seed: u64) -> (PathBuf, ResNet18) {
    let donor = ResNet18::random(2, seed);
    let rgb = Tensor::random(&[64, 3, 7, 7], seed ^ 1, -0.2, 0.2);
    let fc = Tensor::random(&[1000, 512], seed ^ 2, -0.1, 0.1);
    let fcb = Tensor::random(&[1000], seed ^ 3, -0.1, 0.1);
    let tracked = Tensor::zeros(&[1]);
    let mut named: Vec<(String, &Tensor)> = donor
        .named_tensors()
        .into_iter()
        .filter(|(n, _)| !n.starts_with("conv1.") && !n.starts_with("fc."))
        .collect();
    named.push(("conv1.weight".into(), &rgb));
    named.push(("fc.weight".into(), &fc));
    named.push(("fc.bias".into(), &fcb));
    named.push(("bn1.num_batches_tracked".into(), &tracked));
    let path = dir.join("resnet18_imagenet.safetensors");
    dtp::models::weights::save(&path, &named, dtp::models::weights::SaveDtype::F32).unwrap();
    let mut donor = donor;
    donor.conv1.weight = rgb;
    (path, donor)
}

#[test]
fn imagenet_init_is_tsn_cross_modality() {
    let dir = common::temp_dir("train-data", "imagenet");
    let s = common::seed(4);
    let (path, donor) = imagenet_file(&dir, s);
    let m = 3;
    let input = DtpInput::Flow(m);
    let model = init_model(&InitSpec::ImageNet(path.clone()), input, s).unwrap();
    assert_eq!(model.in_channels, 2 * m);
    let rgb = donor.conv1.weight.data();
    let w = model.conv1.weight.data();
    for o in [0, 17, 63] {
        for k in [0, 24, 48] {
            let mean = (0..3)
                .map(|c| rgb[(o * 3 + c) * 49 + k] as f64)
                .sum::<f64>()
                / 3.0;
            for c in 0..2 * m {
                let got = w[(o * 2 * m + c) * 49 + k] as f64;
                assert!(
                    (got - mean).abs() < 1e-7,
                    "conv1[{o}, {c}, {k}] {got} vs {mean}"
                );
            }
        }
    }
    let copied: HashMap<String, &Tensor> = donor.named_tensors().into_iter().collect();
    for (name, t) in model.named_tensors() {
        if !name.starts_with("conv1.") && !name.starts_with("fc.") {
            assert_eq!(copied[&name], t, "{name} not copied");
        }
    }
    assert_eq!(model.fc.weight.shape(), [30, 512]);
    let b = 1.0 / 512f32.sqrt();
    assert!(model.fc.weight.data().iter().all(|v| v.abs() <= b));

    // A DTP model where the ImageNet file belongs, and the other way round.
    let dtp_file = dir.join("dtp.safetensors");
    model
        .save(&dtp_file, "", dtp::models::weights::SaveDtype::F32)
        .unwrap();
    let err = init_model(&InitSpec::ImageNet(dtp_file.clone()), input, s)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("dtp.safetensors")
            && err.contains("conv1.weight")
            && err.contains("[64, 6, 7, 7]"),
        "{err}"
    );
    let err = init_model(&InitSpec::Weights(path.clone()), input, s)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("resnet18_imagenet.safetensors") && err.contains("conv1.weight"),
        "{err}"
    );
    // A DTP file of another m.
    let err = init_model(&InitSpec::Weights(dtp_file.clone()), DtpInput::Flow(9), s)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("conv1.weight") && err.contains("--input flow9"),
        "{err}"
    );
    assert_eq!(
        init_model(&InitSpec::Weights(dtp_file), input, s)
            .unwrap()
            .in_channels,
        2 * m
    );
    // An RGB input keeps the ImageNet filters as they are.
    let rgb = init_model(&InitSpec::ImageNet(path.clone()), DtpInput::Rgb, s).unwrap();
    assert_eq!(rgb.conv1.weight, donor.conv1.weight);

    // Another model's file altogether.
    let other = dir.join("flownet.safetensors");
    let t = Tensor::zeros(&[4, 3]);
    dtp::models::weights::save(
        &other,
        &[("flownetc.conv1.0.weight".into(), &t)],
        dtp::models::weights::SaveDtype::F32,
    )
    .unwrap();
    for spec in [
        InitSpec::ImageNet(other.clone()),
        InitSpec::Weights(other.clone()),
    ] {
        let err = init_model(&spec, input, s).unwrap_err().to_string();
        assert!(
            err.contains("flownet.safetensors") && err.contains("conv1.weight"),
            "{err}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn random_choices_are_pure_functions_of_seed_epoch_index() {
    let s = common::seed(5);
    let order = epoch_order(s, 3, 50);
    assert_eq!(order, epoch_order(s, 3, 50));
    assert_ne!(order, epoch_order(s, 4, 50));
    let mut sorted = order.clone();
    sorted.sort_unstable();
    assert_eq!(sorted, (0..50).collect::<Vec<_>>());
    let windows: Vec<(usize, usize)> = (0..200).map(|i| crop_window(s, 2, i, 32)).collect();
    assert_eq!(windows[17], crop_window(s, 2, 17, 32));
    assert!(windows.iter().all(|&(x, y)| x <= 32 && y <= 32));
    // Both ends of the range are drawn.
    assert!(windows.iter().any(|w| w.0 == 0) && windows.iter().any(|w| w.0 == 32));
    assert_eq!(crop_window(s, 2, 5, 0), (0, 0));
}

#[test]
fn the_plateau_rule_drops_lr_once_after_patience_epochs_without_a_better_score() {
    let mut p = Plateau::default();
    let scores = [5.0, 4.0, 4.5, 4.2, 4.0, 3.9, 4.1, 4.1, 4.1, 4.1];
    let (mut best, mut drops) = (Vec::new(), Vec::new());
    for (e, &s) in scores.iter().enumerate() {
        if p.observe(s) {
            best.push(e);
        }
        if p.drop_now(3) {
            drops.push(e);
        }
    }
    // An equal score is no improvement: epochs 2, 3 and 4 are stale.
    assert_eq!(best, [0, 1, 5]);
    assert_eq!(drops, [4]);
}

#[test]
fn val_fraction_splits_by_track_and_targets_follow_the_variant() {
    use dtp::models::DtpTarget;
    use dtp::train::data::split_by_track;
    let dir = common::temp_dir("train-data", "split");
    let s = common::seed(5);
    // 10 tracks of 1..=10 samples, interleaved in the file.
    let mut rows = Vec::new();
    for k in 0..10u64 {
        for t in 0..10u64 {
            if k < t + 1 {
                let r = row("clip", 20 + k, s % 1000);
                rows.push(r.replacen(",7,", &format!(",{t},"), 1));
            }
        }
    }
    let p = write_csv(&dir, &rows);
    let all = read_samples(&p, DtpInput::Flow(9)).unwrap();
    assert_eq!(all.len(), 55);
    for fraction in [0.2, 0.5, 0.1, 0.8] {
        let (train, val) = split_by_track(all.clone(), fraction, s, &p).unwrap();
        assert_eq!(train.len() + val.len(), 55);
        // Tracks of 1..=10 samples: the held-out count gets within 5 of the target.
        let want = fraction * 55.0;
        assert!(
            (val.len() as f64 - want).abs() <= 5.0,
            "{fraction}: {} held out",
            val.len()
        );
        assert!(!train.is_empty() && !val.is_empty());
        let tracks = |v: &[dtp::train::data::TrainSample]| -> std::collections::BTreeSet<String> {
            v.iter().map(|s| s.track.clone()).collect()
        };
        assert!(
            tracks(&train).is_disjoint(&tracks(&val)),
            "a track on both sides"
        );
        // The file's order on each side, and the same split for the same seed.
        assert!(train.windows(2).all(|w| w[0].line < w[1].line));
        let (_, again) = split_by_track(all.clone(), fraction, s, &p).unwrap();
        assert_eq!(val, again);
    }
    for bad in [0.0, 1.0, f64::NAN, -0.5] {
        let err = split_by_track(all.clone(), bad, s, &p)
            .unwrap_err()
            .to_string();
        assert!(err.contains("--val-fraction"), "{err}");
    }
    let one = read_samples(&write_csv(&dir, &rows[..3]), DtpInput::Flow(9)).unwrap();
    let one: Vec<_> = one.into_iter().filter(|x| x.track == "9").collect();
    if !one.is_empty() {
        let err = split_by_track(one, 0.2, s, &p).unwrap_err().to_string();
        assert!(err.contains("one track"), "{err}");
    }

    // The displacement target is L[t+k] - L[t]; the correction the e_ columns.
    let x = &all[0];
    let names: Vec<String> = csv_header().split(',').map(String::from).collect();
    let value =
        |n: &str| names.iter().position(|c| c == n).unwrap() as f32 * 0.5 + (s % 1000) as f32;
    let d = x.target_of(DtpTarget::Displacement);
    for k in 1..=15 {
        assert_eq!(
            d[k - 1],
            value(&format!("future_x_{k}")) - value("past_x_9")
        );
        assert_eq!(
            d[14 + k],
            value(&format!("future_y_{k}")) - value("past_y_9")
        );
    }
    assert_eq!(x.target_of(DtpTarget::Correction), x.target);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn non_finite_weights_are_never_written() {
    // The best.safetensors had bn1.running_var = inf.
    let dir = common::temp_dir("train-data", "non-finite");
    let mut net = dtp::models::ResNet18::random(4, common::seed(9));
    net.bn1.var.data_mut()[3] = f32::INFINITY;
    let model = dtp::models::DtpModel {
        net,
        input: DtpInput::Flow(2),
        target: dtp::models::DtpTarget::Correction,
        input_size: 32,
    };
    let path = dir.join("best.safetensors");
    let err = model
        .save(&path, dtp::models::weights::SaveDtype::F32, &[])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("best.safetensors") && err.contains("bn1.running_var") && err.contains("inf"),
        "{err}"
    );
    assert!(!path.exists());
    std::fs::remove_dir_all(&dir).ok();
}
