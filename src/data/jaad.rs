//! JAAD 2.0 annotations: CVAT "for video" XML, one file per video
//! (SPEC.md "JAAD protocol"). Every error names the file, line and column
//! and what was expected there.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use roxmltree::{Document, Node, ParsingOptions};

use super::samples::{track_samples, SampleParams, Source};
use crate::error::{Error, Result};
use crate::trajectory::{BBox, Sample, Track, TrackBox};

/// A JAAD track: the generic track plus JAAD's second id.
#[derive(Clone, Debug, PartialEq)]
pub struct JaadTrack {
    /// `id` is the box attribute `id` (`0_1_3b`); a track without one gets
    /// `old_id`, else `track_<index>`.
    pub track: Track,
    /// The box attribute `old_id` (`pedestrian1`).
    pub old_id: Option<String>,
}

/// One annotation file.
#[derive(Clone, Debug, PartialEq)]
pub struct JaadVideo {
    pub path: PathBuf,
    /// `<meta><task><name>`, else the file stem (`video_0001`).
    pub name: String,
    /// The trailing number of the name (`video_0001` -> 1); splits use it.
    pub number: Option<u32>,
    /// `<original_size>`: the size the boxes are in.
    pub width: u32,
    pub height: u32,
    /// `<size>`: the number of frames; boxes have frame < this.
    pub num_frames: u32,
    /// `<video_attributes>` (`time_of_day`, `weather`, `location`).
    pub attributes: BTreeMap<String, String>,
    pub tracks: Vec<JaadTrack>,
}

impl JaadVideo {
    /// Tracks with one of `labels`, with their index in `tracks`.
    pub fn tracks_labelled<'a>(
        &'a self,
        labels: &'a [String],
    ) -> impl Iterator<Item = (usize, &'a JaadTrack)> + 'a {
        self.tracks
            .iter()
            .enumerate()
            .filter(move |(_, t)| labels.contains(&t.track.label))
    }
}

/// Positions in one document, for errors.
struct Ctx<'a, 'i> {
    doc: &'a Document<'i>,
    path: &'a Path,
}

impl Ctx<'_, '_> {
    fn err(&self, pos: usize, msg: impl Into<String>) -> Error {
        let p = self.doc.text_pos_at(pos);
        Error::parse(self.path, p.row as usize, p.col as usize, msg)
    }

    fn err_node(&self, node: Node, msg: impl Into<String>) -> Error {
        self.err(node.range().start, msg)
    }

    fn child<'a, 'i>(&self, node: Node<'a, 'i>, name: &str) -> Option<Node<'a, 'i>> {
        node.children()
            .find(|c| c.is_element() && c.tag_name().name() == name)
    }

    fn required_child<'a, 'i>(&self, node: Node<'a, 'i>, name: &str) -> Result<Node<'a, 'i>> {
        self.child(node, name).ok_or_else(|| {
            self.err_node(
                node,
                format!("<{}> has no <{name}> element", node.tag_name().name()),
            )
        })
    }

    /// The text of `<name>` under `node` as an integer.
    fn child_u32(&self, node: Node, name: &str) -> Result<u32> {
        let c = self.required_child(node, name)?;
        let text = c.text().unwrap_or("").trim();
        text.parse::<u32>().map_err(|_| {
            self.err_node(
                c,
                format!(
                    "<{name}>: expected a non-negative integer, found {:?}",
                    short(text)
                ),
            )
        })
    }

    fn attr<'a>(&self, node: Node<'a, '_>, name: &str) -> Result<(&'a str, usize)> {
        match node.attribute_node(name) {
            Some(a) => Ok((a.value(), a.range().start)),
            None => Err(self.err_node(
                node,
                format!("<{}> has no `{name}` attribute", node.tag_name().name()),
            )),
        }
    }

    fn attr_f32(&self, node: Node, name: &str) -> Result<f32> {
        let (v, pos) = self.attr(node, name)?;
        match v.trim().parse::<f32>() {
            Ok(x) if x.is_finite() => Ok(x),
            // Finite as written, but past f32: say the range, not "finite".
            Ok(_) if v.trim().parse::<f64>().is_ok_and(f64::is_finite) => Err(self.err(
                pos,
                format!(
                    "attribute `{name}`: {} is out of range: expected a number from {:e} to {:e}",
                    short(v),
                    f32::MIN,
                    f32::MAX
                ),
            )),
            _ => Err(self.err(
                pos,
                format!(
                    "attribute `{name}`: expected a finite number, found {:?}",
                    short(v)
                ),
            )),
        }
    }

    fn attr_u32(&self, node: Node, name: &str) -> Result<u32> {
        let (v, pos) = self.attr(node, name)?;
        v.trim().parse::<u32>().map_err(|_| {
            self.err(
                pos,
                format!(
                    "attribute `{name}`: expected a non-negative integer, found {:?}",
                    short(v)
                ),
            )
        })
    }

    fn attr_flag(&self, node: Node, name: &str) -> Result<bool> {
        let (v, pos) = self.attr(node, name)?;
        match v.trim() {
            "0" => Ok(false),
            "1" => Ok(true),
            _ => Err(self.err(
                pos,
                format!("attribute `{name}`: expected 0 or 1, found {:?}", short(v)),
            )),
        }
    }
}

/// A value quoted in an error, cut so a runaway attribute stays readable.
fn short(v: &str) -> String {
    const MAX: usize = 40;
    match v.char_indices().nth(MAX) {
        Some((i, _)) => format!("{}...", &v[..i]),
        None => v.to_string(),
    }
}

/// The trailing decimal number of a name: `video_0001` -> 1.
pub fn video_number(name: &str) -> Option<u32> {
    let digits = name.len() - name.trim_end_matches(|c: char| c.is_ascii_digit()).len();
    name[name.len() - digits..].parse().ok()
}

/// A roxmltree error at its place; the errors that roxmltree puts at 1:1
/// because they happen at the end (a truncated file) go to the end.
fn xml_error(text: &str, path: &Path, e: roxmltree::Error) -> Error {
    use roxmltree::Error as X;
    match e {
        X::UnexpectedEndOfStream | X::UnclosedRootNode | X::NoRootNode => {
            let line = text.matches('\n').count() + 1;
            let last = text.rsplit('\n').next().unwrap_or("");
            Error::parse(
                path,
                line,
                last.chars().count() + 1,
                format!("malformed XML: the file ends early, is it truncated? ({e})"),
            )
        }
        _ => {
            let p = e.pos();
            Error::parse(
                path,
                p.row as usize,
                p.col as usize,
                format!("malformed XML: {e}"),
            )
        }
    }
}

/// Parses one annotation file's text; `path` is only used in errors. The
/// streaming pass reads the plain files JAAD ships; anything else, and every
/// error, goes through the DOM parser.
pub fn parse_jaad(text: &str, path: &Path) -> Result<JaadVideo> {
    let plain = text.strip_prefix('\u{feff}').unwrap_or(text);
    match parse_jaad_stream(plain, path) {
        Some(video) => Ok(video),
        None => parse_jaad_dom(text, path),
    }
}

/// `parse_jaad` on a roxmltree document: the reference, and the one that
/// words and places the errors.
pub fn parse_jaad_dom(text: &str, path: &Path) -> Result<JaadVideo> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    if text.trim().is_empty() {
        return Err(Error::parse(path, 1, 1, "empty file, expected JAAD XML"));
    }
    let opts = ParsingOptions {
        allow_dtd: false,
        ..ParsingOptions::default()
    };
    let doc = Document::parse_with_options(text, opts).map_err(|e| xml_error(text, path, e))?;
    let cx = Ctx { doc: &doc, path };
    let root = doc.root_element();
    if root.tag_name().name() != "annotations" {
        return Err(cx.err_node(
            root,
            format!(
                "expected <annotations> as the root element, found <{}>",
                root.tag_name().name()
            ),
        ));
    }

    let meta = cx.required_child(root, "meta")?;
    // CVAT writes <task> for a task dump and <job> for a job dump.
    let task = cx
        .child(meta, "task")
        .or_else(|| cx.child(meta, "job"))
        .ok_or_else(|| cx.err_node(meta, "<meta> has no <task> element"))?;
    let num_frames = cx.child_u32(task, "size")?;
    let size = cx.required_child(task, "original_size")?;
    let width = cx.child_u32(size, "width")?;
    let height = cx.child_u32(size, "height")?;
    if width == 0 || height == 0 {
        return Err(cx.err_node(size, format!("original size {width}x{height} is empty")));
    }
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = cx
        .child(task, "name")
        .and_then(|n| n.text())
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| stem.clone());
    let number = video_number(&name).or_else(|| video_number(&stem));
    let mut attributes = BTreeMap::new();
    if let Some(va) = cx.child(task, "video_attributes") {
        for a in va.children().filter(|c| c.is_element()) {
            attributes.insert(
                a.tag_name().name().to_string(),
                a.text().unwrap_or("").trim().to_string(),
            );
        }
    }

    let mut tracks = Vec::new();
    for (index, t) in root
        .children()
        .filter(|c| c.is_element() && c.tag_name().name() == "track")
        .enumerate()
    {
        tracks.push(parse_track(&cx, t, index, num_frames)?);
    }

    Ok(JaadVideo {
        path: path.to_path_buf(),
        name,
        number,
        width,
        height,
        num_frames,
        attributes,
        tracks,
    })
}

fn parse_track(cx: &Ctx, t: Node, index: usize, num_frames: u32) -> Result<JaadTrack> {
    let (label, _) = cx.attr(t, "label")?;
    let mut id: Option<&str> = None;
    let mut old_id: Option<&str> = None;
    let mut boxes: Vec<TrackBox> = Vec::new();
    // Byte offsets of the boxes, to name the line of a duplicate frame.
    let mut positions: Vec<usize> = Vec::new();
    let mut sorted = true;
    for b in t
        .children()
        .filter(|c| c.is_element() && c.tag_name().name() == "box")
    {
        let frame = cx.attr_u32(b, "frame")?;
        if frame >= num_frames {
            let (_, pos) = cx.attr(b, "frame")?;
            return Err(cx.err(
                pos,
                format!(
                    "frame {frame} is outside the video ({num_frames} frames, 0..={})",
                    num_frames.saturating_sub(1)
                ),
            ));
        }
        let bbox = BBox::new(
            cx.attr_f32(b, "xtl")?,
            cx.attr_f32(b, "ytl")?,
            cx.attr_f32(b, "xbr")?,
            cx.attr_f32(b, "ybr")?,
        );
        if bbox.x2 < bbox.x1 || bbox.y2 < bbox.y1 {
            return Err(cx.err_node(
                b,
                format!(
                    "box at frame {frame} has xbr < xtl or ybr < ytl: {:?}",
                    [bbox.x1, bbox.y1, bbox.x2, bbox.y2]
                ),
            ));
        }
        let occluded = cx.attr_flag(b, "occluded")?;
        let outside = cx.attr_flag(b, "outside")?;
        // The ids repeat on every box; the first one found names the track.
        if id.is_none() || old_id.is_none() {
            for a in b
                .children()
                .filter(|c| c.is_element() && c.tag_name().name() == "attribute")
            {
                let text = a.text().map(str::trim).filter(|s| !s.is_empty());
                match a.attribute("name") {
                    Some("id") if id.is_none() => id = text,
                    Some("old_id") if old_id.is_none() => old_id = text,
                    _ => {}
                }
            }
        }
        if boxes.last().is_some_and(|p| p.frame >= frame) {
            sorted = false;
        }
        boxes.push(TrackBox {
            frame,
            bbox,
            occluded,
            outside,
        });
        positions.push(b.range().start);
    }
    if !sorted {
        let mut order: Vec<usize> = (0..boxes.len()).collect();
        order.sort_by_key(|&i| (boxes[i].frame, positions[i]));
        if let Some(w) = order
            .windows(2)
            .find(|w| boxes[w[0]].frame == boxes[w[1]].frame)
        {
            return Err(cx.err(
                positions[w[1]],
                format!("a second box at frame {} in this track", boxes[w[1]].frame),
            ));
        }
        boxes = order.iter().map(|&i| boxes[i]).collect();
    }
    let track_id = id
        .or(old_id)
        .map(str::to_string)
        .unwrap_or_else(|| format!("track_{index}"));
    Ok(JaadTrack {
        track: Track {
            id: track_id,
            label: label.to_string(),
            boxes,
        },
        old_id: old_id.map(str::to_string),
    })
}

/// Reads and parses one annotation file.
pub fn read_jaad_file(path: &Path) -> Result<JaadVideo> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let text = std::str::from_utf8(&bytes).map_err(|e| {
        Error::file(
            path,
            format!(
                "not UTF-8 text (invalid byte at offset {})",
                e.valid_up_to()
            ),
        )
    })?;
    parse_jaad(text, path)
}

/// The videos of a directory (or a single file), sorted by file name, and
/// what was skipped on the way.
#[derive(Clone, Debug, Default)]
pub struct JaadDir {
    pub videos: Vec<JaadVideo>,
    /// One line per skipped entry (not `.xml`, a directory), naming it.
    pub warnings: Vec<String>,
}

/// Reads every `*.xml` of `dir` (or `dir` itself when it is a file), on all
/// cores. Other entries are skipped with a warning (also logged); a
/// directory without annotation files and any malformed file are errors.
pub fn read_jaad_dir(dir: &Path) -> Result<JaadDir> {
    let meta = std::fs::metadata(dir).map_err(|e| Error::io(dir, e))?;
    if meta.is_file() {
        return Ok(JaadDir {
            videos: vec![read_jaad_file(dir)?],
            warnings: Vec::new(),
        });
    }
    let mut files = Vec::new();
    let mut skipped = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let p = entry.map_err(|e| Error::io(dir, e))?.path();
        if p.is_dir() {
            skipped.push((p, "a directory"));
        } else if p.extension().is_some_and(|x| x.eq_ignore_ascii_case("xml")) {
            files.push(p);
        } else {
            skipped.push((p, "not an .xml file"));
        }
    }
    files.sort();
    skipped.sort();
    let warnings: Vec<String> = skipped
        .iter()
        .map(|(p, why)| format!("{}: skipped, {why}", p.display()))
        .collect();
    for w in &warnings {
        log::warn!("{w}");
    }
    if files.is_empty() {
        return Err(Error::file(
            dir,
            "no JAAD annotation files (*.xml) in this directory",
        ));
    }
    let videos = parse_files(&files)?;
    Ok(JaadDir { videos, warnings })
}

/// Parses files on all cores; results in input order, the first error in
/// that order wins.
fn parse_files(files: &[PathBuf]) -> Result<Vec<JaadVideo>> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(files.len())
        .max(1);
    let next = AtomicUsize::new(0);
    let mut results: Vec<Option<Result<JaadVideo>>> = (0..files.len()).map(|_| None).collect();
    std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let mut mine = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(f) = files.get(i) else { break };
                        mine.push((i, read_jaad_file(f)));
                    }
                    mine
                })
            })
            .collect();
        for w in workers {
            let mine = w.join().unwrap_or_else(|p| std::panic::resume_unwind(p));
            for (i, r) in mine {
                results[i] = Some(r);
            }
        }
    });
    results
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(Error::Invalid("jaad: a file was not parsed".into()))))
        .collect()
}

// ---------------------------------------------------------------------------
// The fast path: one pass over the text, no tree, no copies but the ids and
// names kept. It accepts only the plain XML that JAAD files are made of
// (ASCII, elements, attributes, text, an XML declaration at the start) and
// gives `None` for anything else or for any error, so that the DOM parser
// (`parse_jaad_dom`) decides, with its error message and position. Where it
// answers, the answer is the DOM parser's (tests/jaad.rs compares the two on
// mutated files and on the real annotations).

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
fn parse_jaad_stream(s: &str, path: &Path) -> Option<JaadVideo> {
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

/// The JAAD protocol's parameters, defaults from the paper.
#[derive(Clone, Debug, PartialEq)]
pub struct JaadParams {
    /// Track labels used (`pedestrian`: the behaviour-annotated ones).
    pub labels: Vec<String>,
    /// JAAD 2.0 videos are 30 fps; the XML does not say.
    pub fps: f64,
    pub samples: SampleParams,
}

impl Default for JaadParams {
    fn default() -> Self {
        JaadParams {
            labels: vec!["pedestrian".to_string()],
            fps: 30.0,
            samples: SampleParams::default(),
        }
    }
}

/// Samples of the videos' tracks with the protocol's labels; a sample's
/// `video` indexes `videos` and its `track` the video's `tracks`.
pub fn jaad_samples(videos: &[JaadVideo], params: &JaadParams) -> Result<Vec<Sample>> {
    let mut out = Vec::new();
    for (vi, v) in videos.iter().enumerate() {
        let source = Source::new(params.fps, v.width, v.height);
        params.samples.validate(&source)?;
        for (ti, t) in v.tracks_labelled(&params.labels) {
            track_samples(
                &t.track,
                &source,
                &params.samples,
                vi as u32,
                ti as u32,
                &mut out,
            );
        }
    }
    Ok(out)
}

impl super::csv::SampleNames for [JaadVideo] {
    fn video_name(&self, sample: &Sample) -> &str {
        self.get(sample.video as usize)
            .map_or("", |v| v.name.as_str())
    }

    fn track_id(&self, sample: &Sample) -> &str {
        self.get(sample.video as usize)
            .and_then(|v| v.tracks.get(sample.track as usize))
            .map_or("", |t| t.track.id.as_str())
    }
}
