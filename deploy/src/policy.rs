//! Runs a policy snapshot with tract.
//!
//! A snapshot is one ONNX file whose inputs are the policy observation `[B, obs_dim]`, for a
//! vision policy the depth image `[B, H, W]` (the manifest's `depth_shape`), for a teacher
//! the privileged terrain scan `[B, scan_dim]` (the manifest's `scan_dim`), and the
//! recurrent state `[B, state_dim]` (state_dim may be 0), and whose outputs are the action
//! means `[B, 12]`, the new recurrent state, optionally more (PS-Net's v_hat), and last the
//! per-joint log-std `[12]`. The robot contract (a [`Manifest`]) sits in the ONNX
//! `metadata_props` under [`MANIFEST_KEY`].
use gallop_proto::pb::Manifest;
pub use gallop_proto::snapshot::{MANIFEST_KEY, sha256_hex};
use tract_onnx::prelude::*;

/// Actions per robot: one per Lite3 joint.
const NUM_ACTIONS: usize = gallop_proto::obs_spec::NUM_JOINTS;

/// Why a snapshot could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The ONNX bytes did not parse or optimise.
    #[error("onnx: {0}")]
    Onnx(String),
    /// The digest did not match the bytes.
    #[error("sha256 mismatch: expected {expected}, got {actual}")]
    Digest {
        /// From the snapshot.
        expected: String,
        /// Of the bytes.
        actual: String,
    },
    /// An output had the wrong size.
    #[error("output {name}: {got} values, expected {want}")]
    Output {
        /// Tensor name.
        name: &'static str,
        /// Found.
        got: usize,
        /// Expected.
        want: usize,
    },
    /// An input had the wrong size.
    #[error("input {name}: {got} values, expected {want}")]
    Input {
        /// Tensor name.
        name: &'static str,
        /// Found.
        got: usize,
        /// Expected.
        want: usize,
    },
}

fn onnx_err(e: TractError) -> PolicyError {
    PolicyError::Onnx(format!("{e:#}"))
}

/// What one call of a policy reads, per robot of the batch: `obs` `[B, obs_dim]`, `depth`
/// `[B, H, W]` (vision policies; else empty), `scan` `[B, scan_dim]` (teachers; else empty)
/// and `state` `[B, state_dim]`.
#[derive(Debug, Clone, Copy)]
pub struct Inputs<'a> {
    /// The policy observation.
    pub obs: &'a [f32],
    /// The depth images.
    pub depth: &'a [f32],
    /// The privileged terrain scans.
    pub scan: &'a [f32],
    /// The recurrent states.
    pub state: &'a [f32],
}

/// A loaded policy for a fixed batch size. Cloning shares the optimised plan.
#[derive(Clone)]
pub struct Policy {
    plan: std::sync::Arc<TypedRunnableModel>,
    batch: usize,
    obs_dim: usize,
    state_dim: usize,
    /// `H x W` of the depth input (0: no depth input).
    depth_len: usize,
    scan_len: usize,
    /// The manifest read from the metadata.
    pub manifest: Manifest,
    /// Index of the `z_c` output, if the graph has one.
    z_c_output: Option<usize>,
}

/// One forward pass.
#[derive(Debug, Clone)]
pub struct PolicyOutput {
    /// `[B, 12]` action means.
    pub actions: Vec<f32>,
    /// `[B, state_dim]` next recurrent state.
    pub state: Vec<f32>,
    /// `[12]` log standard deviation of the Gaussian.
    pub log_std: Vec<f32>,
    /// `[B, z_c]` the estimated surroundings latent, for graphs with a `z_c` output (PS-Net);
    /// empty otherwise.
    pub z_c: Vec<f32>,
}

impl Policy {
    /// Loads `onnx` for batches of `batch` robots.
    ///
    /// tract can panic on malformed ONNX (`cargo fuzz run snapshot` found bytes that do:
    /// `fuzz/corpus/snapshot/crash-*`); such a panic is caught here and is an error like any
    /// other, so bad bytes never take down an actor or the deploy agent.
    pub fn load(onnx: &[u8], batch: usize) -> Result<Self, PolicyError> {
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| Self::load_unguarded(onnx, batch)))
            .unwrap_or_else(|panic| {
                let why = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_default();
                Err(PolicyError::Onnx(format!(
                    "the ONNX parser failed on these bytes (panicked: {why})"
                )))
            })
    }

    fn load_unguarded(onnx: &[u8], batch: usize) -> Result<Self, PolicyError> {
        let err = |e: TractError| PolicyError::Onnx(format!("{e:#}"));
        let proto = tract_onnx::onnx().proto_model_for_read(&mut &onnx[..]).map_err(err)?;
        let manifest_json = proto
            .metadata_props
            .iter()
            .find(|p| p.key == MANIFEST_KEY)
            .map(|p| p.value.clone())
            .ok_or_else(|| PolicyError::Onnx(format!("metadata_props has no {MANIFEST_KEY}")))?;
        let manifest: Manifest = serde_json::from_str(&manifest_json)
            .map_err(|e| PolicyError::Onnx(format!("manifest: {e}")))?;
        let obs_dim = manifest.obs_layout.iter().map(|f| f.size as usize).sum::<usize>()
            * manifest.history_len as usize;
        let state_dim = manifest.recurrent_state_shape.iter().product::<u32>() as usize;
        let depth: Vec<usize> = manifest.depth_shape.iter().map(|&d| d as usize).collect();
        let depth_len = if depth.is_empty() { 0 } else { depth.iter().product() };
        let mut facts = vec![f32::fact([batch, obs_dim])];
        if depth_len > 0 {
            if depth.len() != 2 {
                return Err(PolicyError::Onnx(format!(
                    "manifest depth_shape {depth:?}: expected [H, W]"
                )));
            }
            facts.push(f32::fact([batch, depth[0], depth[1]]));
        }
        let scan_len = manifest.scan_dim as usize;
        if scan_len > 0 {
            facts.push(f32::fact([batch, scan_len]));
        }
        facts.push(f32::fact([batch, state_dim]));
        let mut model = tract_onnx::onnx().model_for_proto_model(&proto).map_err(err)?;
        for (i, f) in facts.into_iter().enumerate() {
            model = model.with_input_fact(i, f.into()).map_err(err)?;
        }
        let z_c_output =
            proto.graph.as_ref().and_then(|g| g.output.iter().position(|o| o.name == "z_c"));
        let model = model.into_optimized().map_err(err)?;
        // The outputs the agent reads: actions [B, 12], the state [B, state_dim], and last
        // the log-std [12] (`cargo fuzz run snapshot` found a model with 5400 "actions").
        let outputs = model.output_outlets().map_err(err)?.len();
        if outputs < 3 {
            return Err(PolicyError::Onnx(format!(
                "{outputs} outputs: expected actions, state, ..., log_std"
            )));
        }
        for (i, want) in [
            (0, vec![batch, NUM_ACTIONS]),
            (1, vec![batch, state_dim]),
            (outputs - 1, vec![NUM_ACTIONS]),
        ] {
            let fact = model.output_fact(i).map_err(err)?;
            if let Some(shape) = fact.shape.as_concrete()
                && shape != want.as_slice()
            {
                return Err(PolicyError::Onnx(format!(
                    "output {i} has shape {shape:?}, expected {want:?}"
                )));
            }
        }
        let model = model.into_runnable().map_err(err)?;
        Ok(Self {
            plan: model,
            batch,
            obs_dim,
            state_dim,
            depth_len,
            scan_len,
            manifest,
            z_c_output,
        })
    }

    /// Verifies `sha256` against `onnx`, then loads it.
    pub fn load_verified(onnx: &[u8], sha256: &str, batch: usize) -> Result<Self, PolicyError> {
        Self::check_digest(onnx, sha256)?;
        Self::load(onnx, batch)
    }

    /// Whether `onnx` has the announced sha256 (lower-case hex).
    pub fn check_digest(onnx: &[u8], sha256: &str) -> Result<(), PolicyError> {
        let actual = sha256_hex(onnx);
        if actual != sha256 {
            return Err(PolicyError::Digest { expected: sha256.to_string(), actual });
        }
        Ok(())
    }

    /// Policy input size per robot.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Recurrent state size per robot.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// Depth values per robot the policy takes (0: proprioceptive policy).
    pub fn depth_len(&self) -> usize {
        self.depth_len
    }

    /// Privileged terrain-scan values per robot the policy takes (0: not a teacher).
    pub fn scan_len(&self) -> usize {
        self.scan_len
    }

    /// Runs a proprioceptive policy on `obs` (`[B, obs_dim]`) and `state` (`[B, state_dim]`).
    pub fn run(&self, obs: &[f32], state: &[f32]) -> Result<PolicyOutput, PolicyError> {
        self.run_with_depth(obs, &[], state)
    }

    /// Runs the policy; `depth` (`[B, H, W]`) is required by vision policies and ignored
    /// (pass `&[]`) by proprioceptive ones.
    pub fn run_with_depth(
        &self,
        obs: &[f32],
        depth: &[f32],
        state: &[f32],
    ) -> Result<PolicyOutput, PolicyError> {
        self.run_inputs(&Inputs { obs, depth, scan: &[], state })
    }

    /// Runs the policy on every input it may take (those it does not take are ignored).
    pub fn run_inputs(&self, inputs: &Inputs) -> Result<PolicyOutput, PolicyError> {
        let out = self.plan.run(self.inputs(inputs)?).map_err(onnx_err)?;
        let take = |i: usize| -> Result<Vec<f32>, PolicyError> {
            Ok(out[i].to_plain_array_view::<f32>().map_err(onnx_err)?.iter().copied().collect())
        };
        let z_c = match self.z_c_output {
            Some(i) => take(i)?,
            None => Vec::new(),
        };
        let (actions, state, log_std) = (take(0)?, take(1)?, take(out.len() - 1)?);
        for (name, got, want) in [
            ("actions", actions.len(), self.batch * NUM_ACTIONS),
            ("state", state.len(), self.batch * self.state_dim),
            ("log_std", log_std.len(), NUM_ACTIONS),
        ] {
            if got != want {
                return Err(PolicyError::Output { name, got, want });
            }
        }
        Ok(PolicyOutput { actions, state, log_std, z_c })
    }

    /// Where a call's time goes: runs the policy `iters` times on these inputs and returns,
    /// per node of tract's optimised graph, its op kind, its name and its mean seconds per
    /// call, slowest first.
    pub fn profile(
        &self,
        obs: &[f32],
        depth: &[f32],
        state: &[f32],
        iters: usize,
    ) -> Result<Vec<(String, String, f64)>, PolicyError> {
        let mut st = TypedSimpleState::new(&self.plan).map_err(onnx_err)?;
        let mut by_node = std::collections::BTreeMap::<(String, String), f64>::new();
        for _ in 0..iters {
            let inputs = self.inputs(&Inputs { obs, depth, scan: &[], state })?;
            st.run_plan_with_eval(inputs, |ctx, op_state, node, input| {
                let t0 = std::time::Instant::now();
                let r = tract_onnx::tract_core::plan::eval(ctx, op_state, node, input);
                *by_node.entry((node.op().name().to_string(), node.name.clone())).or_default() +=
                    t0.elapsed().as_secs_f64();
                r
            })
            .map_err(onnx_err)?;
        }
        let mut v: Vec<_> =
            by_node.into_iter().map(|((op, name), t)| (op, name, t / iters as f64)).collect();
        v.sort_by(|a, b| b.2.total_cmp(&a.2));
        Ok(v)
    }

    fn inputs(&self, inputs: &Inputs) -> Result<TVec<TValue>, PolicyError> {
        let Inputs { obs, depth, scan, state } = *inputs;
        if obs.len() != self.batch * self.obs_dim {
            return Err(PolicyError::Input {
                name: "obs",
                got: obs.len(),
                want: self.batch * self.obs_dim,
            });
        }
        if state.len() != self.batch * self.state_dim {
            return Err(PolicyError::Input {
                name: "state",
                got: state.len(),
                want: self.batch * self.state_dim,
            });
        }
        let o = tract_ndarray::Array2::from_shape_vec((self.batch, self.obs_dim), obs.to_vec())
            .expect("checked");
        let s = tract_ndarray::Array2::from_shape_vec((self.batch, self.state_dim), state.to_vec())
            .expect("checked");
        let mut inputs: TVec<TValue> = tvec!(Tensor::from(o).into());
        if self.depth_len > 0 {
            if depth.len() != self.batch * self.depth_len {
                return Err(PolicyError::Input {
                    name: "depth",
                    got: depth.len(),
                    want: self.batch * self.depth_len,
                });
            }
            let (h, w) =
                (self.manifest.depth_shape[0] as usize, self.manifest.depth_shape[1] as usize);
            inputs.push(
                Tensor::from(
                    tract_ndarray::Array3::from_shape_vec((self.batch, h, w), depth.to_vec())
                        .expect("checked"),
                )
                .into(),
            );
        }
        if self.scan_len > 0 {
            if scan.len() != self.batch * self.scan_len {
                return Err(PolicyError::Input {
                    name: "scan",
                    got: scan.len(),
                    want: self.batch * self.scan_len,
                });
            }
            inputs.push(
                Tensor::from(
                    tract_ndarray::Array2::from_shape_vec(
                        (self.batch, self.scan_len),
                        scan.to_vec(),
                    )
                    .expect("checked"),
                )
                .into(),
            );
        }
        inputs.push(Tensor::from(s).into());
        Ok(inputs)
    }
}
