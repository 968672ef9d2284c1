//! The ego car's drive: a random route through the street network, a smooth lane path, a
//! speed profile with turns and stops, and exact kinematics to sample poses at any time.
//!
//! Route: from a random street, at every junction go straight with probability
//! `1 − turn_probability` where a straight continuation exists (within 35°), otherwise turn
//! onto one of the other streets; never back. Path: the right-hand lane of each street
//! (`lane_offset` right of the centreline), cut `clearance` metres before each junction and
//! joined to the next lane by a cubic Bézier. Speed: a cruise speed per street, limited in
//! curves by `max_lateral_acceleration` (v ≤ √(a/κ)), full stops before some junctions, and
//! acceleration/braking limits (forward and backward passes over the path). Between two path
//! samples the acceleration is constant, so position as a function of time is exact.
//! Poses: heading from the path tangent, pitch and roll from the terrain under the wheels.

use nalgebra::{Isometry3, Translation3};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use crate::config::TrajectoryConfig;
use crate::geom::{self, Polyline, V2};
use crate::objects::vehicle_pose;
use crate::streets::Network;
use crate::terrain::Terrain;

/// Spacing of the path samples \[m\].
const STEP: f64 = 0.5;
/// Half window of the curvature estimate [samples].
const CURVATURE_WINDOW: usize = 8;
/// Half window of the heading estimate [samples].
const HEADING_WINDOW: usize = 3;
/// Wheelbase and track of the ego car \[m\] (a VW Passat: 2.7 m, 1.55 m).
const WHEELBASE: f64 = 2.7;
const TRACK: f64 = 1.55;

/// A drive: path samples with arrival and departure times.
#[derive(Debug, Clone)]
pub(crate) struct Trajectory {
    pos: Vec<V2>,
    heading: Vec<f64>,
    s: Vec<f64>,
    v: Vec<f64>,
    arrive: Vec<f64>,
    depart: Vec<f64>,
}

/// Kinematic state at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct State {
    pub position: V2,
    pub heading: f64,
    pub speed: f64,
}

impl Trajectory {
    /// A drive of at least `duration` seconds through `net`, starting on a random street.
    /// `stops` disables the stops before junctions when false (traffic).
    pub(crate) fn generate(
        net: &Network,
        cfg: &TrajectoryConfig,
        duration: f64,
        stops: bool,
        rng: &mut ChaCha8Rng,
    ) -> Trajectory {
        let first = rng.random_range(0..net.streets.len());
        let mut route = vec![(first, rng.random::<bool>())];
        let mut speeds = vec![rng.random_range(cfg.speed[0]..=cfg.speed[1])];
        let mut stop_after = vec![0.0];
        loop {
            let traj = build(net, cfg, &route, &speeds, &stop_after);
            if traj.duration() >= duration {
                return traj;
            }
            // Extend by a few streets at a time.
            for _ in 0..4 {
                let &(e, fwd) = route.last().expect("non-empty route");
                let street = &net.streets[e];
                let node = if fwd { street.b } else { street.a };
                let (_, t_in) = lane_end(net, e, fwd);
                let options: Vec<(usize, bool, f64)> = net.adjacency[node]
                    .iter()
                    .filter(|&&(e2, _)| e2 != e)
                    .map(|&(e2, leaves)| {
                        let (_, t_out) = lane_start(net, e2, leaves);
                        let turn = geom::cross(t_in, t_out).atan2(geom::dot(t_in, t_out));
                        (e2, leaves, turn)
                    })
                    .collect();
                let straight = options
                    .iter()
                    .enumerate()
                    .filter(|(_, o)| o.2.abs() < 35f64.to_radians())
                    .min_by(|a, b| a.1.2.abs().total_cmp(&b.1.2.abs()))
                    .map(|(i, _)| i);
                let go_straight = rng.random::<f64>() >= cfg.turn_probability;
                let pick = rng.random::<f64>();
                let choice = match straight {
                    Some(i) if go_straight || options.len() == 1 => options[i],
                    Some(i) => {
                        let others: Vec<_> = (0..options.len()).filter(|&k| k != i).collect();
                        options
                            [others[((pick * others.len() as f64) as usize).min(others.len() - 1)]]
                    }
                    None if options.is_empty() => {
                        // A dead end cannot happen (every junction keeps two streets), but a
                        // U-turn keeps the drive going if it ever does.
                        (e, !fwd, std::f64::consts::PI)
                    }
                    None => {
                        options[((pick * options.len() as f64) as usize).min(options.len() - 1)]
                    }
                };
                let stop = rng.random::<f64>() < cfg.stop_probability;
                let dwell = rng.random_range(cfg.stop_duration[0]..=cfg.stop_duration[1]);
                *stop_after.last_mut().expect("non-empty") =
                    if stops && stop { dwell } else { 0.0 };
                route.push((choice.0, choice.1));
                speeds.push(rng.random_range(cfg.speed[0]..=cfg.speed[1]));
                stop_after.push(0.0);
            }
        }
    }

    /// Time of the last path sample \[s\].
    pub(crate) fn duration(&self) -> f64 {
        self.depart.last().copied().unwrap_or(0.0)
    }

    /// Path length \[m\].
    pub(crate) fn length(&self) -> f64 {
        self.s.last().copied().unwrap_or(0.0)
    }

    /// The state at time `t` \[s\] (clamped to the drive).
    pub(crate) fn state(&self, t: f64) -> State {
        let n = self.s.len();
        let t = t.clamp(0.0, self.duration());
        // Last sample whose arrival is not after t.
        let k = self.arrive.partition_point(|&a| a <= t).max(1) - 1;
        if t <= self.depart[k] || k + 1 >= n {
            return State {
                position: self.pos[k],
                heading: self.heading[k],
                speed: if t < self.depart[k] { 0.0 } else { self.v[k] },
            };
        }
        let ds = self.s[k + 1] - self.s[k];
        let (v0, v1) = (self.v[k], self.v[k + 1]);
        let a = (v1 * v1 - v0 * v0) / (2.0 * ds);
        let tau = t - self.depart[k];
        let d = (v0 * tau + 0.5 * a * tau * tau).clamp(0.0, ds);
        let f = d / ds;
        let mut dh = self.heading[k + 1] - self.heading[k];
        dh = (dh + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        State {
            position: geom::lerp(self.pos[k], self.pos[k + 1], f),
            heading: self.heading[k] + f * dh,
            speed: v0 + a * tau,
        }
    }

    /// The world-from-LiDAR pose at time `t`: the vehicle on the terrain, the sensor
    /// `mount_height` above the ground between the wheels.
    pub(crate) fn sensor_pose(
        &self,
        t: f64,
        terrain: &Terrain,
        mount_height: f64,
    ) -> Isometry3<f64> {
        let st = self.state(t);
        let vehicle = vehicle_pose(
            terrain,
            st.position[0],
            st.position[1],
            st.heading,
            WHEELBASE,
            TRACK,
        );
        vehicle * Translation3::new(0.0, 0.0, mount_height)
    }

    /// The ground-frame pose of a vehicle at time `t` (for traffic).
    pub(crate) fn vehicle_pose(
        &self,
        t: f64,
        terrain: &Terrain,
        wheelbase: f64,
        track: f64,
    ) -> Isometry3<f64> {
        let st = self.state(t);
        vehicle_pose(
            terrain,
            st.position[0],
            st.position[1],
            st.heading,
            wheelbase,
            track,
        )
    }
}

/// The right-hand lane of street `e` in the direction of travel.
fn lane(net: &Network, e: usize, forward: bool, offset: f64) -> Polyline {
    let line = &net.streets[e].line;
    if forward {
        line.offset(-offset, 2.0)
    } else {
        line.reversed().offset(-offset, 2.0)
    }
}

fn lane_start(net: &Network, e: usize, forward: bool) -> (V2, V2) {
    let line = if forward {
        net.streets[e].line.clone()
    } else {
        net.streets[e].line.reversed()
    };
    line.at(0.0)
}

fn lane_end(net: &Network, e: usize, forward: bool) -> (V2, V2) {
    let line = if forward {
        net.streets[e].line.clone()
    } else {
        net.streets[e].line.reversed()
    };
    line.at(line.length())
}

/// Path, speed profile and timing of a route.
fn build(
    net: &Network,
    cfg: &TrajectoryConfig,
    route: &[(usize, bool)],
    speeds: &[f64],
    stop_after: &[f64],
) -> Trajectory {
    // Dense points with the cruise speed that applies at each, and stop markers.
    let mut pts: Vec<V2> = Vec::new();
    let mut cruise: Vec<f64> = Vec::new();
    let mut stops: Vec<(usize, f64)> = Vec::new();
    for (k, &(e, fwd)) in route.iter().enumerate() {
        let street = &net.streets[e];
        let (from, to) = if fwd {
            (street.a, street.b)
        } else {
            (street.b, street.a)
        };
        let ln = lane(net, e, fwd, cfg.lane_offset);
        let len = ln.length();
        let s0 = if k == 0 {
            0.0
        } else {
            net.clearance[from].min(0.45 * len)
        };
        let s1 = len - net.clearance[to].min(0.45 * len);
        // The previous turn ended just before this lane's first point.
        for p in &ln.sample(s0, s1, STEP) {
            pts.push(*p);
            cruise.push(speeds[k]);
        }
        if stop_after[k] > 0.0 {
            stops.push((pts.len() - 1, stop_after[k]));
        }
        if let Some(&(e2, fwd2)) = route.get(k + 1) {
            // Turn: a cubic Bézier from this lane's end to the next lane's start.
            let (p0, t0) = ln.at(s1);
            let ln2 = lane(net, e2, fwd2, cfg.lane_offset);
            let len2 = ln2.length();
            let from2 = if fwd2 {
                net.streets[e2].a
            } else {
                net.streets[e2].b
            };
            let (p1, t1) = ln2.at(net.clearance[from2].min(0.45 * len2));
            let h = 0.4 * geom::norm(geom::sub(p1, p0));
            let n = (geom::norm(geom::sub(p1, p0)) / STEP).ceil().max(2.0) as usize;
            let curve = geom::cubic_bezier(
                p0,
                geom::add(p0, geom::scale(t0, h)),
                geom::sub(p1, geom::scale(t1, h)),
                p1,
                n,
            );
            let slow = speeds[k].min(speeds[k + 1]);
            for p in &curve[1..curve.len() - 1] {
                pts.push(*p);
                cruise.push(slow);
            }
        }
    }
    // Arc length of every dense point, then a uniform resampling (the curvature estimate
    // needs evenly spaced samples).
    let mut cum = vec![0.0];
    for w in pts.windows(2) {
        let last = *cum.last().expect("non-empty");
        cum.push(last + geom::norm(geom::sub(w[1], w[0])));
    }
    let line = Polyline::new(pts);
    let total = line.length();
    let n = (total / STEP).ceil().max(1.0) as usize;
    let mut s = Vec::with_capacity(n + 1);
    let mut pos = Vec::with_capacity(n + 1);
    for i in 0..=n {
        let si = total * i as f64 / n as f64;
        s.push(si);
        pos.push(line.at(si).0);
    }
    let lookup = |si: f64| cum.partition_point(|&c| c <= si).clamp(1, cum.len()) - 1;
    let mut vmax: Vec<f64> = s
        .iter()
        .map(|&si| cruise[lookup(si).min(cruise.len() - 1)])
        .collect();
    let heading: Vec<f64> = (0..=n)
        .map(|i| {
            let a = pos[i.saturating_sub(HEADING_WINDOW)];
            let b = pos[(i + HEADING_WINDOW).min(n)];
            (b[1] - a[1]).atan2(b[0] - a[0])
        })
        .collect();
    for i in 0..=n {
        let (a, b) = (
            i.saturating_sub(CURVATURE_WINDOW),
            (i + CURVATURE_WINDOW).min(n),
        );
        if b > a {
            let mut dh = heading[b] - heading[a];
            dh = (dh + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            let kappa = dh.abs() / (s[b] - s[a]);
            if kappa > 1e-6 {
                vmax[i] = vmax[i].min((cfg.max_lateral_acceleration / kappa).sqrt());
            }
        }
    }
    let mut dwell = vec![0.0; n + 1];
    for &(k, d) in &stops {
        let j = ((cum[k.min(cum.len() - 1)] / total) * n as f64).round() as usize;
        let j = j.min(n);
        vmax[j] = 0.0;
        dwell[j] = d;
    }
    // Forward (acceleration) and backward (braking) passes: v² changes by at most 2·a·ds.
    let mut v = vmax.clone();
    for i in 1..=n {
        let ds = s[i] - s[i - 1];
        v[i] = v[i].min((v[i - 1] * v[i - 1] + 2.0 * cfg.max_acceleration * ds).sqrt());
    }
    for i in (0..n).rev() {
        let ds = s[i + 1] - s[i];
        v[i] = v[i].min((v[i + 1] * v[i + 1] + 2.0 * cfg.max_deceleration * ds).sqrt());
    }
    // Timing: constant acceleration between samples, dwell at stops.
    let mut arrive = vec![0.0; n + 1];
    let mut depart = vec![0.0; n + 1];
    depart[0] = dwell[0];
    for i in 1..=n {
        let ds = s[i] - s[i - 1];
        let vsum = (v[i - 1] + v[i]).max(1e-6);
        arrive[i] = depart[i - 1] + 2.0 * ds / vsum;
        depart[i] = arrive[i] + dwell[i];
    }
    Trajectory {
        pos,
        heading,
        s,
        v,
        arrive,
        depart,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::WorldConfig;
    use rand::SeedableRng;

    fn network(seed: u64) -> Network {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Network::generate(&WorldConfig::default(), &mut rng, seed).unwrap()
    }

    #[test]
    fn speeds_accelerations_and_stops_obey_the_limits() {
        let net = network(1);
        let cfg = TrajectoryConfig {
            stop_probability: 0.8,
            ..TrajectoryConfig::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let traj = Trajectory::generate(&net, &cfg, 120.0, true, &mut rng);
        assert!(traj.duration() >= 120.0);
        let dt = 0.1;
        let mut prev = traj.state(0.0);
        let mut stopped = 0;
        let mut turned = 0.0f64;
        let mut max_speed = 0.0f64;
        for i in 1..1200 {
            let st = traj.state(i as f64 * dt);
            let moved = geom::norm(geom::sub(st.position, prev.position));
            assert!(moved <= cfg.speed[1] * dt + 1e-6, "frame {i}: {moved} m");
            let acc = (st.speed - prev.speed) / dt;
            assert!(acc <= cfg.max_acceleration + 1e-6 && acc >= -cfg.max_deceleration - 1e-6);
            if st.speed < 1e-9 {
                stopped += 1;
            }
            max_speed = max_speed.max(st.speed);
            let mut dh = st.heading - prev.heading;
            dh = (dh + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            turned += dh.abs();
            prev = st;
        }
        assert!(stopped >= 10, "no stop: {stopped}");
        assert!(max_speed > cfg.speed[0], "{max_speed}");
        assert!(
            turned > std::f64::consts::FRAC_PI_2,
            "never turned: {turned}"
        );
    }

    #[test]
    fn the_ego_lane_is_right_of_the_centreline() {
        let net = network(4);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let cfg = TrajectoryConfig::default();
        let traj = Trajectory::generate(&net, &cfg, 30.0, false, &mut rng);
        assert!(traj.length() > 100.0);
        let st = traj.state(1.0);
        // The nearest centreline lies lane_offset to the left of the car.
        let left = [-st.heading.sin(), st.heading.cos()];
        let centre = geom::add(st.position, geom::scale(left, cfg.lane_offset));
        let mut best = f64::INFINITY;
        for street in &net.streets {
            for w in street.line.points().windows(2) {
                best = best.min(geom::segment_distance(centre, w[0], w[1]).1);
            }
        }
        assert!(best < 0.3, "centreline {best} m from where it should be");
    }
}
