//! `apf gap selftest` in CI: every effect, hidden in random cases, must be named with the right
//! joints, its value within 25 %, and the held-out gap cut by at least 60 %; a case with no
//! hidden effect must yield no effect, also on clean data from another integrator. Cases are
//! smaller than the CLI default (three joints, 30 s) to keep the test fast; `apf-gap selftest`
//! runs the full-size version.

use gap::diagnose::{DiagnoseOptions, diagnose};
use gap::effects::Effect;
use gap::selftest::{Integrator, SelftestConfig, describe, make_case_with, score};

fn check(effect: Option<Effect>, seeds: &[u64]) {
    check_with(effect, Integrator::Own, seeds)
}

fn check_with(effect: Option<Effect>, integrator: Integrator, seeds: &[u64]) {
    let cfg = SelftestConfig {
        duration_s: 30.0,
        joints: 3,
        rate_hz: 200.0,
    };
    let opts = DiagnoseOptions::default();
    let mut failures = Vec::new();
    for &seed in seeds {
        let case = make_case_with(effect, integrator, seed, &cfg);
        let d = diagnose(
            &case.plant,
            &case.fit,
            case.heldout.as_ref(),
            &opts,
            &|_, _| {},
        )
        .unwrap();
        let s = score(&case, &d, &opts);
        if !s.passed {
            failures.push(format!(
                "seed {seed}: hidden {} -> found {} ({s:?})",
                describe(&case),
                s.found
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn finds_delay() {
    check(Some(Effect::Delay), &[1, 2]);
}

#[test]
fn finds_friction() {
    check(Some(Effect::Friction), &[1, 2]);
}

#[test]
fn finds_damping() {
    check(Some(Effect::Damping), &[1, 2]);
}

#[test]
fn finds_armature() {
    check(Some(Effect::Armature), &[1, 2]);
}

#[test]
fn finds_torque_limit() {
    check(Some(Effect::TorqueLimit), &[1, 2]);
}

#[test]
fn finds_gain() {
    check(Some(Effect::Gain), &[1, 2]);
}

#[test]
fn finds_offset() {
    check(Some(Effect::Offset), &[1, 2]);
}

#[test]
fn finds_backlash() {
    check(Some(Effect::Backlash), &[1, 2]);
}

#[test]
fn finds_torque_speed() {
    check(Some(Effect::TorqueSpeed), &[1, 2]);
}

#[test]
fn finds_stribeck() {
    check(Some(Effect::Stribeck), &[1, 2]);
}

/// Seed 2 hides a supply band on three joints; on one of them the data never brakes beyond
/// the limit at speed, so a torque-speed falloff fits as well: the diagnosis names it with
/// `saturation` among its alternatives, which the score accepts.
#[test]
fn finds_saturation() {
    check(Some(Effect::Saturation), &[1, 2]);
}

#[test]
fn finds_load_friction() {
    check(Some(Effect::LoadFriction), &[1, 2]);
}

#[test]
fn finds_nothing_when_nothing_is_hidden() {
    check(None, &[1, 2, 3]);
}

/// Clean data from a correct simulator that is not the tool's: another
/// integrator and step, realistic noise. The integrator's own error is a gap no effect may
/// claim.
#[test]
fn finds_nothing_on_clean_data_from_another_integrator() {
    for (_, integrator) in Integrator::CLEAN {
        check_with(None, integrator, &[1, 2]);
    }
}
