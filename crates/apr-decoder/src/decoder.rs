//! The APR decoder and the fusion of its offsets into reconstructed point clouds (APR paper §4.2
//! "Fusion"; FCGF_APR `lib/complement_trainer.py`).
//!
//! A [`Decoder`] maps the encoder's per-voxel features to `3φ` numbers per voxel, read as `φ`
//! offsets `b_i^j` in voxel units. [`Decoder::reconstruct`] scales them by the voxel size
//! (metres) and adds them to each voxel's anchor: `p_ij = a_i + v·b_i^j`, `j = 1..φ`, with the
//! `φ` points of a voxel consecutive (FCGF_APR's `(Δ + v·c.repeat(1, φ)).reshape(−1, 3)`). The
//! reconstruction holds only the `φ·N` decoded points; the input voxels are not added.

use std::collections::BTreeMap;

use apr_backbone::Fcgf;
use apr_sparse::SparseTensor;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::config::{Anchor, Architecture, DecoderConfig, OffsetMode};
use crate::mlp::MlpDecoder;
use crate::{Error, Result};

#[derive(Debug, Clone)]
enum Net {
    Asymmetric(MlpDecoder),
    Symmetric {
        unet: Box<Fcgf>,
        offsets: OffsetMode,
    },
}

/// The reconstruction of one point cloud (one batch index of the decoder's input).
#[derive(Debug, Clone)]
pub struct Reconstruction {
    /// The batch index of the cloud in the input sparse tensor.
    pub batch_index: i32,
    /// The rows of the input sparse tensor that belong to this cloud, in row order; voxel `i`
    /// of this reconstruction is row `rows[i]`.
    pub rows: Vec<u32>,
    /// The offsets `Δ_ij` \[m\], `[N·φ, 3]`, row `i·φ + j`.
    pub offsets: Tensor,
    /// The reconstructed points `a_i + Δ_ij` \[m\], `[N·φ, 3]`, row `i·φ + j`.
    pub points: Tensor,
}

/// An asymmetric or symmetric APR decoder; see the crate docs.
#[derive(Debug, Clone)]
pub struct Decoder {
    config: DecoderConfig,
    in_channels: usize,
    net: Net,
}

impl Decoder {
    /// Creates (or loads, depending on `vb`) a decoder for `in_channels`-dimensional encoder
    /// features. With `apr_sparse::seeded_var_builder` the initialisation is reproducible:
    /// PyTorch's `nn.Linear` init for the MLP, MinkowskiEngine's for the U-Net.
    pub fn new(config: &DecoderConfig, in_channels: usize, vb: VarBuilder<'_>) -> Result<Decoder> {
        config.validate()?;
        if in_channels == 0 {
            return Err(Error::invalid("in_channels", 0, "must be positive"));
        }
        let out = config.num_outputs();
        let net = match config.architecture {
            Architecture::Asymmetric => {
                Net::Asymmetric(MlpDecoder::new(&config.asymmetric, in_channels, out, vb)?)
            }
            Architecture::Symmetric => Net::Symmetric {
                unet: Box::new(Fcgf::new(
                    &config.symmetric.fcgf_config(in_channels, out),
                    vb,
                )?),
                offsets: config.symmetric.offsets,
            },
        };
        Ok(Decoder {
            config: config.clone(),
            in_channels,
            net,
        })
    }

    /// The configuration the decoder was built from.
    pub fn config(&self) -> &DecoderConfig {
        &self.config
    }

    /// Points generated per voxel, `φ`.
    pub fn point_generation_ratio(&self) -> usize {
        self.config.point_generation_ratio
    }

    /// Trainable parameters of this decoder (weights, biases, batch-norm `γ`, `β`).
    pub fn num_parameters(&self) -> usize {
        match self.config.architecture {
            Architecture::Asymmetric => MlpDecoder::num_parameters(
                &self.config.asymmetric,
                self.in_channels,
                self.config.num_outputs(),
            ),
            Architecture::Symmetric => self
                .config
                .symmetric
                .fcgf_config(self.in_channels, self.config.num_outputs())
                .num_parameters(),
        }
    }

    /// The decoder's output per voxel, in row order: `φ` offsets in voxel units. The MLP runs
    /// once per batch index (batch-norm statistics per cloud, as FCGF_APR); the U-Net runs on
    /// the whole batch at once (statistics over the batch, as FCGF_APR).
    ///
    /// # Shapes
    /// * `x`: the encoder's output, features `[N, in_channels]` at tensor stride 1, any number
    ///   of batch indices (each with at least 2 rows when `train`, for batch norm)
    /// * result: `[N, 3φ]`, row `i` holds offsets `j = 0..φ` as consecutive triples
    pub fn forward(&self, x: &SparseTensor, train: bool) -> Result<Tensor> {
        self.check_input(x)?;
        match &self.net {
            Net::Asymmetric(mlp) => {
                let groups = batch_groups(x);
                let mut outs = per_cloud_outputs(mlp, x, &groups, train)?;
                if outs.len() == 1 {
                    return Ok(outs.swap_remove(0));
                }
                let cat = Tensor::cat(&outs, 0)?;
                let order: Vec<u32> = groups.iter().flat_map(|(_, r)| r.iter().copied()).collect();
                if is_identity(&order) {
                    return Ok(cat);
                }
                let mut inverse = vec![0u32; order.len()];
                for (pos, &row) in order.iter().enumerate() {
                    inverse[row as usize] = pos as u32;
                }
                let inverse = Tensor::from_vec(inverse, order.len(), cat.device())?;
                Ok(cat.index_select(&inverse, 0)?)
            }
            Net::Symmetric { unet, offsets } => symmetric_output(unet, *offsets, x, train),
        }
    }

    /// Decodes and fuses: one [`Reconstruction`] per batch index of `x`, in increasing batch
    /// index, with offsets `Δ = v·b` \[m\] added to the voxel anchors of [`DecoderConfig::anchor`].
    ///
    /// # Shapes
    /// * `x`: features `[N, in_channels]` at tensor stride 1 (see [`Decoder::forward`])
    /// * result `b`: `offsets`, `points` `[N_b·φ, 3]` with `Σ_b N_b = N`
    pub fn reconstruct(
        &self,
        x: &SparseTensor,
        voxel_size: f64,
        train: bool,
    ) -> Result<Vec<Reconstruction>> {
        if !(voxel_size > 0.0 && voxel_size.is_finite()) {
            return Err(Error::invalid(
                "voxel_size",
                voxel_size,
                "must be a positive finite length [m]",
            ));
        }
        self.check_input(x)?;
        let groups = batch_groups(x);
        let outs = match &self.net {
            Net::Asymmetric(mlp) => per_cloud_outputs(mlp, x, &groups, train)?,
            Net::Symmetric { unet, offsets } => {
                let all = symmetric_output(unet, *offsets, x, train)?;
                groups
                    .iter()
                    .map(|(_, rows)| select_rows(&all, rows))
                    .collect::<Result<Vec<_>>>()?
            }
        };
        let coords = x.coords();
        let dtype = x.features().dtype();
        let device = x.features().device();
        groups
            .into_iter()
            .zip(outs)
            .map(|((batch_index, rows), out)| {
                let voxels: Vec<[i32; 3]> = rows
                    .iter()
                    .map(|&r| {
                        let c = coords[r as usize];
                        [c[1], c[2], c[3]]
                    })
                    .collect();
                let anchors =
                    voxel_anchors(&voxels, voxel_size, self.config.anchor, dtype, device)?;
                let offsets = (out * voxel_size)?;
                let points = fuse(&anchors, &offsets)?;
                let n = rows.len() * self.config.point_generation_ratio;
                Ok(Reconstruction {
                    batch_index,
                    rows,
                    offsets: offsets.reshape((n, 3))?,
                    points,
                })
            })
            .collect()
    }

    /// Decodes one cloud given as dense per-point features (Predator+APR(a): the asymmetric MLP
    /// on a KPFCNN's layer-0 features) and fuses the offsets `Δ = unit·b` with the given
    /// per-point `anchors` (Predator_APR: the layer-0 points, `unit` = 1 m). Batch-norm
    /// statistics are this cloud's. The symmetric decoder needs a sparse tensor and is refused.
    ///
    /// # Shapes
    /// * `features`: `[N, in_channels]` (`N ≥ 2` when `train`); `anchors`: `N` points
    /// * result: `offsets`, `points` `[N·φ, 3]`, `batch_index` 0, `rows` `0..N`
    pub fn reconstruct_points(
        &self,
        features: &Tensor,
        anchors: &[[f32; 3]],
        unit: f64,
        train: bool,
    ) -> Result<Reconstruction> {
        let Net::Asymmetric(mlp) = &self.net else {
            return Err(Error::invalid(
                "decoder architecture",
                "symmetric",
                "dense per-point features take the asymmetric decoder",
            ));
        };
        if !(unit > 0.0 && unit.is_finite()) {
            return Err(Error::invalid(
                "offset unit",
                unit,
                "must be a positive length [m]",
            ));
        }
        let n = anchors.len();
        if features.dims() != [n, self.in_channels] || n == 0 {
            return Err(Error::shape(
                "decoder input features",
                format!("[{n} ≥ 1, {}]", self.in_channels),
                features.dims(),
            ));
        }
        let out = mlp.forward(features, train)?;
        let flat: Vec<f32> = anchors.iter().flatten().copied().collect();
        let a = Tensor::from_vec(flat, (n, 3), features.device())?.to_dtype(features.dtype())?;
        let offsets = (out * unit)?;
        let points = fuse(&a, &offsets)?;
        let m = n * self.config.point_generation_ratio;
        Ok(Reconstruction {
            batch_index: 0,
            rows: (0..n as u32).collect(),
            offsets: offsets.reshape((m, 3))?,
            points,
        })
    }

    fn check_input(&self, x: &SparseTensor) -> Result<()> {
        if x.tensor_stride() != 1 {
            return Err(Error::invalid(
                "decoder input tensor stride",
                x.tensor_stride(),
                "must be 1 (the encoder's output)",
            ));
        }
        if x.num_channels() != self.in_channels || x.is_empty() {
            return Err(Error::shape(
                "decoder input features",
                format!("[N ≥ 1, {}]", self.in_channels),
                x.features().dims(),
            ));
        }
        Ok(())
    }
}

/// The MLP on each cloud's rows separately.
fn per_cloud_outputs(
    mlp: &MlpDecoder,
    x: &SparseTensor,
    groups: &[(i32, Vec<u32>)],
    train: bool,
) -> Result<Vec<Tensor>> {
    groups
        .iter()
        .map(|(_, rows)| mlp.forward(&select_rows(x.features(), rows)?, train))
        .collect()
}

/// The U-Net on the whole batch, with the final activation of `offsets`.
fn symmetric_output(
    unet: &Fcgf,
    offsets: OffsetMode,
    x: &SparseTensor,
    train: bool,
) -> Result<Tensor> {
    let out = unet.forward(x, train)?.features().clone();
    Ok(match offsets {
        OffsetMode::NonNegative => out.relu()?,
        OffsetMode::Signed | OffsetMode::ReluBatchNorm => out,
    })
}

/// Rows of `x` per batch index, in increasing batch index, each in row order.
fn batch_groups(x: &SparseTensor) -> Vec<(i32, Vec<u32>)> {
    let mut groups: BTreeMap<i32, Vec<u32>> = BTreeMap::new();
    for (row, c) in x.coords().iter().enumerate() {
        groups.entry(c[0]).or_default().push(row as u32);
    }
    groups.into_iter().collect()
}

fn is_identity(rows: &[u32]) -> bool {
    rows.iter().enumerate().all(|(i, &r)| r as usize == i)
}

/// `x[rows]`, as a `narrow` when the rows are one contiguous run.
fn select_rows(x: &Tensor, rows: &[u32]) -> Result<Tensor> {
    let first = rows[0] as usize;
    let contiguous = rows
        .iter()
        .enumerate()
        .all(|(i, &r)| r as usize == first + i);
    if contiguous {
        if first == 0 && rows.len() == x.dim(0)? {
            return Ok(x.clone());
        }
        return Ok(x.narrow(0, first, rows.len())?);
    }
    let idx = Tensor::from_vec(rows.to_vec(), rows.len(), x.device())?;
    Ok(x.index_select(&idx, 0)?)
}

/// The anchor of every voxel \[m\]: `v·c` ([`Anchor::VoxelCorner`]) or `v·(c + ½)`
/// ([`Anchor::VoxelCenter`]) for integer voxel coordinates `c`.
///
/// # Shapes
/// * `voxels`: `N` coordinates; result `[N, 3]` of `dtype` on `device`
pub fn voxel_anchors(
    voxels: &[[i32; 3]],
    voxel_size: f64,
    anchor: Anchor,
    dtype: DType,
    device: &Device,
) -> Result<Tensor> {
    let shift = match anchor {
        Anchor::VoxelCorner => 0.0,
        Anchor::VoxelCenter => 0.5,
    };
    let values: Vec<f64> = voxels
        .iter()
        .flat_map(|c| c.map(|v| voxel_size * (v as f64 + shift)))
        .collect();
    Ok(Tensor::from_vec(values, (voxels.len(), 3), device)?.to_dtype(dtype)?)
}

/// Fusion (APR paper §4.2): adds the `φ` offsets of each anchor to it, giving `φ·N` points with
/// the `φ` points of anchor `i` at rows `i·φ .. (i + 1)·φ`. Any anchors work, e.g. the voxels'
/// raw representative points as in the paper's text and Predator_APR.
///
/// # Shapes
/// * `anchors`: `[N, 3]`; `offsets`: `[N, 3φ]` (same unit as the anchors); result `[N·φ, 3]`
pub fn fuse(anchors: &Tensor, offsets: &Tensor) -> Result<Tensor> {
    let a = anchors.dims();
    let o = offsets.dims();
    if a.len() != 2 || a[1] != 3 {
        return Err(Error::shape("fusion anchors", "[N, 3]", a));
    }
    if o.len() != 2 || o[0] != a[0] || o[1] == 0 || !o[1].is_multiple_of(3) {
        return Err(Error::shape(
            "fusion offsets",
            format!("[{}, 3φ] with φ ≥ 1", a[0]),
            o,
        ));
    }
    let (n, phi) = (a[0], o[1] / 3);
    Ok(offsets
        .reshape((n, phi, 3))?
        .broadcast_add(&anchors.unsqueeze(1)?)?
        .reshape((n * phi, 3))?)
}
