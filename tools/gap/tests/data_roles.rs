//! Three roles for data: the parameters are fitted on the fit blocks, the effects chosen on
//! validation blocks of the fit recordings (neither fitted nor held out), and the held-out data
//! is scored once, after every choice. A held-out file that would flip the choice, had it been
//! the judge, changes none of it.

use gap::data::{JointSeries, Recording};
use gap::diagnose::{Change, DiagnoseOptions, diagnose};
use gap::effects::Effect;
use gap::plant::{DEFAULT_MAX_STEP_S, InitialState, Setpoints, simulate};
use gap::selftest::{Integrator, SelftestConfig, make_case_with};

/// The case's fit recording played by the plant without its hidden effect: held-out data on
/// which the effect can only do harm.
fn without_the_effect(case: &gap::selftest::Case) -> Recording {
    let r = &case.fit;
    let joints = r
        .joints
        .iter()
        .zip(&case.base)
        .map(|(s, m)| {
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
                Setpoints::position(&s.q_des_rad),
                0..r.t_s.len(),
                init,
                &mut q,
                None,
            );
            JointSeries {
                name: s.name.clone(),
                q_des_rad: s.q_des_rad.clone(),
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

#[test]
fn a_heldout_file_that_would_flip_the_choice_does_not() {
    let cfg = SelftestConfig {
        duration_s: 30.0,
        joints: 3,
        rate_hz: 200.0,
    };
    let case = make_case_with(Some(Effect::Delay), Integrator::Own, 1, &cfg);
    let opts = DiagnoseOptions::default();
    // Held-out data with the delay (the case's own, or its fit recording) and without it.
    let with = case.heldout.clone().unwrap_or_else(|| case.fit.clone());
    let without = without_the_effect(&case);
    let run =
        |held: &Recording| diagnose(&case.plant, &case.fit, Some(held), &opts, &|_, _| {}).unwrap();
    let (a, b) = (run(&with), run(&without));
    assert!(
        a.effects.iter().any(|e| e.effect == Effect::Delay),
        "{}",
        a.summary()
    );
    // The same choice and the same values whichever held-out file is given.
    let named = |d: &gap::diagnose::Diagnosis| -> Vec<(Effect, Vec<String>, f64)> {
        d.effects
            .iter()
            .map(|e| (e.effect, e.joints.clone(), e.value))
            .collect()
    };
    assert_eq!(named(&a), named(&b));
    for (ja, jb) in a.joints.iter().zip(&b.joints) {
        assert_eq!(ja.aligned, jb.aligned, "{}", ja.name);
        assert_eq!(ja.corrected, jb.corrected, "{}", ja.name);
        assert_eq!(ja.steps, jb.steps, "{}", ja.name);
        assert_eq!(ja.noise_rad, jb.noise_rad, "{}", ja.name);
    }
    // And the second file would have flipped it: there the delay makes the held-out error
    // worse, so a keep rule judged on it would have refused the effect.
    let delay = b
        .effects
        .iter()
        .find(|e| e.effect == Effect::Delay)
        .unwrap();
    let noise = b
        .joints
        .iter()
        .find(|j| j.name == delay.joints[0])
        .unwrap()
        .noise_rad;
    let held: Change = delay.heldout_rms;
    assert!(held.after > held.before, "{held:?}");
    assert!(!opts.keeps(noise, held), "{held:?}");
    // The report says which data did what.
    let roles = gap::diagnose::roles_text(&b.blocks);
    assert!(
        roles.contains("validation") && roles.contains("scored once"),
        "{roles}"
    );
}
