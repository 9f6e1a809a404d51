use super::*;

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

#[test]
fn limits_are_validated_and_read_from_toml() {
    assert!(MotorLimits::EC_A8112.validate().is_ok());
    let bad = MotorLimits {
        kd_max_nm_s_per_rad: 0.0,
        ..L
    };
    assert_eq!(
        bad.validate(),
        Err(LimitsError {
            field: "kd_max_nm_s_per_rad"
        })
    );
    let nan = MotorLimits {
        p_max_rad: f32::NAN,
        ..L
    };
    assert!(nan.validate().is_err());
    let parsed: MotorLimits = toml::from_str(
        "p_max_rad = 12.5\nv_max_rad_s = 45.0\nt_max_nm = 18.0\nkp_max_nm_per_rad = 500.0\nkd_max_nm_s_per_rad = 5.0\n",
    )
    .unwrap();
    assert_eq!(parsed.v_max_rad_s, 45.0);
    assert!(toml::from_str::<MotorLimits>("p_max_rad = 1.0\nbogus = 2").is_err());
}

#[test]
fn scripted_bus_checks_what_was_sent() {
    let table = MotorTable::new([(1, L), (2, L)]);
    let fb = MitFeedback {
        motor_id: 2,
        q_rad: 0.5,
        ..MitFeedback::default()
    };
    let mut bus = ScriptedMotorBus::new(
        table,
        [
            MotorBusStep::ExpectSend(1, MotorCommand::EnterMotorMode),
            MotorBusStep::ExpectSend(2, mit(0.3, 0.0, 30.0, 1.5, 0.0)),
            MotorBusStep::Stray,
            MotorBusStep::Reply(fb),
        ],
    );
    bus.send(1, &MotorCommand::EnterMotorMode).unwrap();
    // Within quantisation counts as the same command.
    bus.send(2, &mit(0.300_01, 0.0, 30.0, 1.5, 0.0)).unwrap();
    let e = bus.send(9, &MotorCommand::SetZero).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::InvalidCommand);
    assert_eq!(bus.receive_feedback().unwrap(), fb);
    assert_eq!(bus.link_stats().unknown, 1);
    bus.done();
}

#[test]
#[should_panic(expected = "expected")]
fn scripted_bus_panics_on_a_wrong_command() {
    let mut bus = ScriptedMotorBus::new(
        MotorTable::new([(1, L)]),
        [MotorBusStep::ExpectSend(1, mit(0.3, 0.0, 30.0, 1.5, 0.0))],
    );
    let _ = bus.send(1, &mit(0.4, 0.0, 30.0, 1.5, 0.0));
}
