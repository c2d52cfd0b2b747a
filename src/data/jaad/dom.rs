//! The DOM parser (roxmltree): the reference, and the one that words and
//! places the errors.

use std::collections::BTreeMap;
use std::path::Path;

use roxmltree::{Document, Node, ParsingOptions};

use super::{video_number, JaadTrack, JaadVideo};
use crate::error::{Error, Result};
use crate::trajectory::{BBox, Track, TrackBox};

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
