//! The Molmo2 answer parser: a pure function from the model's answer text (and the sizes
//! and roles of the prompt's images) to points in pixels of the current image, every point
//! it did not use with the reason, whether the model said "There are none.", and which
//! pointing format it recognised. It also owns the inverse, [`format_points`], for fakes
//! and tests.
//!
//! # The formats read
//!
//! - Molmo2 (allenai/molmo2, `UnifiedPointFormatter`): `<points coords="...">label</points>`
//!   and `<tracks coords="...">label</tracks>`, with an optional `alt="..."` attribute
//!   (written before `coords`). `coords` holds one group per image or frame: a prefix, then
//!   repeated `ID X Y` triples with 1-based object ids and X, Y integers on a 0-1000 scale,
//!   zero-padded to 3 digits. Groups are separated by a tab (`html-v1`) or `;` (`html-v2`);
//!   like the official `(?:^|\t|:|,|;)` frame regex, `:` and `,` separate groups too. The
//!   prefix is the 1-based index of the image in the prompt for `<points>` with an integer
//!   prefix, and a timestamp in seconds (`%0.1f`) for `<tracks>` and for a prefix with a
//!   decimal point (video pointing). The answer may wrap the tag in a sentence ("Counting
//!   the <points ...>mugs</points> shows a total of 2.", "There are 2 <points ...>.").
//! - Molmo 1: `<point x="61.5" y="40.6" alt="...">label</point>` and
//!   `<points x1=".." y1=".." x2=".." y2=".." alt="...">label</points>` on a 0-100 scale.
//!   These carry no image index: they are read on the prompt's image when it has exactly
//!   one, and dropped as [`DropReason::NoImageIndex`] otherwise.
//! - "There are none." anywhere in the answer (any case) sets [`ParsedAnswer::none`]; the
//!   parser still reads any points the answer also holds, the caller decides.
//!
//! # A single image without a prefix
//!
//! The official single-image format always writes the prefix `1` ("1 for the frame index
//! of the first image, to match the multi-image format"), so `coords="1 1 900 400"` is
//! object 1 at (900, 400) on image 1. A group is read as prefix-less triples only when the
//! prompt has exactly one image, the group has a multiple of 3 numbers (a prefixed group
//! has 3k + 1), the ids run 1, 2, 3, ... in order and every coordinate is zero-padded to 3
//! or 4 digits (the official points regex): `coords="1 900 400"` is then object 1 at
//! (900, 400), while `coords="1 1 900"` is image 1 with an incomplete triple. Any other group of the wrong length keeps its prefix, and its last,
//! incomplete triple is dropped as [`DropReason::Malformed`].
//!
//! # Coordinates
//!
//! A value `v` on scale `S` (1000 or 100) lies on the image when `0 <= v <= S`; it maps
//! the image's extent, from the outer edge of the first pixel to the outer edge of the
//! last, so in [`PixelPoint`]'s convention (pixel centres at integers)
//! `x_px = v / S * width_px - 0.5`, clamped onto the centres of the border pixels (a point
//! on the outer half of a border pixel moves by at most half a pixel). Larger values, and
//! any value on an image of zero size, are dropped as [`DropReason::OutsideImage`]; every
//! returned point satisfies [`PixelPoint::is_inside`] for its image.
//!
//! The parser never panics and runs in time linear in the answer's length: an
//! unterminated tag ends the scan (everything after it is inside the tag).

use std::collections::BTreeMap;

use gam_core::PixelPoint;
use serde::{Deserialize, Serialize};

/// How many characters of answer text a drop record keeps.
const RAW_CHARS: usize = 120;

/// One image of the prompt, in prompt order (Molmo2 counts them from 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImageInfo {
    pub width_px: u32,
    pub height_px: u32,
    /// Whether this is the current frame, whose points are the targets; the others are
    /// context frames (from memory).
    pub current: bool,
    /// The frame's time in the time base the model was given (seconds), to match the
    /// timestamp prefixes of `<tracks>` and video pointing; `None` when it has none.
    pub stamp_s: Option<f64>,
}

impl ImageInfo {
    /// The current frame, without a timestamp.
    pub fn current(width_px: u32, height_px: u32) -> Self {
        Self { width_px, height_px, current: true, stamp_s: None }
    }

    /// A context frame, without a timestamp.
    pub fn context(width_px: u32, height_px: u32) -> Self {
        Self { width_px, height_px, current: false, stamp_s: None }
    }

    pub fn with_stamp_s(self, stamp_s: f64) -> Self {
        Self { stamp_s: Some(stamp_s), ..self }
    }
}

/// The Molmo2 tag a point came in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Molmo2Tag {
    Points,
    Tracks,
}

/// What separates the groups of a Molmo2 `coords` attribute.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroupSeparator {
    /// A tab: the `html-v1` pointing format.
    Tab,
    /// `;`: the `html-v2` pointing format.
    Semicolon,
    /// `:`, accepted by the official frame regex.
    Colon,
    /// `,`, accepted by the official frame regex.
    Comma,
}

impl GroupSeparator {
    pub fn as_char(self) -> char {
        match self {
            Self::Tab => '\t',
            Self::Semicolon => ';',
            Self::Colon => ':',
            Self::Comma => ',',
        }
    }

    fn from_char(c: char) -> Option<Self> {
        match c {
            '\t' => Some(Self::Tab),
            ';' => Some(Self::Semicolon),
            ':' => Some(Self::Colon),
            ',' => Some(Self::Comma),
            _ => None,
        }
    }
}

/// The pointing format of an answer (of its first pointing tag).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum AnswerFormat {
    /// `<points coords=..>` or `<tracks coords=..>`; `separator` is `None` when the
    /// attribute holds a single group (html-v1 and html-v2 read the same then).
    Molmo2 { tag: Molmo2Tag, separator: Option<GroupSeparator> },
    /// `<point x=".." y="..">`, 0-100.
    Molmo1Point,
    /// `<points x1=".." y1=".." ...>`, 0-100.
    Molmo1Points,
}

impl AnswerFormat {
    /// A short name for records: `molmo2-points-html-v2`, `molmo2-tracks`, `molmo1-point`.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Molmo2 { tag: Molmo2Tag::Points, separator: None } => "molmo2-points",
            Self::Molmo2 { tag: Molmo2Tag::Points, separator: Some(GroupSeparator::Tab) } => "molmo2-points-html-v1",
            Self::Molmo2 { tag: Molmo2Tag::Points, separator: Some(GroupSeparator::Semicolon) } => {
                "molmo2-points-html-v2"
            }
            Self::Molmo2 { tag: Molmo2Tag::Points, separator: Some(_) } => "molmo2-points-other-separator",
            Self::Molmo2 { tag: Molmo2Tag::Tracks, separator: None } => "molmo2-tracks",
            Self::Molmo2 { tag: Molmo2Tag::Tracks, separator: Some(GroupSeparator::Tab) } => "molmo2-tracks-html-v1",
            Self::Molmo2 { tag: Molmo2Tag::Tracks, separator: Some(GroupSeparator::Semicolon) } => {
                "molmo2-tracks-html-v2"
            }
            Self::Molmo2 { tag: Molmo2Tag::Tracks, separator: Some(_) } => "molmo2-tracks-other-separator",
            Self::Molmo1Point => "molmo1-point",
            Self::Molmo1Points => "molmo1-points",
        }
    }
}

/// A point on a current image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnswerPoint {
    /// In pixels of its image; always inside it.
    pub point: PixelPoint,
    /// The image it is on, 1-based in prompt order.
    pub image: usize,
    /// The model's object id (1-based; Molmo 1: the attribute index, 1 for `x`/`y`).
    pub object_id: u32,
    /// The group's timestamp, for `<tracks>` and video pointing.
    pub stamp_s: Option<f64>,
    /// The tag's text (`<points ...>label</points>`), trimmed; empty when it has none.
    pub label: String,
    pub alt: Option<String>,
}

/// Why a point of the answer is not a target.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum DropReason {
    /// A coordinate above the scale (1000, or 100 for Molmo 1), or an image of zero size.
    OutsideImage,
    /// On a context image (1-based prompt index), not the current one.
    ContextImage { image: usize },
    /// The image prefix names no image of the prompt (0, or past the last).
    NoSuchImage,
    /// The timestamp prefix matches no image's `stamp_s` (within half the last printed
    /// digit).
    NoFrameAt { stamp_s: f64 },
    /// No image index (Molmo 1, or prefix-less triples) while the prompt has several
    /// images (or none).
    NoImageIndex,
    /// Not readable: an incomplete triple, a non-numeric field, a tag without
    /// coordinates, an unterminated tag.
    Malformed,
}

/// A point (or a piece of answer) that is not used, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DroppedPoint {
    pub reason: DropReason,
    /// The image it names, when known (1-based).
    pub image: Option<usize>,
    pub object_id: Option<u32>,
    /// Where it is in pixels of its image, for a point on a context image.
    pub point: Option<PixelPoint>,
    pub label: String,
    /// The answer text it came from (at most 120 characters).
    pub raw: String,
}

/// What [`parse_answer`] read.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ParsedAnswer {
    /// The points on the current image(s), in answer order.
    pub points: Vec<AnswerPoint>,
    /// Everything pointed at that is not in `points`.
    pub dropped: Vec<DroppedPoint>,
    /// Whether the answer says "There are none.".
    pub none: bool,
    /// The format of the first pointing tag; `None` when there is none.
    pub format: Option<AnswerFormat>,
}

impl ParsedAnswer {
    /// The target points in pixels, in answer order.
    pub fn pixel_points(&self) -> Vec<PixelPoint> {
        self.points.iter().map(|p| p.point).collect()
    }

    fn drop(&mut self, reason: DropReason, image: Option<usize>, label: &str, raw: &str) {
        self.dropped.push(DroppedPoint {
            reason,
            image,
            object_id: None,
            point: None,
            label: label.to_owned(),
            raw: clip(raw),
        });
    }
}

/// Reads a Molmo2 (or Molmo 1) answer; see the module docs for the formats and rules.
/// `images` lists the prompt's images in order.
pub fn parse_answer(text: &str, images: &[ImageInfo]) -> ParsedAnswer {
    let mut out = ParsedAnswer { none: text.to_ascii_lowercase().contains("there are none"), ..Default::default() };
    // Closing tags known to be absent after some position (then absent after any later one).
    let mut unclosed: Vec<&str> = Vec::new();
    let mut pos = 0;
    while let Some(off) = text.get(pos..).and_then(|s| s.find('<')) {
        let start = pos + off;
        let after = start + 1;
        let Some(name) = text.get(after..).and_then(tag_name) else {
            pos = after;
            continue;
        };
        let Some(tag) = scan_tag(text, after + name.len()) else {
            out.drop(DropReason::Malformed, None, "", text.get(start..).unwrap_or_default());
            break;
        };
        let raw_tag = text.get(start..tag.end).unwrap_or_default();
        let mut next = tag.end;
        let mut label = "";
        if !tag.self_closing && !unclosed.contains(&name) {
            let close = format!("</{name}>");
            match text.get(tag.end..).and_then(|s| s.find(&close)) {
                Some(at) => {
                    label = text.get(tag.end..tag.end + at).unwrap_or_default().trim();
                    next = tag.end + at + close.len();
                }
                None => unclosed.push(name),
            }
        }
        read_tag(name, &tag.attrs, label, raw_tag, images, &mut out);
        pos = next;
    }
    out
}

/// One image's points for [`format_points`].
#[derive(Debug, Clone, Copy)]
pub struct ImagePoints<'a> {
    /// 1-based prompt index, written as the group prefix.
    pub image: usize,
    pub width_px: u32,
    pub height_px: u32,
    pub points: &'a [PixelPoint],
}

/// Writes points as Molmo2 does (`<points alt=".." coords="1 1 900 400;2 2 100 200">label</points>`):
/// ids run on across groups from 1, coordinates are rounded onto 0-1000 (clamped) and
/// zero-padded to 3 digits; points keep their order (the model sorts them by x then y).
/// No points at all give "There are none.".
pub fn format_points(label: &str, alt: Option<&str>, groups: &[ImagePoints<'_>], separator: GroupSeparator) -> String {
    let mut id = 1usize;
    let mut parts = Vec::new();
    for g in groups.iter().filter(|g| !g.points.is_empty()) {
        let mut part = g.image.to_string();
        for p in g.points {
            let x = to_scale(p.x_px, g.width_px);
            let y = to_scale(p.y_px, g.height_px);
            part.push_str(&format!(" {id} {x:03} {y:03}"));
            id += 1;
        }
        parts.push(part);
    }
    if parts.is_empty() {
        return "There are none.".to_owned();
    }
    let coords = parts.join(&separator.as_char().to_string());
    let alt = alt.map(|a| format!(" alt=\"{a}\"")).unwrap_or_default();
    format!("<points{alt} coords=\"{coords}\">{label}</points>")
}

/// A pixel coordinate onto 0-1000 (the inverse of [`to_pixel`] before clamping).
fn to_scale(v_px: f64, size_px: u32) -> i64 {
    if size_px == 0 || !v_px.is_finite() {
        return 0;
    }
    // In range by the clamp: the cast cannot saturate.
    ((v_px + 0.5) / f64::from(size_px) * 1000.0).round().clamp(0.0, 1000.0) as i64
}

/// A value on `0..=scale` to pixels of a side of `size_px`; `None` when off the image.
fn to_pixel(v: f64, scale: f64, size_px: u32) -> Option<f64> {
    if size_px == 0 || !v.is_finite() || !(0.0..=scale).contains(&v) {
        return None;
    }
    let size = f64::from(size_px);
    Some((v / scale * size - 0.5).max(0.0).min(size - 1.0))
}

/// The pointing tag `rest` (the text after a `<`) starts with.
fn tag_name(rest: &str) -> Option<&'static str> {
    ["points", "tracks", "point"].into_iter().find(|name| {
        rest.strip_prefix(name)
            .is_some_and(|tail| tail.chars().next().is_none_or(|c| c.is_whitespace() || c == '>' || c == '/'))
    })
}

/// A scanned opening tag.
#[derive(Debug)]
struct Tag {
    attrs: Vec<(String, String)>,
    /// Byte index just past its `>`.
    end: usize,
    self_closing: bool,
}

/// Reads the attributes of a tag whose body starts at byte `from`, up to its unquoted
/// `>`; `None` when the text ends first.
fn scan_tag(text: &str, from: usize) -> Option<Tag> {
    let body = text.get(from..)?;
    let mut chars = body.char_indices().peekable();
    let mut attrs = Vec::new();
    let mut slash = false;
    loop {
        let (i, c) = chars.next()?;
        match c {
            '>' => return Some(Tag { attrs, end: from + i + 1, self_closing: slash }),
            '/' => slash = true,
            c if c.is_whitespace() => {}
            '"' => {
                // A stray quoted string: skip it whole.
                slash = false;
                while chars.next()?.1 != '"' {}
            }
            c => {
                slash = false;
                let mut name = String::from(c);
                while let Some(&(_, d)) = chars.peek() {
                    if d == '=' || d == '>' || d == '/' || d == '"' || d.is_whitespace() {
                        break;
                    }
                    name.push(d);
                    chars.next();
                }
                while chars.peek().is_some_and(|&(_, d)| d.is_whitespace()) {
                    chars.next();
                }
                let mut value = String::new();
                if chars.peek().is_some_and(|&(_, d)| d == '=') {
                    chars.next();
                    while chars.peek().is_some_and(|&(_, d)| d.is_whitespace()) {
                        chars.next();
                    }
                    if chars.peek().is_some_and(|&(_, d)| d == '"') {
                        chars.next();
                        loop {
                            let (_, d) = chars.next()?;
                            if d == '"' {
                                break;
                            }
                            value.push(d);
                        }
                    } else {
                        while let Some(&(_, d)) = chars.peek() {
                            if d == '>' || d.is_whitespace() {
                                break;
                            }
                            value.push(d);
                            chars.next();
                        }
                    }
                }
                attrs.push((name, value));
            }
        }
    }
}

/// Reads one pointing tag into `out`.
fn read_tag(
    name: &str,
    attrs: &[(String, String)],
    label: &str,
    raw: &str,
    images: &[ImageInfo],
    out: &mut ParsedAnswer,
) {
    let attr = |key: &str| attrs.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str());
    let alt = attr("alt");
    let ctx = TagContext { label, alt, images };
    if name != "point" {
        if let Some(coords) = attr("coords") {
            let tag = if name == "tracks" { Molmo2Tag::Tracks } else { Molmo2Tag::Points };
            let separator = coords.chars().find_map(GroupSeparator::from_char);
            out.format.get_or_insert(AnswerFormat::Molmo2 { tag, separator });
            for group in coords.split(|c| GroupSeparator::from_char(c).is_some()) {
                read_group(tag, group, &ctx, out);
            }
            return;
        }
    }
    // Molmo 1: `x`/`y` (id 1) or `x1`/`y1`, `x2`/`y2`, ...
    let mut pairs: BTreeMap<u32, (Option<&str>, Option<&str>)> = BTreeMap::new();
    for (k, v) in attrs {
        let (axis, index) = match k.split_at_checked(1) {
            Some((axis @ ("x" | "y"), index)) => (axis, index),
            _ => continue,
        };
        let id = if index.is_empty() {
            1
        } else if index.bytes().all(|b| b.is_ascii_digit()) {
            match index.parse::<u32>() {
                Ok(id) => id,
                Err(_) => continue,
            }
        } else {
            continue;
        };
        let slot = pairs.entry(id).or_default();
        let field = if axis == "x" { &mut slot.0 } else { &mut slot.1 };
        field.get_or_insert(v.as_str());
    }
    if name == "tracks" || pairs.is_empty() {
        out.drop(DropReason::Malformed, None, label, raw);
        return;
    }
    out.format.get_or_insert(if name == "point" { AnswerFormat::Molmo1Point } else { AnswerFormat::Molmo1Points });
    let image = sole_image(images);
    for (id, (x, y)) in pairs {
        let coords = x.zip(y).and_then(|(x, y)| parse_decimal(x).zip(parse_decimal(y)));
        let raw_pair = format!("x{id}={:?} y{id}={:?}", x.unwrap_or_default(), y.unwrap_or_default());
        let place = match coords {
            None => Err(DropReason::Malformed),
            Some((vx, vy)) => image.map(|k| (k, None, vx, vy)),
        };
        ctx.place(place, 100.0, id, &raw_pair, out);
    }
}

/// What the points of one tag share.
#[derive(Debug)]
struct TagContext<'a> {
    label: &'a str,
    alt: Option<&'a str>,
    images: &'a [ImageInfo],
}

/// Where a point is: (image, timestamp, x, y on the scale), or why it is not anywhere.
type Placement = Result<(usize, Option<f64>, f64, f64), DropReason>;

impl TagContext<'_> {
    /// Keeps the point or records why not.
    fn place(&self, place: Placement, scale: f64, object_id: u32, raw: &str, out: &mut ParsedAnswer) {
        let mut dropped = DroppedPoint {
            reason: DropReason::Malformed,
            image: None,
            object_id: Some(object_id),
            point: None,
            label: self.label.to_owned(),
            raw: clip(raw),
        };
        match place {
            Err(reason) => dropped.reason = reason,
            Ok((image, stamp_s, vx, vy)) => {
                dropped.image = Some(image);
                let info = image.checked_sub(1).and_then(|i| self.images.get(i));
                let xy = info.and_then(|info| {
                    to_pixel(vx, scale, info.width_px).zip(to_pixel(vy, scale, info.height_px)).map(|p| (info, p))
                });
                match xy {
                    None => dropped.reason = DropReason::OutsideImage,
                    Some((info, (x_px, y_px))) => {
                        let point = PixelPoint::new(x_px, y_px);
                        if info.current {
                            out.points.push(AnswerPoint {
                                point,
                                image,
                                object_id,
                                stamp_s,
                                label: self.label.to_owned(),
                                alt: self.alt.map(str::to_owned),
                            });
                            return;
                        }
                        dropped.reason = DropReason::ContextImage { image };
                        dropped.point = Some(point);
                    }
                }
            }
        }
        out.dropped.push(dropped);
    }
}

/// Reads one group of a `coords` attribute.
fn read_group(tag: Molmo2Tag, group: &str, ctx: &TagContext<'_>, out: &mut ParsedAnswer) {
    let tokens: Vec<&str> = group.split_whitespace().collect();
    if tokens.is_empty() {
        return;
    }
    let prefixless = ctx.images.len() == 1
        && tokens.len() % 3 == 0
        && tokens.chunks(3).enumerate().all(|(i, t)| match t {
            [id, x, y] => id.parse::<usize>().ok() == Some(i + 1) && padded(x) && padded(y),
            _ => false,
        });
    let (image, stamp_s, triples): (Result<usize, DropReason>, Option<f64>, &[&str]) = if prefixless {
        (Ok(1), None, &tokens)
    } else {
        let Some((prefix, rest)) = tokens.split_first() else { return };
        let (image, stamp_s) = resolve_prefix(tag, prefix, ctx.images);
        (image, stamp_s, rest)
    };
    if triples.is_empty() {
        out.drop(DropReason::Malformed, image.ok(), ctx.label, group);
        return;
    }
    for triple in triples.chunks(3) {
        let raw = triple.join(" ");
        let &[id, x, y] = triple else {
            let mut d = DroppedPoint {
                reason: DropReason::Malformed,
                image: image.ok(),
                object_id: None,
                point: None,
                label: ctx.label.to_owned(),
                raw: clip(&raw),
            };
            d.object_id = triple.first().and_then(|id| id.parse().ok());
            out.dropped.push(d);
            continue;
        };
        let id_value = digits(id).and_then(|_| id.parse::<u32>().ok());
        let Some(object_id) = id_value else {
            out.drop(DropReason::Malformed, image.ok(), ctx.label, &raw);
            continue;
        };
        let place = match digits(x).zip(digits(y)) {
            None => Err(DropReason::Malformed),
            Some((vx, vy)) => image.map(|k| (k, stamp_s, vx, vy)),
        };
        ctx.place(place, 1000.0, object_id, &raw, out);
    }
}

/// The image a group prefix names, and its timestamp when it is one.
fn resolve_prefix(tag: Molmo2Tag, prefix: &str, images: &[ImageInfo]) -> (Result<usize, DropReason>, Option<f64>) {
    if tag == Molmo2Tag::Tracks || prefix.contains('.') {
        let Some(t) = parse_decimal(prefix) else { return (Err(DropReason::Malformed), None) };
        let decimals = prefix.split_once('.').map_or(0, |(_, d)| d.len()).min(9);
        // Half the last printed digit (the prefix is rounded), and a little for binary floats.
        let tolerance_s = 0.5 * 10f64.powi(-(decimals as i32)) + 1e-9;
        let nearest = images
            .iter()
            .enumerate()
            .filter_map(|(i, im)| im.stamp_s.map(|s| (i + 1, (s - t).abs())))
            .filter(|&(_, d)| d <= tolerance_s)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        return (nearest.map(|(k, _)| k).ok_or(DropReason::NoFrameAt { stamp_s: t }), Some(t));
    }
    if digits(prefix).is_none() {
        return (Err(DropReason::Malformed), None);
    }
    let image = prefix.parse::<usize>().ok().filter(|k| (1..=images.len()).contains(k));
    (image.ok_or(DropReason::NoSuchImage), None)
}

/// The image of a point that names none: the only one of the prompt.
fn sole_image(images: &[ImageInfo]) -> Result<usize, DropReason> {
    if images.len() == 1 {
        Ok(1)
    } else {
        Err(DropReason::NoImageIndex)
    }
}

/// Whether a coordinate is written as Molmo2 writes it: 3 or 4 digits (zero-padded).
fn padded(s: &str) -> bool {
    (3..=4).contains(&s.len()) && s.bytes().all(|b| b.is_ascii_digit())
}

/// The value of a non-empty run of ASCII digits (infinite when it overflows).
fn digits(s: &str) -> Option<f64> {
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse::<f64>().ok()
}

/// A non-negative decimal (`61.5`, `7`, `.5`): digits and at most one point, nothing else
/// (no sign, exponent, `inf` or `NaN`).
fn parse_decimal(s: &str) -> Option<f64> {
    let s = s.trim();
    let points = s.bytes().filter(|&b| b == b'.').count();
    let ok = points <= 1 && s.bytes().any(|b| b.is_ascii_digit()) && s.bytes().all(|b| b.is_ascii_digit() || b == b'.');
    if !ok {
        return None;
    }
    s.parse::<f64>().ok().filter(|v| v.is_finite())
}

/// At most [`RAW_CHARS`] characters of `s`.
fn clip(s: &str) -> String {
    s.chars().take(RAW_CHARS).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn one(w: u32, h: u32) -> Vec<ImageInfo> {
        vec![ImageInfo::current(w, h)]
    }

    fn near(p: PixelPoint, x_px: f64, y_px: f64) -> bool {
        (p.x_px - x_px).abs() < 1e-9 && (p.y_px - y_px).abs() < 1e-9
    }

    #[test]
    fn official_example_reads_two_points_on_the_single_image() {
        let a = parse_answer(r#"<points coords="1 1 900 400 2 911 800">mug</points>"#, &one(1000, 500));
        assert_eq!(a.format, Some(AnswerFormat::Molmo2 { tag: Molmo2Tag::Points, separator: None }));
        assert_eq!(a.format.map(|f| f.name()), Some("molmo2-points"));
        assert!(a.dropped.is_empty(), "{:?}", a.dropped);
        assert!(!a.none);
        assert_eq!(a.points.len(), 2);
        assert!(near(a.points[0].point, 899.5, 199.5), "{:?}", a.points[0]);
        assert!(near(a.points[1].point, 910.5, 399.5), "{:?}", a.points[1]);
        assert_eq!((a.points[0].object_id, a.points[1].object_id), (1, 2));
        assert!(a.points.iter().all(|p| p.label == "mug" && p.image == 1 && p.alt.is_none() && p.stamp_s.is_none()));
    }

    #[test]
    fn official_none_answer_sets_none() {
        let a = parse_answer("There are none.", &one(640, 480));
        assert!(a.none);
        assert!(a.points.is_empty() && a.dropped.is_empty() && a.format.is_none());
        assert!(parse_answer("there are NONE in the image", &one(640, 480)).none);
        assert!(!parse_answer("There are 2 mugs.", &one(640, 480)).none);
    }

    #[test]
    fn official_molmo1_point_reads_on_0_to_100() {
        let a = parse_answer(r#"<point x="61.5" y="40.6" alt="a mug">mug</point>"#, &one(640, 480));
        assert_eq!(a.format, Some(AnswerFormat::Molmo1Point));
        assert_eq!(a.points.len(), 1);
        let p = &a.points[0];
        assert!(near(p.point, 0.615 * 640.0 - 0.5, 0.406 * 480.0 - 0.5), "{p:?}");
        assert_eq!((p.object_id, p.label.as_str(), p.alt.as_deref()), (1, "mug", Some("a mug")));
    }

    #[test]
    fn official_molmo1_points_read_each_index() {
        let text = r#"<points x1="10" y1="20" x2="30.5" y2="40" x3="50" y3="60.25" alt="blocks">blocks</points>"#;
        let a = parse_answer(text, &one(200, 100));
        assert_eq!(a.format, Some(AnswerFormat::Molmo1Points));
        let ids: Vec<u32> = a.points.iter().map(|p| p.object_id).collect();
        assert_eq!(ids, vec![1, 2, 3]);
        assert!(near(a.points[0].point, 19.5, 19.5));
        assert!(near(a.points[1].point, 60.5, 39.5));
        assert!(near(a.points[2].point, 99.5, 59.75));
        assert!(a.points.iter().all(|p| p.alt.as_deref() == Some("blocks")));
    }

    #[test]
    fn several_points_keep_answer_order_and_ids() {
        let a = parse_answer(
            r#"<points coords="1 1 100 100 2 200 200 3 300 300 4 400 400">cubes</points>"#,
            &one(100, 100),
        );
        let ids: Vec<u32> = a.points.iter().map(|p| p.object_id).collect();
        assert_eq!(ids, vec![1, 2, 3, 4]);
        assert!(near(a.points[3].point, 39.5, 39.5));
    }

    #[test]
    fn alt_attribute_is_kept() {
        let a = parse_answer(r#"<points alt="the red block" coords="1 1 250 750">red block</points>"#, &one(400, 400));
        assert_eq!(a.points.len(), 1);
        assert_eq!(a.points[0].alt.as_deref(), Some("the red block"));
        assert_eq!(a.points[0].label, "red block");
        assert!(near(a.points[0].point, 99.5, 299.5));
        // A `>` inside the quoted alt does not end the tag.
        let a = parse_answer(r#"<points alt="a > b" coords="1 1 500 500">x</points>"#, &one(100, 100));
        assert_eq!(a.points.len(), 1);
        assert_eq!(a.points[0].alt.as_deref(), Some("a > b"));
    }

    fn context_then_current() -> Vec<ImageInfo> {
        vec![ImageInfo::context(320, 240), ImageInfo::context(320, 240), ImageInfo::current(640, 480)]
    }

    #[test]
    fn html_v2_keeps_the_current_image_and_reports_context_points() {
        let text = r#"<points coords="1 1 100 100;3 2 500 500 3 250 750">cup</points>"#;
        let a = parse_answer(text, &context_then_current());
        assert_eq!(
            a.format,
            Some(AnswerFormat::Molmo2 { tag: Molmo2Tag::Points, separator: Some(GroupSeparator::Semicolon) })
        );
        assert_eq!(a.format.map(|f| f.name()), Some("molmo2-points-html-v2"));
        assert_eq!(a.points.len(), 2);
        assert!(a.points.iter().all(|p| p.image == 3));
        assert!(near(a.points[0].point, 319.5, 239.5));
        assert!(near(a.points[1].point, 159.5, 359.5));
        assert_eq!(a.dropped.len(), 1);
        let d = &a.dropped[0];
        assert_eq!(d.reason, DropReason::ContextImage { image: 1 });
        assert_eq!((d.image, d.object_id), (Some(1), Some(1)));
        assert!(near(d.point.unwrap(), 31.5, 23.5), "{d:?}");
        assert_eq!(d.raw, "1 100 100");
    }

    #[test]
    fn html_v1_tab_groups_read_the_same() {
        let text = "<points coords=\"1 1 100 100\t2 2 200 200\t3 3 500 500\">cup</points>";
        let a = parse_answer(text, &context_then_current());
        assert_eq!(
            a.format,
            Some(AnswerFormat::Molmo2 { tag: Molmo2Tag::Points, separator: Some(GroupSeparator::Tab) })
        );
        assert_eq!(a.format.map(|f| f.name()), Some("molmo2-points-html-v1"));
        assert_eq!(a.points.len(), 1);
        assert_eq!((a.points[0].image, a.points[0].object_id), (3, 3));
        let reasons: Vec<DropReason> = a.dropped.iter().map(|d| d.reason).collect();
        assert_eq!(reasons, vec![DropReason::ContextImage { image: 1 }, DropReason::ContextImage { image: 2 }]);
    }

    #[test]
    fn tracks_match_timestamps_to_frames() {
        let images = [ImageInfo::context(100, 100).with_stamp_s(0.0), ImageInfo::current(200, 100).with_stamp_s(0.5)];
        let text = "<tracks coords=\"0.0 1 100 200 2 300 400\t0.5 1 150 250\t2.0 1 500 500\">ball</tracks>";
        let a = parse_answer(text, &images);
        assert_eq!(
            a.format,
            Some(AnswerFormat::Molmo2 { tag: Molmo2Tag::Tracks, separator: Some(GroupSeparator::Tab) })
        );
        assert_eq!(a.points.len(), 1);
        let p = &a.points[0];
        assert_eq!((p.image, p.object_id, p.stamp_s), (2, 1, Some(0.5)));
        assert!(near(p.point, 29.5, 24.5));
        let reasons: Vec<DropReason> = a.dropped.iter().map(|d| d.reason).collect();
        assert_eq!(
            reasons,
            vec![
                DropReason::ContextImage { image: 1 },
                DropReason::ContextImage { image: 1 },
                DropReason::NoFrameAt { stamp_s: 2.0 }
            ]
        );
        // Timestamps in `<points>` (video pointing) work the same, with `;`.
        let a = parse_answer(r#"<points coords="0.5 1 500 500;0.0 2 100 100">ball</points>"#, &images);
        assert_eq!(a.points.len(), 1);
        assert_eq!(a.points[0].stamp_s, Some(0.5));
        // Frames without stamps match no timestamp.
        let a = parse_answer(r#"<tracks coords="0.5 1 500 500">ball</tracks>"#, &one(100, 100));
        assert_eq!(a.dropped[0].reason, DropReason::NoFrameAt { stamp_s: 0.5 });
    }

    #[test]
    fn answers_wrapped_in_sentences_are_read() {
        let images = one(1000, 1000);
        let a = parse_answer(
            r#"Counting the <points coords="1 1 500 500 2 600 600">red blocks</points> shows a total of 2."#,
            &images,
        );
        assert_eq!(a.points.len(), 2);
        assert_eq!(a.points[0].label, "red blocks");
        let a = parse_answer(r#"There are 1 <points alt="cup" coords="1 1 010 020">cup</points>."#, &images);
        assert_eq!(a.points.len(), 1);
        assert!(near(a.points[0].point, 9.5, 19.5));
        let a =
            parse_answer("Sure!\nThe mug is here: <point x=\"50\" y=\"50\" alt=\"mug\">mug</point>. Done.", &images);
        assert_eq!(a.points.len(), 1);
        // Two tags in one answer: both read; the format is the first one's.
        let a = parse_answer(
            r#"<points coords="1 1 100 100">a</points> and <tracks coords="0.0 1 200 200">b</tracks>"#,
            &[ImageInfo::current(10, 10).with_stamp_s(0.0)],
        );
        assert_eq!(a.points.len(), 2);
        assert_eq!((a.points[0].label.as_str(), a.points[1].label.as_str()), ("a", "b"));
        assert_eq!(a.format, Some(AnswerFormat::Molmo2 { tag: Molmo2Tag::Points, separator: None }));
    }

    #[test]
    fn points_outside_the_image_are_dropped() {
        let a = parse_answer(r#"<points coords="1 1 1200 400 2 500 1001 3 1000 000">x</points>"#, &one(100, 50));
        assert_eq!(a.points.len(), 1, "{a:?}");
        assert!(near(a.points[0].point, 99.0, 0.0), "the far edge clamps onto the last pixel: {:?}", a.points[0]);
        let reasons: Vec<DropReason> = a.dropped.iter().map(|d| d.reason).collect();
        assert_eq!(reasons, vec![DropReason::OutsideImage, DropReason::OutsideImage]);
        assert_eq!(a.dropped[0].object_id, Some(1));
        let a = parse_answer(
            r#"<point x="100.5" y="10">x</point><points x1="99" y1="101" x2="100" y2="0">y</points>"#,
            &one(10, 10),
        );
        assert_eq!(a.points.len(), 1);
        assert!(near(a.points[0].point, 9.0, 0.0));
        assert_eq!(a.dropped.len(), 2);
        assert!(a.dropped.iter().all(|d| d.reason == DropReason::OutsideImage));
        // An image of zero size holds no point.
        let a = parse_answer(r#"<points coords="1 1 500 500">x</points>"#, &one(0, 10));
        assert_eq!(a.dropped[0].reason, DropReason::OutsideImage);
    }

    #[test]
    fn prefixes_naming_no_image_are_dropped() {
        let images = [ImageInfo::context(10, 10), ImageInfo::current(10, 10)];
        let a = parse_answer(
            r#"<points coords="3 1 500 500;0 2 500 500;99999999999999999999999 3 1 1">x</points>"#,
            &images,
        );
        assert!(a.points.is_empty());
        assert_eq!(a.dropped.len(), 3);
        assert!(a.dropped.iter().all(|d| d.reason == DropReason::NoSuchImage), "{:?}", a.dropped);
        let a = parse_answer(r#"<points coords="1 1 500 500">x</points>"#, &[]);
        assert_eq!(a.dropped[0].reason, DropReason::NoSuchImage);
    }

    #[test]
    fn a_single_image_group_without_prefix_is_read_when_unambiguous() {
        let a = parse_answer(r#"<points coords="1 900 400 2 100 200">mug</points>"#, &one(1000, 1000));
        assert_eq!(a.points.len(), 2, "{a:?}");
        assert!(near(a.points[0].point, 899.5, 399.5));
        assert_eq!(a.points[1].object_id, 2);
        // With several images the group keeps its prefix and the tail is malformed.
        let images = [ImageInfo::context(10, 10), ImageInfo::current(10, 10)];
        let a = parse_answer(r#"<points coords="1 900 400">mug</points>"#, &images);
        assert!(a.points.is_empty());
        assert_eq!(a.dropped[0].reason, DropReason::Malformed);
        // Ids not running 1, 2, ...: a truncated prefixed group, not prefix-less triples.
        let a = parse_answer(r#"<points coords="1 1 900 400 2 911">mug</points>"#, &one(1000, 1000));
        assert_eq!(a.points.len(), 1);
        assert_eq!(a.dropped.len(), 1);
        assert_eq!((a.dropped[0].reason, a.dropped[0].object_id), (DropReason::Malformed, Some(2)));
    }

    #[test]
    fn molmo1_with_several_images_has_no_image_index() {
        let images = [ImageInfo::context(10, 10), ImageInfo::current(10, 10)];
        let a = parse_answer(r#"<point x="50" y="50">mug</point>"#, &images);
        assert!(a.points.is_empty());
        assert_eq!(a.dropped[0].reason, DropReason::NoImageIndex);
    }

    #[test]
    fn malformed_and_partial_tags_are_reported_not_read() {
        let images = one(100, 100);
        let cases: &[(&str, usize)] = &[
            (r#"<points coords="1 1 900 40"#, 1),            // truncated inside the attribute
            (r#"<points coords="1 1 900 400""#, 1),          // truncated before `>`
            (r#"<points coords="1 1 900">mug</points>"#, 1), // incomplete triple
            (r#"<points coords="1">mug</points>"#, 1),       // a prefix alone
            (r#"<points>mug</points>"#, 1),                  // no coordinates
            (r#"<points coords="1 1 abc 400">m</points>"#, 1),
            (r#"<points coords="1 x 100 400">m</points>"#, 1),
            (r#"<points coords="x 1 100 400">m</points>"#, 1),
            (r#"<tracks coords="x.y 1 100 400">m</tracks>"#, 1),
            (r#"<point x="nan" y="inf">m</point>"#, 1),
            (r#"<point x="-5" y="1e3">m</point>"#, 1),
            (r#"<point x="5">m</point>"#, 1),
            (r#"<tracks x="5" y="5">m</tracks>"#, 1),
        ];
        for &(text, n) in cases {
            let a = parse_answer(text, &images);
            assert!(a.points.is_empty(), "{text}: {a:?}");
            assert_eq!(a.dropped.len(), n, "{text}: {a:?}");
            assert!(a.dropped.iter().all(|d| d.reason == DropReason::Malformed), "{text}: {a:?}");
        }
        // Not pointing tags at all.
        for text in ["<pointer x=\"5\" y=\"5\">", "<p>points</p>", "< points coords=\"1 1 1 1\">", "a < b", "<", ""] {
            let a = parse_answer(text, &images);
            assert!(a.points.is_empty() && a.dropped.is_empty() && a.format.is_none(), "{text}: {a:?}");
        }
        // A tag without its closing tag still reads; a self-closing one too.
        let a = parse_answer(r#"<points coords="1 1 500 500">mug"#, &images);
        assert_eq!((a.points.len(), a.points[0].label.as_str()), (1, ""));
        let a = parse_answer(r#"<points coords="1 1 500 500"/> and <points coords="1 1 100 100"/>"#, &images);
        assert_eq!(a.points.len(), 2);
        // Long raw text is clipped in the record.
        let long = format!("<points coords=\"1 1 {}", "5".repeat(1000));
        assert_eq!(parse_answer(&long, &images).dropped[0].raw.chars().count(), RAW_CHARS);
    }

    #[test]
    fn the_record_serialises_and_reads_back() {
        let a = parse_answer(
            r#"<points alt="c" coords="1 1 100 100;2 2 500 500;7 3 1 1">cup</points> There are none."#,
            &[ImageInfo::context(10, 10), ImageInfo::current(10, 10)],
        );
        let json = serde_json::to_value(&a).unwrap();
        assert_eq!(json["format"]["kind"], "molmo2");
        assert_eq!(json["dropped"][0]["reason"]["reason"], "context_image");
        assert_eq!(json["dropped"][1]["reason"]["reason"], "no_such_image");
        let back: ParsedAnswer = serde_json::from_value(json).unwrap();
        assert_eq!(back, a);
    }

    #[test]
    fn format_points_writes_the_official_form() {
        let cur = [PixelPoint::new(899.5, 199.5), PixelPoint::new(910.5, 399.5)];
        let g = [ImagePoints { image: 1, width_px: 1000, height_px: 500, points: &cur }];
        assert_eq!(
            format_points("mug", None, &g, GroupSeparator::Semicolon),
            r#"<points coords="1 1 900 400 2 911 800">mug</points>"#
        );
        let ctx = [PixelPoint::new(0.0, 0.0)];
        let g = [
            ImagePoints { image: 1, width_px: 10, height_px: 10, points: &ctx },
            ImagePoints { image: 2, width_px: 1000, height_px: 500, points: &cur },
        ];
        assert_eq!(
            format_points("mug", Some("a mug"), &g, GroupSeparator::Tab),
            "<points alt=\"a mug\" coords=\"1 1 050 050\t2 2 900 400 3 911 800\">mug</points>"
        );
        assert_eq!(format_points("mug", None, &[], GroupSeparator::Tab), "There are none.");
    }

    /// Text made of the answer grammar's pieces, to reach deep into the parser.
    fn answerish() -> impl Strategy<Value = String> {
        let piece = prop_oneof![
            Just("<points".to_owned()),
            Just("<tracks".to_owned()),
            Just("<point".to_owned()),
            Just(" coords=\"".to_owned()),
            Just(" alt=\"".to_owned()),
            Just(" x=\"".to_owned()),
            Just(" y=\"".to_owned()),
            Just(" x1=\"".to_owned()),
            Just(" y1=\"".to_owned()),
            Just("\"".to_owned()),
            Just(">".to_owned()),
            Just("/>".to_owned()),
            Just("</points>".to_owned()),
            Just("</tracks>".to_owned()),
            Just("</point>".to_owned()),
            Just(" ".to_owned()),
            Just(";".to_owned()),
            Just("\t".to_owned()),
            Just(".".to_owned()),
            Just("There are none.".to_owned()),
            "[0-9]{1,5}",
            "[0-9 ;\t.]{1,12}",
            "\\PC{1,3}",
        ];
        prop::collection::vec(piece, 0..40).prop_map(|v| v.concat())
    }

    fn images_strategy() -> impl Strategy<Value = Vec<ImageInfo>> {
        let image =
            (0u32..3000, 0u32..3000, any::<bool>(), prop::option::of(0.0f64..5.0)).prop_map(|(w, h, current, s)| {
                ImageInfo { width_px: w, height_px: h, current, stamp_s: s.map(|s| (s * 10.0).round() / 10.0) }
            });
        prop::collection::vec(image, 0..4)
    }

    fn check_inside(a: &ParsedAnswer, images: &[ImageInfo]) -> Result<(), TestCaseError> {
        for p in &a.points {
            let info = p.image.checked_sub(1).and_then(|i| images.get(i));
            prop_assert!(info.is_some(), "{p:?} names no image");
            let info = info.unwrap();
            prop_assert!(info.current, "{p:?} is on a context image");
            prop_assert!(p.point.is_inside(info.width_px, info.height_px), "{p:?} lies outside {info:?}");
            prop_assert!(p.point.pixel(info.width_px, info.height_px).is_some());
        }
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(
            std::env::var("GAM_PROPTEST_CASES").ok().and_then(|s| s.parse().ok()).unwrap_or(2000)
        ))]

        #[test]
        fn parsing_never_panics_on_arbitrary_strings(text in "\\PC*", images in images_strategy()) {
            let a = parse_answer(&text, &images);
            check_inside(&a, &images)?;
        }

        #[test]
        fn parsing_never_panics_on_answer_like_text(text in answerish(), images in images_strategy()) {
            let a = parse_answer(&text, &images);
            check_inside(&a, &images)?;
        }

        #[test]
        fn returned_points_lie_inside_the_image(
            values in prop::collection::vec((0u32..10, 0u32..1500, 0u32..1500), 1..8),
            prefix in 0usize..4,
            images in images_strategy(),
        ) {
            let coords: Vec<String> = values.iter().map(|(id, x, y)| format!("{id} {x:03} {y:03}")).collect();
            let text = format!("<points coords=\"{prefix} {}\">x</points>", coords.join(" "));
            let a = parse_answer(&text, &images);
            check_inside(&a, &images)?;
            prop_assert_eq!(a.points.len() + a.dropped.len(), values.len());
        }

        #[test]
        fn formatted_points_parse_back_within_a_pixel(
            w in 1u32..=1000,
            h in 1u32..=1000,
            fractions in prop::collection::vec((0.0f64..1.0, 0.0f64..1.0), 1..6),
            context in prop::collection::vec((0.0f64..1.0, 0.0f64..1.0), 0..3),
            html_v2 in any::<bool>(),
        ) {
            let to_px = |v: &[(f64, f64)], w: u32, h: u32| -> Vec<PixelPoint> {
                v.iter().map(|(fx, fy)| PixelPoint::new(fx * f64::from(w) - 0.5, fy * f64::from(h) - 0.5)).collect()
            };
            let cur = to_px(&fractions, w, h);
            let ctx = to_px(&context, 320, 240);
            let groups = [
                ImagePoints { image: 1, width_px: 320, height_px: 240, points: &ctx },
                ImagePoints { image: 2, width_px: w, height_px: h, points: &cur },
            ];
            let sep = if html_v2 { GroupSeparator::Semicolon } else { GroupSeparator::Tab };
            let text = format!("Counting the {} shows a total of {}.", format_points("it", None, &groups, sep), cur.len());
            let images = [ImageInfo::context(320, 240), ImageInfo::current(w, h)];
            let a = parse_answer(&text, &images);
            prop_assert_eq!(a.points.len(), cur.len(), "{}", text);
            prop_assert_eq!(a.dropped.len(), ctx.len(), "{}", text);
            for (got, want) in a.points.iter().zip(&cur) {
                prop_assert!((got.point.x_px - want.x_px).abs() <= 1.0, "{:?} vs {:?} in {}", got, want, text);
                prop_assert!((got.point.y_px - want.y_px).abs() <= 1.0, "{:?} vs {:?} in {}", got, want, text);
            }
            check_inside(&a, &images)?;
        }
    }
}
