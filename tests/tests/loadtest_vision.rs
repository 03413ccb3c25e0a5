//! The load test's camera traffic against a real `abp-server` serving the camera oracle
//! (`models/oracle-vision`: one camera `goal`, 112 x 16) on loopback: every request carries the spec's
//! camera at the spec's size (RGB8: exactly 112 x 16 x 3 bytes, so a frame of any other size would be
//! refused by the server's validation and show as an error), generated or replayed; a replay directory
//! of another size is resized; a replay directory that is empty, unreadable or holds no image is
//! refused before any robot starts, in one line, and the binary exits non-zero. Each run is 1 s.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use abp_client::link::transport::ServerPool;
use abp_loadtest::frames::{FrameEncoding, FramesArg};
use abp_loadtest::report::LoadReport;
use abp_loadtest::{LoadConfig, run_load};
use abp_tests::oracle_vision::{HEIGHT, WIDTH, package_dir};
use abp_tests::{ServerProcess, workspace_binary};

const ROBOTS: usize = 2;

fn config(frames: FramesArg, frame_encoding: FrameEncoding) -> LoadConfig {
    LoadConfig {
        warmup: Duration::from_millis(300),
        frames,
        frame_encoding,
        ..LoadConfig::new(ROBOTS, Duration::from_secs(1))
    }
}

async fn run(server: &ServerProcess, frames: FramesArg, encoding: FrameEncoding) -> LoadReport {
    let pool = Arc::new(ServerPool::plaintext(&server.url()).unwrap());
    run_load(pool, &config(frames, encoding), &mut |_| {}, async {})
        .await
        .unwrap()
}

async fn refusal(server: &ServerProcess, frames: FramesArg) -> String {
    let pool = Arc::new(ServerPool::plaintext(&server.url()).unwrap());
    let e = run_load(
        pool,
        &config(frames, FrameEncoding::Jpeg),
        &mut |_| {},
        async {},
    )
    .await
    .expect_err("refused");
    e.to_string()
}

/// Every request was answered with a chunk, none refused.
fn served_cleanly(r: &LoadReport) {
    assert!(r.errors_by_code.is_empty(), "{:?}", r.errors_by_code);
    assert_eq!(r.lost_requests, 0);
    assert!(r.inferences > 0 && r.served == r.demanded, "{}", r.table());
}

fn write_png(dir: &Path, name: &str, width: u32, height: u32, level: u8) {
    image::RgbImage::from_pixel(width, height, image::Rgb([level, level / 2, 255 - level]))
        .save(dir.join(name))
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn generated_frames_reach_the_server_at_the_spec_size_and_replays_are_resized() {
    let server = ServerProcess::start(&package_dir(), &[]).await.unwrap();
    let rgb_bytes = f64::from(WIDTH * HEIGHT * 3);

    // RGB8: every request carries exactly one 112 x 16 frame, and the server takes every one.
    let r = run(&server, FramesArg::Generated, FrameEncoding::Rgb8).await;
    served_cleanly(&r);
    assert_eq!(r.images_per_request, 1);
    assert_eq!(r.image_bytes_per_request, rgb_bytes, "{}", r.table());

    // JPEG (the default): smaller than the raw pixels, still taken by the server's strict decoder.
    let r = run(&server, FramesArg::Generated, FrameEncoding::Jpeg).await;
    served_cleanly(&r);
    assert_eq!(r.frame_encoding, "jpeg");
    assert!(
        r.image_bytes_per_request > 100.0 && r.image_bytes_per_request < rgb_bytes,
        "{}",
        r.image_bytes_per_request
    );
    let json = serde_json::to_value(&r).unwrap();
    assert_eq!(json["images_per_request"], 1);

    // A replay of 64 x 48 frames (another size and aspect) is resized to 112 x 16: RGB8 shows the size.
    let dir = tempfile::tempdir().unwrap();
    for (i, level) in [10u8, 120, 240].into_iter().enumerate() {
        write_png(dir.path(), &format!("{i}.png"), 64, 48, level);
    }
    std::fs::write(dir.path().join("notes.txt"), b"not a frame, ignored").unwrap();
    let r = run(
        &server,
        FramesArg::Replay(dir.path().into()),
        FrameEncoding::Rgb8,
    )
    .await;
    served_cleanly(&r);
    assert_eq!(r.image_bytes_per_request, rgb_bytes);
    assert!(r.frames.contains("3 frames per camera"), "{}", r.frames);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_directories_that_hold_no_usable_frame_are_refused_in_one_line() {
    let server = ServerProcess::start(&package_dir(), &[]).await.unwrap();
    let root = tempfile::tempdir().unwrap();
    let one_line = |e: &str, dir: &Path, want: &str| {
        assert!(!e.contains('\n'), "{e}");
        assert!(e.contains(&dir.display().to_string()), "{e}");
        assert!(e.contains(want), "{e}");
    };

    let empty = root.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let e = refusal(&server, FramesArg::Replay(empty.clone())).await;
    one_line(&e, &empty, "no .png, .jpg or .jpeg file");

    let missing = root.path().join("missing");
    let e = refusal(&server, FramesArg::Replay(missing.clone())).await;
    one_line(&e, &missing, "No such file or directory");

    let junk = root.path().join("junk");
    std::fs::create_dir(&junk).unwrap();
    std::fs::write(junk.join("a.jpg"), b"this is not a jpeg").unwrap();
    std::fs::write(junk.join("b.png"), [0x89, b'P', b'N', b'G', 0, 0]).unwrap();
    let e = refusal(&server, FramesArg::Replay(junk.clone())).await;
    one_line(
        &e,
        &junk,
        "none of its 2 frame files for camera `goal` decodes",
    );

    // A FIFO named like a frame cannot be read as a file (and must not block the start).
    let fifo_dir = root.path().join("fifo");
    std::fs::create_dir(&fifo_dir).unwrap();
    write_png(&fifo_dir, "0.png", 8, 8, 1);
    abp_files::testing::make_fifo(&fifo_dir.join("1.jpg")).unwrap();
    let e = refusal(&server, FramesArg::Replay(fifo_dir.clone())).await;
    one_line(&e, &fifo_dir, "1.jpg");

    // The binary: exit status 1 and one error line naming the directory.
    let out = std::process::Command::new(workspace_binary("abp-loadtest").unwrap())
        .args([
            "--server",
            &server.url(),
            "--robots",
            "1",
            "--duration",
            "1",
        ])
        .arg("--frames")
        .arg(&empty)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    let errors: Vec<&str> = stderr.lines().filter(|l| l.contains("--frames")).collect();
    assert_eq!(errors.len(), 1, "{stderr}");
    assert!(
        errors[0].contains("no .png, .jpg or .jpeg file"),
        "{stderr}"
    );
}
