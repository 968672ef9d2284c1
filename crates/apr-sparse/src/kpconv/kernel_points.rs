//! The rigid kernel points of KPConv (Thomas et al., ICCV 2019) as Predator uses them: the
//! 15-point "center" disposition, jittered, scaled by the convolution radius and turned about
//! the vertical axis (KPConv `kernels/kernel_points.py::load_kernels`, `fixed = 'center'`;
//! docs/REFERENCES.md, the Predator rows).

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::{Error, Result};

/// The 15-point disposition on the unit sphere of Predator's `k_015_center_3D.ply`: the
/// centre, then 14 points at radius ≈ 0.661 (x, y, z).
pub const UNIT_DISPOSITION_15: [[f32; 3]; 15] = [
    [0.0, 0.0, 0.0],
    [-0.498206, 0.418268, 0.117367],
    [-0.241236, -0.342140, -0.511548],
    [-0.282881, -0.586143, 0.115532],
    [0.290540, -0.100932, -0.585091],
    [0.428200, 0.399299, -0.306818],
    [-0.635865, -0.081964, -0.160904],
    [-0.431811, -0.147294, 0.478310],
    [-0.044666, 0.279732, 0.597233],
    [0.225524, -0.344625, 0.507947],
    [0.638892, -0.169149, -0.011901],
    [-0.225524, 0.344625, -0.507947],
    [0.490547, 0.268807, 0.352192],
    [0.252331, -0.597067, -0.129511],
    [0.034154, 0.658583, 0.045140],
];

/// Standard deviation of the jitter added to the unit disposition \[1\] (`load_kernels`).
pub const KERNEL_JITTER: f64 = 0.01;

/// The kernel points of a convolution of neighbourhood radius `radius` \[m\], drawn from
/// `seed`: `(u + ε) · radius · R`, with `u` the unit disposition, `ε ~ N(0, 0.01²)` per
/// coordinate and `R` a rotation about z by an angle `θ ~ U[0, 2π)` applied to row vectors
/// (`np.matmul(points, R)` with `R = [[c, −s, 0], [s, c, 0], [0, 0, 1]]`). The draws come
/// from ChaCha8 (θ first, then the jitter row by row), not numpy's generator, so the points
/// differ from a given PyTorch run but follow the same distribution; a checkpoint stores the
/// points it was trained with.
pub fn kernel_points(radius: f32, seed: u64) -> Result<Vec<[f32; 3]>> {
    if !(radius.is_finite() && radius > 0.0) {
        return Err(Error::invalid(
            "radius",
            radius,
            "must be a positive finite length [m]",
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let theta = rng.random::<f64>() * std::f64::consts::TAU;
    let (s, c) = theta.sin_cos();
    Ok(UNIT_DISPOSITION_15
        .iter()
        .map(|u| {
            let mut p = [0.0f64; 3];
            for (a, v) in p.iter_mut().enumerate() {
                let e: f64 = rng.sample(StandardNormal);
                *v = (f64::from(u[a]) + KERNEL_JITTER * e) * f64::from(radius);
            }
            // Row vector times R.
            [
                (p[0] * c + p[1] * s) as f32,
                (-p[0] * s + p[1] * c) as f32,
                p[2] as f32,
            ]
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_disposition_is_a_centre_and_a_shell() {
        assert_eq!(UNIT_DISPOSITION_15[0], [0.0; 3]);
        for p in &UNIT_DISPOSITION_15[1..] {
            let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            assert!((r - 0.661).abs() < 0.012, "{p:?} at {r}");
        }
    }

    #[test]
    fn kernel_points_are_the_disposition_scaled_jittered_and_turned_about_z() {
        let r = 1.275;
        let kp = kernel_points(r, 7).unwrap();
        assert_eq!(kp.len(), 15);
        assert_eq!(kp, kernel_points(r, 7).unwrap());
        assert_ne!(kp, kernel_points(r, 8).unwrap());
        // A rotation about z keeps heights and horizontal radii; the jitter moves each by at
        // most a few σ · radius.
        let tol = 5.0 * KERNEL_JITTER as f32 * r;
        for (p, u) in kp.iter().zip(UNIT_DISPOSITION_15) {
            assert!((p[2] - u[2] * r).abs() < tol, "{p:?} vs {u:?}");
            let h = (p[0] * p[0] + p[1] * p[1]).sqrt();
            let hu = (u[0] * u[0] + u[1] * u[1]).sqrt() * r;
            assert!((h - hu).abs() < 1.5 * tol, "{p:?} vs {u:?}");
        }
        // The turn is not the identity (θ = 0 has probability zero): some point moves in xy
        // by more than the jitter could.
        let moved = kp.iter().zip(UNIT_DISPOSITION_15).any(|(p, u)| {
            ((p[0] - u[0] * r).powi(2) + (p[1] - u[1] * r).powi(2)).sqrt() > 2.0 * tol
        });
        assert!(moved);
        assert!(kernel_points(0.0, 1).is_err());
        assert!(kernel_points(f32::NAN, 1).is_err());
    }
}
