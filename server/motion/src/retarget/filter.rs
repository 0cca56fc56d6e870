//! Resampling and smoothing of canonical joint tracks: linear resampling to the output rate, a
//! zero-phase Gaussian for batch clips and a one-euro filter for live streams; and the joint
//! slew limit of the output (zero-phase in batch, causal live).

use nalgebra::Vector3;

use super::human::CanonPose;

/// Linear resampling of poses sampled at `fps_in` to `fps_out`, from time 0 to the last input
/// sample (inclusive when it falls on an output tick). A joint missing in either neighbour is
/// missing in the result.
pub(crate) fn resample(poses: &[CanonPose], fps_in: f64, fps_out: f64) -> Vec<CanonPose> {
    if poses.len() < 2 || (fps_in - fps_out).abs() < 1e-12 {
        return poses.to_vec();
    }
    let duration_secs = (poses.len() - 1) as f64 / fps_in;
    let n_out = (duration_secs * fps_out + 1e-9).floor() as usize + 1;
    (0..n_out)
        .map(|k| {
            let t = k as f64 / fps_out * fps_in;
            let i = (t.floor() as usize).min(poses.len() - 2);
            let a = (t - i as f64).clamp(0.0, 1.0);
            let (p, q) = (&poses[i], &poses[i + 1]);
            CanonPose(std::array::from_fn(|j| match (p.0[j], q.0[j]) {
                (Some(x), Some(y)) => Some(x + (y - x) * a),
                _ => None,
            }))
        })
        .collect()
}

/// Zero-phase Gaussian smoothing (σ in frames) of every joint track; near the ends the kernel
/// is truncated and renormalised, so a clip's first and last frames are not pulled to zero.
pub(crate) fn gaussian_smooth(poses: &mut [CanonPose], sigma_frames: f64) {
    if sigma_frames <= 0.0 || poses.len() < 3 {
        return;
    }
    let radius = (3.0 * sigma_frames).ceil() as usize;
    let kernel: Vec<f64> = (0..=radius).map(|d| (-0.5 * (d as f64 / sigma_frames).powi(2)).exp()).collect();
    let original = poses.to_vec();
    let n = poses.len();
    for j in 0..original[0].0.len() {
        for (i, pose) in poses.iter_mut().enumerate() {
            let Some(_) = original[i].0[j] else { continue };
            let mut acc = Vector3::zeros();
            let mut wsum = 0.0;
            let lo = i.saturating_sub(radius);
            let hi = (i + radius).min(n - 1);
            for (k, other) in original.iter().enumerate().take(hi + 1).skip(lo) {
                if let Some(p) = other.0[j] {
                    let w = kernel[k.abs_diff(i)];
                    acc += p * w;
                    wsum += w;
                }
            }
            if wsum > 0.0 {
                pose.0[j] = Some(acc / wsum);
            }
        }
    }
}

/// The one-euro filter (Casiez et al. 2012) on 3-vectors: a first-order low-pass whose cutoff
/// rises with speed (little lag when moving fast, little jitter when still).
#[derive(Debug, Clone)]
pub(crate) struct OneEuro {
    pub min_cutoff_hz: f64,
    pub beta: f64,
    pub d_cutoff_hz: f64,
    state: Option<(Vector3<f64>, Vector3<f64>)>,
}

fn alpha(cutoff_hz: f64, dt_secs: f64) -> f64 {
    let tau = 1.0 / (2.0 * std::f64::consts::PI * cutoff_hz);
    1.0 / (1.0 + tau / dt_secs)
}

impl OneEuro {
    pub(crate) fn new(min_cutoff_hz: f64, beta: f64, d_cutoff_hz: f64) -> Self {
        Self { min_cutoff_hz, beta, d_cutoff_hz, state: None }
    }

    pub(crate) fn filter(&mut self, x: Vector3<f64>, dt_secs: f64) -> Vector3<f64> {
        let Some((prev, dprev)) = self.state else {
            self.state = Some((x, Vector3::zeros()));
            return x;
        };
        let dx = (x - prev) / dt_secs;
        let dx_hat = dprev + (dx - dprev) * alpha(self.d_cutoff_hz, dt_secs);
        let cutoff = self.min_cutoff_hz + self.beta * dx_hat.norm();
        let x_hat = prev + (x - prev) * alpha(cutoff, dt_secs);
        self.state = Some((x_hat, dx_hat));
        x_hat
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canon::Canon;

    fn track(values: &[f64]) -> Vec<CanonPose> {
        values
            .iter()
            .map(|v| {
                let mut p = CanonPose([None; Canon::COUNT]);
                p.0[0] = Some(Vector3::new(*v, 0.0, 0.0));
                p
            })
            .collect()
    }

    #[test]
    fn resampling_keeps_the_duration_and_interpolates() {
        let poses = track(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]); // 6 intervals at 30 fps = 0.2 s
        let out = resample(&poses, 30.0, 50.0);
        assert_eq!(out.len(), 11);
        for (k, p) in out.iter().enumerate() {
            let x = p.0[0].expect("present").x;
            assert!((x - k as f64 * 30.0 / 50.0).abs() < 1e-12, "{k}: {x}");
        }
    }

    #[test]
    fn gaussian_keeps_lines_and_ends() {
        let mut poses = track(&(0..20).map(f64::from).collect::<Vec<_>>());
        gaussian_smooth(&mut poses, 1.5);
        for (i, p) in poses.iter().enumerate().skip(5).take(10) {
            assert!((p.0[0].expect("x").x - i as f64).abs() < 1e-9);
        }
        assert!(poses[0].0[0].expect("x").x < 1.0);
    }

    #[test]
    fn one_euro_converges_to_a_constant() {
        let mut f = OneEuro::new(1.0, 0.1, 1.0);
        let mut y = Vector3::zeros();
        for _ in 0..500 {
            y = f.filter(Vector3::new(1.0, 2.0, 3.0), 0.02);
        }
        assert!((y - Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-6);
    }
}

/// The largest joint change per frame: `scale` × each joint's URDF velocity limit × `dt_secs`
/// (unlimited for a joint without a limit, or when `scale` is 0).
pub(crate) fn max_joint_steps(model: &super::RobotModel, scale: f64, dt_secs: f64) -> [f64; exbody_schema::ACTION_DIM] {
    std::array::from_fn(|j| {
        let v = model.joints[j].velocity_radps;
        if scale > 0.0 && v > 0.0 && dt_secs > 0.0 { v * scale * dt_secs } else { f64::INFINITY }
    })
}

/// Causal slew limit: `q` moved towards, at most `step` away from, `prev`.
pub(crate) fn slew_limit(q: &mut [f64], prev: &[f64], step: &[f64]) {
    for ((v, p), s) in q.iter_mut().zip(prev).zip(step) {
        *v = v.clamp(p - s, p + s);
    }
}

/// Zero-phase slew limit of joint tracks: the mean of a forward and a backward causal pass, so
/// a jump becomes a ramp centred on it (each pass moves at most `step` per frame, and so does
/// their mean). Values stay between the track's own extremes, hence within joint limits.
pub(crate) fn slew_limit_zero_phase<const N: usize>(tracks: &mut [[f64; N]], step: &[f64; N]) {
    if tracks.len() < 2 || step.iter().all(|s| s.is_infinite()) {
        return;
    }
    let mut fwd = tracks.to_vec();
    for i in 1..fwd.len() {
        let prev = fwd[i - 1];
        slew_limit(&mut fwd[i], &prev, step);
    }
    let mut bwd = tracks.to_vec();
    for i in (0..bwd.len() - 1).rev() {
        let next = bwd[i + 1];
        slew_limit(&mut bwd[i], &next, step);
    }
    for ((t, f), b) in tracks.iter_mut().zip(&fwd).zip(&bwd) {
        for j in 0..N {
            t[j] = 0.5 * (f[j] + b[j]);
        }
    }
}
