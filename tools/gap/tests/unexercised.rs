//! Explained but not exercised: a torque limit that explains the fit data while the held-out
//! motion is too small to drive into it. The held-out figures cannot test it, and the report
//! says so (with the fraction of samples in the limit's regime) instead of "no effect
//! explains it"; held-out data that does reach the limit is not flagged.

use gap::data::{JointSeries, Recording};
use gap::diagnose::{DiagnoseOptions, Diagnosis, diagnose};
use gap::effects::Effect;
use gap::plant::{DEFAULT_MAX_STEP_S, InitialState, Setpoints, simulate};
use gap::selftest::{SelftestConfig, make_case};

/// The case's fit commands, their motion about the first sample scaled by `scale`, played by
/// the case's truth (with its torque limit): held-out data of that amplitude.
fn played(case: &gap::selftest::Case, scale: f64) -> Recording {
    let r = &case.fit;
    let joints = r
        .joints
        .iter()
        .zip(&case.truth)
        .map(|(s, m)| {
            let q0 = s.q_des_rad[0];
            let q_des: Vec<f64> = s.q_des_rad.iter().map(|q| q0 + scale * (q - q0)).collect();
            let mut q = vec![0.0; r.t_s.len()];
            let init = InitialState {
                recorded_q_rad: s.q_rad[0],
                dq_rad_s: 0.0,
                direction: 0.0,
            };
            simulate(
                m,
                case.plant.rate_hz,
                DEFAULT_MAX_STEP_S,
                &r.t_s,
                Setpoints::position(&q_des),
                0..r.t_s.len(),
                init,
                &mut q,
                None,
            );
            JointSeries {
                name: s.name.clone(),
                q_des_rad: q_des,
                q_rad: q,
                dq_rad_s: None,
                tau_nm: None,
                dq_des_rad_s: None,
                tau_ff_nm: None,
            }
        })
        .collect();
    Recording {
        t_s: r.t_s.clone(),
        joints,
    }
}

fn torque_limit_flags(d: &Diagnosis) -> Vec<(String, gap::diagnose::Unexercised)> {
    d.joints
        .iter()
        .flat_map(|j| {
            j.unexercised
                .iter()
                .filter(|u| u.effect == Effect::TorqueLimit)
                .map(|u| (j.name.clone(), u.clone()))
        })
        .collect()
}

#[test]
fn a_torque_limit_the_heldout_motion_never_reaches_is_reported_as_untested() {
    let cfg = SelftestConfig {
        duration_s: 30.0,
        joints: 2,
        rate_hz: 200.0,
    };
    let case = make_case(Some(Effect::TorqueLimit), 1, &cfg);
    let opts = DiagnoseOptions::default();
    let run = |held: &Recording| diagnose(&case.plant, &case.fit, Some(held), &opts, &|_, _| {});
    // A fifth of the motion: the commanded torque stays far inside the limit.
    let small = run(&played(&case, 0.2)).unwrap();
    let flags = torque_limit_flags(&small);
    assert!(!flags.is_empty(), "no flag: {}", small.summary());
    for (joint, u) in &flags {
        assert!(case.hidden_joints.contains(joint), "{joint}: {u:?}");
        assert!(u.fraction_fit > 0.0, "{joint}: {u:?}");
        assert!(
            u.fraction_heldout < gap::diagnose::regime::NOT_EXERCISED_SHARE * u.fraction_fit,
            "{joint}: {u:?}"
        );
        // It explains the fit data by the keep rule's margins.
        let noise = small
            .joints
            .iter()
            .find(|j| &j.name == joint)
            .unwrap()
            .noise_rad;
        assert!(opts.keeps(noise, u.fit_rms), "{joint}: {u:?}");
    }
    let summary = small.summary();
    assert!(
        summary.contains("never reaches") && summary.contains("torque_limit"),
        "{summary}"
    );
    let report = gap::report::Report::from_diagnosis(&small).to_json();
    let json: serde_json::Value = serde_json::from_str(&report).unwrap();
    let (joint, _) = &flags[0];
    let entry = &json["joints"][joint]["unexercised"][0];
    assert_eq!(entry["effect"], "torque_limit", "{entry}");
    assert!(entry["fraction_heldout"].as_f64().unwrap() < entry["fraction_fit"].as_f64().unwrap());
    // Held-out data of the fit's own amplitude drives into the limit: nothing is flagged.
    let full = run(&played(&case, 1.0)).unwrap();
    assert!(
        torque_limit_flags(&full).is_empty(),
        "{:?}\n{}",
        torque_limit_flags(&full),
        full.summary()
    );
    // The choice is the same whichever held-out data is given: the flag only reports.
    for (a, b) in small.joints.iter().zip(&full.joints) {
        assert_eq!(
            (&a.effects, &a.corrected),
            (&b.effects, &b.corrected),
            "{}",
            a.name
        );
    }
}
