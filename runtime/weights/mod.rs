//! Weights: checkpoints (canonical, or a family's LeRobot / openpi layout, which
//! [`crate::families`] translates), the schema every layout maps onto, and the typed per-layer
//! weights it resolves into.

pub mod checkpoint;
pub mod schema;

pub use checkpoint::{write_checkpoint, Checkpoint};
pub use schema::{is_cross_layer, norm_sites, schema, HostSide, PolicyWeights};

use crate::config::PolicyConfig;
use crate::error::{Error, Result};
use crate::gpu::DType;
use std::collections::{BTreeMap, HashMap};

/// An f32 tensor on the host: the CPU twins' operand.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HostTensor {
    /// The dims, outermost first.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

impl HostTensor {
    /// `data` under `shape` (lengths are the caller's to match).
    pub fn new(shape: &[usize], data: Vec<f32>) -> HostTensor {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        HostTensor {
            shape: shape.to_vec(),
            data,
        }
    }
}

/// Where weights come from, one tensor at a time: a checkpoint (memory-mapped), in-memory
/// tensors, or a deterministic random generator (benchmarks). Loading goes through it tensor by
/// tensor, so a 3.4 B-parameter policy never sits in host memory as f32 all at once.
pub trait WeightSource {
    /// The tensor's values in f32, exactly as stored (its shape is the schema's).
    fn values(&self, name: &str) -> Result<Vec<f32>>;
    /// How the tensor is stored (the GPU keeps that precision).
    fn stored(&self, name: &str) -> Result<DType>;
}

impl WeightSource for Checkpoint {
    fn values(&self, name: &str) -> Result<Vec<f32>> {
        self.f32(name)
    }
    fn stored(&self, name: &str) -> Result<DType> {
        self.dtype(name)
    }
}

/// Every schema tensor in host memory as f32 (exactly the stored values), with its stored dtype:
/// a [`WeightSource`] for tests and for policies built from in-memory weights.
pub struct HostWeights {
    map: HashMap<String, (Vec<usize>, Vec<f32>, DType)>,
}

impl WeightSource for HostWeights {
    fn values(&self, name: &str) -> Result<Vec<f32>> {
        self.map
            .get(name)
            .map(|t| t.1.clone())
            .ok_or_else(|| Error::Input(format!("missing tensor {name}")))
    }
    fn stored(&self, name: &str) -> Result<DType> {
        self.map
            .get(name)
            .map(|t| t.2)
            .ok_or_else(|| Error::Input(format!("missing tensor {name}")))
    }
}

impl HostWeights {
    /// Every tensor of an opened checkpoint.
    pub fn load(ck: &Checkpoint) -> Result<HostWeights> {
        HostWeights::from_source(&ck.config, ck)
    }

    /// Every schema tensor of `cfg` from `src`, each read once.
    pub fn from_source(cfg: &PolicyConfig, src: &dyn WeightSource) -> Result<HostWeights> {
        let mut map = HashMap::new();
        for (name, shape) in schema(cfg) {
            let data = src.values(&name)?;
            let stored = src.stored(&name)?;
            map.insert(name, (shape, data, stored));
        }
        Ok(HostWeights { map })
    }

    /// Weights from in-memory tensors (e.g. random ones for benchmarks), each rounded to and
    /// recorded as `stored`, exactly as if read from a checkpoint holding that dtype. A missing
    /// or mis-shaped tensor is an error naming it.
    pub fn from_tensors(
        cfg: &PolicyConfig,
        tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
        stored: DType,
    ) -> Result<HostWeights> {
        let mut map = HashMap::new();
        for (name, shape) in schema(cfg) {
            let (s, v) = tensors
                .get(&name)
                .ok_or_else(|| Error::Input(format!("missing tensor {name}")))?;
            if *s != shape {
                return Err(Error::Input(format!("{name} is {s:?}, expected {shape:?}")));
            }
            let v: Vec<f32> = v.iter().map(|&x| stored.round(x)).collect();
            map.insert(name, (shape, v, stored));
        }
        Ok(HostWeights { map })
    }

    /// The values of `name` (for comparing loads; the forward pass reads typed weights).
    pub fn get(&self, name: &str) -> &[f32] {
        &self
            .map
            .get(name)
            .unwrap_or_else(|| panic!("no tensor {name}"))
            .1
    }

    /// Every tensor (name, shape, stored dtype), sorted by name.
    pub fn entries(&self) -> Vec<(String, Vec<usize>, DType)> {
        let mut v: Vec<_> = self
            .map
            .iter()
            .map(|(n, t)| (n.clone(), t.0.clone(), t.2))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }
}
