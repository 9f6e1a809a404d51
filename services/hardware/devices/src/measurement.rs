//! What the devices measure, in SI units: the types a codec decodes into and a driver trait
//! returns, in a module of their own so codecs and drivers both depend on it and not on each
//! other.

/// One IMU measurement in SI units, everything the device reports: what a driver's
/// [`crate::imu::Imu::read_sample`] returns (in an `ImuReading`), what the HiPNUC codec decodes a 0x91 packet into and what
/// the simulators encode one from. What travels on the bus is `shm_types::ImuSample`, made of
/// it by sensing with a header and the driver's link counters.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ImuMeasurement {
    /// Specific force, m/s².
    pub accel_mps2: [f32; 3],
    /// Angular rate, rad/s.
    pub gyro_radps: [f32; 3],
    /// Magnetic field, µT.
    pub mag_ut: [f32; 3],
    /// Roll, pitch, yaw in radians (the device's Euler convention).
    pub euler_rad: [f32; 3],
    /// Orientation quaternion w, x, y, z (body to navigation frame).
    pub quat_wxyz: [f32; 4],
    /// Sensor temperature, °C.
    pub temperature_c: f32,
    /// Barometric pressure, Pa.
    pub pressure_pa: f32,
    /// The device's own clock, ms (wraps after 49.7 days).
    pub device_time_ms: u32,
    /// Device status bits, passed through.
    pub status: u16,
}
