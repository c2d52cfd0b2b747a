//! Outputs: every subcommand writes through the one atomic writer. A failed
//! write (a full disk, forced here with a file-size limit, which also stops
//! root) keeps the old content and leaves no temporary; FIFOs and devices
//! are written in place and symlinks through; a missing folder or a path
//! given twice is refused before any work; a command's outputs are written
//! all or none; a batch merge checks its shards before writing; a reused
//! PNG render folder holds only this run's steps; Ctrl-C removes temporaries.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const ASSETS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/demo");

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `dtp ARGS` with writes past `kib` KiB failing as on a full disk (EFBIG;
/// SIGXFSZ ignored so the write returns the error).
fn dtp_with_file_limit(kib: u32, args: &[&str]) -> Output {
    Command::new("bash")
        .arg("-c")
        .arg(format!("trap '' XFSZ; ulimit -f {kib}; exec \"$0\" \"$@\""))
        .arg(common::dtp_bin())
        .args(args)
        .output()
        .unwrap()
}

/// A full device (as /dev/full: major 1, minor 7) of this test's own, made
/// with mknod where we may (root), so that a regression that replaces the
/// node replaces this copy and not the machine's /dev/full; else /dev/full.
fn full_device(dir: &Path) -> PathBuf {
    let node = dir.join("full");
    let made = Command::new("mknod")
        .args([s(&node), "c", "1", "7"])
        .status()
        .is_ok_and(|st| st.success());
    if made {
        node
    } else {
        PathBuf::from("/dev/full")
    }
}

/// Names in `dir` starting with '.': temporaries left behind.
fn hidden(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect()
}

fn track_args(out: &Path) -> Vec<String> {
    [
        "track",
        "--detections",
        &format!("{ASSETS}/detections.txt"),
        "--fps",
        "30",
        "-o",
        s(out),
    ]
    .map(String::from)
    .to_vec()
}

fn run(args: &[String]) -> Output {
    common::dtp_output(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

/// A JAAD annotation folder with one long walker: a CSV of a few KiB.
fn jaad(dir: &Path) -> PathBuf {
    let ann = dir.join("annotations");
    std::fs::create_dir_all(&ann).unwrap();
    let boxes: common::JaadBoxes = (0..120)
        .map(|f| {
            let x = 100.0 + 3.0 * f as f32;
            (f, x, 200.0, x + 40.0, 300.0, false)
        })
        .collect();
    std::fs::write(
        ann.join("video_0001.xml"),
        common::jaad_xml(
            "video_0001",
            120,
            1920,
            1080,
            &[("pedestrian", "0_1_1b", boxes)],
        ),
    )
    .unwrap();
    ann
}

#[test]
fn dataset_out_keeps_its_old_content_on_a_full_disk_and_leaves_no_temporary() {
    let dir = common::temp_dir("outputs", "dataset");
    let ann = jaad(&dir);
    let csv = dir.join("samples.csv");
    let args = [
        "dataset",
        "--jaad",
        s(&ann),
        "--split",
        "all",
        "--out",
        s(&csv),
    ];
    common::dtp_ok(&args);
    let full = std::fs::read(&csv).unwrap();
    assert!(
        full.len() > 4096,
        "the CSV is {} bytes: too small for the test",
        full.len()
    );
    std::fs::write(&csv, "old content\n").unwrap();
    let err = common::stderr_failed(&dtp_with_file_limit(2, &args));
    assert_eq!(std::fs::read(&csv).unwrap(), b"old content\n");
    assert!(err.contains(s(&csv)), "the error names the output: {err}");
    assert!(!err.contains(".tmp"), "the error names a temporary: {err}");
    assert_eq!(
        hidden(&dir),
        Vec::<String>::new(),
        "temporaries left behind"
    );
}

#[test]
fn every_writer_keeps_the_old_file_on_a_full_disk() {
    // Tracks (MOT text) and .flo through the same writer.
    let dir = common::temp_dir("outputs", "full");
    let out = dir.join("tracks.txt");
    std::fs::write(&out, "old\n").unwrap();
    let err = common::stderr_failed(&dtp_with_file_limit(
        1,
        &track_args(&out)
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    ));
    assert_eq!(std::fs::read(&out).unwrap(), b"old\n", "{err}");
    let (a, b) = frames(&dir);
    let flo = dir.join("a.flo");
    std::fs::write(&flo, "old\n").unwrap();
    let err = common::stderr_failed(&dtp_with_file_limit(1, &flow_args(&a, &b, &flo, None)));
    assert_eq!(std::fs::read(&flo).unwrap(), b"old\n", "{err}");
    assert!(err.contains(s(&flo)) && !err.contains(".tmp"), "{err}");
    assert_eq!(
        hidden(&dir),
        Vec::<String>::new(),
        "temporaries left behind"
    );
}

#[test]
fn a_fifo_output_is_written_in_place() {
    let dir = common::temp_dir("outputs", "fifo");
    let fifo = dir.join("tracks.fifo");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let reader = {
        let fifo = fifo.clone();
        std::thread::spawn(move || std::fs::read(fifo).unwrap())
    };
    common::stderr_ok(&run(&track_args(&fifo)));
    // Before joining: a replaced FIFO would leave the reader waiting.
    use std::os::unix::fs::FileTypeExt;
    let kind = std::fs::symlink_metadata(&fifo).unwrap().file_type();
    assert!(kind.is_fifo(), "the FIFO was replaced: {kind:?}");
    let got = reader.join().unwrap();
    assert!(
        !got.is_empty() && got.ends_with(b"-1,-1,-1\n"),
        "read {} bytes",
        got.len()
    );
}

#[test]
fn dev_full_is_an_error_and_stays_a_device() {
    let full = full_device(&common::temp_dir("outputs", "devfull"));
    let err = common::stderr_failed(&run(&track_args(&full)));
    assert!(err.contains(s(&full)), "{err}");
    use std::os::unix::fs::FileTypeExt;
    let kind = std::fs::symlink_metadata(&full).unwrap().file_type();
    assert!(kind.is_char_device(), "{} is now {kind:?}", full.display());
}

#[test]
fn a_symlink_output_is_written_through() {
    let dir = common::temp_dir("outputs", "symlink");
    let real = dir.join("real.txt");
    std::fs::write(&real, "old\n").unwrap();
    let link = dir.join("link.txt");
    std::os::unix::fs::symlink("real.txt", &link).unwrap();
    // A dangling link creates the file it names.
    let dangling = dir.join("dangling.txt");
    std::os::unix::fs::symlink("new.txt", &dangling).unwrap();
    common::stderr_ok(&run(&track_args(&link)));
    common::stderr_ok(&run(&track_args(&dangling)));
    for (l, target) in [(&link, &real), (&dangling, &dir.join("new.txt"))] {
        assert!(std::fs::symlink_metadata(l)
            .unwrap()
            .file_type()
            .is_symlink());
        let text = std::fs::read_to_string(target).unwrap();
        assert!(
            text.ends_with("-1,-1,-1\n"),
            "{}: {text:?}",
            target.display()
        );
    }
    assert_eq!(hidden(&dir), Vec::<String>::new());
}

/// Two small PNG frames, the second shifted by a pixel.
fn frames(dir: &Path) -> (PathBuf, PathBuf) {
    let (a, b) = (dir.join("a.png"), dir.join("b.png"));
    for (p, dx) in [(&a, 0), (&b, 1)] {
        image::RgbImage::from_fn(32, 24, |x, y| {
            let v = (((x + dx) * 7 + y * 3) % 256) as u8;
            image::Rgb([v, v, v])
        })
        .save(p)
        .unwrap();
    }
    (a, b)
}

fn flow_args<'a>(a: &'a Path, b: &'a Path, out: &'a Path, viz: Option<&'a Path>) -> Vec<&'a str> {
    let mut v = vec![
        "flow",
        "--method",
        "farneback",
        "--backend",
        "cpu",
        s(a),
        s(b),
        "-o",
        s(out),
    ];
    if let Some(z) = viz {
        v.extend(["--viz", s(z)]);
    }
    v
}

#[test]
fn a_missing_output_folder_is_found_before_any_work() {
    // The inputs do not exist either: the output is checked first.
    let dir = common::temp_dir("outputs", "nodir");
    let bad = dir.join("nodir/out.txt");
    let nosuch = dir.join("nosuch");
    let (b, n) = (s(&bad), s(&nosuch));
    let cases: Vec<Vec<&str>> = vec![
        vec!["track", "--detections", n, "--fps", "30", "-o", b],
        vec!["detect", "--video", n, "-o", b],
        vec!["forecast", "--video", n, "--tracks", n, "-o", b],
        vec!["annotate", "--video", n, "-o", b],
        vec!["flow", n, n, "-o", b],
        vec!["dataset", "--jaad", n, "--out", b],
        vec!["convert", "darknet", "--weights", n, "-o", b],
    ];
    for args in cases {
        let err = common::stderr_failed(&common::dtp_output(&args));
        assert!(
            err.contains("nodir") && err.contains("does not exist"),
            "dtp {args:?}: {err}"
        );
    }
}

#[test]
fn a_failed_output_replaces_none_of_the_others() {
    let dir = common::temp_dir("outputs", "allornone");
    let (a, b) = frames(&dir);
    let flo = dir.join("a.flo");
    std::fs::write(&flo, "old\n").unwrap();
    // The folder is checked first; a device that fails at the end too.
    let err = common::stderr_failed(&common::dtp_output(&flow_args(
        &a,
        &b,
        &flo,
        Some(&dir.join("nodir/a.png")),
    )));
    assert!(err.contains("nodir"), "{err}");
    let full = full_device(&dir);
    let err = common::stderr_failed(&common::dtp_output(&flow_args(&a, &b, &flo, Some(&full))));
    assert!(err.contains(s(&full)), "{err}");
    assert_eq!(std::fs::read(&flo).unwrap(), b"old\n", "a.flo was replaced");
    // annotate: tracks and samples.
    let tracks = dir.join("t.txt");
    std::fs::write(&tracks, "old\n").unwrap();
    let video = format!("{ASSETS}/vtest_clip.mp4");
    let dets = format!("file:{ASSETS}/detections.txt");
    for samples in [dir.join("nodir/s.csv"), full.clone()] {
        let err = common::stderr_failed(&common::dtp_output(&[
            "annotate",
            "--video",
            &video,
            "--detector",
            &dets,
            "-o",
            s(&tracks),
            "--samples",
            s(&samples),
        ]));
        assert!(err.contains(s(&samples)), "{err}");
        assert_eq!(
            std::fs::read(&tracks).unwrap(),
            b"old\n",
            "t.txt was replaced"
        );
    }
    // forecast: the CSV and a rendered video.
    let video_out = dir.join("r.mp4");
    std::fs::write(&video_out, "old\n").unwrap();
    let err = common::stderr_failed(&common::dtp_output(&[
        "forecast",
        "--video",
        &video,
        "--tracks",
        &format!("{ASSETS}/tracks.txt"),
        "-o",
        s(&full),
        "--render",
        s(&video_out),
        "--frames",
        "4",
    ]));
    assert!(err.contains(s(&full)), "{err}");
    assert_eq!(
        std::fs::read(&video_out).unwrap(),
        b"old\n",
        "r.mp4 was replaced"
    );
    assert_eq!(hidden(&dir), Vec::<String>::new());
}

#[test]
fn the_same_path_for_two_outputs_is_refused() {
    let dir = common::temp_dir("outputs", "twice");
    let (a, b) = frames(&dir);
    let x = dir.join("x");
    let also_x = dir.join(".").join("x");
    let err = common::stderr_failed(&common::dtp_output(&flow_args(&a, &b, &x, Some(&also_x))));
    assert!(err.contains("same file"), "{err}");
    assert!(!x.exists());
}

/// A y4m video of `frames` frames at 15 fps and MOT detections of one
/// walker through it, in `dir`.
fn batch_inputs(dir: &Path, frames: u32) -> (PathBuf, PathBuf) {
    let (w, h) = (128u32, 72u32);
    let mut v = format!("YUV4MPEG2 W{w} H{h} F15:1 Ip A1:1 C420jpeg\n").into_bytes();
    for f in 0..frames {
        v.extend_from_slice(b"FRAME\n");
        v.extend((0..w * h).map(|i| ((i % w + i / w + f) % 256) as u8));
        v.extend(std::iter::repeat_n(128u8, (w * h / 2) as usize));
    }
    std::fs::create_dir_all(dir.join("dets")).unwrap();
    std::fs::write(dir.join("v.y4m"), v).unwrap();
    let dets: String = (1..=frames)
        .map(|f| format!("{f},-1,{:.1},20,8,24,0.9,-1,-1,-1\n", 10.0 + f as f32))
        .collect();
    std::fs::write(dir.join("dets/v.txt"), dets).unwrap();
    let list = dir.join("list.txt");
    std::fs::write(&list, "v.y4m\n").unwrap();
    (list, dir.join("dets"))
}

#[test]
fn merge_refuses_damaged_shards_and_leaves_its_output_as_it_was() {
    let dir = common::temp_dir("outputs", "merge");
    let (list, dets) = batch_inputs(&dir, 60);
    let shard = dir.join("shard");
    let det = format!("file:{}", dets.display());
    common::dtp_ok(&[
        "annotate",
        "--videos",
        s(&list),
        "--out-dir",
        s(&shard),
        "--detector",
        &det,
        "--min-height",
        "0",
    ]);
    let merged = dir.join("merged");
    let merge = |out: &Path| {
        common::dtp_output(&[
            "annotate",
            "merge",
            "--videos",
            s(&list),
            "--out-dir",
            s(&shard),
            "-o",
            s(out),
        ])
    };
    common::stderr_ok(&merge(&merged));
    let before = std::fs::read(merged.join("summary.json")).unwrap();
    // An empty tracks file in the shard.
    let tracks = shard.join("v.txt");
    let good = std::fs::read(&tracks).unwrap();
    assert!(!good.is_empty(), "the shard found no tracks");
    std::fs::write(&tracks, "").unwrap();
    let err = common::stderr_failed(&merge(&merged));
    assert!(err.contains("v.txt") && err.contains("damaged"), "{err}");
    std::fs::write(&tracks, &good).unwrap();
    // A cut-short summary is damage, not "not annotated yet".
    let summary = shard.join("v.summary.json");
    let text = std::fs::read(&summary).unwrap();
    std::fs::write(&summary, &text[..text.len() / 2]).unwrap();
    let err = common::stderr_failed(&merge(&merged));
    assert!(
        err.contains("v.summary.json") && err.contains("damaged"),
        "{err}"
    );
    assert!(!err.contains("not annotated yet"), "{err}");
    // Neither failed merge touched the merged folder, nor made a new one.
    assert_eq!(std::fs::read(merged.join("summary.json")).unwrap(), before);
    let fresh = dir.join("fresh");
    common::stderr_failed(&merge(&fresh));
    assert!(!fresh.exists(), "a failed merge made {}", fresh.display());
}

#[test]
fn a_reused_render_folder_holds_only_this_runs_steps() {
    let dir = common::temp_dir("outputs", "render");
    let render = dir.join("r");
    let forecast = |frames: &str| {
        common::dtp_output(&[
            "forecast",
            "--video",
            &format!("{ASSETS}/vtest_clip.mp4"),
            "--tracks",
            &format!("{ASSETS}/tracks.txt"),
            "-o",
            s(&dir.join("f.csv")),
            "--render",
            s(&render),
            "--frames",
            frames,
        ])
    };
    let steps = || {
        let mut v: Vec<String> = std::fs::read_dir(&render)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    common::stderr_ok(&forecast("12"));
    let long = steps();
    common::stderr_ok(&forecast("6"));
    let short = steps();
    assert!(short.len() < long.len(), "{short:?} vs {long:?}");
    assert_eq!(
        short,
        long[..short.len()].to_vec(),
        "stale or hidden files left"
    );
    // dtp detect --render: the same, and a failed run keeps the old frames.
    let det = |frames: &str, out: &Path| {
        common::dtp_output(&[
            "detect",
            "--video",
            &format!("{ASSETS}/vtest_clip.mp4"),
            "--backend",
            "cpu",
            "-o",
            s(out),
            "--render",
            s(&render),
            "--frames",
            frames,
        ])
    };
    std::fs::remove_dir_all(&render).unwrap();
    common::stderr_ok(&det("3", &dir.join("d.txt")));
    let long = steps();
    assert_eq!(long, ["000001.png", "000002.png", "000003.png"]);
    common::stderr_ok(&det("2", &dir.join("d.txt")));
    assert_eq!(steps(), long[..2].to_vec(), "stale or hidden files left");
    common::stderr_failed(&det("1", &full_device(&dir)));
    assert_eq!(
        steps(),
        long[..2].to_vec(),
        "a failed run changed the render"
    );
}

#[test]
fn ctrl_c_removes_the_partial_video() {
    let dir = common::temp_dir("outputs", "sigint");
    let mut child = common::dtp_command()
        .args([
            "forecast",
            "--video",
            &format!("{ASSETS}/vtest_clip.mp4"),
            "--tracks",
            &format!("{ASSETS}/tracks.txt"),
            "-o",
            s(&dir.join("f.csv")),
            "--render",
            s(&dir.join("r.mp4")),
        ])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let start = std::time::Instant::now();
    while hidden(&dir).is_empty() && start.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    assert!(
        !hidden(&dir).is_empty(),
        "no partial video within two minutes"
    );
    let kill = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status();
    assert!(kill.unwrap().success());
    let status = child.wait().unwrap();
    use std::os::unix::process::ExitStatusExt;
    // Unless it finished first (then it leaves nothing either).
    if !status.success() {
        assert_eq!(status.code(), Some(130), "{status:?}");
    }
    assert_eq!(
        hidden(&dir),
        Vec::<String>::new(),
        "temporaries after Ctrl-C"
    );
    assert!(
        status.signal().is_none(),
        "killed by the signal, not cleaned up"
    );
}
