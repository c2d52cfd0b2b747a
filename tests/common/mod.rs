//! Shared test helpers: one poisoned GPU per test binary, fresh seeds,
//! comparison with a message that names the worst element, temporary
//! directories, and running the dtp binary.
#![allow(dead_code)]

use std::sync::OnceLock;

use dtp::engine::{Gpu, GpuOptions};
use dtp::tensor::compare;

/// The test adapter (lavapipe in CI), with every new output filled with NaN.
pub fn gpu() -> &'static Gpu {
    static GPU: OnceLock<Gpu> = OnceLock::new();
    GPU.get_or_init(|| {
        Gpu::new(&GpuOptions {
            adapter: None,
            poison: true,
            limits: None,
        })
        .expect("a wgpu adapter (install mesa-vulkan-drivers for lavapipe)")
    })
}

/// A fresh seed per run, printed so a failure can be replayed with DTP_TEST_SEED.
pub fn seed(salt: u64) -> u64 {
    let base = std::env::var("DTP_TEST_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
        });
    let s = base ^ salt.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    eprintln!("seed {s} (DTP_TEST_SEED={base})");
    s
}

pub fn assert_close(what: &str, actual: &[f32], reference: &[f32], tol: f64) {
    assert_eq!(actual.len(), reference.len(), "{what}: length differs");
    let c = compare(actual, reference);
    assert!(c.rel_l2 < tol, "{what}: {c} (tolerance {tol:.1e})");
}

/// A reference fixture is missing: a visible skip, or a failure where
/// `DTP_REQUIRE_REFERENCES` is set (CI makes every fixture first).
pub fn missing_fixture(msg: &str) {
    if std::env::var_os("DTP_REQUIRE_REFERENCES").is_some() {
        panic!("{msg} (DTP_REQUIRE_REFERENCES is set, so this is a failure)");
    }
    skip(msg);
}

/// A visible skip: `SKIPPED: msg` straight to the stream, since the test
/// harness captures `eprintln!` of passing tests.
pub fn skip(msg: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "SKIPPED: {msg}");
}

/// A fresh empty directory for one test: `dtp-<binary>-<name>-<pid>` in
/// the system's temporary directory.
pub fn temp_dir(binary: &str, name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("dtp-{binary}-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The dtp binary under test: this build's, or `DTP_TEST_BIN` (to show that
/// a test fails on an older binary).
pub fn dtp_bin() -> std::ffi::OsString {
    std::env::var_os("DTP_TEST_BIN").unwrap_or_else(|| env!("CARGO_BIN_EXE_dtp").into())
}

/// The dtp binary under test as a command to add arguments, pipes or an
/// environment to.
pub fn dtp_command() -> std::process::Command {
    std::process::Command::new(dtp_bin())
}

/// `dtp ARGS`: its output, whatever the status.
pub fn dtp_output<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> std::process::Output {
    dtp_command().args(args).output().expect("run dtp")
}

/// `dtp ARGS`, which must succeed; its stderr.
pub fn dtp_ok<S: AsRef<std::ffi::OsStr> + std::fmt::Debug>(args: &[S]) -> String {
    let out = dtp_output(args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "dtp {args:?} failed: {stderr}");
    stderr
}

/// The stderr of a dtp run that must have succeeded.
pub fn stderr_ok(out: &std::process::Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "dtp failed: {stderr}");
    stderr
}

/// The stderr of a dtp run that must have failed.
pub fn stderr_failed(out: &std::process::Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "dtp should have failed: {stderr}");
    stderr
}

/// `dtp ARGS --json`-style: must succeed; its stdout as JSON.
pub fn dtp_json(args: &[&str]) -> serde_json::Value {
    let out = dtp_output(args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "dtp {args:?} failed: {stderr}");
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "dtp {args:?}: not JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

/// A box per frame: `(frame, xtl, ytl, xbr, ybr, occluded)`.
pub type JaadBoxes = Vec<(u32, f32, f32, f32, f32, bool)>;

/// A JAAD 2.0 (CVAT) annotation file of `frames` frames at `w x h` with
/// `(label, id, boxes)` tracks.
pub fn jaad_xml(
    name: &str,
    frames: u32,
    w: u32,
    h: u32,
    tracks: &[(&str, &str, JaadBoxes)],
) -> String {
    let mut s = format!(
        "<annotations><version>1.1</version><meta><task><id>1</id><name>{name}</name>\
         <size>{frames}</size><mode>interpolation</mode><labels><label><name>pedestrian</name>\
         </label></labels><original_size><width>{w}</width><height>{h}</height></original_size>\
         </task></meta>\n"
    );
    for (label, id, boxes) in tracks {
        s += &format!("<track label=\"{label}\">\n");
        for &(f, x1, y1, x2, y2, occ) in boxes {
            s += &format!(
                "<box frame=\"{f}\" keyframe=\"1\" occluded=\"{}\" outside=\"0\" xbr=\"{x2}\" \
                 xtl=\"{x1}\" ybr=\"{y2}\" ytl=\"{y1}\"><attribute name=\"id\">{id}</attribute>\
                 </box>\n",
                occ as u8
            );
        }
        s += "</track>\n";
    }
    s + "</annotations>\n"
}
