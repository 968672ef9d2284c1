//! A simulated sequence: one town, one drive, one sensor, optional traffic.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use apr_cloud::Pose;

use crate::config::{SimConfig, TrajectoryConfig};
use crate::label::Class;
use crate::noise::derive_seed;
use crate::objects::CarBody;
use crate::scene::DynamicScene;
use crate::sensor::{Scan, Sensor};
use crate::shape::Primitive;
use crate::trajectory::Trajectory;
use crate::world::World;
use crate::{Error, Result};

/// The seed of sequence `index` of a dataset seeded with `seed`: what `apr synth --seed S`
/// gives sequence `NN`.
pub fn sequence_seed(seed: u64, index: usize) -> u64 {
    derive_seed(seed, index as u64)
}

/// A car of the optional traffic.
#[derive(Debug, Clone)]
struct MovingCar {
    drive: Trajectory,
    body: CarBody,
    paint: f32,
    instance: u16,
}

/// A sequence ready to be scanned frame by frame: the town of its seed, the ego drive sampled
/// at the sensor's frame interval, ground-truth LiDAR poses in `f64`.
#[derive(Debug)]
pub struct Simulation {
    config: SimConfig,
    seed: u64,
    world: World,
    sensor: Sensor,
    times: Vec<f64>,
    poses: Vec<Pose>,
    traffic: Vec<MovingCar>,
}

impl Simulation {
    /// Builds the sequence of `seed` with `num_frames` frames (`config` is validated).
    pub fn new(config: &SimConfig, seed: u64, num_frames: usize) -> Result<Simulation> {
        config.validate()?;
        if num_frames == 0 {
            return Err(Error::config("num_frames", 0, "must be > 0"));
        }
        let world = World::generate(&config.world, derive_seed(seed, 1))?;
        let sensor = Sensor::new(&config.sensor)?;
        let dt = config.sensor.frame_interval;
        let duration = (num_frames - 1) as f64 * dt;
        let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, 2));
        let drive =
            Trajectory::generate(&world.network, &config.trajectory, duration, true, &mut rng);
        let times: Vec<f64> = (0..num_frames).map(|i| i as f64 * dt).collect();
        let poses = times
            .iter()
            .map(|&t| drive.sensor_pose(t, &world.terrain, config.sensor.mount_height))
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, 3));
        let traffic_cfg = TrajectoryConfig {
            speed: config.traffic.speed,
            ..config.trajectory.clone()
        };
        let first_id = world.num_parked_cars() + 1;
        let traffic = (0..config.traffic.num_moving_cars)
            .map(|k| MovingCar {
                drive: Trajectory::generate(
                    &world.network,
                    &traffic_cfg,
                    duration,
                    false,
                    &mut rng,
                ),
                body: CarBody::random(&mut rng),
                paint: rng.random_range(0.06f32..=0.6),
                instance: u16::try_from(first_id + k).unwrap_or(u16::MAX),
            })
            .collect();
        tracing::debug!(
            seed,
            num_frames,
            length_m = drive.length(),
            "sequence planned"
        );
        Ok(Simulation {
            config: config.clone(),
            seed,
            world,
            sensor,
            times,
            poses,
            traffic,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// The sequence seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Number of frames.
    pub fn num_frames(&self) -> usize {
        self.poses.len()
    }

    /// The town.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The sensor.
    pub fn sensor(&self) -> &Sensor {
        &self.sensor
    }

    /// Timestamp of every frame \[s\] (`frame · frame_interval`).
    pub fn times(&self) -> &[f64] {
        &self.times
    }

    /// Ground truth: `world_from_lidar` of every frame.
    pub fn lidar_poses(&self) -> &[Pose] {
        &self.poses
    }

    /// `world_from_lidar` of one frame.
    pub fn lidar_pose(&self, frame: usize) -> Result<Pose> {
        self.poses
            .get(frame)
            .copied()
            .ok_or(Error::FrameOutOfRange {
                frame,
                num_frames: self.poses.len(),
            })
    }

    /// Simulates frame `frame` (rays in parallel on the current rayon pool; the result does
    /// not depend on the pool's size).
    pub fn scan(&self, frame: usize) -> Result<Scan> {
        let pose = self.lidar_pose(frame)?;
        let dynamic = (!self.traffic.is_empty()).then(|| self.traffic_at(self.times[frame], &pose));
        Ok(self.sensor.scan(
            &self.world,
            dynamic.as_ref(),
            &pose,
            self.seed,
            frame as u64,
        ))
    }

    /// The moving cars within sensor range at time `t`.
    fn traffic_at(&self, t: f64, sensor: &Pose) -> DynamicScene {
        let mut prims: Vec<Primitive> = Vec::new();
        let mut objects = Vec::new();
        let reach = self.config.sensor.max_range + 10.0;
        for car in &self.traffic {
            let pose = car.drive.vehicle_pose(
                t,
                &self.world.terrain,
                0.6 * car.body.length,
                car.body.width - 0.25,
            );
            if (pose.translation.vector - sensor.translation.vector).norm() > reach {
                continue;
            }
            let start = prims.len() as u32;
            car.body
                .primitives(&pose, Class::MovingCar, car.paint, car.instance, &mut prims);
            objects.push([start, prims.len() as u32]);
        }
        DynamicScene::new(prims, objects)
    }
}
