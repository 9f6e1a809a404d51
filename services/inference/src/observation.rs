//! The observation builder: sensor frame → scaled, clipped terms → o_t and its history.
//!
//! Everything is sized at start-up from the config; [`ObservationBuilder::build`] and the
//! history copies write into those buffers and never allocate.

use crate::config::{
    Clip, HistoryInit, HistoryOrder, PhaseWrap, PolicyConfig, TermConfig, TermGroup, TermKind,
    expand_scale, term_size,
};
use shm_types::JOINT_COUNT;
use std::ops::Range;

/// What one policy step reads from the sensors.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SensorFrame {
    /// IMU orientation, world from body, `[w, x, y, z]` (need not be normalised).
    pub quat_wxyz: [f32; 4],
    /// Gyro, body frame, rad/s.
    pub gyro_rad_s: [f32; 3],
    /// Joint positions, rad, the robot profile's joint order.
    pub q_rad: [f32; JOINT_COUNT],
    /// Joint velocities, rad/s.
    pub dq_rad_s: [f32; JOINT_COUNT],
    /// Operator command: forward m/s, sideways m/s, yaw rate rad/s.
    pub command: [f32; 3],
}

/// The observation (or a group) contains a NaN or an infinity: it is not kept in the history.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the observation contains a non-finite value")]
pub struct NonFiniteObservation;

#[derive(Debug)]
struct Term {
    kind: TermKind,
    range: Range<usize>,
    scale: Vec<f32>,
    input_clip: Option<(f32, f32)>,
    clip: Option<(f32, f32)>,
    constant: Vec<f32>,
    phase_step: f64,
    wrap: PhaseWrap,
    phase: f64,
}

#[derive(Debug)]
struct Group {
    terms: Vec<Term>,
    clip: Option<f32>,
    size: usize,
}

impl Group {
    fn compile(g: &TermGroup, rate_hz: f64) -> Group {
        let mut offset = 0;
        let terms = g
            .terms
            .iter()
            .map(|t: &TermConfig| {
                let n = term_size(t);
                let term = Term {
                    kind: t.kind,
                    range: offset..offset + n,
                    scale: expand_scale(t.scale.as_ref(), n),
                    input_clip: t.input_clip.map(Clip::bounds),
                    clip: t.clip.map(Clip::bounds),
                    constant: t.values.clone().unwrap_or_default(),
                    phase_step: t.frequency_hz.unwrap_or(0.0) / rate_hz,
                    wrap: t.wrap.unwrap_or(PhaseWrap::Modulo),
                    phase: 0.0,
                };
                offset += n;
                term
            })
            .collect();
        Group {
            terms,
            clip: g.clip,
            size: offset,
        }
    }

    fn reset(&mut self) {
        for t in &mut self.terms {
            t.phase = 0.0;
        }
    }

    /// Writes the group into `out` (exactly `size` long). Advances gait phases.
    fn write(
        &mut self,
        frame: &SensorFrame,
        last_action: &[f32; JOINT_COUNT],
        default_q: &[f32; JOINT_COUNT],
        out: &mut [f32],
    ) {
        for t in &mut self.terms {
            let dst = &mut out[t.range.clone()];
            match t.kind {
                TermKind::BaseAngVel => dst.copy_from_slice(&frame.gyro_rad_s),
                TermKind::ProjectedGravity => {
                    dst.copy_from_slice(&shm_types::projected_gravity(frame.quat_wxyz));
                }
                TermKind::JointPos => {
                    for (d, (q, q0)) in dst.iter_mut().zip(frame.q_rad.iter().zip(default_q)) {
                        *d = q - q0;
                    }
                }
                TermKind::JointVel => dst.copy_from_slice(&frame.dq_rad_s),
                TermKind::LastAction => dst.copy_from_slice(last_action),
                TermKind::Command => dst.copy_from_slice(&frame.command),
                TermKind::GaitClock => {
                    // The phase advances before sin/cos are taken (as in the LimX deploy code).
                    t.phase += t.phase_step;
                    if t.phase > 1.0 {
                        t.phase = match t.wrap {
                            PhaseWrap::Modulo => t.phase - 1.0,
                            PhaseWrap::Reset => 0.0,
                        };
                    }
                    let angle = 2.0 * std::f64::consts::PI * t.phase;
                    dst[0] = angle.sin() as f32;
                    dst[1] = angle.cos() as f32;
                }
                TermKind::Constant => dst.copy_from_slice(&t.constant),
            }
            for (i, d) in dst.iter_mut().enumerate() {
                let mut v = *d;
                if let Some((lo, hi)) = t.input_clip {
                    v = v.clamp(lo, hi);
                }
                v *= t.scale[i];
                if let Some((lo, hi)) = t.clip {
                    v = v.clamp(lo, hi);
                }
                *d = v;
            }
        }
        if let Some(c) = self.clip {
            for v in out.iter_mut() {
                *v = v.clamp(-c, c);
            }
        }
    }
}

/// Builds o_t, the extra groups and the history, into buffers sized at start-up.
#[derive(Debug)]
pub struct ObservationBuilder {
    observation: Group,
    current: Vec<f32>,
    groups: Vec<(String, Group, Vec<f32>)>,
    default_q: [f32; JOINT_COUNT],
    /// Ring of `length` slots of `obs_size`; `newest` is the slot of o_t.
    history: Vec<f32>,
    length: usize,
    newest: usize,
    started: bool,
    order: HistoryOrder,
    init: HistoryInit,
}

impl ObservationBuilder {
    /// Sizes every buffer from a validated config.
    pub fn new(config: &PolicyConfig) -> ObservationBuilder {
        let rate = config.policy.rate_hz;
        let observation = Group::compile(&config.observation, rate);
        let n = observation.size;
        let groups = config
            .groups
            .iter()
            .map(|(name, g)| {
                let g = Group::compile(g, rate);
                let buf = vec![0.0; g.size];
                (name.clone(), g, buf)
            })
            .collect();
        let mut default_q = [0.0; JOINT_COUNT];
        default_q.copy_from_slice(&config.robot.default_joint_pos_rad);
        let length = config.history.length;
        ObservationBuilder {
            observation,
            current: vec![0.0; n],
            groups,
            default_q,
            history: vec![0.0; n * length],
            length,
            newest: 0,
            started: false,
            order: config.history.order,
            init: config.history.init,
        }
    }

    /// Starts a new episode: the next observation initialises the history and gait phases
    /// start again from 0.
    pub fn reset(&mut self) {
        self.started = false;
        self.newest = 0;
        self.observation.reset();
        for (_, g, _) in &mut self.groups {
            g.reset();
        }
    }

    /// Builds o_t and every group from `frame` and the previous action, and pushes o_t into
    /// the history. A non-finite o_t or group is refused and the history is left untouched.
    pub fn build(
        &mut self,
        frame: &SensorFrame,
        last_action: &[f32; JOINT_COUNT],
    ) -> Result<(), NonFiniteObservation> {
        self.observation
            .write(frame, last_action, &self.default_q, &mut self.current);
        let mut finite = self.current.iter().all(|v| v.is_finite());
        for (_, g, buf) in &mut self.groups {
            g.write(frame, last_action, &self.default_q, buf);
            finite &= buf.iter().all(|v| v.is_finite());
        }
        if !finite {
            return Err(NonFiniteObservation);
        }
        let n = self.current.len();
        if !self.started {
            match self.init {
                HistoryInit::FirstObservation => {
                    for slot in self.history.chunks_exact_mut(n) {
                        slot.copy_from_slice(&self.current);
                    }
                }
                HistoryInit::Zeros => self.history.fill(0.0),
            }
            self.newest = 0;
            self.started = true;
        } else {
            self.newest = (self.newest + 1) % self.length;
        }
        let slot = self.newest * n;
        self.history[slot..slot + n].copy_from_slice(&self.current);
        Ok(())
    }

    /// o_t as last built.
    pub fn observation(&self) -> &[f32] {
        &self.current
    }

    /// An extra group as last built, by name.
    pub fn group(&self, name: &str) -> Option<&[f32]> {
        self.groups
            .iter()
            .find(|(n, _, _)| n == name)
            .map(|(_, _, b)| b.as_slice())
    }

    /// Index of a group, for [`ObservationBuilder::group_at`].
    pub fn group_index(&self, name: &str) -> Option<usize> {
        self.groups.iter().position(|(n, _, _)| n == name)
    }

    /// A group by index.
    pub fn group_at(&self, index: usize) -> &[f32] {
        &self.groups[index].2
    }

    /// Size of o_t.
    pub fn observation_size(&self) -> usize {
        self.current.len()
    }

    /// Size of the whole history.
    pub fn history_size(&self) -> usize {
        self.history.len()
    }

    /// Copies the history into `out` (exactly `length · obs_size` long) in the configured
    /// order. Before the first observation of an episode it writes zeros.
    pub fn write_history(&self, out: &mut [f32]) {
        let n = self.current.len();
        if !self.started {
            out.fill(0.0);
            return;
        }
        for k in 0..self.length {
            // k-th oldest (oldest first) or k-th newest (newest first).
            let age = match self.order {
                HistoryOrder::OldestFirst => self.length - 1 - k,
                HistoryOrder::NewestFirst => k,
            };
            let slot = (self.newest + self.length - age) % self.length;
            out[k * n..(k + 1) * n].copy_from_slice(&self.history[slot * n..(slot + 1) * n]);
        }
    }

    /// Term layout of o_t: kind and element range, in order.
    pub fn observation_layout(&self) -> Vec<(TermKind, Range<usize>)> {
        self.observation
            .terms
            .iter()
            .map(|t| (t.kind, t.range.clone()))
            .collect()
    }

    /// Term layout of a group.
    pub fn group_layout(&self, name: &str) -> Option<Vec<(TermKind, Range<usize>)>> {
        self.groups
            .iter()
            .find(|(n, _, _)| n == name)
            .map(|(_, g, _)| g.terms.iter().map(|t| (t.kind, t.range.clone())).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = r#"
[policy]
name = "t"
rate_hz = 50.0
[robot]
default_joint_pos_rad = [0.1, 0.2, 0.3, -0.1, -0.2, -0.3]
[observation]
clip = 10.0
[[observation.terms]]
kind = "base_ang_vel"
scale = 0.25
[[observation.terms]]
kind = "projected_gravity"
[[observation.terms]]
kind = "joint_pos"
scale = 2.0
[[observation.terms]]
kind = "joint_vel"
scale = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
[[observation.terms]]
kind = "last_action"
[[observation.terms]]
kind = "command"
scale = [2.0, 2.0, 0.25]
input_clip = 1.0
[[observation.terms]]
kind = "gait_clock"
frequency_hz = 2.0
[[observation.terms]]
kind = "constant"
values = [7.0, 8.0]
clip = [7.5, 9.0]
[history]
length = 3
order = "oldest_first"
init = "first_observation"
[[models]]
name = "actor"
file = "x.onnx"
[[models.inputs]]
name = "obs"
parts = ["history"]
[[models.outputs]]
name = "a"
size = 6
[action]
source = "actor.a"
scale = 0.25
clip = 100.0
"#;

    fn builder(text: &str) -> ObservationBuilder {
        let c = PolicyConfig::from_toml(text).unwrap();
        c.validate().unwrap();
        ObservationBuilder::new(&c)
    }

    fn frame(k: f32) -> SensorFrame {
        SensorFrame {
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            gyro_rad_s: [k, 2.0 * k, -k],
            q_rad: [k; 6],
            dq_rad_s: [0.01 * k; 6],
            command: [3.0, -0.5, 1.0],
        }
    }

    #[test]
    fn every_term_lands_in_its_slot_scaled_and_clipped() {
        let mut b = builder(BASE);
        let last = [0.5, -0.5, 1.0, -1.0, 2.0, -2.0];
        b.build(&frame(1.0), &last).unwrap();
        let o = b.observation();
        assert_eq!(o.len(), 3 + 3 + 6 + 6 + 6 + 3 + 2 + 2);
        assert_eq!(&o[0..3], &[0.25, 0.5, -0.25]);
        assert_eq!(&o[3..6], &[0.0, 0.0, -1.0]);
        let jp: Vec<f32> = [0.1f32, 0.2, 0.3, -0.1, -0.2, -0.3]
            .iter()
            .map(|d| (1.0 - d) * 2.0)
            .collect();
        for (a, e) in o[6..12].iter().zip(&jp) {
            assert!((a - e).abs() < 1e-6, "{a} {e}");
        }
        for (i, v) in o[12..18].iter().enumerate() {
            assert!((v - 0.01 * (i + 1) as f32).abs() < 1e-6);
        }
        assert_eq!(&o[18..24], &last);
        // vx 3 is clipped to 1 before the ×2 scale; the group clip (10) does not bind.
        assert_eq!(&o[24..27], &[2.0, -1.0, 0.25]);
        let phase = 2.0f64 / 50.0;
        assert!((o[27] as f64 - (2.0 * std::f64::consts::PI * phase).sin()).abs() < 1e-6);
        assert!((o[28] as f64 - (2.0 * std::f64::consts::PI * phase).cos()).abs() < 1e-6);
        // Constant [7, 8] with a term clip of [7.5, 9].
        assert_eq!(&o[29..31], &[7.5, 8.0]);
        let layout = b.observation_layout();
        assert_eq!(layout[6], (TermKind::GaitClock, 27..29));
    }

    #[test]
    fn the_group_clip_bounds_every_element() {
        let mut b = builder(BASE);
        let mut f = frame(1.0);
        f.gyro_rad_s = [100.0, -100.0, 1.0];
        b.build(&f, &[0.0; 6]).unwrap();
        assert_eq!(&b.observation()[0..3], &[10.0, -10.0, 0.25]);
    }

    #[test]
    fn history_is_initialised_with_the_first_observation_then_rolls_oldest_first() {
        let mut b = builder(BASE);
        let n = b.observation_size();
        let mut h = vec![0.0; b.history_size()];
        b.build(&frame(1.0), &[0.0; 6]).unwrap();
        b.write_history(&mut h);
        for k in 0..3 {
            assert_eq!(h[k * n], 0.25, "slot {k} holds the first observation");
        }
        b.build(&frame(2.0), &[0.0; 6]).unwrap();
        b.build(&frame(3.0), &[0.0; 6]).unwrap();
        b.build(&frame(4.0), &[0.0; 6]).unwrap();
        b.write_history(&mut h);
        let gyro0: Vec<f32> = (0..3).map(|k| h[k * n]).collect();
        assert_eq!(
            gyro0,
            vec![0.5, 0.75, 1.0],
            "oldest first: o_{{t-2}}, o_{{t-1}}, o_t"
        );
    }

    #[test]
    fn newest_first_with_zero_init_reverses_and_zero_fills() {
        let text = BASE
            .replace("order = \"oldest_first\"", "order = \"newest_first\"")
            .replace("init = \"first_observation\"", "init = \"zeros\"");
        let mut b = builder(&text);
        let n = b.observation_size();
        let mut h = vec![1.0; b.history_size()];
        b.build(&frame(1.0), &[0.0; 6]).unwrap();
        b.build(&frame(2.0), &[0.0; 6]).unwrap();
        b.write_history(&mut h);
        assert_eq!(h[0], 0.5, "o_t first");
        assert_eq!(h[n], 0.25, "then o_(t-1)");
        assert!(
            h[2 * n..].iter().all(|v| *v == 0.0),
            "the unfilled slot is zero"
        );
    }

    #[test]
    fn the_gait_clock_wraps_by_modulo_or_by_reset() {
        let clock = |wrap: &str, steps: usize| {
            let text = BASE.replace(
                "frequency_hz = 2.0",
                &format!("frequency_hz = 15.0\nwrap = \"{wrap}\""),
            );
            let mut b = builder(&text);
            for _ in 0..steps {
                b.build(&frame(1.0), &[0.0; 6]).unwrap();
            }
            let o = b.observation();
            (o[27] as f64, o[28] as f64)
        };
        // Step 0.3: phases 0.3, 0.6, 0.9, then 1.2 → 0.2 (modulo) or 0 (reset).
        let two_pi = 2.0 * std::f64::consts::PI;
        let (s, c) = clock("modulo", 4);
        assert!((s - (two_pi * 0.2).sin()).abs() < 1e-5, "{s}");
        assert!((c - (two_pi * 0.2).cos()).abs() < 1e-5, "{c}");
        let (s, c) = clock("reset", 4);
        assert!(s.abs() < 1e-6 && (c - 1.0).abs() < 1e-6, "{s} {c}");
        let (s, _) = clock("reset", 5);
        assert!(
            (s - (two_pi * 0.3).sin()).abs() < 1e-5,
            "after a reset it advances again"
        );
    }

    #[test]
    fn reset_restarts_the_history_and_the_gait_phase() {
        let mut b = builder(BASE);
        let n = b.observation_size();
        b.build(&frame(1.0), &[0.0; 6]).unwrap();
        b.build(&frame(2.0), &[0.0; 6]).unwrap();
        let first_clock = {
            let mut c = builder(BASE);
            c.build(&frame(1.0), &[0.0; 6]).unwrap();
            c.observation()[27]
        };
        b.reset();
        b.build(&frame(3.0), &[0.0; 6]).unwrap();
        assert_eq!(b.observation()[27], first_clock);
        let mut h = vec![0.0; b.history_size()];
        b.write_history(&mut h);
        assert!((0..3).all(|k| h[k * n] == 0.75));
    }

    #[test]
    fn a_non_finite_observation_is_refused_and_not_kept() {
        let mut b = builder(BASE);
        let n = b.observation_size();
        b.build(&frame(1.0), &[0.0; 6]).unwrap();
        let mut f = frame(2.0);
        f.dq_rad_s[3] = f32::NAN;
        assert_eq!(b.build(&f, &[0.0; 6]), Err(NonFiniteObservation));
        let mut f = frame(2.0);
        f.quat_wxyz = [0.0; 4];
        assert_eq!(b.build(&f, &[0.0; 6]), Err(NonFiniteObservation));
        let mut h = vec![0.0; b.history_size()];
        b.write_history(&mut h);
        assert!(
            (0..3).all(|k| h[k * n] == 0.25),
            "the history still holds only o_0"
        );
    }
}
