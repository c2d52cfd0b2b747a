//! `dtp train` end to end on the demo clip (tracks from `dtp annotate` with
//! the clip's detections file, Farneback flow, tiny inputs: --m 2
//! --input-size 32 --crop-size 40, 4 training and 2 validation samples):
//! the run writes its checkpoint, best weights, log and curve; a second run
//! on the same cache computes no flow; a run stopped mid-epoch and resumed
//! ends bit-identical to the uninterrupted one; bad input is an error that
//! names what is wrong and leaves no file behind, a full disk included.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use dtp::models::{DtpInput, Weights};

struct Fixture {
    dir: PathBuf,
    videos: PathBuf,
    train: PathBuf,
    val: PathBuf,
    cache: PathBuf,
    /// The uninterrupted run and what it printed.
    run: PathBuf,
    stderr: String,
}

const SEED: &str = "7";

/// The training arguments shared by every run here.
fn train_args<'a>(f: &'a Fixture, out: &'a Path, cache: &'a Path) -> Vec<String> {
    [
        "train",
        "--samples",
        f.train.to_str().unwrap(),
        "--val-samples",
        f.val.to_str().unwrap(),
        "--videos",
        f.videos.to_str().unwrap(),
        "--init",
        "random",
        "--input",
        "flow2",
        "--input-size",
        "32",
        "--crop-size",
        "40",
        "--batch",
        "2",
        "--epochs",
        "2",
        "--seed",
        SEED,
        "--backend",
        "cpu",
        "--cache",
        cache.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]
    .map(String::from)
    .to_vec()
}

fn run_train(args: &[String], extra: &[&str]) -> Output {
    let mut all: Vec<&str> = args.iter().map(String::as_str).collect();
    all.extend(extra);
    common::dtp_output(&all)
}

/// The fixture outlives the tests (nothing runs after the last one), so
/// each run removes those of earlier runs whose process has ended (Linux,
/// where /proc tells).
fn remove_stale_fixtures() {
    let prefix = "dtp-train-cli-fixture-";
    let Ok(entries) = std::fs::read_dir(std::env::temp_dir()) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name.strip_prefix(prefix) else {
            continue;
        };
        let ended = Path::new("/proc").is_dir() && !Path::new("/proc").join(pid).exists();
        if ended {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// Samples of the clip, split 4 / 2, and one complete run (which fills the cache).
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        remove_stale_fixtures();
        let dir = common::temp_dir("train-cli", "fixture");
        let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo");
        let videos = dir.join("videos");
        std::fs::create_dir_all(&videos).unwrap();
        std::fs::copy(assets.join("vtest_clip.mp4"), videos.join("vtest_clip.mp4")).unwrap();
        let all = dir.join("all.csv");
        common::dtp_ok(&[
            "annotate",
            "--video",
            videos.join("vtest_clip.mp4").to_str().unwrap(),
            "--detector",
            &format!("file:{}", assets.join("detections.txt").display()),
            "-o",
            dir.join("tracks.txt").to_str().unwrap(),
            "--samples",
            all.to_str().unwrap(),
        ]);
        let text = std::fs::read_to_string(&all).unwrap();
        let mut lines = text.lines();
        let header = lines.next().unwrap();
        // The longest track's first six consecutive samples.
        let mut by_track: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
        for l in lines {
            by_track
                .entry(l.split(',').nth(1).unwrap())
                .or_default()
                .push(l);
        }
        let rows = by_track.values().max_by_key(|v| v.len()).unwrap();
        assert!(rows.len() >= 6, "too few samples in {text}");
        let write = |name: &str, rows: &[&str]| {
            let p = dir.join(name);
            std::fs::write(&p, format!("{header}\n{}\n", rows.join("\n"))).unwrap();
            p
        };
        let (train, val) = (
            write("train.csv", &rows[..4]),
            write("val.csv", &rows[4..6]),
        );
        let mut f = Fixture {
            cache: dir.join("cache"),
            run: dir.join("run"),
            dir,
            videos,
            train,
            val,
            stderr: String::new(),
        };
        f.stderr = common::stderr_ok(&run_train(&train_args(&f, &f.run, &f.cache), &[]));
        f
    })
}

/// Every tensor of a safetensors file, as bits.
fn tensors(path: &Path) -> BTreeMap<String, (Vec<usize>, Vec<u32>)> {
    let w = Weights::open(path).unwrap();
    let keys: Vec<String> = w.keys().map(String::from).collect();
    keys.into_iter()
        .map(|k| {
            let t = w.tensor_any(&k).unwrap();
            let bits = t.data().iter().map(|v| v.to_bits()).collect();
            (k, (t.shape().to_vec(), bits))
        })
        .collect()
}

fn metadata(path: &Path) -> std::collections::HashMap<String, String> {
    dtp::models::Weights::open(path).unwrap().metadata().clone()
}

#[test]
fn a_run_writes_checkpoint_best_log_and_curve() {
    let f = fixture();
    assert!(
        f.stderr.contains("computed from") && !f.stderr.contains("computed from 0 flows"),
        "{}",
        f.stderr
    );
    let ckpt = f.run.join("checkpoint.safetensors");
    let t = tensors(&ckpt);
    assert_eq!(t["conv1.weight"].0, [64, 4, 7, 7]);
    assert_eq!(t["adam.m.conv1.weight"].0, [64, 4, 7, 7]);
    assert!(t.contains_key("adam.v.fc.bias"));
    let meta = metadata(&ckpt);
    for (k, v) in [
        ("epoch", "2"),
        ("position", "0"),
        ("adam_step", "4"),
        ("seed", SEED),
        ("input", "\"flow2\""),
        ("target", "\"correction\""),
        ("input_size", "32"),
        ("bn", "\"partial\""),
    ] {
        assert_eq!(
            meta.get(k).map(String::as_str),
            Some(v),
            "metadata {k}: {meta:?}"
        );
    }
    assert!(meta.contains_key("lr") && meta.contains_key("rng"));

    // best.safetensors is plain weights for `dtp forecast`, with its input size.
    let best = f.run.join("best.safetensors");
    let model = dtp::models::DtpModel::load(&best).unwrap();
    assert_eq!(
        (
            model.net.in_channels,
            model.input_size,
            model.input,
            model.target
        ),
        (4, 32, DtpInput::Flow(2), dtp::models::DtpTarget::Correction)
    );

    let log = std::fs::read_to_string(f.run.join("log.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l["epoch"], i + 1);
        assert!(l["train_loss"].as_f64().unwrap() > 0.0);
        let v = &l["val"];
        assert_eq!(v["samples"], 2);
        for k in ["mse", "de5", "de10", "de15", "cv_mse", "cv_de15"] {
            assert!(v[k].as_f64().unwrap() > 0.0, "{k} in {l}");
        }
        assert!(l["lr"].as_f64().unwrap() == 1e-5 && l["seconds"].as_f64().is_some());
    }
    // CV's error does not depend on the model.
    assert_eq!(lines[0]["val"]["cv_mse"], lines[1]["val"]["cv_mse"]);

    let png = image::open(f.run.join("loss.png")).unwrap();
    assert_eq!((png.width(), png.height()), (640, 400));
}

#[test]
fn stopped_mid_epoch_and_resumed_is_bit_identical() {
    let f = fixture();
    let out = f.dir.join("resumed");
    let _ = std::fs::remove_dir_all(&out);
    let args = train_args(f, &out, &f.cache);
    // Epoch 2's first batch of two: mid-epoch.
    let err = common::stderr_ok(&run_train(
        &args,
        &["--checkpoint-every", "1", "--stop-after-batches", "3"],
    ));
    // The cache was filled by the first run: no flow now.
    assert!(err.contains("0 computed from 0 flows"), "{err}");
    let meta = metadata(&out.join("checkpoint.safetensors"));
    assert_eq!(
        (meta["epoch"].as_str(), meta["position"].as_str()),
        ("1", "1")
    );
    // Without --resume the run does not overwrite it.
    let again = run_train(&args, &[]);
    let msg = String::from_utf8_lossy(&again.stderr);
    assert!(!again.status.success() && msg.contains("--resume"), "{msg}");
    common::stderr_ok(&run_train(&args, &["--resume"]));
    for name in ["checkpoint.safetensors", "best.safetensors"] {
        let (a, b) = (tensors(&f.run.join(name)), tensors(&out.join(name)));
        assert_eq!(a.len(), b.len(), "{name}");
        for (k, v) in &a {
            assert!(b[k] == *v, "{name}: tensor {k} differs after the resume");
        }
    }
    let losses = |p: &Path| -> Vec<serde_json::Value> {
        std::fs::read_to_string(p.join("log.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                v["train_loss"].clone()
            })
            .collect()
    };
    assert_eq!(losses(&f.run), losses(&out));
    // A resume with other settings would not be the same run.
    let mut other = args.clone();
    let i = other.iter().position(|a| a == "--seed").unwrap();
    other[i + 1] = "8".into();
    let res = run_train(&other, &["--resume"]);
    let msg = common::stderr_failed(&res);
    assert!(msg.contains("other settings"), "{msg}");
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn one_run_per_folder_and_a_stale_lock_is_taken_over() {
    use dtp::data::lock::FolderLock;
    let f = fixture();
    let out = common::temp_dir("train-cli", "locked");
    let me = format!("pid {}", std::process::id());
    // A live holder (this test): refused, naming it, nothing written.
    let held = FolderLock::acquire(&out, "the test").unwrap();
    let res = run_train(&train_args(f, &out, &f.cache), &[]);
    let msg = common::stderr_failed(&res);
    assert!(
        msg.contains("another run is writing here") && msg.contains(&me),
        "{msg}"
    );
    assert!(!out.join("best.safetensors").exists() && !out.join("log.jsonl").exists());
    // Another run's crop cache, being filled: refused too.
    let cache = common::temp_dir("train-cli", "locked-cache");
    let filling = FolderLock::acquire(&cache, "the test").unwrap();
    let other = common::temp_dir("train-cli", "locked-other");
    let res = run_train(&train_args(f, &other, &cache), &[]);
    let msg = common::stderr_failed(&res);
    assert!(
        msg.contains(cache.to_str().unwrap()) && msg.contains(&me),
        "{msg}"
    );
    drop((held, filling));
    // The file a killed run left: nobody holds it, so the run goes on.
    let lock = out.join(".dtp.lock");
    std::fs::write(&lock, "pid 4000000, started 1 (Unix time), dtp train -o").unwrap();
    // And the temporary it was writing: removed, and said.
    let stale = out.join(".checkpoint.safetensors.tmp4000000-0");
    std::fs::write(&stale, "half a checkpoint").unwrap();
    let msg = common::stderr_ok(&run_train(&train_args(f, &out, &f.cache), &[]));
    assert!(
        msg.contains("taking over the lock") && msg.contains("pid 4000000"),
        "{msg}"
    );
    assert!(out.join("best.safetensors").exists() && !lock.exists());
    assert!(
        !stale.exists() && msg.contains("left by a run that ended"),
        "{msg}"
    );
    for d in [out, cache, other] {
        std::fs::remove_dir_all(d).ok();
    }
}

/// Every file under `from`, copied to `to`.
fn copy_tree(from: &Path, to: &Path) {
    for f in files_under(from) {
        let dest = to.join(f.strip_prefix(from).unwrap());
        std::fs::create_dir_all(dest.parent().unwrap()).unwrap();
        std::fs::copy(&f, dest).unwrap();
    }
}

#[test]
fn a_corrupt_cached_crop_is_computed_again_with_a_warning() {
    let f = fixture();
    let cache = common::temp_dir("train-cli", "corrupt-cache");
    copy_tree(&f.cache, &cache);
    // The case: a value of 1e30 under a valid header.
    let crop = files_under(&cache)
        .into_iter()
        .find(|p| p.extension().is_some_and(|e| e == "crop"))
        .expect("a crop in the cache");
    let good = std::fs::read(&crop).unwrap();
    let mut bad = good.clone();
    let header = 8 + 4 + 16 + 4 + "farneback".len();
    bad[header..header + 4].copy_from_slice(&1e30f32.to_le_bytes());
    std::fs::write(&crop, &bad).unwrap();
    let out = common::temp_dir("train-cli", "corrupt-run");
    let err = common::stderr_ok(&run_train(&train_args(f, &out, &cache), &[]));
    let named = format!("warning: {}: corrupt cached crop", crop.display());
    assert!(err.contains(&named), "no warning naming the crop:\n{err}");
    assert_eq!(
        std::fs::read(&crop).unwrap(),
        good,
        "the crop was not recomputed"
    );
    for d in [cache, out] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn bad_input_is_named_and_leaves_no_file() {
    let f = fixture();
    let dir = common::temp_dir("train-cli", "bad");
    let text = std::fs::read_to_string(&f.train).unwrap();
    let (header, rows) = text.split_once('\n').unwrap();
    let edit = |name: &str, header: &str, rows: &str| {
        let p = dir.join(name);
        std::fs::write(&p, format!("{header}\n{rows}")).unwrap();
        p
    };
    // Row `row` (0-based, so line row + 2) with column `col` set to `value`.
    let set = |row: usize, col: &str, value: &str| {
        let i = header.split(',').position(|c| c == col).unwrap();
        let mut lines: Vec<String> = rows.lines().map(String::from).collect();
        let mut cells: Vec<String> = lines[row].split(',').map(String::from).collect();
        cells[i] = value.into();
        lines[row] = cells.join(",");
        lines.join("\n")
    };
    let nan = edit("nan.csv", header, &set(1, "e_x_5", "NaN"));
    let missing_col = edit("col.csv", &header.replace(",e_y_7", ""), rows);
    let outside = {
        let moved = set(1, "box_8_x1", "2000");
        edit("outside.csv", header, &moved)
    };
    let no_video = edit(
        "novideo.csv",
        header,
        &rows.replace("vtest_clip,", "elsewhere,"),
    );
    let other_model = dir.join("other.safetensors");
    let t = dtp::tensor::Tensor::zeros(&[3, 3]);
    dtp::models::weights::save(
        &other_model,
        &[("yolo.0.weight".into(), &t)],
        dtp::models::weights::SaveDtype::F32,
    )
    .unwrap();
    let wrong_conv1 = f.run.join("best.safetensors"); // m = 2, not the ImageNet RGB conv1

    let cases: Vec<(Vec<String>, Vec<&str>)> = vec![
        (
            vec!["--samples".into(), nan.display().to_string()],
            vec!["nan.csv:3:", "NaN"],
        ),
        (
            vec!["--samples".into(), missing_col.display().to_string()],
            vec!["col.csv:1:", "`e_y_7`"],
        ),
        (
            vec!["--samples".into(), outside.display().to_string()],
            vec!["outside.csv:3:", "box_8", "outside"],
        ),
        (
            vec!["--samples".into(), no_video.display().to_string()],
            vec!["novideo.csv:2:", "`elsewhere`"],
        ),
        (
            vec!["--batch".into(), "0".into()],
            vec!["--batch", "from 1 to 4096"],
        ),
        (
            vec!["--init".into(), other_model.display().to_string()],
            vec!["other.safetensors", "conv1.weight"],
        ),
        (
            vec![
                "--init".into(),
                format!("imagenet:{}", wrong_conv1.display()),
            ],
            vec!["best.safetensors", "conv1.weight", "[64, 4, 7, 7]"],
        ),
    ];
    for (i, (change, wanted)) in cases.iter().enumerate() {
        let out = dir.join(format!("out{i}"));
        let cache = dir.join(format!("cache{i}"));
        let mut args = train_args(f, &out, &cache);
        let at = args.iter().position(|a| *a == change[0]).unwrap();
        args[at + 1] = change[1].clone();
        let res = run_train(&args, &[]);
        let msg = String::from_utf8_lossy(&res.stderr);
        assert!(!res.status.success(), "case {i} succeeded: {msg}");
        for w in wanted {
            assert!(msg.contains(w), "case {i}: `{w}` not in: {msg}");
        }
        assert!(
            !out.exists() && !cache.exists(),
            "case {i} left files: {msg}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Every file under `dir`.
fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(files_under(&p));
            } else {
                out.push(p);
            }
        }
    }
    out
}

#[test]
fn a_full_disk_for_the_cache_is_an_error_and_leaves_no_crop() {
    // A file-size limit smaller than one crop (2 x 40 x 40 f32 = 12.8 kB)
    // makes the first crop's write fail part-way, as a full disk does; with
    // SIGXFSZ ignored the write returns an error instead of killing dtp.
    let f = fixture();
    let dir = common::temp_dir("train-cli", "full");
    let (out, cache) = (dir.join("out"), dir.join("cache"));
    let args = train_args(f, &out, &cache);
    let quoted: Vec<String> = args.iter().map(|a| format!("'{a}'")).collect();
    let script = format!(
        "trap '' XFSZ; ulimit -f 16; exec '{}' {}",
        common::dtp_bin().to_string_lossy(),
        quoted.join(" ")
    );
    let res = Command::new("sh").arg("-c").arg(&script).output().unwrap();
    let msg = String::from_utf8_lossy(&res.stderr);
    assert!(!res.status.success(), "{msg}");
    assert!(
        msg.contains(".crop") && msg.contains("cannot write"),
        "{msg}"
    );
    let left = files_under(&cache);
    assert!(left.is_empty(), "files left in the cache: {left:?}");
    assert!(!out.join("checkpoint.safetensors").exists());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn forecast_feeds_best_weights_crops_of_their_input_size() {
    use dtp::train::cache::{CropCache, CropKey};
    // `dtp forecast` with best.safetensors (input size 32) on the clip: its
    // DTP forecast of a validation sample is Lcv + C, C the network on the
    // cached 32x32 crops that validation scored (flow on the device there,
    // on the CPU here, hence the tolerance).
    let f = fixture();
    let dir = common::temp_dir("train-cli", "forecast");
    let val = dtp::train::data::read_samples(&f.val, DtpInput::Flow(2)).unwrap();
    let s = &val[0];
    let csv = dir.join("forecast.csv");
    // The clip runs at 10 fps: step t is frame floor(t * 10 / 15 + 1/2).
    let frames = (s.step * 10).div_ceil(15) + 1;
    common::dtp_ok(&[
        "forecast",
        "--video",
        f.videos.join("vtest_clip.mp4").to_str().unwrap(),
        "--tracks",
        f.dir.join("tracks.txt").to_str().unwrap(),
        "--dtp-weights",
        f.run.join("best.safetensors").to_str().unwrap(),
        "--frames",
        &frames.to_string(),
        "-o",
        csv.to_str().unwrap(),
    ]);
    let text = std::fs::read_to_string(&csv).unwrap();
    let row: Vec<f64> = text
        .lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .map(|c| c.parse().unwrap_or(f64::NAN))
                .collect::<Vec<f64>>()
        })
        .find(|r| r[0] == s.step as f64 && r[1].to_string() == s.track)
        .unwrap_or_else(|| {
            panic!(
                "no forecast of track {} at step {}:\n{text}",
                s.track, s.step
            )
        });
    let cache = CropCache::open(
        &f.cache,
        DtpInput::Flow(2),
        &dtp::flow::FlowBackend::Farneback,
    )
    .unwrap();
    let mut stack = Vec::new();
    for (step, bbox) in s.crop_steps(2) {
        let key = CropKey {
            video: &s.video,
            track: &s.track,
            step,
            size: 32,
            bbox,
        };
        stack.extend_from_slice(cache.get(&key).unwrap().unwrap().data());
    }
    let x = dtp::tensor::Tensor::new(vec![1, 4, 32, 32], stack).unwrap();
    let model = dtp::models::DtpModel::load(&f.run.join("best.safetensors")).unwrap();
    let c = model.net.forward_cpu(&x).unwrap();
    // Lcv from the samples CSV: the cv_ columns.
    let all = std::fs::read_to_string(&f.val).unwrap();
    let header: Vec<&str> = all.lines().next().unwrap().split(',').collect();
    let cells: Vec<&str> = all.lines().nth(s.line - 1).unwrap().split(',').collect();
    let cell = |name: &str| -> f64 {
        cells[header.iter().position(|h| *h == name).unwrap()]
            .parse()
            .unwrap()
    };
    let mut worst = 0f64;
    for k in 1..=15 {
        let want_x = cell(&format!("cv_x_{k}")) + c.data()[k - 1] as f64;
        let want_y = cell(&format!("cv_y_{k}")) + c.data()[14 + k] as f64;
        let (got_x, got_y) = (row[4 + 2 * (k - 1)], row[5 + 2 * (k - 1)]);
        worst = worst
            .max((got_x - want_x).abs())
            .max((got_y - want_y).abs());
    }
    eprintln!(
        "worst |forecast - (Lcv + C)| = {worst:.4} px, |C| up to {:.3}",
        c.data().iter().fold(0f32, |a, v| a.max(v.abs()))
    );
    // Crops at 224 instead of 32 move these forecasts by 0.2-0.4 px.
    assert!(worst < 0.01, "worst difference {worst} px");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn on_the_device_it_matches_the_cpu_and_resumes_bit_identically() {
    let f = fixture();
    let gpu_args = |out: &Path| {
        let mut a = train_args(f, out, &f.cache);
        let i = a.iter().position(|x| x == "--backend").unwrap();
        a[i + 1] = "gpu".into();
        a
    };
    let (whole, resumed) = (f.dir.join("gpu-whole"), f.dir.join("gpu-resumed"));
    for d in [&whole, &resumed] {
        let _ = std::fs::remove_dir_all(d);
    }
    common::stderr_ok(&run_train(&gpu_args(&whole), &[]));
    common::stderr_ok(&run_train(
        &gpu_args(&resumed),
        &["--checkpoint-every", "1", "--stop-after-batches", "1"],
    ));
    common::stderr_ok(&run_train(&gpu_args(&resumed), &["--resume"]));
    let (a, b) = (
        tensors(&whole.join("checkpoint.safetensors")),
        tensors(&resumed.join("checkpoint.safetensors")),
    );
    for (k, v) in &a {
        assert!(
            b[k] == *v,
            "tensor {k} differs after the resume on the device"
        );
    }
    // The same run on the CPU references: losses and validation agree.
    let numbers = |p: &Path| -> Vec<f64> {
        std::fs::read_to_string(p.join("log.jsonl"))
            .unwrap()
            .lines()
            .flat_map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                [
                    v["train_loss"].as_f64().unwrap(),
                    v["val"]["mse"].as_f64().unwrap(),
                ]
            })
            .collect()
    };
    for (g, c) in numbers(&whole).iter().zip(numbers(&f.run)) {
        assert!((g - c).abs() <= 1e-4 * c.abs(), "device {g} vs CPU {c}");
    }
    for d in [&whole, &resumed] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn killed_for_real_and_resumed_is_bit_identical() {
    // SIGKILL as soon as the first mid-epoch checkpoint is on disk, wherever
    // the run then is (in a batch, in a checkpoint write): the checkpoint
    // left behind resumes to the uninterrupted run's tensors.
    let f = fixture();
    let out = f.dir.join("killed");
    let _ = std::fs::remove_dir_all(&out);
    let args = train_args(f, &out, &f.cache);
    let mut child = common::dtp_command()
        .args(&args)
        .args(["--checkpoint-every", "1"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let ckpt = out.join("checkpoint.safetensors");
    let start = std::time::Instant::now();
    while !ckpt.exists() && start.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(ckpt.exists(), "no checkpoint within two minutes");
    common::stderr_ok(&run_train(&args, &["--resume"]));
    let (a, b) = (
        tensors(&f.run.join("checkpoint.safetensors")),
        tensors(&ckpt),
    );
    for (k, v) in &a {
        assert!(b[k] == *v, "tensor {k} differs after the kill and resume");
    }
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn lr_drops_at_the_epoch_asked_and_no_augment_trains_on_forecaster_crops() {
    let f = fixture();
    let out = f.dir.join("drop");
    let _ = std::fs::remove_dir_all(&out);
    let args = train_args(f, &out, &f.cache);
    let err = common::stderr_ok(&run_train(
        &args,
        &["--lr-drop-epoch", "2", "--augment", "none"],
    ));
    // Training now needs 32x32 crops of the training samples: computed, the
    // validation's (also 32x32) reused.
    assert!(!err.contains("computed from 0 flows"), "{err}");
    let lrs: Vec<f64> = std::fs::read_to_string(out.join("log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["lr"]
                .as_f64()
                .unwrap()
        })
        .collect();
    assert_eq!(lrs[0], 1e-5);
    assert!((lrs[1] - 1e-6).abs() < 1e-15, "{lrs:?}");
    let meta = metadata(&out.join("checkpoint.safetensors"));
    assert_eq!(meta["augment"], "\"none\"");
    let lr: f64 = meta["lr"].trim_matches('"').parse().unwrap();
    assert_eq!(lr, lrs[1]);
    std::fs::remove_dir_all(&out).ok();
}

/// Whatever lies under a final name in `out` is whole: it loads.
fn assert_outputs_whole(out: &Path) {
    for name in ["checkpoint.safetensors", "best.safetensors"] {
        let p = out.join(name);
        if p.exists() {
            assert!(!tensors(&p).is_empty(), "{} holds no tensors", p.display());
            assert!(
                metadata(&p).contains_key("input"),
                "{} lacks its metadata",
                p.display()
            );
        }
    }
    let log = out.join("log.jsonl");
    if log.exists() {
        for line in std::fs::read_to_string(&log).unwrap().lines() {
            serde_json::from_str::<serde_json::Value>(line)
                .unwrap_or_else(|e| panic!("{}: `{line}`: {e}", log.display()));
        }
    }
    let png = out.join("loss.png");
    if png.exists() {
        image::open(&png).unwrap_or_else(|e| panic!("{}: {e}", png.display()));
    }
}

#[test]
fn ctrl_c_during_a_checkpoint_write_leaves_every_file_whole() {
    // SIGINT (what Ctrl-C sends) the moment a checkpoint's temporary file
    // appears, three times over: each final name holds the old file or the
    // new, never part of one, and the run then resumes to its end.
    let f = fixture();
    let out = f.dir.join("interrupted");
    let _ = std::fs::remove_dir_all(&out);
    let args = train_args(f, &out, &f.cache);
    let mut during_write = 0;
    for _ in 0..3 {
        let resume: &[&str] = if out.join("checkpoint.safetensors").exists() {
            &["--resume"]
        } else {
            &[]
        };
        let mut child = common::dtp_command()
            .args(&args)
            .args(["--checkpoint-every", "1"])
            .args(resume)
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let start = std::time::Instant::now();
        let writing = || {
            std::fs::read_dir(&out).is_ok_and(|d| {
                d.flatten().any(|e| {
                    e.file_name()
                        .to_string_lossy()
                        .starts_with(".checkpoint.safetensors.tmp")
                })
            })
        };
        let mut hit = false;
        while start.elapsed().as_secs() < 120 && child.try_wait().unwrap().is_none() {
            if writing() {
                hit = true;
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        let pid = child.id().to_string();
        Command::new("kill").args(["-INT", &pid]).status().unwrap();
        let status = child.wait().unwrap();
        if hit && !status.success() {
            during_write += 1;
        }
        assert_outputs_whole(&out);
        // The interrupted write's temporary file is not under a final name;
        // clear it so the next round sees only its own.
        for e in std::fs::read_dir(&out).unwrap().flatten() {
            if e.file_name().to_string_lossy().starts_with(".checkpoint") {
                std::fs::remove_file(e.path()).unwrap();
            }
        }
    }
    assert!(
        during_write > 0,
        "no SIGINT landed while a checkpoint was being written"
    );
    let resume: &[&str] = if out.join("checkpoint.safetensors").exists() {
        &["--resume"]
    } else {
        &[]
    };
    common::stderr_ok(&run_train(&args, resume));
    assert_outputs_whole(&out);
    std::fs::remove_dir_all(&out).ok();
}

/// One mutation of `good`: bit flips (half of them in the first 4 KiB,
/// where the headers are), a cut, a header length replaced, bytes inserted
/// or removed, or a digit of the header changed.
fn mutate(good: &[u8], rng: &mut rand_chacha::ChaCha8Rng) -> Vec<u8> {
    use rand::Rng;
    let mut b = good.to_vec();
    let head = b.len().min(4096);
    match rng.gen_range(0..6) {
        0 => {
            for _ in 0..rng.gen_range(1..9) {
                let i = if rng.gen_bool(0.5) {
                    rng.gen_range(0..head)
                } else {
                    rng.gen_range(0..b.len())
                };
                b[i] ^= 1 << rng.gen_range(0..8);
            }
        }
        1 => b.truncate(rng.gen_range(0..b.len())),
        2 => {
            let v: u64 = match rng.gen_range(0..3) {
                0 => rng.gen(),
                1 => rng.gen_range(0..b.len() as u64 * 2),
                _ => u64::MAX - rng.gen_range(0..16),
            };
            let at = rng.gen_range(0..head.saturating_sub(8).max(1));
            b[at..at + 8].copy_from_slice(&v.to_le_bytes());
        }
        3 => {
            let at = rng.gen_range(0..head);
            let n = rng.gen_range(1..64);
            let junk: Vec<u8> = (0..n).map(|_| rng.gen()).collect();
            b.splice(at..at, junk);
        }
        4 => {
            let at = rng.gen_range(0..head);
            let n = rng.gen_range(1..64).min(b.len() - at);
            b.drain(at..at + n);
        }
        _ => {
            let digits: Vec<usize> = (0..head).filter(|&i| b[i].is_ascii_digit()).collect();
            if let Some(&i) = digits.get(rng.gen_range(0..digits.len().max(1))) {
                b[i] = b"0123456789-9"[rng.gen_range(0..12)];
            }
        }
    }
    b
}

/// Runs `read` on mutations of `good` (written to `path`) for `seconds`:
/// none may panic, and every error must name the file. A failing input is
/// kept in target/ to be replayed.
fn fuzz(what: &str, good: &[u8], path: &Path, seconds: f64, read: &dyn Fn() -> dtp::Result<()>) {
    use rand::SeedableRng;
    let seed = common::seed(0xF022);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let start = std::time::Instant::now();
    let (mut runs, mut refused) = (0usize, 0usize);
    while start.elapsed().as_secs_f64() < seconds {
        let bytes = mutate(good, &mut rng);
        std::fs::write(path, &bytes).unwrap();
        let got = std::panic::catch_unwind(std::panic::AssertUnwindSafe(read));
        let failed = match &got {
            Err(_) => Some("panicked".to_string()),
            Ok(Err(e)) if !e.to_string().contains(path.to_str().unwrap()) => {
                Some(format!("an error that does not name the file: {e}"))
            }
            _ => None,
        };
        if let Some(why) = failed {
            let keep = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("target")
                .join(format!("fuzz-{what}-{seed}-{runs}"));
            std::fs::write(&keep, &bytes).unwrap();
            panic!(
                "{what}, mutation {runs} (seed {seed}): {why}; input kept in {}",
                keep.display()
            );
        }
        refused += usize::from(matches!(got, Ok(Err(_))));
        runs += 1;
    }
    eprintln!("{what}: {runs} mutations in {seconds} s, {refused} refused, none panicked");
}

#[test]
fn the_checkpoint_and_crop_readers_survive_mutations() {
    // DTP_FUZZ_SECONDS per reader (CI's bounded loop: the default).
    let seconds: f64 = std::env::var("DTP_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(15.0);
    let f = fixture();
    let dir = common::temp_dir("train-cli", "fuzz");
    // The checkpoint --resume reads.
    let good = std::fs::read(f.run.join("checkpoint.safetensors")).unwrap();
    let path = dir.join("checkpoint.safetensors");
    fuzz("checkpoint", &good, &path, seconds, &|| {
        dtp::train::checkpoint::check_checkpoint(&path)
    });
    // A cached crop, read with the key it was stored under (its path and
    // its header's box).
    let crop = files_under(&f.cache)
        .into_iter()
        .find(|p| p.extension().is_some_and(|e| e == "crop"))
        .unwrap();
    let good = std::fs::read(&crop).unwrap();
    let rel = crop.strip_prefix(&f.cache).unwrap();
    let parts: Vec<String> = rel
        .iter()
        .map(|c| c.to_string_lossy().into_owned())
        .collect();
    let (step, size) = parts[2].trim_end_matches(".crop").split_once('-').unwrap();
    let f32_at = |i: usize| f32::from_le_bytes(good[i..i + 4].try_into().unwrap());
    let key = dtp::train::cache::CropKey {
        video: &parts[0],
        track: &parts[1],
        step: step.parse().unwrap(),
        size: size.parse().unwrap(),
        bbox: dtp::trajectory::BBox::new(f32_at(12), f32_at(16), f32_at(20), f32_at(24)),
    };
    let cache = dtp::train::cache::CropCache::open(
        &dir,
        DtpInput::Flow(2),
        &dtp::flow::FlowBackend::Farneback,
    )
    .unwrap();
    let path = cache.path(&key);
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, &good).unwrap();
    assert!(
        matches!(
            cache.load(&key).unwrap(),
            dtp::train::cache::Stored::Valid(_)
        ),
        "the key does not match the crop"
    );
    fuzz("crop", &good, &path, seconds, &|| cache.get(&key).map(drop));
    std::fs::remove_dir_all(&dir).ok();
}
