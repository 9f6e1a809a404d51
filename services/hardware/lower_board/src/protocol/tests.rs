use super::*;
use proptest::prelude::*;

fn command(k: f32) -> JointCommandFrame {
    let mut c = JointCommandFrame::default();
    for (i, j) in c.joints.iter_mut().enumerate() {
        let f = i as f32;
        *j = JointCommand {
            q_des_rad: 0.1 * f + k,
            dq_des_rad_s: -0.5 * f,
            kp_nm_per_rad: 30.0,
            kd_nm_s_per_rad: 1.5,
            tau_ff_nm: f - 2.0,
            mode: JointMode::Enabled,
        };
    }
    c
}

fn feedback(t: u64) -> JointFeedbackFrame {
    let mut f = JointFeedbackFrame {
        board_time_us: t,
        command_seq: 7,
        status: board_status::CAN_ERROR,
        joints: [JointFeedback::default(); JOINT_COUNT],
    };
    for (i, j) in f.joints.iter_mut().enumerate() {
        *j = JointFeedback {
            q_rad: i as f32 * 0.25,
            dq_rad_s: -(i as f32),
            tau_nm: 3.5,
            temperature_c: 40 + i as i8,
            motor_error: i as u8,
            flags: if i == 4 { 0 } else { joint_flags::ANSWERED },
            mode: JointMode::Damping,
        };
    }
    f
}

fn frame_bytes(seq: u16, msg: &Message) -> Vec<u8> {
    let mut out = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(seq, msg, &mut out).unwrap();
    out[..n].to_vec()
}

fn decode_all(d: &mut Decoder, bytes: &[u8]) -> Vec<Frame> {
    let mut v = Vec::new();
    d.decode(bytes, |f| v.push(f));
    v
}

fn hex(bytes: &[u8]) -> String {
    bytes
        .iter()
        .map(|b| format!("{b:02X}"))
        .collect::<Vec<_>>()
        .join(" ")
}

#[test]
fn sizes_are_the_documented_ones() {
    assert_eq!(JOINT_COMMAND_LEN, 144);
    assert_eq!(JOINT_FEEDBACK_LEN, 108);
    assert_eq!(MAX_BODY_LEN, 152);
    assert_eq!(MAX_FRAME_LEN, 154);
    for (msg, body) in [
        (Message::JointCommand(command(0.0)), 152),
        (Message::InfoRequest, 8),
        (Message::JointFeedback(feedback(1)), 116),
        (Message::BoardInfo(BoardInfo::default()), 24),
    ] {
        let mut b = [0u8; MAX_BODY_LEN];
        assert_eq!(
            encode_body(PROTOCOL_VERSION, 0, &msg, &mut b).unwrap(),
            body
        );
    }
}

/// The examples of PROTOCOL.md section 10, by the name the document's check markers give
/// them (a line `<!-- check: NAME -->` before a fenced block of hex bytes).
fn document_examples() -> Vec<(&'static str, String)> {
    let mut out = Vec::new();
    let mut body = [0u8; MAX_BODY_LEN];
    // Example 1: InfoRequest, seq 0x1234.
    out.push((
        "info_request_frame",
        hex(&frame_bytes(0x1234, &Message::InfoRequest)),
    ));
    // Example 2: BoardInfo.
    let info = BoardInfo {
        protocol_version: PROTOCOL_VERSION,
        joint_count: 6,
        firmware_version: [0, 4, 0],
        command_timeout_ms: 20,
        rx_crc_errors: 2,
        rx_framing_errors: 0,
    };
    let n = encode_body(PROTOCOL_VERSION, 5, &Message::BoardInfo(info), &mut body).unwrap();
    out.push(("board_info_body", hex(&body[..n])));
    out.push((
        "board_info_frame",
        hex(&frame_bytes(5, &Message::BoardInfo(info))),
    ));
    // Example 3: a joint command, every joint disabled except joint 0.
    let mut c = JointCommandFrame::all(JointMode::Disabled);
    c.joints[0] = JointCommand {
        q_des_rad: 1.0,
        dq_des_rad_s: 0.0,
        kp_nm_per_rad: 30.0,
        kd_nm_s_per_rad: 1.5,
        tau_ff_nm: -2.0,
        mode: JointMode::Enabled,
    };
    let n = encode_body(PROTOCOL_VERSION, 1, &Message::JointCommand(c), &mut body).unwrap();
    out.push(("joint_command_body_head", hex(&body[..28])));
    out.push(("joint_command_crc", hex(&body[n - 4..n])));
    out.push((
        "joint_command_frame",
        hex(&frame_bytes(1, &Message::JointCommand(c))),
    ));
    // Example 4: feedback, joint 0 answered and enabled, joint 1 silent, the others default.
    let mut f = JointFeedbackFrame {
        board_time_us: 1_000_000,
        command_seq: 1,
        status: board_status::MOTOR_FAULT,
        ..Default::default()
    };
    f.joints[0] = JointFeedback {
        q_rad: 0.5,
        dq_rad_s: -1.0,
        tau_nm: 2.0,
        temperature_c: 35,
        motor_error: 0,
        flags: joint_flags::ANSWERED,
        mode: JointMode::Enabled,
    };
    f.joints[1].flags = joint_flags::SILENT;
    let n = encode_body(PROTOCOL_VERSION, 9, &Message::JointFeedback(f), &mut body).unwrap();
    out.push(("joint_feedback_body_head", hex(&body[..48])));
    out.push(("joint_feedback_crc", hex(&body[n - 4..n])));
    // Example 5: zero joints 2 and 5.
    let z = Message::ZeroRequest(ZeroRequest { joints: 0b10_0100 });
    let n = encode_body(PROTOCOL_VERSION, 3, &z, &mut body).unwrap();
    out.push(("zero_request_body", hex(&body[..n])));
    out.push(("zero_request_frame", hex(&frame_bytes(3, &z))));
    out
}

/// Every example the document prints, byte for byte, and every example printed: the bytes
/// in PROTOCOL.md are read from the file, so a stale document fails here.
#[test]
fn the_document_examples_are_what_the_codec_sends() {
    const DOC: &str = include_str!("../../PROTOCOL.md");
    let mut printed = Vec::new();
    let mut rest = DOC;
    while let Some(at) = rest.find("\n<!-- check: ") {
        rest = &rest[at + "\n<!-- check: ".len()..];
        let name = &rest[..rest.find(" -->").expect("unterminated check marker")];
        let open = rest.find("```").expect("no block after a check marker");
        let block = &rest[open + 3..];
        let block = &block[block.find('\n').unwrap() + 1..];
        let close = block.find("```").expect("unterminated block");
        let bytes = block[..close]
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ");
        printed.push((name.to_string(), bytes));
        rest = &block[close + 3..];
    }
    let expected = document_examples();
    for (name, bytes) in &expected {
        let doc = printed.iter().find(|(n, _)| n == name);
        let Some((_, doc)) = doc else {
            panic!("PROTOCOL.md has no example `{name}`; it should print:\n{bytes}")
        };
        assert_eq!(doc, bytes, "PROTOCOL.md example `{name}`");
    }
    for (name, _) in &printed {
        assert!(
            expected.iter().any(|(n, _)| n == name),
            "PROTOCOL.md checks `{name}`, which no test computes"
        );
    }
}

#[test]
fn print_examples_for_the_document() {
    // Not an assertion: `cargo test -p lower_board print_examples -- --nocapture` prints the
    // frames of PROTOCOL.md section 10 (the test above checks them).
    for (name, bytes) in document_examples() {
        println!("{name}: {bytes}");
    }
}

#[test]
fn every_message_round_trips() {
    let msgs = [
        Message::JointCommand(command(0.3)),
        Message::InfoRequest,
        Message::JointFeedback(feedback(u64::MAX - 3)),
        Message::BoardInfo(BoardInfo {
            protocol_version: 1,
            joint_count: 6,
            firmware_version: [1, 2, 3],
            command_timeout_ms: 20,
            rx_crc_errors: 0xDEAD_BEEF,
            rx_framing_errors: 9,
        }),
    ];
    let mut d = Decoder::new();
    for (i, m) in msgs.iter().enumerate() {
        let got = decode_all(&mut d, &frame_bytes(i as u16, m));
        assert_eq!(
            got,
            vec![Frame {
                seq: i as u16,
                message: *m
            }]
        );
    }
    assert_eq!(d.stats().frames, 4);
    assert_eq!(d.stats().lost, 0);
}

#[test]
fn non_finite_or_negative_gains_never_become_a_frame() {
    let mut enc = Encoder::new();
    let mut out = [0u8; MAX_FRAME_LEN];
    for (field, bad) in [
        (Field::QDes, f32::NAN),
        (Field::DqDes, f32::INFINITY),
        (Field::Kp, f32::NEG_INFINITY),
        (Field::Kd, f32::NAN),
        (Field::TauFf, f32::NAN),
    ] {
        let mut c = command(0.0);
        let j = &mut c.joints[3];
        match field {
            Field::QDes => j.q_des_rad = bad,
            Field::DqDes => j.dq_des_rad_s = bad,
            Field::Kp => j.kp_nm_per_rad = bad,
            Field::Kd => j.kd_nm_s_per_rad = bad,
            Field::TauFf => j.tau_ff_nm = bad,
            _ => unreachable!(),
        }
        assert_eq!(
            enc.encode(&Message::JointCommand(c), &mut out),
            Err(EncodeError::NonFinite { joint: 3, field })
        );
    }
    let mut c = command(0.0);
    c.joints[5].kd_nm_s_per_rad = -0.1;
    assert_eq!(
        enc.encode(&Message::JointCommand(c), &mut out),
        Err(EncodeError::NegativeGain {
            joint: 5,
            field: Field::Kd
        })
    );
    let mut f = feedback(0);
    f.joints[1].tau_nm = f32::NAN;
    assert!(enc.encode(&Message::JointFeedback(f), &mut out).is_err());
    // Refusals did not use up sequence numbers.
    assert_eq!(enc.next_seq(), 0);
    assert_eq!(enc.encode(&Message::InfoRequest, &mut out).unwrap().0, 0);
    assert_eq!(enc.next_seq(), 1);
}

/// A board built from the document must refuse a NaN even if some other host sent one with a
/// valid CRC: the decoder checks what the encoder checks.
#[test]
fn a_crc_valid_nan_command_is_rejected_by_the_decoder() {
    let mut body = [0u8; MAX_BODY_LEN];
    let n = encode_body(
        PROTOCOL_VERSION,
        3,
        &Message::JointCommand(command(0.0)),
        &mut body,
    )
    .unwrap();
    // Overwrite joint 2's kp with NaN, then fix the CRC.
    let at = HEADER_LEN + 2 * JOINT_COMMAND_RECORD_LEN + 8;
    body[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let crc = crc32c(&body[..n - 4]);
    body[n - 4..n].copy_from_slice(&crc.to_le_bytes());
    let mut out = [0u8; MAX_FRAME_LEN];
    let len = stuff(&body[..n], &mut out);
    let mut d = Decoder::new();
    assert!(decode_all(&mut d, &out[..len]).is_empty());
    assert_eq!(d.stats().invalid_values, 1);
    // Same for an unknown mode byte.
    let n = encode_body(
        PROTOCOL_VERSION,
        4,
        &Message::JointCommand(command(0.0)),
        &mut body,
    )
    .unwrap();
    body[HEADER_LEN + 20] = 7;
    let crc = crc32c(&body[..n - 4]);
    body[n - 4..n].copy_from_slice(&crc.to_le_bytes());
    let len = stuff(&body[..n], &mut out);
    assert!(decode_all(&mut d, &out[..len]).is_empty());
    assert_eq!(d.stats().invalid_values, 2);
}

#[test]
fn other_versions_are_refused_except_board_info() {
    let mut body = [0u8; MAX_BODY_LEN];
    let mut out = [0u8; MAX_FRAME_LEN];
    let mut d = Decoder::new();
    // Version 1 (before zero requests and the fault bits) is refused like any other.
    let n = encode_body(1, 0, &Message::JointFeedback(feedback(5)), &mut body).unwrap();
    let len = stuff(&body[..n], &mut out);
    assert!(decode_all(&mut d, &out[..len]).is_empty());
    let n = encode_body(
        PROTOCOL_VERSION + 1,
        0,
        &Message::JointFeedback(feedback(5)),
        &mut body,
    )
    .unwrap();
    let len = stuff(&body[..n], &mut out);
    assert!(decode_all(&mut d, &out[..len]).is_empty());
    assert_eq!(d.stats().version_errors, 2);
    let info = BoardInfo {
        protocol_version: PROTOCOL_VERSION + 1,
        joint_count: 6,
        ..BoardInfo::default()
    };
    let n = encode_body(
        PROTOCOL_VERSION + 1,
        1,
        &Message::BoardInfo(info),
        &mut body,
    )
    .unwrap();
    let len = stuff(&body[..n], &mut out);
    let got = decode_all(&mut d, &out[..len]);
    assert_eq!(
        got,
        vec![Frame {
            seq: 1,
            message: Message::BoardInfo(info)
        }]
    );
}

#[test]
fn an_info_request_of_any_version_is_answered() {
    let mut body = [0u8; MAX_BODY_LEN];
    let mut out = [0u8; MAX_FRAME_LEN];
    let mut d = Decoder::new();
    for version in [0u8, 1, PROTOCOL_VERSION, 200] {
        let n = encode_body(version, 4, &Message::InfoRequest, &mut body).unwrap();
        let len = stuff(&body[..n], &mut out);
        let got = decode_all(&mut d, &out[..len]);
        assert_eq!(
            got,
            vec![Frame {
                seq: 4,
                message: Message::InfoRequest
            }],
            "version {version}"
        );
    }
    assert_eq!(d.stats().version_errors, 0);
}

#[test]
fn framing_faults_are_counted_and_the_next_frame_survives() {
    let mut d = Decoder::new();
    // Idle delimiters: nothing, no error.
    assert!(decode_all(&mut d, &[0, 0, 0]).is_empty());
    assert_eq!(d.stats(), DecoderStats::default());
    // Too short.
    assert!(decode_all(&mut d, &[0x02, 0x01, 0x00]).is_empty());
    assert_eq!(d.stats().framing_errors, 1);
    // Far too long (no delimiter for 400 bytes).
    assert!(decode_all(&mut d, &[0x55; 400]).is_empty());
    assert!(decode_all(&mut d, &[0x00]).is_empty());
    assert_eq!(d.stats().framing_errors, 2);
    // Unknown type with a valid CRC.
    let mut body = [0u8; MAX_BODY_LEN];
    let n = encode_body(PROTOCOL_VERSION, 0, &Message::InfoRequest, &mut body).unwrap();
    body[1] = 0x7E;
    let crc = crc32c(&body[..n - 4]);
    body[n - 4..n].copy_from_slice(&crc.to_le_bytes());
    let mut out = [0u8; MAX_FRAME_LEN];
    let len = stuff(&body[..n], &mut out);
    assert!(decode_all(&mut d, &out[..len]).is_empty());
    assert_eq!(d.stats().unknown_messages, 1);
    // Known type, wrong length.
    let n = encode_body(PROTOCOL_VERSION, 0, &Message::InfoRequest, &mut body).unwrap();
    body[1] = MessageType::JointFeedback as u8;
    let crc = crc32c(&body[..n - 4]);
    body[n - 4..n].copy_from_slice(&crc.to_le_bytes());
    let len = stuff(&body[..n], &mut out);
    assert!(decode_all(&mut d, &out[..len]).is_empty());
    assert_eq!(d.stats().framing_errors, 3);
    // A clean frame afterwards decodes.
    let got = decode_all(&mut d, &frame_bytes(9, &Message::InfoRequest));
    assert_eq!(got.len(), 1);
}

#[test]
fn sequence_gaps_count_lost_frames_and_restarts_do_not() {
    let mut d = Decoder::new();
    let mut stream = Vec::new();
    for seq in [10u16, 11, 14, 15, 0xFFFF, 0, 1] {
        stream.extend(frame_bytes(seq, &Message::InfoRequest));
    }
    // 11 -> 14 loses 2; 15 -> 0xFFFF is a "gap" of 65519 (a restart), not counted; 0xFFFF -> 0
    // wraps cleanly.
    assert_eq!(decode_all(&mut d, &stream).len(), 7);
    assert_eq!(d.stats().lost, 2);
}

fn arb_mode() -> impl Strategy<Value = JointMode> {
    prop_oneof![
        Just(JointMode::Disabled),
        Just(JointMode::Damping),
        Just(JointMode::Enabled)
    ]
}

fn arb_command() -> impl Strategy<Value = JointCommandFrame> {
    proptest::array::uniform6((
        -1e4f32..1e4,
        -1e4f32..1e4,
        0f32..1e4,
        0f32..1e3,
        -1e3f32..1e3,
        arb_mode(),
    ))
    .prop_map(|js| JointCommandFrame {
        joints: js.map(|(q, dq, kp, kd, t, mode)| JointCommand {
            q_des_rad: q,
            dq_des_rad_s: dq,
            kp_nm_per_rad: kp,
            kd_nm_s_per_rad: kd,
            tau_ff_nm: t,
            mode,
        }),
    })
}

fn arb_feedback() -> impl Strategy<Value = JointFeedbackFrame> {
    (
        any::<u64>(),
        any::<u16>(),
        any::<u16>(),
        proptest::array::uniform6((
            -1e4f32..1e4,
            -1e4f32..1e4,
            -1e3f32..1e3,
            any::<i8>(),
            any::<u8>(),
            any::<u8>(),
            arb_mode(),
        )),
    )
        .prop_map(|(t, seq, st, js)| JointFeedbackFrame {
            board_time_us: t,
            command_seq: seq,
            status: st,
            joints: js.map(|(q, dq, tau, temp, err, flags, mode)| JointFeedback {
                q_rad: q,
                dq_rad_s: dq,
                tau_nm: tau,
                temperature_c: temp,
                motor_error: err,
                flags,
                mode,
            }),
        })
}

proptest! {
    #[test]
    fn commands_and_feedback_round_trip_through_any_chunking(
        cmds in proptest::collection::vec(arb_command(), 1..6),
        fbs in proptest::collection::vec(arb_feedback(), 1..6),
        chunk in 1usize..300,
    ) {
        let mut enc = Encoder::new();
        let mut stream = vec![0u8];
        let mut expected = Vec::new();
        let mut out = [0u8; MAX_FRAME_LEN];
        for m in cmds.iter().map(|c| Message::JointCommand(*c)).chain(fbs.iter().map(|f| Message::JointFeedback(*f))) {
            let (seq, n) = enc.encode(&m, &mut out).unwrap();
            stream.extend_from_slice(&out[..n]);
            expected.push(Frame { seq, message: m });
        }
        let mut d = Decoder::new();
        let mut got = Vec::new();
        for c in stream.chunks(chunk) {
            got.extend(decode_all(&mut d, c));
        }
        prop_assert_eq!(got, expected);
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..4000)) {
        let mut d = Decoder::new();
        d.decode(&bytes, |_| {});
    }

    /// Noise that looks like frames: many short runs between delimiters.
    #[test]
    fn delimiter_heavy_noise_never_panics(
        bytes in proptest::collection::vec(prop_oneof![Just(0u8), Just(1u8), Just(0x81u8), any::<u8>()], 0..4000),
    ) {
        let mut d = Decoder::new();
        d.decode(&bytes, |_| {});
    }

    /// Any corruption of one frame (a flipped bit, a dropped byte, an inserted byte) drops that
    /// frame only: nothing else comes out in its place, and its neighbours survive.
    #[test]
    fn a_damaged_frame_never_turns_into_another_frame(
        at in 0usize..150,
        bit in 0u8..8,
        how in 0u8..3,
        inserted in 1u8..=255,
    ) {
        let msgs = [Message::JointCommand(command(0.0)), Message::JointCommand(command(1.0)), Message::JointCommand(command(2.0))];
        let frames: Vec<Vec<u8>> = msgs.iter().enumerate().map(|(i, m)| frame_bytes(i as u16, m)).collect();
        let mut damaged = frames[1].clone();
        let at = at % (damaged.len() - 1); // keep the delimiter
        match how {
            0 => damaged[at] ^= 1 << bit,
            1 => { damaged.remove(at); }
            _ => damaged.insert(at, inserted),
        }
        let changed = damaged != frames[1];
        let stream: Vec<u8> = frames[0].iter().chain(&damaged).chain(&frames[2]).copied().collect();
        let mut d = Decoder::new();
        let got = decode_all(&mut d, &stream);
        let seqs: Vec<u16> = got.iter().map(|f| f.seq).collect();
        if changed {
            // A flipped bit may turn a byte into 0x00 and split the frame: still no frame.
            prop_assert_eq!(seqs, vec![0, 2]);
            prop_assert_eq!(got[0].message, msgs[0]);
            prop_assert_eq!(got[1].message, msgs[2]);
        } else {
            prop_assert_eq!(seqs, vec![0, 1, 2]);
        }
    }
}
