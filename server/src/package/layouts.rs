//! The optional graph layouts of a package (`policy.json` `layouts`, docs/model-package.md) and which
//! of them a worker runs.
//!
//! Every package has the per-step layout (`encoder.onnx` + `velocity.onnx`, layouts version 1). Version 2
//! adds, as the exporter (`python -m abp_train.layout`) chose:
//! - **hoisted**: `schedule.onnx` (the velocity network's work that depends on the flow time but not on the
//!   sample, run once per batch for all K step times) and `step.onnx` (the x-dependent rest, K runs);
//! - **unrolled**: `sample.onnx`, the whole K-step Euler loop for one K in one graph (one run per batch);
//! - **precision**: what the graphs compute in (fp32, int8 weights, fp16), for logs and `/metrics`.

use std::path::Path;

use serde::Deserialize;

/// The `layouts` version this server reads.
pub const LAYOUTS_VERSION: u32 = 2;
/// File name of the schedule graph (hoisted layout).
pub const SCHEDULE_FILE: &str = "schedule.onnx";
/// File name of the x-dependent step graph (hoisted layout).
pub const STEP_FILE: &str = "step.onnx";
/// File name of the one-call K-step sampler (unrolled layout).
pub const SAMPLE_FILE: &str = "sample.onnx";
/// Written into a reduced-precision package by `scripts/check-precision.sh` when it passed the
/// closed-loop check.
pub const PRECISION_CHECK_FILE: &str = "precision_check.json";
/// `sample.onnx` input: the noise.
pub const Z_INPUT: &str = "z";
/// `sample.onnx` output: the normalized sample.
pub const SAMPLE_OUTPUT: &str = "sample";

/// `policy.json` `layouts`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LayoutsJson {
    /// Must be [`LAYOUTS_VERSION`].
    pub version: u32,
    /// Whether `schedule.onnx` + `step.onnx` are present.
    #[serde(default)]
    pub hoisted: bool,
    /// The K of `sample.onnx`, when present.
    #[serde(default)]
    pub unrolled_steps: Option<u32>,
    /// What the graphs compute in.
    #[serde(default)]
    pub precision: Precision,
}

/// Arithmetic of a package's graphs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Single precision, the reference.
    #[default]
    Fp32,
    /// Weights of the matrix products in int8 (dynamic quantization; CPU serving).
    Int8,
    /// Half precision inside the graphs, float32 at their inputs and outputs (GPU serving).
    Fp16,
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::Fp32 => "fp32",
            Precision::Int8 => "int8",
            Precision::Fp16 => "fp16",
        })
    }
}

/// The checked layouts of a loaded package.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Layouts {
    /// `schedule.onnx` + `step.onnx` are present.
    pub hoisted: bool,
    /// `sample.onnx` is present for this K.
    pub unrolled_steps: Option<u32>,
    /// What the graphs compute in.
    pub precision: Precision,
    /// A reduced precision's closed-loop acceptance ([`PRECISION_CHECK_FILE`]) is in the package.
    pub precision_checked: bool,
}

impl Layouts {
    /// The start-up words for the precision: a reduced one says whether it passed the closed-loop check.
    pub fn precision_note(&self) -> String {
        match (self.precision, self.precision_checked) {
            (Precision::Fp32, _) => "fp32".to_owned(),
            (p, true) => format!("{p} (closed-loop check passed: {PRECISION_CHECK_FILE})"),
            (p, false) => format!(
                "{p} WITHOUT a closed-loop check (no {PRECISION_CHECK_FILE}: run scripts/check-precision.sh)"
            ),
        }
    }
}

impl Layouts {
    /// Checks `layouts` of `policy.json` against the files in `dir`; `Err` is `(field, message)`.
    pub fn from_json(
        json: Option<&LayoutsJson>,
        dir: &Path,
        max_steps: u32,
    ) -> Result<Self, (String, String)> {
        let Some(json) = json else {
            return Ok(Layouts::default());
        };
        if json.version != LAYOUTS_VERSION {
            let why = if json.version > LAYOUTS_VERSION {
                format!(
                    "{} is newer than this abp-server reads ({LAYOUTS_VERSION}): upgrade abp-server",
                    json.version
                )
            } else {
                format!("{} is not {LAYOUTS_VERSION}", json.version)
            };
            return Err(("layouts.version".into(), why));
        }
        if let Some(k) = json.unrolled_steps
            && (k == 0 || k > max_steps)
        {
            return Err((
                "layouts.unrolled_steps".into(),
                format!("{k} must be in 1..={max_steps}"),
            ));
        }
        let mut needed = Vec::new();
        if json.hoisted {
            needed.extend([SCHEDULE_FILE, STEP_FILE]);
        }
        if json.unrolled_steps.is_some() {
            needed.push(SAMPLE_FILE);
        }
        for file in needed {
            if !dir.join(file).is_file() {
                return Err((
                    "layouts".into(),
                    format!("declares {file}, which is not in {}", dir.display()),
                ));
            }
        }
        Ok(Layouts {
            hoisted: json.hoisted,
            unrolled_steps: json.unrolled_steps,
            precision: json.precision,
            precision_checked: dir.join(PRECISION_CHECK_FILE).is_file(),
        })
    }
}

/// Which layout a worker runs (`abp-server --layout`).
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum LayoutChoice {
    /// The fastest the package has: unrolled for its K, else hoisted, else per-step.
    #[default]
    Auto,
    /// `velocity.onnx` K times (what every package has).
    PerStep,
    /// `schedule.onnx` once and `step.onnx` K times.
    Hoisted,
    /// `sample.onnx` once for its K; other step counts as `auto` without it.
    Unrolled,
}

impl std::fmt::Display for LayoutChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            LayoutChoice::Auto => "auto",
            LayoutChoice::PerStep => "per-step",
            LayoutChoice::Hoisted => "hoisted",
            LayoutChoice::Unrolled => "unrolled",
        })
    }
}

/// The graphs a worker loads: the stepping graphs (hoisted or per-step) for any K, and `sample.onnx`
/// for its K when chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Selected {
    /// Run `schedule.onnx` + `step.onnx` (else `velocity.onnx`) for step counts without a sampler.
    pub hoisted: bool,
    /// Run `sample.onnx` for requests of this many steps.
    pub unrolled_steps: Option<u32>,
}

impl Layouts {
    /// What `choice` runs on this package, or why it cannot (the package lacks the layout).
    pub fn select(&self, choice: LayoutChoice) -> Result<Selected, String> {
        let missing = |what: &str| {
            format!(
                "--layout {choice}: the package has no {what} layout (policy.json `layouts`; add it with python -m abp_train.layout)"
            )
        };
        match choice {
            LayoutChoice::Auto => Ok(Selected {
                hoisted: self.hoisted,
                unrolled_steps: self.unrolled_steps,
            }),
            LayoutChoice::PerStep => Ok(Selected {
                hoisted: false,
                unrolled_steps: None,
            }),
            LayoutChoice::Hoisted if self.hoisted => Ok(Selected {
                hoisted: true,
                unrolled_steps: None,
            }),
            LayoutChoice::Hoisted => Err(missing("hoisted")),
            LayoutChoice::Unrolled if self.unrolled_steps.is_some() => Ok(Selected {
                hoisted: self.hoisted,
                unrolled_steps: self.unrolled_steps,
            }),
            LayoutChoice::Unrolled => Err(missing("unrolled")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn json(v: serde_json::Value) -> LayoutsJson {
        serde_json::from_value(v).unwrap()
    }

    fn dir_with(files: &[&str]) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for f in files {
            std::fs::write(dir.path().join(f), b"").unwrap();
        }
        dir
    }

    #[test]
    fn absent_layouts_are_per_step_fp32() {
        let l = Layouts::from_json(None, Path::new("/nonexistent"), 1000).unwrap();
        assert_eq!(l, Layouts::default());
        assert_eq!(
            l.select(LayoutChoice::Auto).unwrap(),
            Selected {
                hoisted: false,
                unrolled_steps: None
            }
        );
        assert!(
            l.select(LayoutChoice::Hoisted)
                .unwrap_err()
                .contains("no hoisted layout")
        );
        assert!(
            l.select(LayoutChoice::Unrolled)
                .unwrap_err()
                .contains("no unrolled layout")
        );
    }

    #[test]
    fn a_full_package_selects_each_choice() {
        let dir = dir_with(&[SCHEDULE_FILE, STEP_FILE, SAMPLE_FILE]);
        let j = json(
            serde_json::json!({"version": 2, "hoisted": true, "unrolled_steps": 10, "precision": "int8"}),
        );
        let l = Layouts::from_json(Some(&j), dir.path(), 1000).unwrap();
        assert_eq!(l.precision, Precision::Int8);
        let sel = |c| l.select(c).unwrap();
        assert_eq!(
            sel(LayoutChoice::Auto),
            Selected {
                hoisted: true,
                unrolled_steps: Some(10)
            }
        );
        assert_eq!(
            sel(LayoutChoice::Hoisted),
            Selected {
                hoisted: true,
                unrolled_steps: None
            }
        );
        assert_eq!(
            sel(LayoutChoice::PerStep),
            Selected {
                hoisted: false,
                unrolled_steps: None
            }
        );
        assert_eq!(sel(LayoutChoice::Unrolled), sel(LayoutChoice::Auto));
    }

    #[test]
    fn bad_layouts_are_refused_with_the_field() {
        let dir = dir_with(&[SCHEDULE_FILE]);
        let cases = [
            (
                serde_json::json!({"version": 3, "hoisted": true}),
                "layouts.version",
                "3 is newer than this abp-server reads (2): upgrade abp-server",
            ),
            (
                serde_json::json!({"version": 1}),
                "layouts.version",
                "1 is not 2",
            ),
            (
                serde_json::json!({"version": 2, "unrolled_steps": 0}),
                "layouts.unrolled_steps",
                "0 must be in 1..=1000",
            ),
            (
                serde_json::json!({"version": 2, "hoisted": true}),
                "layouts",
                "declares step.onnx, which is not in",
            ),
            (
                serde_json::json!({"version": 2, "unrolled_steps": 10}),
                "layouts",
                "declares sample.onnx, which is not in",
            ),
        ];
        for (v, field, message) in cases {
            let (f, m) = Layouts::from_json(Some(&json(v)), dir.path(), 1000).unwrap_err();
            assert_eq!(f, field);
            assert!(m.starts_with(message), "{m}");
        }
    }

    #[test]
    fn a_reduced_precision_says_whether_it_passed_the_closed_loop_check() {
        let dir = dir_with(&[]);
        let j = json(serde_json::json!({"version": 2, "precision": "int8"}));
        let l = Layouts::from_json(Some(&j), dir.path(), 1000).unwrap();
        assert_eq!(
            l.precision_note(),
            "int8 WITHOUT a closed-loop check (no precision_check.json: run scripts/check-precision.sh)"
        );
        std::fs::write(dir.path().join(PRECISION_CHECK_FILE), b"{}").unwrap();
        let l = Layouts::from_json(Some(&j), dir.path(), 1000).unwrap();
        assert_eq!(
            l.precision_note(),
            "int8 (closed-loop check passed: precision_check.json)"
        );
        assert_eq!(Layouts::default().precision_note(), "fp32");
    }

    #[test]
    fn unknown_keys_and_precisions_are_schema_errors() {
        for v in [
            serde_json::json!({"version": 2, "hoisted": true, "fast": true}),
            serde_json::json!({"version": 2, "precision": "int4"}),
        ] {
            assert!(serde_json::from_value::<LayoutsJson>(v).is_err());
        }
    }
}
