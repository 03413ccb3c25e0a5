//! The camera oracle's picture (DESIGN.md "The camera oracle"): the goal drawn as seven grey stripes in
//! the 112 x 16 image of camera `goal`, and the goal the oracle reads from them, for the tests and
//! benches that send it through the image path.

use std::path::PathBuf;

/// The oracle's camera.
pub const CAMERA: &str = "goal";
/// Its width, pixels.
pub const WIDTH: u32 = 112;
/// Its height, pixels.
pub const HEIGHT: u32 = 16;
/// Columns per goal stripe.
pub const STRIPE: usize = 16;

/// The package in `models/oracle-vision`.
pub fn package_dir() -> PathBuf {
    super::repo_root().join("models").join("oracle-vision")
}

/// The RGB8 image (rows top to bottom) of `levels`: stripe d, columns [16d, 16d + 16), is grey level
/// `levels[d]`.
pub fn goal_image(levels: &[u8]) -> Vec<u8> {
    let row: Vec<u8> = levels
        .iter()
        .flat_map(|&v| std::iter::repeat_n([v; 3], STRIPE).flatten())
        .collect();
    row.repeat(HEIGHT as usize)
}

/// The goal the oracle reads from `levels`: goal_d = -2 + 4 v_d / 255.
pub fn goal_of(levels: &[u8]) -> Vec<f32> {
    levels
        .iter()
        .map(|&v| -2.0 + 4.0 * f32::from(v) / 255.0)
        .collect()
}
