//! `cargo +nightly fuzz run mot`: the MOT reader on arbitrary bytes. It must
//! return records or a line error, never panic; what it accepts must survive a
//! write/read round trip and be trackable.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;

use dtp::annotate::tracker::{track_mot, TrackerParams};
use dtp::data::mot::{format_mot, parse_mot_bytes, parse_mot_str};

fuzz_target!(|data: &[u8]| {
    let origin = Path::new("fuzz.txt");
    match parse_mot_bytes(data, origin) {
        Ok(records) => {
            let again = parse_mot_str(&format_mot(&records), origin).expect("own output parses");
            assert_eq!(again, records);
            // Keep the tracking cheap: frame gaps are skipped, but cap the work.
            if records.len() <= 64 {
                track_mot(&records, &TrackerParams::default(), f32::MIN).expect("tracks");
            }
        }
        Err(dtp::Error::Line { line, .. }) => assert!(line >= 1),
        Err(e) => panic!("unexpected error kind: {e}"),
    }
});
