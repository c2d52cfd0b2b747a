//! Shared test helpers: one poisoned GPU per test binary, fresh seeds, and
//! comparison with a message that names the worst element.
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
    eprintln!("SKIPPED: {msg}");
}
