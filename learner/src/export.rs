//! Our own ONNX writer for the deployable path (tract_onnx's protobuf types, prost encoding).
//!
//! Graph (opset 17), batch dimension symbolic:
//! `obs [B, obs_dim]` -> Sub(mean) -> Div(std) -> (MatMul, Add, Elu)* -> MatMul, Add -> `actions [B, 12]`;
//! `state_in [B, S]` -> Identity -> `state_out [B, S]` (S = 0 for the MLP: the state is
//! explicit even when empty, so the deploy loop never changes shape when the PS-Net lands);
//! `log_std [12]` as a constant output. The manifest sits in `metadata_props`. [`Graph`]
//! (fresh names, Linear/MLP/LayerNorm/Reshape/Slice helpers) is the builder both this and
//! `export_psnet` write with.
use crate::model::{ActorCritic, Mlp, Normalizer};
use crate::optim::host;
use burn::module::Module;
use burn::nn::{LayerNorm, Linear};
use gallop_proto::pb::Manifest;
use gallop_proto::snapshot::MANIFEST_KEY;
use prost::Message;
use tract_onnx::pb::tensor_shape_proto::{Dimension, dimension};
use tract_onnx::pb::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, StringStringEntryProto,
    TensorProto, TensorShapeProto, TypeProto, ValueInfoProto, type_proto,
};

/// ONNX tensor names of the deployable graph.
pub mod names {
    /// Policy observation input.
    pub const OBS: &str = "obs";
    /// Recurrent state input.
    pub const STATE_IN: &str = "state_in";
    /// Action means output.
    pub const ACTIONS: &str = "actions";
    /// Recurrent state output.
    pub const STATE_OUT: &str = "state_out";
    /// Log-std output.
    pub const LOG_STD: &str = "log_std";
}

const FLOAT: i32 = 1;

pub(crate) fn initializer(name: &str, dims: &[usize], data: &[f32]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: FLOAT,
        raw_data: data.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

pub(crate) fn value_info(name: &str, dims: &[Option<usize>]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| Dimension {
            value: Some(match d {
                Some(v) => dimension::Value::DimValue(*v as i64),
                None => dimension::Value::DimParam("batch".into()),
            }),
            ..Default::default()
        })
        .collect();
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: FLOAT,
                shape: Some(TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

pub(crate) fn node(
    op: &str,
    inputs: &[&str],
    output: &str,
    attrs: Vec<AttributeProto>,
) -> NodeProto {
    NodeProto {
        op_type: op.into(),
        name: format!("{op}_{output}"),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        attribute: attrs,
        ..Default::default()
    }
}

/// The networks' LayerNorm epsilon.
const LN_EPS: f32 = crate::fused::LAYER_NORM_EPS as f32;

/// Accumulates nodes and initializers with fresh names.
pub(crate) struct Graph {
    pub(crate) nodes: Vec<NodeProto>,
    pub(crate) inits: Vec<TensorProto>,
    next: usize,
}

pub(crate) fn ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto { name: name.into(), r#type: 7, ints: v.to_vec(), ..Default::default() }
}

pub(crate) fn int(name: &str, v: i64) -> AttributeProto {
    AttributeProto { name: name.into(), r#type: 2, i: v, ..Default::default() }
}

impl Graph {
    /// An empty graph.
    pub(crate) fn new() -> Self {
        Self { nodes: Vec::new(), inits: Vec::new(), next: 0 }
    }

    pub(crate) fn fresh(&mut self, hint: &str) -> String {
        self.next += 1;
        format!("{hint}_{}", self.next)
    }

    pub(crate) fn constant(&mut self, hint: &str, dims: &[usize], data: &[f32]) -> String {
        let name = self.fresh(hint);
        self.inits.push(initializer(&name, dims, data));
        name
    }

    pub(crate) fn int64s(&mut self, hint: &str, v: &[i64]) -> String {
        let name = self.fresh(hint);
        self.inits.push(TensorProto {
            name: name.clone(),
            dims: vec![v.len() as i64],
            data_type: 7,
            raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ..Default::default()
        });
        name
    }

    pub(crate) fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>) -> String {
        let out = self.fresh(&op.to_lowercase());
        self.nodes.push(node(op, inputs, &out, attrs));
        out
    }

    /// `op` writing to the given output name.
    pub(crate) fn op_to(&mut self, op: &str, inputs: &[&str], out: &str) {
        self.nodes.push(node(op, inputs, out, vec![]));
    }

    pub(crate) fn linear(&mut self, x: &str, l: &Linear) -> String {
        let w = l.weight.val();
        let w = self.constant("w", &w.dims(), &host(w));
        let mm = self.op("MatMul", &[x, &w], vec![]);
        match &l.bias {
            Some(b) => {
                let b = b.val();
                let b = self.constant("b", &b.dims(), &host(b));
                self.op("Add", &[&mm, &b], vec![])
            }
            None => mm,
        }
    }

    /// ELU (alpha 1) as `max(x, exp(min(x, 0)) - 1)`: equal to it everywhere (e^x - 1 >= x,
    /// with equality only at 0), and four vectorised elementwise ops in tract where its
    /// `Elu` becomes a compare-and-select.
    pub(crate) fn elu(&mut self, x: &str) -> String {
        let zero = self.constant("zero", &[], &[0.0]);
        let one = self.constant("one", &[], &[1.0]);
        let neg = self.op("Min", &[x, &zero], vec![]);
        let e = self.op("Exp", &[&neg], vec![]);
        let em1 = self.op("Sub", &[&e, &one], vec![]);
        self.op("Max", &[x, &em1], vec![])
    }

    pub(crate) fn mlp(&mut self, x: &str, m: &Mlp) -> String {
        let mut x = x.to_string();
        for (i, l) in m.layers.iter().enumerate() {
            x = self.linear(&x, l);
            if i + 1 < m.layers.len() {
                x = self.elu(&x);
            }
        }
        x
    }

    pub(crate) fn reshape(&mut self, x: &str, shape: &[i64]) -> String {
        let s = self.int64s("shape", shape);
        self.op("Reshape", &[x, &s], vec![])
    }

    pub(crate) fn transpose(&mut self, x: &str, perm: &[i64]) -> String {
        self.op("Transpose", &[x], vec![ints("perm", perm)])
    }

    pub(crate) fn slice(&mut self, x: &str, axis: i64, start: i64, end: i64) -> String {
        let (s, e, a) = (
            self.int64s("start", &[start]),
            self.int64s("end", &[end]),
            self.int64s("axis", &[axis]),
        );
        self.op("Slice", &[x, &s, &e, &a], vec![])
    }

    pub(crate) fn mean(&mut self, x: &str, axis: i64, keep: bool) -> String {
        self.op("ReduceMean", &[x], vec![ints("axes", &[axis]), int("keepdims", keep as i64)])
    }

    /// ONNX LayerNormalization (opset 17) over the last axis, epsilon as burn's.
    pub(crate) fn layer_norm(&mut self, x: &str, ln: &LayerNorm) -> String {
        let g = ln.gamma.val();
        let d = g.dims()[0];
        let g = self.constant("gamma", &[d], &host(g));
        let b = match &ln.beta {
            Some(b) => self.constant("beta", &[d], &host(b.val())),
            None => self.constant("beta", &[d], &vec![0.0; d]),
        };
        let eps =
            AttributeProto { name: "epsilon".into(), r#type: 1, f: LN_EPS, ..Default::default() };
        self.op("LayerNormalization", &[x, &g, &b], vec![int("axis", -1), eps])
    }
}

/// Serialises the deployable policy: normaliser + actor MLP + log-std, with `manifest`
/// (its `history_len` set to the frames the actor reads). A teacher (`manifest.scan_dim`
/// > 0) takes its terrain scan as a second input, joined after the observation.
pub fn export_onnx(
    model: &ActorCritic,
    obs_norm: Option<&Normalizer>,
    manifest: &Manifest,
) -> Vec<u8> {
    let input_dim = model.actor.layers[0].weight.val().dims()[0];
    let scan_dim = manifest.scan_dim as usize;
    let obs_dim = input_dim - scan_dim;
    let manifest = &Manifest {
        history_len: (obs_dim / gallop_proto::obs_spec::FRAME_DIM) as u32,
        ..manifest.clone()
    };
    let mut g = Graph::new();
    let mut x = names::OBS.to_string();
    if scan_dim > 0 {
        x = g.op("Concat", &[&x, gallop_proto::obs_spec::SCAN_INPUT], vec![int("axis", 1)]);
    }
    let obs_dim = input_dim;
    if let Some(n) = obs_norm {
        let mean: Vec<f32> = n.mean.iter().map(|&m| m as f32).collect();
        let mean = g.constant("obs_mean", &[obs_dim], &mean);
        let std = g.constant("obs_std", &[obs_dim], &n.std());
        let centred = g.op("Sub", &[&x, &mean], vec![]);
        x = g.op("Div", &[&centred, &std], vec![]);
    }
    let a = g.mlp(&x, &model.actor);
    g.op_to("Identity", &[&a], names::ACTIONS);
    let log_std = host(model.log_std.val());
    let na = log_std.len();
    let ls = g.constant("log_std_value", &[na], &log_std);
    g.op_to("Identity", &[&ls], names::LOG_STD);
    g.op_to("Identity", &[names::STATE_IN], names::STATE_OUT);
    let state_dim = manifest.recurrent_state_shape.iter().product::<u32>() as usize;
    let mut inputs = vec![value_info(names::OBS, &[None, Some(input_dim - scan_dim)])];
    if scan_dim > 0 {
        inputs.push(value_info(gallop_proto::obs_spec::SCAN_INPUT, &[None, Some(scan_dim)]));
    }
    inputs.push(value_info(names::STATE_IN, &[None, Some(state_dim)]));
    let outputs = vec![
        value_info(names::ACTIONS, &[None, Some(na)]),
        value_info(names::STATE_OUT, &[None, Some(state_dim)]),
        value_info(names::LOG_STD, &[Some(na)]),
    ];
    model_bytes(g.nodes, g.inits, inputs, outputs, manifest)
}

/// A policy exported elsewhere made a Gallop snapshot: an ONNX with one observation input
/// `[B, k x FRAME_DIM]` (the last k frames of the same frame layout, oldest first; the
/// official Lite3 policy takes one) and one action output `[B, 12]`. Its graph stays as it
/// is; the empty recurrent state is passed through, `log_std` (the same for every joint) is
/// a constant output, the batch dimension becomes symbolic (shape annotations inside the
/// graph are dropped so a batch-1 export runs at any batch), and `manifest` goes in the
/// metadata with the model's tensor names and `history_len = k`.
pub fn adopt_onnx(foreign: &[u8], mut manifest: Manifest, log_std: f32) -> Result<Vec<u8>, String> {
    use gallop_proto::obs_spec::{FRAME_DIM, HISTORY_LEN, NUM_JOINTS};
    let mut model = ModelProto::decode(foreign).map_err(|e| format!("not an ONNX model: {e}"))?;
    let graph = model.graph.as_mut().ok_or("the model has no graph")?;
    let weights: std::collections::HashSet<String> =
        graph.initializer.iter().map(|t| t.name.clone()).collect();
    graph.input.retain(|v| !weights.contains(&v.name));
    let dims = |v: &ValueInfoProto| -> Vec<Option<i64>> {
        let shape = v.r#type.as_ref().and_then(|t| match &t.value {
            Some(type_proto::Value::TensorType(t)) => t.shape.as_ref(),
            _ => None,
        });
        shape
            .map(|s| {
                s.dim
                    .iter()
                    .map(|d| match d.value {
                        Some(dimension::Value::DimValue(x)) => Some(x),
                        _ => None,
                    })
                    .collect()
            })
            .unwrap_or_default()
    };
    let [input] = graph.input.as_mut_slice() else {
        return Err(format!(
            "expected one input (the observation), found {}: {:?}",
            graph.input.len(),
            graph.input.iter().map(|v| &v.name).collect::<Vec<_>>()
        ));
    };
    let [output] = graph.output.as_mut_slice() else {
        return Err(format!(
            "expected one output (the actions), found {}: {:?}",
            graph.output.len(),
            graph.output.iter().map(|v| &v.name).collect::<Vec<_>>()
        ));
    };
    let obs_dim = match dims(input)[..] {
        [_, Some(d)]
            if d > 0
                && (d as usize).is_multiple_of(FRAME_DIM)
                && d as usize / FRAME_DIM <= HISTORY_LEN =>
        {
            d as usize
        }
        ref d => {
            return Err(format!(
                "input {} has shape {d:?}: expected [batch, k x {FRAME_DIM}] with 1 <= k <= {HISTORY_LEN}",
                input.name
            ));
        }
    };
    match dims(output)[..] {
        [_, Some(d)] if d as usize == NUM_JOINTS => {}
        ref d => {
            return Err(format!(
                "output {} has shape {d:?}: expected [batch, {NUM_JOINTS}]",
                output.name
            ));
        }
    }
    *input = value_info(&input.name, &[None, Some(obs_dim)]);
    *output = value_info(&output.name, &[None, Some(NUM_JOINTS)]);
    let taken: std::collections::HashSet<&str> = graph
        .node
        .iter()
        .flat_map(|n| n.output.iter().chain(&n.input))
        .map(String::as_str)
        .chain(weights.iter().map(String::as_str))
        .collect();
    if let Some(clash) = [names::STATE_IN, names::STATE_OUT, names::LOG_STD, "log_std_value"]
        .into_iter()
        .find(|n| taken.contains(n))
    {
        return Err(format!("the model already has a tensor named {clash}"));
    }
    manifest.input_name = input.name.clone();
    manifest.output_name = output.name.clone();
    graph.value_info.clear();
    graph.initializer.push(initializer("log_std_value", &[NUM_JOINTS], &[log_std; NUM_JOINTS]));
    graph.node.push(node("Identity", &["log_std_value"], names::LOG_STD, vec![]));
    graph.node.push(node("Identity", &[names::STATE_IN], names::STATE_OUT, vec![]));
    graph.input.push(value_info(names::STATE_IN, &[None, Some(0)]));
    graph.output.push(value_info(names::STATE_OUT, &[None, Some(0)]));
    graph.output.push(value_info(names::LOG_STD, &[Some(NUM_JOINTS)]));
    manifest.state_input_name = names::STATE_IN.into();
    manifest.state_output_name = names::STATE_OUT.into();
    manifest.log_std_name = names::LOG_STD.into();
    manifest.history_len = (obs_dim / FRAME_DIM) as u32;
    manifest.recurrent_state_shape = vec![0];
    model.metadata_props.retain(|p| p.key != MANIFEST_KEY);
    model.metadata_props.push(StringStringEntryProto {
        key: MANIFEST_KEY.into(),
        value: serde_json::to_string(&manifest).expect("manifest serialises"),
    });
    Ok(model.encode_to_vec())
}

/// A one-layer policy `actions = obs W + b` (`w` is `[obs_dim, 12]` row-major) as another
/// exporter writes it: batch fixed at 1, one input `obs`, one output `actions`, a shape
/// annotation inside, no state, no log-std and no manifest. For tests of [`adopt_onnx`].
pub fn foreign_linear_onnx(obs_dim: usize, w: &[f32], b: &[f32]) -> Vec<u8> {
    let nodes = vec![
        node("MatMul", &["obs", "W"], "xw", vec![]),
        node("Add", &["xw", "b"], "actions", vec![]),
    ];
    let graph = GraphProto {
        name: "torch_jit".into(),
        node: nodes,
        initializer: vec![initializer("W", &[obs_dim, 12], w), initializer("b", &[12], b)],
        input: vec![value_info("obs", &[Some(1), Some(obs_dim)])],
        output: vec![value_info("actions", &[Some(1), Some(12)])],
        value_info: vec![value_info("xw", &[Some(1), Some(12)])],
        ..Default::default()
    };
    let model = ModelProto {
        ir_version: 8,
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: 17 }],
        producer_name: "pytorch".into(),
        graph: Some(graph),
        ..Default::default()
    };
    model.encode_to_vec()
}

/// An opset-17 model of the given graph, with `manifest` in `metadata_props`, as bytes.
pub(crate) fn model_bytes(
    nodes: Vec<NodeProto>,
    inits: Vec<TensorProto>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
    manifest: &Manifest,
) -> Vec<u8> {
    let graph = GraphProto {
        name: "gallop_policy".into(),
        node: nodes,
        initializer: inits,
        input: inputs,
        output: outputs,
        ..Default::default()
    };
    let model_proto = ModelProto {
        ir_version: 8,
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: 17 }],
        producer_name: "gallop".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(graph),
        metadata_props: vec![StringStringEntryProto {
            key: MANIFEST_KEY.into(),
            value: serde_json::to_string(manifest).expect("manifest serialises"),
        }],
        ..Default::default()
    };
    model_proto.encode_to_vec()
}

/// The manifest of the Lite3 policy for the given robot settings.
pub struct ManifestInputs<'a> {
    /// Joint names in order.
    pub joint_names: Vec<String>,
    /// Default joint pose.
    pub default_joint_pos: &'a [f32],
    /// Action scale per joint.
    pub action_scale: &'a [f32],
    /// kp per joint.
    pub kp: &'a [f32],
    /// kd per joint.
    pub kd: &'a [f32],
    /// Torque limit per joint.
    pub torque_limits: &'a [f32],
    /// Physics dt.
    pub sim_dt: f32,
    /// Decimation.
    pub decimation: u32,
    /// Raw action clip.
    pub action_clip: f32,
}

/// Builds the robot contract carried by every snapshot.
pub fn manifest(m: &ManifestInputs, state_shape: Vec<u32>) -> Manifest {
    use gallop_proto::obs_spec::{DEFAULT_SCALES, HISTORY_LEN, frame_layout};
    Manifest {
        robot: "lite3".into(),
        joint_names: m.joint_names.clone(),
        default_joint_pos: m.default_joint_pos.to_vec(),
        action_scale: m.action_scale.to_vec(),
        kp: m.kp.to_vec(),
        kd: m.kd.to_vec(),
        control_dt: m.sim_dt * m.decimation as f32,
        sim_dt: m.sim_dt,
        decimation: m.decimation,
        obs_layout: frame_layout(&DEFAULT_SCALES),
        history_len: HISTORY_LEN as u32,
        recurrent_state_shape: state_shape,
        input_name: names::OBS.into(),
        state_input_name: names::STATE_IN.into(),
        output_name: names::ACTIONS.into(),
        state_output_name: names::STATE_OUT.into(),
        log_std_name: names::LOG_STD.into(),
        action_clip: m.action_clip,
        torque_limits: m.torque_limits.to_vec(),
        ..Default::default()
    }
}

/// A Lite3 manifest (official joint names and order, the default pose, kp 30 / kd 1, the
/// legged_gym action scales, the URDF's joint limits), for tests and benchmarks that need a
/// snapshot but no robot file.
pub fn test_manifest(state_shape: Vec<u32>) -> Manifest {
    let q0: Vec<f32> = (0..12).map(|j| [0.0, -0.65, 1.3][j % 3]).collect();
    let sc: Vec<f32> = (0..12).map(|j| [0.125, 0.25, 0.25][j % 3]).collect();
    let mut m = manifest(
        &ManifestInputs {
            joint_names: gallop_proto::obs_spec::LITE3_JOINTS
                .iter()
                .map(|s| s.to_string())
                .collect(),
            default_joint_pos: &q0,
            action_scale: &sc,
            kp: &[30.0; 12],
            kd: &[1.0; 12],
            torque_limits: &[24.0; 12],
            sim_dt: 0.005,
            decimation: 4,
            action_clip: 100.0,
        },
        state_shape,
    );
    // The Lite3's limits (configs/robots/lite3.urdf): HipX, HipY, Knee.
    m.joint_lower = (0..12).map(|j| [-0.523, -2.67, 0.524][j % 3]).collect();
    m.joint_upper = (0..12).map(|j| [0.523, 0.314, 2.792][j % 3]).collect();
    m
}

/// Host forward of the exported path (normaliser + actor), for tests against tract.
pub fn reference_forward(
    model: &ActorCritic,
    obs_norm: Option<&Normalizer>,
    obs: &[f32],
) -> Vec<f32> {
    let mut x = obs.to_vec();
    if let Some(n) = obs_norm {
        n.apply(&mut x);
    }
    let m = model.valid();
    let device = m.log_std.val().device();
    let rows = x.len() / m.actor.layers[0].weight.val().dims()[0];
    let t = burn::tensor::Tensor::<2>::from_data(
        burn::tensor::TensorData::new(x, [rows, obs.len() / rows]),
        &device,
    );
    host(m.act(t))
}
