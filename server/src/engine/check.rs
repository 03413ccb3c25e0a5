//! Checks a package's graphs against its `policy.json` and against each other (DESIGN.md "Model
//! package", docs/model-package.md "Layouts") before anything is served: every mismatch of a graph is
//! listed in one message naming the file.

use ort::session::Session;
use ort::value::{Outlet, TensorElementType, ValueType};

use crate::package::layouts::{SAMPLE_FILE, SAMPLE_OUTPUT, SCHEDULE_FILE, STEP_FILE, Z_INPUT};
use crate::package::raw_chunk::{ACTIONS_OUTPUT, CHUNK_FILE, NOISE_INPUT, RawChunk};
use crate::package::{
    ENCODER_FILE, IMAGES_INPUT, ModelPackage, PackageError, STATE_INPUT, T_INPUT, V_OUTPUT,
    VELOCITY_FILE, X_INPUT,
};

/// A tensor shape as declared by a graph: `None` for the batch axis (and any free axis).
pub type Dims = Vec<Option<i64>>;
/// Expected (name, shape) of a graph input or output.
type Expected = (String, Dims);

/// One encoder output: the name the denoising graphs take it by, and its declared shape.
#[derive(Debug, Clone, PartialEq)]
pub struct ConditionShape {
    /// Output name.
    pub name: String,
    /// Shape with a free batch axis first.
    pub shape: Dims,
}

/// How the hoisted layout's two graphs are wired, as checked.
#[derive(Debug, Clone, PartialEq)]
pub struct HoistedIo {
    /// Schedule inputs besides `t`: encoder outputs, repeated once per step time.
    pub schedule_conditions: Vec<String>,
    /// Schedule outputs in output order, with the shape of one row (after the batch axis).
    pub handed: Vec<(String, Vec<usize>)>,
    /// Step inputs besides `x`, `t` and the handed tensors: encoder outputs.
    pub step_conditions: Vec<String>,
    /// Whether the step also takes the flow time `t`.
    pub step_takes_t: bool,
}

/// Shape `[batch, shape...]`.
pub(crate) fn dims(shape: &[usize]) -> Dims {
    std::iter::once(None)
        .chain(shape.iter().map(|&d| i64::try_from(d).ok()))
        .collect()
}

fn show(dims: &[Option<i64>]) -> String {
    let parts: Vec<String> = dims
        .iter()
        .map(|d| d.map_or("batch".to_owned(), |v| v.to_string()))
        .collect();
    format!("[{}]", parts.join(", "))
}

/// The declared shape of an outlet (negative dims free), `None` if it is not a tensor.
fn outlet_dims(outlet: &Outlet) -> Option<Dims> {
    outlet
        .dtype()
        .tensor_shape()
        .map(|s| s.iter().map(|&v| (v >= 0).then_some(v)).collect())
}

/// Compares one graph's outlets with the expected ones; appends every mismatch to `problems`.
/// `exact`: an outlet the expectation does not name is a mismatch too.
fn compare(
    kind: &str,
    outlets: &[Outlet],
    expected: &[Expected],
    exact: bool,
    problems: &mut Vec<String>,
) {
    for (name, want) in expected {
        let Some(outlet) = outlets.iter().find(|o| o.name() == name) else {
            problems.push(format!("missing {kind} `{name}` {}", show(want)));
            continue;
        };
        match outlet.dtype() {
            ValueType::Tensor { ty, shape, .. } => {
                if *ty != TensorElementType::Float32 {
                    problems.push(format!("{kind} `{name}` is {ty:?}, expected float32"));
                }
                let fits = shape.len() == want.len()
                    && shape
                        .iter()
                        .zip(want)
                        .all(|(&got, w)| got < 0 || w.is_none_or(|w| w == got));
                if !fits {
                    problems.push(format!(
                        "{kind} `{name}` has shape {shape:?}, expected {}",
                        show(want)
                    ));
                }
            }
            other => problems.push(format!(
                "{kind} `{name}` is {other:?}, expected a float32 tensor"
            )),
        }
    }
    if exact {
        for o in outlets {
            if !expected.iter().any(|(n, _)| n == o.name()) {
                problems.push(format!(
                    "unexpected {kind} `{}` that policy.json does not declare",
                    o.name()
                ));
            }
        }
    }
}

fn mismatch(pkg: &ModelPackage, file: &'static str, problems: Vec<String>) -> PackageError {
    PackageError::GraphMismatch {
        dir: pkg.dir.clone(),
        file,
        message: problems.join("; "),
    }
}

fn finish(
    pkg: &ModelPackage,
    file: &'static str,
    problems: Vec<String>,
) -> Result<(), PackageError> {
    if problems.is_empty() {
        Ok(())
    } else {
        Err(mismatch(pkg, file, problems))
    }
}

/// The sample's shape `[batch, N, D]`.
fn sample_dims(pkg: &ModelPackage) -> Dims {
    dims(&[pkg.spec.num_control_points(), pkg.spec.action_dim()])
}

/// What an encoder (or a chunk graph) takes: `state`, `images` with cameras, every extra.
fn encoder_inputs(pkg: &ModelPackage) -> Vec<Expected> {
    let o = &pkg.spec.observation;
    let mut inputs: Vec<Expected> =
        vec![(STATE_INPUT.into(), dims(&[o.state_history, o.state_dim]))];
    if let Some(cam) = o.cameras.first() {
        inputs.push((
            IMAGES_INPUT.into(),
            dims(&[o.cameras.len(), 3, cam.height as usize, cam.width as usize]),
        ));
    }
    inputs.extend(o.extras.iter().map(|e| (e.name.clone(), dims(&e.shape))));
    inputs
}

/// Checks the encoder's inputs against `policy.json` and returns its outputs, which the denoising
/// graphs take by name.
pub fn check_encoder(
    pkg: &ModelPackage,
    encoder: &Session,
) -> Result<Vec<ConditionShape>, PackageError> {
    let inputs = encoder_inputs(pkg);
    let mut problems = Vec::new();
    compare("input", encoder.inputs(), &inputs, true, &mut problems);
    let mut conditions = Vec::with_capacity(encoder.outputs().len());
    for out in encoder.outputs() {
        let name = out.name().to_owned();
        if [X_INPUT, T_INPUT, Z_INPUT].contains(&name.as_str()) {
            problems.push(format!(
                "output `{name}` collides with a denoising graph's own input `{name}`"
            ));
        }
        // The batch axis stays free; the rest must agree with what the encoder produces.
        let shape = outlet_dims(out)
            .unwrap_or_default()
            .into_iter()
            .enumerate()
            .map(|(i, v)| if i == 0 { None } else { v })
            .collect();
        conditions.push(ConditionShape { name, shape });
    }
    finish(pkg, ENCODER_FILE, problems)?;
    Ok(conditions)
}

fn expected_conditions(conditions: &[ConditionShape]) -> Vec<Expected> {
    conditions
        .iter()
        .map(|c| (c.name.clone(), c.shape.clone()))
        .collect()
}

/// A raw-chunk package: `chunk.onnx` takes what an encoder takes (`state`, `images`, every extra)
/// and `noise` [batch, rows, cols] when `raw_chunk.noise` declares it; it returns `actions`
/// [batch, chunk_steps, action_dim].
pub fn check_chunk(
    pkg: &ModelPackage,
    raw: &RawChunk,
    chunk: &Session,
) -> Result<(), PackageError> {
    let mut inputs = encoder_inputs(pkg);
    if let Some(noise) = raw.noise {
        inputs.push((NOISE_INPUT.into(), dims(&noise)));
    }
    let mut problems = Vec::new();
    compare("input", chunk.inputs(), &inputs, true, &mut problems);
    compare(
        "output",
        chunk.outputs(),
        &[(
            ACTIONS_OUTPUT.into(),
            dims(&[raw.chunk_steps, pkg.spec.action_dim()]),
        )],
        false,
        &mut problems,
    );
    finish(pkg, CHUNK_FILE, problems)
}

/// The per-step layout: `velocity.onnx` takes `x`, `t` and every encoder output; returns `v`.
pub fn check_velocity(
    pkg: &ModelPackage,
    velocity: &Session,
    conditions: &[ConditionShape],
) -> Result<(), PackageError> {
    let mut inputs: Vec<Expected> = vec![
        (X_INPUT.into(), sample_dims(pkg)),
        (T_INPUT.into(), dims(&[])),
    ];
    inputs.extend(expected_conditions(conditions));
    let mut problems = Vec::new();
    compare("input", velocity.inputs(), &inputs, true, &mut problems);
    compare(
        "output",
        velocity.outputs(),
        &[(V_OUTPUT.into(), sample_dims(pkg))],
        false,
        &mut problems,
    );
    finish(pkg, VELOCITY_FILE, problems)
}

/// Splits a graph's inputs other than `fixed` into those that are encoder outputs (expected with the
/// encoder's shapes) and reports the rest as mismatches.
fn condition_inputs(
    graph: &Session,
    fixed: &[&str],
    extra: &[(String, Dims)],
    conditions: &[ConditionShape],
    problems: &mut Vec<String>,
) -> (Vec<Expected>, Vec<String>) {
    let mut expected = Vec::new();
    let mut names = Vec::new();
    for input in graph.inputs() {
        let name = input.name();
        if fixed.contains(&name) || extra.iter().any(|(n, _)| n == name) {
            continue;
        }
        match conditions.iter().find(|c| c.name == name) {
            Some(c) => {
                expected.push((c.name.clone(), c.shape.clone()));
                names.push(c.name.clone());
            }
            None => problems.push(format!(
                "input `{name}` is neither {} nor an encoder output",
                fixed
                    .iter()
                    .map(|f| format!("`{f}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )),
        }
    }
    (expected, names)
}

/// The hoisted layout: `schedule.onnx` takes `t` and encoder outputs and hands float tensors with a
/// batch axis to `step.onnx`, which takes `x`, those, optionally `t`, and encoder outputs; returns `v`.
pub fn check_hoisted(
    pkg: &ModelPackage,
    schedule: &Session,
    step: &Session,
    conditions: &[ConditionShape],
) -> Result<HoistedIo, PackageError> {
    let mut problems = Vec::new();
    let (mut inputs, schedule_conditions) =
        condition_inputs(schedule, &[T_INPUT], &[], conditions, &mut problems);
    inputs.insert(0, (T_INPUT.into(), dims(&[])));
    compare("input", schedule.inputs(), &inputs, false, &mut problems);
    let mut handed = Vec::with_capacity(schedule.outputs().len());
    for out in schedule.outputs() {
        let name = out.name().to_owned();
        let is_float = matches!(
            out.dtype(),
            ValueType::Tensor {
                ty: TensorElementType::Float32,
                ..
            }
        );
        let row: Option<Vec<usize>> = outlet_dims(out).filter(|d| !d.is_empty()).and_then(|d| {
            d[1..]
                .iter()
                .map(|v| v.and_then(|v| usize::try_from(v).ok()))
                .collect()
        });
        if [X_INPUT, T_INPUT].contains(&name.as_str()) || conditions.iter().any(|c| c.name == name)
        {
            problems.push(format!(
                "output `{name}` collides with `x`, `t` or an encoder output"
            ));
        }
        match (is_float, row) {
            (true, Some(row)) => handed.push((name, row)),
            _ => problems.push(format!(
                "output `{name}` must be a float32 tensor [batch, fixed dims...], is {:?}",
                out.dtype()
            )),
        }
    }
    finish(pkg, SCHEDULE_FILE, std::mem::take(&mut problems))?;

    let handed_dims: Vec<(String, Dims)> = handed
        .iter()
        .map(|(n, row)| (n.clone(), dims(row)))
        .collect();
    let (mut inputs, step_conditions) = condition_inputs(
        step,
        &[X_INPUT, T_INPUT],
        &handed_dims,
        conditions,
        &mut problems,
    );
    inputs.insert(0, (X_INPUT.into(), sample_dims(pkg)));
    inputs.extend(handed_dims.iter().cloned());
    let step_takes_t = step.inputs().iter().any(|i| i.name() == T_INPUT);
    if step_takes_t {
        inputs.push((T_INPUT.into(), dims(&[])));
    }
    // Exact: a schedule output the step does not take means the two files do not belong together.
    compare("input", step.inputs(), &inputs, true, &mut problems);
    compare(
        "output",
        step.outputs(),
        &[(V_OUTPUT.into(), sample_dims(pkg))],
        false,
        &mut problems,
    );
    finish(pkg, STEP_FILE, problems)?;
    Ok(HoistedIo {
        schedule_conditions,
        handed,
        step_conditions,
        step_takes_t,
    })
}

/// The unrolled layout: `sample.onnx` takes the noise `z` and encoder outputs and returns `sample`.
/// Returns the encoder outputs it takes.
pub fn check_sample(
    pkg: &ModelPackage,
    sample: &Session,
    conditions: &[ConditionShape],
) -> Result<Vec<String>, PackageError> {
    let mut problems = Vec::new();
    let (mut inputs, names) = condition_inputs(sample, &[Z_INPUT], &[], conditions, &mut problems);
    inputs.insert(0, (Z_INPUT.into(), sample_dims(pkg)));
    compare("input", sample.inputs(), &inputs, false, &mut problems);
    compare(
        "output",
        sample.outputs(),
        &[(SAMPLE_OUTPUT.into(), sample_dims(pkg))],
        false,
        &mut problems,
    );
    finish(pkg, SAMPLE_FILE, problems)?;
    Ok(names)
}
