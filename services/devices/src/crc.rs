//! The two CRCs the device protocols use, bit-exact with their references.
//!
//! - [`crc16_xmodem`]: CRC-16/XMODEM (poly 0x1021, init 0x0000, no reflection, no final xor),
//!   the checksum of HiPNUC frames (`hipnuc_crc16` in HiPNUC's `hipnuc_dec.c`). Check value
//!   over `"123456789"`: `0x31C3`.
//! - [`crc32c`]: CRC-32C/Castagnoli (poly 0x1EDC6F41, reflected 0x82F63B78, init 0xFFFFFFFF,
//!   reflected in and out, final xor 0xFFFFFFFF), the checksum of our lower-board protocol.
//!   Check value over `"123456789"`: `0xE3069283`.

/// Continue a CRC-16/XMODEM over `data`, starting from `crc` (0 for a fresh checksum).
pub fn crc16_xmodem(mut crc: u16, data: &[u8]) -> u16 {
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

const CRC32C_TABLE: [u32; 256] = crc32c_table();

const fn crc32c_table() -> [u32; 256] {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = i as u32;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0x82F6_3B78
            } else {
                crc >> 1
            };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
}

/// CRC-32C of `data` (complete: init and final xor applied).
pub fn crc32c(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &byte in data {
        crc = CRC32C_TABLE[((crc ^ u32::from(byte)) & 0xFF) as usize] ^ (crc >> 8);
    }
    crc ^ 0xFFFF_FFFF
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_values_match_the_catalogue() {
        assert_eq!(crc16_xmodem(0, b"123456789"), 0x31C3);
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(b""), 0);
    }

    #[test]
    fn crc16_can_be_continued_over_pieces() {
        let whole = crc16_xmodem(0, b"hello world");
        let parts = crc16_xmodem(crc16_xmodem(0, b"hello "), b"world");
        assert_eq!(whole, parts);
    }

    /// Bitwise CRC-32C, the definition, against the table version.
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
