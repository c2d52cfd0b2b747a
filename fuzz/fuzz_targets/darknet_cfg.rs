//! `cargo fuzz run darknet_cfg`: the Darknet cfg reader on arbitrary bytes. It
//! must return a network or an error, never panic; what it accepts must size
//! (shapes, weights, multiply-adds) without overflow, and a small one must
//! get random weights and run on the CPU.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;

use dtp::models::darknet::Cfg;
use dtp::models::YoloV3;
use dtp::Tensor;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(cfg) = Cfg::parse(Path::new("fuzz.cfg"), text) else {
        return;
    };
    for s in [1, 32, 416, usize::MAX] {
        let _ = cfg.shapes(s, s);
        let _ = cfg.macs(s, s);
    }
    let n = cfg.weight_floats();
    assert!(n <= dtp::models::darknet::MAX_WEIGHTS);
    // Keep each run cheap: only small networks are built and run.
    if n <= 100_000 && cfg.macs(32, 32).is_ok_and(|m| m < 1_000_000) {
        let model = YoloV3::random(cfg.clone(), 1);
        assert_eq!(model.parameters(), n);
        let _ = model.forward_cpu(&Tensor::zeros(&[1, cfg.channels, 32, 32]));
    }
});
