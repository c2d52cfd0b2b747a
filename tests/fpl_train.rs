//! `dtp train --model fpl` end to end on small synthetic JAAD tracks: the
//! run's files, resume bit for bit, the device beside the CPU, `dtp train
//! score` on its weights, and the errors a user meets (docs/fpl.md).

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{dtp_ok, dtp_output, stderr_failed};

struct Fixture {
    dir: PathBuf,
    train: PathBuf,
    test: PathBuf,
}

/// One pedestrian walking a curve at 30 fps: `frames` boxes, 60 px wide.
fn walk(frames: u32, x0: f32, vx: f32, curve: f32) -> common::JaadBoxes {
    (0..frames)
        .map(|f| {
            let t = f as f32;
            let x = x0 + vx * t + curve * t * t / 100.0;
            let y = 300.0 + 0.3 * t - curve * t / 10.0;
            (f, x, y, x + 60.0, y + 150.0 + 0.2 * t, false)
        })
        .collect()
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = common::temp_dir("fpl-train", "fixture");
        let csv = |name: &str, tracks: &[(&str, &str, common::JaadBoxes)]| {
            let xml = dir.join(format!("{name}.xml"));
            std::fs::write(&xml, common::jaad_xml(name, 130, 1920, 1080, tracks)).unwrap();
            let out = dir.join(format!("{name}.csv"));
            dtp_ok(&[
                "dataset",
                "--jaad",
                xml.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ]);
            out
        };
        let train = csv(
            "video_0001",
            &[
                ("pedestrian", "0_1_1b", walk(130, 200.0, 2.0, 1.0)),
                ("pedestrian", "0_1_2b", walk(130, 900.0, -3.0, -0.5)),
                ("pedestrian", "0_1_3b", walk(130, 1300.0, 1.0, 2.0)),
            ],
        );
        let test = csv(
            "video_0002",
            &[("pedestrian", "0_2_1b", walk(130, 500.0, 2.5, 0.8))],
        );
        Fixture { dir, train, test }
    })
}

fn train_args(f: &Fixture, out: &Path) -> Vec<String> {
    epochs_args(f, out, 3)
}

fn epochs_args(f: &Fixture, out: &Path, epochs: usize) -> Vec<String> {
    let epochs = epochs.to_string();
    [
        "train",
        "--model",
        "fpl",
        "--samples",
        f.train.to_str().unwrap(),
        "--val-fraction",
        "0.34",
        "--test-samples",
        f.test.to_str().unwrap(),
        "--epochs",
        &epochs,
        "--batch",
        "16",
        "--seed",
        "3",
        "-o",
        out.to_str().unwrap(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

fn with(args: &[String], extra: &[&str]) -> Vec<String> {
    let mut a = args.to_vec();
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

/// Every tensor of a safetensors file, as bits.
fn tensors(path: &Path) -> BTreeMap<String, Vec<u32>> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(n, v)| {
            let bits = v
                .data()
                .chunks(4)
                .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
                .collect();
            (n, bits)
        })
        .collect()
}

fn report(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn a_run_writes_its_files_and_resumes_bit_for_bit() {
    let f = fixture();
    let whole = f.dir.join("whole");
    let _ = std::fs::remove_dir_all(&whole);
    let args = train_args(f, &whole);
    dtp_ok(&with(&args, &["--backend", "cpu"]));
    for name in [
        "best.safetensors",
        "checkpoint.safetensors",
        "log.jsonl",
        "loss.png",
        "test.json",
    ] {
        assert!(whole.join(name).is_file(), "{name} missing");
    }
    let log = std::fs::read_to_string(whole.join("log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 3, "{log}");
    let test = report(&whole.join("test.json"));
    let methods: Vec<&str> = test["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["method"].as_str().unwrap())
        .collect();
    assert_eq!(methods, ["FPL", "CV", "CA"]);

    // Killed after 5 batches (mid-epoch 2, checkpoints every 2), resumed.
    let split = f.dir.join("split");
    let _ = std::fs::remove_dir_all(&split);
    let args = train_args(f, &split);
    let first = with(
        &args,
        &[
            "--backend",
            "cpu",
            "--checkpoint-every",
            "2",
            "--stop-after-batches",
            "5",
        ],
    );
    dtp_ok(&first);
    dtp_ok(&with(
        &args,
        &["--backend", "cpu", "--checkpoint-every", "2", "--resume"],
    ));
    assert_eq!(
        tensors(&whole.join("best.safetensors")),
        tensors(&split.join("best.safetensors")),
        "the resumed run's best weights differ"
    );
    let strip = |t: &str| -> Vec<serde_json::Value> {
        t.lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                v.as_object_mut().unwrap().remove("seconds");
                v
            })
            .collect()
    };
    let resumed = std::fs::read_to_string(split.join("log.jsonl")).unwrap();
    assert_eq!(strip(&log), strip(&resumed));
    // A resume with other settings is refused, naming them.
    let e = stderr_failed(&dtp_output(&with(
        &args,
        &["--backend", "cpu", "--resume", "--lr", "0.01"],
    )));
    assert!(e.contains("other settings") && e.contains("base_lr"), "{e}");

    // `dtp train score` on the best weights gives test.json's rows.
    let scored = f.dir.join("scored.json");
    dtp_ok(&[
        "train",
        "score",
        "--weights",
        whole.join("best.safetensors").to_str().unwrap(),
        "--samples",
        f.test.to_str().unwrap(),
        "--cache",
        f.dir.join("cache").to_str().unwrap(),
        "--backend",
        "cpu",
        "-o",
        scored.to_str().unwrap(),
    ]);
    assert_eq!(report(&scored)["rows"], test["rows"]);

    // The device trains the same run to nearly the same figures: not bit
    // for bit, as Adam's first steps move a weight by about lr times its
    // gradient's sign, and the biases before batch norms have gradients of
    // rounding size whose sign float32 order flips (docs/fpl.md, parity).
    let dev = f.dir.join("device");
    let _ = std::fs::remove_dir_all(&dev);
    dtp_ok(&train_args(f, &dev));
    let d = report(&dev.join("test.json"));
    let (a, b) = (
        test["rows"][0]["mse"].as_f64().unwrap(),
        d["rows"][0]["mse"].as_f64().unwrap(),
    );
    assert!((a - b).abs() <= 0.1 * a, "CPU MSE {a}, device {b}");
}

#[test]
fn bad_input_is_named() {
    let f = fixture();
    let out = f.dir.join("bad");
    let args = train_args(f, &out);
    // An unknown stream, named with the valid ones.
    let e = stderr_failed(&dtp_output(&with(&args, &["--streams", "loc,gaze"])));
    assert!(e.contains("gaze") && e.contains("pose"), "{e}");
    assert!(!out.exists(), "a refused run left {}", out.display());
    // DTP's options are not silently ignored.
    let e = stderr_failed(&dtp_output(&with(&args, &["--bn", "train"])));
    assert!(e.contains("--bn") && e.contains("DTP"), "{e}");
    // A DTP weights file as FPL's --init, and FPL weights where DTP's go.
    let dtp_weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/dtp_vtest.safetensors");
    let e = stderr_failed(&dtp_output(&with(
        &args,
        &["--init", dtp_weights.to_str().unwrap()],
    )));
    assert!(e.contains("DTP weights file"), "{e}");
    let fpl = f.dir.join("fpl-init");
    let _ = std::fs::remove_dir_all(&fpl);
    dtp_ok(&with(&epochs_args(f, &fpl, 1), &["--backend", "cpu"]));
    let e = stderr_failed(&dtp_output(&[
        "forecast",
        "--video",
        "missing.mp4",
        "--tracks",
        "missing.txt",
        "--dtp-weights",
        fpl.join("best.safetensors").to_str().unwrap(),
        "-o",
        f.dir.join("never.csv").to_str().unwrap(),
    ]));
    assert!(e.contains("FPL weights file"), "{e}");
    // The pose stream: no videos, then poses missing a frame, then a track
    // with fewer frames than a sample observes.
    let e = stderr_failed(&dtp_output(&with(&args, &["--streams", "loc,pose"])));
    assert!(e.contains("--poses") && e.contains("--videos"), "{e}");
    let (videos, poses) = (f.dir.join("videos"), f.dir.join("poses"));
    std::fs::create_dir_all(&videos).unwrap();
    std::fs::create_dir_all(&poses).unwrap();
    let clip = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo/vtest_clip.mp4");
    for v in ["video_0001", "video_0002"] {
        std::fs::copy(&clip, videos.join(format!("{v}.mp4"))).unwrap();
        let header = format!("{}\n", dtp::data::poses::header());
        std::fs::write(poses.join(format!("{v}.csv")), header).unwrap();
    }
    let pose_args = [
        "--streams",
        "loc,pose",
        "--videos",
        videos.to_str().unwrap(),
        "--poses",
        poses.to_str().unwrap(),
    ];
    // JAAD's ped ids need the annotations that number dtp pose's tracks.
    let e = stderr_failed(&dtp_output(&with(&args, &pose_args)));
    assert!(
        e.contains("0_1_") && e.contains("--jaad-annotations"),
        "{e}"
    );
    std::fs::remove_file(poses.join("video_0002.csv")).unwrap();
    let e = stderr_failed(&dtp_output(&with(&args, &pose_args)));
    assert!(
        e.contains("video_0002.csv") && e.contains("dtp pose"),
        "{e}"
    );
}
