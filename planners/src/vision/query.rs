//! Reading a target query's words: the colour and kind it names, and what the scene's
//! object descriptions (the designer's words: kind, colour name, size) add to them.

use gam_core::planner_wire::ObjectDescription;
use gam_core::wire::ObjectKind;

/// The colour and kind words of a phrase ("the red block": red, block).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Phrase {
    pub colour: Option<&'static str>,
    pub kind: Option<ObjectKind>,
}

impl Phrase {
    /// Whether it names neither a colour nor a kind.
    pub fn is_empty(&self) -> bool {
        self.colour.is_none() && self.kind.is_none()
    }
}

/// Lower-case words of a text.
pub fn words(text: &str) -> Vec<String> {
    text.split(|c: char| !c.is_alphanumeric()).filter(|w| !w.is_empty()).map(str::to_lowercase).collect()
}

/// The palette name a word is (or a common synonym of).
pub fn colour_word(word: &str) -> Option<&'static str> {
    let w = match word {
        "grey" => "gray",
        "violet" => "purple",
        w => w,
    };
    gam_core::color::PALETTE.iter().map(|(n, _)| *n).find(|n| *n == w)
}

/// The kind a word names (singular or plural, with common synonyms).
pub fn kind_word(word: &str) -> Option<ObjectKind> {
    Some(match word {
        "block" | "blocks" | "cube" | "cubes" => ObjectKind::Block,
        "cylinder" | "cylinders" | "can" | "cans" => ObjectKind::Cylinder,
        "ball" | "balls" | "sphere" | "spheres" => ObjectKind::Ball,
        "bowl" | "bowls" => ObjectKind::Bowl,
        "cup" | "cups" | "mug" | "mugs" => ObjectKind::Cup,
        "bin" | "bins" | "basket" | "tray" => ObjectKind::Bin,
        "plate" | "plates" | "dish" | "disc" | "disk" => ObjectKind::Plate,
        _ => return None,
    })
}

/// The first colour word and the first kind word of `words`.
pub fn phrase(words: &[String]) -> Phrase {
    Phrase { colour: words.iter().find_map(|w| colour_word(w)), kind: words.iter().find_map(|w| kind_word(w)) }
}

/// Splits a covering query ("the cup that now covers the red block") into the covering
/// object's phrase and the covered object's phrase, at the first covering verb; `None`
/// when the text has no such verb.
pub fn covering_phrases(text: &str) -> Option<(Phrase, Phrase)> {
    let w = words(text);
    let at = w.iter().position(|x| {
        matches!(x.as_str(), "covers" | "covering" | "covered" | "cover" | "hides" | "hiding" | "over" | "on")
    })?;
    Some((phrase(&w[..at]), phrase(&w[at + 1..])))
}

/// What to look for: colour, kind and size, with where they came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    pub colour: Option<&'static str>,
    /// Whether the colour must match (named in the text or a candidate's description);
    /// otherwise it only ranks segments.
    pub colour_required: bool,
    pub kind: Option<ObjectKind>,
    pub size_m: Option<[f64; 3]>,
    /// How the target was resolved, for the raw transcript.
    pub source: String,
}

impl Target {
    /// "red block", "gray bin", "object".
    pub fn describe(&self) -> String {
        let mut s = String::new();
        if let Some(c) = self.colour {
            s.push_str(c);
            s.push(' ');
        }
        s.push_str(self.kind.map_or("object", ObjectKind::name));
        s
    }
}

/// A description's target (for candidates of an any-remaining query).
pub fn from_description(d: &ObjectDescription) -> Target {
    Target {
        colour: colour_word(&d.color),
        colour_required: true,
        kind: Some(d.kind),
        size_m: Some(d.size_m),
        source: format!("the description of `{}`", d.id),
    }
}

/// Resolves a phrase against the descriptions: the descriptions whose colour and kind
/// agree with the words; when exactly one does (or all that do agree on kind, colour
/// and size), it supplies what the words leave out, and its size. A block and a
/// cylinder of the named colour also agree when nothing matches exactly (other
/// instances of a role: a "block" drawn as a cylinder is described as one). With no
/// colour and no kind word the referent's description is used, when there is one.
pub fn resolve(p: Phrase, objects: &[ObjectDescription], referent: Option<&str>) -> Target {
    let words_only = |source: &str| Target {
        colour: p.colour,
        colour_required: p.colour.is_some(),
        kind: p.kind,
        size_m: None,
        source: source.to_owned(),
    };
    if p.is_empty() {
        return match referent.and_then(|r| objects.iter().find(|o| o.id == r)) {
            Some(d) => Target {
                source: format!("the text names no colour or kind: the referent `{}`'s description", d.id),
                ..from_description(d)
            },
            None => words_only("the text names no colour or kind"),
        };
    }
    let colour_ok = |d: &ObjectDescription| p.colour.is_none_or(|c| colour_word(&d.color) == Some(c));
    let exact: Vec<&ObjectDescription> =
        objects.iter().filter(|d| colour_ok(d) && p.kind.is_none_or(|k| d.kind == k)).collect();
    let agree = |list: &[&ObjectDescription]| {
        list.windows(2).all(|w| w[0].kind == w[1].kind && w[0].color == w[1].color && w[0].size_m == w[1].size_m)
    };
    let solid = |k: ObjectKind| matches!(k, ObjectKind::Block | ObjectKind::Cylinder);
    let relaxed: Vec<&ObjectDescription> = if exact.is_empty() && p.colour.is_some() {
        objects.iter().filter(|d| colour_ok(d) && p.kind.is_some_and(solid) && solid(d.kind)).collect()
    } else {
        Vec::new()
    };
    let (list, how) = if !exact.is_empty() { (exact, "") } else { (relaxed, " (another instance of the kind)") };
    match list.as_slice() {
        [] => words_only("the words alone (no description matches)"),
        [first, ..] if agree(&list) => {
            let ids: Vec<&str> = list.iter().map(|d| d.id.as_str()).collect();
            Target {
                colour: p.colour.or_else(|| colour_word(&first.color)),
                colour_required: p.colour.is_some(),
                kind: Some(first.kind),
                size_m: Some(first.size_m),
                source: format!("the words and the description of {}{how}", ids.join(", ")),
            }
        }
        _ => {
            let ids: Vec<&str> = list.iter().map(|d| d.id.as_str()).collect();
            words_only(&format!("the words alone (several descriptions match: {})", ids.join(", ")))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn desc(id: &str, kind: ObjectKind, color: &str, size_m: [f64; 3]) -> ObjectDescription {
        ObjectDescription { id: id.into(), kind, color: color.into(), size_m }
    }

    #[test]
    fn phrases_and_covering_queries() {
        let p = phrase(&words("The RED block"));
        assert_eq!(p, Phrase { colour: Some("red"), kind: Some(ObjectKind::Block) });
        assert_eq!(phrase(&words("the bin")), Phrase { colour: None, kind: Some(ObjectKind::Bin) });
        assert_eq!(phrase(&words("a grey mug")), Phrase { colour: Some("gray"), kind: Some(ObjectKind::Cup) });
        let (cup, block) = covering_phrases("the cup that now covers the green block").unwrap();
        assert_eq!(cup.kind, Some(ObjectKind::Cup));
        assert_eq!(block, Phrase { colour: Some("green"), kind: Some(ObjectKind::Block) });
        assert!(covering_phrases("the red block").is_none());
    }

    #[test]
    fn descriptions_fill_in_what_the_words_leave_out() {
        let objects = vec![
            desc("bin", ObjectKind::Bin, "gray", [0.22, 0.18, 0.12]),
            desc("red_block", ObjectKind::Cylinder, "red", [0.04, 0.04, 0.05]),
            desc("cup_a", ObjectKind::Cup, "white", [0.07, 0.07, 0.07]),
            desc("cup_b", ObjectKind::Cup, "white", [0.07, 0.07, 0.07]),
        ];
        let t = resolve(phrase(&words("the bin")), &objects, Some("bin"));
        assert_eq!((t.colour, t.colour_required, t.kind), (Some("gray"), false, Some(ObjectKind::Bin)));
        assert_eq!(t.size_m, Some([0.22, 0.18, 0.12]));
        // Identical cups agree.
        let t = resolve(phrase(&words("the cup")), &objects, None);
        assert_eq!((t.colour, t.kind), (Some("white"), Some(ObjectKind::Cup)));
        // A block drawn as a cylinder.
        let t = resolve(phrase(&words("the red block")), &objects, None);
        assert_eq!(t.kind, Some(ObjectKind::Cylinder), "{t:?}");
        // Nothing described: the words alone.
        let t = resolve(phrase(&words("the purple bowl")), &objects, None);
        assert_eq!((t.colour, t.kind, t.size_m), (Some("purple"), Some(ObjectKind::Bowl), None));
        // No words: the referent.
        let t = resolve(phrase(&words("that one")), &objects, Some("bin"));
        assert_eq!(t.kind, Some(ObjectKind::Bin));
        assert!(t.source.contains("referent"));
    }
}
