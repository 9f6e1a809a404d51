//! The effect library: named, parameterised additions to the nominal model.

use crate::plant::{JointModel, ParamKey};

/// One unmodelled effect. Names are fixed by the report contract.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Effect {
    /// Action delay d on the desired angle.
    Delay,
    /// Coulomb friction f_c.
    Friction,
    /// Viscous damping b.
    Damping,
    /// Extra reflected inertia: changes J.
    Armature,
    /// Torque saturation τ_lim.
    TorqueLimit,
    /// Torque gain g.
    Gain,
    /// Calibration offset o between regulated and recorded angle.
    Offset,
    /// Dead band w between actuator and recorded angle.
    Backlash,
}

/// How a parameter is searched: a grid, then golden-section refinement between neighbours.
#[derive(Debug, Clone, PartialEq)]
pub struct SearchSpace {
    /// Grid points, increasing.
    pub grid: Vec<f64>,
    /// Hard bounds for later refinement.
    pub lo: f64,
    /// Hard upper bound.
    pub hi: f64,
}

impl SearchSpace {
    /// Zero (the effect is absent) or geometrically up to `top`; the fit may go to 3 × `top`.
    fn none_or_up_to(top: f64) -> SearchSpace {
        let mut grid = vec![0.0];
        grid.extend(geom(top / 64.0, top, 9));
        SearchSpace {
            grid,
            lo: 0.0,
            hi: 3.0 * top,
        }
    }
}

/// What the search space of an effect is scaled from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scales {
    /// Peak commanded torque magnitude in the current model's simulation, N·m.
    pub peak_torque_nm: f64,
    /// 95th percentile of the commanded torque magnitude, N·m.
    pub typical_torque_nm: f64,
}

fn geom(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| lo * (hi / lo).powf(i as f64 / (n - 1) as f64))
        .collect()
}

impl Effect {
    /// Every effect, in the contract's order.
    pub const ALL: [Effect; 8] = [
        Effect::Delay,
        Effect::Friction,
        Effect::Damping,
        Effect::Armature,
        Effect::TorqueLimit,
        Effect::Gain,
        Effect::Offset,
        Effect::Backlash,
    ];

    /// The effect's name in the report.
    pub fn name(self) -> &'static str {
        match self {
            Effect::Delay => "delay",
            Effect::Friction => "friction",
            Effect::Damping => "damping",
            Effect::Armature => "armature",
            Effect::TorqueLimit => "torque_limit",
            Effect::Gain => "gain",
            Effect::Offset => "offset",
            Effect::Backlash => "backlash",
        }
    }

    /// Inverse of [`Effect::name`].
    pub fn parse(name: &str) -> Option<Self> {
        Effect::ALL.into_iter().find(|e| e.name() == name)
    }

    /// The plant key the effect changes.
    pub fn key(self) -> ParamKey {
        match self {
            Effect::Delay => ParamKey::Delay,
            Effect::Friction => ParamKey::Friction,
            Effect::Damping => ParamKey::Damping,
            Effect::Armature => ParamKey::Inertia,
            Effect::TorqueLimit => ParamKey::TorqueLimit,
            Effect::Gain => ParamKey::Gain,
            Effect::Offset => ParamKey::Offset,
            Effect::Backlash => ParamKey::Backlash,
        }
    }

    /// Where to look for the effect's value, given the current model and the data's scales.
    pub fn search_space(self, m: &JointModel, s: Scales) -> SearchSpace {
        let tau = s.typical_torque_nm.max(1e-3);
        match self {
            Effect::Delay => SearchSpace {
                grid: vec![0.0, 0.005, 0.01, 0.02, 0.03, 0.045, 0.06, 0.08, 0.11, 0.15],
                lo: 0.0,
                hi: 0.25,
            },
            Effect::Friction => SearchSpace::none_or_up_to((8.0 * m.friction_nm).max(0.8 * tau)),
            Effect::Damping => SearchSpace::none_or_up_to(
                (10.0 * m.damping_nms_per_rad).max(3.0 * m.kd_nms_per_rad),
            ),
            Effect::Armature => {
                let j = m.inertia_kgm2;
                SearchSpace {
                    grid: geom(0.25 * j, 6.0 * j, 11),
                    lo: 0.05 * j,
                    hi: 20.0 * j,
                }
            }
            Effect::TorqueLimit => {
                let peak = s.peak_torque_nm.max(1e-3);
                let top = peak.min(m.torque_limit_nm);
                SearchSpace {
                    grid: geom(0.08 * top, top, 11),
                    lo: 0.02 * top,
                    hi: m.torque_limit_nm,
                }
            }
            Effect::Gain => SearchSpace {
                grid: geom(0.25, 3.0, 11),
                lo: 0.1,
                hi: 6.0,
            },
            Effect::Offset => SearchSpace {
                grid: (-6..=6).map(|i| i as f64 * 0.05).collect(),
                lo: -0.6,
                hi: 0.6,
            },
            Effect::Backlash => SearchSpace {
                grid: vec![0.0, 0.004, 0.008, 0.015, 0.025, 0.04, 0.06, 0.09, 0.13, 0.2],
                lo: 0.0,
                hi: 0.4,
            },
        }
    }

    /// Scale of the parameter for finite differences and the "did it change" test.
    pub fn scale(self, m: &JointModel) -> f64 {
        match self {
            Effect::Delay => 0.01,
            Effect::Friction => (m.friction_nm.abs()).max(0.1),
            Effect::Damping => m.damping_nms_per_rad.abs().max(0.05),
            Effect::Armature => m.inertia_kgm2,
            Effect::TorqueLimit => m.torque_limit_nm.abs().max(0.1),
            Effect::Gain => 0.1,
            Effect::Offset => 0.01,
            Effect::Backlash => 0.005,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_keys_are_the_contract_keys() {
        let keys: Vec<&str> = Effect::ALL.iter().map(|e| e.key().as_str()).collect();
        assert_eq!(
            keys,
            [
                "delay",
                "friction",
                "damping",
                "inertia",
                "torque_limit",
                "gain",
                "offset",
                "backlash"
            ]
        );
        for e in Effect::ALL {
            assert_eq!(Effect::parse(e.name()), Some(e));
        }
        assert_eq!(Effect::parse("armature"), Some(Effect::Armature));
        assert_eq!(Effect::parse("nope"), None);
    }
}
