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

/// Writes a variant of the camera oracle into `out` with `names.len()` cameras of `width x height`
/// (the goal read from the first camera's top-left 112 x 16), with the generator script and the train
/// venv's Python (`make venv`).
///
/// # Errors
/// A line saying what is missing or what the generator printed.
pub fn generate_variant(
    out: &std::path::Path,
    names: &[&str],
    width: u32,
    height: u32,
) -> Result<(), String> {
    let root = super::repo_root();
    let python = root.join("train").join(".venv").join("bin").join("python");
    if !python.is_file() {
        return Err(format!("{} missing: run `make venv`", python.display()));
    }
    let output = std::process::Command::new(&python)
        .arg(
            root.join("train")
                .join("scripts")
                .join("make_oracle_vision.py"),
        )
        .arg("--cameras")
        .arg(names.len().to_string())
        .arg("--width")
        .arg(width.to_string())
        .arg("--height")
        .arg(height.to_string())
        .arg("--names")
        .arg(names.join(","))
        .arg("--out")
        .arg(out)
        .output()
        .map_err(|e| format!("running {}: {e}", python.display()))?;
    if output.status.success() {
        Ok(())
    } else {
        Err(format!(
            "make_oracle_vision.py failed: {}",
            String::from_utf8_lossy(&output.stderr)
        ))
    }
}
