//! A structural JPEG verifier: does a frame hold everything a decoder needs, or would a decoder have to
//! make pixels up?
//!
//! Decoders are lenient by design: given a frame cut short, without its end marker or with a broken
//! restart interval, they fill the missing blocks with grey and report success. A policy must never act
//! on such a frame, so both ends of the image path call [`verify`] (the client before passing a camera's
//! JPEG through, the server before decoding one). It walks the marker structure and, for Huffman-coded
//! sequential and progressive scans, the entropy-coded data itself, MCU by MCU (no pixels are
//! reconstructed), and refuses with a [`JpegError`] saying what is wrong:
//!
//! - SOI first; every segment's length within the data; exactly one frame header (SOF0, SOF1 or SOF2,
//!   8-bit) with a non-zero size; the quantisation and Huffman tables a scan uses defined before it
//!   (a motion-JPEG frame, APP0 `AVI1`, may leave out the standard Huffman tables, as decoders allow);
//! - each scan's entropy-coded data complete: every code and every extra bit present, each restart
//!   interval ending with its last MCU (nothing but the last byte's padding after it), RSTn markers in
//!   sequence (n cycling 0..7) and exactly `ceil(MCUs / R) - 1` of them for a restart interval `R`;
//! - a sequential frame codes every component exactly once; a progressive one codes every coefficient
//!   of every component, in order, down to full precision (so a file cut between two scans, EOI put
//!   back, is refused too); EOI last, with only `0x00`/`0xFF` padding after it.
//!
//! Progressive AC refinement scans need the non-zero coefficients of the scans before them, which are
//! tracked for components of up to [`MAX_TRACKED_BLOCKS`] blocks; a larger one's refinement scans are
//! checked for their markers and restart markers only, and [`JpegInfo::all_scans_walked`] says so.

mod entropy;
mod huffman;
mod standard_tables;

use entropy::{ScanComponent, ScanKind, WalkError, walk_interval};
use huffman::Huffman;

/// Marker prefix byte.
const MARKER: u8 = 0xFF;
/// Start of image.
const SOI: u8 = 0xD8;
/// End of image.
const EOI: u8 = 0xD9;
/// First restart marker, RST0 (RST0..RST7 are 0xD0..=0xD7).
const RST0: u8 = 0xD0;
/// Last restart marker, RST7.
const RST7: u8 = 0xD7;
/// Restart markers cycle through this many numbers.
const RESTART_CYCLE: u64 = 8;
/// Baseline DCT frame header.
const SOF0: u8 = 0xC0;
/// Extended sequential DCT frame header (Huffman).
const SOF1: u8 = 0xC1;
/// Progressive DCT frame header (Huffman).
const SOF2: u8 = 0xC2;
/// Define Huffman tables.
const DHT: u8 = 0xC4;
/// Define arithmetic coding conditioning (arithmetic coding is not supported).
const DAC: u8 = 0xCC;
/// Start of scan.
const SOS: u8 = 0xDA;
/// Define quantisation tables.
const DQT: u8 = 0xDB;
/// Define number of lines (a frame whose height comes after the scan; not supported).
const DNL: u8 = 0xDC;
/// Define restart interval.
const DRI: u8 = 0xDD;
/// Comment.
const COM: u8 = 0xFE;
/// Application segment 0 (JFIF, or `AVI1` in a motion-JPEG frame).
const APP0: u8 = 0xE0;
/// What an APP0 segment of a motion-JPEG frame starts with.
const AVI1: &[u8] = b"AVI1\0";
/// Table slots per kind (quantisation, DC Huffman, AC Huffman).
const TABLE_SLOTS: usize = 4;
/// Components a frame may have.
const MAX_COMPONENTS: usize = 4;
/// Most blocks of all components in one interleaved MCU (T.81 B.2.3).
const MAX_BLOCKS_PER_MCU: u32 = 10;
/// Most scans a frame may have (a progressive file has about ten).
pub const MAX_SCANS: u32 = 256;
/// Sample precision supported, bits.
const PRECISION_BITS: u8 = 8;
/// Pixels along a block side.
const BLOCK_PX: u64 = 8;
/// A coefficient no scan has coded yet (progressive frames).
const NOT_CODED: u8 = u8::MAX;
/// Most blocks of one component whose non-zero coefficients are tracked for progressive AC
/// refinement scans (those of a 4096 x 4096 frame: 2 MiB); refinement scans of larger components are
/// checked for their markers only.
pub const MAX_TRACKED_BLOCKS: u64 = 4096 * 4096 / 64;

/// What a verified JPEG is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JpegInfo {
    /// Width in pixels, from the frame header.
    pub width: u32,
    /// Height in pixels, from the frame header.
    pub height: u32,
    /// Progressive (SOF2) rather than sequential (SOF0/SOF1).
    pub progressive: bool,
    /// Colour components (1 grey, 3 YCbCr).
    pub components: u8,
    /// MCUs per restart interval (DRI), 0 without restarts (of the last scan for a progressive file).
    pub restart_interval: u16,
    /// Scans in the file.
    pub scans: u32,
    /// Whether the entropy-coded data of every scan was walked MCU by MCU (false only for a progressive
    /// file with AC refinement scans of a component over [`MAX_TRACKED_BLOCKS`] blocks).
    pub all_scans_walked: bool,
}

/// Why a JPEG is refused: each names what is wrong and where (byte offsets from the start).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum JpegError {
    /// The data does not start with the SOI marker `FF D8`.
    #[error("not a JPEG: no SOI marker (FF D8) at the start")]
    NoSoi,
    /// The data ends inside a segment or a scan: the frame was cut.
    #[error("truncated: the data ends at byte {offset} inside {what}")]
    Truncated {
        /// Where the data ends (its length).
        offset: usize,
        /// What was being read.
        what: &'static str,
    },
    /// The data ends after its last complete segment or scan without the EOI marker `FF D9`.
    #[error("no EOI marker (FF D9): the data ends at byte {offset}")]
    NoEoi {
        /// Where the data ends (its length).
        offset: usize,
    },
    /// Bytes other than `0x00`/`0xFF` padding follow the EOI marker.
    #[error("{len} bytes of data after the EOI marker at byte {offset}")]
    TrailingData {
        /// Where the trailing bytes start.
        offset: usize,
        /// How many bytes follow EOI.
        len: usize,
    },
    /// Something other than a marker where one must be, or a marker that has no place there.
    #[error("bad marker at byte {offset}: {why}")]
    BadMarker {
        /// Where it is.
        offset: usize,
        /// What is wrong.
        why: String,
    },
    /// A segment whose content is invalid.
    #[error("bad {segment} segment at byte {offset}: {why}")]
    BadSegment {
        /// The segment's name (`SOF`, `SOS`, `DHT`, `DQT`, `DRI`).
        segment: &'static str,
        /// Where its marker is.
        offset: usize,
        /// What is wrong.
        why: String,
    },
    /// A frame type other than 8-bit baseline, extended sequential or progressive Huffman coding.
    #[error(
        "unsupported frame type at byte {offset}: marker FF {marker:02X} (only SOF0, SOF1 and SOF2 with 8-bit samples)"
    )]
    UnsupportedFrame {
        /// Where the marker is.
        offset: usize,
        /// The marker's second byte.
        marker: u8,
    },
    /// A second frame header (the file holds more than one image).
    #[error("a second frame header at byte {offset}")]
    SecondFrame {
        /// Where it is.
        offset: usize,
    },
    /// A scan before any frame header.
    #[error("a scan at byte {offset} before any frame header")]
    NoFrame {
        /// Where the scan is.
        offset: usize,
    },
    /// A scan uses a table no segment before it defined.
    #[error("the scan at byte {offset} uses {table}, which no segment before it defines")]
    MissingTable {
        /// Where the scan is.
        offset: usize,
        /// Which table (`quantisation table 1`, `DC Huffman table 0`, ...).
        table: String,
    },
    /// EOI without any scan.
    #[error("no scan before the EOI marker at byte {offset}")]
    NoScan {
        /// Where EOI is.
        offset: usize,
    },
    /// A sequential frame whose scans do not code this component (or code it twice).
    #[error("component {component} is coded by {scans} scans, a sequential frame needs exactly 1")]
    ComponentScans {
        /// The component's identifier.
        component: u8,
        /// How many scans code it.
        scans: u32,
    },
    /// A progressive scan out of order: a band coded twice, a refinement that does not follow the
    /// scan before it, or AC coefficients before their DC.
    #[error("the progressive scan at byte {offset} {why}")]
    Progression {
        /// Where the scan header is.
        offset: usize,
        /// What is out of order.
        why: String,
    },
    /// A progressive frame that ends before some coefficient is coded to full precision: what a
    /// decoder would show blurred (the scans after it are missing).
    #[error(
        "component {component}'s coefficient {coefficient} is never coded to full precision: the progression stops early"
    )]
    IncompleteProgression {
        /// The component's identifier.
        component: u8,
        /// The coefficient (zig-zag index, 0 = DC).
        coefficient: u8,
    },
    /// A restart marker out of sequence.
    #[error(
        "restart marker out of order at byte {offset}: expected RST{expected}, found RST{found}"
    )]
    BadRestart {
        /// Where it is.
        offset: usize,
        /// The number due (0..=7).
        expected: u8,
        /// The number found.
        found: u8,
    },
    /// A scan with more or fewer restart markers than its MCUs and the restart interval call for.
    #[error(
        "scan {scan} has {found} restart markers, {mcus} MCUs in intervals of {interval} need {expected}"
    )]
    RestartCount {
        /// The scan (1 for the first).
        scan: u32,
        /// The restart interval in MCUs (0: none).
        interval: u16,
        /// MCUs of the scan.
        mcus: u64,
        /// Restart markers needed: `ceil(mcus / interval) - 1`, 0 without an interval.
        expected: u64,
        /// Restart markers found.
        found: u64,
    },
    /// A scan's entropy-coded data ends before its last MCU: what a lenient decoder fills with grey.
    #[error("scan {scan} has entropy-coded data for {complete} of its {mcus} MCUs")]
    MissingEntropyData {
        /// The scan (1 for the first).
        scan: u32,
        /// MCUs that are complete.
        complete: u64,
        /// MCUs the scan needs.
        mcus: u64,
    },
    /// A restart interval's entropy-coded data goes on past its last MCU.
    #[error("scan {scan} has entropy-coded data past MCU {mcu}, where its interval ends")]
    ExtraEntropyData {
        /// The scan (1 for the first).
        scan: u32,
        /// The MCU (counted from 0) after which only padding may follow.
        mcu: u64,
    },
    /// A Huffman code no table has, or a value out of range.
    #[error("scan {scan} has an invalid Huffman code in MCU {mcu}")]
    BadCode {
        /// The scan (1 for the first).
        scan: u32,
        /// The MCU (counted from 0).
        mcu: u64,
    },
    /// The frame header's size is not the one expected ([`verify_size`]).
    #[error("the frame is {width}x{height}, expected {expected_width}x{expected_height}")]
    WrongSize {
        /// Width in the frame header.
        width: u32,
        /// Height in the frame header.
        height: u32,
        /// Width expected.
        expected_width: u32,
        /// Height expected.
        expected_height: u32,
    },
}

/// Verifies that `data` is one complete JPEG.
///
/// The work is proportional to the data's length, except that a progressive AC scan's end-of-band runs
/// cover blocks without bytes: up to the frame's block count, which [`verify_size`] bounds.
///
/// # Errors
/// The first [`JpegError`] found, in file order.
pub fn verify(data: &[u8]) -> Result<JpegInfo, JpegError> {
    Verifier::new(data, None).run()
}

/// Verifies that `data` is one complete JPEG of `width x height`; a frame header of another size is
/// refused before any entropy-coded data is walked, so the work is bounded by the expected size.
///
/// # Errors
/// [`JpegError::WrongSize`] for another size, otherwise as [`verify`].
pub fn verify_size(data: &[u8], width: u32, height: u32) -> Result<JpegInfo, JpegError> {
    Verifier::new(data, Some((width, height))).run()
}

/// One component of the frame header.
#[derive(Debug, Clone, Copy)]
struct Component {
    id: u8,
    h: u8,
    v: u8,
    quant: u8,
    /// Scans that coded it so far.
    scans: u32,
}

/// The frame header.
#[derive(Debug, Clone)]
struct Frame {
    width: u16,
    height: u16,
    progressive: bool,
    components: Vec<Component>,
    h_max: u8,
    v_max: u8,
}

impl Frame {
    /// MCUs of an interleaved scan.
    fn interleaved_mcus(&self) -> u64 {
        let across = u64::from(self.width).div_ceil(BLOCK_PX * u64::from(self.h_max));
        let down = u64::from(self.height).div_ceil(BLOCK_PX * u64::from(self.v_max));
        across * down
    }

    /// Blocks of one component, the MCUs of a scan that codes it alone.
    fn component_blocks(&self, c: &Component) -> u64 {
        let width = (u64::from(self.width) * u64::from(c.h)).div_ceil(u64::from(self.h_max));
        let height = (u64::from(self.height) * u64::from(c.v)).div_ceil(u64::from(self.v_max));
        width.div_ceil(BLOCK_PX) * height.div_ceil(BLOCK_PX)
    }
}

/// Where the entropy-coded data of one restart interval ends.
enum Boundary {
    /// A restart marker `RSTn` at this offset (its `FF`, after any fill bytes).
    Restart { marker_at: usize, n: u8 },
    /// Another marker, at this offset: the scan ends.
    Marker { marker_at: usize },
    /// The data ends.
    End,
}

/// Finds the end of the interval that starts at `from`; returns the end of its data and the boundary.
fn next_boundary(data: &[u8], from: usize) -> (usize, Boundary) {
    let mut i = from;
    while let Some(found) = data
        .get(i..)
        .and_then(|rest| rest.iter().position(|&b| b == MARKER))
    {
        let ff = i + found;
        let mut next = ff + 1;
        while data.get(next) == Some(&MARKER) {
            next += 1; // fill bytes before a marker
        }
        match data.get(next) {
            None => return (ff, Boundary::End),
            Some(0x00) if next == ff + 1 => i = next + 1, // a stuffed data byte 0xFF
            Some(&m @ RST0..=RST7) => {
                return (
                    ff,
                    Boundary::Restart {
                        marker_at: next - 1,
                        n: m - RST0,
                    },
                );
            }
            Some(_) => {
                return (
                    ff,
                    Boundary::Marker {
                        marker_at: next - 1,
                    },
                );
            }
        }
    }
    (data.len(), Boundary::End)
}

/// The state of one verification.
struct Verifier<'a> {
    data: &'a [u8],
    expected_size: Option<(u32, u32)>,
    frame: Option<Frame>,
    quant: [bool; TABLE_SLOTS],
    dc: [Option<Huffman>; TABLE_SLOTS],
    ac: [Option<Huffman>; TABLE_SLOTS],
    restart_interval: u16,
    scans: u32,
    all_scans_walked: bool,
    /// An APP0 segment says `AVI1`: a motion-JPEG frame, which may leave out the standard tables.
    motion_jpeg: bool,
    /// Per frame component, a bit per coefficient of each block: non-zero after the AC scans so far.
    nonzero: [Option<Vec<u64>>; MAX_COMPONENTS],
    /// Per frame component and coefficient, the successive-approximation bit (Al) coded down to so far,
    /// [`NOT_CODED`] before its first scan (progressive frames).
    precision: [[u8; 64]; MAX_COMPONENTS],
}

/// One segment: its marker's offset and its body (after the length).
struct Segment<'a> {
    at: usize,
    body: &'a [u8],
}

impl<'a> Verifier<'a> {
    fn new(data: &'a [u8], expected_size: Option<(u32, u32)>) -> Self {
        Self {
            data,
            expected_size,
            frame: None,
            quant: [false; TABLE_SLOTS],
            dc: Default::default(),
            ac: Default::default(),
            restart_interval: 0,
            scans: 0,
            all_scans_walked: true,
            motion_jpeg: false,
            nonzero: Default::default(),
            precision: [[NOT_CODED; 64]; MAX_COMPONENTS],
        }
    }

    fn run(mut self) -> Result<JpegInfo, JpegError> {
        let data = self.data;
        if data.get(..2) != Some(&[MARKER, SOI]) {
            return Err(JpegError::NoSoi);
        }
        let mut pos = 2;
        loop {
            let Some(&byte) = data.get(pos) else {
                return Err(JpegError::NoEoi { offset: data.len() });
            };
            if byte != MARKER {
                return Err(JpegError::BadMarker {
                    offset: pos,
                    why: format!("expected a marker, found byte {byte:02X}"),
                });
            }
            let mut m = pos + 1;
            while data.get(m) == Some(&MARKER) {
                m += 1; // fill bytes
            }
            let Some(&marker) = data.get(m) else {
                return Err(JpegError::Truncated {
                    offset: data.len(),
                    what: "a marker",
                });
            };
            let at = m - 1;
            pos = m + 1;
            match marker {
                EOI => return self.finish(at, pos),
                SOI => return Err(bad_marker(at, "a second SOI marker")),
                RST0..=RST7 => return Err(bad_marker(at, "a restart marker outside a scan")),
                0x00..=0xBF | 0xC8 | 0xF0..=0xFD => {
                    return Err(JpegError::BadMarker {
                        offset: at,
                        why: format!("marker FF {marker:02X} has no place in a JPEG image"),
                    });
                }
                _ => {}
            }
            let segment = self.segment(at, marker)?;
            pos = at + 2 + 2 + segment.body.len();
            match marker {
                SOF0 | SOF1 | SOF2 => self.frame_header(&segment, marker == SOF2)?,
                0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF | DAC | DNL => {
                    return Err(JpegError::UnsupportedFrame { offset: at, marker });
                }
                DHT => self.huffman_tables(&segment)?,
                DQT => self.quant_tables(&segment)?,
                DRI => self.restart(&segment)?,
                SOS => pos = self.scan(&segment, pos)?,
                APP0 if segment.body.starts_with(AVI1) => self.motion_jpeg = true,
                // APPn and COM: metadata, skipped.
                0xE0..=0xEF | COM => {}
                _ => return Err(bad_marker(at, "an unknown marker")),
            }
        }
    }

    /// The segment whose marker is at `at`, its length checked against the data.
    fn segment(&self, at: usize, marker: u8) -> Result<Segment<'a>, JpegError> {
        let what = segment_name(marker);
        let data = self.data;
        let len_at = at + 2;
        let Some(len) = data.get(len_at..len_at + 2) else {
            return Err(JpegError::Truncated {
                offset: data.len(),
                what,
            });
        };
        let len = usize::from(u16::from_be_bytes([len[0], len[1]]));
        if len < 2 {
            return Err(JpegError::BadSegment {
                segment: what,
                offset: at,
                why: format!("length {len} is below its own 2 bytes"),
            });
        }
        let Some(body) = data.get(len_at + 2..len_at + len) else {
            return Err(JpegError::Truncated {
                offset: data.len(),
                what,
            });
        };
        Ok(Segment { at, body })
    }

    fn frame_header(&mut self, s: &Segment<'_>, progressive: bool) -> Result<(), JpegError> {
        let bad = |why: String| JpegError::BadSegment {
            segment: "SOF",
            offset: s.at,
            why,
        };
        if self.frame.is_some() {
            return Err(JpegError::SecondFrame { offset: s.at });
        }
        let b = s.body;
        if b.len() < 6 {
            return Err(bad(format!("{} bytes, at least 6 needed", b.len())));
        }
        if b[0] != PRECISION_BITS {
            return Err(JpegError::UnsupportedFrame {
                offset: s.at,
                marker: if progressive { SOF2 } else { SOF1 },
            });
        }
        let height = u16::from_be_bytes([b[1], b[2]]);
        let width = u16::from_be_bytes([b[3], b[4]]);
        let count = usize::from(b[5]);
        if width == 0 || height == 0 {
            return Err(bad(format!(
                "size {width}x{height} (a height defined later by DNL is not supported)"
            )));
        }
        if count == 0 || count > MAX_COMPONENTS {
            return Err(bad(format!(
                "{count} components, 1..={MAX_COMPONENTS} allowed"
            )));
        }
        if b.len() != 6 + 3 * count {
            return Err(bad(format!(
                "{} bytes for {count} components, {} expected",
                b.len(),
                6 + 3 * count
            )));
        }
        let mut components = Vec::with_capacity(count);
        for c in b[6..].chunks_exact(3) {
            let (id, h, v, quant) = (c[0], c[1] >> 4, c[1] & 0x0F, c[2]);
            if !(1..=4).contains(&h) || !(1..=4).contains(&v) {
                return Err(bad(format!(
                    "component {id} has sampling factors {h}x{v}, 1..=4 allowed"
                )));
            }
            if usize::from(quant) >= TABLE_SLOTS {
                return Err(bad(format!(
                    "component {id} uses quantisation table {quant}"
                )));
            }
            if components.iter().any(|o: &Component| o.id == id) {
                return Err(bad(format!("component {id} appears twice")));
            }
            components.push(Component {
                id,
                h,
                v,
                quant,
                scans: 0,
            });
        }
        if let Some((w, h)) = self.expected_size
            && (u32::from(width), u32::from(height)) != (w, h)
        {
            return Err(JpegError::WrongSize {
                width: u32::from(width),
                height: u32::from(height),
                expected_width: w,
                expected_height: h,
            });
        }
        let h_max = components.iter().map(|c| c.h).max().unwrap_or(1);
        let v_max = components.iter().map(|c| c.v).max().unwrap_or(1);
        self.frame = Some(Frame {
            width,
            height,
            progressive,
            components,
            h_max,
            v_max,
        });
        Ok(())
    }

    fn huffman_tables(&mut self, s: &Segment<'_>) -> Result<(), JpegError> {
        let bad = |why: String| JpegError::BadSegment {
            segment: "DHT",
            offset: s.at,
            why,
        };
        let mut rest = s.body;
        if rest.is_empty() {
            return Err(bad("no table".to_owned()));
        }
        while !rest.is_empty() {
            let Some((&spec, after)) = rest.split_first() else {
                break;
            };
            let (class, slot) = (spec >> 4, usize::from(spec & 0x0F));
            if class > 1 || slot >= TABLE_SLOTS {
                return Err(bad(format!("table class {class} slot {slot}")));
            }
            let Some(counts) = after.get(..16) else {
                return Err(bad("code counts cut short".to_owned()));
            };
            let mut lengths = [0u8; 16];
            lengths.copy_from_slice(counts);
            let total: usize = lengths.iter().map(|&c| usize::from(c)).sum();
            let Some(values) = after.get(16..16 + total) else {
                return Err(bad(format!("{total} values announced, fewer present")));
            };
            let table = Huffman::new(&lengths, values).map_err(|why| bad(why.to_owned()))?;
            if class == 0 {
                self.dc[slot] = Some(table);
            } else {
                self.ac[slot] = Some(table);
            }
            rest = &after[16 + total..];
        }
        Ok(())
    }

    fn quant_tables(&mut self, s: &Segment<'_>) -> Result<(), JpegError> {
        let bad = |why: String| JpegError::BadSegment {
            segment: "DQT",
            offset: s.at,
            why,
        };
        let mut rest = s.body;
        if rest.is_empty() {
            return Err(bad("no table".to_owned()));
        }
        while let Some((&spec, after)) = rest.split_first() {
            let (precision, slot) = (spec >> 4, usize::from(spec & 0x0F));
            if precision > 1 || slot >= TABLE_SLOTS {
                return Err(bad(format!("table precision {precision} slot {slot}")));
            }
            let len = 64 * (1 + usize::from(precision));
            let Some(table) = after.get(..len) else {
                return Err(bad(format!("table {slot} cut short")));
            };
            if table.iter().all(|&q| q == 0) {
                return Err(bad(format!("table {slot} is all zeros")));
            }
            self.quant[slot] = true;
            rest = &after[len..];
        }
        Ok(())
    }

    fn restart(&mut self, s: &Segment<'_>) -> Result<(), JpegError> {
        let [hi, lo] = s.body else {
            return Err(JpegError::BadSegment {
                segment: "DRI",
                offset: s.at,
                why: format!("{} bytes, 2 expected", s.body.len()),
            });
        };
        self.restart_interval = u16::from_be_bytes([*hi, *lo]);
        Ok(())
    }

    /// Checks the scan header `s` and the entropy-coded data from `start`; returns where the marker
    /// after the scan is.
    fn scan(&mut self, s: &Segment<'_>, start: usize) -> Result<usize, JpegError> {
        let bad = |why: String| JpegError::BadSegment {
            segment: "SOS",
            offset: s.at,
            why,
        };
        if self.frame.is_none() {
            return Err(JpegError::NoFrame { offset: s.at });
        }
        if self.motion_jpeg {
            self.fill_standard_tables();
        }
        let Some(frame) = self.frame.as_ref() else {
            return Err(JpegError::NoFrame { offset: s.at });
        };
        self.scans += 1;
        if self.scans > MAX_SCANS {
            return Err(bad(format!("more than {MAX_SCANS} scans")));
        }
        let scan_no = self.scans;
        let b = s.body;
        let count = usize::from(b.first().copied().unwrap_or(0));
        if count == 0 || count > frame.components.len() || b.len() != 4 + 2 * count {
            return Err(bad(format!(
                "{} bytes for {count} components (1..={} allowed)",
                b.len(),
                frame.components.len()
            )));
        }
        let (ss, se, ah, al) = (
            u32::from(b[1 + 2 * count]),
            u32::from(b[2 + 2 * count]),
            b[3 + 2 * count] >> 4,
            b[3 + 2 * count] & 0x0F,
        );
        let kind = if frame.progressive {
            let valid = ss <= se && se <= 63 && (ss == 0) == (se == 0) && (ss == 0 || count == 1);
            if !valid || ah > 13 || al > 13 {
                return Err(bad(format!(
                    "progressive band {ss}..={se}, approximation {ah}/{al} for {count} components"
                )));
            }
            match (ss, ah) {
                (0, 0) => Some(ScanKind::DcFirst),
                (0, _) => Some(ScanKind::DcRefine),
                (_, 0) => Some(ScanKind::AcFirst { start: ss, end: se }),
                _ => Some(ScanKind::AcRefine { start: ss, end: se }),
            }
        } else {
            if (ss, se, ah, al) != (0, 63, 0, 0) {
                return Err(bad(format!(
                    "a sequential scan must code coefficients 0..=63 at full precision, not {ss}..={se} ({ah}/{al})"
                )));
            }
            Some(ScanKind::Sequential)
        };
        let needs_dc = ss == 0 && ah == 0;
        let needs_ac = se > 0;
        let mut members: Vec<(usize, u8, u8)> = Vec::with_capacity(count);
        for sel in b[1..1 + 2 * count].chunks_exact(2) {
            let (id, dc, ac) = (sel[0], sel[1] >> 4, sel[1] & 0x0F);
            let Some(index) = frame.components.iter().position(|c| c.id == id) else {
                return Err(bad(format!("component {id} is not in the frame")));
            };
            if members.last().is_some_and(|&(last, _, _)| index <= last) {
                return Err(bad(format!(
                    "component {id} is repeated or out of frame order"
                )));
            }
            let quant = frame.components[index].quant;
            if !self.quant[usize::from(quant)] {
                return Err(JpegError::MissingTable {
                    offset: s.at,
                    table: format!("quantisation table {quant}"),
                });
            }
            for (needed, slot, tables, name) in [
                (needs_dc, dc, &self.dc, "DC"),
                (needs_ac, ac, &self.ac, "AC"),
            ] {
                if needed && tables.get(usize::from(slot)).is_none_or(Option::is_none) {
                    return Err(JpegError::MissingTable {
                        offset: s.at,
                        table: format!("{name} Huffman table {slot}"),
                    });
                }
            }
            members.push((index, dc, ac));
        }
        if frame.progressive {
            self.progression(s.at, &members, (ss, se, ah, al))?;
        }
        let Some(frame) = self.frame.as_ref() else {
            return Err(JpegError::NoFrame { offset: s.at });
        };
        let interleaved = count > 1;
        let mcus = if interleaved {
            frame.interleaved_mcus()
        } else {
            frame.component_blocks(&frame.components[members[0].0])
        };
        let blocks_per_mcu: u32 = members
            .iter()
            .map(|&(i, _, _)| {
                let c = &frame.components[i];
                if interleaved {
                    u32::from(c.h) * u32::from(c.v)
                } else {
                    1
                }
            })
            .sum();
        if blocks_per_mcu > MAX_BLOCKS_PER_MCU {
            return Err(bad(format!(
                "{blocks_per_mcu} blocks per MCU, at most {MAX_BLOCKS_PER_MCU}"
            )));
        }
        let components: Vec<ScanComponent<'_>> = members
            .iter()
            .map(|&(i, dc, ac)| {
                let c = &frame.components[i];
                ScanComponent {
                    blocks: if interleaved {
                        u32::from(c.h) * u32::from(c.v)
                    } else {
                        1
                    },
                    dc: if needs_dc {
                        self.dc[usize::from(dc)].as_ref()
                    } else {
                        None
                    },
                    ac: if needs_ac {
                        self.ac[usize::from(ac)].as_ref()
                    } else {
                        None
                    },
                }
            })
            .collect();
        let interval = self.restart_interval;
        // A progressive AC scan codes one component, one block per MCU: its non-zero map.
        let mut kind = kind;
        let mut nonzero = None;
        if matches!(
            kind,
            Some(ScanKind::AcFirst { .. } | ScanKind::AcRefine { .. })
        ) {
            let slot = &mut self.nonzero[members[0].0];
            if slot.is_none() && mcus <= MAX_TRACKED_BLOCKS {
                // Lossless: at most MAX_TRACKED_BLOCKS.
                *slot = Some(vec![0; mcus as usize]);
            }
            nonzero = slot.as_deref_mut();
            if nonzero.is_none() && matches!(kind, Some(ScanKind::AcRefine { .. })) {
                kind = None; // too large to track: markers only
            }
        }
        let mut walk = ScanWalk {
            data: self.data,
            start,
            scan: scan_no,
            mcus,
            interval,
            kind,
            components: &components,
            nonzero,
        };
        let end = walk.run()?;
        if kind.is_none() {
            self.all_scans_walked = false;
        }
        if let Some(frame) = self.frame.as_mut() {
            for &(i, _, _) in &members {
                frame.components[i].scans += 1;
            }
        }
        Ok(end)
    }

    /// Checks that a progressive scan of `members` codes its band `ss..=se` in order (T.81 G.1.1.1):
    /// a first scan (`ah` 0) of coefficients not coded before, a refinement one bit below the scan
    /// before it, AC only after DC; records what it codes.
    fn progression(
        &mut self,
        at: usize,
        members: &[(usize, u8, u8)],
        (ss, se, ah, al): (u32, u32, u8, u8),
    ) -> Result<(), JpegError> {
        let out_of_order = |why: String| JpegError::Progression { offset: at, why };
        for &(i, _, _) in members {
            let coded = &mut self.precision[i];
            if ss > 0 && coded[0] == NOT_CODED {
                return Err(out_of_order(
                    "codes AC coefficients before the component's DC".to_owned(),
                ));
            }
            for k in ss..=se {
                let k = k as usize; // at most 63
                let before = coded[k];
                let fits = if ah == 0 {
                    before == NOT_CODED
                } else {
                    before == ah && al + 1 == ah
                };
                if !fits {
                    return Err(out_of_order(format!(
                        "codes coefficient {k} at bits {ah}/{al} after it was coded down to bit {}",
                        if before == NOT_CODED {
                            "none".to_owned()
                        } else {
                            before.to_string()
                        }
                    )));
                }
                coded[k] = al;
            }
        }
        Ok(())
    }

    /// Gives table slots 0 and 1 that no DHT segment defined the standard tables (T.81 K.3), as
    /// decoders do for a motion-JPEG frame.
    fn fill_standard_tables(&mut self) {
        use standard_tables::{AC_CHROMINANCE, AC_LUMINANCE, DC_CHROMINANCE, DC_LUMINANCE};
        for (slots, tables) in [
            (&mut self.dc, [DC_LUMINANCE, DC_CHROMINANCE]),
            (&mut self.ac, [AC_LUMINANCE, AC_CHROMINANCE]),
        ] {
            for (slot, table) in slots.iter_mut().zip(tables) {
                if slot.is_none() {
                    *slot = Huffman::new(&table.counts, table.values).ok();
                }
            }
        }
    }

    fn finish(self, at: usize, after: usize) -> Result<JpegInfo, JpegError> {
        let Some(frame) = self.frame.as_ref().filter(|_| self.scans > 0) else {
            return Err(JpegError::NoScan { offset: at });
        };
        if frame.progressive {
            for (c, coded) in frame.components.iter().zip(&self.precision) {
                if let Some(k) = coded.iter().position(|&al| al != 0) {
                    return Err(JpegError::IncompleteProgression {
                        component: c.id,
                        // At most 63.
                        coefficient: k as u8,
                    });
                }
            }
        } else if let Some(c) = frame.components.iter().find(|c| c.scans != 1) {
            return Err(JpegError::ComponentScans {
                component: c.id,
                scans: c.scans,
            });
        }
        let rest = self.data.get(after..).unwrap_or_default();
        if rest.iter().any(|&b| b != 0x00 && b != MARKER) {
            return Err(JpegError::TrailingData {
                offset: after,
                len: rest.len(),
            });
        }
        Ok(JpegInfo {
            width: u32::from(frame.width),
            height: u32::from(frame.height),
            progressive: frame.progressive,
            // At most MAX_COMPONENTS.
            components: frame.components.len() as u8,
            restart_interval: self.restart_interval,
            scans: self.scans,
            all_scans_walked: self.all_scans_walked,
        })
    }
}

/// The entropy-coded data of one scan and what it must hold.
struct ScanWalk<'a, 't> {
    data: &'a [u8],
    start: usize,
    scan: u32,
    mcus: u64,
    interval: u16,
    /// `None`: check the markers only.
    kind: Option<ScanKind>,
    components: &'a [ScanComponent<'t>],
    /// The scanned component's non-zero map, for a progressive AC scan.
    nonzero: Option<&'a mut [u64]>,
}

impl ScanWalk<'_, '_> {
    /// Checks the restart markers, then walks each interval; returns the offset of the marker after
    /// the scan.
    fn run(&mut self) -> Result<usize, JpegError> {
        // Pass 1: the restart markers, in order, and where the scan ends.
        let mut found: u64 = 0;
        let mut from = self.start;
        let scan_end = loop {
            match next_boundary(self.data, from) {
                (_, Boundary::Restart { marker_at, n }) => {
                    let expected = (found % RESTART_CYCLE) as u8;
                    if n != expected {
                        return Err(JpegError::BadRestart {
                            offset: marker_at,
                            expected,
                            found: n,
                        });
                    }
                    found += 1;
                    from = marker_at + 2;
                }
                (_, Boundary::Marker { marker_at }) => break Some(marker_at),
                (_, Boundary::End) => break None,
            }
        };
        let Some(scan_end) = scan_end else {
            // Cut inside the scan, or complete but without EOI: only a full walk tells them apart.
            return Err(match self.walk() {
                Ok(()) => JpegError::NoEoi {
                    offset: self.data.len(),
                },
                Err(_) => JpegError::Truncated {
                    offset: self.data.len(),
                    what: "entropy-coded data",
                },
            });
        };
        let expected = match self.interval {
            0 => 0,
            r => self.mcus.div_ceil(u64::from(r)) - 1,
        };
        if found != expected {
            return Err(JpegError::RestartCount {
                scan: self.scan,
                interval: self.interval,
                mcus: self.mcus,
                expected,
                found,
            });
        }
        self.walk()?;
        Ok(scan_end)
    }

    /// Pass 2: each interval's MCUs from its own bytes.
    fn walk(&mut self) -> Result<(), JpegError> {
        let Some(kind) = self.kind else {
            return Ok(());
        };
        let per_interval = match self.interval {
            0 => self.mcus,
            r => u64::from(r),
        };
        let mut done: u64 = 0;
        let mut from = self.start;
        while done < self.mcus {
            let (data_end, boundary) = next_boundary(self.data, from);
            let n = per_interval.min(self.mcus - done);
            let bytes = self.data.get(from..data_end).unwrap_or_default();
            let nonzero = self.nonzero.as_deref_mut();
            walk_interval(bytes, kind, self.components, done, n, nonzero).map_err(|e| match e {
                WalkError::Short { mcu } => JpegError::MissingEntropyData {
                    scan: self.scan,
                    complete: mcu,
                    mcus: self.mcus,
                },
                WalkError::BadCode { mcu } => JpegError::BadCode {
                    scan: self.scan,
                    mcu,
                },
                WalkError::Long { mcu } => JpegError::ExtraEntropyData {
                    scan: self.scan,
                    mcu,
                },
            })?;
            done += n;
            match boundary {
                Boundary::Restart { marker_at, .. } => from = marker_at + 2,
                Boundary::Marker { .. } | Boundary::End => {
                    if done < self.mcus {
                        return Err(JpegError::MissingEntropyData {
                            scan: self.scan,
                            complete: done,
                            mcus: self.mcus,
                        });
                    }
                }
            }
        }
        Ok(())
    }
}

fn bad_marker(offset: usize, why: &str) -> JpegError {
    JpegError::BadMarker {
        offset,
        why: why.to_owned(),
    }
}

/// The name of the segment a marker opens, for messages.
fn segment_name(marker: u8) -> &'static str {
    match marker {
        SOF0 | SOF1 | SOF2 => "a frame header (SOF)",
        DHT => "a Huffman table segment (DHT)",
        DQT => "a quantisation table segment (DQT)",
        DRI => "a restart interval segment (DRI)",
        SOS => "a scan header (SOS)",
        0xE0..=0xEF => "an application segment (APPn)",
        COM => "a comment segment (COM)",
        _ => "a segment",
    }
}

#[cfg(test)]
mod tests;
