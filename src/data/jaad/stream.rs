//! The fast path: one pass over the text, no tree, no copies but the ids and
//! names kept. It accepts only the plain XML that JAAD files are made of
//! (ASCII, elements, attributes, text, an XML declaration at the start) and
//! gives `None` for anything else or for any error, so that the DOM parser
//! (`parse_jaad_dom`) decides, with its error message and position. Where it
//! answers, the answer is the DOM parser's (tests/jaad.rs compares the two on
//! mutated files and on the real annotations).

use std::collections::BTreeMap;
use std::path::Path;

use super::{video_number, JaadTrack, JaadVideo};
use crate::trajectory::{BBox, Track, TrackBox};

/// What a `<task>` (or `<job>`) holds that `parse_jaad` reads; each is the
/// first such child, with its text (`None`: an element without text first).
#[derive(Default)]
struct TaskInfo<'t> {
    size: Option<Option<&'t str>>,
    name: Option<Option<&'t str>>,
    original_size: bool,
    width: Option<Option<&'t str>>,
    height: Option<Option<&'t str>>,
    video_attributes: Option<Vec<(&'t str, &'t str)>>,
}

#[derive(Clone, Copy, PartialEq)]
enum Field {
    Size,
    Name,
    Width,
    Height,
}

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Root,
    /// `active`: the first `<meta>`, the one read.
    Meta {
        active: bool,
    },
    /// `job`: a `<job>` rather than a `<task>`; `active`: the first of its kind.
    Task {
        job: bool,
        active: bool,
    },
    Field {
        job: bool,
        field: Field,
    },
    OriginalSize {
        job: bool,
    },
    VideoAttributes {
        job: bool,
    },
    VideoAttribute {
        job: bool,
    },
    Track,
    Box,
    /// A `<attribute>` of a box, with its `name` attribute.
    BoxAttribute,
    Other,
}

struct Open<'t> {
    name: &'t str,
    kind: Kind,
    /// The text node that is this element's first child, if it is one.
    first_text: Option<&'t str>,
    has_child: bool,
    /// For a `BoxAttribute`: its `name` attribute.
    attr_name: Option<&'t str>,
}

struct StreamTrack<'t> {
    label: &'t str,
    id: Option<&'t str>,
    old_id: Option<&'t str>,
    /// `id.is_none() || old_id.is_none()` when the current box started.
    scan_ids: bool,
    boxes: Vec<TrackBox>,
    positions: Vec<usize>,
}

fn is_name_start(b: u8) -> bool {
    b.is_ascii_alphabetic() || b == b'_'
}

fn is_name_char(b: u8) -> bool {
    b.is_ascii_alphanumeric() || matches!(b, b'_' | b'.' | b'-')
}

/// A name at `i` of the plain kind (no `:`, not starting with `xml`).
fn stream_name(s: &str, i: usize) -> Option<(&str, usize)> {
    let b = s.as_bytes();
    if !b.get(i).copied().is_some_and(is_name_start) {
        return None;
    }
    let mut j = i + 1;
    while b.get(j).copied().is_some_and(is_name_char) {
        j += 1;
    }
    let name = &s[i..j];
    (!name.get(..3).is_some_and(|p| p.eq_ignore_ascii_case("xml"))).then_some((name, j))
}

fn skip_ws(b: &[u8], mut i: usize) -> usize {
    while b.get(i).is_some_and(|c| matches!(c, b' ' | b'\t' | b'\n')) {
        i += 1;
    }
    i
}

fn find_attr<'t>(attrs: &[(&str, &'t str)], name: &str) -> Option<&'t str> {
    attrs.iter().find(|(n, _)| *n == name).map(|&(_, v)| v)
}

fn stream_u32(v: Option<&str>) -> Option<u32> {
    v?.trim().parse::<u32>().ok()
}

fn stream_f32(v: Option<&str>) -> Option<f32> {
    v?.trim().parse::<f32>().ok().filter(|x| x.is_finite())
}

fn stream_flag(v: Option<&str>) -> Option<bool> {
    match v?.trim() {
        "0" => Some(false),
        "1" => Some(true),
        _ => None,
    }
}

/// The kind of a new element named `name` under `parent`.
fn child_kind(parent: Kind, name: &str, meta_seen: &mut bool, seen: &mut [[bool; 6]; 2]) -> Kind {
    // seen[job]: task itself, size, name, original_size, video_attributes, -
    // (width and height are tracked under original_size below).
    let mut first = |job: bool, k: usize| !std::mem::replace(&mut seen[job as usize][k], true);
    match parent {
        Kind::Root => match name {
            "meta" => Kind::Meta {
                active: !std::mem::replace(meta_seen, true),
            },
            "track" => Kind::Track,
            _ => Kind::Other,
        },
        Kind::Meta { active: true } => match name {
            "task" => Kind::Task {
                job: false,
                active: first(false, 0),
            },
            "job" => Kind::Task {
                job: true,
                active: first(true, 0),
            },
            _ => Kind::Other,
        },
        Kind::Task { job, active: true } => match name {
            "size" if first(job, 1) => Kind::Field {
                job,
                field: Field::Size,
            },
            "name" if first(job, 2) => Kind::Field {
                job,
                field: Field::Name,
            },
            "original_size" if first(job, 3) => Kind::OriginalSize { job },
            "video_attributes" if first(job, 4) => Kind::VideoAttributes { job },
            _ => Kind::Other,
        },
        Kind::OriginalSize { job } => match name {
            "width" => Kind::Field {
                job,
                field: Field::Width,
            },
            "height" => Kind::Field {
                job,
                field: Field::Height,
            },
            _ => Kind::Other,
        },
        Kind::VideoAttributes { job } => Kind::VideoAttribute { job },
        Kind::Track if name == "box" => Kind::Box,
        Kind::Box if name == "attribute" => Kind::BoxAttribute,
        _ => Kind::Other,
    }
}

/// `parse_jaad` on the fast path; `None` leaves the file to the DOM parser.
pub(super) fn parse_jaad_stream(s: &str, path: &Path) -> Option<JaadVideo> {
    let b = s.as_bytes();
    // Plain ASCII without \r or entities, and no `]]>`: no line-end,
    // character or text checks needed below. Chunks without short-circuit
    // so that the check vectorises.
    let bad = |c: u8| (c < 0x20 && c != b'\n' && c != b'\t') | (c >= 0x7f) | (c == b'&');
    if b.chunks(256)
        .any(|ch| ch.iter().fold(false, |acc, &c| acc | bad(c)))
        || s.contains("]]>")
    {
        return None;
    }
    // Only the usual declarations; any other `<?` goes to the DOM parser.
    const DECLARATIONS: [&str; 3] = [
        r#"<?xml version="1.0"?>"#,
        r#"<?xml version="1.0" encoding="utf-8"?>"#,
        r#"<?xml version="1.0" encoding="UTF-8"?>"#,
    ];
    let mut i = DECLARATIONS
        .iter()
        .find(|d| s.starts_with(*d))
        .map_or(0, |d| d.len());
    let mut stack: Vec<Open> = Vec::with_capacity(16);
    let mut attrs: Vec<(&str, &str)> = Vec::with_capacity(8);
    let mut root_done = false;
    let mut meta_seen = false;
    let mut seen = [[false; 6]; 2];
    let mut infos = [TaskInfo::default(), TaskInfo::default()];
    let mut tracks: Vec<StreamTrack> = Vec::new();
    loop {
        // Text up to the next tag.
        let lt = s[i..].find('<').map(|k| i + k);
        let text = &s[i..lt.unwrap_or(s.len())];
        if !text.is_empty() {
            match stack.last_mut() {
                Some(top) => {
                    if !top.has_child {
                        top.has_child = true;
                        top.first_text = Some(text);
                    }
                }
                None if text.bytes().all(|c| c.is_ascii_whitespace()) => {}
                None => return None,
            }
        }
        let Some(lt) = lt else { break };
        i = lt + 1;
        match b.get(i) {
            Some(b'/') => {
                let (name, j) = stream_name(s, i + 1)?;
                let j = skip_ws(b, j);
                if b.get(j) != Some(&b'>') {
                    return None;
                }
                i = j + 1;
                let open = stack.pop()?;
                if open.name != name {
                    return None;
                }
                close_element(&open, &mut stack, &mut infos, &mut tracks);
                if stack.is_empty() {
                    root_done = true;
                }
            }
            Some(c) if is_name_start(*c) => {
                if root_done {
                    return None;
                }
                let (name, mut j) = stream_name(s, i)?;
                attrs.clear();
                let empty = loop {
                    let k = skip_ws(b, j);
                    match b.get(k) {
                        Some(b'>') => {
                            j = k + 1;
                            break false;
                        }
                        Some(b'/') if b.get(k + 1) == Some(&b'>') => {
                            j = k + 2;
                            break true;
                        }
                        _ if k == j => return None,
                        _ => {}
                    }
                    let (an, k2) = stream_name(s, k)?;
                    let k2 = skip_ws(b, k2);
                    if b.get(k2) != Some(&b'=') {
                        return None;
                    }
                    let k3 = skip_ws(b, k2 + 1);
                    let q = *b.get(k3)?;
                    if q != b'"' && q != b'\'' {
                        return None;
                    }
                    let end = k3 + 1 + b[k3 + 1..].iter().position(|&c| c == q)?;
                    let value = &s[k3 + 1..end];
                    if value.bytes().any(|c| matches!(c, b'<' | b'\t' | b'\n'))
                        || attrs.iter().any(|(n, _)| *n == an)
                    {
                        return None;
                    }
                    attrs.push((an, value));
                    j = end + 1;
                };
                let start = lt;
                i = j;
                let kind = match stack.last_mut() {
                    None if name == "annotations" => Kind::Root,
                    None => return None,
                    Some(parent) => {
                        parent.has_child = true;
                        child_kind(parent.kind, name, &mut meta_seen, &mut seen)
                    }
                };
                let mut attr_name = None;
                match kind {
                    Kind::Track => tracks.push(StreamTrack {
                        label: find_attr(&attrs, "label")?,
                        id: None,
                        old_id: None,
                        scan_ids: false,
                        boxes: Vec::new(),
                        positions: Vec::new(),
                    }),
                    Kind::Box => {
                        let t = tracks.last_mut()?;
                        let a = |n| find_attr(&attrs, n);
                        let frame = stream_u32(a("frame"))?;
                        let bbox = BBox::new(
                            stream_f32(a("xtl"))?,
                            stream_f32(a("ytl"))?,
                            stream_f32(a("xbr"))?,
                            stream_f32(a("ybr"))?,
                        );
                        if bbox.x2 < bbox.x1 || bbox.y2 < bbox.y1 {
                            return None;
                        }
                        t.boxes.push(TrackBox {
                            frame,
                            bbox,
                            occluded: stream_flag(a("occluded"))?,
                            outside: stream_flag(a("outside"))?,
                        });
                        t.positions.push(start);
                        t.scan_ids = t.id.is_none() || t.old_id.is_none();
                    }
                    Kind::BoxAttribute => attr_name = find_attr(&attrs, "name"),
                    _ => {}
                }
                let open = Open {
                    name,
                    kind,
                    first_text: None,
                    has_child: false,
                    attr_name,
                };
                if empty {
                    close_element(&open, &mut stack, &mut infos, &mut tracks);
                    if stack.is_empty() {
                        root_done = true;
                    }
                } else {
                    stack.push(open);
                }
            }
            // Comments, CDATA, DOCTYPE, processing instructions, stray `<`.
            _ => return None,
        }
    }
    if !root_done || !stack.is_empty() {
        return None;
    }
    finish_stream(path, meta_seen, &seen, infos, tracks)
}

/// Records what a closed element gives.
fn close_element<'t>(
    open: &Open<'t>,
    stack: &mut [Open<'t>],
    infos: &mut [TaskInfo<'t>; 2],
    tracks: &mut [StreamTrack<'t>],
) {
    let text = open.first_text;
    match open.kind {
        Kind::Field { job, field } => {
            let info = &mut infos[job as usize];
            let slot = match field {
                Field::Size => &mut info.size,
                Field::Name => &mut info.name,
                Field::Width => &mut info.width,
                Field::Height => &mut info.height,
            };
            // Width and height: the first of each under <original_size>.
            if slot.is_none() {
                *slot = Some(text);
            }
        }
        Kind::OriginalSize { job } => infos[job as usize].original_size = true,
        Kind::VideoAttributes { job } => {
            infos[job as usize]
                .video_attributes
                .get_or_insert_with(Vec::new);
        }
        Kind::VideoAttribute { job } => infos[job as usize]
            .video_attributes
            .get_or_insert_with(Vec::new)
            .push((open.name, text.unwrap_or("").trim())),
        Kind::BoxAttribute => {
            // The box is the parent, its track the last one.
            let in_box = stack.last().is_some_and(|p| p.kind == Kind::Box);
            if let (true, Some(t)) = (in_box, tracks.last_mut()) {
                let text = text.map(str::trim).filter(|s| !s.is_empty());
                if t.scan_ids {
                    match open.attr_name {
                        Some("id") if t.id.is_none() => t.id = text,
                        Some("old_id") if t.old_id.is_none() => t.old_id = text,
                        _ => {}
                    }
                }
            }
        }
        _ => {}
    }
}

/// The video from what the pass collected, with the DOM parser's checks.
fn finish_stream(
    path: &Path,
    meta_seen: bool,
    seen: &[[bool; 6]; 2],
    infos: [TaskInfo; 2],
    tracks: Vec<StreamTrack>,
) -> Option<JaadVideo> {
    if !meta_seen {
        return None;
    }
    let [task, job] = infos;
    let info = if seen[0][0] {
        task
    } else if seen[1][0] {
        job
    } else {
        return None;
    };
    let num_frames = stream_u32(info.size?)?;
    if !info.original_size {
        return None;
    }
    let width = stream_u32(info.width?)?;
    let height = stream_u32(info.height?)?;
    if width == 0 || height == 0 {
        return None;
    }
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = info
        .name
        .flatten()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| stem.clone());
    let number = video_number(&name).or_else(|| video_number(&stem));
    let attributes: BTreeMap<String, String> = info
        .video_attributes
        .unwrap_or_default()
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    let mut out = Vec::with_capacity(tracks.len());
    for (index, t) in tracks.into_iter().enumerate() {
        let mut boxes = t.boxes;
        if boxes.iter().any(|b| b.frame >= num_frames) {
            return None;
        }
        if boxes.windows(2).any(|w| w[0].frame >= w[1].frame) {
            let mut order: Vec<usize> = (0..boxes.len()).collect();
            order.sort_by_key(|&i| (boxes[i].frame, t.positions[i]));
            if order
                .windows(2)
                .any(|w| boxes[w[0]].frame == boxes[w[1]].frame)
            {
                return None;
            }
            boxes = order.iter().map(|&i| boxes[i]).collect();
        }
        let track_id =
            t.id.or(t.old_id)
                .map(str::to_string)
                .unwrap_or_else(|| format!("track_{index}"));
        out.push(JaadTrack {
            track: Track {
                id: track_id,
                label: t.label.to_string(),
                boxes,
            },
            old_id: t.old_id.map(str::to_string),
        });
    }
    Some(JaadVideo {
        path: path.to_path_buf(),
        name,
        number,
        width,
        height,
        num_frames,
        attributes,
        tracks: out,
    })
}
