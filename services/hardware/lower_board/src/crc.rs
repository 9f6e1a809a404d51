//! CRC-32C/Castagnoli (poly 0x1EDC6F41, reflected 0x82F63B78, init 0xFFFFFFFF, reflected in
//! and out, final xor 0xFFFFFFFF), the checksum of the lower-board protocol. Check value over
//! `"123456789"`: `0xE3069283`. The `crc` crate's implementation (no_std, shared with the
//! firmware): a 1 KiB table in flash; no allocation.

/// The `crc` crate's catalogue entry for CRC-32C is `CRC_32_ISCSI`; its 256-entry table
/// (`Table<1>`) is built at compile time, so this static is the 1 KiB in flash.
static CRC32C: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);

/// CRC-32C of `data` (complete: init and final xor applied).
pub fn crc32c(data: &[u8]) -> u32 {
    CRC32C.checksum(data)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_catalogue_entry_is_the_protocol_s_crc() {
        let a = &crc::CRC_32_ISCSI;
        assert_eq!(
            (a.width, a.poly, a.init, a.refin, a.refout, a.xorout),
            (32, 0x1EDC_6F41, 0xFFFF_FFFF, true, true, 0xFFFF_FFFF)
        );
    }

    #[test]
    fn check_values_match_the_catalogue() {
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(b""), 0);
    }

    /// Bitwise CRC-32C, the definition (the hand-written code this replaced), against the
    /// crate's table version.
    #[test]
    fn crc32c_table_matches_bitwise_definition() {
        fn bitwise(data: &[u8]) -> u32 {
            let mut crc = 0xFFFF_FFFFu32;
            for &b in data {
                crc ^= u32::from(b);
                for _ in 0..8 {
                    crc = if crc & 1 != 0 {
                        (crc >> 1) ^ 0x82F6_3B78
                    } else {
                        crc >> 1
                    };
                }
            }
            !crc
        }
        let data: Vec<u8> = (0..=255u8).chain((0..=255u8).rev()).collect();
        for len in [0, 1, 7, 64, 255, 512] {
            assert_eq!(crc32c(&data[..len]), bitwise(&data[..len]));
        }
    }
}
