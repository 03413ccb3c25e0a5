//! Broken JPEGs for the image-path tests, made from files of the `image` crate's encoder (4:4:4,
//! standard Huffman tables): cut at a fraction, without EOI, cut with EOI put back, given a bogus
//! restart interval, and a valid file with restart markers assembled from separately encoded 8-row
//! strips (each strip starts with zero DC predictions, exactly as a restart interval does), then
//! broken by numbering a marker out of order.
#![allow(dead_code)] // each test binary uses its own subset
#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use image::ImageEncoder;
use image::codecs::jpeg::JpegEncoder;

/// Marker bytes used here.
const MARKER: u8 = 0xFF;
const SOF0: u8 = 0xC0;
const SOS: u8 = 0xDA;
const DRI: u8 = 0xDD;
const EOI: u8 = 0xD9;
const RST0: u8 = 0xD0;

/// An RGB8 JPEG of `width x height` at `quality`.
pub fn encode(rgb: &[u8], width: u32, height: u32, quality: u8) -> Vec<u8> {
    let mut out = Vec::new();
    JpegEncoder::new_with_quality(&mut out, quality)
        .write_image(rgb, width, height, image::ExtendedColorType::Rgb8)
        .unwrap();
    out
}

/// The segments of an encoder's file up to its scan header: (marker offset, marker, total length).
fn segments(data: &[u8]) -> Vec<(usize, u8, usize)> {
    let mut out = Vec::new();
    let mut pos = 2;
    loop {
        let len = usize::from(u16::from_be_bytes([data[pos + 2], data[pos + 3]]));
        out.push((pos, data[pos + 1], len + 2));
        if data[pos + 1] == SOS {
            return out;
        }
        pos += len + 2;
    }
}

/// Where the entropy-coded data starts (it ends before the final EOI of an encoder's file).
pub fn scan_start(data: &[u8]) -> usize {
    let &(at, _, len) = segments(data).last().unwrap();
    at + len
}

/// The first `percent` % of the bytes.
pub fn cut(data: &[u8], percent: usize) -> Vec<u8> {
    data[..data.len() * percent / 100].to_vec()
}

/// The file without its final EOI marker.
pub fn without_eoi(data: &[u8]) -> Vec<u8> {
    assert_eq!(data[data.len() - 2..], [MARKER, EOI]);
    data[..data.len() - 2].to_vec()
}

/// The first `percent` % of the bytes with an EOI marker put back: the structure is whole, the
/// entropy-coded data is not.
pub fn cut_with_eoi(data: &[u8], percent: usize) -> Vec<u8> {
    let mut out = cut(data, percent);
    if out.last() == Some(&MARKER) {
        out.pop();
    }
    out.extend_from_slice(&[MARKER, EOI]);
    out
}

/// The file with a DRI segment of `interval` MCUs inserted before its scan header.
pub fn with_dri(data: &[u8], interval: u16) -> Vec<u8> {
    let &(sos, _, _) = segments(data).last().unwrap();
    let mut out = data[..sos].to_vec();
    out.extend_from_slice(&[MARKER, DRI, 0, 4]);
    out.extend_from_slice(&interval.to_be_bytes());
    out.extend_from_slice(&data[sos..]);
    out
}

/// A valid JPEG of `rgb` (`width x height`, both multiples of 8) with a restart marker after every
/// MCU row (restart interval `width / 8`).
pub fn with_restarts(rgb: &[u8], width: u32, height: u32, quality: u8) -> Vec<u8> {
    assert!(width.is_multiple_of(8) && height.is_multiple_of(8));
    let strips: Vec<Vec<u8>> = rgb
        .chunks(3 * width as usize * 8)
        .map(|strip| encode(strip, width, 8, quality))
        .collect();
    let first = &strips[0];
    let sof = segments(first).into_iter().find(|s| s.1 == SOF0).unwrap().0;
    let mut out = with_dri(&first[..scan_start(first)], (width / 8) as u16);
    out[sof + 5..sof + 7].copy_from_slice(&(height as u16).to_be_bytes());
    for (i, strip) in strips.iter().enumerate() {
        if i > 0 {
            out.extend_from_slice(&[MARKER, RST0 + ((i - 1) % 8) as u8]);
        }
        out.extend_from_slice(&strip[scan_start(strip)..strip.len() - 2]);
    }
    out.extend_from_slice(&[MARKER, EOI]);
    out
}

/// A file of [`with_restarts`] with its first restart marker numbered RST5 instead of RST0.
pub fn restart_out_of_order(data: &[u8]) -> Vec<u8> {
    let mut out = data.to_vec();
    let first = (scan_start(data)..data.len() - 1)
        .find(|&i| data[i] == MARKER && data[i + 1] == RST0)
        .expect("a restart marker");
    out[first + 1] = RST0 + 5;
    out
}

/// The broken variants of a good file (no restart markers) and of a good file with restart
/// markers, each with what it is.
pub fn broken_variants(good: &[u8], good_with_restarts: &[u8]) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = [30, 50, 70, 99]
        .into_iter()
        .map(|p| (format!("cut to {p} % of its bytes"), cut(good, p)))
        .collect();
    out.push(("without EOI".to_owned(), without_eoi(good)));
    for p in [50, 90] {
        out.push((
            format!("cut to {p} % with EOI put back"),
            cut_with_eoi(good, p),
        ));
    }
    out.push(("with a bogus DRI of 5 MCUs".to_owned(), with_dri(good, 5)));
    out.push((
        "with restart markers out of order".to_owned(),
        restart_out_of_order(good_with_restarts),
    ));
    out.push((
        "with restart markers, cut to 60 %".to_owned(),
        cut(good_with_restarts, 60),
    ));
    out
}
