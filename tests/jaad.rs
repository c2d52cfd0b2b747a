//! The JAAD reader, protocol and CSV: synthetic files for every malformed
//! case, a bounded random-mutation loop, and the real training annotations
//! in ../shared/data/jaad/annotations when they are there.

mod common;

use std::path::{Path, PathBuf};

use dtp::data::csv::{csv_header, write_samples_csv};
use dtp::data::jaad::{
    jaad_samples, parse_jaad, parse_jaad_dom, read_jaad_dir, video_number, JaadParams,
};
use dtp::data::splits::{fold_validation, Split, Subset};
use dtp::trajectory::{constant_acceleration, constant_velocity, CaParams, CvParams};
use dtp::trajectory::{MetricsAccumulator, Sample};
use dtp::Error;

struct BoxSpec {
    frame: u32,
    x: f32,
    occluded: bool,
    outside: bool,
}

fn walk(frames: std::ops::Range<u32>) -> Vec<BoxSpec> {
    frames
        .map(|frame| BoxSpec {
            frame,
            x: 100.0 + 3.0 * frame as f32,
            occluded: false,
            outside: false,
        })
        .collect()
}

/// CVAT XML as JAAD writes it, but one element per line so that errors have
/// line numbers worth checking: line 1 `<annotations>`, lines 2-20 the meta
/// block, then per track a `<track>` line and one line per box.
fn jaad_xml(name: &str, size: u32, tracks: &[(&str, &str, Vec<BoxSpec>)]) -> String {
    let mut s = String::from("<annotations>\n<version>1.1</version>\n<meta>\n<task>\n");
    s += &format!(
        "<id>1</id>\n<name>{name}</name>\n<size>{size}</size>\n<mode>interpolation</mode>\n"
    );
    s += "<labels>\n<label><name>pedestrian</name></label>\n</labels>\n<segments />\n<owner />\n";
    s += "<original_size>\n<width>1920</width>\n<height>1080</height>\n</original_size>\n";
    s += "<video_attributes><time_of_day>daytime</time_of_day><weather>cloudy</weather><location>plaza</location></video_attributes>\n";
    s += "</task>\n</meta>\n";
    for (label, id, boxes) in tracks {
        s += &format!("<track label=\"{label}\">\n");
        for b in boxes {
            s += &format!(
                "<box frame=\"{}\" keyframe=\"1\" occluded=\"{}\" outside=\"{}\" xbr=\"{}\" xtl=\"{}\" ybr=\"450.0\" ytl=\"300.0\"><attribute name=\"id\">{id}</attribute><attribute name=\"old_id\">old_{id}</attribute><attribute name=\"occlusion\">none</attribute></box>\n",
                b.frame, b.occluded as u8, b.outside as u8, b.x + 60.0, b.x
            );
        }
        s += "</track>\n";
    }
    s + "</annotations>\n"
}

/// Line of the first box: after 21 lines of header and the `<track>` line.
const FIRST_BOX_LINE: usize = 22;

fn parse(text: &str) -> dtp::Result<dtp::data::jaad::JaadVideo> {
    parse_jaad(text, Path::new("video_0042.xml"))
}

fn parse_err(text: &str) -> (usize, String) {
    match parse(text) {
        Err(e @ Error::Parse { line, .. }) => (line, e.to_string()),
        other => panic!("expected a parse error, got {other:?}"),
    }
}

#[test]
fn reads_tracks_ids_flags_and_attributes() {
    let mut boxes = walk(0..4);
    boxes[1].occluded = true;
    boxes[3].outside = true;
    let xml = jaad_xml(
        "video_0042",
        100,
        &[
            ("pedestrian", "0_42_1b", boxes),
            ("ped", "0_42_2", walk(10..12)),
        ],
    );
    let v = parse(&xml).unwrap();
    assert_eq!(v.name, "video_0042");
    assert_eq!(v.number, Some(42));
    assert_eq!((v.width, v.height, v.num_frames), (1920, 1080, 100));
    assert_eq!(v.attributes["weather"], "cloudy");
    assert_eq!(v.attributes["location"], "plaza");
    assert_eq!(v.tracks.len(), 2);
    let t = &v.tracks[0];
    assert_eq!(
        (t.track.id.as_str(), t.track.label.as_str()),
        ("0_42_1b", "pedestrian")
    );
    assert_eq!(t.old_id.as_deref(), Some("old_0_42_1b"));
    assert_eq!(t.track.boxes.len(), 4);
    let b = t.track.boxes[1];
    assert_eq!(b.frame, 1);
    assert_eq!(
        (b.bbox.x1, b.bbox.y1, b.bbox.x2, b.bbox.y2),
        (103.0, 300.0, 163.0, 450.0)
    );
    assert!(b.occluded && !b.outside);
    assert!(t.track.boxes[3].outside);
    assert_eq!(v.tracks[1].track.label, "ped");
    assert_eq!(v.tracks_labelled(&["ped".to_string()]).count(), 1);
}

#[test]
fn unsorted_boxes_are_sorted_and_duplicates_named() {
    let mut boxes = walk(0..5);
    boxes.swap(1, 3);
    let v = parse(&jaad_xml("video_0001", 10, &[("pedestrian", "a", boxes)])).unwrap();
    let frames: Vec<u32> = v.tracks[0].track.boxes.iter().map(|b| b.frame).collect();
    assert_eq!(frames, [0, 1, 2, 3, 4]);

    let mut boxes = walk(0..5);
    boxes[4].frame = 2;
    let (line, msg) = parse_err(&jaad_xml("video_0001", 10, &[("pedestrian", "a", boxes)]));
    assert_eq!(line, FIRST_BOX_LINE + 4, "{msg}");
    assert!(msg.contains("second box at frame 2"), "{msg}");
}

#[test]
fn truncated_xml_names_file_and_line() {
    let xml = jaad_xml("video_0001", 10, &[("pedestrian", "a", walk(0..5))]);
    let cut = &xml[..xml.find("<box frame=\"3\"").unwrap() + 20];
    let (line, msg) = parse_err(cut);
    assert_eq!(line, FIRST_BOX_LINE + 3, "{msg}");
    assert!(msg.starts_with("video_0042.xml:25:"), "{msg}");
    assert!(
        msg.contains("malformed XML") && msg.contains("truncated"),
        "{msg}"
    );

    // Cut between elements: the unclosed tags are reported at the end.
    let cut = &xml[..xml.find("</track>").unwrap()];
    let (_, msg) = parse_err(cut);
    assert!(msg.contains("malformed XML"), "{msg}");
}

#[test]
fn missing_attribute_is_named_with_its_line() {
    let xml = jaad_xml("video_0001", 10, &[("pedestrian", "a", walk(0..5))]);
    let bad = xml.replacen(" xtl=\"109\"", "", 1);
    assert_ne!(bad, xml);
    let (line, msg) = parse_err(&bad);
    assert_eq!(line, FIRST_BOX_LINE + 3, "{msg}");
    assert!(msg.contains("no `xtl` attribute"), "{msg}");

    let bad = xml.replacen(" occluded=\"0\"", "", 1);
    let (line, msg) = parse_err(&bad);
    assert_eq!(line, FIRST_BOX_LINE, "{msg}");
    assert!(msg.contains("`occluded`"), "{msg}");

    let bad = xml.replacen("<track label=\"pedestrian\">", "<track>", 1);
    let (line, msg) = parse_err(&bad);
    assert_eq!(line, FIRST_BOX_LINE - 1, "{msg}");
    assert!(msg.contains("`label`"), "{msg}");
}

#[test]
fn text_where_a_number_belongs_is_an_error() {
    let xml = jaad_xml("video_0001", 10, &[("pedestrian", "a", walk(0..5))]);
    for (from, to, what) in [
        (
            "xtl=\"106\"",
            "xtl=\"abc\"",
            "`xtl`: expected a finite number, found \"abc\"",
        ),
        (
            "ybr=\"450.0\"",
            "ybr=\"NaN\"",
            "`ybr`: expected a finite number",
        ),
        (
            "xbr=\"166\"",
            "xbr=\"inf\"",
            "`xbr`: expected a finite number",
        ),
        (
            "xbr=\"166\"",
            "xbr=\"1e308\"",
            "`xbr`: 1e308 is out of range: expected a number from -3.4028235e38 to 3.4028235e38",
        ),
        (
            "frame=\"2\"",
            "frame=\"2.5\"",
            "`frame`: expected a non-negative integer",
        ),
        (
            "frame=\"2\"",
            "frame=\"-2\"",
            "`frame`: expected a non-negative integer",
        ),
    ] {
        let bad = xml.replacen(from, to, 1);
        assert_ne!(bad, xml, "{from}");
        let (line, msg) = parse_err(&bad);
        assert!(msg.contains(what), "{msg}");
        assert!(line >= FIRST_BOX_LINE, "{msg}");
    }
    let bad = xml.replacen("outside=\"0\"", "outside=\"yes\"", 1);
    assert!(parse_err(&bad).1.contains("expected 0 or 1"));
    let bad = xml.replacen("<size>10</size>", "<size>ten</size>", 1);
    let (line, msg) = parse_err(&bad);
    assert_eq!(line, 7, "{msg}");
    assert!(msg.contains("<size>"), "{msg}");
    let bad = xml.replacen("<width>1920</width>", "<width>0</width>", 1);
    assert!(parse_err(&bad).1.contains("empty"));
    // An inverted box.
    let bad = xml.replacen("xbr=\"160\"", "xbr=\"1\"", 1);
    assert!(parse_err(&bad).1.contains("xbr < xtl"));
}

#[test]
fn frame_outside_the_video_is_an_error() {
    let xml = jaad_xml("video_0001", 4, &[("pedestrian", "a", walk(0..5))]);
    let (line, msg) = parse_err(&xml);
    assert_eq!(line, FIRST_BOX_LINE + 4, "{msg}");
    assert!(
        msg.contains("frame 4 is outside the video (4 frames"),
        "{msg}"
    );
}

#[test]
fn wrong_documents_are_errors() {
    let (line, msg) = parse_err("");
    assert_eq!(line, 1);
    assert!(msg.contains("empty file"), "{msg}");
    assert!(parse_err("<html></html>")
        .1
        .contains("expected <annotations>"));
    assert!(parse_err("<annotations></annotations>")
        .1
        .contains("no <meta>"));
    assert!(parse_err("<annotations><meta></meta></annotations>")
        .1
        .contains("no <task>"));
    let xml = jaad_xml("video_0001", 10, &[]);
    let no_size = xml.replace(
        "<original_size>\n<width>1920</width>\n<height>1080</height>\n</original_size>\n",
        "",
    );
    assert!(parse_err(&no_size).1.contains("no <original_size>"));
    // A DTD (entity expansion) is refused.
    let dtd = format!("<!DOCTYPE a [<!ENTITY x \"y\">]>\n{xml}");
    assert!(parse_err(&dtd).1.contains("malformed XML"));
    // A file with no tracks is a valid, empty video.
    assert!(parse(&xml).unwrap().tracks.is_empty());
    // Nameless: the file stem names it.
    let nameless = xml.replace("<name>video_0001</name>\n", "");
    let v = parse(&nameless).unwrap();
    assert_eq!((v.name.as_str(), v.number), ("video_0042", Some(42)));
}

#[test]
fn video_numbers() {
    assert_eq!(video_number("video_0001"), Some(1));
    assert_eq!(video_number("video_0346"), Some(346));
    assert_eq!(video_number("clip"), None);
    assert_eq!(video_number(""), None);
    assert_eq!(video_number("x99999999999"), None);
}

#[test]
fn directories() {
    // Missing.
    let missing = std::env::temp_dir().join("dtp-jaad-does-not-exist-here");
    let err = read_jaad_dir(&missing).unwrap_err().to_string();
    assert!(err.contains("dtp-jaad-does-not-exist-here"), "{err}");

    // Empty.
    let d = common::temp_dir("jaad", "empty");
    let err = read_jaad_dir(&d).unwrap_err().to_string();
    assert!(err.contains("no JAAD annotation files"), "{err}");
    assert!(err.contains(&*d.to_string_lossy()), "{err}");

    // Only a non-XML file: still no annotation file, and a warning for it.
    std::fs::write(d.join("README.md"), "not xml").unwrap();
    assert!(read_jaad_dir(&d).is_err());

    // With a good file beside it: the good one is read, the other named.
    let xml = jaad_xml("video_0003", 100, &[("pedestrian", "a", walk(0..60))]);
    std::fs::write(d.join("video_0003.xml"), &xml).unwrap();
    std::fs::create_dir_all(d.join("sub")).unwrap();
    let r = read_jaad_dir(&d).unwrap();
    assert_eq!(r.videos.len(), 1);
    assert_eq!(r.videos[0].number, Some(3));
    assert_eq!(r.warnings.len(), 2, "{:?}", r.warnings);
    assert!(r
        .warnings
        .iter()
        .any(|w| w.contains("README.md") && w.contains("not an .xml")));
    assert!(r
        .warnings
        .iter()
        .any(|w| w.contains("sub") && w.contains("directory")));

    // A single file works as the "directory".
    assert_eq!(
        read_jaad_dir(&d.join("video_0003.xml"))
            .unwrap()
            .videos
            .len(),
        1
    );

    // A malformed file among good ones fails the read, naming it.
    std::fs::write(d.join("video_0004.xml"), &xml[..xml.len() / 2]).unwrap();
    let err = read_jaad_dir(&d).unwrap_err().to_string();
    assert!(err.contains("video_0004.xml:"), "{err}");

    // Not UTF-8.
    std::fs::write(
        d.join("video_0004.xml"),
        b"<annotations>\xff\xfe</annotations>",
    )
    .unwrap();
    let err = read_jaad_dir(&d).unwrap_err().to_string();
    assert!(
        err.contains("video_0004.xml") && err.contains("UTF-8"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn protocol_on_synthetic_videos() {
    // Video 1: a pedestrian walking for frames 0..=60 (31 steps, 7 samples),
    // a `ped` for as long (not used by default), and a pedestrian with an
    // occluded even frame at 20 (no sample).
    let mut gap = walk(0..61);
    gap[20].occluded = true;
    let xml = jaad_xml(
        "video_0001",
        100,
        &[
            ("pedestrian", "a", walk(0..61)),
            ("ped", "b", walk(0..61)),
            ("pedestrian", "c", gap),
        ],
    );
    let v = parse(&xml).unwrap();
    let videos = vec![v];
    let samples = jaad_samples(&videos, &JaadParams::default()).unwrap();
    assert_eq!(samples.len(), 7);
    assert!(samples.iter().all(|s| s.track == 0));
    let both = JaadParams {
        labels: vec!["pedestrian".into(), "ped".into()],
        ..JaadParams::default()
    };
    let samples = jaad_samples(&videos, &both).unwrap();
    assert_eq!(samples.len(), 14);
    assert_eq!(samples[7].track, 1);
    // x at 1280 px: (100 + 3f) * 2/3 and + 60 * 2/3; step 9 is frame 18.
    let s = &samples[0];
    let want = ((100.0 + 54.0) + (160.0 + 54.0)) / 2.0 * (2.0 / 3.0);
    assert!((s.current().x as f64 - want).abs() < 1e-4);
    assert_eq!(s.current().y, 250.0);
    // A constant-velocity walk: CV is exact.
    let cv = constant_velocity(&s.past, &CvParams::default());
    let err: f32 = cv
        .iter()
        .zip(&s.future)
        .map(|(a, b)| (*a - *b).length())
        .sum();
    assert!(err < 1e-3, "{err}");
}

#[test]
fn splits_and_folds() {
    let train = Subset::new(Split::Train, None).unwrap();
    let test = Subset::new(Split::Test, None).unwrap();
    let all = Subset::new(Split::All, None).unwrap();
    assert!(train.contains(Some(1)) && train.contains(Some(249)) && !train.contains(Some(250)));
    assert!(test.contains(Some(250)) && test.contains(Some(346)) && !test.contains(Some(249)));
    assert!(!test.contains(Some(347)) && !train.contains(Some(0)) && !train.contains(None));
    assert!(all.contains(None) && all.contains(Some(9999)));

    let val = |k| Subset::new(Split::Val, Some(k)).unwrap();
    let tr = |k| Subset::new(Split::Train, Some(k)).unwrap();
    for (k, lo, hi) in [
        (1, 200, 249),
        (2, 151, 200),
        (3, 101, 150),
        (4, 51, 100),
        (5, 1, 50),
    ] {
        assert_eq!(fold_validation(k).unwrap(), lo..=hi);
        for n in 1..=249 {
            let in_val = (lo..=hi).contains(&n);
            assert_eq!(val(k).contains(Some(n)), in_val, "fold {k} video {n}");
            assert_eq!(tr(k).contains(Some(n)), !in_val, "fold {k} video {n}");
        }
        assert!(!val(k).contains(Some(300)) && !tr(k).contains(Some(300)));
    }
    assert!(Subset::new(Split::Val, None).is_err());
    assert!(Subset::new(Split::Test, Some(1)).is_err());
    assert!(Subset::new(Split::Train, Some(6)).is_err());
    assert!(Subset::new(Split::Train, Some(0)).is_err());
}

#[test]
fn csv_has_the_documented_columns() {
    let header = csv_header();
    let cols: Vec<&str> = header.split(',').collect();
    assert_eq!(cols.len(), 4 + 20 + 30 + 30 + 30 + 40);
    assert_eq!(
        &cols[..5],
        ["video", "track_id", "step", "frame", "past_x_0"]
    );
    assert_eq!(cols[4 + 19], "past_y_9");
    assert_eq!(cols[24], "future_x_1");
    assert_eq!(cols[54], "cv_x_1");
    assert_eq!(cols[84], "e_x_1");
    assert_eq!(cols[99], "e_y_1");
    assert_eq!(cols[114], "box_0_x1");
    assert_eq!(*cols.last().unwrap(), "box_9_y2");

    let xml = jaad_xml("video_0001", 100, &[("pedestrian", "a,\"q\"", walk(0..50))]);
    let videos = vec![parse(&xml).unwrap()];
    let samples = jaad_samples(&videos, &JaadParams::default()).unwrap();
    assert_eq!(samples.len(), 1);
    let mut out = Vec::new();
    write_samples_csv(&mut out, &samples, videos.as_slice(), &CvParams::default()).unwrap();
    let text = String::from_utf8(out).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 2);
    // The id with a comma and quotes is quoted.
    assert!(
        lines[1].starts_with("video_0001,\"a,\"\"q\"\"\",9,18,"),
        "{}",
        lines[1]
    );
    let values: Vec<f64> = lines[1]
        .split(',')
        .skip(5)
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(values.len(), 150);
    // past_x_0 is step 0's centroid x: (100 + 160) / 2 * 2/3.
    let x0 = values[0];
    assert!((x0 - 130.0 * 2.0 / 3.0).abs() < 1e-4, "{x0}");
    // E = future - cv, and cv + E = future.
    for k in 0..15 {
        let (fx, cvx, ex) = (values[20 + k], values[50 + k], values[80 + k]);
        assert!((cvx + ex - fx).abs() < 1e-3, "k = {k}");
    }
}

#[test]
fn random_mutations_never_panic() {
    // A bounded stand-in for `cargo fuzz` that CI runs: byte flips,
    // deletions, insertions of XML-ish tokens and truncations of a valid file,
    // each parsed and, when it parses, run through the protocol.
    let base = jaad_xml(
        "video_0001",
        60,
        &[("pedestrian", "a", walk(0..55)), ("ped", "b", walk(3..9))],
    )
    .into_bytes();
    let tokens: [&[u8]; 20] = [
        b"<?xml version=\"1.0\"?>",
        b"<!-- c -->",
        b"\t",
        b" xmlns=\"x\"",
        b"<task>",
        b"<job><size>7</size></job>",
        b"<attribute name=\"id\">q</attribute>",
        b"\r\n",
        b"<",
        b">",
        b"\"",
        b"=",
        b"</box>",
        b"<box ",
        b"frame=\"99999999999\"",
        b"&amp;",
        b"&#0;",
        b"-1",
        b"1e40",
        b"<track label=\"pedestrian\">",
    ];
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        // xorshift64*: deterministic, no dependency.
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        state.wrapping_mul(0x2545_f491_4f6c_dd1d)
    };
    let start = std::time::Instant::now();
    let (mut runs, mut parsed) = (0u32, 0u32);
    while start.elapsed().as_secs_f64() < 2.0 && runs < 20_000 {
        let mut b = base.clone();
        for _ in 0..1 + next() % 4 {
            let at = (next() as usize) % b.len().max(1);
            match next() % 5 {
                0 => b[at] = next() as u8,
                1 => {
                    let n = (1 + next() % 32) as usize;
                    b.drain(at..(at + n).min(b.len()));
                }
                2 => {
                    let t = tokens[(next() as usize) % tokens.len()];
                    b.splice(at..at, t.iter().copied());
                }
                3 => b.truncate(at),
                _ => {
                    // Duplicate a chunk: repeated boxes, tracks, attributes.
                    let n = ((next() % 400) as usize).min(b.len() - at);
                    let chunk = b[at..at + n].to_vec();
                    b.splice(at..at, chunk);
                }
            }
            if b.is_empty() {
                break;
            }
        }
        runs += 1;
        let Ok(text) = std::str::from_utf8(&b) else {
            continue;
        };
        // The streaming pass and the DOM parser agree: values and errors.
        let dom = parse_jaad_dom(text, Path::new("video_0042.xml"));
        match (&parse(text), &dom) {
            (Ok(a), Ok(b)) => assert_eq!(a, b, "{text}"),
            (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string()),
            (a, b) => panic!("stream {a:?}, DOM {b:?} on\n{text}"),
        }
        if let Ok(v) = dom {
            parsed += 1;
            let videos = vec![v];
            let _ = jaad_samples(&videos, &JaadParams::default());
        }
    }
    eprintln!(
        "random mutations: {runs} inputs, {parsed} parsed, {:.1?}",
        start.elapsed()
    );
    assert!(runs > 100);
}

/// The real training annotations beside the clone, if present.
fn real_annotations() -> Option<PathBuf> {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/jaad/annotations");
    if d.is_dir() {
        Some(d)
    } else {
        common::missing_fixture(&format!("no JAAD annotations at {}", d.display()));
        None
    }
}

#[test]
fn real_training_annotations() {
    let Some(dir) = real_annotations() else {
        return;
    };
    let t = std::time::Instant::now();
    let r = read_jaad_dir(&dir).unwrap();
    let parse_time = t.elapsed();
    assert_eq!(r.videos.len(), 249);
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);
    let labelled = |l: &str| -> usize {
        r.videos
            .iter()
            .map(|v| v.tracks.iter().filter(|t| t.track.label == l).count())
            .sum()
    };
    assert_eq!(
        (labelled("pedestrian"), labelled("ped"), labelled("people")),
        (459, 1471, 48)
    );
    let boxes: usize = r
        .videos
        .iter()
        .flat_map(|v| &v.tracks)
        .map(|t| t.track.boxes.len())
        .sum();
    assert_eq!(boxes, 291_252);
    assert_eq!(r.videos.iter().filter(|v| v.width == 1280).count(), 10);
    assert!(r
        .videos
        .iter()
        .all(|v| v.attributes.contains_key("weather")));

    let samples: Vec<Sample> = jaad_samples(&r.videos, &JaadParams::default()).unwrap();
    eprintln!(
        "parsed 249 videos in {parse_time:.2?}; {} samples",
        samples.len()
    );
    // Checked against an independent Python implementation of SPEC.md.
    assert_eq!(samples.len(), 20_590);
    let (mut cv, mut ca) = (MetricsAccumulator::new(), MetricsAccumulator::new());
    for s in &samples {
        cv.add(&constant_velocity(&s.past, &CvParams::default()), &s.future);
        // These CA figures are the `last` velocity's (the default is `mean`).
        let last = CaParams {
            velocity: dtp::trajectory::CaVelocity::Last,
        };
        ca.add(&constant_acceleration(&s.past, &last), &s.future);
    }
    let (cv, ca) = (cv.finish(), ca.finish());
    let close = |a: f64, b: f64| (a - b).abs() < 1e-3 * b.abs().max(1.0) * 1e-2;
    assert!(close(cv.mse, 913.4332), "{}", cv.mse);
    assert!(
        close(cv.de5(), 9.8403) && close(cv.de10(), 22.8971) && close(cv.de15(), 42.1486),
        "{cv:?}"
    );
    assert!(close(ca.mse, 1671.2252), "{}", ca.mse);
    assert!(
        close(ca.de5(), 12.1679) && close(ca.de15(), 59.1680),
        "{ca:?}"
    );

    // The folds partition the training samples (folds 1 and 2 share video
    // 200, so validation sets overlap there only).
    let idx_of = |s: &Sample| r.videos[s.video as usize].number;
    for k in 1..=5u8 {
        let tr = Subset::new(Split::Train, Some(k)).unwrap();
        let va = Subset::new(Split::Val, Some(k)).unwrap();
        let (a, b) = samples.iter().fold((0, 0), |(a, b), s| {
            (
                a + tr.contains(idx_of(s)) as usize,
                b + va.contains(idx_of(s)) as usize,
            )
        });
        assert_eq!(a + b, samples.len(), "fold {k}");
        assert!(b > 0, "fold {k}");
    }
}

/// The streaming pass gives what the DOM parser gives on every real file.
#[test]
fn real_annotations_stream_equals_dom() {
    let Some(dir) = real_annotations() else {
        return;
    };
    let r = read_jaad_dir(&dir).unwrap();
    for v in &r.videos {
        let text = std::fs::read_to_string(&v.path).unwrap();
        assert_eq!(
            v,
            &parse_jaad_dom(&text, &v.path).unwrap(),
            "{}",
            v.path.display()
        );
    }
}
