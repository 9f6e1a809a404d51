use super::*;
use proptest::prelude::*;

const L: MotorLimits = MotorLimits::EC_A8112;

fn mit(q: f32, dq: f32, kp: f32, kd: f32, t: f32) -> MotorCommand {
    MotorCommand::Mit(MitCommand {
        q_des_rad: q,
        dq_des_rad_s: dq,
        kp_nm_per_rad: kp,
        kd_nm_s_per_rad: kd,
        tau_ff_nm: t,
    })
}

fn round_trip(c: &MotorCommand) -> MitCommand {
    match decode_command(&encode_command(c, &L).unwrap(), &L).unwrap() {
        MotorCommand::Mit(m) => m,
        other => panic!("decoded to {other:?}"),
    }
}

/// Bytes worked out by hand from the MIT Cheetah packing.
#[test]
fn known_frames() {
    // Mid-range: 0.5 * 65535 = 32767.5 rounds to 0x8000; 0.5 * 4095 rounds to 0x800.
    assert_eq!(
        encode_command(&mit(0.0, 0.0, 0.0, 0.0, 0.0), &L).unwrap(),
        [0x80, 0x00, 0x80, 0x00, 0x00, 0x00, 0x08, 0x00]
    );
    assert_eq!(
        encode_command(&mit(-12.5, -18.0, 0.0, 0.0, -90.0), &L).unwrap(),
        [0; 8]
    );
    assert_eq!(
        encode_command(&mit(12.5, 18.0, 500.0, 5.0, 90.0), &L).unwrap(),
        [0xFF; 8]
    );
    // Fields land in their own bits: kp = 0xABC, kd = 0x123 exactly.
    let kp = 0xABC as f32 * 500.0 / 4095.0;
    let kd = 0x123 as f32 * 5.0 / 4095.0;
    assert_eq!(
        encode_command(&mit(-12.5, -18.0, kp, kd, -90.0), &L).unwrap(),
        [0x00, 0x00, 0x00, 0x0A, 0xBC, 0x12, 0x30, 0x00]
    );
    assert_eq!(
        encode_command(&MotorCommand::EnterMotorMode, &L).unwrap(),
        ENTER_MOTOR_MODE
    );
    assert_eq!(
        encode_command(&MotorCommand::ExitMotorMode, &L).unwrap(),
        EXIT_MOTOR_MODE
    );
    assert_eq!(
        encode_command(&MotorCommand::SetZero, &L).unwrap(),
        SET_ZERO
    );
    for (frame, cmd) in [
        (ENTER_MOTOR_MODE, MotorCommand::EnterMotorMode),
        (EXIT_MOTOR_MODE, MotorCommand::ExitMotorMode),
        (SET_ZERO, MotorCommand::SetZero),
    ] {
        assert_eq!(decode_command(&frame, &L).unwrap(), cmd);
    }
    let fb = MitFeedback {
        motor_id: 3,
        q_rad: 0.0,
        dq_rad_s: 0.0,
        tau_nm: 0.0,
        temperature_c: -7,
        error: 0x0B,
    };
    assert_eq!(
        encode_feedback(&fb, &L).unwrap(),
        [3, 0x80, 0x00, 0x80, 0x08, 0x00, 0xF9, 0x0B]
    );
}

/// Every raw value of every field survives decode then encode: the codec is a bijection on
/// the wire's integer grid.
#[test]
fn every_raw_value_of_every_field_round_trips() {
    let base = [0x12u16, 0x345, 0x678, 0x9AB, 0xCDE];
    let spans = [0xFFFFu16, 0xFFF, 0xFFF, 0xFFF, 0xFFF];
    for field in 0..5 {
        for raw in 0..=spans[field] {
            let mut r = base;
            r[field] = raw;
            let frame = pack_command(r[0], r[1], r[2], r[3], r[4]);
            let decoded = decode_command(&frame, &L).unwrap();
            assert_eq!(
                encode_command(&decoded, &L).unwrap(),
                frame,
                "field {field} raw {raw:#x}"
            );
        }
    }
    // Feedback fields: position (16 bit), velocity and torque (12 bit).
    for raw in 0..=0xFFFFu16 {
        let frame = [9, (raw >> 8) as u8, raw as u8, 0x12, 0x34, 0x56, 25, 0];
        let fb = decode_feedback(&frame, &L).unwrap();
        assert_eq!(encode_feedback(&fb, &L).unwrap(), frame);
    }
    for raw in 0..=0xFFFu16 {
        let v_frame = [
            9,
            0x12,
            0x34,
            (raw >> 4) as u8,
            ((raw & 0xF) << 4) as u8 | 0x5,
            0x67,
            0,
            1,
        ];
        assert_eq!(
            encode_feedback(&decode_feedback(&v_frame, &L).unwrap(), &L).unwrap(),
            v_frame
        );
        let t_frame = [
            9,
            0x12,
            0x34,
            0x56,
            0x70 | (raw >> 8) as u8,
            raw as u8,
            0,
            1,
        ];
        assert_eq!(
            encode_feedback(&decode_feedback(&t_frame, &L).unwrap(), &L).unwrap(),
            t_frame
        );
    }
}

#[test]
fn range_edges_map_to_the_first_and_last_code() {
    let m = round_trip(&mit(-12.5, -18.0, 0.0, 0.0, -90.0));
    assert_eq!(
        (
            m.q_des_rad,
            m.dq_des_rad_s,
            m.kp_nm_per_rad,
            m.kd_nm_s_per_rad,
            m.tau_ff_nm
        ),
        (-12.5, -18.0, 0.0, 0.0, -90.0)
    );
    let m = round_trip(&mit(12.5, 18.0, 500.0, 5.0, 89.99));
    assert_eq!(
        (
            m.q_des_rad,
            m.dq_des_rad_s,
            m.kp_nm_per_rad,
            m.kd_nm_s_per_rad
        ),
        (12.5, 18.0, 500.0, 5.0)
    );
    // One LSB inside each edge stays inside.
    let [dp, dv, dkp, dkd, dt] = L.resolution();
    let m = round_trip(&mit(12.5 - dp, -18.0 + dv, dkp, 5.0 - dkd, -90.0 + dt));
    assert!((m.q_des_rad - (12.5 - dp)).abs() < dp * 0.01);
    assert!((m.dq_des_rad_s - (-18.0 + dv)).abs() < dv * 0.01);
    assert!((m.kp_nm_per_rad - dkp).abs() < dkp * 0.01);
    assert!((m.kd_nm_s_per_rad - (5.0 - dkd)).abs() < dkd * 0.01);
    assert!((m.tau_ff_nm - (-90.0 + dt)).abs() < dt * 0.01);
}

#[test]
fn out_of_range_values_saturate_at_the_edges() {
    let m = round_trip(&mit(100.0, -1e9, -3.0, 1e6, f32::MAX));
    assert_eq!(m.q_des_rad, 12.5);
    assert_eq!(m.dq_des_rad_s, -18.0);
    assert_eq!(m.kp_nm_per_rad, 0.0);
    assert_eq!(m.kd_nm_s_per_rad, 5.0);
    assert!((m.tau_ff_nm - 90.0).abs() <= L.resolution()[4]);
    let m = round_trip(&mit(-100.0, 1e9, 1e9, -1.0, f32::MIN));
    assert_eq!(
        (
            m.q_des_rad,
            m.dq_des_rad_s,
            m.kp_nm_per_rad,
            m.kd_nm_s_per_rad,
            m.tau_ff_nm
        ),
        (-12.5, 18.0, 500.0, 0.0, -90.0)
    );
    let fb = MitFeedback {
        motor_id: 1,
        q_rad: 1e3,
        dq_rad_s: -1e3,
        tau_nm: 1e3,
        temperature_c: 0,
        error: 0,
    };
    let back = decode_feedback(&encode_feedback(&fb, &L).unwrap(), &L).unwrap();
    assert_eq!(
        (back.q_rad, back.dq_rad_s, back.tau_nm),
        (12.5, -18.0, 90.0)
    );
}

#[test]
fn non_finite_fields_are_refused() {
    let fields = [
        MitField::Position,
        MitField::Velocity,
        MitField::Kp,
        MitField::Kd,
        MitField::Torque,
    ];
    for (i, field) in fields.into_iter().enumerate() {
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut v = [0.0f32; 5];
            v[i] = bad;
            assert_eq!(
                encode_command(&mit(v[0], v[1], v[2], v[3], v[4]), &L),
                Err(MitEncodeError::NonFinite(field))
            );
        }
    }
    let fb = MitFeedback {
        tau_nm: f32::NAN,
        ..MitFeedback::default()
    };
    assert_eq!(
        encode_feedback(&fb, &L),
        Err(MitEncodeError::NonFinite(MitField::Torque))
    );
}

/// With every other field at its maximum, the torque codes that would spell a special frame
/// are moved to a neighbour; no MIT command ever reads back as a mode change.
#[test]
fn no_mit_command_can_be_mistaken_for_a_special_frame() {
    let [_, _, _, _, dt] = L.resolution();
    for k in 0..=16 {
        let t = 90.0 - k as f32 * dt;
        let frame = encode_command(&mit(12.5, 18.0, 500.0, 5.0, t), &L).unwrap();
        assert!(
            ![ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO].contains(&frame),
            "t = {t}"
        );
        let MotorCommand::Mit(m) = decode_command(&frame, &L).unwrap() else {
            panic!("special frame from t = {t}");
        };
        assert!(
            (m.tau_ff_nm - t).abs() <= 2.01 * dt,
            "t = {t} came back as {}",
            m.tau_ff_nm
        );
    }
}

#[test]
fn short_replies_and_wrong_lengths() {
    let six = [2, 0x80, 0x00, 0x80, 0x08, 0x00];
    let fb = decode_feedback(&six, &L).unwrap();
    assert_eq!((fb.motor_id, fb.temperature_c, fb.error), (2, 0, 0));
    assert!(fb.q_rad.abs() < 2e-4 && fb.tau_nm.abs() < 0.03);
    for len in [0usize, 1, 5, 7, 9] {
        assert_eq!(
            decode_feedback(&vec![0; len], &L),
            Err(MitDecodeError::Length(len))
        );
    }
    assert_eq!(decode_command(&[0; 7], &L), Err(MitDecodeError::Length(7)));
}

proptest! {
    /// In-range values come back within half an LSB (plus float rounding).
    #[test]
    fn in_range_values_round_trip_within_half_a_step(
        q in -12.5f32..=12.5, dq in -18.0f32..=18.0, kp in 0.0f32..=500.0, kd in 0.0f32..=5.0, t in -90.0f32..=89.9,
    ) {
        let m = round_trip(&mit(q, dq, kp, kd, t));
        let r = L.resolution();
        // Half a step, plus f32 rounding at the scale of the range (scaled values reach
        // 65 535, where an f32 step is 0.002: a value that close to a half step can go to
        // either code; a CI run found -0.2746633 rad, 0.502 of a step away).
        let tol = |i: usize, x: f32| r[i] * 0.5 + (x.abs() + 12.5) * 8.0 * f32::EPSILON + 1e-6;
        prop_assert!((m.q_des_rad - q).abs() <= tol(0, q));
        prop_assert!((m.dq_des_rad_s - dq).abs() <= tol(1, dq));
        prop_assert!((m.kp_nm_per_rad - kp).abs() <= tol(2, kp));
        prop_assert!((m.kd_nm_s_per_rad - kd).abs() <= tol(3, kd));
        prop_assert!((m.tau_ff_nm - t).abs() <= tol(4, t));
    }

    #[test]
    fn feedback_round_trips_within_half_a_step(
        id in any::<u8>(), q in -12.5f32..=12.5, dq in -18.0f32..=18.0, t in -90.0f32..=90.0, temp in any::<i8>(), err in any::<u8>(),
    ) {
        let fb = MitFeedback { motor_id: id, q_rad: q, dq_rad_s: dq, tau_nm: t, temperature_c: temp, error: err };
        let back = decode_feedback(&encode_feedback(&fb, &L).unwrap(), &L).unwrap();
        let r = L.resolution();
        prop_assert_eq!((back.motor_id, back.temperature_c, back.error), (id, temp, err));
        prop_assert!((back.q_rad - q).abs() <= r[0] * 0.5 + 1e-5);
        prop_assert!((back.dq_rad_s - dq).abs() <= r[1] * 0.5 + 1e-5);
        prop_assert!((back.tau_nm - t).abs() <= r[4] * 0.5 + 1e-4);
    }

    #[test]
    fn decoders_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..16)) {
        let _ = decode_command(&bytes, &L);
        let _ = decode_feedback(&bytes, &L);
    }

    /// Any limits that validate give finite decoded values for any frame.
    #[test]
    fn decoded_values_are_finite_for_any_valid_limits(
        frame in proptest::array::uniform8(any::<u8>()),
        p in 1e-3f32..1e4, v in 1e-3f32..1e4, t in 1e-3f32..1e4, kp in 1e-3f32..1e4, kd in 1e-3f32..1e4,
    ) {
        let l = MotorLimits { p_max_rad: p, v_max_rad_s: v, t_max_nm: t, kp_max_nm_per_rad: kp, kd_max_nm_s_per_rad: kd };
        if let MotorCommand::Mit(m) = decode_command(&frame, &l).unwrap() {
            for x in [m.q_des_rad, m.dq_des_rad_s, m.kp_nm_per_rad, m.kd_nm_s_per_rad, m.tau_ff_nm] {
                prop_assert!(x.is_finite());
            }
        }
        let fb = decode_feedback(&frame, &l).unwrap();
        prop_assert!(fb.q_rad.is_finite() && fb.dq_rad_s.is_finite() && fb.tau_nm.is_finite());
    }
}
