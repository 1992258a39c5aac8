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
//!   `<points x1=".." y1=".." x2=".." y2=".." alt="...">label</points>` on a 0-100 scale,
//!   self-closing (`<point x=".." y=".."/>`) or not. These carry no image index: they are
//!   read on the prompt's image when it has exactly one; in a prompt of several images they
//!   are read on the current image when exactly one image is current (the prompt asked
//!   about it), marked [`AnswerPoint::image_assumed`], and dropped as
//!   [`DropReason::NoImageIndex`] otherwise.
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
//! (900, 400), while `coords="1 1 900"` is image 1 with an incomplete triple.
//!
//! # Image then x y, without object ids
//!
//! Some answers to prompts of several images write each group as the image index then
//! `X Y` pairs with no object id (`coords="2 313 576"`). A group that is not read as
//! prefix-less triples is read so when its length is 1 + 2k but not 1 + 3j (3, 5, 9, 11,
//! ... numbers: 7 numbers are one prefix and two triples) and every coordinate is
//! zero-padded to 3 or 4 digits; the points get the ids 1, 2, ... in order. Any other group
//! of the wrong length keeps its prefix, and its last, incomplete triple is dropped as
//! [`DropReason::Malformed`].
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
    /// The answer named no image (Molmo 1 in a prompt of several images): the point was
    /// read on the current image.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub image_assumed: bool,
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
    let ctx = TagContext { label, alt, images, image_assumed: false };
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
    let (image, assumed) = match assumed_image(images) {
        Ok((k, assumed)) => (Ok(k), assumed),
        Err(e) => (Err(e), false),
    };
    let ctx = TagContext { image_assumed: assumed, ..ctx };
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
    /// The tag named no image; its points are read on the current one.
    image_assumed: bool,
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
                                image_assumed: self.image_assumed,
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
        // 2k numbers after the prefix, not 3j: pairs without ids (see the module docs).
        if rest.len() % 2 == 0 && rest.len() % 3 != 0 && rest.iter().all(|t| padded(t)) {
            read_pairs(image, stamp_s, rest, ctx, out);
            return;
        }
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

/// Reads `X Y` pairs without object ids (ids 1, 2, ... in order) of one image.
fn read_pairs(
    image: Result<usize, DropReason>,
    stamp_s: Option<f64>,
    pairs: &[&str],
    ctx: &TagContext<'_>,
    out: &mut ParsedAnswer,
) {
    for (i, pair) in pairs.chunks(2).enumerate() {
        let raw = pair.join(" ");
        let place = match pair {
            [x, y] => match digits(x).zip(digits(y)) {
                None => Err(DropReason::Malformed),
                Some((vx, vy)) => image.map(|k| (k, stamp_s, vx, vy)),
            },
            _ => Err(DropReason::Malformed),
        };
        let id = u32::try_from(i + 1).unwrap_or(u32::MAX);
        ctx.place(place, 1000.0, id, &raw, out);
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

/// The image of a point that names none: the only one of the prompt (`false`), else the
/// only current one (`true`: assumed).
fn assumed_image(images: &[ImageInfo]) -> Result<(usize, bool), DropReason> {
    if images.len() == 1 {
        return Ok((1, false));
    }
    let mut current = images.iter().enumerate().filter(|(_, i)| i.current);
    match (current.next(), current.next()) {
        (Some((k, _)), None) => Ok((k + 1, true)),
        _ => Err(DropReason::NoImageIndex),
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
mod tests;
