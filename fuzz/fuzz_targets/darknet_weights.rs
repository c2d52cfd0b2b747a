//! `cargo fuzz run darknet_weights`: a Darknet cfg, a NUL byte, then the bytes
//! of its `.weights` file. Both readers must return a value or an error, never
//! panic; weights that load must fit the cfg, and a small network must run.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;

use dtp::models::darknet::{parse_weights, Cfg, LayerKind};
use dtp::models::YoloV3;
use dtp::Tensor;

fuzz_target!(|data: &[u8]| {
    let split = data.iter().position(|&b| b == 0).unwrap_or(data.len());
    let Ok(text) = std::str::from_utf8(&data[..split]) else {
        return;
    };
    let Ok(cfg) = Cfg::parse(Path::new("fuzz.cfg"), text) else {
        return;
    };
    let weights = data.get(split + 1..).unwrap_or(&[]);
    let Ok(convs) = parse_weights(Path::new("fuzz.weights"), weights, &cfg) else {
        return;
    };
    for (i, c) in &convs {
        let LayerKind::Conv { filters, .. } = cfg.layers[*i].kind else {
            panic!("weights for layer {i}, not a convolution");
        };
        assert_eq!(c.weight.shape()[0], filters);
        assert!(c.weight.first_non_finite().is_none());
    }
    if cfg.macs(32, 32).is_ok_and(|m| m < 1_000_000) {
        let model = YoloV3::from_darknet(cfg.clone(), convs);
        let _ = model.forward_cpu(&Tensor::zeros(&[1, cfg.channels, 32, 32]));
    }
});
