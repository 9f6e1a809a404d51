//! The two CRCs the device protocols use, bit-exact with their references; both are the `crc`
//! crate's catalogue algorithms.
//!
//! - [`crc16_xmodem`]: CRC-16/XMODEM (poly 0x1021, init 0x0000, no reflection, no final xor),
//!   the checksum of HiPNUC frames (`hipnuc_crc16` in HiPNUC's `hipnuc_dec.c`). Check value
//!   over `"123456789"`: `0x31C3`.
//! - [`crc32c`] (from the `lower_board` crate, shared with the firmware): CRC-32C/Castagnoli
//!   (poly 0x1EDC6F41, reflected 0x82F63B78, init 0xFFFFFFFF, reflected in and out, final xor
//!   0xFFFFFFFF), the checksum of our lower-board protocol.
//!   Check value over `"123456789"`: `0xE3069283`.

/// The `crc` crate's catalogue entry `CRC_16_XMODEM`, with its 512-byte table.
static CRC16_XMODEM: crc::Crc<u16> = crc::Crc::<u16>::new(&crc::CRC_16_XMODEM);

/// Continue a CRC-16/XMODEM over `data`, starting from `crc` (0 for a fresh checksum).
pub fn crc16_xmodem(crc: u16, data: &[u8]) -> u16 {
    // No reflection and no final xor, so a finished value is the register to continue from.
    let mut digest = CRC16_XMODEM.digest_with_initial(crc);
    digest.update(data);
    digest.finalize()
}

pub use lower_board::crc::crc32c;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_values_match_the_catalogue() {
        assert_eq!(crc16_xmodem(0, b"123456789"), 0x31C3);
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn the_catalogue_entry_is_hipnuc_s_crc() {
        let a = &crc::CRC_16_XMODEM;
        assert_eq!(
            (a.width, a.poly, a.init, a.refin, a.refout, a.xorout),
            (16, 0x1021, 0x0000, false, false, 0x0000)
        );
    }

    /// Bitwise CRC-16/XMODEM as `hipnuc_crc16` in HiPNUC's `hipnuc_dec.c` computes it (the
    /// hand-written code this replaced), against the crate's table version, continued from
    /// non-zero starts too.
    #[test]
    fn crc16_matches_hipnuc_s_bitwise_reference() {
        fn bitwise(mut crc: u16, data: &[u8]) -> u16 {
            for &byte in data {
                crc ^= u16::from(byte) << 8;
                for _ in 0..8 {
                    crc = if crc & 0x8000 != 0 {
                        (crc << 1) ^ 0x1021
                    } else {
                        crc << 1
                    };
                }
            }
            crc
        }
        let data: Vec<u8> = (0..=255u8).chain((0..=255u8).rev()).collect();
        for start in [0, 1, 0x1234, 0xFFFF] {
            for len in [0, 1, 7, 64, 255, 512] {
                assert_eq!(
                    crc16_xmodem(start, &data[..len]),
                    bitwise(start, &data[..len])
                );
            }
        }
    }

    #[test]
    fn crc16_can_be_continued_over_pieces() {
        let whole = crc16_xmodem(0, b"hello world");
        let parts = crc16_xmodem(crc16_xmodem(0, b"hello "), b"world");
        assert_eq!(whole, parts);
    }
}
