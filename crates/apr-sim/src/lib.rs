//! Synthetic LiDAR driving sequences: the project's built-in dataset.
//!
//! A seeded procedural town ([`World`]), an ego car driving through it ([`Simulation`]) and a
//! spinning LiDAR ([`Sensor`]) that casts rays against it. The data has what APR is about
//! (paper §4.1: the aggregated point cloud, the target of Eq. (1), is built from neighbouring
//! frames): point density that falls with range, self-occlusion (objects shadow what lies
//! behind them), and views of one object from different sides as the car passes it.
//! Ground-truth poses are exact.
//!
//! * [`SimConfig`] (serde, presets [`SimConfig::hdl64e`] = KITTI, [`SimConfig::hdl32e`] =
//!   nuScenes) → [`Simulation::new`]`(config, seed, num_frames)` → [`Simulation::scan`]`(i)`
//!   gives a [`Scan`] (a `PointCloud` with intensity, ring and labels) and
//!   [`Simulation::lidar_pose`]`(i)` its `world_from_lidar` ([`apr_cloud::Pose`], `f64`).
//! * [`output::write_kitti_sequence`] (or [`output::write_kitti_frames`] for a subset of the
//!   scans) and [`output::write_nuscenes_log`] write the layouts
//!   below; [`kitti`] reads them back. [`bev`] draws clouds from above as PNG. [`stats`]
//!   computes the realism figures compared with real KITTI in `docs/RESULTS.md`.
//!
//! # The world
//! Junctions on a jittered grid, straight and curved (quadratic Bézier) streets between them,
//! some removed to make T-junctions. Each street has a carriageway crowned on its centreline
//! (a cross-fall down to the kerbs, so the car rolls with it and the far side lies lower),
//! kerbside parking strips if wide enough, kerbs and sidewalks, street lights, signs and
//! street trees; beyond the
//! sidewalks, lots with fences, walls or hedges and buildings of varied width, depth, height
//! and setback (some with a front wing, a gable roof or a set-back top storey) or gardens.
//! Trees fill back yards and the countryside. The terrain is a heightfield with a tilt, long
//! waves and small bumps off the road. Parked cars are sedans, hatchbacks, SUVs and vans built
//! from boxes and wheel cylinders; their windows let most rays through (to the interior or
//! out through the far window), the roof and body do not. Moving cars are optional
//! ([`TrafficConfig`], off by default) and do not interact with the ego car. Classes:
//! [`Class`] (SemanticKITTI ids).
//!
//! # Determinism
//! A seed gives byte-identical files for any number of threads: generation is serial from
//! ChaCha8 streams derived from the seed; rays run in parallel but each ray's noise comes from
//! its own window of a counter-based ChaCha8 stream keyed by (seed, frame, ray) and its result
//! goes to its own slot; the only parallel reduction is the horizon's `max`, which is exact in any order. Across machines the same holds for
//! the same target and libm (the trajectory and ray tables use `sin`/`cos`/`atan2`).
//!
//! # KITTI odometry layout ([`output::write_kitti_sequence`], `apr synth --sensor hdl64`)
//! ```text
//! DIR/sequences/NN/velodyne/%06d.bin   f32 LE x, y, z, intensity per point, LiDAR frame
//!                                      (x forward, y left, z up \[m\]); intensity in [0, 1]
//! DIR/sequences/NN/labels/%06d.label   u32 LE per point: class id | instance id << 16
//! DIR/sequences/NN/poses.txt           camera-0 poses P(i), relative to frame 0 (P(0) = I),
//!                                      12 numbers per line (row-major 3 × 4), 17 digits
//! DIR/sequences/NN/calib.txt           P0..P3 and Tr (velodyne → camera 0) of KITTI 00, Tr's
//!                                      rotation exactly orthonormal
//! DIR/sequences/NN/times.txt           frame time \[s\], one per line (i × 0.1 for HDL-64E)
//! DIR/sequences/NN/sim.toml            seed, config, world_from_first_lidar (provenance)
//! DIR/poses/NN.txt                     a copy of poses.txt (the official KITTI location)
//! ```
//! The LiDAR pose of frame `i` relative to frame 0 is `Tr⁻¹ · P(i) · Tr`, exactly as for real
//! KITTI with SemanticKITTI poses; the points of frame `j` in frame `i`'s LiDAR frame are
//! `(Tr⁻¹ P(i) Tr)⁻¹ · (Tr⁻¹ P(j) Tr) · x`. Points are ordered by column (clockwise from the
//! rear), top laser first. No point has NaN coordinates; the ego car's own points are removed.
//!
//! # nuScenes-style layout ([`output::write_nuscenes_log`], `apr synth --sensor hdl32`)
//! The layout APR's `resources/export_kitti_minimal.py` converts nuScenes into
//! (docs/REFERENCES.md, the nuScenes row):
//! ```text
//! DIR/SPLIT/sequences/LOG/velodyne/%06d.bin  f32 LE x, y, z, intensity (0–255), KITTI LiDAR
//!                                            axes (x forward, y left, z up), keyframes at 2 Hz
//! DIR/SPLIT/sequences/LOG/poses.npy          NumPy '<f8' array (N, 4, 4): world_from_lidar of
//!                                            every frame in the town's world frame
//! DIR/SPLIT/sequences/LOG/labels/%06d.label  as above (an extra: nuScenes has no such file)
//! DIR/SPLIT/sequences/LOG/times.txt          frame time \[s\] (extra)
//! DIR/SPLIT/sequences/LOG/sim.toml           provenance (extra)
//! ```
//! APR's relative pose between frames is `poses[j]⁻¹ · poses[i]` (frame i → frame j).
//!
//! # Limits
//! Scans are instantaneous (no rolling-shutter distortion), one return per ray, no
//! reflections, no pedestrians or cyclists.

mod config;
mod error;
mod geom;
pub mod kitti;
mod label;
mod noise;
mod objects;
pub mod output;
mod scene;
mod sectors;
mod sensor;
mod shape;
mod sim;
pub mod stats;
mod streets;
mod terrain;
mod trajectory;
mod world;

pub mod bev;

pub use config::{
    BeamBlock, EgoBox, SensorConfig, SimConfig, TrafficConfig, TrajectoryConfig, WorldConfig,
};
pub use error::{Error, Result};
pub use label::{Class, pack_label, unpack_label};
pub use scene::Hit;
pub use sensor::{Scan, Sensor, direction};
pub use sim::{Simulation, sequence_seed};
pub use world::World;
