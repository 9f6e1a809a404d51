//! Rigid-body terms of one Agile-PF leg hung from a fixed base: mass matrix, Coriolis and
//! centrifugal torques, gravity torques, energy.
//!
//! Coordinates `q = [abad, pitch, knee]`:
//! - hip ab/ad rotates the whole leg about the body x axis (forward);
//! - hip pitch rotates the thigh about the ab/ad frame's y axis (left);
//! - the knee rotates the shank relative to the thigh about the same y axis. The knee motor
//!   sits at the hip and drives the knee through a rectangular four-bar; a parallelogram
//!   transmits rotation 1:1, so its kinematic equivalent is a revolute knee driven directly,
//!   and the actuator's armature is reflected 1:1.
//!
//! At `q = 0` the leg hangs straight down. Positive pitch swings the thigh backwards
//! (right-hand rule about +y); positive knee flexion (the paper's range is 0°..146°) folds the
//! shank the other way, so the shank's angle from vertical is `pitch − knee`, and the stand pose
//! `pitch = θ, knee = 2θ` puts the foot right under the hip, `2·0.2·cos θ` below it, as on the
//! robot (and in the MuJoCo model, `tools/sim_mujoco/models/agile_pf.xml`). Each link is a slender rod: a point mass at its centre of mass plus an
//! inertia about axes perpendicular to it (none about its own axis).

use serde::{Deserialize, Serialize};

/// Geometry and mass of one leg (both legs are mirror images).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LegParams {
    /// Hip pitch axis to knee, m.
    pub thigh_length_m: f64,
    /// Knee to foot, m.
    pub shank_length_m: f64,
    /// Thigh linkage mass, kg.
    pub thigh_mass_kg: f64,
    /// Shank linkage and foot mass, kg.
    pub shank_mass_kg: f64,
    /// Hip pitch axis to the thigh's centre of mass, m.
    pub thigh_com_m: f64,
    /// Knee to the shank's centre of mass, m.
    pub shank_com_m: f64,
    /// Thigh inertia about its centre of mass, perpendicular to the link, kg·m².
    pub thigh_inertia_kgm2: f64,
    /// Shank inertia about its centre of mass, perpendicular to the link, kg·m².
    pub shank_inertia_kgm2: f64,
    /// Sideways distance from the ab/ad axis to the leg's plane, outwards, m.
    pub hip_offset_m: f64,
    /// Gravitational acceleration, m/s².
    pub gravity_m_s2: f64,
}

impl Default for LegParams {
    /// Agile-PF: 0.2 m links, about 1 kg of linkage for both legs (0.5 kg per leg), centres
    /// of mass mid-link, slender-rod inertias.
    fn default() -> Self {
        let (m, l) = (0.25, 0.2);
        LegParams {
            thigh_length_m: l,
            shank_length_m: l,
            thigh_mass_kg: m,
            shank_mass_kg: m,
            thigh_com_m: 0.5 * l,
            shank_com_m: 0.5 * l,
            thigh_inertia_kgm2: m * l * l / 12.0,
            shank_inertia_kgm2: m * l * l / 12.0,
            hip_offset_m: 0.05,
            gravity_m_s2: 9.81,
        }
    }
}

/// A [`LegParams`] value out of range.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("leg parameter `{key}` {why}")]
pub struct LegParamsError {
    /// The key, as written in TOML.
    pub key: &'static str,
    /// What is wrong.
    pub why: &'static str,
}

impl LegParams {
    /// Checks every value; the error names the offending key.
    pub fn validate(&self) -> Result<(), LegParamsError> {
        let fields = [
            ("thigh_length_m", self.thigh_length_m),
            ("shank_length_m", self.shank_length_m),
            ("thigh_mass_kg", self.thigh_mass_kg),
            ("shank_mass_kg", self.shank_mass_kg),
            ("thigh_com_m", self.thigh_com_m),
            ("shank_com_m", self.shank_com_m),
            ("thigh_inertia_kgm2", self.thigh_inertia_kgm2),
            ("shank_inertia_kgm2", self.shank_inertia_kgm2),
            ("hip_offset_m", self.hip_offset_m),
            ("gravity_m_s2", self.gravity_m_s2),
        ];
        for (key, v) in fields {
            if !(v.is_finite() && v >= 0.0) {
                return Err(LegParamsError {
                    key,
                    why: "must be finite and >= 0",
                });
            }
        }
        if self.thigh_com_m > self.thigh_length_m {
            return Err(LegParamsError {
                key: "thigh_com_m",
                why: "must lie on the thigh (<= thigh_length_m)",
            });
        }
        if self.shank_com_m > self.shank_length_m {
            return Err(LegParamsError {
                key: "shank_com_m",
                why: "must lie on the shank (<= shank_length_m)",
            });
        }
        Ok(())
    }
}

/// Which side a leg is on (mirrors the hip offset).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// +y.
    Left,
    /// −y.
    Right,
}

/// The rigid-body terms of one leg at one state: `M(q)·q̈ + c(q, q̇) + g(q) = τ`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LegTerms {
    /// Mass matrix, kg·m².
    pub mass: [[f64; 3]; 3],
    /// Coriolis and centrifugal torques `c(q, q̇)`, N·m.
    pub coriolis_nm: [f64; 3],
    /// Gravity torques `g(q) = ∂V/∂q`, N·m (the joint must supply `+g` to hold still).
    pub gravity_nm: [f64; 3],
}

/// One leg's model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leg {
    params: LegParams,
    side_offset_m: f64,
}

/// Per-link quantities in the ab/ad frame (before the ab/ad rotation).
struct Link {
    mass: f64,
    inertia: f64,
    /// Centre of mass.
    p: [f64; 3],
    /// ∂p/∂pitch and ∂p/∂knee.
    dp: [[f64; 3]; 2],
    /// cos of the link's angle from vertical (for the ab/ad rotational inertia).
    cos_angle: f64,
    /// Whether the knee rotates this link.
    moved_by_knee: bool,
}

impl Leg {
    /// A leg on `side`.
    pub fn new(params: LegParams, side: Side) -> Leg {
        let side_offset_m = match side {
            Side::Left => params.hip_offset_m,
            Side::Right => -params.hip_offset_m,
        };
        Leg {
            params,
            side_offset_m,
        }
    }

    /// The parameters.
    pub fn params(&self) -> &LegParams {
        &self.params
    }

    fn links(&self, q: &[f64; 3]) -> [Link; 2] {
        let p = &self.params;
        let (a, b) = (q[1], q[1] - q[2]);
        let (sa, ca, sb, cb) = (a.sin(), a.cos(), b.sin(), b.cos());
        let y = self.side_offset_m;
        let (c1, c2, l1) = (p.thigh_com_m, p.shank_com_m, p.thigh_length_m);
        [
            Link {
                mass: p.thigh_mass_kg,
                inertia: p.thigh_inertia_kgm2,
                p: [-c1 * sa, y, -c1 * ca],
                dp: [[-c1 * ca, 0.0, c1 * sa], [0.0; 3]],
                cos_angle: ca,
                moved_by_knee: false,
            },
            Link {
                mass: p.shank_mass_kg,
                inertia: p.shank_inertia_kgm2,
                p: [-l1 * sa - c2 * sb, y, -l1 * ca - c2 * cb],
                // ∂p/∂pitch moves both links; ∂p/∂knee = −∂p/∂b (b = pitch − knee).
                dp: [
                    [-l1 * ca - c2 * cb, 0.0, l1 * sa + c2 * sb],
                    [c2 * cb, 0.0, -c2 * sb],
                ],
                cos_angle: cb,
                moved_by_knee: true,
            },
        ]
    }

    /// The mass matrix at `q`.
    pub fn mass_matrix(&self, q: &[f64; 3]) -> [[f64; 3]; 3] {
        let mut m = [[0.0; 3]; 3];
        for link in self.links(q) {
            // Linear velocity Jacobian columns in the ab/ad frame: rotating about x moves the
            // point by e_x × p; the ab/ad rotation itself preserves inner products.
            let cols = [[0.0, -link.p[2], link.p[1]], link.dp[0], link.dp[1]];
            for i in 0..3 {
                for j in 0..3 {
                    m[i][j] += link.mass * dot(&cols[i], &cols[j]);
                }
            }
            // Rod inertia: I (|ω|² − (u·ω)²) with ω = ab/ad·e_x + pitch(−knee)·e_y and u
            // in the x–z plane: I (ab/ad² cos² θ + (pitch − knee)²).
            let i = link.inertia;
            m[0][0] += i * link.cos_angle * link.cos_angle;
            m[1][1] += i;
            if link.moved_by_knee {
                m[1][2] -= i;
                m[2][1] -= i;
                m[2][2] += i;
            }
        }
        m
    }

    /// Potential energy at `q` (zero with the base frame origin as reference), J.
    pub fn potential_energy(&self, q: &[f64; 3]) -> f64 {
        let (s, c) = q[0].sin_cos();
        self.links(q)
            .iter()
            .map(|l| l.mass * self.params.gravity_m_s2 * (l.p[1] * s + l.p[2] * c))
            .sum()
    }

    /// Kinetic energy at `q`, `dq`, J.
    pub fn kinetic_energy(&self, q: &[f64; 3], dq: &[f64; 3]) -> f64 {
        let m = self.mass_matrix(q);
        let mut e = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                e += 0.5 * dq[i] * m[i][j] * dq[j];
            }
        }
        e
    }

    /// Mass matrix, Coriolis/centrifugal and gravity torques at `q`, `dq`.
    pub fn terms(&self, q: &[f64; 3], dq: &[f64; 3]) -> LegTerms {
        let mass = self.mass_matrix(q);
        // c_i = Σ_jk (∂M_ij/∂q_k − ½ ∂M_jk/∂q_i) q̇_j q̇_k. M does not depend on the ab/ad
        // angle (a rotation about x leaves kinetic energy unchanged); its pitch and knee
        // derivatives are taken by central differences (error ~1e-10, far below the model's).
        const H: f64 = 1e-6;
        let mut dm = [[[0.0; 3]; 3]; 3];
        for k in 1..3 {
            let (mut qp, mut qm) = (*q, *q);
            qp[k] += H;
            qm[k] -= H;
            let (mp, mm) = (self.mass_matrix(&qp), self.mass_matrix(&qm));
            for i in 0..3 {
                for j in 0..3 {
                    dm[k][i][j] = (mp[i][j] - mm[i][j]) / (2.0 * H);
                }
            }
        }
        let mut coriolis_nm = [0.0; 3];
        for i in 0..3 {
            let mut c = 0.0;
            for j in 0..3 {
                for k in 0..3 {
                    c += (dm[k][i][j] - 0.5 * dm[i][j][k]) * dq[j] * dq[k];
                }
            }
            coriolis_nm[i] = c;
        }
        // g_i = ∂V/∂q_i with V = Σ m g (p_y sin φ + p_z cos φ).
        let (s, c) = q[0].sin_cos();
        let g = self.params.gravity_m_s2;
        let mut gravity_nm = [0.0; 3];
        for l in self.links(q) {
            gravity_nm[0] += l.mass * g * (l.p[1] * c - l.p[2] * s);
            gravity_nm[1] += l.mass * g * c * l.dp[0][2];
            gravity_nm[2] += l.mass * g * c * l.dp[1][2];
        }
        LegTerms {
            mass,
            coriolis_nm,
            gravity_nm,
        }
    }

    /// Foot position in the base frame (ab/ad axis origin), m.
    pub fn foot_position_m(&self, q: &[f64; 3]) -> [f64; 3] {
        let p = &self.params;
        let (a, b) = (q[1], q[1] - q[2]);
        let x = -p.thigh_length_m * a.sin() - p.shank_length_m * b.sin();
        let z = -p.thigh_length_m * a.cos() - p.shank_length_m * b.cos();
        let y = self.side_offset_m;
        let (s, c) = q[0].sin_cos();
        [x, y * c - z * s, y * s + z * c]
    }
}

fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn leg() -> Leg {
        Leg::new(LegParams::default(), Side::Left)
    }

    #[test]
    fn a_straight_hanging_leg_feels_no_gravity_torque_on_pitch_and_knee() {
        let t = leg().terms(&[0.0; 3], &[0.0; 3]);
        assert!(t.gravity_nm[1].abs() < 1e-12 && t.gravity_nm[2].abs() < 1e-12);
        // The offset leg plane hangs beside the ab/ad axis: ab/ad feels m·g·y.
        let p = LegParams::default();
        let expected = (p.thigh_mass_kg + p.shank_mass_kg) * p.gravity_m_s2 * p.hip_offset_m;
        assert!((t.gravity_nm[0] - expected).abs() < 1e-12);
    }

    #[test]
    fn gravity_torques_are_the_gradient_of_the_potential() {
        let l = leg();
        let q = [0.3, -0.7, 1.1];
        let g = l.terms(&q, &[0.0; 3]).gravity_nm;
        for i in 0..3 {
            let (mut a, mut b) = (q, q);
            a[i] += 1e-6;
            b[i] -= 1e-6;
            let fd = (l.potential_energy(&a) - l.potential_energy(&b)) / 2e-6;
            assert!((g[i] - fd).abs() < 1e-6, "joint {i}: {} vs {fd}", g[i]);
        }
    }

    #[test]
    fn the_knee_torque_at_a_horizontal_shank_is_its_weight_times_its_lever() {
        // Thigh vertical, shank horizontal (knee 90°): the knee holds m2·g·c2.
        let p = LegParams::default();
        let g = leg()
            .terms(&[0.0, 0.0, std::f64::consts::FRAC_PI_2], &[0.0; 3])
            .gravity_nm;
        let expected = p.shank_mass_kg * p.gravity_m_s2 * p.shank_com_m;
        assert!((g[2] - expected).abs() < 1e-12, "{} vs {expected}", g[2]);
    }

    #[test]
    fn the_mass_matrix_is_symmetric_positive_and_matches_the_planar_two_link_formulas() {
        let p = LegParams::default();
        let l = Leg::new(p, Side::Right);
        let q = [0.2, 0.4, 0.9];
        let m = l.mass_matrix(&q);
        for i in 0..3 {
            for j in 0..3 {
                assert!((m[i][j] - m[j][i]).abs() < 1e-15);
            }
            assert!(m[i][i] > 0.0);
        }
        let (m2, c2, l1) = (p.shank_mass_kg, p.shank_com_m, p.thigh_length_m);
        let knee = m2 * c2 * c2 + p.shank_inertia_kgm2;
        let pitch = p.thigh_mass_kg * p.thigh_com_m.powi(2)
            + p.thigh_inertia_kgm2
            + m2 * (l1 * l1 + c2 * c2 + 2.0 * l1 * c2 * q[2].cos())
            + p.shank_inertia_kgm2;
        let coupling = knee + m2 * l1 * c2 * q[2].cos();
        assert!((m[2][2] - knee).abs() < 1e-12);
        assert!((m[1][1] - pitch).abs() < 1e-12);
        // The knee folds against the pitch (shank angle = pitch − knee): negative coupling.
        assert!((m[1][2] + coupling).abs() < 1e-12);
    }

    #[test]
    fn coriolis_terms_match_the_planar_two_link_formulas() {
        // With ab/ad still, the planar two-link formulas with the knee angle negated:
        // c_pitch = h (q̇2² − 2 q̇1 q̇2), c_knee = h q̇1², h = m2 l1 c2 sin q2.
        let p = LegParams::default();
        let q = [0.0, 0.3, 0.8];
        let dq = [0.0, 2.0, -3.0];
        let c = leg().terms(&q, &dq).coriolis_nm;
        let h = p.shank_mass_kg * p.thigh_length_m * p.shank_com_m * q[2].sin();
        assert!(
            (c[1] - h * (dq[2] * dq[2] - 2.0 * dq[1] * dq[2])).abs() < 1e-7,
            "{c:?}"
        );
        assert!((c[2] - h * dq[1] * dq[1]).abs() < 1e-7, "{c:?}");
    }

    #[test]
    fn the_foot_hangs_0_4_m_below_the_hip_and_swings_back_with_pitch() {
        let l = leg();
        let f = l.foot_position_m(&[0.0; 3]);
        assert!((f[2] + 0.4).abs() < 1e-12 && (f[1] - 0.05).abs() < 1e-12);
        let f = l.foot_position_m(&[0.0, 0.5, 0.0]);
        assert!(f[0] < 0.0);
    }

    #[test]
    fn the_stand_pose_puts_the_foot_under_the_hip() {
        let f = leg().foot_position_m(&[0.0, 0.8, 1.6]);
        assert!(f[0].abs() < 1e-12, "foot {f:?}");
        assert!((f[2] + 0.4 * 0.8f64.cos()).abs() < 1e-12, "foot {f:?}");
    }

    #[test]
    fn bad_parameters_name_their_key() {
        let p = LegParams {
            shank_com_m: 0.3,
            ..LegParams::default()
        };
        assert_eq!(p.validate().unwrap_err().key, "shank_com_m");
        let p = LegParams {
            thigh_mass_kg: -1.0,
            ..LegParams::default()
        };
        assert_eq!(p.validate().unwrap_err().key, "thigh_mass_kg");
    }
}
