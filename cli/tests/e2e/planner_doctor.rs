//! `gam planner doctor` against chat servers that each show one known failure of a
//! mis-served Molmo2 (and one that is served right): every failure makes it exit non-zero
//! and its explanation names the fix.

use crate::support::chat_server::{ChatServer, Models, Reply, SeenImage, SeenRequest};
use crate::support::gam_output;
use gam_core::PixelPoint;
use gam_planners::molmo2::{format_points, GroupSeparator, ImagePoints};

/// The red pixel nearest the centroid of the image's red pixels (the probe scene's red
/// block), found by colour in the image the server received.
fn red_block(img: &SeenImage) -> Option<PixelPoint> {
    let w = img.width_px as usize;
    let red: Vec<(usize, usize)> = img
        .rgb
        .chunks_exact(3)
        .enumerate()
        .filter(|(_, p)| p[0] > 110 && u16::from(p[0]) > 2 * u16::from(p[1]) && u16::from(p[0]) > 2 * u16::from(p[2]))
        .map(|(i, _)| (i % w, i / w))
        .collect();
    if red.is_empty() {
        return None;
    }
    let n = red.len() as f64;
    let (cx, cy) = red.iter().fold((0.0, 0.0), |(x, y), (c, r)| (x + *c as f64 / n, y + *r as f64 / n));
    let (c, r) = red
        .iter()
        .min_by(|a, b| {
            let d = |p: &(usize, usize)| (p.0 as f64 - cx).hypot(p.1 as f64 - cy);
            d(a).total_cmp(&d(b))
        })
        .copied()?;
    Some(PixelPoint::new(c as f64, r as f64))
}

/// Points at the red block of image `on` (1-based), written as on image `label`.
fn point_at(r: &SeenRequest, on: usize, label: usize) -> Reply {
    let Some(img) = r.images.get(on - 1) else { return Reply::Status(400, "no such image".into()) };
    let Some(p) = red_block(img) else { return Reply::Answer("There are none.".into()) };
    let points = [p];
    let group = ImagePoints { image: label, width_px: img.width_px, height_px: img.height_px, points: &points };
    Reply::Answer(format_points("red block", None, &[group], GroupSeparator::Semicolon))
}

/// A Molmo2 served right: it points at the red block of the current (last) image.
fn right(r: &SeenRequest) -> Reply {
    point_at(r, r.images.len(), r.images.len())
}

/// Runs the doctor on `server`: (exit success, stdout + stderr).
/// A server that answers one image right and refuses two with a 400 saying `message`.
fn refusing_two_images(message: &'static str) -> ChatServer {
    ChatServer::start(move |r| if r.images.len() > 1 { Reply::Status(400, message.into()) } else { right(r) }).unwrap()
}

fn doctor(server: &ChatServer) -> (bool, String) {
    let planner = format!("molmo2={}", server.url());
    let out = gam_output(&["planner", "doctor", "--planner", &planner]);
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text)
}

fn assert_fails_with(server: &ChatServer, fix: &str) {
    let (ok, text) = doctor(server);
    assert!(!ok, "the doctor passed a broken server:\n{text}");
    assert!(text.contains("FAIL") && text.contains(fix), "the explanation does not name `{fix}`:\n{text}");
}

#[test]
fn a_server_served_right_passes() {
    let server = ChatServer::start(right).unwrap();
    let (ok, text) = doctor(&server);
    assert!(ok, "{text}");
    assert!(
        text.contains("ok   one image") && text.contains("ok   two images") && text.contains("all 3 checks passed"),
        "{text}"
    );
}

#[test]
fn another_model_name_is_named() {
    let server = ChatServer::start_with_models(Models::List(vec!["allenai/Molmo2-4B".into()]), |_| {
        Reply::Status(404, "The model `allenai/Molmo2-8B` does not exist.".into())
    })
    .unwrap();
    assert_fails_with(&server, "set `model = \"allenai/Molmo2-4B\"`");
}

#[test]
fn the_images_per_request_limit_is_named() {
    let server = refusing_two_images("At most 1 image(s) may be provided in one request.");
    let (ok, text) = doctor(&server);
    assert!(!ok && text.contains("ok   one image"), "{text}");
    assert!(text.contains("--limit-mm-per-prompt"), "{text}");
}

#[test]
fn a_missing_key_is_named() {
    let server = ChatServer::start_with_models(Models::Status(401, "Unauthorized".into()), |_| {
        Reply::Status(401, "Unauthorized".into())
    })
    .unwrap();
    assert_fails_with(&server, "auth.api_key_env");
}

#[test]
fn the_context_length_is_named() {
    let server =
        refusing_two_images("This model's maximum context length is 4096 tokens. However, you requested 9000 tokens.");
    assert_fails_with(&server, "--max-model-len");
}

#[test]
fn cut_answers_are_named() {
    let server = ChatServer::start(|_| Reply::Cut(r#"<points coords="1 1 4"#.into())).unwrap();
    assert_fails_with(&server, "raise `max_tokens`");
}

#[test]
fn a_model_needing_remote_code_is_named() {
    let server = ChatServer::start(|_| {
        Reply::Status(500, "Loading allenai/Molmo2-8B requires you to execute code: pass trust_remote_code=True".into())
    })
    .unwrap();
    assert_fails_with(&server, "--trust-remote-code");
}

#[test]
fn captions_the_model_does_not_tie_to_images_are_named() {
    // Two images: it points where the block is in the first (earlier) image, labelled as
    // the current one: it read the images in another order than the captions say.
    let server =
        ChatServer::start(|r| if r.images.len() > 1 { point_at(r, 1, r.images.len()) } else { right(r) }).unwrap();
    let (ok, text) = doctor(&server);
    assert!(!ok && text.contains("ok   one image"), "{text}");
    assert!(
        text.contains("where the object was in the earlier image") && text.contains("image token placement"),
        "{text}"
    );
}
