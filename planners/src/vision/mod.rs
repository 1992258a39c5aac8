//! The `vision` planner: answers target queries from pixels only.
//!
//! It reads the current frame's RGB and depth with its calibration, the context frames
//! memory hands it (the `start` keyframe for memory queries), the query's words and the
//! scene's object descriptions (kinds, colour names, sizes: what a task designer would
//! tell a VLM). It never reads instance ids (frames may carry them for other planners),
//! and it gets no handle to the world's truth. The `referent` of a query is used only
//! when its text names neither a colour nor a kind, and the raw answer says so.
//!
//! Pipeline: [`segment`] (table plane, foreground, white balance, connected components
//! by depth and colour continuity), [`describe`] (colour, footprint, height, fill, top
//! cover, concavity, flatness per segment), [`query`] (colour and kind words, resolved
//! against the descriptions), [`select`] (fits and the answer of each query form):
//! - `object`: the best fitting segment, or none;
//! - `covering_cup`: where the named block was in the `start` frame, then the cup whose
//!   footprint now holds that spot;
//! - `start_position`: where the named object was in the `start` frame, projected into
//!   the current frame (the table there may be bare now);
//! - `any_remaining`: the best segment fitting any candidate's description that is not
//!   inside a container (bowl or bin);
//! - `free_spot`: the asked spot, or the nearest free table spot around it.
//!
//! Points are the centres of the segments' largest inscribed discs, so a tracker or a
//! grounder seeded there stays on the object. Same frame, same answer: everything is
//! deterministic, and the `start` frame's segmentation is cached per episode.

pub mod colour;
pub mod describe;
pub mod geom;
pub mod query;
pub mod segment;
pub mod select;

use async_trait::async_trait;
use gam_core::planner_wire::{QueryForm, SelectAnswer, Selection, TargetQuery};
use gam_core::wire::{Frame, ObjectKind};
use gam_core::PixelPoint;

use crate::{EpisodeInfo, Planner, PlannerError, SelectRequest};
pub use segment::{Segment, SegmentConfig, Segmentation, WhiteBalancePixels};
pub use select::MatchConfig;

/// The label of the first keyframe in the context.
pub const START_LABEL: &str = "start";

/// Everything the vision planner can be tuned by.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct VisionConfig {
    pub segment: SegmentConfig,
    pub matching: MatchConfig,
}

/// Segments a frame with the default configuration (for benchmarks and tools).
pub fn segment(frame: &Frame) -> Segmentation {
    segment::segment(frame, &SegmentConfig::default())
}

/// The cache key of a context frame: camera, sequence number, stamp.
type FrameKey = (String, u64, u64);

/// The cache key of a frame.
fn key_of(frame: &Frame) -> FrameKey {
    (frame.header.camera.clone(), frame.header.seq, frame.header.stamp_s.to_bits())
}

/// The vision planner (see the module docs).
#[derive(Debug, Default)]
pub struct VisionPlanner {
    config: VisionConfig,
    start: Option<(FrameKey, Segmentation)>,
}

/// One role's outcome.
struct Outcome {
    point: Option<PixelPoint>,
    raw: String,
}

impl Outcome {
    /// No point, with the reason.
    fn none(raw: String) -> Self {
        Self { point: None, raw }
    }
}

impl VisionPlanner {
    /// The planner with the default configuration.
    pub fn new() -> Self {
        Self::default()
    }

    /// The planner with a configuration of its own.
    pub fn with_config(config: VisionConfig) -> Self {
        Self { config, start: None }
    }

    /// Its configuration.
    pub fn config(&self) -> &VisionConfig {
        &self.config
    }

    /// Forgets the cached start-frame segmentation (a new episode).
    pub fn reset(&mut self) {
        self.start = None;
    }

    /// Segments a frame with this planner's configuration.
    pub fn segment(&self, frame: &Frame) -> Segmentation {
        segment::segment(frame, &self.config.segment)
    }

    /// A failure of this planner.
    fn err(message: impl Into<String>) -> PlannerError {
        PlannerError::Failed { planner: "vision".into(), message: message.into() }
    }

    /// Answers a request synchronously (the async `select` calls this).
    pub fn select_now(&mut self, request: &SelectRequest<'_>) -> Result<SelectAnswer, PlannerError> {
        check_frame(request.frame, "the current frame")?;
        let current = self.segment(request.frame);
        let mut selections = Vec::new();
        let mut raw = Vec::new();
        for q in request.queries {
            let out = match q.form {
                QueryForm::Object => self.object(request, &current, q),
                QueryForm::CoveringCup => self.covering_cup(request, &current, q)?,
                QueryForm::StartPosition => self.start_position(request, &current, q)?,
                QueryForm::AnyRemaining => self.any_remaining(request, &current, q),
                QueryForm::FreeSpot => self.free_spot(request, &current, q),
            };
            raw.push(format!("{}: \"{}\" -> {}", q.role, q.text, out.raw));
            selections.push(match out.point {
                Some(p) => Selection { role: q.role.clone(), points: vec![p], none: false },
                None => Selection { role: q.role.clone(), points: Vec::new(), none: true },
            });
        }
        let raw = raw.join("; ");
        tracing::debug!(step = request.step, "vision: {raw}");
        Ok(SelectAnswer { selections, raw })
    }

    /// An `object` query: the best fitting segment of the current frame.
    fn object(&self, request: &SelectRequest<'_>, seg: &Segmentation, q: &TargetQuery) -> Outcome {
        let p = query::phrase(&query::words(&q.text));
        let target = query::resolve(p, request.objects, q.referent.as_deref());
        match select::best(seg, &target, &self.config.matching, |_| true) {
            Ok(f) => Outcome {
                point: Some(seg.segments[f.segment].point),
                raw: format!(
                    "{} ({}): {} at {}",
                    target.describe(),
                    target.source,
                    select::describe_fit(seg, &f),
                    fmt_px(seg.segments[f.segment].point)
                ),
            },
            Err(why) => Outcome::none(format!("none: no {} ({}); {why}", target.describe(), target.source)),
        }
    }

    /// The start frame's segmentation (cached), with a note on which frame it is.
    fn start_frame<'s>(&'s mut self, request: &SelectRequest<'_>) -> Result<Option<&'s Segmentation>, PlannerError> {
        let frame = request
            .context
            .iter()
            .find(|c| c.label == START_LABEL)
            .or_else(|| request.context.iter().min_by(|a, b| a.stamp_s.total_cmp(&b.stamp_s)));
        let Some(frame) = frame else { return Ok(None) };
        check_frame(frame.frame, "the start frame")?;
        let key = key_of(frame.frame);
        if self.start.as_ref().is_none_or(|(k, _)| *k != key) {
            let s = segment::segment(frame.frame, &self.config.segment);
            self.start = Some((key, s));
        }
        Ok(self.start.as_ref().map(|(_, s)| s))
    }

    /// A `covering_cup` query: the block in the start frame, then the cup over its spot now.
    fn covering_cup(
        &mut self,
        request: &SelectRequest<'_>,
        current: &Segmentation,
        q: &TargetQuery,
    ) -> Result<Outcome, PlannerError> {
        let (cup_p, block_p) = query::covering_phrases(&q.text).unwrap_or_else(|| {
            (query::Phrase { colour: None, kind: Some(ObjectKind::Cup) }, query::phrase(&query::words(&q.text)))
        });
        let cup_p = query::Phrase { kind: cup_p.kind.or(Some(ObjectKind::Cup)), ..cup_p };
        let block_t = query::resolve(block_p, request.objects, q.referent.as_deref());
        let cup_t = query::resolve(cup_p, request.objects, None);
        let cfg = self.config.matching.clone();
        let Some(start) = self.start_frame(request)? else {
            return Ok(Outcome::none("none: no start frame in the context to remember the block by".into()));
        };
        let block = match select::best(start, &block_t, &cfg, |_| true) {
            Ok(f) => f,
            Err(why) => {
                return Ok(Outcome::none(format!(
                    "none: no {} in the start frame ({}); {why}",
                    block_t.describe(),
                    block_t.source
                )))
            }
        };
        let at = start.segments[block.segment].shape.footprint.centre_m;
        let block_text = select::describe_fit(start, &block);
        // Cups now, nearest first by the distance of their footprint centre to the spot.
        let mut cups: Vec<(f64, select::Fit)> = current
            .segments
            .iter()
            .filter_map(|s| select::fit(s, &cup_t, &cfg).ok().map(|f| (s, f)))
            .filter_map(|(s, f)| {
                let fp = &s.shape.footprint;
                let d = (fp.centre_m[0] - at[0]).hypot(fp.centre_m[1] - at[1]);
                let holds = geom::distance_to_convex(&s.shape.hull_m, at) <= cfg.cover_tolerance_m
                    && d <= 0.5 * fp.width_m + cfg.cover_tolerance_m;
                holds.then_some((d, f))
            })
            .collect();
        cups.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.segment.cmp(&b.1.segment)));
        Ok(match cups.first() {
            Some((d, f)) => {
                let p = current.segments[f.segment].point;
                Outcome {
                    point: Some(p),
                    raw: format!(
                        "the {} was at ({:.3}, {:.3}) m in the start frame [{block_text}]; the {} there now: {} ({:.3} m off) at {}",
                        block_t.describe(),
                        at[0],
                        at[1],
                        cup_t.describe(),
                        select::describe_fit(current, f),
                        d,
                        fmt_px(p)
                    ),
                }
            }
            None => Outcome::none(format!(
                "none: the {} was at ({:.3}, {:.3}) m in the start frame [{block_text}], no {} covers that spot now",
                block_t.describe(),
                at[0],
                at[1],
                cup_t.describe()
            )),
        })
    }

    /// A `start_position` query: the object in the start frame, its spot in the current frame.
    fn start_position(
        &mut self,
        request: &SelectRequest<'_>,
        current: &Segmentation,
        q: &TargetQuery,
    ) -> Result<Outcome, PlannerError> {
        let p = query::phrase(&query::words(&q.text));
        let target = query::resolve(p, request.objects, q.referent.as_deref());
        let cfg = self.config.matching.clone();
        let Some(start) = self.start_frame(request)? else {
            return Ok(Outcome::none("none: no start frame in the context".into()));
        };
        let fit = match select::best(start, &target, &cfg, |_| true) {
            Ok(f) => f,
            Err(why) => {
                return Ok(Outcome::none(format!(
                    "none: no {} in the start frame ({}); {why}",
                    target.describe(),
                    target.source
                )))
            }
        };
        let at = start.segments[fit.segment].shape.footprint.centre_m;
        let text = select::describe_fit(start, &fit);
        Ok(match select::project_table_point(request.frame, at, current.table_z_m) {
            Some(px) => Outcome {
                point: Some(px),
                raw: format!(
                    "the {} was at ({:.3}, {:.3}) m in the start frame [{text}]: that table spot is at {}",
                    target.describe(),
                    at[0],
                    at[1],
                    fmt_px(px)
                ),
            },
            None => Outcome::none(format!(
                "none: the {} was at ({:.3}, {:.3}) m, which is outside the current view",
                target.describe(),
                at[0],
                at[1]
            )),
        })
    }

    /// An `any_remaining` query: the best segment fitting a candidate, outside every container.
    fn any_remaining(&self, request: &SelectRequest<'_>, seg: &Segmentation, q: &TargetQuery) -> Outcome {
        let cfg = &self.config.matching;
        let targets: Vec<query::Target> = if q.candidates.is_empty() {
            vec![query::resolve(query::phrase(&query::words(&q.text)), request.objects, None)]
        } else {
            q.candidates
                .iter()
                .filter_map(|id| request.objects.iter().find(|o| &o.id == id))
                .map(query::from_description)
                .collect()
        };
        if targets.is_empty() {
            return Outcome::none("none: the candidates have no descriptions".into());
        }
        let mut best: Option<(select::Fit, usize)> = None;
        let mut contained = Vec::new();
        for s in &seg.segments {
            if select::is_container(s) {
                continue;
            }
            let fits = targets.iter().enumerate().filter_map(|(k, t)| select::fit(s, t, cfg).ok().map(|f| (f, k)));
            let Some((f, k)) = fits.max_by(|a, b| a.0.score.total_cmp(&b.0.score).then(b.1.cmp(&a.1))) else {
                continue;
            };
            if let Some(c) = select::container_of(seg, s) {
                contained.push(format!("{} in segment {}", targets[k].describe(), c.index));
                continue;
            }
            if best.as_ref().is_none_or(|(b, bk)| f.score > b.score || (f.score == b.score && k < *bk)) {
                best = Some((f, k));
            }
        }
        match best {
            Some((f, k)) => {
                let p = seg.segments[f.segment].point;
                Outcome {
                    point: Some(p),
                    raw: format!(
                        "{} ({}): {} at {}",
                        targets[k].describe(),
                        targets[k].source,
                        select::describe_fit(seg, &f),
                        fmt_px(p)
                    ),
                }
            }
            None if contained.is_empty() => {
                let names: Vec<String> = targets.iter().map(query::Target::describe).collect();
                Outcome::none(format!("none: nothing on the table fits {}", names.join(", ")))
            }
            None => Outcome::none(format!("none: all that fits is inside a container ({})", contained.join(", "))),
        }
    }

    /// A `free_spot` query: the asked spot or the nearest free one.
    fn free_spot(&self, request: &SelectRequest<'_>, seg: &Segmentation, q: &TargetQuery) -> Outcome {
        let Some(xy) = q.position_m else {
            return Outcome::none("none: the query gives no position".into());
        };
        let sc = &self.config.segment;
        let ws = (sc.workspace_x_m, sc.workspace_y_m);
        match select::free_spot(request.frame, seg, xy, &self.config.matching, ws) {
            Some((p, px)) => {
                let moved = (p[0] - xy[0]).hypot(p[1] - xy[1]);
                let how = if moved < 1e-9 {
                    "free".to_owned()
                } else {
                    format!("taken; the nearest free spot is ({:.3}, {:.3}) m, {moved:.2} m away", p[0], p[1])
                };
                Outcome { point: Some(px), raw: format!("({:.3}, {:.3}) m is {how}, at {}", xy[0], xy[1], fmt_px(px)) }
            }
            None => Outcome::none(format!(
                "none: no free table spot within {:.2} m of ({:.3}, {:.3}) m",
                self.config.matching.free_search_m, xy[0], xy[1]
            )),
        }
    }
}

/// A pixel as "(x, y)".
fn fmt_px(p: PixelPoint) -> String {
    format!("({:.0}, {:.0})", p.x_px, p.y_px)
}

/// Checks that a frame's images agree with its intrinsics.
fn check_frame(frame: &Frame, what: &str) -> Result<(), PlannerError> {
    let (w, h) = (frame.header.intrinsics.width_px, frame.header.intrinsics.height_px);
    let n = w as usize * h as usize;
    let ok = frame.rgb.width_px == w
        && frame.rgb.height_px == h
        && frame.depth.width_px == w
        && frame.depth.height_px == h
        && frame.rgb.data.len() == 3 * n
        && frame.depth.data.len() == n;
    if ok {
        Ok(())
    } else {
        Err(VisionPlanner::err(format!(
            "{what}: images ({}x{} rgb, {}x{} depth) do not match the intrinsics ({w}x{h})",
            frame.rgb.width_px, frame.rgb.height_px, frame.depth.width_px, frame.depth.height_px
        )))
    }
}

#[async_trait]
impl Planner for VisionPlanner {
    /// "vision".
    fn name(&self) -> String {
        "vision".into()
    }

    /// Never: it reads no instance ids.
    fn needs_instance_ids(&self) -> bool {
        false
    }

    async fn begin_episode(&mut self, _episode: &EpisodeInfo) -> Result<(), PlannerError> {
        self.reset();
        Ok(())
    }

    async fn select(&mut self, request: &SelectRequest<'_>) -> Result<SelectAnswer, PlannerError> {
        self.select_now(request)
    }
}

#[cfg(test)]
mod tests;
