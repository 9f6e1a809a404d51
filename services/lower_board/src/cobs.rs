//! Consistent Overhead Byte Stuffing: removes every 0x00 from a frame so that 0x00 can delimit
//! frames on a byte stream (Cheshire & Baker, 1999). Used by the lower-board protocol.

/// Largest encoded size of `len` input bytes (without the 0x00 delimiter).
pub const fn max_encoded_len(len: usize) -> usize {
    len + len / 254 + 1
}

/// Error from [`decode`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CobsDecodeError {
    /// A 0x00 inside the encoded data (it must only delimit frames).
    #[error("0x00 inside a COBS frame")]
    ZeroByte,
    /// A code byte points past the end of the frame.
    #[error("COBS code byte points past the end of the frame")]
    Truncated,
    /// The decoded frame does not fit the output buffer.
    #[error("decoded COBS frame larger than the buffer")]
    TooLong,
    /// No bytes at all.
    #[error("empty COBS frame")]
    Empty,
}

/// Encode `src` into `dst`, returning the encoded length; `None` if `dst` is smaller than
/// [`max_encoded_len`]`(src.len())`. No delimiter is written.
pub fn encode(src: &[u8], dst: &mut [u8]) -> Option<usize> {
    if dst.len() < max_encoded_len(src.len()) {
        return None;
    }
    let mut code_at = 0;
    let mut out = 1;
    let mut code: u8 = 1;
    for &byte in src {
        if byte == 0 {
            dst[code_at] = code;
            code_at = out;
            out += 1;
            code = 1;
        } else {
            dst[out] = byte;
            out += 1;
            code += 1;
            if code == 0xFF {
                dst[code_at] = code;
                code_at = out;
                out += 1;
                code = 1;
            }
        }
    }
    dst[code_at] = code;
    Some(out)
}

/// Decode one frame (delimiter already stripped) into `dst`, returning the decoded length.
pub fn decode(src: &[u8], dst: &mut [u8]) -> Result<usize, CobsDecodeError> {
    if src.is_empty() {
        return Err(CobsDecodeError::Empty);
    }
    let mut i = 0;
    let mut out = 0;
    while i < src.len() {
        let code = src[i];
        if code == 0 {
            return Err(CobsDecodeError::ZeroByte);
        }
        i += 1;
        let run = usize::from(code) - 1;
        let block = src.get(i..i + run).ok_or(CobsDecodeError::Truncated)?;
        if block.contains(&0) {
            return Err(CobsDecodeError::ZeroByte);
        }
        let target = dst
            .get_mut(out..out + run)
            .ok_or(CobsDecodeError::TooLong)?;
        target.copy_from_slice(block);
        out += run;
        i += run;
        if code != 0xFF && i < src.len() {
            *dst.get_mut(out).ok_or(CobsDecodeError::TooLong)? = 0;
            out += 1;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn enc(src: &[u8]) -> Vec<u8> {
        let mut dst = vec![0; max_encoded_len(src.len())];
        let n = encode(src, &mut dst).unwrap();
        dst.truncate(n);
        dst
    }

    #[test]
    fn known_vectors_from_the_paper_and_wikipedia() {
        assert_eq!(enc(&[]), [0x01]);
        assert_eq!(enc(&[0x00]), [0x01, 0x01]);
        assert_eq!(enc(&[0x00, 0x00]), [0x01, 0x01, 0x01]);
        assert_eq!(
            enc(&[0x11, 0x22, 0x00, 0x33]),
            [0x03, 0x11, 0x22, 0x02, 0x33]
        );
        assert_eq!(
            enc(&[0x11, 0x00, 0x00, 0x00]),
            [0x02, 0x11, 0x01, 0x01, 0x01]
        );
        let run: Vec<u8> = (1..=254).collect();
        let mut expected = vec![0xFF];
        expected.extend(&run);
        expected.push(0x01);
        assert_eq!(enc(&run), expected);
        let run255: Vec<u8> = (1..=255).collect();
        let mut expected = vec![0xFF];
        expected.extend(1..=254u8);
        expected.extend([0x02, 0xFF]);
        assert_eq!(enc(&run255), expected);
    }

    #[test]
    fn malformed_input_is_rejected() {
        let mut dst = [0u8; 16];
        assert_eq!(decode(&[], &mut dst), Err(CobsDecodeError::Empty));
        assert_eq!(
            decode(&[0x05, 1, 2], &mut dst),
            Err(CobsDecodeError::Truncated)
        );
        assert_eq!(
            decode(&[0x03, 1, 0], &mut dst),
            Err(CobsDecodeError::ZeroByte)
        );
        assert_eq!(decode(&[0x00], &mut dst), Err(CobsDecodeError::ZeroByte));
        let mut small = [0u8; 2];
        assert_eq!(
            decode(&[0x04, 1, 2, 3], &mut small),
            Err(CobsDecodeError::TooLong)
        );
        assert!(encode(&[1, 2, 3], &mut small).is_none());
    }

    proptest! {
        #[test]
        fn round_trip_and_no_zero_in_output(src in proptest::collection::vec(any::<u8>(), 0..700)) {
            let encoded = enc(&src);
            prop_assert!(!encoded.contains(&0));
            prop_assert!(encoded.len() <= max_encoded_len(src.len()));
            let mut out = vec![0; src.len()];
            let n = decode(&encoded, &mut out).unwrap();
            prop_assert_eq!(&out[..n], &src[..]);
        }

        #[test]
        fn decode_never_panics(src in proptest::collection::vec(any::<u8>(), 0..600), cap in 0usize..600) {
            let mut out = vec![0; cap];
            let _ = decode(&src, &mut out);
        }
    }
}
