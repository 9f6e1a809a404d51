//! The IMU on the base, for every simulator: [`ImuSensor`] turns a true state (orientation,
//! angular rate, specific force) into what the HI14M0 reports (bias and white noise added,
//! magnetic field and Euler angles from the orientation) and into HiPNUC 0x91 frames;
//! [`ImuModel`] is the gantry's fixed base (the quaternion is the configured tilt, the gyro
//! reads only bias and noise, the accelerometer gravity's reaction). The rotation helpers are
//! the one copy of the simulators' quaternion conventions (w, x, y, z; body → navigation), on
//! glam's `DQuat`. [`ImuClock`] is the sensor's own crystal: when its samples leave, on the
//! host's `CLOCK_MONOTONIC`.

use devices::hipnuc::{HI91_FRAME_LEN, Hi91, encode_hi91_frame};
use devices::imu::ImuMeasurement;
use glam::{DMat3, DQuat, DVec3, EulerRot};

use crate::config::ImuParams;
use crate::faults::Rng;

/// The sensor's own errors and outputs: bias and white noise from [`ImuParams`], the rest of a
/// HI14M0's report (field, Euler angles, temperature, pressure) from the true state.
#[derive(Debug, Clone)]
pub struct ImuSensor {
    params: ImuParams,
    rng: Rng,
}

impl ImuSensor {
    /// A sensor with `params`' noise, bias, temperature, pressure and field.
    pub fn new(params: ImuParams) -> ImuSensor {
        ImuSensor {
            params,
            rng: Rng::new(params.seed),
        }
    }

    /// What the sensor reports at device time `device_time_ms` for a body with orientation
    /// `quat_wxyz` (unit, body → navigation), angular rate `gyro_radps` and specific force
    /// `accel_mps2` (both in the body frame).
    pub fn measure(
        &mut self,
        quat_wxyz: [f64; 4],
        gyro_radps: [f64; 3],
        accel_mps2: [f64; 3],
        device_time_ms: u32,
    ) -> ImuMeasurement {
        let p = &self.params;
        let accel: [f32; 3] = std::array::from_fn(|i| {
            (accel_mps2[i] + p.accel_noise_mps2 * self.rng.gaussian()) as f32
        });
        let gyro: [f32; 3] = std::array::from_fn(|i| {
            (gyro_radps[i] + p.gyro_bias_radps[i] + p.gyro_noise_radps * self.rng.gaussian()) as f32
        });
        ImuMeasurement {
            accel_mps2: accel,
            gyro_radps: gyro,
            mag_ut: world_to_body(quat_wxyz, p.mag_nav_ut).map(|m| m as f32),
            euler_rad: rpy_from_quat(quat_wxyz).map(|a| a as f32),
            quat_wxyz: quat_wxyz.map(|q| q as f32),
            temperature_c: p.temperature_c as f32,
            pressure_pa: p.pressure_pa as f32,
            device_time_ms,
            status: 0,
        }
    }

    /// [`ImuSensor::measure`] as the 0x91 frame on the wire.
    pub fn frame(
        &mut self,
        quat_wxyz: [f64; 4],
        gyro_radps: [f64; 3],
        accel_mps2: [f64; 3],
        device_time_ms: u32,
    ) -> [u8; HI91_FRAME_LEN] {
        let m = self.measure(quat_wxyz, gyro_radps, accel_mps2, device_time_ms);
        encode_hi91_frame(&Hi91::from_sample(&m))
    }
}

/// How long the rate's wander takes to forget itself, s (an Ornstein–Uhlenbeck process: a
/// crystal's frequency wanders with temperature over tens of seconds).
pub const WANDER_TAU_S: f64 = 30.0;

/// The HI14M0's own clock, as the host sees it: sample `k` leaves at `first + Σ period·(1 −
/// ε_j)`, where `ε = rate_error_ppm + wander` (positive: the sensor runs fast) and the wander
/// is an Ornstein–Uhlenbeck process of standard deviation `rate_wander_ppm` and time constant
/// [`WANDER_TAU_S`], stepped every sample. The first sample comes at a phase drawn from the
/// clock's seed (`imu.clock_seed`, or the start time when absent: a different phase every
/// run), or at `imu.phase_us` on the monotonic grid (experiments only).
#[derive(Debug, Clone)]
pub struct ImuClock {
    period_ns: f64,
    rate_error_ppm: f64,
    wander_sigma_ppm: f64,
    wander_ppm: f64,
    next_ns: f64,
    index: u64,
    seed: u64,
    rng: Rng,
}

impl ImuClock {
    /// The clock of an IMU with `params` powered up at host time `start_ns`.
    pub fn new(params: &ImuParams, start_ns: u64) -> ImuClock {
        let period_ns = 1e9 / params.rate_hz;
        let seed = params.clock_seed.unwrap_or(start_ns);
        let mut rng = Rng::new(seed);
        let first_ns = match params.phase_us {
            Some(p) => {
                let phase = p * 1e3;
                let k = ((start_ns as f64 - phase) / period_ns).floor() + 1.0;
                k * period_ns + phase
            }
            None => start_ns as f64 + rng.uniform() * period_ns,
        };
        ImuClock {
            period_ns,
            rate_error_ppm: params.rate_error_ppm,
            wander_sigma_ppm: params.rate_wander_ppm,
            wander_ppm: 0.0,
            next_ns: first_ns,
            index: 0,
            seed,
            rng,
        }
    }

    /// When the next sample leaves, host ns.
    pub fn next_ns(&self) -> u64 {
        self.next_ns as u64
    }

    /// The next sample's stamp on the sensor's own clock, ms since it powered up.
    pub fn device_ms(&self) -> u32 {
        (self.index as f64 * self.period_ns / 1e6) as u32
    }

    /// The rate error now (offset and wander), ppm.
    pub fn rate_error_ppm(&self) -> f64 {
        self.rate_error_ppm + self.wander_ppm
    }

    /// The seed its phase and wander come from (logged, so a run can be repeated).
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// On to the next sample.
    pub fn advance(&mut self) {
        let dt = self.period_ns / 1e9 / WANDER_TAU_S;
        self.wander_ppm +=
            -self.wander_ppm * dt + self.wander_sigma_ppm * (2.0 * dt).sqrt() * self.rng.gaussian();
        self.next_ns += self.period_ns * (1.0 - self.rate_error_ppm() * 1e-6);
        self.index += 1;
    }
}

/// A static IMU.
#[derive(Debug, Clone)]
pub struct ImuModel {
    sensor: ImuSensor,
    quat_wxyz: [f64; 4],
    accel_body_mps2: [f64; 3],
}

/// Body → navigation rotation matrix for roll, pitch, yaw (ZYX: `Rz(yaw)·Ry(pitch)·Rx(roll)`),
/// row by row.
pub fn rotation_from_rpy(rpy: [f64; 3]) -> [[f64; 3]; 3] {
    rows(DMat3::from_euler(EulerRot::ZYX, rpy[2], rpy[1], rpy[0]))
}

/// The same rotation as a unit quaternion w, x, y, z.
pub fn quat_from_rpy(rpy: [f64; 3]) -> [f64; 4] {
    wxyz(DQuat::from_euler(EulerRot::ZYX, rpy[2], rpy[1], rpy[0]))
}

/// Roll, pitch, yaw (ZYX) of a unit quaternion w, x, y, z: the inverse of [`quat_from_rpy`].
pub fn rpy_from_quat(q: [f64; 4]) -> [f64; 3] {
    let (yaw, pitch, roll) = quat(q).to_euler(EulerRot::ZYX);
    [roll, pitch, yaw]
}

/// The rotation matrix of unit quaternion w, x, y, z (body → navigation), row by row.
pub fn rotation_from_quat(q: [f64; 4]) -> [[f64; 3]; 3] {
    rows(DMat3::from_quat(quat(q)))
}

/// `Rᵀ·v` for the rotation of unit quaternion `q`: a world vector seen in the body frame.
pub fn world_to_body(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    (quat(q).inverse() * DVec3::from_array(v)).to_array()
}

fn quat([w, x, y, z]: [f64; 4]) -> DQuat {
    DQuat::from_xyzw(x, y, z, w)
}

fn wxyz(q: DQuat) -> [f64; 4] {
    [q.w, q.x, q.y, q.z]
}

fn rows(m: DMat3) -> [[f64; 3]; 3] {
    m.transpose().to_cols_array_2d()
}

impl ImuModel {
    /// An IMU with `params` under gravity `gravity_mps2` (up is +z in the navigation frame).
    pub fn new(params: ImuParams, gravity_mps2: f64) -> ImuModel {
        let quat_wxyz = quat_from_rpy(params.tilt_rpy_rad);
        ImuModel {
            sensor: ImuSensor::new(params),
            quat_wxyz,
            // A body at rest feels the support pushing up: specific force +g along nav z.
            accel_body_mps2: world_to_body(quat_wxyz, [0.0, 0.0, gravity_mps2]),
        }
    }

    /// The measurement at device time `device_time_ms` (at rest: no angular rate).
    pub fn sample(&mut self, device_time_ms: u32) -> ImuMeasurement {
        self.sensor.measure(
            self.quat_wxyz,
            [0.0; 3],
            self.accel_body_mps2,
            device_time_ms,
        )
    }

    /// The 0x91 frame carrying the measurement at `device_time_ms`.
    pub fn frame(&mut self, device_time_ms: u32) -> [u8; HI91_FRAME_LEN] {
        self.sensor.frame(
            self.quat_wxyz,
            [0.0; 3],
            self.accel_body_mps2,
            device_time_ms,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;

    #[test]
    fn level_imu_reads_plus_one_g_on_z_and_identity() {
        let mut p = SimConfig::shipped().imu;
        p.accel_noise_mps2 = 0.0;
        p.gyro_noise_radps = 0.0;
        p.gyro_bias_radps = [0.0; 3];
        let mut m = ImuModel::new(p, 9.81);
        let s = m.sample(5);
        assert_eq!(s.quat_wxyz, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(s.accel_mps2, [0.0, 0.0, 9.81]);
        assert_eq!(s.gyro_radps, [0.0; 3]);
        assert_eq!(s.device_time_ms, 5);
    }

    #[test]
    fn a_tilted_base_sees_gravity_rotated_and_the_quaternion_agrees() {
        let mut p = SimConfig::shipped().imu;
        p.accel_noise_mps2 = 0.0;
        p.tilt_rpy_rad = [0.1, -0.2, 0.7];
        let r = rotation_from_rpy(p.tilt_rpy_rad);
        let q = quat_from_rpy(p.tilt_rpy_rad);
        // The quaternion's rotation matrix equals the Euler one, and the Euler angles come
        // back from the quaternion.
        let rq = rotation_from_quat(q);
        for i in 0..3 {
            for j in 0..3 {
                assert!((r[i][j] - rq[i][j]).abs() < 1e-12);
            }
        }
        let back = rpy_from_quat(q);
        for i in 0..3 {
            assert!((back[i] - p.tilt_rpy_rad[i]).abs() < 1e-12, "{back:?}");
        }
        let a = ImuModel::new(p, 9.81).sample(0).accel_mps2;
        // Roll 0.1, pitch −0.2: g_body = g·(−sin p, sin r cos p, cos r cos p).
        let (sr, cr) = 0.1f64.sin_cos();
        let (sp, cp) = (-0.2f64).sin_cos();
        let expected = [-sp, sr * cp, cr * cp].map(|v| (9.81 * v) as f32);
        for i in 0..3 {
            assert!((a[i] - expected[i]).abs() < 1e-5, "{a:?} vs {expected:?}");
        }
    }

    /// glam's rotations are the hand-written formulas this module had, to 1e-12.
    #[test]
    fn the_rotations_are_the_hand_written_formulas() {
        let mut rng = Rng::new(5);
        let mut angle = |range: f64| range * (2.0 * rng.uniform() - 1.0);
        for _ in 0..2000 {
            let rpy = [angle(3.1), angle(1.5), angle(3.1)];
            let (sr, cr) = rpy[0].sin_cos();
            let (sp, cp) = rpy[1].sin_cos();
            let (sy, cy) = rpy[2].sin_cos();
            let r = [
                [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                [-sp, cp * sr, cp * cr],
            ];
            let (sr, cr) = (0.5 * rpy[0]).sin_cos();
            let (sp, cp) = (0.5 * rpy[1]).sin_cos();
            let (sy, cy) = (0.5 * rpy[2]).sin_cos();
            let q = [
                cr * cp * cy + sr * sp * sy,
                sr * cp * cy - cr * sp * sy,
                cr * sp * cy + sr * cp * sy,
                cr * cp * sy - sr * sp * cy,
            ];
            let v = [angle(10.0), angle(10.0), angle(10.0)];
            let body: [f64; 3] =
                std::array::from_fn(|i| r[0][i] * v[0] + r[1][i] * v[1] + r[2][i] * v[2]);
            let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(a, b)| (a - b).abs() < 1e-12);
            assert!(close(&quat_from_rpy(rpy), &q), "{rpy:?}");
            assert!(close(&rpy_from_quat(q), &rpy), "{rpy:?}");
            assert!(close(&world_to_body(q, v), &body), "{rpy:?}");
            for (got, want) in [rotation_from_rpy(rpy), rotation_from_quat(q)]
                .iter()
                .zip([r, r])
            {
                assert!(close(got.as_flattened(), want.as_flattened()), "{rpy:?}");
            }
        }
    }

    #[test]
    fn noise_has_the_configured_spread() {
        let mut p = SimConfig::shipped().imu;
        p.gyro_noise_radps = 0.01;
        p.gyro_bias_radps = [0.0; 3];
        let mut m = ImuModel::new(p, 9.81);
        let n = 5000;
        let var = (0..n)
            .map(|k| f64::from(m.sample(k).gyro_radps[0]).powi(2))
            .sum::<f64>()
            / f64::from(n);
        assert!((var.sqrt() - 0.01).abs() < 0.001, "{}", var.sqrt());
    }

    fn clock_params(ppm: f64, wander: f64, seed: Option<u64>) -> ImuParams {
        let mut p = SimConfig::shipped().imu;
        p.rate_error_ppm = ppm;
        p.rate_wander_ppm = wander;
        p.clock_seed = seed;
        p
    }

    #[test]
    fn the_imu_clock_runs_at_its_rate_error_from_a_seeded_phase() {
        let shipped = SimConfig::shipped().imu;
        assert_eq!(
            (shipped.rate_error_ppm, shipped.rate_wander_ppm),
            (40.0, 3.0)
        );
        for ppm in [0.0, 40.0, -100.0] {
            let mut c = ImuClock::new(&clock_params(ppm, 0.0, Some(9)), 1_000_000_000);
            let first = c.next_ns();
            assert!((1_000_000_000..1_002_000_000).contains(&first), "{first}");
            // 50 000 samples, 100 s nominal: a fast clock is early by ppm·100 s.
            for _ in 0..50_000 {
                c.advance();
            }
            let span = (c.next_ns() - first) as f64;
            let expected = 100e9 * (1.0 - ppm * 1e-6);
            assert!((span - expected).abs() < 10.0, "{ppm} ppm: {span}");
            assert_eq!(c.device_ms(), 100_000);
        }
        // The same seed, the same phase; another seed (or the start time), another.
        let a = ImuClock::new(&clock_params(40.0, 3.0, Some(5)), 0).next_ns();
        assert_eq!(
            a,
            ImuClock::new(&clock_params(40.0, 3.0, Some(5)), 0).next_ns()
        );
        assert_ne!(
            a,
            ImuClock::new(&clock_params(40.0, 3.0, Some(6)), 0).next_ns()
        );
        let unseeded = clock_params(40.0, 3.0, None);
        assert_ne!(
            ImuClock::new(&unseeded, 1_000_000_000).next_ns() - 1_000_000_000,
            ImuClock::new(&unseeded, 2_000_000_000).next_ns() - 2_000_000_000
        );
    }

    #[test]
    fn the_wander_stays_within_a_few_ppm_and_a_set_phase_is_on_the_grid() {
        let mut c = ImuClock::new(&clock_params(40.0, 3.0, Some(1)), 0);
        let mut worst: f64 = 0.0;
        let mut sum = 0.0;
        let n = 500_000; // 1000 s
        for _ in 0..n {
            c.advance();
            let w = c.rate_error_ppm() - 40.0;
            worst = worst.max(w.abs());
            sum += w * w;
        }
        let sd = (sum / f64::from(n)).sqrt();
        assert!(sd > 1.0 && sd < 6.0, "{sd}");
        assert!(worst < 20.0, "{worst}");
        let mut p = clock_params(0.0, 0.0, Some(1));
        p.phase_us = Some(1600.0);
        let c = ImuClock::new(&p, 7_000_123);
        assert_eq!(c.next_ns(), 7_600_000);
    }
}
