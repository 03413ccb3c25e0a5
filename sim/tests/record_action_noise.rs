//! `abp-sim record --action-noise`: without the flag a recording is byte for byte what the command
//! wrote before the flag existed (SHA-256 of every file, taken from the build of commit d894f01), in
//! both worlds; with it, the same seeds give the same files, `meta.json` says what noise was
//! injected, and the action columns differ from the executed path (the arm's measured states move
//! away from the clean episode's while the labels stay the clean expert's).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use sha2::{Digest, Sha256};

const BIN: &str = env!("CARGO_BIN_EXE_abp-sim");

/// Runs `abp-sim record ARGS --out DIR` and returns every file's SHA-256, by name.
fn record(dir: &Path, args: &[&str]) -> BTreeMap<String, String> {
    let out = Command::new(BIN)
        .arg("record")
        .args(args)
        .arg("--out")
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut files = BTreeMap::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let entry = entry.unwrap();
        let bytes = std::fs::read(entry.path()).unwrap();
        let digest = Sha256::digest(&bytes);
        let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
        files.insert(entry.file_name().to_string_lossy().into_owned(), hex);
    }
    files
}

const KINEMATIC: &[&str] = &["--episodes", "2", "--seed", "5", "--cameras", "front"];
const MUJOCO: &[&str] = &[
    "--world",
    "mujoco",
    "--episodes",
    "1",
    "--seed",
    "1",
    "--cameras",
    "front,side",
    "--camera-size",
    "32",
];

fn hashes(pairs: &[(&str, &str)]) -> BTreeMap<String, String> {
    pairs
        .iter()
        .map(|(k, v)| ((*k).to_owned(), (*v).to_owned()))
        .collect()
}

#[test]
fn without_the_flag_the_recordings_are_what_they_were() {
    let dir = tempfile::tempdir().unwrap();
    let kinematic = record(&dir.path().join("k"), KINEMATIC);
    assert_eq!(kinematic, hashes(GOLDEN_KINEMATIC));
    let mujoco = record(&dir.path().join("m"), MUJOCO);
    assert_eq!(mujoco, hashes(GOLDEN_MUJOCO));
}

/// Reads a recording's episode CSV as rows of numbers (the header dropped).
fn rows(path: &Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_owned)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    (header, rows)
}

#[test]
fn with_the_flag_the_same_seeds_give_the_same_noisy_files_and_the_meta_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let spec = "joints=0.02,gripper=0.05,tau=0.5";
    for (world, args) in [("kinematic", KINEMATIC), ("mujoco", MUJOCO)] {
        let mut noisy = args.to_vec();
        noisy.extend(["--action-noise", spec, "--keep-failures"]);
        let a = record(&dir.path().join(format!("{world}-a")), &noisy);
        let b = record(&dir.path().join(format!("{world}-b")), &noisy);
        assert_eq!(a, b, "{world}");
        let clean = record(&dir.path().join(format!("{world}-clean")), args);
        assert_ne!(a["episode_000000.csv"], clean["episode_000000.csv"]);
        let meta: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.path().join(format!("{world}-a/meta.json"))).unwrap(),
        )
        .unwrap();
        let noise = &meta["action_noise"];
        assert_eq!(noise["spec"], spec, "{world}");
        assert_eq!(
            noise["joint_std_rad"],
            serde_json::json!([0.02, 0.02, 0.02, 0.02, 0.02, 0.02])
        );
        assert_eq!(noise["gripper_std"], 0.05);
        assert_eq!(noise["correlation_time_s"], 0.5);
        assert_eq!(noise["seed_stream"], 3);
        let clean_meta =
            std::fs::read_to_string(dir.path().join(format!("{world}-clean/meta.json"))).unwrap();
        assert!(!clean_meta.contains("action_noise"));
        // The first tick's command is where the arm is, noise or not (the noise starts at zero).
        let (header, noisy_rows) = rows(&dir.path().join(format!("{world}-a/episode_000000.csv")));
        let (_, clean_rows) = rows(&dir.path().join(format!("{world}-clean/episode_000000.csv")));
        let action = header.iter().position(|h| h == "action.0").unwrap();
        assert_eq!(
            noisy_rows[0][action..action + 7],
            clean_rows[0][action..action + 7]
        );
    }
}

// `target/release/abp-sim record ARGS --out DIR` built from commit d894f01 (before the flag), then
// `sha256sum DIR/*`.
const GOLDEN_KINEMATIC: &[(&str, &str)] = &[
    (
        "episode_000000.csv",
        "b72f7c76ed13e8dc0c4604424f1fe9f8faa6301f09138b6788b1f59d9287d7eb",
    ),
    (
        "episode_000000.front.jpgs",
        "ed8d484daa48be32b0c15a2d6a53779c9cbf27a438d8713d3f1fe7530fbac536",
    ),
    (
        "episode_000001.csv",
        "3e45c9ad9df01a2b8af009ce87cfa305dbe542f3325fbec05807c03bba414c7e",
    ),
    (
        "episode_000001.front.jpgs",
        "dd411c201cc0498db1eb12f41ddb24b0ac9e94816c8cec9b2b721172ae0f286a",
    ),
    (
        "meta.json",
        "a89c00e396dc6c38f1a46677465e1a72c22a0e43624cf3727bdcdd193ffd1cb8",
    ),
];
const GOLDEN_MUJOCO: &[(&str, &str)] = &[
    (
        "episode_000000.csv",
        "572207a5405be200a268ebbf1c279ecdeb014568738875a0e1832ccdc775f65c",
    ),
    (
        "episode_000000.front.jpgs",
        "39e3bd89e3725a2ff3cd99920b94b70f31a865c465eb166766f48881a95d1563",
    ),
    (
        "episode_000000.side.jpgs",
        "cbdb2110e16c08fbc8a1320abcd4ea4b0cfdfc0ed397c3d3cfa33100ba012834",
    ),
    (
        "meta.json",
        "d133d41e3b7f32376746baa8958e528c9ab096de3582997e01f8210c435e122f",
    ),
];
