//! Saving and loading an episode memory: `episode.json` plus PNG keyframes (layout in the
//! crate docs).

use std::io::Cursor;
use std::path::{Path, PathBuf};

use image::codecs::png::{CompressionType, FilterType, PngDecoder, PngEncoder};
use image::{DynamicImage, ExtendedColorType, ImageEncoder};
use serde::{Deserialize, Serialize};

use gam_core::wire::{Frame, FrameHeader, RobotState};
use gam_core::{DepthImage, InstanceImage, Rgb8Image};

use crate::{Entry, EpisodeMemory, Keyframe, MemoryConfig, MemoryError, RecordedEntry};

/// The version of the on-disk format, `version` in `episode.json`.
pub const FORMAT_VERSION: u32 = 1;

/// The episode file inside a saved memory's directory.
pub const EPISODE_FILE: &str = "episode.json";

/// The folder of keyframe PNGs inside a saved memory's directory.
pub const KEYFRAMES_DIR: &str = "keyframes";

/// Longest label part of an RGB file name, characters.
const MAX_LABEL_CHARS: usize = 48;

/// A PNG of a keyframe: its file name inside `keyframes/` and its size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PngFile {
    file: String,
    width_px: u32,
    height_px: u32,
}

/// A keyframe in `episode.json`: everything but the pixels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct KeyframeMeta {
    index: usize,
    label: String,
    step: Option<String>,
    stamp_s: f64,
    state: RobotState,
    /// The frame header: camera, seq, stamp, intrinsics, `T_base_camera`.
    header: FrameHeader,
    rgb: PngFile,
    depth: PngFile,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    instance: Option<PngFile>,
}

#[derive(Debug, Serialize)]
struct EpisodeFileOut<'a> {
    version: u32,
    episode_id: &'a str,
    config: &'a MemoryConfig,
    next_keyframe_index: usize,
    stamp_s: f64,
    keyframes: &'a [KeyframeMeta],
    entries: &'a [RecordedEntry],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EpisodeFileIn {
    version: u64,
    episode_id: String,
    config: MemoryConfig,
    next_keyframe_index: usize,
    stamp_s: f64,
    keyframes: Vec<KeyframeMeta>,
    entries: Vec<RecordedEntry>,
}

/// Just the version, to tell an old or new file from a broken one.
#[derive(Deserialize)]
struct VersionOnly {
    version: Option<u64>,
}

/// The label part of a keyframe's RGB file name: runs of characters other than ASCII
/// letters, digits and `-` become one `-`, leading and trailing `-` go, at most 48
/// characters; `depth`, `instance` and the empty string get a `kf-` prefix.
pub fn sanitize_label(label: &str) -> String {
    let mut out = String::new();
    for c in label.chars() {
        if c.is_ascii_alphanumeric() || c == '-' {
            out.push(c);
        } else if !out.ends_with('-') {
            out.push('-');
        }
    }
    let mut out: String = out.trim_matches('-').chars().take(MAX_LABEL_CHARS).collect();
    while out.ends_with('-') {
        out.pop();
    }
    if out.is_empty() || out == "depth" || out == "instance" {
        out = format!("kf-{out}");
        if out.ends_with('-') {
            out.push_str("keyframe");
        }
    }
    out
}

/// Depth in metres to the stored millimetres: rounded, clamped to 1..=65535; NaN,
/// infinite and non-positive depths become 0 (invalid).
pub fn depth_to_mm(depth_m: f32) -> u16 {
    if depth_m.is_finite() && depth_m > 0.0 {
        (f64::from(depth_m) * 1000.0).round().clamp(1.0, f64::from(u16::MAX)) as u16
    } else {
        0
    }
}

/// Stored millimetres back to metres; 0 becomes NaN.
pub fn depth_from_mm(mm: u16) -> f32 {
    if mm == 0 {
        f32::NAN
    } else {
        (f64::from(mm) / 1000.0) as f32
    }
}

fn show(path: &Path) -> String {
    path.display().to_string()
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> MemoryError + '_ {
    move |source| MemoryError::Io { path: show(path), source }
}

fn png_error(path: &Path) -> impl FnOnce(image::ImageError) -> MemoryError + '_ {
    move |e| MemoryError::Png { path: show(path), message: e.to_string() }
}

fn invalid(path: &Path, message: impl Into<String>) -> MemoryError {
    MemoryError::Invalid { path: show(path), message: message.into() }
}

/// Runs `f` over `items` on up to `available_parallelism` threads, results in order.
fn parallel_map<T: Sync, R: Send>(
    items: &[T],
    f: impl Fn(&T) -> Result<R, MemoryError> + Sync,
) -> Result<Vec<R>, MemoryError> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(items.len());
    if threads <= 1 {
        return items.iter().map(&f).collect();
    }
    let f = &f;
    let chunk = items.len().div_ceil(threads);
    std::thread::scope(|scope| {
        let handles: Vec<_> = items
            .chunks(chunk)
            .map(|part| scope.spawn(move || part.iter().map(f).collect::<Result<Vec<R>, MemoryError>>()))
            .collect();
        let mut out = Vec::with_capacity(items.len());
        for handle in handles {
            match handle.join() {
                Ok(part) => out.extend(part?),
                Err(panic) => std::panic::resume_unwind(panic),
            }
        }
        Ok(out)
    })
}

fn u16_ne_bytes(values: &[u16]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_ne_bytes()).collect()
}

/// Encodes raw pixels (native-endian for 16 bits) as PNG and writes the file.
fn write_png(path: &Path, pixels: &[u8], width: u32, height: u32, color: ExtendedColorType) -> Result<(), MemoryError> {
    let expected = u64::from(width) * u64::from(height) * color.bits_per_pixel() as u64 / 8;
    if pixels.len() as u64 != expected {
        return Err(invalid(
            path,
            format!("{width}x{height} {color:?} needs {expected} bytes, the image has {}", pixels.len()),
        ));
    }
    let mut png = Vec::new();
    PngEncoder::new_with_quality(&mut png, CompressionType::default(), FilterType::default())
        .write_image(pixels, width, height, color)
        .map_err(png_error(path))?;
    std::fs::write(path, png).map_err(io_error(path))
}

fn read_png(path: &Path) -> Result<DynamicImage, MemoryError> {
    let bytes = std::fs::read(path).map_err(io_error(path))?;
    let decoder = PngDecoder::new(Cursor::new(bytes)).map_err(png_error(path))?;
    DynamicImage::from_decoder(decoder).map_err(png_error(path))
}

fn check_size(path: &Path, file: &PngFile, width: u32, height: u32) -> Result<(), MemoryError> {
    if (width, height) != (file.width_px, file.height_px) {
        return Err(invalid(
            path,
            format!("image is {width}x{height}, {EPISODE_FILE} says {}x{}", file.width_px, file.height_px),
        ));
    }
    Ok(())
}

fn read_rgb(path: &Path, file: &PngFile) -> Result<Rgb8Image, MemoryError> {
    match read_png(path)? {
        DynamicImage::ImageRgb8(buf) => {
            check_size(path, file, buf.width(), buf.height())?;
            Rgb8Image::from_raw(buf.width(), buf.height(), buf.into_raw()).map_err(|e| invalid(path, e.to_string()))
        }
        other => Err(invalid(path, format!("expected an 8-bit RGB PNG, got {:?}", other.color()))),
    }
}

fn read_u16(path: &Path, file: &PngFile) -> Result<(u32, u32, Vec<u16>), MemoryError> {
    match read_png(path)? {
        DynamicImage::ImageLuma16(buf) => {
            check_size(path, file, buf.width(), buf.height())?;
            Ok((buf.width(), buf.height(), buf.into_raw()))
        }
        other => Err(invalid(path, format!("expected a 16-bit greyscale PNG, got {:?}", other.color()))),
    }
}

/// A file name from `episode.json` must stay inside `keyframes/`.
fn check_file_name<'a>(json_path: &Path, name: &'a str) -> Result<&'a str, MemoryError> {
    if name.is_empty() || name.starts_with('.') || name.contains(['/', '\\']) {
        return Err(invalid(json_path, format!("keyframe file name `{name}` is not a plain file name")));
    }
    Ok(name)
}

fn json_error(path: &Path, err: serde_path_to_error::Error<serde_json::Error>) -> MemoryError {
    let field = err.path().to_string();
    let inner = err.into_inner();
    let (line, column) = (inner.line(), inner.column());
    let mut message = inner.to_string();
    if let Some(stripped) = message.strip_suffix(&format!(" at line {line} column {column}")) {
        message = stripped.to_string();
    }
    MemoryError::Json { path: show(path), line, column, field, message }
}

fn meta_of(k: &Keyframe) -> KeyframeMeta {
    let png = |file: String, w: u32, h: u32| PngFile { file, width_px: w, height_px: h };
    let (rgb, depth) = (&k.frame.rgb, &k.frame.depth);
    KeyframeMeta {
        index: k.index,
        label: k.label.clone(),
        step: k.step.clone(),
        stamp_s: k.stamp_s,
        state: k.state.clone(),
        header: k.frame.header.clone(),
        rgb: png(format!("{:03}_{}.png", k.index, sanitize_label(&k.label)), rgb.width_px, rgb.height_px),
        depth: png(format!("{:03}_depth.png", k.index), depth.width_px, depth.height_px),
        instance: k
            .frame
            .instance
            .as_ref()
            .map(|i| png(format!("{:03}_instance.png", k.index), i.width_px, i.height_px)),
    }
}

fn write_keyframe(keyframes_dir: &Path, k: &Keyframe, meta: &KeyframeMeta) -> Result<(), MemoryError> {
    let f = &k.frame;
    write_png(
        &keyframes_dir.join(&meta.rgb.file),
        &f.rgb.data,
        f.rgb.width_px,
        f.rgb.height_px,
        ExtendedColorType::Rgb8,
    )?;
    let mut mm = Vec::with_capacity(f.depth.data.len() * 2);
    for d in &f.depth.data {
        mm.extend_from_slice(&depth_to_mm(*d).to_ne_bytes());
    }
    write_png(&keyframes_dir.join(&meta.depth.file), &mm, f.depth.width_px, f.depth.height_px, ExtendedColorType::L16)?;
    if let (Some(inst), Some(file)) = (&f.instance, &meta.instance) {
        write_png(
            &keyframes_dir.join(&file.file),
            &u16_ne_bytes(&inst.data),
            inst.width_px,
            inst.height_px,
            ExtendedColorType::L16,
        )?;
    }
    Ok(())
}

fn read_keyframe(json_path: &Path, keyframes_dir: &Path, meta: &KeyframeMeta) -> Result<Keyframe, MemoryError> {
    let rgb_path = keyframes_dir.join(check_file_name(json_path, &meta.rgb.file)?);
    let rgb = read_rgb(&rgb_path, &meta.rgb)?;
    let depth_path = keyframes_dir.join(check_file_name(json_path, &meta.depth.file)?);
    let (w, h, mm) = read_u16(&depth_path, &meta.depth)?;
    let depth = DepthImage::from_raw(w, h, mm.into_iter().map(depth_from_mm).collect())
        .map_err(|e| invalid(&depth_path, e.to_string()))?;
    let instance = match &meta.instance {
        None => None,
        Some(file) => {
            let path = keyframes_dir.join(check_file_name(json_path, &file.file)?);
            let (w, h, ids) = read_u16(&path, file)?;
            Some(InstanceImage::from_raw(w, h, ids).map_err(|e| invalid(&path, e.to_string()))?)
        }
    };
    Ok(Keyframe {
        index: meta.index,
        label: meta.label.clone(),
        step: meta.step.clone(),
        frame: Frame { header: meta.header.clone(), rgb, depth, instance },
        state: meta.state.clone(),
        stamp_s: meta.stamp_s,
    })
}

/// Parses `episode.json`, naming line, column and field on errors.
fn parse_episode(path: &Path, bytes: &[u8]) -> Result<EpisodeFileIn, MemoryError> {
    let unsupported = |got: u64| MemoryError::UnsupportedVersion { path: show(path), got, expected: FORMAT_VERSION };
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let file: EpisodeFileIn = match serde_path_to_error::deserialize(&mut de) {
        Ok(file) => file,
        Err(err) => {
            // A file of another version fails on its schema: say so rather than where.
            if let Ok(VersionOnly { version: Some(got) }) = serde_json::from_slice(bytes) {
                if got != u64::from(FORMAT_VERSION) {
                    return Err(unsupported(got));
                }
            }
            return Err(json_error(path, err));
        }
    };
    de.end().map_err(|e| MemoryError::Json {
        path: show(path),
        line: e.line(),
        column: e.column(),
        field: ".".into(),
        message: "trailing characters after the episode".into(),
    })?;
    if file.version != u64::from(FORMAT_VERSION) {
        return Err(unsupported(file.version));
    }
    Ok(file)
}

/// Checks what the types cannot: orders and ranges.
fn validate(path: &Path, file: &EpisodeFileIn) -> Result<(), MemoryError> {
    if !file.keyframes.windows(2).all(|w| w[0].index < w[1].index) {
        return Err(invalid(path, "keyframes are not ordered by increasing index"));
    }
    if let Some(last) = file.keyframes.last() {
        if last.index >= file.next_keyframe_index {
            return Err(invalid(
                path,
                format!("keyframe index {} is not below next_keyframe_index {}", last.index, file.next_keyframe_index),
            ));
        }
    }
    if let Some(pos) = file.entries.windows(2).position(|w| w[0].seq >= w[1].seq) {
        return Err(invalid(path, format!("entries[{}]: seq does not increase", pos + 1)));
    }
    Ok(())
}

impl EpisodeMemory {
    /// Writes the memory under `dir` (created if needed): `episode.json` and
    /// `keyframes/*.png`, see the crate docs. PNGs are written first, in parallel,
    /// and `episode.json` last, through a temporary file renamed into place.
    pub fn save(&self, dir: &Path) -> Result<(), MemoryError> {
        let started = std::time::Instant::now();
        let keyframes_dir = dir.join(KEYFRAMES_DIR);
        std::fs::create_dir_all(&keyframes_dir).map_err(io_error(&keyframes_dir))?;
        let metas: Vec<KeyframeMeta> = self.keyframes.iter().map(meta_of).collect();
        let pairs: Vec<(&Keyframe, &KeyframeMeta)> = self.keyframes.iter().zip(&metas).collect();
        parallel_map(&pairs, |(k, meta)| write_keyframe(&keyframes_dir, k, meta))?;

        let json_path = dir.join(EPISODE_FILE);
        let file = EpisodeFileOut {
            version: FORMAT_VERSION,
            episode_id: &self.episode_id,
            config: &self.config,
            next_keyframe_index: self.next_keyframe_index,
            stamp_s: self.stamp_s,
            keyframes: &metas,
            entries: &self.entries,
        };
        let mut json = serde_json::to_vec_pretty(&file).map_err(|e| invalid(&json_path, e.to_string()))?;
        json.push(b'\n');
        let tmp_path = dir.join(format!("{EPISODE_FILE}.tmp"));
        std::fs::write(&tmp_path, json).map_err(io_error(&tmp_path))?;
        std::fs::rename(&tmp_path, &json_path).map_err(io_error(&json_path))?;
        tracing::debug!(
            episode = %self.episode_id,
            dir = %dir.display(),
            keyframes = self.keyframes.len(),
            entries = self.entries.len(),
            elapsed_ms = started.elapsed().as_secs_f64() * 1e3,
            "episode memory saved"
        );
        Ok(())
    }

    /// Reads a memory written by [`EpisodeMemory::save`]: frames are rebuilt from the
    /// PNGs (RGB exactly, depth to the millimetre with NaN where 0 was stored). Errors
    /// name the file; JSON errors also the line, column and field path.
    pub fn load(dir: &Path) -> Result<Self, MemoryError> {
        let json_path = dir.join(EPISODE_FILE);
        let bytes = std::fs::read(&json_path).map_err(io_error(&json_path))?;
        let file = parse_episode(&json_path, &bytes)?;
        validate(&json_path, &file)?;
        let keyframes_dir: PathBuf = dir.join(KEYFRAMES_DIR);
        let keyframes = parallel_map(&file.keyframes, |meta| read_keyframe(&json_path, &keyframes_dir, meta))?;
        let next_seq = file.entries.last().map_or(0, |e| e.seq + 1);
        Ok(Self {
            episode_id: file.episode_id,
            config: file.config,
            keyframes,
            next_keyframe_index: file.next_keyframe_index,
            entries: file.entries,
            next_seq,
            stamp_s: file.stamp_s,
        })
    }
}

/// A keyframe as `episode.json` lists it, without its pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeInfo {
    /// Index in the episode, from 0, never reused.
    pub index: usize,
    /// What the keyframe marks (`start`, `step:<id>:end`).
    pub label: String,
    /// The task-graph step it belongs to, if any.
    pub step: Option<String>,
    /// The robot time of the keyframe, seconds.
    pub stamp_s: f64,
    /// The RGB PNG, relative to `keyframes/`.
    pub rgb_file: String,
}

/// An episode record as written by [`EpisodeMemory::save`], typed, without decoding
/// any image: what reports, the replay planner and `gam report` read.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    /// The episode's id.
    pub episode_id: String,
    /// The keyframes that were kept, by increasing index.
    pub keyframes: Vec<KeyframeInfo>,
    /// Every entry, in log order.
    pub entries: Vec<RecordedEntry>,
}

impl EpisodeRecord {
    /// Reads `dir/episode.json` (checked as [`EpisodeMemory::load`] checks it); errors
    /// name the file, and for JSON the line, column and field path.
    pub fn read(dir: &Path) -> Result<Self, MemoryError> {
        let json_path = dir.join(EPISODE_FILE);
        let bytes = std::fs::read(&json_path).map_err(io_error(&json_path))?;
        let file = parse_episode(&json_path, &bytes)?;
        validate(&json_path, &file)?;
        let keyframes = file
            .keyframes
            .into_iter()
            .map(|k| KeyframeInfo {
                index: k.index,
                label: k.label,
                step: k.step,
                stamp_s: k.stamp_s,
                rgb_file: k.rgb.file,
            })
            .collect();
        Ok(Self { episode_id: file.episode_id, keyframes, entries: file.entries })
    }

    /// The entries, in order, without their log position and stamp.
    pub fn entries(&self) -> impl DoubleEndedIterator<Item = &Entry> {
        self.entries.iter().map(|e| &e.entry)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};

    use gam_core::skill_wire::{FailureCause, LabelledPoint, SkillResult};
    use gam_core::wire::SimEvent;

    use super::*;
    use crate::test_support::{frame, state};
    use crate::{labels, Entry};

    /// An answer with one object point at (`x_px`, 0).
    fn answer_at(raw: &str, x_px: f64) -> gam_core::planner_wire::SelectAnswer {
        gam_core::planner_wire::SelectAnswer {
            selections: vec![gam_core::planner_wire::Selection {
                role: "object".into(),
                points: vec![gam_core::PixelPoint::new(x_px, 0.0)],
                none: false,
            }],
            raw: raw.into(),
        }
    }

    /// A fresh directory under the system temp dir, removed on drop.
    struct TempDir(PathBuf);

    impl TempDir {
        fn new(name: &str) -> Self {
            static COUNTER: AtomicUsize = AtomicUsize::new(0);
            let n = COUNTER.fetch_add(1, Ordering::Relaxed);
            let path = std::env::temp_dir().join(format!("gam-memory-{}-{name}-{n}", std::process::id()));
            let _ = std::fs::remove_dir_all(&path);
            std::fs::create_dir_all(&path).unwrap();
            Self(path)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn sample_memory() -> EpisodeMemory {
        let mut m = EpisodeMemory::new("stack-3/id/seed-7", MemoryConfig { keyframe_budget: 4, keep_feedback: true });
        let mut start = frame(0, 16, 12);
        let mut inst = InstanceImage::filled(16, 12, 1);
        inst.data[5] = 12;
        inst.data[6] = 65535;
        start.instance = Some(inst);
        m.add_keyframe(labels::START, None, start, state(0, 0.0));
        m.record(Entry::Event {
            event: SimEvent::CoverBlocks { covers: vec![], shuffle_blocks: true, seed: 3 },
            at: "start".into(),
        });
        for s in 1..=4u64 {
            let step = format!("pick/{s}");
            // Stamps with long decimal expansions, to check float round trips.
            let stamp = 0.1 * s as f64 + 0.2 / 3.0;
            m.observe_state(&state(s * 10, stamp - 0.05));
            m.record(Entry::PlannerRequest {
                step: step.clone(),
                request: crate::PlannerRequestRecord {
                    context: vec![crate::ContextRef { keyframe: 0, label: "start".into() }],
                    frame_seq: s,
                    queries: Vec::new(),
                },
            });
            m.record(Entry::PlannerAnswer {
                step: step.clone(),
                answer: answer_at("<points coords=\"1 1 900 400\">red</points>", 1.0 / 3.0),
                latency_ms: 12.345_678_901_234,
            });
            m.record(Entry::PlannerExchange {
                step: step.clone(),
                exchange: serde_json::json!({"answer": "There are none.", "attempts": [{"status": 500}, {"status": 200}]}),
                latency_ms: if s == 1 { None } else { Some(401.0 / 3.0) },
            });
            m.record(Entry::TrackerReinit {
                step: step.clone(),
                tracker: "lk".into(),
                points: vec![LabelledPoint::new("object", 10.25, 3.0 / 7.0)],
                frame_seq: 100 + s,
            });
            m.record(Entry::SkillResult {
                step: step.clone(),
                result: SkillResult::failed("g", FailureCause::GraspMissed, "missed", 3, 1.5),
            });
            m.record(Entry::StepOutcome { step: step.clone(), completed: s % 2 == 0, cause: None, attempts: 1 });
            m.add_keyframe(&labels::step_end(&step), Some(&step), frame(s, 16, 12), state(s * 10 + 1, stamp));
        }
        m
    }

    fn assert_same_keyframes(a: &EpisodeMemory, b: &EpisodeMemory) {
        assert_eq!(a.keyframes().len(), b.keyframes().len());
        for (x, y) in a.keyframes().iter().zip(b.keyframes()) {
            assert_eq!((x.index, &x.label, &x.step, x.stamp_s), (y.index, &y.label, &y.step, y.stamp_s));
            assert_eq!(x.state, y.state);
            assert_eq!(x.frame.header, y.frame.header);
            assert_eq!(x.frame.rgb, y.frame.rgb, "keyframe {}", x.index);
            assert_eq!(x.frame.instance, y.frame.instance);
            let (dx, dy) = (&x.frame.depth, &y.frame.depth);
            assert_eq!((dx.width_px, dx.height_px), (dy.width_px, dy.height_px));
            for (i, (u, v)) in dx.data.iter().zip(&dy.data).enumerate() {
                if u.is_nan() {
                    assert!(v.is_nan(), "keyframe {} pixel {i}: NaN became {v}", x.index);
                } else {
                    assert!((u - v).abs() <= 0.5e-3 + 1e-6, "keyframe {} pixel {i}: {u} vs {v}", x.index);
                }
            }
        }
    }

    #[test]
    fn save_load_round_trip() {
        let m = sample_memory();
        assert_eq!(m.keyframes().iter().map(|k| k.index).collect::<Vec<_>>(), [0, 2, 3, 4]);
        let tmp = TempDir::new("round-trip");
        let dir = tmp.0.join("episodes").join("ep-7");
        m.save(&dir).unwrap();

        let mut names: Vec<String> = std::fs::read_dir(dir.join(KEYFRAMES_DIR))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(
            names,
            [
                "000_depth.png",
                "000_instance.png",
                "000_start.png",
                "002_depth.png",
                "002_step-pick-2-end.png",
                "003_depth.png",
                "003_step-pick-3-end.png",
                "004_depth.png",
                "004_step-pick-4-end.png",
            ]
        );
        assert!(!dir.join("episode.json.tmp").exists());

        let back = EpisodeMemory::load(&dir).unwrap();
        assert_eq!(back.episode_id(), m.episode_id());
        assert_eq!(back.config(), m.config());
        assert_eq!(back.stamp_s(), m.stamp_s());
        assert_eq!(back.next_keyframe_index(), m.next_keyframe_index());
        assert_eq!(back.entries(), m.entries());
        assert_same_keyframes(&m, &back);
        assert!(back.keyframe_at_step("pick/1").is_none());
        assert_eq!(back.first_keyframe().unwrap().label, "start");

        // The loaded memory goes on where the saved one stopped.
        let mut back = back;
        back.note("resumed");
        assert_eq!(back.entries().last().unwrap().seq, m.entries().last().unwrap().seq + 1);
        assert_eq!(back.add_keyframe("end", None, frame(9, 16, 12), state(99, 9.0)), 5);

        // Saving again into the same directory and reloading is stable.
        let again_dir = tmp.0.join("again");
        back.save(&again_dir).unwrap();
        let again = EpisodeMemory::load(&again_dir).unwrap();
        assert_eq!(again.entries(), back.entries());
        assert_same_keyframes(&back, &again);
    }

    #[test]
    fn episode_json_holds_metadata_not_pixels() {
        let m = sample_memory();
        let tmp = TempDir::new("json");
        m.save(&tmp.0).unwrap();
        let text = std::fs::read_to_string(tmp.0.join(EPISODE_FILE)).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["version"], FORMAT_VERSION);
        assert_eq!(v["episode_id"], "stack-3/id/seed-7");
        assert_eq!(v["config"]["keyframe_budget"], 4);
        let k0 = &v["keyframes"][0];
        assert_eq!(k0["rgb"]["file"], "000_start.png");
        assert_eq!(k0["depth"]["file"], "000_depth.png");
        assert_eq!(k0["header"]["intrinsics"]["width_px"], 16);
        assert!(k0["header"]["T_base_camera"]["rotation_wxyz"].is_array());
        assert_eq!(v["entries"][0]["entry"]["type"], "keyframe");
        assert!(text.len() < 40_000, "no pixel arrays in the JSON ({} bytes)", text.len());
    }

    #[test]
    fn load_corrupt_json_names_file_and_line() {
        let m = sample_memory();
        let tmp = TempDir::new("corrupt");
        m.save(&tmp.0).unwrap();
        let path = tmp.0.join(EPISODE_FILE);
        let text = std::fs::read_to_string(&path).unwrap();

        // Broken syntax on line 3.
        let mut lines: Vec<&str> = text.lines().collect();
        lines[2] = "  \"config\": {\"keyframe_budget\": 4,, ";
        std::fs::write(&path, lines.join("\n")).unwrap();
        let err = EpisodeMemory::load(&tmp.0).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, MemoryError::Json { line: 3, .. }), "{msg}");
        assert!(msg.contains(&path.display().to_string()) && msg.contains(":3:"), "{msg}");

        // A field of the wrong type: the field path is named.
        let bad = text.replacen("\"seq\": 0,", "\"seq\": \"zero\",", 1);
        assert_ne!(bad, text);
        std::fs::write(&path, &bad).unwrap();
        let err = EpisodeMemory::load(&tmp.0).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("episode.json:") && msg.contains("keyframes[0].state.seq"), "{msg}");

        // Another format version.
        std::fs::write(&path, text.replacen("\"version\": 1", "\"version\": 99", 1)).unwrap();
        let err = EpisodeMemory::load(&tmp.0).unwrap_err();
        assert!(matches!(err, MemoryError::UnsupportedVersion { got: 99, .. }), "{err}");

        // Not there at all.
        std::fs::remove_file(&path).unwrap();
        let err = EpisodeMemory::load(&tmp.0).unwrap_err();
        assert!(matches!(err, MemoryError::Io { .. }) && err.to_string().contains("episode.json"), "{err}");
    }

    #[test]
    fn load_missing_or_bad_png_names_the_file() {
        let m = sample_memory();
        let tmp = TempDir::new("missing-png");
        m.save(&tmp.0).unwrap();
        let kdir = tmp.0.join(KEYFRAMES_DIR);

        std::fs::remove_file(kdir.join("003_depth.png")).unwrap();
        let err = EpisodeMemory::load(&tmp.0).unwrap_err();
        assert!(matches!(err, MemoryError::Io { .. }), "{err}");
        assert!(err.to_string().contains("keyframes/003_depth.png"), "{err}");

        // A depth PNG that is RGB, and a truncated RGB PNG.
        std::fs::copy(kdir.join("003_step-pick-3-end.png"), kdir.join("003_depth.png")).unwrap();
        let err = EpisodeMemory::load(&tmp.0).unwrap_err();
        assert!(err.to_string().contains("003_depth.png") && err.to_string().contains("16-bit"), "{err}");
        m.save(&tmp.0).unwrap();
        let rgb = kdir.join("002_step-pick-2-end.png");
        let bytes = std::fs::read(&rgb).unwrap();
        std::fs::write(&rgb, &bytes[..bytes.len() / 2]).unwrap();
        let err = EpisodeMemory::load(&tmp.0).unwrap_err();
        assert!(matches!(err, MemoryError::Png { .. }) && err.to_string().contains("002_step-pick-2-end.png"), "{err}");
    }

    #[test]
    fn load_rejects_paths_outside_keyframes() {
        let m = sample_memory();
        let tmp = TempDir::new("escape");
        m.save(&tmp.0).unwrap();
        let path = tmp.0.join(EPISODE_FILE);
        let text = std::fs::read_to_string(&path).unwrap().replacen("000_start.png", "../episode.json", 1);
        std::fs::write(&path, text).unwrap();
        let err = EpisodeMemory::load(&tmp.0).unwrap_err();
        assert!(matches!(err, MemoryError::Invalid { .. }) && err.to_string().contains("../episode.json"), "{err}");
    }

    #[test]
    fn floats_in_entries_round_trip_exactly() {
        // Shortest-representation floats (17 digits) are where a best-effort parser is a
        // ULP off; `load` must give back exactly what was recorded.
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut m = EpisodeMemory::new("floats", MemoryConfig::default());
        for i in 0..4000u64 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let stamp = (x % 10_000_000) as f64 * 0.05 / 7.0;
            m.observe_state(&state(i, stamp));
            let latency_ms = f64::from_bits((x >> 12) | 0x3ff0_0000_0000_0000) * 1e-3;
            m.record(Entry::PlannerAnswer { step: "s".into(), answer: answer_at("", stamp), latency_ms });
        }
        let tmp = TempDir::new("floats");
        m.save(&tmp.0).unwrap();
        let back = EpisodeMemory::load(&tmp.0).unwrap();
        let off = m.entries().iter().zip(back.entries()).filter(|(a, b)| a != b).count();
        assert_eq!(off, 0, "{off} of {} entries differ", m.entries().len());
        assert_eq!(back.stamp_s(), m.stamp_s());
    }

    #[test]
    fn labels_are_sanitized_for_file_names() {
        assert_eq!(sanitize_label("step:x:end"), "step-x-end");
        assert_eq!(sanitize_label("start"), "start");
        assert_eq!(sanitize_label("  a/b\\c..d  "), "a-b-c-d");
        assert_eq!(sanitize_label("depth"), "kf-depth");
        assert_eq!(sanitize_label("instance"), "kf-instance");
        assert_eq!(sanitize_label("::"), "kf-keyframe");
        assert_eq!(sanitize_label("ünïcode"), "n-code");
        assert_eq!(sanitize_label(&"x".repeat(100)).len(), 48);
    }

    #[test]
    fn depth_is_stored_in_millimetres() {
        assert_eq!(depth_to_mm(1.2344), 1234);
        assert_eq!(depth_to_mm(1.2346), 1235);
        assert_eq!(depth_to_mm(0.0001), 1, "tiny valid depths stay valid");
        assert_eq!(depth_to_mm(100.0), 65535);
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 0.0, -1.0] {
            assert_eq!(depth_to_mm(bad), 0, "{bad}");
        }
        assert!(depth_from_mm(0).is_nan());
        assert_eq!(depth_from_mm(1234), 1.234);
    }
}
