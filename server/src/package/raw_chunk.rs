//! Raw-chunk packages (docs/model-package.md, "Raw-chunk packages"): one graph, `chunk.onnx`, maps
//! the observation (and, for a sampled policy, its noise) to a raw action chunk of `chunk_steps` x D
//! actions at the control rate, as LeRobot's ACT or Diffusion Policy return them. The server fits each
//! chunk to the spec's B-spline by least squares (`abp_spline::ChunkFitter`, the fit of the training
//! targets) and serves control points, so the client, CCR and the protocol see any package the same.
//!
//! This module owns the `policy.json` part (`kind` and `raw_chunk`) and its checks; the fit step is
//! `engine::chunk_fit`.

use abp_spline::{BSplineBasis, ChunkFitter};
use serde::Deserialize;

use abp_proto::domain::SplineSpec;

/// File name of the chunk graph.
pub const CHUNK_FILE: &str = "chunk.onnx";
/// Chunk graph input name of the noise of a sampled policy.
pub const NOISE_INPUT: &str = "noise";
/// Chunk graph output name of the chunk.
pub const ACTIONS_OUTPUT: &str = "actions";
/// `policy.json` `kind` of a flow package (the default when `kind` is absent).
pub const KIND_FLOW: &str = "flow";
/// `policy.json` `kind` of a raw-chunk package.
pub const KIND_RAW_CHUNK: &str = "raw_chunk";
/// Longest chunk a package may declare, in steps (an upper bound on the fitter's matrix and the
/// worker's buffers, far above any chunking policy's horizon: ACT uses 100).
pub const MAX_CHUNK_STEPS: usize = 4096;
/// Most values of the `noise` input per request (a Diffusion Policy's noise is horizon x D: a few
/// thousand).
pub const MAX_NOISE_VALUES: usize = 1 << 20;
/// How far the chunk's rate may differ from `control_rate_hz`, relatively: the chunk is served at
/// the control rate, never resampled.
const RATE_RTOL: f64 = 1e-9;

/// `policy.json` `raw_chunk`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawChunkJson {
    /// Actions per chunk.
    pub chunk_steps: usize,
    /// The chunk's rate in Hz; must equal `control_rate_hz`.
    pub rate_hz: f64,
    /// Where the first action lies relative to the observation, in steps: action j is for
    /// `t_obs + (start_steps + j) / rate_hz`, spline position `u = history_steps + start_steps + j`.
    pub start_steps: i64,
    /// Shape `[rows, cols]` of the graph's `noise` input (standard normal, seeded per request), for
    /// a sampled policy; absent for a deterministic one.
    #[serde(default)]
    pub noise: Option<[usize; 2]>,
    /// Fit settings.
    pub fit: FitJson,
}

/// `policy.json` `raw_chunk.fit`: the package check's bounds on the fit residual, in action units.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitJson {
    /// Largest root-mean-square residual over the probe chunk's values.
    pub max_rms: f64,
    /// Largest absolute residual of one value of the probe chunk.
    pub max_abs: f64,
}

/// A checked raw-chunk description.
#[derive(Debug, Clone)]
pub struct RawChunk {
    /// Actions per chunk.
    pub chunk_steps: usize,
    /// Spline position `u` of the chunk's first action.
    pub first_step: usize,
    /// Shape of the `noise` input, if the graph takes one.
    pub noise: Option<[usize; 2]>,
    /// Residual bounds of the package check, action units.
    pub max_rms: f64,
    /// Largest absolute residual of the package check, action units.
    pub max_abs: f64,
    /// The least-squares fit onto the spec's spline, pseudo-inverse precomputed.
    pub fitter: ChunkFitter,
}

impl RawChunk {
    /// Checks `json` against the package's spline and control rate and precomputes the fit.
    ///
    /// # Errors
    /// `(field, message)` naming the first value that is wrong.
    pub fn from_json(
        json: &RawChunkJson,
        spline: &SplineSpec,
        control_rate_hz: f64,
    ) -> Result<Self, (String, String)> {
        let field = |name: &str| format!("raw_chunk.{name}");
        let n = spline.num_control_points;
        if json.chunk_steps < n || json.chunk_steps > MAX_CHUNK_STEPS {
            return Err((
                field("chunk_steps"),
                format!(
                    "{} must be in {n}..={MAX_CHUNK_STEPS} (at least one action per control point)",
                    json.chunk_steps
                ),
            ));
        }
        let rate_ok = json.rate_hz.is_finite()
            && (json.rate_hz - control_rate_hz).abs() <= RATE_RTOL * control_rate_hz;
        if !rate_ok {
            return Err((
                field("rate_hz"),
                format!(
                    "{} must equal control_rate_hz {control_rate_hz}: a chunk is served at the control rate, never resampled",
                    json.rate_hz
                ),
            ));
        }
        let domain_end = spline.history_steps + spline.horizon_steps - 1;
        let first = i64::try_from(spline.history_steps)
            .ok()
            .and_then(|p| p.checked_add(json.start_steps));
        let chunk_steps = json.chunk_steps;
        let first_step = match first.and_then(|f| usize::try_from(f).ok()) {
            Some(f) if f + chunk_steps - 1 <= domain_end => f,
            _ => {
                return Err((
                    field("start_steps"),
                    format!(
                        "{} puts the chunk's {chunk_steps} actions at u = {}..={} outside the spline's domain [0, {domain_end}] \
                         (u = history_steps {} + start_steps + j)",
                        json.start_steps,
                        first.unwrap_or(i64::MIN),
                        first.map_or(i64::MIN, |f| f.saturating_add(chunk_steps as i64 - 1)),
                        spline.history_steps
                    ),
                ));
            }
        };
        if let Some([rows, cols]) = json.noise
            && (rows == 0 || cols == 0 || rows.saturating_mul(cols) > MAX_NOISE_VALUES)
        {
            return Err((
                field("noise"),
                format!(
                    "[{rows}, {cols}] must have both sizes >= 1 and at most {MAX_NOISE_VALUES} values"
                ),
            ));
        }
        let fit = &json.fit;
        for (name, v) in [("fit.max_rms", fit.max_rms), ("fit.max_abs", fit.max_abs)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err((field(name), format!("{v} must be finite and >= 0")));
            }
        }
        let basis = BSplineBasis::for_chunk(spline.degree, n, domain_end + 1)
            .map_err(|e| ("spline".to_owned(), e.to_string()))?;
        let fitter = ChunkFitter::with_first_step(basis, first_step, chunk_steps).map_err(|e| {
            (
                field("start_steps"),
                format!(
                    "the chunk at u = {first_step}..={} does not determine every control point: {e}",
                    first_step + chunk_steps - 1
                ),
            )
        })?;
        Ok(Self {
            chunk_steps,
            first_step,
            noise: json.noise,
            max_rms: fit.max_rms,
            max_abs: fit.max_abs,
            fitter,
        })
    }
}

#[cfg(test)]
mod tests {

    use std::path::{Path, PathBuf};

    use crate::package::{ModelPackage, POLICY_FILE, PackageError, PolicyJson};

    fn dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/raw-chunk-oracle")
    }

    fn load_edited(
        edit: impl FnOnce(&mut serde_json::Value),
    ) -> Result<ModelPackage, PackageError> {
        let text = std::fs::read_to_string(dir().join(POLICY_FILE)).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        edit(&mut v);
        let json: PolicyJson = serde_json::from_value(v).map_err(|source| PackageError::Json {
            path: PathBuf::from(POLICY_FILE),
            source,
        })?;
        ModelPackage::from_json(&dir(), Path::new(POLICY_FILE), json, None)
    }

    #[test]
    fn the_oracle_loads_as_a_raw_chunk_package_with_its_chunk_inside_the_domain() {
        let pkg = ModelPackage::load(&dir(), None).unwrap();
        let raw = pkg.raw_chunk.as_ref().unwrap();
        assert_eq!(
            (raw.chunk_steps, raw.first_step, raw.noise),
            (30, 1, Some([30, 2]))
        );
        assert_eq!((raw.max_rms, raw.max_abs), (1e-4, 1e-3));
        assert_eq!(raw.fitter.pseudo_inverse().shape(), (8, 30));
        assert_eq!(pkg.chunk_path(), dir().join("chunk.onnx"));
        // The spec the client sees is the spline's, as for any package.
        assert_eq!(pkg.spec.spline.knots.len(), 12);
    }

    type Edit = Box<dyn FnOnce(&mut serde_json::Value)>;

    #[test]
    fn bad_chunk_length_rate_start_or_fit_settings_are_refused_naming_the_field() {
        let cases: Vec<(Edit, &str, &str)> = vec![
            (
                Box::new(|v| v["raw_chunk"]["chunk_steps"] = 0.into()),
                "raw_chunk.chunk_steps",
                "0 must be in 8..=4096",
            ),
            (
                Box::new(|v| v["raw_chunk"]["chunk_steps"] = 5000.into()),
                "raw_chunk.chunk_steps",
                "5000 must be in 8..=4096",
            ),
            (
                Box::new(|v| v["raw_chunk"]["rate_hz"] = 50.0.into()),
                "raw_chunk.rate_hz",
                "50 must equal control_rate_hz 30",
            ),
            (
                Box::new(|v| v["raw_chunk"]["rate_hz"] = (-30.0).into()),
                "raw_chunk.rate_hz",
                "-30 must equal control_rate_hz 30",
            ),
            (
                Box::new(|v| v["raw_chunk"]["start_steps"] = (-2).into()),
                "raw_chunk.start_steps",
                "-2 puts the chunk's 30 actions at u = -1..=28 outside the spline's domain [0, 31]",
            ),
            (
                Box::new(|v| v["raw_chunk"]["start_steps"] = 2.into()),
                "raw_chunk.start_steps",
                "2 puts the chunk's 30 actions at u = 3..=32 outside the spline's domain [0, 31]",
            ),
            (
                Box::new(|v| v["raw_chunk"]["start_steps"] = i64::MAX.into()),
                "raw_chunk.start_steps",
                "outside the spline's domain",
            ),
            (
                // u = 20..=29: the first control points are never sampled.
                Box::new(|v| {
                    v["raw_chunk"]["chunk_steps"] = 10.into();
                    v["raw_chunk"]["start_steps"] = 19.into();
                }),
                "raw_chunk.start_steps",
                "the chunk at u = 20..=29 does not determine every control point",
            ),
            (
                Box::new(|v| v["raw_chunk"]["noise"] = serde_json::json!([0, 2])),
                "raw_chunk.noise",
                "[0, 2] must have both sizes >= 1",
            ),
            (
                Box::new(|v| v["raw_chunk"]["fit"]["max_rms"] = (-1.0).into()),
                "raw_chunk.fit.max_rms",
                "-1 must be finite and >= 0",
            ),
            (
                Box::new(|v| v["kind"] = "diffusion".into()),
                "kind",
                "`diffusion` is not a package kind this server knows",
            ),
            (
                Box::new(|v| {
                    v.as_object_mut().unwrap().remove("raw_chunk");
                }),
                "raw_chunk",
                "missing",
            ),
            (
                Box::new(|v| {
                    v.as_object_mut().unwrap().remove("kind");
                }),
                "raw_chunk",
                "given, but `kind` is not `raw_chunk`",
            ),
            (
                Box::new(|v| v["layouts"] = serde_json::json!({"version": 2, "hoisted": true})),
                "layouts",
                "no denoising layouts",
            ),
        ];
        for (edit, field, message) in cases {
            match load_edited(edit) {
                Err(PackageError::Invalid {
                    field: f,
                    message: m,
                    ..
                }) => {
                    assert_eq!(f, field, "{m}");
                    assert!(m.contains(message), "{field}: {m}");
                    assert!(!m.contains('\n'));
                }
                other => panic!("expected Invalid({field}), got {other:?}"),
            }
        }
    }

    #[test]
    fn unknown_raw_chunk_keys_and_a_missing_fit_are_schema_errors() {
        for edit in [
            Box::new(|v: &mut serde_json::Value| v["raw_chunk"]["horizon"] = 30.into()) as Edit,
            Box::new(|v: &mut serde_json::Value| {
                v["raw_chunk"].as_object_mut().unwrap().remove("fit");
            }),
            Box::new(|v: &mut serde_json::Value| v["raw_chunk"]["chunk_steps"] = (-3).into()),
        ] {
            let err = load_edited(edit).unwrap_err();
            assert!(matches!(err, PackageError::Json { .. }), "{err}");
        }
    }

    #[test]
    fn a_raw_chunk_package_needs_its_chunk_graph_and_no_flow_graphs() {
        let tmp = tempfile::tempdir().unwrap();
        std::fs::copy(dir().join(POLICY_FILE), tmp.path().join(POLICY_FILE)).unwrap();
        let err = ModelPackage::load(tmp.path(), None).unwrap_err();
        assert!(
            err.to_string().starts_with(&format!(
                "model package: cannot open {}: No such file",
                tmp.path().join("chunk.onnx").display()
            )),
            "{err}"
        );
    }
}
