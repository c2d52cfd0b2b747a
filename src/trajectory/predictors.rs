//! The linear baselines of SPEC.md "Trajectory maths". Inputs are f32
//! centroids; the arithmetic is f64 so a walker with exactly representable
//! positions is forecast exactly.

use glam::{DVec2, Vec2};

use super::types::{FUTURE, PAST};
use crate::error::{Error, Result};

/// Constant velocity: `v` = mean of the last K differences, K = 5 by default.
/// The field is private so K is always in 1..=9 (K differences need K+1 of
/// the 10 past centroids).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CvParams {
    steps: usize,
}

impl CvParams {
    pub const DEFAULT_STEPS: usize = 5;

    pub fn new(steps: usize) -> Result<Self> {
        if !(1..PAST).contains(&steps) {
            return Err(Error::Invalid(format!(
                "constant velocity: K = {steps} differences, expected 1..={}",
                PAST - 1
            )));
        }
        Ok(CvParams { steps })
    }

    pub fn steps(&self) -> usize {
        self.steps
    }
}

impl Default for CvParams {
    fn default() -> Self {
        CvParams {
            steps: Self::DEFAULT_STEPS,
        }
    }
}

/// Where the CA velocity is taken. The default is `Mean`, the paper's: on
/// JAAD's test videos it gives CA MSE 1182.9 and DE@15 52.75 (the paper
/// reports 52.8); `Last` gives 2257.9 and 71.18.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum CaVelocity {
    /// The mean of the 9 differences moved from the middle of the window
    /// (t-4.5) to t: `v = mean + 4.5 a`. With it a constant-acceleration
    /// walker is forecast exactly, but noisy real tracks do worse: the
    /// acceleration's noise is amplified.
    Last,
    /// The plain mean of the 9 differences, SPEC.md's formula and the
    /// paper's baseline. It is the velocity at t-4.5, so a
    /// constant-acceleration walker is off by `4.5 a k` at step k.
    #[default]
    Mean,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CaParams {
    pub velocity: CaVelocity,
}

fn d(v: Vec2) -> DVec2 {
    v.as_dvec2()
}

/// The CV velocity: the mean of the last K differences `L[t-i+1] - L[t-i]`.
pub fn cv_velocity(past: &[Vec2; PAST], params: &CvParams) -> DVec2 {
    let k = params.steps;
    let sum: DVec2 = (PAST - k..PAST).map(|i| d(past[i]) - d(past[i - 1])).sum();
    sum / k as f64
}

/// `Lcv[t+k] = L[t] + k v`, k = 1..=15.
pub fn constant_velocity(past: &[Vec2; PAST], params: &CvParams) -> [Vec2; FUTURE] {
    let v = cv_velocity(past, params);
    let last = d(past[PAST - 1]);
    std::array::from_fn(|i| (last + (i + 1) as f64 * v).as_vec2())
}

/// The CA velocity (see [`CaVelocity`]) and acceleration: `a` = mean of the
/// 8 second differences over the 10 past centroids.
pub fn ca_velocity_acceleration(past: &[Vec2; PAST], params: &CaParams) -> (DVec2, DVec2) {
    let diffs: [DVec2; PAST - 1] = std::array::from_fn(|i| d(past[i + 1]) - d(past[i]));
    let mean_v = diffs.iter().copied().sum::<DVec2>() / (PAST - 1) as f64;
    let a = diffs.windows(2).map(|w| w[1] - w[0]).sum::<DVec2>() / (PAST - 2) as f64;
    let v = match params.velocity {
        // The mean of the differences d_1..d_9 is the velocity at the middle
        // of the window; moving it to the last centroid adds (PAST-1)/2 * a.
        CaVelocity::Last => mean_v + 0.5 * (PAST - 1) as f64 * a,
        CaVelocity::Mean => mean_v,
    };
    (v, a)
}

/// `Lca[t+k] = L[t] + k v + a k^2 / 2`, k = 1..=15.
pub fn constant_acceleration(past: &[Vec2; PAST], params: &CaParams) -> [Vec2; FUTURE] {
    let (v, a) = ca_velocity_acceleration(past, params);
    let last = d(past[PAST - 1]);
    std::array::from_fn(|i| {
        let k = (i + 1) as f64;
        (last + k * v + 0.5 * k * k * a).as_vec2()
    })
}
