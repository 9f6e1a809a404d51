//! The messages as bytes, for the transports that carry bytes (dora's Arrow buffers, copper's
//! encoder): a straight copy of the `#[repr(C)]` layout, checked for length on the way in.

use shm_types::{ImuSample, JointCommand, PolicyAction};

/// A `#[repr(C)]` message made only of integers and floats, without padding, so every byte
/// pattern of its size is a value.
///
/// # Safety
/// Implement only for types whose every field is an integer, a float or an array or struct of
/// them, with no padding bytes.
pub unsafe trait Pod: Copy + Default + 'static {}

// SAFETY: all three are `#[repr(C)]` structs of u64/u32/f32 fields whose sizes shm_types checks
// at compile time against the sum of their fields (no padding).
unsafe impl Pod for ImuSample {}
// SAFETY: as above.
unsafe impl Pod for PolicyAction {}
// SAFETY: as above.
unsafe impl Pod for JointCommand {}

/// The message's bytes.
pub fn as_bytes<T: Pod>(msg: &T) -> &[u8] {
    // SAFETY: `T: Pod` has no padding, so all `size_of::<T>()` bytes are initialised.
    unsafe { std::slice::from_raw_parts((msg as *const T).cast::<u8>(), size_of::<T>()) }
}

/// A message from exactly `size_of::<T>()` bytes; `None` for another length.
pub fn from_bytes<T: Pod>(bytes: &[u8]) -> Option<T> {
    if bytes.len() != size_of::<T>() {
        return None;
    }
    let mut out = T::default();
    // SAFETY: lengths are equal, `T: Pod` accepts any byte pattern, regions do not overlap.
    unsafe {
        std::ptr::copy_nonoverlapping(
            bytes.as_ptr(),
            (&mut out as *mut T).cast::<u8>(),
            size_of::<T>(),
        );
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_message_survives_the_round_trip_and_a_wrong_length_is_refused() {
        let mut imu = ImuSample::default();
        imu.header.seq = 7;
        imu.gyro_rad_s = [0.5, -1.0, 2.0];
        let bytes = as_bytes(&imu).to_vec();
        assert_eq!(bytes.len(), 88);
        assert_eq!(from_bytes::<ImuSample>(&bytes), Some(imu));
        assert_eq!(from_bytes::<ImuSample>(&bytes[1..]), None);
        assert_eq!(size_of::<JointCommand>(), 176);
    }
}
