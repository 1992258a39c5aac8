//! The remote (WildDet3D-style) grounder protocol against a test double served over
//! zenoh in this test: the double answers from an embedded world's truth in the camera
//! frame, and the client must turn that into base-frame boxes that match the truth.

use std::time::Duration;

use gam_bus::{self as bus, BusConfig};
use gam_core::codec::{self, BlobRef, DType};
use gam_core::nalgebra::Point3;
use gam_core::skill_wire::{GrounderReply, GrounderRequest};
use gam_core::PROTOCOL_VERSION;
use gam_sim::world::{World, WorldConfig};
use gam_skills::grounder::{Grounder, Prompt, RemoteGrounder};
use zenoh::Wait;

#[tokio::test(flavor = "multi_thread")]
async fn remote_grounder_round_trip_matches_truth() {
    let mut world = World::new(WorldConfig::panda().unwrap());
    world.reset(&gam_sim::scenes::sort_into_bowls(), 0).unwrap();
    let frame = world.frame();
    let objects = world.objects();
    let cam = frame.camera();
    let t_camera_base = cam.T_base_camera().inverse();
    let instance = frame.instance.clone().unwrap();

    let port = crate::support::free_port();
    let server = bus::open(&BusConfig::serve_on(port)).await.unwrap();
    let client = bus::open(&BusConfig::connect_to(port)).await.unwrap();
    let key = "test/rg/grounder/wd3d/detect";
    let objs = objects.clone();
    let _double = server
        .declare_queryable(key)
        .callback(move |query| {
            let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let (req, blobs): (GrounderRequest, _) = codec::decode_bulk(&bytes).unwrap();
            assert_eq!(blobs[0].name, "rgb");
            assert_eq!(blobs[0].shape, vec![480, 640, 3]);
            let mut rep = GrounderReply { v: PROTOCOL_VERSION, boxes: vec![], boxes3d: vec![], scores: vec![] };
            for p in &req.prompts {
                let [x, y, _] = p.points[0];
                let id = instance.get(x.round() as u32, y.round() as u32);
                match objs.iter().find(|o| o.instance_id == id) {
                    Some(o) => {
                        let b = o.box_base.transformed(&t_camera_base);
                        let q = b.rotation_wxyz;
                        rep.boxes.push([x - 10.0, y - 10.0, x + 10.0, y + 10.0]);
                        rep.boxes3d.push([
                            b.center_m[0],
                            b.center_m[1],
                            b.center_m[2],
                            b.extents_m[0],
                            b.extents_m[1],
                            b.extents_m[2],
                            q[0],
                            q[1],
                            q[2],
                            q[3],
                        ]);
                        rep.scores.push(0.9);
                    }
                    None => {
                        rep.boxes.push([0.0; 4]);
                        rep.boxes3d.push([0.0; 10]);
                        rep.scores.push(0.0);
                    }
                }
            }
            let depth = codec::f32_to_le_bytes(&vec![1.5f32; 640 * 480]);
            let out = codec::encode_bulk(
                &rep,
                &[BlobRef { name: "depth", dtype: DType::F32, shape: &[480, 640], bytes: &depth }],
            );
            query.reply(query.key_expr().clone(), out).wait().unwrap();
        })
        .await
        .unwrap();

    let grounder = RemoteGrounder::new(client.clone(), key, Duration::from_secs(10));
    let block = objects.iter().find(|o| o.id == "block_blue").unwrap();
    let c = block.box_base.center_m;
    let (px, _) = cam.project_base(&Point3::new(c[0], c[1], c[2] + 0.02)).unwrap();
    let table_px = cam.project_base(&Point3::new(0.25, 0.45, 0.0)).unwrap().0;
    let prompts = vec![
        Prompt { role: "object".into(), label: "the blue block".into(), points: vec![px], box_2d: None },
        Prompt { role: "destination".into(), label: "nothing".into(), points: vec![table_px], box_2d: None },
    ];
    // Let the client see the double's queryable.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let g = grounder.ground(&frame, &prompts).await.unwrap();
    let got = g.objects[0].as_ref().expect("the block is grounded");
    for k in 0..3 {
        assert!((got.box_base.center_m[k] - c[k]).abs() < 1e-6, "{:?} vs {:?}", got.box_base.center_m, c);
    }
    assert!(got.box_base.rotation().angle_to(&block.box_base.rotation()) < 1e-6);
    assert!((got.score - 0.9).abs() < 1e-12);
    assert!(g.objects[1].is_none(), "a prompt on the table is not grounded");
    assert_eq!(g.depth.data[0], 1.5, "the service's depth map is used");
    client.close().await.unwrap();
    server.close().await.unwrap();
}
