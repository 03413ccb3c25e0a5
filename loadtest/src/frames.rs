//! Camera traffic of the mock robots: each robot sends the served spec's cameras, at the spec's size,
//! as the real client sends them (through the client's own camera path: a capture thread per camera,
//! its latest-frame slot, the link's image feed). What a frame costs the server (a JPEG verified and
//! decoded per camera per request) is then part of every run and of the capacity search.
//!
//! The frames are encoded **once, up front**, into a small bounded pool per robot and camera; the
//! capture thread only copies the next pool frame into its slot (a JPEG at the spec's size passes
//! through the client's preprocessor unchanged), so nothing is encoded per request.
//!
//! Sources (`--frames`):
//! - `generated` (the default): deterministic frames that differ per robot, per camera and per frame
//!   (a gradient, a moving block and a fine texture, so a JPEG is as large as a textured scene's and no
//!   two robots send the same bytes); [`POOL_FRAMES`] per robot and camera (fewer for a camera larger
//!   than 224 x 224, [`pool_frames`], so start-up and memory stay bounded per robot);
//! - `DIR`: a replay directory of `.jpg`/`.jpeg`/`.png` files, taken in name order, at most
//!   [`MAX_REPLAY_FRAMES`] of them. A camera reads `DIR/<camera>/` when that exists (the layout of
//!   `abp-client --record-frames`), else the files of `DIR` named `*.<camera>.<ext>` when there are any
//!   (`models/turntable-vision/parity_images`: `0.front.png`, `0.side.png`, ...), else every frame
//!   file of `DIR`. Frames of another size are **resized** to the
//!   spec's, centre-cropped where the aspect differs, exactly as the client resizes a camera's frames
//!   (the client never sends a camera frame at any other size than the spec's; refusing would only make
//!   recordings of another size useless). A file that does not decode is skipped (one warning); a
//!   directory that is empty or cannot be listed, a frame file that cannot be read (a FIFO, over
//!   [`MAX_REPLAY_FILE_BYTES`]), or files that all fail to decode are refused in one line. The
//!   frames are shared by all robots, each robot starting at another offset, and take at most
//!   [`MAX_REPLAY_POOL_BYTES`] (more is refused).
//!
//! `--frame-encoding rgb8` sends the same pixels uncompressed: the server then converts without
//! decoding, so the server CPU of a JPEG run minus that of an RGB8 run at the same load is what the
//! JPEG decode costs.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use abp_client::camera::preprocess::DEFAULT_JPEG_QUALITY;
use abp_client::camera::{
    CameraError, CameraSource, EncodedFrame, OpenedCamera, OutputEncoding, PixelFormat,
    Preprocessor, RawFrame,
};

/// Most frames encoded per robot and camera with `--frames generated` (each robot's frames cycle
/// through these: at 30 Hz one repeats every 267 ms).
pub const POOL_FRAMES: usize = 8;
/// Raw pixel bytes one robot's pool of one camera may take (8 frames of 224 x 224 RGB): larger cameras
/// get fewer frames ([`pool_frames`]), at least one, so that start-up time and memory stay bounded per
/// robot whatever size a spec asks for.
pub const POOL_PIXEL_BYTES: usize = POOL_FRAMES * 224 * 224 * 3;
/// Most encoded bytes a replay directory's frames may take, all cameras together.
pub const MAX_REPLAY_POOL_BYTES: usize = 256 * 1024 * 1024;
/// Most files read per camera from a replay directory (the first ones in name order).
pub const MAX_REPLAY_FRAMES: usize = 256;
/// Most directory entries looked at in a replay directory.
pub const MAX_REPLAY_ENTRIES: usize = 100_000;
/// Largest replay file read, bytes.
pub const MAX_REPLAY_FILE_BYTES: u64 = 16 * 1024 * 1024;
/// Largest side of a replay frame decoded, pixels.
pub const MAX_REPLAY_SIDE: u32 = 4096;
/// Most bytes the decoder may allocate for one replay frame.
pub const MAX_REPLAY_DECODE_BYTES: u64 = 4096 * 4096 * 8;

/// Where the mock robots' frames come from (`--frames`).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum FramesArg {
    /// Deterministic generated frames, different per robot and per frame.
    #[default]
    Generated,
    /// A replay directory of JPEG/PNG files.
    Replay(PathBuf),
}

impl std::str::FromStr for FramesArg {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "generated" => Ok(Self::Generated),
            "" => Err("expected `generated` or a directory".to_owned()),
            dir => Ok(Self::Replay(PathBuf::from(dir))),
        }
    }
}

/// How the frames go on the wire (`--frame-encoding`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum FrameEncoding {
    /// JPEG at the client's default quality.
    #[default]
    Jpeg,
    /// Raw RGB8 (3 bytes a pixel; the server converts without decoding).
    Rgb8,
}

impl FrameEncoding {
    /// The client's output encoding for this choice.
    pub fn output(self) -> OutputEncoding {
        match self {
            Self::Jpeg => OutputEncoding::Jpeg {
                quality: DEFAULT_JPEG_QUALITY,
            },
            Self::Rgb8 => OutputEncoding::Rgb8,
        }
    }
}

/// Why the frames could not be prepared.
#[derive(Debug, thiserror::Error)]
pub enum FramesError {
    /// The replay directory (or a file in it) cannot be read, or nothing in it is a usable frame.
    #[error("--frames {}: {reason}", dir.display())]
    Replay {
        /// The directory given.
        dir: PathBuf,
        /// Why.
        reason: String,
    },
    /// A frame could not be resized or encoded to the spec's size.
    #[error("camera `{camera}`: {cause}")]
    Encode {
        /// The camera.
        camera: String,
        /// The preprocessor's error.
        cause: CameraError,
    },
}

/// The frames of one camera, shared by every robot (replay) or made per robot (generated).
#[derive(Debug)]
struct CameraFrames {
    name: String,
    width: u32,
    height: u32,
    /// Replay frames already at the spec's size and encoding; empty for generated ones.
    replay: Arc<[Arc<[u8]>]>,
}

/// The frames every robot of a run sends: one entry per camera of the spec, in its order.
#[derive(Debug)]
pub struct FrameLibrary {
    cameras: Vec<CameraFrames>,
    encoding: FrameEncoding,
    source: FramesArg,
}

impl FrameLibrary {
    /// Prepares the frames of `cameras` (name, width, height, in the spec's order) from `source`:
    /// a replay directory is read, decoded and resized here, once.
    ///
    /// # Errors
    /// [`FramesError`] for a replay directory that is empty, unreadable or holds no decodable frame,
    /// or a frame that cannot be encoded.
    pub fn prepare(
        source: &FramesArg,
        encoding: FrameEncoding,
        cameras: &[(String, u32, u32)],
    ) -> Result<Self, FramesError> {
        let mut out = Vec::with_capacity(cameras.len());
        let mut held_bytes = 0usize;
        for (name, width, height) in cameras {
            let replay: Arc<[Arc<[u8]>]> = match source {
                FramesArg::Replay(dir) => {
                    load_replay(dir, name, *width, *height, encoding, &mut held_bytes)?.into()
                }
                FramesArg::Generated => Arc::from(Vec::new()),
            };
            out.push(CameraFrames {
                name: name.clone(),
                width: *width,
                height: *height,
                replay,
            });
        }
        Ok(Self {
            cameras: out,
            encoding,
            source: source.clone(),
        })
    }

    /// Images each request carries (one per camera of the spec; 0 for a model without cameras).
    pub fn images_per_request(&self) -> usize {
        self.cameras.len()
    }

    /// What the frames are, for the report (`generated ...`, `replay DIR ...`).
    pub fn describe(&self) -> String {
        match &self.source {
            FramesArg::Generated => format!(
                "generated ({} per robot and camera)",
                self.cameras
                    .iter()
                    .map(|c| pool_frames(c.width, c.height))
                    .min()
                    .unwrap_or(POOL_FRAMES)
            ),
            FramesArg::Replay(dir) => format!(
                "replay {} ({} frames per camera)",
                dir.display(),
                self.cameras.first().map_or(0, |c| c.replay.len())
            ),
        }
    }

    /// The wire encoding.
    pub fn encoding(&self) -> FrameEncoding {
        self.encoding
    }

    /// The camera sources of robot `index`, delivering a frame every `period`: generated frames are
    /// encoded here (call it off the async runtime's hot path: before the robot starts ticking).
    ///
    /// # Errors
    /// [`FramesError::Encode`] if a generated frame cannot be encoded.
    pub fn sources_for(
        &self,
        index: usize,
        period: Duration,
    ) -> Result<Vec<OpenedCamera>, FramesError> {
        self.cameras
            .iter()
            .enumerate()
            .map(|(k, c)| {
                let frames: Arc<[Arc<[u8]>]> = if self.source == FramesArg::Generated {
                    let count = pool_frames(c.width, c.height);
                    let mut pool = Vec::with_capacity(count);
                    let mut pre = Preprocessor::new(c.width, c.height, self.encoding.output())
                        .map_err(|cause| FramesError::Encode {
                            camera: c.name.clone(),
                            cause,
                        })?;
                    for f in 0..count {
                        let raw = generated(c.width, c.height, index, k, f);
                        pool.push(encode(&mut pre, &raw).map_err(|cause| FramesError::Encode {
                            camera: c.name.clone(),
                            cause,
                        })?);
                    }
                    pool.into()
                } else {
                    Arc::clone(&c.replay)
                };
                // Robots start at different places of a shared replay sequence.
                let start = index.wrapping_mul(7919) % frames.len().max(1);
                Ok(OpenedCamera {
                    name: c.name.clone(),
                    source: Box::new(PoolSource {
                        describe: format!("loadtest pool ({}, robot {index})", c.name),
                        width: c.width,
                        height: c.height,
                        format: match self.encoding {
                            FrameEncoding::Jpeg => PixelFormat::Jpeg,
                            FrameEncoding::Rgb8 => PixelFormat::Rgb8,
                        },
                        frames,
                        next: start,
                        period,
                        next_due: None,
                    }),
                })
            })
            .collect()
    }
}

/// Frames in one robot's generated pool for a `width x height` camera: [`POOL_FRAMES`], fewer for a
/// camera larger than 224 x 224 so the pool's pixels stay within [`POOL_PIXEL_BYTES`], at least 1.
pub fn pool_frames(width: u32, height: u32) -> usize {
    let frame = (width as usize)
        .saturating_mul(height as usize)
        .saturating_mul(3)
        .max(1);
    (POOL_PIXEL_BYTES / frame).clamp(1, POOL_FRAMES)
}

/// A camera that plays a pool of frames already at the spec's size and encoding, one per period,
/// looped: the capture thread copies the bytes, nothing is encoded.
struct PoolSource {
    describe: String,
    width: u32,
    height: u32,
    format: PixelFormat,
    frames: Arc<[Arc<[u8]>]>,
    next: usize,
    period: Duration,
    next_due: Option<Instant>,
}

impl CameraSource for PoolSource {
    fn describe(&self) -> String {
        self.describe.clone()
    }

    fn next_frame(&mut self, frame: &mut RawFrame) -> Result<(), CameraError> {
        let now = Instant::now();
        let due = self.next_due.unwrap_or(now);
        if due > now {
            std::thread::sleep(due - now);
        }
        self.next_due = Some(due.max(now) + self.period);
        let Some(bytes) = self.frames.get(self.next % self.frames.len().max(1)) else {
            return Err(CameraError::Disconnected("empty frame pool".to_owned()));
        };
        self.next = self.next.wrapping_add(1);
        frame.width = self.width;
        frame.height = self.height;
        frame.format = self.format;
        frame.data.clear();
        frame.data.extend_from_slice(bytes);
        Ok(())
    }
}

/// Generated frame `f` of camera `camera` of robot `robot`: RGB8, `width x height`. A gradient whose
/// colours depend on the robot and camera, a block moving with the frame number, and a fine texture
/// from a hash of (robot, camera, frame, pixel), so every frame of every robot differs.
pub fn generated(width: u32, height: u32, robot: usize, camera: usize, f: usize) -> RawFrame {
    let (w, h) = (width as usize, height as usize);
    let seed = (robot as u64)
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add((camera as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F))
        .wrapping_add((f as u64).wrapping_mul(0x1656_67B1_9E37_79F9));
    let tint = [(seed >> 8) as u8, (seed >> 16) as u8, (seed >> 24) as u8];
    let block = (w / 4).max(1);
    let (bx, by) = ((f * 7 + robot) % w.max(1), (f * 5 + camera * 3) % h.max(1));
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let noise = splitmix(seed ^ ((y * w + x) as u64)) as u8 >> 3; // 0..31
            let inside = x >= bx && x < bx + block && y >= by && y < by + block;
            for (c, t) in tint.iter().enumerate() {
                let ramp = if c == 0 {
                    x * 255 / w.max(1)
                } else {
                    y * 255 / h.max(1)
                };
                let base = if inside { 255 - ramp } else { ramp };
                data.push((base as u8 / 2).wrapping_add(t / 4).wrapping_add(noise));
            }
        }
    }
    RawFrame {
        width,
        height,
        format: PixelFormat::Rgb8,
        data,
    }
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn encode(pre: &mut Preprocessor, raw: &RawFrame) -> Result<Arc<[u8]>, CameraError> {
    let mut out = EncodedFrame::empty();
    pre.apply(raw, &mut out)?;
    Ok(out.data.into())
}

/// The directory camera `name` reads: `dir/<name>/` when it exists, else `dir`.
fn camera_dir(dir: &Path, name: &str) -> PathBuf {
    let sub = dir.join(name);
    if sub.is_dir() { sub } else { dir.to_owned() }
}

/// Reads the first [`MAX_REPLAY_FRAMES`] frame files of camera `name`'s directory, resized and encoded
/// to `width x height`; files that do not decode are skipped.
fn load_replay(
    dir: &Path,
    name: &str,
    width: u32,
    height: u32,
    encoding: FrameEncoding,
    held_bytes: &mut usize,
) -> Result<Vec<Arc<[u8]>>, FramesError> {
    let from = camera_dir(dir, name);
    let refuse = |reason: String| FramesError::Replay {
        dir: dir.to_owned(),
        reason,
    };
    let is_frame = |p: &Path| {
        p.extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| ["png", "jpg", "jpeg"].contains(&e.to_ascii_lowercase().as_str()))
    };
    let mut files = abp_files::list_dir(&from, MAX_REPLAY_ENTRIES, is_frame)
        .map_err(|e| refuse(e.to_string()))?;
    let suffix = format!(".{name}");
    let named = |p: &PathBuf| {
        p.file_stem()
            .and_then(|s| s.to_str())
            .is_some_and(|s| s.ends_with(&suffix))
    };
    if files.iter().any(named) {
        files.retain(named);
    }
    if files.is_empty() {
        return Err(refuse(format!(
            "no .png, .jpg or .jpeg file in {} (camera `{name}`)",
            from.display()
        )));
    }
    files.sort();
    files.truncate(MAX_REPLAY_FRAMES);
    let mut pre = Preprocessor::new(width, height, encoding.output()).map_err(|cause| {
        FramesError::Encode {
            camera: name.to_owned(),
            cause,
        }
    })?;
    let mut frames = Vec::with_capacity(files.len());
    let mut first_bad: Option<String> = None;
    for path in &files {
        let bytes = abp_files::read_bounded(path, MAX_REPLAY_FILE_BYTES)
            .map_err(|e| refuse(e.to_string()))?;
        match decode(&bytes).and_then(|raw| encode(&mut pre, &raw)) {
            Ok(frame) => {
                *held_bytes = held_bytes.saturating_add(frame.len());
                if *held_bytes > MAX_REPLAY_POOL_BYTES {
                    return Err(refuse(format!(
                        "its frames at the spec's size take more than {} MiB; replay fewer or smaller ones",
                        MAX_REPLAY_POOL_BYTES >> 20
                    )));
                }
                frames.push(frame);
            }
            Err(e) => {
                first_bad.get_or_insert_with(|| format!("{}: {e}", path.display()));
            }
        }
    }
    if frames.is_empty() {
        return Err(refuse(format!(
            "none of its {} frame files for camera `{name}` decodes (first: {})",
            files.len(),
            first_bad.unwrap_or_default()
        )));
    }
    if let Some(bad) = first_bad {
        tracing::warn!(
            "--frames {}: {} of {} files for camera `{name}` skipped (first: {bad})",
            dir.display(),
            files.len() - frames.len(),
            files.len()
        );
    }
    Ok(frames)
}

/// One file as RGB8 pixels, its size checked from the header before it is decoded.
fn decode(bytes: &[u8]) -> Result<RawFrame, CameraError> {
    let corrupt = |e: &dyn std::fmt::Display| CameraError::Corrupt(e.to_string());
    let format = image::guess_format(bytes).map_err(|e| corrupt(&e))?;
    let reader = || image::ImageReader::with_format(std::io::Cursor::new(bytes), format);
    let (w, h) = reader().into_dimensions().map_err(|e| corrupt(&e))?;
    if w > MAX_REPLAY_SIDE || h > MAX_REPLAY_SIDE || w == 0 || h == 0 {
        return Err(corrupt(&format!(
            "{w}x{h} pixels, outside 1..={MAX_REPLAY_SIDE} a side"
        )));
    }
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_REPLAY_SIDE);
    limits.max_image_height = Some(MAX_REPLAY_SIDE);
    limits.max_alloc = Some(MAX_REPLAY_DECODE_BYTES);
    let mut reader = reader();
    reader.limits(limits);
    let img = reader.decode().map_err(|e| corrupt(&e))?.into_rgb8();
    Ok(RawFrame {
        width: img.width(),
        height: img.height(),
        format: PixelFormat::Rgb8,
        data: img.into_raw(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cams() -> Vec<(String, u32, u32)> {
        vec![("front".to_owned(), 96, 96), ("side".to_owned(), 96, 96)]
    }

    fn pool_of(sources: Vec<OpenedCamera>) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        for mut s in sources {
            let mut raw = RawFrame::empty();
            s.source.next_frame(&mut raw).unwrap();
            out.push(raw.data);
        }
        out
    }

    #[test]
    fn the_frames_argument_parses() {
        assert_eq!("generated".parse(), Ok(FramesArg::Generated));
        assert_eq!("/x/y".parse(), Ok(FramesArg::Replay("/x/y".into())));
        assert!("".parse::<FramesArg>().is_err());
    }

    #[test]
    fn generated_frames_are_spec_sized_jpegs_that_differ_per_robot_camera_and_frame() {
        let lib =
            FrameLibrary::prepare(&FramesArg::Generated, FrameEncoding::Jpeg, &cams()).unwrap();
        assert_eq!(lib.images_per_request(), 2);
        let period = Duration::from_millis(1);
        let a = pool_of(lib.sources_for(0, period).unwrap());
        let b = pool_of(lib.sources_for(1, period).unwrap());
        let again = pool_of(lib.sources_for(0, period).unwrap());
        assert_eq!(a, again, "deterministic");
        assert_ne!(a[0], a[1], "cameras differ");
        assert_ne!(a[0], b[0], "robots differ");
        for jpeg in a.iter().chain(&b) {
            let info = abp_proto::jpeg::verify_size(jpeg, 96, 96).unwrap();
            assert_eq!((info.width, info.height), (96, 96));
        }
        // Consecutive frames of one robot differ.
        let mut s = lib.sources_for(3, period).unwrap().remove(0).source;
        let mut seen = std::collections::BTreeSet::new();
        let mut raw = RawFrame::empty();
        for _ in 0..POOL_FRAMES {
            s.next_frame(&mut raw).unwrap();
            seen.insert(raw.data.clone());
        }
        assert_eq!(seen.len(), POOL_FRAMES);
    }

    #[test]
    fn large_cameras_get_fewer_pool_frames_never_none() {
        assert_eq!(pool_frames(96, 96), POOL_FRAMES);
        assert_eq!(pool_frames(224, 224), POOL_FRAMES);
        assert_eq!(pool_frames(448, 224), POOL_FRAMES / 2);
        assert_eq!(pool_frames(640, 480), 1);
        assert_eq!(pool_frames(4096, 4096), 1);
    }

    #[test]
    fn rgb8_frames_are_exactly_three_bytes_a_pixel() {
        let lib =
            FrameLibrary::prepare(&FramesArg::Generated, FrameEncoding::Rgb8, &cams()).unwrap();
        let a = pool_of(lib.sources_for(0, Duration::from_millis(1)).unwrap());
        assert_eq!(a[0].len(), 96 * 96 * 3);
    }
}
