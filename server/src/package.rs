//! Model packages: a directory with `policy.json`, `encoder.onnx` and `velocity.onnx` (DESIGN.md,
//! "Model package"). Loading parses and checks `policy.json`; the ONNX graphs are checked against
//! it when the sessions are built (`engine::check`). Optional faster layouts of the same network are
//! in [`layouts`]; the raw-chunk kind (one `chunk.onnx` whose chunks the server fits) in [`raw_chunk`].

pub mod layouts;
pub mod raw_chunk;

use std::path::{Path, PathBuf};

use abp_proto::domain::{
    CameraSpec, CcrDefaults, ObservationSpec, PolicySpec, SplineSpec, TensorSpec,
};
use serde::Deserialize;

use crate::ranges::{ExtraRange, InputRanges, OutputRanges};
use crate::sampler::MinMax;
use layouts::{Layouts, LayoutsJson, SAMPLE_FILE, SCHEDULE_FILE, STEP_FILE};
use raw_chunk::{CHUNK_FILE, KIND_FLOW, KIND_RAW_CHUNK, RawChunk, RawChunkJson};

/// File name of the package's description.
pub const POLICY_FILE: &str = "policy.json";
/// File name of the observation encoder graph.
pub const ENCODER_FILE: &str = "encoder.onnx";
/// File name of the velocity graph.
pub const VELOCITY_FILE: &str = "velocity.onnx";
/// Largest `policy.json` read, bytes (16 MiB: its normalization arrays are a few numbers a dimension).
pub const MAX_POLICY_FILE_BYTES: u64 = 16 * abp_files::MIB;
/// Largest ONNX graph file served, bytes (4 GiB: twice protobuf's 2 GiB limit of one ONNX file). ONNX
/// Runtime reads the graph from its path; the package check opens it first without blocking, so a
/// FIFO, a device or a runaway file is refused with one line before any session is built.
pub const MAX_GRAPH_FILE_BYTES: u64 = 4 << 30;
pub use crate::sampler::MAX_STEPS;
/// Encoder input name of the normalized state history.
pub const STATE_INPUT: &str = "state";
/// Encoder input name of the stacked camera images.
pub const IMAGES_INPUT: &str = "images";
/// Velocity input name of the current sample.
pub const X_INPUT: &str = "x";
/// Velocity input name of the flow time.
pub const T_INPUT: &str = "t";
/// Velocity output name.
pub const V_OUTPUT: &str = "v";

/// Why a package cannot be served.
#[derive(Debug, thiserror::Error)]
pub enum PackageError {
    /// A file of the package could not be read (missing, not a regular file, over its bound).
    #[error("model package: {source}")]
    Io {
        /// Why, naming the file and the OS cause.
        #[source]
        source: abp_files::FileError,
    },
    /// `policy.json` is not valid JSON of the expected schema.
    #[error("model package: {path} does not match the policy.json schema: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// Where and why parsing failed.
        source: serde_json::Error,
    },
    /// `policy.json` parses but its values are inconsistent.
    #[error("model package: {path}: {field}: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// Dotted path of the field.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// A raw-chunk package's chunk graph fails the package check on the probe observation: a chunk
    /// of the wrong shape, not finite, or fitted with a residual over `raw_chunk.fit`.
    #[error("model package {dir}: chunk.onnx fails the package check: {message}")]
    FitCheck {
        /// The package directory.
        dir: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// An ONNX graph's inputs or outputs do not match `policy.json`.
    #[error("model package {dir}: {file} does not match policy.json: {message}")]
    GraphMismatch {
        /// The package directory.
        dir: PathBuf,
        /// The graph file (`encoder.onnx`, `velocity.onnx`, or a layout's).
        file: &'static str,
        /// Every mismatch found, separated by `; `.
        message: String,
    },
}

/// `policy.json` as written by the exporter.
#[derive(Debug, Clone, Deserialize)]
pub struct PolicyJson {
    /// Model name.
    pub name: String,
    /// Model version.
    pub version: String,
    /// Package kind: `flow` (absent: encoder + velocity graphs) or `raw_chunk` (one chunk graph).
    #[serde(default)]
    pub kind: Option<String>,
    /// The raw chunk of a `raw_chunk` package.
    #[serde(default)]
    pub raw_chunk: Option<RawChunkJson>,
    /// Number of action dimensions D.
    pub action_dim: usize,
    /// One name per action dimension.
    pub action_names: Vec<String>,
    /// The B-spline of the chunk.
    pub spline: SplineJson,
    /// Control rate in Hz.
    pub control_rate_hz: f64,
    /// What an observation holds.
    pub observation: ObservationJson,
    /// Min-max normalization bounds.
    pub normalization: NormalizationJson,
    /// Sampler defaults.
    pub sampler: SamplerJson,
    /// Action dimensions CCR refits.
    pub refit_dims: Vec<usize>,
    /// CCR defaults.
    pub ccr: CcrJson,
    /// Faster layouts of the same network (absent: per-step only).
    #[serde(default)]
    pub layouts: Option<LayoutsJson>,
}

/// `policy.json` `spline`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplineJson {
    /// Degree p.
    pub degree: usize,
    /// Control points N.
    pub num_control_points: usize,
    /// History steps P.
    pub history_steps: usize,
    /// Horizon steps H.
    pub horizon_steps: usize,
}

/// `policy.json` `observation`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationJson {
    /// Width of one state vector.
    pub state_dim: usize,
    /// State vectors per request.
    pub state_history: usize,
    /// Cameras in stacking order.
    #[serde(default)]
    pub cameras: Vec<CameraJson>,
    /// Extra tensors.
    #[serde(default)]
    pub extras: Vec<ExtraJson>,
}

/// `policy.json` `observation.cameras[]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraJson {
    /// Camera name.
    pub name: String,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

/// `policy.json` `observation.extras[]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExtraJson {
    /// Tensor name (also the encoder input name).
    pub name: String,
    /// Shape without the batch axis.
    pub shape: Vec<usize>,
    /// Smallest value seen in training per element (flattened, row-major); optional. Extras reach
    /// the encoder as sent: the range only bounds what the server accepts (see [`crate::ranges`]).
    #[serde(default)]
    pub min: Option<Vec<f32>>,
    /// Largest value seen in training per element; given together with `min`.
    #[serde(default)]
    pub max: Option<Vec<f32>>,
}

/// `policy.json` `normalization`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormalizationJson {
    /// Must be `minmax`.
    #[serde(rename = "type")]
    pub kind: String,
    /// Per action dimension minimum.
    pub action_min: Vec<f32>,
    /// Per action dimension maximum.
    pub action_max: Vec<f32>,
    /// Per state dimension minimum.
    pub state_min: Vec<f32>,
    /// Per state dimension maximum.
    pub state_max: Vec<f32>,
}

/// `policy.json` `sampler`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplerJson {
    /// Default denoising steps K.
    pub steps: u32,
}

/// `policy.json` `ccr`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CcrJson {
    /// Leading control points CCR re-solves.
    pub n_free: usize,
    /// Penalty weight on the last free point.
    pub last_point_weight: f64,
}

/// Checks that `graph` is a regular file of at most [`MAX_GRAPH_FILE_BYTES`], opening it without
/// blocking (ONNX Runtime then reads it from its path).
fn check_graph(graph: &Path) -> Result<(), PackageError> {
    abp_files::open_regular(graph, MAX_GRAPH_FILE_BYTES)
        .map(drop)
        .map_err(|source| PackageError::Io { source })
}

/// A loaded and checked model package.
#[derive(Debug, Clone)]
pub struct ModelPackage {
    /// The package directory.
    pub dir: PathBuf,
    /// The served spec (built from `policy.json`).
    pub spec: PolicySpec,
    /// State normalization to [-1, 1].
    pub state_norm: MinMax,
    /// Action normalization to [-1, 1] (the sampler's output is denormalized with it).
    pub action_norm: MinMax,
    /// Name and recorded `(min, max)` per extra in spec order, where `policy.json` gives one.
    pub extra_ranges: Vec<ExtraRange>,
    /// The layouts the package holds beyond the per-step graphs.
    pub layouts: Layouts,
    /// For a raw-chunk package: its chunk and the fit onto the spline (`None`: a flow package).
    pub raw_chunk: Option<RawChunk>,
}

impl ModelPackage {
    /// Reads and checks `dir/policy.json` (at most [`MAX_POLICY_FILE_BYTES`]) and that every graph
    /// the package declares is a regular file of at most [`MAX_GRAPH_FILE_BYTES`]. `steps_override`
    /// replaces `sampler.steps` as the default step count (the `--steps` flag).
    pub fn load(dir: &Path, steps_override: Option<u32>) -> Result<Self, PackageError> {
        let path = dir.join(POLICY_FILE);
        let text = abp_files::read_to_string_bounded(&path, MAX_POLICY_FILE_BYTES)
            .map_err(|source| PackageError::Io { source })?;
        let json: PolicyJson =
            serde_json::from_str(&text).map_err(|source| PackageError::Json {
                path: path.clone(),
                source,
            })?;
        let package = Self::from_json(dir, &path, json, steps_override)?;
        let graphs: &[&str] = if package.raw_chunk.is_some() {
            &[CHUNK_FILE]
        } else {
            &[ENCODER_FILE, VELOCITY_FILE]
        };
        for file in graphs {
            check_graph(&dir.join(file))?;
        }
        if package.layouts.hoisted {
            check_graph(&package.schedule_path())?;
            check_graph(&package.step_path())?;
        }
        if package.layouts.unrolled_steps.is_some() {
            check_graph(&package.sample_path())?;
        }
        Ok(package)
    }

    /// Builds the package from parsed `policy.json`, checking every value.
    pub fn from_json(
        dir: &Path,
        path: &Path,
        json: PolicyJson,
        steps_override: Option<u32>,
    ) -> Result<Self, PackageError> {
        let invalid = |field: &str, message: String| PackageError::Invalid {
            path: path.to_path_buf(),
            field: field.to_owned(),
            message,
        };
        let d = json.action_dim;
        if d == 0 {
            return Err(invalid("action_dim", "must be at least 1".into()));
        }
        if json.action_names.len() != d {
            return Err(invalid(
                "action_names",
                format!("{} names for action_dim {d}", json.action_names.len()),
            ));
        }
        let s = &json.spline;
        if s.degree == 0 || s.num_control_points <= s.degree {
            return Err(invalid(
                "spline",
                format!(
                    "num_control_points {} must exceed degree {} >= 1",
                    s.num_control_points, s.degree
                ),
            ));
        }
        let chunk_len = s.history_steps + s.horizon_steps;
        if chunk_len < 2 {
            return Err(invalid(
                "spline",
                "history_steps + horizon_steps must be at least 2".into(),
            ));
        }
        if !(json.control_rate_hz.is_finite() && json.control_rate_hz > 0.0) {
            return Err(invalid(
                "control_rate_hz",
                format!("{} must be positive", json.control_rate_hz),
            ));
        }
        let obs = &json.observation;
        if obs.state_dim == 0 || obs.state_history == 0 {
            return Err(invalid(
                "observation",
                "state_dim and state_history must be at least 1".into(),
            ));
        }
        let mut names: Vec<&str> = vec![STATE_INPUT, IMAGES_INPUT];
        for (i, cam) in obs.cameras.iter().enumerate() {
            if cam.width == 0 || cam.height == 0 {
                return Err(invalid(
                    &format!("observation.cameras[{i}]"),
                    "width and height must be at least 1".into(),
                ));
            }
            let first = &obs.cameras[0];
            if (cam.width, cam.height) != (first.width, first.height) {
                return Err(invalid(
                    &format!("observation.cameras[{i}]"),
                    format!(
                        "{}x{} differs from {}x{}: images are stacked into one [B, cams, 3, H, W] tensor",
                        cam.width, cam.height, first.width, first.height
                    ),
                ));
            }
            if obs.cameras[..i].iter().any(|c| c.name == cam.name) {
                return Err(invalid(
                    &format!("observation.cameras[{i}].name"),
                    format!("duplicate `{}`", cam.name),
                ));
            }
        }
        for (i, extra) in obs.extras.iter().enumerate() {
            if names.contains(&extra.name.as_str()) {
                return Err(invalid(
                    &format!("observation.extras[{i}].name"),
                    format!(
                        "`{}` is taken (by `state`, `images` or another extra)",
                        extra.name
                    ),
                ));
            }
            names.push(&extra.name);
            if extra.shape.is_empty() || extra.shape.contains(&0) {
                return Err(invalid(
                    &format!("observation.extras[{i}].shape"),
                    format!("{:?} must be non-empty with dimensions >= 1", extra.shape),
                ));
            }
        }
        let mut extra_ranges = Vec::with_capacity(obs.extras.len());
        for (i, extra) in obs.extras.iter().enumerate() {
            let range = match (&extra.min, &extra.max) {
                (None, None) => None,
                (Some(lo), Some(hi)) => {
                    // MinMax checks lengths, finiteness and min < max per element.
                    let values = extra.shape.iter().product();
                    MinMax::try_new(lo.clone(), hi.clone(), values)
                        .map_err(|m| invalid(&format!("observation.extras[{i}].min/max"), m))?;
                    Some((lo.clone(), hi.clone()))
                }
                _ => {
                    return Err(invalid(
                        &format!("observation.extras[{i}]"),
                        "`min` and `max` are given together or not at all".into(),
                    ));
                }
            };
            extra_ranges.push((extra.name.clone(), range));
        }
        let n = &json.normalization;
        if n.kind != "minmax" {
            return Err(invalid(
                "normalization.type",
                format!("`{}` is not supported (only `minmax`)", n.kind),
            ));
        }
        let action_norm = MinMax::try_new(n.action_min.clone(), n.action_max.clone(), d)
            .map_err(|m| invalid("normalization.action_min/action_max", m))?;
        let state_norm = MinMax::try_new(n.state_min.clone(), n.state_max.clone(), obs.state_dim)
            .map_err(|m| invalid("normalization.state_min/state_max", m))?;
        let steps = steps_override.unwrap_or(json.sampler.steps);
        if steps == 0 || steps > MAX_STEPS {
            return Err(invalid(
                "sampler.steps",
                format!("{steps} must be in 1..={MAX_STEPS}"),
            ));
        }
        if let Some(dim) = json.refit_dims.iter().find(|&&r| r >= d) {
            return Err(invalid(
                "refit_dims",
                format!("dimension {dim} out of range 0..{d}"),
            ));
        }
        if json.ccr.n_free > s.num_control_points || !json.ccr.last_point_weight.is_finite() {
            return Err(invalid(
                "ccr",
                format!(
                    "n_free must be at most num_control_points ({}) and the weight finite",
                    s.num_control_points
                ),
            ));
        }
        let raw_chunk = match (json.kind.as_deref(), &json.raw_chunk) {
            (None | Some(KIND_FLOW), None) => None,
            (None | Some(KIND_FLOW), Some(_)) => {
                return Err(invalid(
                    "raw_chunk",
                    format!("given, but `kind` is not `{KIND_RAW_CHUNK}`"),
                ));
            }
            (Some(KIND_RAW_CHUNK), None) => {
                return Err(invalid(
                    "raw_chunk",
                    format!("missing: a `{KIND_RAW_CHUNK}` package declares its chunk"),
                ));
            }
            (Some(KIND_RAW_CHUNK), Some(rc)) => {
                if json.layouts.is_some() {
                    return Err(invalid(
                        "layouts",
                        "a raw-chunk package has no denoising layouts".into(),
                    ));
                }
                let spline = SplineSpec {
                    degree: s.degree,
                    num_control_points: s.num_control_points,
                    history_steps: s.history_steps,
                    horizon_steps: s.horizon_steps,
                    knots: Vec::new(),
                };
                Some(
                    RawChunk::from_json(rc, &spline, json.control_rate_hz)
                        .map_err(|(field, message)| invalid(&field, message))?,
                )
            }
            (Some(other), _) => {
                return Err(invalid(
                    "kind",
                    format!(
                        "`{other}` is not a package kind this server knows (`{KIND_FLOW}`, `{KIND_RAW_CHUNK}`): upgrade abp-server"
                    ),
                ));
            }
        };
        let layouts = Layouts::from_json(json.layouts.as_ref(), dir, MAX_STEPS)
            .map_err(|(field, message)| invalid(&field, message))?;
        let spec = PolicySpec {
            model_name: json.name,
            model_version: json.version,
            action_names: json.action_names,
            spline: SplineSpec {
                degree: s.degree,
                num_control_points: s.num_control_points,
                history_steps: s.history_steps,
                horizon_steps: s.horizon_steps,
                knots: SplineSpec::clamped_uniform_knots(s.degree, s.num_control_points, chunk_len),
            },
            control_rate_hz: json.control_rate_hz,
            observation: ObservationSpec {
                state_dim: obs.state_dim,
                state_history: obs.state_history,
                cameras: obs
                    .cameras
                    .iter()
                    .map(|c| CameraSpec {
                        name: c.name.clone(),
                        width: c.width,
                        height: c.height,
                    })
                    .collect(),
                extras: obs
                    .extras
                    .iter()
                    .map(|e| TensorSpec {
                        name: e.name.clone(),
                        shape: e.shape.clone(),
                    })
                    .collect(),
            },
            refit_dims: json.refit_dims,
            default_steps: steps,
            ccr: CcrDefaults {
                n_free: json.ccr.n_free,
                last_point_weight: json.ccr.last_point_weight,
            },
            action_min: n.action_min.clone(),
            action_max: n.action_max.clone(),
            max_request_bytes: 0,
        };
        Ok(ModelPackage {
            dir: dir.to_path_buf(),
            spec,
            state_norm,
            action_norm,
            extra_ranges,
            layouts,
            raw_chunk,
        })
    }

    /// The input checks of this package with ranges widened by `margin` (`0`: off).
    pub fn input_ranges(&self, margin: f64) -> InputRanges {
        InputRanges::new(
            self.state_norm.min(),
            self.state_norm.max(),
            &self.extra_ranges,
            margin,
        )
    }

    /// The output check of this package with the action range widened by `margin` (`0`: finiteness only).
    pub fn output_ranges(&self, margin: f64) -> OutputRanges {
        OutputRanges::new(&self.spec.action_min, &self.spec.action_max, margin)
    }

    /// Path of the encoder graph.
    pub fn encoder_path(&self) -> PathBuf {
        self.dir.join(ENCODER_FILE)
    }

    /// Path of the chunk graph of a raw-chunk package.
    pub fn chunk_path(&self) -> PathBuf {
        self.dir.join(CHUNK_FILE)
    }

    /// Path of the velocity graph.
    pub fn velocity_path(&self) -> PathBuf {
        self.dir.join(VELOCITY_FILE)
    }

    /// Path of the hoisted layout's schedule graph.
    pub fn schedule_path(&self) -> PathBuf {
        self.dir.join(SCHEDULE_FILE)
    }

    /// Path of the hoisted layout's step graph.
    pub fn step_path(&self) -> PathBuf {
        self.dir.join(STEP_FILE)
    }

    /// Path of the unrolled layout's sampler graph.
    pub fn sample_path(&self) -> PathBuf {
        self.dir.join(SAMPLE_FILE)
    }
}

#[cfg(test)]
pub(crate) mod tests {

    use super::*;

    /// The oracle package shipped in the repository.
    pub(crate) fn oracle_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/oracle")
    }

    fn oracle_json() -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(oracle_dir().join(POLICY_FILE)).unwrap())
            .unwrap()
    }

    fn load_edited(
        edit: impl FnOnce(&mut serde_json::Value),
    ) -> Result<ModelPackage, PackageError> {
        let mut v = oracle_json();
        edit(&mut v);
        let json: PolicyJson = serde_json::from_value(v).map_err(|source| PackageError::Json {
            path: PathBuf::from(POLICY_FILE),
            source,
        })?;
        ModelPackage::from_json(&oracle_dir(), Path::new(POLICY_FILE), json, None)
    }

    #[test]
    fn oracle_loads_with_its_spec() {
        let pkg = ModelPackage::load(&oracle_dir(), None).unwrap();
        let s = &pkg.spec;
        assert_eq!(
            (
                s.model_name.as_str(),
                s.action_dim(),
                s.num_control_points()
            ),
            ("oracle", 7, 8)
        );
        assert_eq!(
            (
                s.spline.history_steps,
                s.spline.horizon_steps,
                s.default_steps
            ),
            (8, 32, 10)
        );
        assert_eq!(
            s.observation.extras,
            vec![TensorSpec {
                name: "goal".into(),
                shape: vec![7]
            }]
        );
        assert_eq!(s.spline.knots.len(), 12);
        assert_eq!(s.action_min, vec![-2.0; 7]);
        // The goal is in action units: policy.json records the action range for it.
        assert_eq!(
            pkg.extra_ranges,
            vec![("goal".to_owned(), Some((vec![-2.0; 7], vec![2.0; 7])))]
        );
    }

    #[test]
    fn every_package_shipped_under_models_loads() {
        let models = oracle_dir().join("..");
        let mut loaded = Vec::new();
        for entry in std::fs::read_dir(&models).unwrap() {
            let dir = entry.unwrap().path();
            if dir.join(POLICY_FILE).is_file() {
                let pkg = ModelPackage::load(&dir, None)
                    .unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
                loaded.push((pkg.spec.model_name, pkg.raw_chunk.is_some()));
            }
        }
        assert!(loaded.contains(&("oracle".to_owned(), false)), "{loaded:?}");
        assert!(
            loaded.contains(&("raw-chunk-oracle".to_owned(), true)),
            "{loaded:?}"
        );
    }

    #[test]
    fn steps_override_wins() {
        assert_eq!(
            ModelPackage::load(&oracle_dir(), Some(3))
                .unwrap()
                .spec
                .default_steps,
            3
        );
    }

    #[test]
    fn missing_package_names_the_file() {
        let err = ModelPackage::load(Path::new("/nonexistent/pkg"), None).unwrap_err();
        assert!(
            err.to_string().starts_with(
                "model package: cannot open /nonexistent/pkg/policy.json: No such file"
            ),
            "{err}"
        );
    }

    type Edit = Box<dyn FnOnce(&mut serde_json::Value)>;

    #[test]
    fn inconsistent_values_are_refused_with_the_field() {
        let cases: Vec<(Edit, &str)> = vec![
            (
                Box::new(|v| v["action_names"].as_array_mut().unwrap().truncate(6)),
                "action_names",
            ),
            (
                Box::new(|v| v["normalization"]["action_max"][2] = (-3.0).into()),
                "normalization.action_min/action_max",
            ),
            (
                Box::new(|v| v["normalization"]["type"] = "zscore".into()),
                "normalization.type",
            ),
            (
                Box::new(|v| v["observation"]["extras"][0]["max"][3] = (-2.5).into()),
                "observation.extras[0].min/max",
            ),
            (
                Box::new(|v| {
                    v["observation"]["extras"][0]
                        .as_object_mut()
                        .unwrap()
                        .remove("max");
                }),
                "observation.extras[0]",
            ),
            (
                Box::new(|v| v["sampler"]["steps"] = 0.into()),
                "sampler.steps",
            ),
            (
                Box::new(|v| v["refit_dims"] = serde_json::json!([7])),
                "refit_dims",
            ),
            (
                Box::new(|v| v["observation"]["extras"][0]["name"] = "state".into()),
                "observation.extras[0].name",
            ),
            (
                Box::new(|v| v["spline"]["num_control_points"] = 3.into()),
                "spline",
            ),
        ];
        for (edit, field) in cases {
            match load_edited(edit) {
                Err(PackageError::Invalid { field: f, .. }) => assert_eq!(f, field),
                other => panic!("expected Invalid({field}), got {other:?}"),
            }
        }
    }

    #[test]
    fn schema_errors_are_json_errors() {
        let err = load_edited(|v| v["spline"]["degree"] = "three".into()).unwrap_err();
        assert!(matches!(err, PackageError::Json { .. }), "{err}");
    }

    /// A copy of the oracle package in a temporary directory, `file` removed so a test can put
    /// something else there.
    fn oracle_copy_without(file: &str) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for f in [POLICY_FILE, ENCODER_FILE, VELOCITY_FILE] {
            if f != file {
                std::fs::copy(oracle_dir().join(f), dir.path().join(f)).unwrap();
            }
        }
        dir
    }

    /// `ModelPackage::load` on a thread; a load that never returns fails the test (a bound on the
    /// defect of a FIFO hanging start-up, not a speed target).
    fn load_in_bounded_time(dir: &Path) -> Result<ModelPackage, PackageError> {
        let dir = dir.to_owned();
        abp_files::testing::within_hang_bound(move || ModelPackage::load(&dir, None))
            .expect("loading the package blocked")
    }

    #[test]
    fn package_files_that_are_fifos_or_devices_are_refused_at_once_naming_them() {
        for file in [POLICY_FILE, ENCODER_FILE, VELOCITY_FILE] {
            let dir = oracle_copy_without(file);
            let path = dir.path().join(file);
            abp_files::testing::make_fifo(&path).unwrap();
            let err = load_in_bounded_time(dir.path()).unwrap_err();
            assert_eq!(
                err.to_string(),
                format!(
                    "model package: {} is a FIFO, not a regular file",
                    path.display()
                )
            );
            std::fs::remove_file(&path).unwrap();
            std::os::unix::fs::symlink("/dev/zero", &path).unwrap();
            let err = load_in_bounded_time(dir.path()).unwrap_err();
            assert_eq!(
                err.to_string(),
                format!(
                    "model package: {} is a character device, not a regular file",
                    path.display()
                )
            );
        }
        let dir = oracle_copy_without(ENCODER_FILE);
        std::fs::create_dir(dir.path().join(ENCODER_FILE)).unwrap();
        let err = ModelPackage::load(dir.path(), None).unwrap_err();
        assert!(
            err.to_string()
                .ends_with("is a directory, not a regular file"),
            "{err}"
        );
    }

    #[test]
    fn package_files_over_their_bounds_are_refused_from_their_size() {
        // Sparse files: one byte over each bound costs no disk and, refused from fstat, no memory.
        for (file, max_bytes) in [
            (POLICY_FILE, MAX_POLICY_FILE_BYTES),
            (VELOCITY_FILE, MAX_GRAPH_FILE_BYTES),
        ] {
            let dir = oracle_copy_without(file);
            let path = dir.path().join(file);
            std::fs::File::create(&path)
                .unwrap()
                .set_len(max_bytes + 1)
                .unwrap();
            let err = ModelPackage::load(dir.path(), None).unwrap_err();
            assert_eq!(
                err.to_string(),
                format!(
                    "model package: {} is {} bytes, more than the {max_bytes} bytes allowed",
                    path.display(),
                    max_bytes + 1
                )
            );
        }
        assert_eq!(MAX_POLICY_FILE_BYTES, 16 << 20);
        assert_eq!(MAX_GRAPH_FILE_BYTES, 4 << 30);
        // The shipped package loads as before.
        let dir = oracle_copy_without("");
        assert!(ModelPackage::load(dir.path(), None).is_ok());
    }
}
