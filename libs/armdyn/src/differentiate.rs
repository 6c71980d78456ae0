//! Accelerations from sampled rates: the least-squares slope of the last N samples.
//!
//! The wrench from joint torques needs the accelerations that the sensed torques include (the
//! arms' own links carried along by the leaning, rolling body and by their joints): without them
//! the arms' 13 kg accelerating with the robot read as hand force. The robot measures rates (gyro,
//! ball and joint encoders), not accelerations. Differencing two samples 2 ms apart multiplies
//! their noise by 700 (0.005 m/s of ball-speed noise: 3.5 m/s^2); the slope over N samples of
//! spacing dt has the noise `sigma sqrt(12 / (N^3 dt^2))` (N = 25 at 500 Hz: 0.03 m/s^2) and
//! describes the middle of its window, (N - 1) dt / 2 back.

use crate::DOF;
use crate::frames::BodyPose;

/// Largest `accel_window_samples` a config may give (2 s at 500 Hz).
pub const MAX_WINDOW_SAMPLES: usize = 1000;

/// Why `samples` is no window for [`MeasuredAccelerations`] (0 means "not estimated" to its
/// callers; a slope needs 3 samples at least), or None.
pub fn window_samples_error(samples: usize) -> Option<String> {
    match samples {
        1 | 2 => Some(format!(
            "{samples} cannot give a slope: 0 (not estimated) or at least 3 samples"
        )),
        n if n > MAX_WINDOW_SAMPLES => {
            Some(format!("{n} is out of range [0, {MAX_WINDOW_SAMPLES}]"))
        }
        _ => None,
    }
}

/// The slope of each of `C` channels over the last `capacity` samples, by their own timestamps
/// (real-time samples are not evenly spaced). Allocates only at construction.
#[derive(Debug, Clone)]
pub struct SlopeWindow<const C: usize> {
    t_s: Vec<f64>,
    y: Vec<[f64; C]>,
    /// Index of the oldest sample.
    head: usize,
    len: usize,
    /// A gap longer than this (or time going back) empties the window: across a restart or a
    /// lost input the slope would join unrelated motions.
    max_gap_s: f64,
}

impl<const C: usize> SlopeWindow<C> {
    /// `capacity` >= 2 samples.
    pub fn new(capacity: usize, max_gap_s: f64) -> Self {
        let capacity = capacity.max(2);
        Self {
            t_s: vec![0.0; capacity],
            y: vec![[0.0; C]; capacity],
            head: 0,
            len: 0,
            max_gap_s,
        }
    }

    pub fn capacity(&self) -> usize {
        self.t_s.len()
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn clear(&mut self) {
        self.head = 0;
        self.len = 0;
    }

    fn newest_t(&self) -> Option<f64> {
        (self.len > 0).then(|| self.t_s[(self.head + self.len - 1) % self.capacity()])
    }

    /// Adds a sample; one with the newest sample's stamp is taken as that sample again and
    /// ignored. A non-finite one empties the window (and is not kept): the slope restarts from
    /// good data instead of carrying a NaN for N samples.
    pub fn push(&mut self, t_s: f64, y: [f64; C]) {
        if !t_s.is_finite() || y.iter().any(|v| !v.is_finite()) {
            self.clear();
            return;
        }
        if let Some(last) = self.newest_t() {
            if t_s == last {
                return; // the same sample again
            }
            if t_s < last || t_s - last > self.max_gap_s {
                self.clear();
            }
        }
        let cap = self.capacity();
        if self.len == cap {
            self.t_s[self.head] = t_s;
            self.y[self.head] = y;
            self.head = (self.head + 1) % cap;
        } else {
            let i = (self.head + self.len) % cap;
            self.t_s[i] = t_s;
            self.y[i] = y;
            self.len += 1;
        }
    }

    /// The least-squares slope per channel, once the window holds at least half its capacity
    /// (and 3 samples); None before.
    pub fn slope(&self) -> Option<[f64; C]> {
        let cap = self.capacity();
        if self.len < 3 || 2 * self.len < cap {
            return None;
        }
        let idx = |k: usize| (self.head + k) % cap;
        // Times relative to the oldest sample: stamps in ns since the epoch lose digits squared.
        let t0 = self.t_s[idx(0)];
        let n = self.len as f64;
        let t_mean = (0..self.len).map(|k| self.t_s[idx(k)] - t0).sum::<f64>() / n;
        let mut stt = 0.0;
        let mut sty = [0.0; C];
        let mut y_mean = [0.0; C];
        for k in 0..self.len {
            for (c, m) in y_mean.iter_mut().enumerate() {
                *m += self.y[idx(k)][c] / n;
            }
        }
        for k in 0..self.len {
            let dt = self.t_s[idx(k)] - t0 - t_mean;
            stt += dt * dt;
            for c in 0..C {
                sty[c] += dt * (self.y[idx(k)][c] - y_mean[c]);
            }
        }
        if stt <= 0.0 {
            return None;
        }
        Some(sty.map(|s| s / stt))
    }
}

/// The accelerations that joint torques include, from the rates the robot measures: the body's
/// (the IMU's lean and yaw rates, the ball's velocity) and the joints' (encoder velocities). Both
/// the wrench from joint torques and the Eq. 4 law need them: the arms' links are carried along
/// by the leaning, rolling body.
#[derive(Debug, Clone)]
pub struct MeasuredAccelerations {
    /// [ball v_x, v_y, lean rate x, y, yaw rate].
    body: SlopeWindow<5>,
    /// [left qd; right qd].
    joints: SlopeWindow<{ 2 * DOF }>,
}

impl MeasuredAccelerations {
    /// A gap of this many seconds (a restarted sim, a lost input) starts the slopes afresh.
    pub const MAX_GAP_S: f64 = 0.05;

    /// Slopes over `window` samples of each.
    pub fn new(window: usize) -> Self {
        Self {
            body: SlopeWindow::new(window, Self::MAX_GAP_S),
            joints: SlopeWindow::new(window, Self::MAX_GAP_S),
        }
    }

    /// Takes a body sample (its stamp, the ball's velocity; the rates are `pose`'s) and writes
    /// the body's accelerations into `pose` (left zero until the window holds enough samples).
    pub fn update_body(&mut self, pose: &mut BodyPose, stamp_s: f64, ball_vel_mps: [f64; 2]) {
        self.body.push(
            stamp_s,
            [
                ball_vel_mps[0],
                ball_vel_mps[1],
                pose.lean_rate_radps[0],
                pose.lean_rate_radps[1],
                pose.yaw_rate_radps,
            ],
        );
        if let Some(a) = self.body.slope() {
            pose.ball_accel_mps2 = [a[0], a[1]];
            pose.lean_accel_radps2 = [a[2], a[3]];
            pose.yaw_accel_radps2 = a[4];
        }
    }

    /// Takes a joint sample; the joints' accelerations [left, right] (None until the window
    /// holds enough samples). The Eq. 4 law decides them itself and does not need this.
    pub fn update_joints(
        &mut self,
        stamp_s: f64,
        qd_radps: &[[f64; DOF]; 2],
    ) -> Option<[[f64; DOF]; 2]> {
        let mut qd = [0.0; 2 * DOF];
        qd[..DOF].copy_from_slice(&qd_radps[0]);
        qd[DOF..].copy_from_slice(&qd_radps[1]);
        self.joints.push(stamp_s, qd);
        self.joints.slope().map(|a| {
            let mut qdd = [[0.0; DOF]; 2];
            qdd[0].copy_from_slice(&a[..DOF]);
            qdd[1].copy_from_slice(&a[DOF..]);
            qdd
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ramp_gives_its_slope_from_half_a_window_on() {
        let mut w = SlopeWindow::<2>::new(10, 0.1);
        for k in 0..4 {
            w.push(k as f64 * 0.002, [0.5 * k as f64 * 0.002, -1.0]);
            assert!(w.slope().is_none(), "{k}");
        }
        for k in 4..40 {
            let t = k as f64 * 0.002;
            w.push(t, [0.5 * t + 3.0, -2.0 * t]);
            let s = w.slope().unwrap();
            // From the 14th sample on the window holds only the second ramp.
            if k >= 13 {
                assert!(
                    (s[0] - 0.5).abs() < 1e-9 && (s[1] + 2.0).abs() < 1e-9,
                    "{s:?}"
                );
            }
        }
        assert_eq!(w.len(), 10);
    }

    #[test]
    fn uneven_spacing_and_large_stamps_keep_the_slope() {
        let mut w = SlopeWindow::<1>::new(8, 0.1);
        let t0 = 1.7e9; // seconds since the epoch, as a wall-clock stamp
        for k in 0..8 {
            let t = t0 + k as f64 * 0.002 + if k % 2 == 0 { 0.0003 } else { 0.0 };
            w.push(t, [4.0 * (t - t0)]);
        }
        assert!((w.slope().unwrap()[0] - 4.0).abs() < 1e-4);
    }

    #[test]
    fn noise_falls_as_the_window_grows() {
        // White noise of std 0.005 at 500 Hz on a constant: the slope's std over many windows
        // against sigma sqrt(12 / (N^3 dt^2)).
        for n in [10usize, 25] {
            let mut w = SlopeWindow::<1>::new(n, 0.1);
            let mut s = 12345u64;
            let mut sum2 = 0.0;
            let mut m = 0;
            for k in 0..20_000 {
                // Two uniform draws summed: a noise of known std (0.005), no extra crate.
                let mut u = || {
                    s = s
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
                };
                let e = (u() + u()) * 0.005 * 6f64.sqrt();
                w.push(k as f64 * 0.002, [e]);
                if let Some(v) = w.slope()
                    && k >= n
                {
                    sum2 += v[0] * v[0];
                    m += 1;
                }
            }
            let got = (sum2 / m as f64).sqrt();
            let want = 0.005 * (12.0 / ((n as f64).powi(3) * 0.002f64.powi(2))).sqrt();
            assert!((got / want - 1.0).abs() < 0.15, "N {n}: {got} vs {want}");
        }
    }

    #[test]
    fn measured_accelerations_fill_the_pose_once_the_windows_are_half_full() {
        let mut m = MeasuredAccelerations::new(10);
        let mut last = None;
        for k in 0..12 {
            let t = k as f64 * 0.002;
            let mut pose = BodyPose {
                lean_rate_radps: [0.3 * t, -0.1 * t],
                yaw_rate_radps: 0.2 * t,
                ..Default::default()
            };
            let mut qd = [[0.0; DOF]; 2];
            qd[1][3] = -0.7 * t;
            m.update_body(&mut pose, t, [1.5 * t, 0.0]);
            let qdd = m.update_joints(t, &qd);
            if k < 4 {
                assert!(qdd.is_none() && pose.ball_accel_mps2 == [0.0, 0.0], "{k}");
            }
            last = Some((pose, qdd));
        }
        let (pose, qdd) = last.unwrap();
        assert!((pose.ball_accel_mps2[0] - 1.5).abs() < 1e-9);
        assert!((pose.lean_accel_radps2[0] - 0.3).abs() < 1e-9);
        assert!((pose.lean_accel_radps2[1] + 0.1).abs() < 1e-9);
        assert!((pose.yaw_accel_radps2 - 0.2).abs() < 1e-9);
        assert!((qdd.unwrap()[1][3] + 0.7).abs() < 1e-9);
    }

    #[test]
    fn a_window_of_one_or_two_samples_or_beyond_the_limit_is_refused() {
        assert!(window_samples_error(0).is_none() && window_samples_error(3).is_none());
        assert!(window_samples_error(2).unwrap().contains("at least 3"));
        assert!(window_samples_error(MAX_WINDOW_SAMPLES + 1).is_some());
    }

    #[test]
    fn a_gap_time_going_back_or_a_nan_empties_the_window() {
        let mut w = SlopeWindow::<1>::new(4, 0.01);
        for k in 0..4 {
            w.push(k as f64 * 0.002, [k as f64]);
        }
        assert!(w.slope().is_some());
        w.push(0.5, [0.0]); // a 0.49 s gap
        assert_eq!(w.len(), 1);
        w.push(0.502, [1.0]);
        w.push(0.502, [7.0]); // the same stamp: ignored
        assert_eq!(w.len(), 2);
        w.push(0.501, [1.0]); // back in time
        assert_eq!(w.len(), 1);
        w.push(0.503, [f64::NAN]);
        assert!(w.is_empty() && w.slope().is_none());
    }
}
