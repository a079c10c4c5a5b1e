//! The default backend: tract-onnx, one optimized plan per graph at the contract's fixed shapes, and a
//! per-operator profile of that plan for `ascore bench inference --profile`.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tract_onnx::pb::ModelProto;
use tract_onnx::prelude::{
    DatumExt, Framework, InferenceFact, InferenceModelExt, IntoRunnable, TValue, TVec, Tensor,
    TypedSimplePlan, TypedSimpleState, tract_ndarray, tvec,
};

use super::backend::{GraphSpec, InferenceBackend, check_output_shape, short};
use crate::Error;

/// tract-onnx with one optimized plan at fixed shapes.
pub struct TractBackend {
    plan: Arc<TypedSimplePlan>,
    spec: GraphSpec,
    /// Run states kept between queries: a state holds per-operator scratch that a fresh one would allocate
    /// again (`SimplePlan::run` builds a new state for every call). At most one per concurrent query.
    states: Mutex<Vec<TypedSimpleState>>,
}

impl TractBackend {
    /// Builds the plan for `proto` (whose inputs and outputs are exactly `spec`'s) at `spec`'s input shape.
    pub fn new(proto: &ModelProto, spec: &GraphSpec) -> Result<Self, Error> {
        let invalid = |stage: &str, e: tract_onnx::prelude::TractError| {
            Error::InvalidModel(format!("{stage}: {}", short(format!("{e:#}"))))
        };
        let model = tract_onnx::onnx()
            .model_for_proto_model(proto)
            .map_err(|e| invalid("cannot translate graph", e))?;
        let inputs = model.input_outlets().map_err(|e| invalid("inputs", e))?.len();
        let outputs = model.output_outlets().map_err(|e| invalid("outputs", e))?.len();
        if inputs != 1 || outputs != spec.outputs.len() {
            return Err(Error::InvalidModel(format!(
                "graph has {inputs} inputs and {outputs} outputs, expected 1 and {}",
                spec.outputs.len()
            )));
        }
        let fact: InferenceFact = f32::fact(&spec.input.1).into();
        let typed = model
            .with_input_fact(0, fact)
            .and_then(|m| m.into_typed())
            .and_then(|m| m.into_decluttered())
            .map_err(|e| invalid("cannot build a plan at the contract's input size", e))?;
        let plan = typed
            .into_optimized()
            .and_then(|m| m.into_runnable())
            .map_err(|e| invalid("cannot build a plan at the contract's input size", e))?;
        Ok(Self { plan, spec: spec.clone(), states: Mutex::new(Vec::new()) })
    }

    fn input(&self, input: &[f32]) -> Result<TVec<TValue>, Error> {
        let shape = &self.spec.input.1;
        let array = tract_ndarray::ArrayD::from_shape_vec(shape.as_slice(), input.to_vec())
            .map_err(|e| Error::Inference(format!("input does not have shape {shape:?}: {e}")))?;
        Ok(tvec!(Tensor::from(array).into()))
    }

    fn take_state(&self) -> Result<TypedSimpleState, Error> {
        let reused =
            self.states.lock().map_err(|_| Error::Internal("tract state pool poisoned".into()))?.pop();
        match reused {
            Some(state) => Ok(state),
            None => TypedSimpleState::new(&self.plan).map_err(|e| Error::Inference(short(e))),
        }
    }

    fn read_outputs(&self, outputs: TVec<TValue>) -> Result<Vec<Vec<f32>>, Error> {
        self.spec
            .outputs
            .iter()
            .zip(outputs.iter())
            .map(|((name, shape), value)| {
                let view = value.to_plain_array_view::<f32>().map_err(|e| Error::Inference(short(e)))?;
                check_output_shape(name, view.shape(), shape)?;
                Ok(view.iter().copied().collect())
            })
            .collect()
    }

    /// Runs the plan `runs` times and sums the time per operator kind (tract's op name: `Conv`, `EinSum`,
    /// `Softmax`, `OptMatMul`, ...) over the runs, with the number of nodes of each kind. Timing each node
    /// adds a few microseconds per node, so totals are slightly above a plain run's.
    pub fn profile(&self, input: &[f32], runs: usize) -> Result<Profile, Error> {
        let mut state = TypedSimpleState::new(&self.plan).map_err(|e| Error::Inference(short(e)))?;
        let mut by_op: BTreeMap<String, (Duration, usize)> = BTreeMap::new();
        let nodes = self.plan.model().nodes().len();
        let mut by_node = vec![Duration::ZERO; nodes];
        for run in 0..runs {
            let mut seen = vec![false; nodes];
            state
                .run_plan_with_eval(self.input(input)?, |session, op_state, node, inputs| {
                    let start = Instant::now();
                    let result = tract_onnx::tract_core::plan::eval(session, op_state, node, inputs);
                    let elapsed = start.elapsed();
                    by_node[node.id] += elapsed;
                    let entry = by_op.entry(node.op().name().to_string()).or_default();
                    entry.0 += elapsed;
                    if run == 0 && !seen[node.id] {
                        seen[node.id] = true;
                        entry.1 += 1;
                    }
                    result
                })
                .map_err(|e| Error::Inference(short(e)))?;
        }
        let per_run_ms = |d: Duration| d.as_secs_f64() * 1e3 / runs.max(1) as f64;
        let mut ops: Vec<OpProfile> = by_op
            .into_iter()
            .map(|(op, (total, nodes))| OpProfile { op, nodes, total_ms: per_run_ms(total) })
            .collect();
        ops.sort_by(|a, b| b.total_ms.total_cmp(&a.total_ms));
        let model = self.plan.model();
        let mut slowest: Vec<NodeProfile> = by_node
            .iter()
            .enumerate()
            .map(|(id, &total)| {
                let node = &model.nodes()[id];
                let output = model.outlet_fact(tract_onnx::prelude::OutletId::new(id, 0));
                NodeProfile {
                    name: node.name.clone(),
                    op: node.op().name().to_string(),
                    output: output.map(|f| format!("{f:?}")).unwrap_or_default(),
                    ms: per_run_ms(total),
                }
            })
            .collect();
        slowest.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        slowest.truncate(SLOWEST_NODES);
        Ok(Profile { ops, slowest })
    }
}

/// Nodes listed in [`Profile::slowest`].
const SLOWEST_NODES: usize = 25;

/// Where one plan spends its time.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Profile {
    /// Time per operator kind, slowest first.
    pub ops: Vec<OpProfile>,
    /// The slowest nodes.
    pub slowest: Vec<NodeProfile>,
}

/// Time of one node in [`TractBackend::profile`].
#[derive(Debug, Clone, serde::Serialize)]
pub struct NodeProfile {
    /// Node name (from the ONNX graph, with tract's suffixes).
    pub name: String,
    /// tract's operator name.
    pub op: String,
    /// Its first output's fact (type and shape).
    pub output: String,
    /// Milliseconds per run.
    pub ms: f64,
}

/// Time of one operator kind in [`TractBackend::profile`].
#[derive(Debug, Clone, serde::Serialize)]
pub struct OpProfile {
    /// tract's operator name.
    pub op: String,
    /// Nodes of this kind in the optimized plan.
    pub nodes: usize,
    /// Milliseconds per run, summed over the nodes.
    pub total_ms: f64,
}

impl InferenceBackend for TractBackend {
    fn name(&self) -> &'static str {
        "tract"
    }

    fn run(&self, input: &[f32]) -> Result<Vec<Vec<f32>>, Error> {
        let mut state = self.take_state()?;
        let outputs = state.run(self.input(input)?).map_err(|e| Error::Inference(short(e)))?;
        let read = self.read_outputs(outputs);
        if let Ok(mut states) = self.states.lock() {
            states.push(state);
        }
        read
    }
}
