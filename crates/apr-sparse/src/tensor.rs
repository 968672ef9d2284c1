//! The sparse tensor: features `[N, C]` on a coordinate set, with the manager it came from.

use std::sync::Arc;

use candle_core::{Device, Tensor};

use crate::coords::CoordinateSet;
use crate::manager::CoordinateManager;
use crate::{Error, Result};

/// Features on sparse voxel coordinates (MinkowskiEngine's `SparseTensor`).
///
/// Row `i` of [`features`](Self::features) belongs to coordinate `i` of the
/// [`coordinate_set`](Self::coordinate_set). Tensors derived from one input by convolutions
/// share one [`CoordinateManager`], so kernel maps are built once per input.
#[derive(Debug, Clone)]
pub struct SparseTensor {
    features: Tensor,
    set: Arc<CoordinateSet>,
    manager: Arc<CoordinateManager>,
}

impl SparseTensor {
    /// A tensor of stride 1 on batched coordinates `[batch, x, y, z]` (unique; batch in
    /// `0..1024`, |x|, |y|, |z| `< 2^17`), with a fresh coordinate manager.
    ///
    /// # Shapes
    /// * `coords`: `N` rows; `features`: `[N, C]`
    pub fn new(coords: Vec<[i32; 4]>, features: Tensor) -> Result<SparseTensor> {
        let set = CoordinateSet::new(1, coords)?;
        let (manager, set) = CoordinateManager::new(set);
        Self::on_set(features, set, manager)
    }

    /// A single-batch tensor (batch index 0) on voxel coordinates such as
    /// `apr_cloud::voxel::quantize(..).coords`.
    pub fn from_voxels(coords: &[[i32; 3]], features: Tensor) -> Result<SparseTensor> {
        Self::new(
            coords.iter().map(|c| [0, c[0], c[1], c[2]]).collect(),
            features,
        )
    }

    /// A batched tensor: batch `b` holds `batches[b]` (MinkowskiEngine's `sparse_collate`);
    /// the features are stacked in the same order.
    pub fn from_batches(batches: &[&[[i32; 3]]], features: Tensor) -> Result<SparseTensor> {
        let mut coords = Vec::with_capacity(batches.iter().map(|b| b.len()).sum());
        for (b, cs) in batches.iter().enumerate() {
            coords.extend(cs.iter().map(|c| [b as i32, c[0], c[1], c[2]]));
        }
        Self::new(coords, features)
    }

    /// The constant-one features FCGF feeds its network (`lib/data_loaders.py`), `[N, 1]` `f32`.
    pub fn ones(coords: &[[i32; 3]], device: &Device) -> Result<SparseTensor> {
        let f = Tensor::ones((coords.len(), 1), candle_core::DType::F32, device)?;
        Self::from_voxels(coords, f)
    }

    /// Features on an existing set of `manager`.
    pub(crate) fn on_set(
        features: Tensor,
        set: Arc<CoordinateSet>,
        manager: Arc<CoordinateManager>,
    ) -> Result<SparseTensor> {
        let d = features.dims();
        if d.len() != 2 || d[0] != set.len() {
            return Err(Error::shape(
                "sparse tensor features",
                format!("[{}, C]", set.len()),
                d,
            ));
        }
        Ok(SparseTensor {
            features,
            set,
            manager,
        })
    }

    /// The same coordinates with other features (same number of rows).
    ///
    /// # Shapes
    /// * `features`: `[N, C']`
    pub fn with_features(&self, features: Tensor) -> Result<SparseTensor> {
        Self::on_set(features, self.set.clone(), self.manager.clone())
    }

    /// The features `[N, C]`.
    pub fn features(&self) -> &Tensor {
        &self.features
    }

    /// The coordinates `[batch, x, y, z]`, row-aligned with the features.
    pub fn coords(&self) -> &[[i32; 4]] {
        self.set.coords()
    }

    /// The coordinate set.
    pub fn coordinate_set(&self) -> &Arc<CoordinateSet> {
        &self.set
    }

    /// The coordinate manager.
    pub fn manager(&self) -> &Arc<CoordinateManager> {
        &self.manager
    }

    /// Tensor stride of the coordinates.
    pub fn tensor_stride(&self) -> u32 {
        self.set.tensor_stride()
    }

    /// Number of rows `N`.
    pub fn len(&self) -> usize {
        self.set.len()
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.set.is_empty()
    }

    /// Number of feature channels `C`.
    pub fn num_channels(&self) -> usize {
        self.features.dims().get(1).copied().unwrap_or(0)
    }

    /// Whether `other` lives on the very same coordinate set.
    pub fn same_coordinates(&self, other: &SparseTensor) -> bool {
        Arc::ptr_eq(&self.set, &other.set)
    }
}
