//! Any bytes through the JAAD reader and, when they parse, the protocol and
//! both baselines: errors are fine, panics are not.
#![no_main]

use std::path::Path;

use dtp::data::jaad::{jaad_samples, parse_jaad, JaadParams};
use dtp::trajectory::{
    constant_acceleration, constant_velocity, CaParams, CvParams, MetricsAccumulator,
};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(video) = parse_jaad(text, Path::new("fuzz.xml")) else {
        return;
    };
    let videos = [video];
    let all = JaadParams {
        labels: vec!["pedestrian".into(), "ped".into(), "people".into()],
        ..JaadParams::default()
    };
    let Ok(samples) = jaad_samples(&videos, &all) else {
        return;
    };
    let mut acc = MetricsAccumulator::new();
    for s in &samples {
        acc.add(&constant_velocity(&s.past, &CvParams::default()), &s.future);
        acc.add(
            &constant_acceleration(&s.past, &CaParams::default()),
            &s.future,
        );
    }
    let _ = acc.finish();
});
