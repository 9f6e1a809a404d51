//! Consistent Overhead Byte Stuffing: removes every 0x00 from a frame so that 0x00 can delimit
//! frames on a byte stream (Cheshire & Baker, 1999). Used by the lower-board protocol. A thin
//! wrapper over the `cobs` crate (no_std) that keeps our wire format and error kinds.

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
///
/// The `cobs` crate's encoder state machine, driven here rather than through `cobs::encode`:
/// that one writes nothing for an empty frame and drops the last code byte after a final
/// 254-byte run, and our wire format (and the paper's encoder) keeps both.
pub fn encode(src: &[u8], dst: &mut [u8]) -> Option<usize> {
    use cobs::PushResult;
    if dst.len() < max_encoded_len(src.len()) {
        return None;
    }
    let mut state = cobs::EncoderState::default();
    // The state machine expects one placeholder (the first code byte) already written.
    let mut out = 1;
    for &byte in src {
        match state.push(byte) {
            PushResult::AddSingle(b) => {
                dst[out] = b;
                out += 1;
            }
            PushResult::ModifyFromStartAndSkip((at, code)) => {
                dst[at] = code;
                out += 1;
            }
            PushResult::ModifyFromStartAndPushAndSkip((at, code, b)) => {
                dst[at] = code;
                dst[out] = b;
                out += 2;
            }
        }
    }
    let (at, code) = state.finalize();
    dst[at] = code;
    Some(out)
}

/// Decode one frame (delimiter already stripped) into `dst`, returning the decoded length.
///
/// The `cobs` crate's decoder; the 0x00 check first keeps our stricter rule (the crate ends a
/// frame at a 0x00 on a code boundary and would return the part before it) and tells a zero
/// from a truncation, which the crate reports alike.
pub fn decode(src: &[u8], dst: &mut [u8]) -> Result<usize, CobsDecodeError> {
    if src.is_empty() {
        return Err(CobsDecodeError::Empty);
    }
    if src.contains(&0) {
        return Err(CobsDecodeError::ZeroByte);
    }
    cobs::decode(src, dst).map_err(|e| match e {
        cobs::DecodeError::TargetBufTooSmall => CobsDecodeError::TooLong,
        cobs::DecodeError::EmptyFrame => CobsDecodeError::Empty,
        // Without a 0x00 inside, an invalid frame is one whose last code byte points past
        // its end.
        cobs::DecodeError::InvalidFrame { .. } => CobsDecodeError::Truncated,
    })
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

    /// The hand-written encoder and decoder this module had before the `cobs` crate, kept as
    /// the reference the wire format must stay equal to.
    mod reference {
        pub fn encode(src: &[u8], dst: &mut [u8]) -> usize {
            let (mut code_at, mut out, mut code) = (0, 1, 1u8);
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
            out
        }

        pub fn decode(src: &[u8], dst: &mut [u8]) -> Option<usize> {
            if src.is_empty() {
                return None;
            }
            let (mut i, mut out) = (0, 0);
            while i < src.len() {
                let code = src[i];
                if code == 0 {
                    return None;
                }
                i += 1;
                let run = usize::from(code) - 1;
                let block = src.get(i..i + run)?;
                if block.contains(&0) {
                    return None;
                }
                dst.get_mut(out..out + run)?.copy_from_slice(block);
                out += run;
                i += run;
                if code != 0xFF && i < src.len() {
                    *dst.get_mut(out)? = 0;
                    out += 1;
                }
            }
            Some(out)
        }
    }

    /// Frames with long zero-free runs as well as many zeros.
    fn frames(max: usize) -> impl Strategy<Value = Vec<u8>> {
        prop_oneof![
            proptest::collection::vec(any::<u8>(), 0..max),
            proptest::collection::vec(prop_oneof![Just(0u8), 1..=255u8], 0..max),
            (1usize..4, 0usize..3).prop_map(|(runs, tail)| {
                let mut v = Vec::new();
                for _ in 0..runs {
                    v.extend(1..=254u8);
                }
                v.extend(core::iter::repeat_n(7u8, tail));
                v
            }),
        ]
    }

    proptest! {
        #[test]
        fn encoding_is_bit_exact_with_the_reference(src in frames(700)) {
            let mut want = vec![0; max_encoded_len(src.len())];
            let n = reference::encode(&src, &mut want);
            want.truncate(n);
            prop_assert_eq!(enc(&src), want);
        }

        #[test]
        fn decoding_accepts_and_refuses_as_the_reference(
            src in prop_oneof![
                frames(600).prop_map(|f| enc(&f)),
                // Two frames with the delimiter left between them.
                (frames(300), frames(300)).prop_map(|(a, b)| [enc(&a), vec![0], enc(&b)].concat()),
                proptest::collection::vec(any::<u8>(), 0..600),
                proptest::collection::vec(1..=255u8, 0..600),
            ],
            cap in 0usize..600,
        ) {
            let (mut got, mut want) = (vec![0; cap], vec![0; cap]);
            match (decode(&src, &mut got), reference::decode(&src, &mut want)) {
                (Ok(n), Some(m)) => prop_assert_eq!(&got[..n], &want[..m]),
                (Err(_), None) => {}
                (g, w) => prop_assert!(false, "crate {g:?}, reference {w:?}"),
            }
        }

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
