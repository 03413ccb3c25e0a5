//! MuJoCo's own renderer as the world's camera ([`MujocoCamera`]), on the headless EGL context this
//! machine gives (Mesa's llvmpipe where there is no GPU): frames at the size asked, not blank, the
//! block and the push zone where a pinhole camera of abp-world's [`CameraView`] (eye, target, up,
//! vertical field of view: independent of the MJCF's own camera numbers) puts them, the block's
//! pixels following it (also in the states MujocoWorld publishes at an episode's start), bit-identical
//! repeats, the turntable's angle from time when the state has none, a camera moved to another
//! thread, and one clear error for each bad setting.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use abp_camera::CameraError;
use abp_mujoco_world::expert::run_expert_episode_ticks;
use abp_mujoco_world::render::{
    MujocoCamera, MujocoCameraSettings, RenderError, RenderQuality, open_world_camera,
};
use abp_mujoco_world::{CameraRenderer, MujocoSettings, MujocoWorld};
use abp_world::camera_view::CameraView;
use abp_world::episode::EpisodeConfig;
use abp_world::expert::Phase;
use abp_world::kinematic::TURNTABLE_OBJECT_NAME;
use abp_world::scene::{BLOCK_EXTRA_NAME, DYNAMIC_TURNTABLE_RPS, TURNTABLE_CENTER_M};
use abp_world::task::{TARGET_EXTRA_NAME, Task};
use abp_world::world::{
    EpisodeSeeds, ObjectPose, TaskOutcome, World, WorldCamera, WorldError, WorldState,
};
use nalgebra::Vector3;

/// The block resting on the turntable: its centre's height, m.
const BLOCK_REST_Z_M: f64 = -0.02;

fn fast() -> MujocoCameraSettings {
    MujocoCameraSettings {
        quality: RenderQuality::Fast,
        ..MujocoCameraSettings::default()
    }
}

fn camera(settings: &MujocoCameraSettings, name: &str, width: u32, height: u32) -> MujocoCamera {
    MujocoCamera::new(settings, name, width, height).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn object(name: &'static str, p: [f64; 3], yaw_rad: f64) -> ObjectPose {
    ObjectPose {
        name,
        extra: [p[0] as f32, p[1] as f32, p[2] as f32, 0.0, 0.0, 0.0],
        yaw_rad,
    }
}

/// The arm at rest (gripper closed), the block at `block`, the turntable at `angle_rad`.
fn state(block: [f64; 3], angle_rad: f64) -> WorldState {
    WorldState::new(Some(0.0), &[0.0; 7], TaskOutcome::Running)
        .with_object(object(BLOCK_EXTRA_NAME, block, 0.0))
        .with_object(object(TURNTABLE_OBJECT_NAME, TURNTABLE_CENTER_M, angle_rad))
}

fn render(camera: &mut MujocoCamera, state: &WorldState) -> Vec<u8> {
    let mut out = Vec::new();
    camera.render(state, &mut out).unwrap();
    out
}

/// Where `view`'s pinhole camera puts `p`: (column, row) in pixels, continuous (pixel (i, j) covers
/// [i, i + 1) x [j, j + 1)), rows counted from the top.
fn project(view: &CameraView, p: [f64; 3]) -> (f64, f64) {
    let eye = Vector3::from(view.eye_m);
    let forward = (Vector3::from(view.target_m) - eye).normalize();
    let right = forward.cross(&Vector3::from(view.up)).normalize();
    let up = right.cross(&forward);
    let d = Vector3::from(p) - eye;
    let (w, h) = (f64::from(view.width), f64::from(view.height));
    let focal_px = 0.5 * h / (0.5 * view.vertical_fov_deg.to_radians()).tan();
    let z = d.dot(&forward);
    (
        0.5 * w + focal_px * d.dot(&right) / z,
        0.5 * h - focal_px * d.dot(&up) / z,
    )
}

/// The centroid (column, row, continuous as in [`project`]) and count of the pixels `is` picks.
fn centroid(frame: &[u8], width: u32, is: impl Fn(f64, f64, f64) -> bool) -> (f64, f64, usize) {
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
    for (i, px) in frame.chunks_exact(3).enumerate() {
        let [r, g, b] = [px[0], px[1], px[2]].map(f64::from);
        if is(r, g, b) {
            sx += (i % width as usize) as f64 + 0.5;
            sy += (i / width as usize) as f64 + 0.5;
            n += 1;
        }
    }
    assert!(n > 0, "no pixel of the colour");
    (sx / n as f64, sy / n as f64, n)
}

/// The block's red (rgba 0.85 0.25 0.2), lit or shaded; the table's brown has r / g = 1.2.
fn is_block(r: f64, g: f64, b: f64) -> bool {
    r > 40.0 && r > 2.0 * g && r > 2.0 * b
}

/// The push zone's green (rgba 0.2 0.75 0.3).
fn is_zone(r: f64, g: f64, b: f64) -> bool {
    g > 40.0 && g > 1.8 * r && g > 1.8 * b
}

#[test]
fn a_frame_has_the_size_asked_and_is_not_blank_at_either_quality() {
    for quality in [RenderQuality::Model, RenderQuality::Fast] {
        let settings = MujocoCameraSettings {
            quality,
            ..MujocoCameraSettings::default()
        };
        for (name, w, h) in [("front", 96, 96), ("side", 224, 224), ("front", 160, 90)] {
            let mut cam = camera(&settings, name, w, h);
            assert_eq!((cam.name(), cam.width(), cam.height()), (name, w, h));
            let frame = render(&mut cam, &state([0.30, 0.0, BLOCK_REST_Z_M], 0.0));
            assert_eq!(frame.len(), (w * h * 3) as usize, "{quality:?} {name}");
            let distinct: std::collections::HashSet<&[u8]> = frame.chunks_exact(3).collect();
            assert!(
                distinct.len() > 100,
                "{quality:?} {name} {w}x{h}: {} colours",
                distinct.len()
            );
            let (_, _, block_px) = centroid(&frame, w, is_block);
            assert!(block_px > 10, "{quality:?} {name}: {block_px} block pixels");
        }
    }
}

#[test]
fn the_block_is_where_the_pinhole_puts_it_and_its_pixels_follow_it() {
    for (name, view) in [
        ("front", CameraView::front(224, 224)),
        ("side", CameraView::side(224, 224)),
        ("front", CameraView::front(200, 120)),
    ] {
        let mut cam = camera(&fast(), name, view.width, view.height);
        let a = [0.30, -0.04, BLOCK_REST_Z_M];
        let b = [0.25, 0.05, BLOCK_REST_Z_M];
        let seen_a = centroid(&render(&mut cam, &state(a, 0.0)), view.width, is_block);
        let seen_b = centroid(&render(&mut cam, &state(b, 0.0)), view.width, is_block);
        let (pa, pb) = (project(&view, a), project(&view, b));
        // The visible faces' centroid (the top face and the sides towards the camera) sits within a
        // pixel of the centre's image (0.75 px at most measured), on the side of the face that shows,
        // so the shift between two frames is within the two errors.
        for (seen, p) in [(seen_a, pa), (seen_b, pb)] {
            let err = (seen.0 - p.0).hypot(seen.1 - p.1);
            assert!(
                err < 1.0,
                "{name} {}x{}: block at {:?} px, pinhole {p:?}",
                view.width,
                view.height,
                (seen.0, seen.1)
            );
        }
        let shift = (seen_b.0 - seen_a.0, seen_b.1 - seen_a.1);
        let expected = (pb.0 - pa.0, pb.1 - pa.1);
        assert!(
            (shift.0 - expected.0).hypot(shift.1 - expected.1) < 1.5
                && expected.0.hypot(expected.1) > 10.0,
            "{name}: moved {shift:?} px, pinhole {expected:?}"
        );
    }
}

#[test]
fn a_repeated_state_renders_bit_identical_frames_on_any_thread() {
    let settings = MujocoCameraSettings::default();
    let mut cam = camera(&settings, "side", 96, 96);
    let s = state([0.31, 0.02, BLOCK_REST_Z_M], 0.7);
    let first = render(&mut cam, &s);
    let other = render(&mut cam, &state([0.24, -0.05, BLOCK_REST_Z_M], 2.0));
    assert_ne!(first, other);
    assert_eq!(render(&mut cam, &s), first);
    // A second camera of the same settings (its own context), and the camera moved to a thread.
    assert_eq!(render(&mut camera(&settings, "side", 96, 96), &s), first);
    let moved = std::thread::spawn(move || render(&mut cam, &s))
        .join()
        .unwrap();
    assert_eq!(moved, first);
}

#[test]
fn without_a_turntable_object_the_angle_is_two_pi_rps_t() {
    let settings = MujocoCameraSettings {
        turntable_rps: 0.1,
        ..fast()
    };
    let mut cam = camera(&settings, "front", 96, 96);
    let block = [0.30, 0.0, BLOCK_REST_Z_M];
    let t_s = 1.25;
    let timed = WorldState::new(Some(t_s), &[0.0; 7], TaskOutcome::Running).with_object(object(
        BLOCK_EXTRA_NAME,
        block,
        0.0,
    ));
    let by_time = render(&mut cam, &timed);
    let angle = std::f64::consts::TAU * 0.1 * t_s;
    assert_eq!(by_time, render(&mut cam, &state(block, angle)));
    assert_ne!(by_time, render(&mut cam, &state(block, 0.0)));
}

#[test]
fn the_push_zone_is_drawn_where_the_state_puts_it_on_the_turned_table() {
    let settings = MujocoCameraSettings {
        goal: Some(TARGET_EXTRA_NAME),
        ..fast()
    };
    let view = CameraView::front(224, 224);
    let mut cam = camera(&settings, "front", view.width, view.height);
    // The zone's centre (its site, 0.8 mm over the platform's top at z = -0.04), at 4 cm from the
    // table's centre, the table turned by 1 rad; the block out of the way.
    let zone = [
        0.27 + 0.04 * 0.3f64.cos(),
        0.04 * 0.3f64.sin(),
        -0.04 + 0.0008,
    ];
    let s =
        state([0.25, -0.07, BLOCK_REST_Z_M], 1.0).with_object(object(TARGET_EXTRA_NAME, zone, 0.0));
    let (col, row, n) = centroid(&render(&mut cam, &s), view.width, is_zone);
    let p = project(&view, zone);
    // A flat disc: its image's centroid is within a pixel of its centre's image.
    assert!(
        (col - p.0).hypot(row - p.1) < 1.0 && n > 50,
        "zone at ({col}, {row}) px ({n} px), pinhole {p:?}"
    );
    // Without a goal setting the zone stays parked, unseen.
    let mut plain = camera(&fast(), "front", view.width, view.height);
    let frame = render(&mut plain, &s);
    assert!(!frame.chunks_exact(3).any(|px| is_zone(
        f64::from(px[0]),
        f64::from(px[1]),
        f64::from(px[2])
    )));
}

#[test]
fn a_state_without_the_arm_or_the_block_is_refused() {
    let mut cam = camera(&fast(), "front", 32, 32);
    let mut out = Vec::new();
    let no_block = WorldState::new(Some(0.0), &[0.0; 7], TaskOutcome::Running);
    let e = cam.render(&no_block, &mut out).unwrap_err();
    assert!(
        matches!(&e, WorldError::Render(m) if m.contains("no block")),
        "{e}"
    );
    let short = WorldState::new(Some(0.0), &[0.0; 3], TaskOutcome::Running).with_object(object(
        BLOCK_EXTRA_NAME,
        [0.3, 0.0, BLOCK_REST_Z_M],
        0.0,
    ));
    let e = cam.render(&short, &mut out).unwrap_err();
    assert!(
        matches!(&e, WorldError::Render(m) if m.contains("3 measured joints")),
        "{e}"
    );
    let nan = WorldState::new(Some(0.0), &[f64::NAN; 7], TaskOutcome::Running).with_object(object(
        BLOCK_EXTRA_NAME,
        [0.3, 0.0, BLOCK_REST_Z_M],
        0.0,
    ));
    let e = cam.render(&nan, &mut out).unwrap_err();
    assert!(
        matches!(&e, WorldError::Render(m) if m.contains("not finite")),
        "{e}"
    );
}

#[test]
fn a_missing_egl_library_is_one_clear_error_line() {
    let settings = MujocoCameraSettings {
        egl_library: "libEGL-missing.so.9".to_owned(),
        ..MujocoCameraSettings::default()
    };
    let e = MujocoCamera::new(&settings, "front", 96, 96).unwrap_err();
    assert!(matches!(&e, RenderError::NoEgl { library, .. } if library == "libEGL-missing.so.9"));
    let line = e.to_string();
    assert!(!line.contains('\n'), "{line}");
    assert!(
        line.starts_with("no EGL for MuJoCo's renderer: cannot open `libEGL-missing.so.9`"),
        "{line}"
    );
    // A library that is there but is not EGL.
    let settings = MujocoCameraSettings {
        egl_library: "libm.so.6".to_owned(),
        ..MujocoCameraSettings::default()
    };
    let e = MujocoCamera::new(&settings, "front", 96, 96).unwrap_err();
    assert!(e.to_string().contains("not an EGL 1.4 library"), "{e}");
}

#[test]
fn bad_settings_are_refused_by_name() {
    let e = MujocoCamera::new(&fast(), "top", 96, 96).unwrap_err();
    assert!(e.to_string().contains("has no camera `top`"), "{e}");
    for (w, h) in [(0, 96), (96, 0), (5000, 96)] {
        let e = MujocoCamera::new(&fast(), "front", w, h).unwrap_err();
        assert!(e.to_string().contains(&format!("size {w} x {h}")), "{e}");
    }
    let missing = MujocoCameraSettings {
        model_path: "/nonexistent/scene.xml".into(),
        ..fast()
    };
    let e = MujocoCamera::new(&missing, "front", 96, 96).unwrap_err();
    assert!(e.to_string().contains("/nonexistent/scene.xml"), "{e}");
    let goal = MujocoCameraSettings {
        goal: Some("lid"),
        ..fast()
    };
    let e = MujocoCamera::new(&goal, "front", 96, 96).unwrap_err();
    assert!(e.to_string().contains("no goal object `lid`"), "{e}");
}

#[test]
fn the_world_camera_maps_each_failure_to_the_worlds_error() {
    let cam = open_world_camera(&fast(), "side", 64, 48).unwrap();
    assert_eq!((cam.name(), cam.width(), cam.height()), ("side", 64, 48));
    match open_world_camera(&fast(), "top", 96, 96).err().unwrap() {
        WorldError::NoCamera(name) => assert_eq!(name, "top"),
        e => panic!("{e}"),
    }
    match open_world_camera(&fast(), "front", 0, 96).err().unwrap() {
        WorldError::Camera(CameraError::Config(m)) => assert!(m.contains("size 0 x 96"), "{m}"),
        e => panic!("{e}"),
    }
    let settings = MujocoCameraSettings {
        egl_library: "libEGL-missing.so.9".to_owned(),
        ..fast()
    };
    match open_world_camera(&settings, "front", 96, 96).err().unwrap() {
        WorldError::Camera(CameraError::Open {
            source_name,
            reason,
        }) => {
            assert_eq!(source_name, "mujoco:front");
            assert!(
                reason.contains("cannot open `libEGL-missing.so.9`"),
                "{reason}"
            );
        }
        e => panic!("{e}"),
    }
}

#[test]
fn the_worlds_own_episode_start_renders_with_the_block_where_the_world_has_it() {
    let config = EpisodeConfig::with_task(Task::Lift, DYNAMIC_TURNTABLE_RPS);
    let mut world = MujocoWorld::new(&config, &MujocoSettings::default()).unwrap();
    let settings = MujocoCameraSettings {
        quality: RenderQuality::Fast,
        ..MujocoCameraSettings::of_episode(&config, world.model_path())
    };
    for seed in [0, 3] {
        world
            .reset(EpisodeSeeds {
                episode: seed,
                arm_noise: seed,
            })
            .unwrap();
        let state = world.monitor().latest();
        let block = state.object(BLOCK_EXTRA_NAME).unwrap().extra;
        let view = CameraView::front(224, 224);
        let mut cam = camera(&settings, "front", view.width, view.height);
        let (col, row, _) = centroid(&render(&mut cam, &state), view.width, is_block);
        let p = project(&view, [0, 1, 2].map(|i| f64::from(block[i])));
        assert!(
            (col - p.0).hypot(row - p.1) < 1.0,
            "seed {seed}: block at ({col}, {row}) px, pinhole {p:?}"
        );
    }
}

#[test]
fn the_worlds_mujoco_cameras_follow_the_block_through_an_expert_lift() {
    // The world's own cameras (World::camera) drawn by MuJoCo's renderer, every 10th tick of a dynamic
    // expert lift: the block turns with the table, is grasped and rises, and in every frame its
    // pixels are where the pinhole camera puts the pose the world published.
    let config = EpisodeConfig::with_task(Task::Lift, DYNAMIC_TURNTABLE_RPS);
    let settings = MujocoSettings {
        renderer: CameraRenderer::Mujoco(RenderQuality::Fast),
        ..MujocoSettings::default()
    };
    let mut world = MujocoWorld::new(&config, &settings).unwrap();
    let views = [CameraView::front(224, 224), CameraView::side(224, 224)];
    let mut cameras: Vec<Box<dyn WorldCamera>> = ["front", "side"]
        .iter()
        .zip(&views)
        .map(|(name, v)| world.camera(name, v.width, v.height).unwrap())
        .collect();
    // Per camera, the largest offset while the tool is above the block (approach; measured 1.72 px
    // front, where the arm passes in front of it, 0.37 side) and once the fingers are at it
    // (descending around it, closing, lifting, holding: they hide part of it; 3.97 and 6.39 px).
    let mut free = [0.0_f64; 2];
    let mut gripped = [0.0_f64; 2];
    let mut heights = Vec::new();
    let mut frame = Vec::new();
    let mut k = 0_u64;
    let (run, _) = run_expert_episode_ticks(
        &mut world,
        &config,
        EpisodeSeeds {
            episode: 2,
            arm_noise: 2,
        },
        |tick| {
            k += 1;
            if !k.is_multiple_of(10) {
                return Ok(());
            }
            let block = tick.state.object(BLOCK_EXTRA_NAME).unwrap().extra;
            let p = [0, 1, 2].map(|i| f64::from(block[i]));
            heights.push(p[2]);
            let worst = match tick.phase {
                Phase::Approach => &mut free,
                _ => &mut gripped,
            };
            for ((cam, view), worst) in cameras.iter_mut().zip(&views).zip(worst) {
                cam.render(&tick.state, &mut frame).unwrap();
                let (col, row, _) = centroid(&frame, view.width, is_block);
                let (c, r) = project(view, p);
                *worst = worst.max((col - c).hypot(row - r));
            }
            Ok(())
        },
    )
    .unwrap();
    assert_eq!(
        run.outcome,
        TaskOutcome::Success,
        "the expert lifts seed 2: {run:?}"
    );
    let (low, high) = heights
        .iter()
        .fold((f64::MAX, f64::MIN), |(lo, hi), &z| (lo.min(z), hi.max(z)));
    assert!(
        high - low > 0.045,
        "the block rose {:.3} m in the frames",
        high - low
    );
    for (i, name) in ["front", "side"].iter().enumerate() {
        println!(
            "{name}: block centroid at most {:.2} px from its pinhole projection above the block, \
             {:.2} px with the fingers at it",
            free[i], gripped[i]
        );
    }
    for (i, name) in ["front", "side"].iter().enumerate() {
        assert!(
            free[i] < 2.0,
            "{name}: {:.2} px off above the block",
            free[i]
        );
        assert!(
            gripped[i] < 7.0,
            "{name}: {:.2} px off at the fingers",
            gripped[i]
        );
    }
}
