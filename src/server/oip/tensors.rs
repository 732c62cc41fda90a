//! Decoding an infer request's input tensors into a prediction request, and encoding the samples as output tensors.

use std::collections::BTreeMap;

use serde_json::Value;

use super::{DEFAULT_HORIZON_STEPS, DEFAULT_SAMPLES, InferParameters, InferenceRequest, OipError, OipResult, RequestInput, ResponseOutput};
use crate::data::{AgentClass, DT_S, Sample, SignalChange, SignalLog, Track};
use crate::serve::predict::{self, ContextInput, PredictRequest, TargetInput};
use crate::server::routes::PREDICT_BODY_LIMIT;

/// A decoded tensor: its shape and elements in row-major order.
struct Tensor<T> {
    shape: Vec<usize>,
    data: Vec<T>,
}

/// The inputs of one request, checked against each other.
pub(super) struct Decoded {
    history: Tensor<f64>,
    heading: Option<Tensor<f64>>,
    target_class: Option<Vec<AgentClass>>,
    future: Option<Tensor<f64>>,
    context: Option<Tensor<f64>>,
    context_valid: Option<Vec<bool>>,
    context_class: Option<Vec<AgentClass>>,
    signals: Option<(Vec<String>, Tensor<String>)>,
    pub(super) has_future: bool,
}

/// The element type and rank each input must have.
const INPUTS: [(&str, &str, usize); 9] = [
    ("history_m", "FP32", 3),
    ("heading_rad", "FP32", 2),
    ("target_class", "BYTES", 1),
    ("observed_future_m", "FP32", 3),
    ("context_m", "FP32", 3),
    ("context_valid", "BOOL", 2),
    ("context_class", "BYTES", 1),
    ("signal_groups", "BYTES", 1),
    ("signal_states", "BYTES", 2),
];

/// Flattens nested arrays of `data` into `out` (row-major), refusing more than `limit` elements.
fn flatten<'a>(data: &'a [Value], out: &mut Vec<&'a Value>, limit: usize) -> bool {
    for v in data {
        match v {
            Value::Array(inner) => {
                if !flatten(inner, out, limit) {
                    return false;
                }
            }
            other => {
                if out.len() == limit {
                    return false;
                }
                out.push(other);
            }
        }
    }
    true
}

/// Checks input `i`'s datatype, rank and element count, and converts its elements with `elem`
/// (which says what an element must be when it refuses one).
fn tensor_of<T>(
    i: usize,
    input: &RequestInput,
    datatype: &str,
    rank: usize,
    elem: impl Fn(&Value) -> Option<T>,
    what: &str,
) -> OipResult<Tensor<T>> {
    if input.datatype != datatype {
        return Err(OipError::bad(format!("inputs[{i}].datatype"), format!("{} must be {datatype}, not {:?}", input.name, input.datatype)));
    }
    if input.shape.len() != rank {
        return Err(OipError::bad(
            format!("inputs[{i}].shape"),
            format!("{} must have {rank} dimensions (got {:?})", input.name, input.shape),
        ));
    }
    let count = input.shape.iter().try_fold(1usize, |acc, &d| usize::try_from(d).ok().and_then(|d| acc.checked_mul(d)));
    let count = count.filter(|&c| c <= PREDICT_BODY_LIMIT).ok_or_else(|| OipError::bad(format!("inputs[{i}].shape"), "is too large"))?;
    let mut flat = Vec::with_capacity(count);
    if !flatten(&input.data, &mut flat, count) || flat.len() != count {
        return Err(OipError::bad(format!("inputs[{i}].data"), format!("the shape {:?} needs {count} elements", input.shape)));
    }
    let data = flat
        .iter()
        .enumerate()
        .map(|(k, v)| elem(v).ok_or_else(|| OipError::bad(format!("inputs[{i}].data[{k}]"), format!("must be {what} (got {v})"))))
        .collect::<OipResult<Vec<T>>>()?;
    Ok(Tensor { shape: input.shape.iter().map(|&d| d as usize).collect(), data })
}

fn number(v: &Value) -> Option<f64> {
    v.as_f64().filter(|x| x.is_finite() && x.abs() <= predict::MAX_COORDINATE_M)
}

fn string(v: &Value) -> Option<String> {
    v.as_str().map(str::to_string)
}

fn vehicle_or_context_class(v: &Value) -> Option<AgentClass> {
    v.as_str().and_then(AgentClass::parse)
}

/// Decodes and cross-checks the tensors of `body`.
pub(super) fn decode(body: &InferenceRequest) -> OipResult<Decoded> {
    let mut seen: BTreeMap<&str, usize> = BTreeMap::new();
    for (i, input) in body.inputs.iter().enumerate() {
        if !INPUTS.iter().any(|(n, _, _)| *n == input.name) {
            let names: Vec<&str> = INPUTS.iter().map(|(n, _, _)| *n).collect();
            return Err(OipError::bad(
                format!("inputs[{i}].name"),
                format!("unknown input {:?}; the inputs are {}", input.name, names.join(", ")),
            ));
        }
        if seen.insert(input.name.as_str(), i).is_some() {
            return Err(OipError::bad(format!("inputs[{i}].name"), format!("{} is given twice", input.name)));
        }
    }
    let spec = |name: &str| INPUTS.iter().find(|(n, _, _)| *n == name).map(|&(_, d, r)| (d, r)).expect("a known input");
    let get = |name: &str| seen.get(name).map(|&i| (i, &body.inputs[i]));
    let floats = |name: &str| -> OipResult<Option<(usize, Tensor<f64>)>> {
        let (datatype, rank) = spec(name);
        get(name)
            .map(|(i, input)| {
                tensor_of(i, input, datatype, rank, number, &format!("a finite number within ±{}", predict::MAX_COORDINATE_M))
                    .map(|t| (i, t))
            })
            .transpose()
    };
    let strings = |name: &str| -> OipResult<Option<(usize, Tensor<String>)>> {
        let (datatype, rank) = spec(name);
        get(name).map(|(i, input)| tensor_of(i, input, datatype, rank, string, "a string").map(|t| (i, t))).transpose()
    };
    let classes = |name: &str| -> OipResult<Option<(usize, Tensor<AgentClass>)>> {
        let (datatype, rank) = spec(name);
        get(name)
            .map(|(i, input)| {
                tensor_of(i, input, datatype, rank, vehicle_or_context_class, "a class (car, truck, bus, motorcycle, bicycle, pedestrian)")
                    .map(|t| (i, t))
            })
            .transpose()
    };
    let dims = |i: usize, t_shape: &[usize], want: &[(usize, usize, &str)]| -> OipResult<()> {
        for &(axis, size, what) in want {
            if t_shape[axis] != size {
                return Err(OipError::bad(
                    format!("inputs[{i}].shape"),
                    format!("dimension {axis} must be {size} ({what}), got {:?}", t_shape),
                ));
            }
        }
        Ok(())
    };

    let (hi, history) = floats("history_m")?
        .ok_or_else(|| OipError::bad("inputs", "the input history_m (FP32 [targets, history_steps, 2]) is required"))?;
    dims(hi, &history.shape, &[(2, 2, "x, y")])?;
    let (targets, steps) = (history.shape[0], history.shape[1]);
    if targets == 0 || targets > predict::MAX_TARGETS {
        return Err(OipError::bad(format!("inputs[{hi}].shape"), format!("needs 1–{} targets (got {targets})", predict::MAX_TARGETS)));
    }
    let heading = floats("heading_rad")?
        .map(|(i, t)| dims(i, &t.shape, &[(0, targets, "targets"), (1, steps, "history steps")]).map(|_| t))
        .transpose()?;
    let target_class = classes("target_class")?.map(|(i, t)| dims(i, &t.shape, &[(0, targets, "targets")]).map(|_| t.data)).transpose()?;
    let future =
        floats("observed_future_m")?.map(|(i, t)| dims(i, &t.shape, &[(0, targets, "targets"), (2, 2, "x, y")]).map(|_| t)).transpose()?;
    let context = floats("context_m")?;
    let context_n = context.as_ref().map(|(i, t)| dims(*i, &t.shape, &[(2, 2, "x, y")]).map(|_| (t.shape[0], t.shape[1]))).transpose()?;
    let need_context = |name: &str, i: usize| OipError::bad(format!("inputs[{i}].name"), format!("{name} needs the input context_m"));
    let context_valid = match get("context_valid") {
        None => None,
        Some((i, input)) => {
            let (n, s) = context_n.ok_or_else(|| need_context("context_valid", i))?;
            let t = tensor_of(i, input, "BOOL", 2, Value::as_bool, "true or false")?;
            dims(i, &t.shape, &[(0, n, "context tracks"), (1, s, "context steps")])?;
            Some(t.data)
        }
    };
    let context_class = match classes("context_class")? {
        None => None,
        Some((i, t)) => {
            let (n, _) = context_n.ok_or_else(|| need_context("context_class", i))?;
            dims(i, &t.shape, &[(0, n, "context tracks")])?;
            Some(t.data)
        }
    };
    let signals = match (strings("signal_groups")?, strings("signal_states")?) {
        (None, None) => None,
        (Some((i, _)), None) => return Err(OipError::bad(format!("inputs[{i}].name"), "signal_groups needs the input signal_states")),
        (None, Some((i, _))) => return Err(OipError::bad(format!("inputs[{i}].name"), "signal_states needs the input signal_groups")),
        (Some((_, groups)), Some((i, states))) => {
            dims(i, &states.shape, &[(0, groups.shape[0], "signal groups")])?;
            Some((groups.data, states))
        }
    };
    Ok(Decoded {
        has_future: future.is_some(),
        history,
        heading,
        target_class,
        future,
        context: context.map(|(_, t)| t),
        context_valid,
        context_class,
        signals,
    })
}

impl Decoded {
    /// The `/v1/predict` request these tensors describe at `site_id`.
    pub(super) fn into_request(self, site_id: String, p: &InferParameters) -> PredictRequest {
        let t0 = p.t0_s.unwrap_or(0.0);
        let at = |k: usize| t0 + k as f64 * DT_S;
        let point = |t: &Tensor<f64>, row: usize, k: usize| {
            let base = (row * t.shape[1] + k) * 2;
            (t.data[base], t.data[base + 1])
        };
        let (targets_n, steps) = (self.history.shape[0], self.history.shape[1]);
        let targets = (0..targets_n)
            .map(|j| TargetInput {
                id: format!("target-{j}"),
                class: self.target_class.as_ref().map_or(AgentClass::Car, |c| c[j]),
                history: (0..steps)
                    .map(|k| {
                        let (x_m, y_m) = point(&self.history, j, k);
                        let heading_rad = self.heading.as_ref().map(|h| h.data[j * steps + k]);
                        Sample { t_s: at(k), x_m, y_m, heading_rad, speed_mps: None }
                    })
                    .collect(),
                observed_future: self.future.as_ref().map(|f| {
                    (0..f.shape[1])
                        .map(|k| {
                            let (x_m, y_m) = point(f, j, k);
                            Sample { t_s: at(steps + k), x_m, y_m, heading_rad: None, speed_mps: None }
                        })
                        .collect()
                }),
            })
            .collect();
        let tracks = self
            .context
            .as_ref()
            .map(|c| {
                let s = c.shape[1];
                (0..c.shape[0])
                    .map(|n| Track {
                        id: format!("context-{n}"),
                        class: self.context_class.as_ref().map_or(AgentClass::Car, |cl| cl[n]),
                        samples: (0..s)
                            .filter(|&k| self.context_valid.as_ref().is_none_or(|v| v[n * s + k]))
                            .map(|k| {
                                let (x_m, y_m) = point(c, n, k);
                                Sample { t_s: at(k), x_m, y_m, heading_rad: None, speed_mps: None }
                            })
                            .collect(),
                    })
                    .collect()
            })
            .unwrap_or_default();
        let signals = self
            .signals
            .map(|(groups, states)| {
                let s = states.shape[1];
                groups
                    .into_iter()
                    .enumerate()
                    .map(|(g, group_id)| {
                        let mut changes: Vec<SignalChange> = Vec::new();
                        for k in 0..s {
                            let raw = &states.data[g * s + k];
                            if !raw.is_empty() && changes.last().is_none_or(|c| c.raw_state != *raw) {
                                changes.push(SignalChange { t_s: at(k), raw_state: raw.clone() });
                            }
                        }
                        SignalLog { group_id, changes }
                    })
                    .collect()
            })
            .unwrap_or_default();
        PredictRequest {
            site_id,
            horizon_steps: p.horizon_steps.unwrap_or(DEFAULT_HORIZON_STEPS),
            samples: p.samples.unwrap_or(DEFAULT_SAMPLES),
            seed: p.seed,
            targets,
            context: ContextInput { tracks, signals },
            format: None,
        }
    }
}

/// The answer's samples as the tensors in `wanted`.
pub(super) fn encode(answer: &crate::serve::PredictResponse, wanted: &[&'static str]) -> Vec<ResponseOutput> {
    let (t, n, h) = (answer.targets.len(), answer.samples as usize, answer.horizon_steps as usize);
    let samples = || answer.targets.iter().flat_map(|target| target.samples.iter());
    wanted
        .iter()
        .filter_map(|&name| {
            let (shape, data): (Vec<usize>, Vec<f32>) = match name {
                "trajectories_m" => {
                    (vec![t, n, h, 2], samples().flat_map(|s| s.trajectory.iter().flat_map(|p| [p.x_m as f32, p.y_m as f32])).collect())
                }
                "headings_rad" => (vec![t, n, h], samples().flat_map(|s| s.trajectory.iter().map(|p| p.heading_rad as f32)).collect()),
                "log_likelihood_nats" => (vec![t, n], samples().map(|s| s.log_likelihood as f32).collect()),
                _ => {
                    let nll: Option<Vec<f32>> = answer.targets.iter().map(|target| target.observed_future_nll.map(|v| v as f32)).collect();
                    (vec![t], nll?)
                }
            };
            Some(ResponseOutput { name, shape, datatype: "FP32", data })
        })
        .collect()
}
