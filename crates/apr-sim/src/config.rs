//! Simulation parameters: sensor, world, ego trajectory and traffic.
//!
//! Every struct is serde with `deny_unknown_fields`, so a typo in a TOML file is an error
//! rather than a silently ignored key, and `#[serde(default)]`, so a file only overrides what it
//! names. Units are in brackets in each field's doc; ranges `[min, max]` are drawn uniformly.
//!
//! Presets: [`SimConfig::hdl64e`] (the default: KITTI's Velodyne HDL-64E at 10 Hz) and
//! [`SimConfig::hdl32e`] (nuScenes' Velodyne HDL-32E, 2 Hz keyframes).

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The whole simulation: what is seen, from where, and with which sensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// The LiDAR.
    pub sensor: SensorConfig,
    /// The procedural town.
    pub world: WorldConfig,
    /// The ego car's drive.
    pub trajectory: TrajectoryConfig,
    /// Other moving cars (none by default: KITTI odometry is mostly static).
    pub traffic: TrafficConfig,
}

impl Default for SimConfig {
    /// The HDL-64E preset ([`SimConfig::hdl64e`]).
    fn default() -> Self {
        SimConfig::hdl64e()
    }
}

impl SimConfig {
    /// KITTI: Velodyne HDL-64E mounted 1.73 m up, 10 Hz frames (Geiger et al., IJRR 2013).
    pub fn hdl64e() -> Self {
        SimConfig {
            sensor: SensorConfig::hdl64e(),
            world: WorldConfig::default(),
            trajectory: TrajectoryConfig::default(),
            traffic: TrafficConfig::default(),
        }
    }

    /// nuScenes: Velodyne HDL-32E, keyframes at 2 Hz (Caesar et al., CVPR 2020).
    pub fn hdl32e() -> Self {
        SimConfig {
            sensor: SensorConfig::hdl32e(),
            ..SimConfig::hdl64e()
        }
    }

    /// The preset of a sensor name: `hdl64` / `hdl64e` or `hdl32` / `hdl32e` (case-insensitive).
    pub fn preset(name: &str) -> Result<Self> {
        match name.to_ascii_lowercase().as_str() {
            "hdl64" | "hdl64e" | "hdl-64e" => Ok(SimConfig::hdl64e()),
            "hdl32" | "hdl32e" | "hdl-32e" => Ok(SimConfig::hdl32e()),
            _ => Err(Error::config(
                "sensor",
                name,
                "unknown sensor preset (expected hdl64 or hdl32)",
            )),
        }
    }

    /// Checks every value; the first violation is returned, naming its key.
    pub fn validate(&self) -> Result<()> {
        self.sensor.validate()?;
        self.world.validate()?;
        self.trajectory.validate()?;
        self.traffic.validate()
    }
}

/// One block of lasers with evenly spaced elevations from `upper_deg` down to `lower_deg`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BeamBlock {
    /// Number of lasers in the block.
    pub num_beams: usize,
    /// Elevation of the top laser \[deg\] (positive up).
    pub upper_deg: f64,
    /// Elevation of the bottom laser \[deg\].
    pub lower_deg: f64,
}

/// The LiDAR model: geometry, timing, noise and radiometry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// Name written into the metadata (`HDL-64E`, `HDL-32E`).
    pub name: String,
    /// Laser blocks, top to bottom; ring 0 is the top laser of the first block.
    pub beam_blocks: Vec<BeamBlock>,
    /// Firings per revolution (azimuth steps) \[1\].
    pub num_columns: usize,
    /// Maximum range \[m\].
    pub max_range: f64,
    /// Minimum range; closer returns are discarded \[m\].
    pub min_range: f64,
    /// Height of the optical centre above the ground under the car \[m\].
    pub mount_height: f64,
    /// Time between written frames \[s\] (0.1 for KITTI; 0.5 for nuScenes keyframes).
    pub frame_interval: f64,
    /// Standard deviation of the Gaussian range noise \[m\].
    pub range_noise_std: f64,
    /// Probability that a return is lost regardless of its strength \[1\].
    pub dropout_probability: f64,
    /// Range at which a Lambertian target of reflectivity 0.1, hit head-on, is detected with
    /// probability 1 − 1/e \[m\]. Returns weaken as reflectivity · cos(incidence) / range², so
    /// dark, distant and grazing surfaces drop out (datasheet: 50 m for the HDL-64E).
    pub dark_target_range: f64,
    /// Relative standard deviation of the intensity \[1\].
    pub intensity_noise_std: f64,
    /// Intensity of a perfect reflector: 1 for KITTI's reflectance in [0, 1], 255 for
    /// nuScenes' [0, 255] \[1\].
    pub intensity_scale: f64,
    /// Mean depth of a return inside a porous volume (tree crowns, hedges) \[m\].
    pub vegetation_penetration: f64,
    /// The ego car as boxes in the LiDAR frame; rays that hit one are dropped, so the car's
    /// own points never appear and it shadows the steepest lasers front and back.
    pub ego_boxes: Vec<EgoBox>,
}

/// An axis-aligned box of the ego car's shape, LiDAR frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoBox {
    /// Lower corner \[m\].
    pub min: [f64; 3],
    /// Upper corner \[m\].
    pub max: [f64; 3],
}

impl Default for SensorConfig {
    /// The HDL-64E ([`SensorConfig::hdl64e`]).
    fn default() -> Self {
        SensorConfig::hdl64e()
    }
}

impl SensorConfig {
    /// Velodyne HDL-64E as on KITTI: 64 lasers from +2.0° to −24.8° in two blocks (upper block
    /// +2.0° to −8.33° at about 1/3°, lower block −8.83° to −24.8° at about 1/2°: HDL-64E
    /// datasheet), 2083 firings per revolution (1.333 M points/s ÷ 64 lasers ÷ 10 Hz, HDL-64E S2
    /// datasheet), 120 m range, mounted 1.73 m up (KITTI setup, Geiger et al. 2013). The ego
    /// car (a VW Passat wagon) is a roof, a bonnet and a tail box, fitted so that the share of
    /// each lower laser's returns the car shadows matches KITTI 00's scans (none above −17°,
    /// about half at −23°; below −22° the lasers see past the car sideways only).
    pub fn hdl64e() -> Self {
        SensorConfig {
            name: "HDL-64E".into(),
            beam_blocks: vec![
                BeamBlock {
                    num_beams: 32,
                    upper_deg: 2.0,
                    lower_deg: -8.33,
                },
                BeamBlock {
                    num_beams: 32,
                    upper_deg: -8.83,
                    lower_deg: -24.8,
                },
            ],
            num_columns: 2083,
            max_range: 120.0,
            min_range: 2.0,
            mount_height: 1.73,
            frame_interval: 0.1,
            range_noise_std: 0.02,
            dropout_probability: 0.005,
            dark_target_range: 50.0,
            intensity_noise_std: 0.08,
            intensity_scale: 1.0,
            vegetation_penetration: 0.35,
            ego_boxes: vec![
                EgoBox {
                    min: [-1.0, -0.8, -1.73],
                    max: [0.8, 0.8, -0.45],
                },
                EgoBox {
                    min: [0.0, -0.9, -1.73],
                    max: [2.0, 0.9, -0.75],
                },
                EgoBox {
                    min: [-3.2, -0.9, -1.73],
                    max: [0.0, 0.9, -1.0],
                },
            ],
        }
    }

    /// Velodyne HDL-32E as on nuScenes: 32 lasers from +10.67° to −30.67° (datasheet), 1080
    /// firings per revolution (20 Hz spin), keyframes at 2 Hz, 100 m range, intensity in
    /// [0, 255], mounted about 1.84 m up on a Renault Zoe (nuScenes setup).
    pub fn hdl32e() -> Self {
        SensorConfig {
            name: "HDL-32E".into(),
            beam_blocks: vec![BeamBlock {
                num_beams: 32,
                upper_deg: 10.67,
                lower_deg: -30.67,
            }],
            num_columns: 1080,
            max_range: 100.0,
            min_range: 1.0,
            mount_height: 1.84,
            frame_interval: 0.5,
            range_noise_std: 0.02,
            dropout_probability: 0.005,
            dark_target_range: 40.0,
            intensity_noise_std: 0.08,
            intensity_scale: 255.0,
            vegetation_penetration: 0.35,
            ego_boxes: vec![
                EgoBox {
                    min: [-1.0, -0.55, -1.84],
                    max: [0.6, 0.55, -0.35],
                },
                EgoBox {
                    min: [-2.4, -0.88, -1.84],
                    max: [1.5, 0.88, -0.85],
                },
            ],
        }
    }

    /// Total number of lasers.
    pub fn num_beams(&self) -> usize {
        self.beam_blocks.iter().map(|b| b.num_beams).sum()
    }

    /// Laser elevations top to bottom \[deg\].
    pub fn elevations_deg(&self) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.num_beams());
        for b in &self.beam_blocks {
            if b.num_beams == 1 {
                out.push(b.upper_deg);
                continue;
            }
            let step = (b.upper_deg - b.lower_deg) / (b.num_beams - 1) as f64;
            out.extend((0..b.num_beams).map(|i| b.upper_deg - step * i as f64));
        }
        out
    }

    /// Rays per frame (beams × columns).
    pub fn num_rays(&self) -> usize {
        self.num_beams() * self.num_columns
    }

    fn validate(&self) -> Result<()> {
        if self.beam_blocks.is_empty() {
            return Err(Error::config("sensor.beam_blocks", "[]", "needs a block"));
        }
        for b in &self.beam_blocks {
            if b.num_beams == 0 {
                return Err(Error::config(
                    "sensor.beam_blocks.num_beams",
                    0,
                    "must be > 0",
                ));
            }
            if !(b.upper_deg >= b.lower_deg && b.upper_deg < 90.0 && b.lower_deg > -90.0) {
                return Err(Error::config(
                    "sensor.beam_blocks",
                    format!("[{}, {}]", b.upper_deg, b.lower_deg),
                    "needs 90 > upper_deg >= lower_deg > -90",
                ));
            }
        }
        if self.num_beams() > usize::from(u16::MAX) {
            return Err(Error::config(
                "sensor.beam_blocks",
                self.num_beams(),
                "more lasers than a u16 ring index holds",
            ));
        }
        positive("sensor.num_columns", self.num_columns as f64)?;
        positive("sensor.max_range", self.max_range)?;
        if !(self.min_range >= 0.0 && self.min_range < self.max_range) {
            return Err(Error::config(
                "sensor.min_range",
                self.min_range,
                "needs 0 <= min_range < max_range",
            ));
        }
        positive("sensor.mount_height", self.mount_height)?;
        positive("sensor.frame_interval", self.frame_interval)?;
        non_negative("sensor.range_noise_std", self.range_noise_std)?;
        probability("sensor.dropout_probability", self.dropout_probability)?;
        positive("sensor.dark_target_range", self.dark_target_range)?;
        non_negative("sensor.intensity_noise_std", self.intensity_noise_std)?;
        positive("sensor.intensity_scale", self.intensity_scale)?;
        non_negative("sensor.vegetation_penetration", self.vegetation_penetration)?;
        for b in &self.ego_boxes {
            for a in 0..3 {
                if !(b.min[a].is_finite() && b.max[a].is_finite() && b.min[a] <= b.max[a]) {
                    return Err(Error::config(
                        "sensor.ego_boxes",
                        format!("{:?}–{:?}", b.min, b.max),
                        "each min coordinate must be finite and <= max",
                    ));
                }
            }
        }
        Ok(())
    }
}

/// The procedural town: street network, what lines the streets, terrain.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    /// Blocks of the street grid along x and y \[1\].
    pub num_blocks: [usize; 2],
    /// Block size (junction spacing) \[m\].
    pub block_size: [f64; 2],
    /// Random displacement of each junction from the regular grid \[m\].
    pub junction_jitter: f64,
    /// Probability that a street between two junctions is curved \[1\].
    pub curved_street_probability: f64,
    /// Sideways bulge of a curved street's midpoint, as a fraction of its length \[1\].
    pub curve_bulge: [f64; 2],
    /// Probability that a street of the grid is left out (T-junctions), as long as every
    /// junction keeps two streets and the network stays connected \[1\].
    pub street_removal_probability: f64,
    /// Half the carriageway width, kerb to kerb \[m\].
    pub road_half_width: [f64; 2],
    /// Sidewalk width \[m\].
    pub sidewalk_width: [f64; 2],
    /// Kerb height: sidewalk surface above the road \[m\].
    pub kerb_height: [f64; 2],
    /// Cross-fall of the carriageway, from the crown on its centreline down to the kerbs, so
    /// that rain drains to the gutters \[1\] (0.025 = 2.5 %, the usual urban value). The ego car
    /// rolls with it, and the far side of the street lies lower than the near side.
    pub road_camber: f64,
    /// Streets at least this wide (half width) get kerbside parking on both sides \[m\]; the
    /// ego lane (`lane_offset` right of the centreline) must keep clear of the parked cars.
    pub parking_min_half_width: f64,
    /// Probability that a parking slot holds a car \[1\].
    pub parked_car_probability: f64,
    /// Share of LiDAR rays a car window lets through (clear glass passes most near-infrared
    /// light; the rest is returned by the pane) \[1\].
    pub window_transmission: f64,
    /// Width of a lot along the street \[m\].
    pub lot_width: [f64; 2],
    /// Probability that a lot holds a building (otherwise a garden or open ground) \[1\].
    pub building_probability: f64,
    /// Distance from the sidewalk's outer edge to a building's front \[m\].
    pub building_setback: [f64; 2],
    /// Building depth, perpendicular to the street \[m\].
    pub building_depth: [f64; 2],
    /// Building wall height \[m\].
    pub building_height: [f64; 2],
    /// Probability that a lot is fenced, walled or hedged along the sidewalk \[1\].
    pub lot_boundary_probability: f64,
    /// Bushes per lot, front yard and garden together (drawn uniformly up to this) \[1\].
    pub max_bushes_per_lot: usize,
    /// Spacing of street trees along a sidewalk \[m\].
    pub street_tree_spacing: [f64; 2],
    /// Probability that a street-tree slot holds a tree \[1\].
    pub street_tree_probability: f64,
    /// Crown radius of trees \[m\].
    pub crown_radius: [f64; 2],
    /// Spacing of street lights along a sidewalk \[m\].
    pub pole_spacing: [f64; 2],
    /// Trees per square metre in the countryside around the town [1/m²].
    pub outskirts_tree_density: f64,
    /// Width of the countryside band around the town \[m\].
    pub outskirts_width: f64,
    /// Largest terrain grade of the large-scale tilt \[1\] (0.03 = 3 %).
    pub terrain_grade: f64,
    /// Amplitude of the terrain undulation \[m\].
    pub terrain_undulation: f64,
    /// Wavelengths of the undulation's waves \[m\].
    pub terrain_wavelength: [f64; 2],
    /// Standard deviation of the small bumps of the ground off the road \[m\].
    pub terrain_roughness: f64,
    /// Spacing of the terrain heightfield's vertices \[m\].
    pub terrain_cell: f64,
}

impl Default for WorldConfig {
    /// A residential town like KITTI sequence 00's: narrow streets lined with parked cars,
    /// street trees, hedges and 2–4 storey houses set back a few metres. Values were chosen so
    /// that the HDL-64E preset reproduces that sequence's range and height statistics
    /// (docs/RESULTS.md, `apr-sim`).
    fn default() -> Self {
        WorldConfig {
            num_blocks: [6, 6],
            block_size: [60.0, 100.0],
            junction_jitter: 6.0,
            curved_street_probability: 0.3,
            curve_bulge: [0.12, 0.25],
            street_removal_probability: 0.12,
            road_half_width: [4.0, 6.5],
            sidewalk_width: [2.0, 4.0],
            kerb_height: [0.10, 0.16],
            road_camber: 0.025,
            parking_min_half_width: 5.3,
            parked_car_probability: 0.55,
            window_transmission: 0.8,
            lot_width: [10.0, 22.0],
            building_probability: 0.75,
            building_setback: [1.0, 7.0],
            building_depth: [8.0, 16.0],
            building_height: [5.0, 15.0],
            lot_boundary_probability: 0.7,
            max_bushes_per_lot: 4,
            street_tree_spacing: [7.0, 13.0],
            street_tree_probability: 0.65,
            crown_radius: [1.6, 3.4],
            pole_spacing: [25.0, 40.0],
            outskirts_tree_density: 0.003,
            outskirts_width: 120.0,
            terrain_grade: 0.025,
            terrain_undulation: 1.0,
            terrain_wavelength: [80.0, 250.0],
            terrain_roughness: 0.03,
            terrain_cell: 2.0,
        }
    }
}

impl WorldConfig {
    /// Checks every value; the first violation is returned, naming its key.
    pub(crate) fn validate(&self) -> Result<()> {
        for (key, n) in [
            ("world.num_blocks[0]", self.num_blocks[0]),
            ("world.num_blocks[1]", self.num_blocks[1]),
        ] {
            if !(1..=64).contains(&n) {
                return Err(Error::config(key, n, "must be in 1..=64"));
            }
        }
        range("world.block_size", self.block_size, 30.0)?;
        non_negative("world.junction_jitter", self.junction_jitter)?;
        if self.junction_jitter > 0.2 * self.block_size[0] {
            return Err(Error::config(
                "world.junction_jitter",
                self.junction_jitter,
                "must be at most 0.2 × the smallest block size",
            ));
        }
        probability(
            "world.curved_street_probability",
            self.curved_street_probability,
        )?;
        range("world.curve_bulge", self.curve_bulge, 0.0)?;
        if self.curve_bulge[1] > 0.35 {
            return Err(Error::config(
                "world.curve_bulge",
                self.curve_bulge[1],
                "must be at most 0.35 (sharper curves cannot be driven)",
            ));
        }
        probability(
            "world.street_removal_probability",
            self.street_removal_probability,
        )?;
        range("world.road_half_width", self.road_half_width, 2.5)?;
        range("world.sidewalk_width", self.sidewalk_width, 0.5)?;
        range("world.kerb_height", self.kerb_height, 0.0)?;
        non_negative("world.road_camber", self.road_camber)?;
        if self.road_camber > 0.08 {
            return Err(Error::config(
                "world.road_camber",
                self.road_camber,
                "must be at most 0.08 (8 %)",
            ));
        }
        non_negative("world.parking_min_half_width", self.parking_min_half_width)?;
        probability("world.parked_car_probability", self.parked_car_probability)?;
        probability("world.window_transmission", self.window_transmission)?;
        range("world.lot_width", self.lot_width, 4.0)?;
        probability("world.building_probability", self.building_probability)?;
        range("world.building_setback", self.building_setback, 0.0)?;
        range("world.building_depth", self.building_depth, 2.0)?;
        range("world.building_height", self.building_height, 1.0)?;
        probability(
            "world.lot_boundary_probability",
            self.lot_boundary_probability,
        )?;
        if self.max_bushes_per_lot > 50 {
            return Err(Error::config(
                "world.max_bushes_per_lot",
                self.max_bushes_per_lot,
                "must be at most 50",
            ));
        }
        range("world.street_tree_spacing", self.street_tree_spacing, 2.0)?;
        probability(
            "world.street_tree_probability",
            self.street_tree_probability,
        )?;
        range("world.crown_radius", self.crown_radius, 0.3)?;
        range("world.pole_spacing", self.pole_spacing, 2.0)?;
        non_negative("world.outskirts_tree_density", self.outskirts_tree_density)?;
        if self.outskirts_tree_density > 0.05 {
            return Err(Error::config(
                "world.outskirts_tree_density",
                self.outskirts_tree_density,
                "must be at most 0.05 trees per m²",
            ));
        }
        non_negative("world.outskirts_width", self.outskirts_width)?;
        non_negative("world.terrain_grade", self.terrain_grade)?;
        if self.terrain_grade > 0.15 {
            return Err(Error::config(
                "world.terrain_grade",
                self.terrain_grade,
                "must be at most 0.15 (15 %)",
            ));
        }
        non_negative("world.terrain_undulation", self.terrain_undulation)?;
        range("world.terrain_wavelength", self.terrain_wavelength, 10.0)?;
        non_negative("world.terrain_roughness", self.terrain_roughness)?;
        positive("world.terrain_cell", self.terrain_cell)?;
        if self.terrain_cell > 10.0 {
            return Err(Error::config(
                "world.terrain_cell",
                self.terrain_cell,
                "must be at most 10 m",
            ));
        }
        Ok(())
    }
}

/// The ego car's drive along the streets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrajectoryConfig {
    /// Cruise speed, drawn per street [m/s].
    pub speed: [f64; 2],
    /// Largest lateral acceleration in curves and turns [m/s²].
    pub max_lateral_acceleration: f64,
    /// Largest acceleration [m/s²].
    pub max_acceleration: f64,
    /// Largest braking deceleration [m/s²].
    pub max_deceleration: f64,
    /// Probability of a full stop before a junction \[1\].
    pub stop_probability: f64,
    /// Duration of a stop \[s\].
    pub stop_duration: [f64; 2],
    /// Probability of turning at a junction where going straight is possible \[1\].
    pub turn_probability: f64,
    /// Distance of the lane centre right of the street's centreline \[m\].
    pub lane_offset: f64,
}

impl Default for TrajectoryConfig {
    /// Urban driving at 5–15 m/s (the range; KITTI 00 averages about 8 m/s), comfortable
    /// accelerations (2 m/s² lateral, 1.5 m/s² longitudinal, 2.5 m/s² braking), right-hand
    /// traffic.
    fn default() -> Self {
        TrajectoryConfig {
            speed: [5.0, 15.0],
            max_lateral_acceleration: 2.0,
            max_acceleration: 1.5,
            max_deceleration: 2.5,
            stop_probability: 0.3,
            stop_duration: [1.0, 4.0],
            turn_probability: 0.5,
            lane_offset: 1.8,
        }
    }
}

impl TrajectoryConfig {
    fn validate(&self) -> Result<()> {
        range("trajectory.speed", self.speed, 0.5)?;
        if self.speed[1] > 40.0 {
            return Err(Error::config(
                "trajectory.speed",
                self.speed[1],
                "must be at most 40 m/s",
            ));
        }
        positive(
            "trajectory.max_lateral_acceleration",
            self.max_lateral_acceleration,
        )?;
        positive("trajectory.max_acceleration", self.max_acceleration)?;
        positive("trajectory.max_deceleration", self.max_deceleration)?;
        probability("trajectory.stop_probability", self.stop_probability)?;
        range("trajectory.stop_duration", self.stop_duration, 0.0)?;
        probability("trajectory.turn_probability", self.turn_probability)?;
        non_negative("trajectory.lane_offset", self.lane_offset)
    }
}

/// Other cars driving through the town (off by default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrafficConfig {
    /// Number of moving cars \[1\].
    pub num_moving_cars: usize,
    /// Their cruise speed [m/s].
    pub speed: [f64; 2],
}

impl Default for TrafficConfig {
    /// No traffic: KITTI odometry scenes are mostly static, and the registration ground truth
    /// of static scenes is exact.
    fn default() -> Self {
        TrafficConfig {
            num_moving_cars: 0,
            speed: [5.0, 12.0],
        }
    }
}

impl TrafficConfig {
    fn validate(&self) -> Result<()> {
        if self.num_moving_cars > 1000 {
            return Err(Error::config(
                "traffic.num_moving_cars",
                self.num_moving_cars,
                "must be at most 1000",
            ));
        }
        range("traffic.speed", self.speed, 0.5)
    }
}

fn positive(key: &'static str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::config(key, v, "must be finite and > 0"))
    }
}

fn non_negative(key: &'static str, v: f64) -> Result<()> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(Error::config(key, v, "must be finite and >= 0"))
    }
}

fn probability(key: &'static str, v: f64) -> Result<()> {
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(Error::config(key, v, "must be in [0, 1]"))
    }
}

fn range(key: &'static str, r: [f64; 2], min: f64) -> Result<()> {
    if r[0].is_finite() && r[1].is_finite() && r[0] >= min && r[0] <= r[1] {
        Ok(())
    } else {
        Err(Error::config(
            key,
            format!("[{}, {}]", r[0], r[1]),
            "needs finite min <= max, min at least the documented lower bound",
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_have_the_documented_geometry() {
        let k = SimConfig::hdl64e();
        k.validate().unwrap();
        assert_eq!(k.sensor.num_beams(), 64);
        let el = k.sensor.elevations_deg();
        assert!((el[0] - 2.0).abs() < 1e-12 && (el[63] + 24.8).abs() < 1e-12);
        assert!(el.windows(2).all(|w| w[0] > w[1]));
        let n = SimConfig::hdl32e();
        n.validate().unwrap();
        assert_eq!(n.sensor.num_beams(), 32);
        let el = n.sensor.elevations_deg();
        assert!((el[0] - 10.67).abs() < 1e-12 && (el[31] + 30.67).abs() < 1e-12);
        assert_eq!(n.sensor.num_columns, 1080);
        assert_eq!(k.sensor.num_columns, 2083);
        assert_eq!(SimConfig::default(), k);
    }

    #[test]
    fn toml_round_trips_and_rejects_unknown_keys() {
        let c = SimConfig::hdl32e();
        let text = toml::to_string(&c).unwrap();
        let back: SimConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, c);
        let partial: SimConfig = toml::from_str("[sensor]\nnum_columns = 500\n").unwrap();
        assert_eq!(partial.sensor.num_columns, 500);
        assert_eq!(partial.world, WorldConfig::default());
        let err = toml::from_str::<SimConfig>("[sensor]\nnum_colums = 500\n").unwrap_err();
        assert!(err.to_string().contains("num_colums"), "{err}");
    }

    #[test]
    fn validation_names_the_key() {
        let mut c = SimConfig::hdl64e();
        c.sensor.dropout_probability = 1.5;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("sensor.dropout_probability"), "{e}");
        let mut c = SimConfig::hdl64e();
        c.world.block_size = [90.0, 50.0];
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("world.block_size"), "{e}");
        assert!(SimConfig::preset("hdl16").is_err());
        assert_eq!(SimConfig::preset("HDL32").unwrap(), SimConfig::hdl32e());
    }
}
