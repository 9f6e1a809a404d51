//! The Agile-PF MJCF (`models/agile_pf.xml`, compiled in) loaded into MuJoCo, with the
//! handful of named things the simulator touches looked up once: the six joints in the
//! project's order, their motors, the IMU sensors, the base and the hoist.

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::{MjData, MjModel, MjSpec};

use crate::JOINT_COUNT;

/// The committed model, as text.
pub const AGILE_PF_XML: &str = include_str!("../models/agile_pf.xml");
/// Where it lives in the repository (for messages).
pub const AGILE_PF_PATH: &str = "tools/sim_mujoco/models/agile_pf.xml";

/// Loading a model or finding what the simulator needs in it failed.
#[derive(Debug, thiserror::Error)]
pub enum ModelLoadError {
    /// MuJoCo rejected the file.
    #[error("MuJoCo cannot load {path}: {message}")]
    Parse {
        /// File (or a name for a string).
        path: String,
        /// MuJoCo's message.
        message: String,
    },
    /// A name the simulator needs is not in the model.
    #[error("{path}: no {kind} named `{name}`")]
    Missing {
        /// File.
        path: String,
        /// `joint`, `actuator`, `sensor`, `body`, `equality`.
        kind: &'static str,
        /// Name looked for.
        name: String,
    },
    /// Something in the model has the wrong shape.
    #[error("{path}: {what}")]
    Shape {
        /// File.
        path: String,
        /// What is wrong.
        what: String,
    },
}

/// What the IMU site's sensors read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuReading {
    /// Angular velocity in the sensor (body) frame, rad/s.
    pub gyro_radps: [f64; 3],
    /// Specific force in the sensor frame (+g up at rest), m/s².
    pub accel_mps2: [f64; 3],
    /// Orientation of the sensor frame in the world, w x y z.
    pub quat_wxyz: [f64; 4],
}

/// The robot in MuJoCo.
#[derive(Debug)]
pub struct MjRobot {
    data: MjData<Box<MjModel>>,
    qpos_adr: [usize; JOINT_COUNT],
    dof_adr: [usize; JOINT_COUNT],
    actuator: [usize; JOINT_COUNT],
    /// Each motor's `gear`: MuJoCo's force is `gear · ctrl`, so `ctrl = τ / gear`.
    gear: [f64; JOINT_COUNT],
    gyro_adr: usize,
    accel_adr: usize,
    quat_adr: usize,
    /// `Some((qpos address, dof address))` of the base's free joint.
    free: Option<(usize, usize)>,
    hoist: Option<(usize, usize)>,
}

/// The names of what the simulator drives and reads in an MJCF, in the project's joint order.
#[derive(Debug, Clone, PartialEq, Eq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelNames {
    /// Hinge joints, the robot profile's joint order.
    pub joints: [String; JOINT_COUNT],
    /// Their torque motors, same order.
    pub actuators: [String; JOINT_COUNT],
    /// 3-axis gyro sensor on the IMU site.
    pub gyro: String,
    /// 3-axis accelerometer sensor on the IMU site.
    pub accelerometer: String,
    /// `framequat` sensor of the IMU site.
    pub orientation: String,
}

impl Default for ModelNames {
    /// The names in `models/agile_pf.xml`.
    fn default() -> Self {
        ModelNames {
            joints: robots::agile_pf_joint_names().map(str::to_owned),
            actuators: robots::agile_pf_joint_names().map(str::to_owned),
            gyro: "imu_gyro".to_owned(),
            accelerometer: "imu_accel".to_owned(),
            orientation: "imu_quat".to_owned(),
        }
    }
}

/// Name of the hoist weld and of its mocap anchor body.
pub const HOIST_WELD: &str = "hoist";
/// See [`HOIST_WELD`].
pub const HOIST_ANCHOR: &str = "hoist_anchor";

/// The id of the `kind` object `name` of type `obj` in `model` (`path` names it in the error).
fn model_id(
    model: &MjModel,
    path: &str,
    kind: &'static str,
    obj: MjtObjBase,
    name: &str,
) -> Result<usize, ModelLoadError> {
    model
        .name_to_id(obj, name)
        .ok_or_else(|| ModelLoadError::Missing {
            path: path.to_owned(),
            kind,
            name: name.to_owned(),
        })
}

/// Where each joint of the project's order lives in a model: its `qpos` and `dof` addresses,
/// its actuator and the actuator's gear.
struct JointIds {
    qpos_adr: [usize; JOINT_COUNT],
    dof_adr: [usize; JOINT_COUNT],
    actuator: [usize; JOINT_COUNT],
    gear: [f64; JOINT_COUNT],
}

impl JointIds {
    /// The joints and actuators `names` gives, each joint a hinge, each gear finite and
    /// non-zero.
    fn find(model: &MjModel, path: &str, names: &ModelNames) -> Result<Self, ModelLoadError> {
        let id = |kind: &'static str, obj: MjtObjBase, name: &str| {
            model_id(model, path, kind, obj, name)
        };
        let mut qpos_adr = [0; JOINT_COUNT];
        let mut dof_adr = [0; JOINT_COUNT];
        let mut actuator = [0; JOINT_COUNT];
        let mut gear = [1.0; JOINT_COUNT];
        for i in 0..JOINT_COUNT {
            let name = &names.joints[i];
            let j = id("joint", MjtObjBase::mjOBJ_JOINT, name)?;
            if model.jnt_type()[j] != MjtJoint::mjJNT_HINGE {
                return Err(ModelLoadError::Shape {
                    path: path.to_owned(),
                    what: format!("joint `{name}` must be a hinge"),
                });
            }
            qpos_adr[i] = model.jnt_qposadr()[j] as usize;
            dof_adr[i] = model.jnt_dofadr()[j] as usize;
            actuator[i] = id("actuator", MjtObjBase::mjOBJ_ACTUATOR, &names.actuators[i])?;
            gear[i] = model.actuator_gear()[actuator[i]][0];
            if !(gear[i].is_finite() && gear[i] != 0.0) {
                return Err(ModelLoadError::Shape {
                    path: path.to_owned(),
                    what: format!(
                        "actuator `{}` has gear {}: must be finite and non-zero",
                        names.actuators[i], gear[i]
                    ),
                });
            }
        }
        Ok(JointIds {
            qpos_adr,
            dof_adr,
            actuator,
            gear,
        })
    }
}

/// The address of sensor `name` in the sensor data, refused unless it has `dim` values.
fn sensor_adr(model: &MjModel, path: &str, name: &str, dim: i32) -> Result<usize, ModelLoadError> {
    let s = model_id(model, path, "sensor", MjtObjBase::mjOBJ_SENSOR, name)?;
    if model.sensor_dim()[s] != dim {
        return Err(ModelLoadError::Shape {
            path: path.to_owned(),
            what: format!("sensor `{name}` must have {dim} values"),
        });
    }
    Ok(model.sensor_adr()[s] as usize)
}

/// The hoist's weld and its anchor's mocap index, when the model has both ([`HOIST_WELD`],
/// [`HOIST_ANCHOR`]); the anchor must be a mocap body.
fn hoist_ids(model: &MjModel, path: &str) -> Result<Option<(usize, usize)>, ModelLoadError> {
    match (
        model.name_to_id(MjtObjBase::mjOBJ_EQUALITY, HOIST_WELD),
        model.name_to_id(MjtObjBase::mjOBJ_BODY, HOIST_ANCHOR),
    ) {
        (Some(eq), Some(body)) => {
            let m = model.body_mocapid()[body];
            if m < 0 {
                return Err(ModelLoadError::Shape {
                    path: path.to_owned(),
                    what: format!("body `{HOIST_ANCHOR}` must be a mocap body"),
                });
            }
            Ok(Some((eq, m as usize)))
        }
        _ => Ok(None),
    }
}

impl MjRobot {
    /// The committed Agile-PF model.
    pub fn agile_pf() -> Result<MjRobot, ModelLoadError> {
        MjRobot::from_xml_str(AGILE_PF_XML, AGILE_PF_PATH)
    }

    /// A model from MJCF text (`path` names it in errors) with the default names.
    pub fn from_xml_str(xml: &str, path: &str) -> Result<MjRobot, ModelLoadError> {
        let model = MjModel::from_xml_string(xml).map_err(|e| ModelLoadError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        MjRobot::from_model(Box::new(model), path, &ModelNames::default())
    }

    /// A model from an MJCF file (meshes resolve relative to it), driven through `names`.
    /// A floating model without a [`HOIST_WELD`] gets one: a mocap body [`HOIST_ANCHOR`] at
    /// the base's start pose and a weld from it to the free joint's body, added through
    /// MuJoCo's model editing (the file is not changed), active at start.
    pub fn from_xml_file(
        path: &std::path::Path,
        names: &ModelNames,
    ) -> Result<MjRobot, ModelLoadError> {
        let name = path.display().to_string();
        let parse = |e: &dyn std::fmt::Display| ModelLoadError::Parse {
            path: name.clone(),
            message: e.to_string(),
        };
        let model = MjModel::from_xml(path).map_err(|e| parse(&e))?;
        let free_body = (0..model.ffi().njnt as usize)
            .find(|&j| model.jnt_type()[j] == MjtJoint::mjJNT_FREE)
            .map(|j| model.jnt_bodyid()[j] as usize);
        let has_hoist = model
            .name_to_id(MjtObjBase::mjOBJ_EQUALITY, HOIST_WELD)
            .is_some();
        let model = match free_body {
            Some(body) if !has_hoist => {
                let base = model
                    .id_to_name(MjtObjBase::mjOBJ_BODY, body)
                    .filter(|n| !n.is_empty())
                    .ok_or_else(|| ModelLoadError::Shape {
                        path: name.clone(),
                        what: "the body with the free joint needs a name (for the hoist weld)"
                            .to_owned(),
                    })?
                    .to_owned();
                let pos = model.body_pos()[body];
                let mut spec = MjSpec::from_xml(path).map_err(|e| parse(&e))?;
                spec.world_body_mut()
                    .add_body()
                    .with_name(HOIST_ANCHOR)
                    .with_mocap(true)
                    .with_pos(pos);
                // Weld data: anchor (3), relative position (3), relative quaternion (4),
                // torque scale: the base held exactly at the anchor.
                let mut data = [0.0; 12];
                data[6] = 1.0;
                data[10] = 1.0;
                spec.add_equality()
                    .with_name(HOIST_WELD)
                    .with_type(MjtEq::mjEQ_WELD)
                    .with_objtype(MjtObjBase::mjOBJ_BODY)
                    .with_name1(HOIST_ANCHOR)
                    .with_name2(&base)
                    .with_data(data)
                    .with_solref([0.005, 1.0]);
                spec.compile().map_err(|e| parse(&e))?
            }
            _ => model,
        };
        MjRobot::from_model(Box::new(model), &name, names)
    }

    /// The robot of a loaded `model` (`path` names it in errors): its joints, actuators and
    /// sensors found through `names`, the free joint and the hoist when there, the state
    /// computed once.
    fn from_model(
        model: Box<MjModel>,
        path: &str,
        names: &ModelNames,
    ) -> Result<MjRobot, ModelLoadError> {
        let joints = JointIds::find(&model, path, names)?;
        let sensor = |name: &str, dim: i32| sensor_adr(&model, path, name, dim);
        let gyro_adr = sensor(&names.gyro, 3)?;
        let accel_adr = sensor(&names.accelerometer, 3)?;
        let quat_adr = sensor(&names.orientation, 4)?;
        let free = (0..model.ffi().njnt as usize)
            .find(|&j| model.jnt_type()[j] == MjtJoint::mjJNT_FREE)
            .map(|j| {
                (
                    model.jnt_qposadr()[j] as usize,
                    model.jnt_dofadr()[j] as usize,
                )
            });
        let hoist = hoist_ids(&model, path)?;
        let mut data = MjData::new(model);
        data.forward();
        Ok(MjRobot {
            data,
            qpos_adr: joints.qpos_adr,
            dof_adr: joints.dof_adr,
            actuator: joints.actuator,
            gear: joints.gear,
            gyro_adr,
            accel_adr,
            quat_adr,
            free,
            hoist,
        })
    }

    /// The MuJoCo model.
    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// The MuJoCo data (for tests and diagnostics).
    pub fn data(&self) -> &MjData<Box<MjModel>> {
        &self.data
    }

    /// The integration step, s.
    pub fn timestep_s(&self) -> f64 {
        self.model().opt().timestep
    }

    /// Simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.data.ffi().time
    }

    /// Whether the base is free (the model has a free joint).
    pub fn is_floating(&self) -> bool {
        self.free.is_some()
    }

    /// Joint positions in the project's order, rad.
    pub fn joint_q(&self) -> [f64; JOINT_COUNT] {
        let q = self.data.qpos();
        self.qpos_adr.map(|a| q[a])
    }

    /// Joint velocities in the project's order, rad/s.
    pub fn joint_dq(&self) -> [f64; JOINT_COUNT] {
        let v = self.data.qvel();
        self.dof_adr.map(|a| v[a])
    }

    /// Base position (world), m; the model's body `base` frame.
    pub fn base_position_m(&self) -> [f64; 3] {
        match self.free {
            Some((q, _)) => {
                let p = self.data.qpos();
                [p[q], p[q + 1], p[q + 2]]
            }
            None => [0.0; 3],
        }
    }

    /// Base linear velocity in the world frame, m/s (zero for a fixed base).
    pub fn base_velocity_mps(&self) -> [f64; 3] {
        match self.free {
            Some((_, d)) => {
                let v = self.data.qvel();
                [v[d], v[d + 1], v[d + 2]]
            }
            None => [0.0; 3],
        }
    }

    /// What the IMU sensors read after the last step.
    pub fn imu(&self) -> ImuReading {
        let s = self.data.sensordata();
        let v3 = |a: usize| [s[a], s[a + 1], s[a + 2]];
        let q = self.quat_adr;
        ImuReading {
            gyro_radps: v3(self.gyro_adr),
            accel_mps2: v3(self.accel_adr),
            quat_wxyz: [s[q], s[q + 1], s[q + 2], s[q + 3]],
        }
    }

    /// Puts the robot at rest: base frame at `base_m` upright (ignored for a fixed base),
    /// joints at `q_rad`; the hoist anchor (if any) moves to the base.
    pub fn place(&mut self, base_m: [f64; 3], q_rad: &[f64; JOINT_COUNT]) {
        let qpos_adr = self.qpos_adr;
        {
            let qpos = self.data.qpos_mut();
            if let Some((a, _)) = self.free {
                qpos[a..a + 3].copy_from_slice(&base_m);
                qpos[a + 3..a + 7].copy_from_slice(&[1.0, 0.0, 0.0, 0.0]);
            }
            for (i, &a) in qpos_adr.iter().enumerate() {
                qpos[a] = q_rad[i];
            }
        }
        self.data.qvel_mut().fill(0.0);
        if let Some((_, m)) = self.hoist {
            self.data.mocap_pos_mut()[m] = base_m;
            self.data.mocap_quat_mut()[m] = [1.0, 0.0, 0.0, 0.0];
        }
        self.data.forward();
    }

    /// Engages or releases the hoist; `false` if the model has none.
    pub fn set_hoist(&mut self, engaged: bool) -> bool {
        match self.hoist {
            Some((eq, _)) => {
                self.data.eq_active_mut()[eq] = engaged;
                true
            }
            None => false,
        }
    }

    /// Whether the hoist holds the base.
    pub fn hoist_engaged(&self) -> bool {
        self.hoist.is_some_and(|(eq, _)| self.data.eq_active()[eq])
    }

    /// A velocity kick: adds `dv_mps` (world frame) to the base's linear velocity.
    pub fn kick(&mut self, dv_mps: [f64; 3]) -> bool {
        match self.free {
            Some((_, d)) => {
                let v = self.data.qvel_mut();
                for k in 0..3 {
                    v[d + k] += dv_mps[k];
                }
                true
            }
            None => false,
        }
    }

    /// One integration step with motor torques `tau_nm` (project order) held over it: the
    /// joint torques themselves (each motor's control is `τ / gear`, so a model whose motors
    /// carry a torque gain as `gear`, as `apf gap export` writes one, still gets the torque the
    /// actuator model computed, its gain applied there once).
    pub fn step(&mut self, tau_nm: &[f64; JOINT_COUNT]) {
        let (act, gear) = (self.actuator, self.gear);
        let ctrl = self.data.ctrl_mut();
        for (i, &a) in act.iter().enumerate() {
            ctrl[a] = tau_nm[i] / gear[i];
        }
        self.data.step();
    }

    /// Sets the joints' angles and speeds (the base and everything else stay), as a replay
    /// does at the start of each block.
    pub fn set_joint_state(&mut self, q_rad: &[f64; JOINT_COUNT], dq_rad_s: &[f64; JOINT_COUNT]) {
        let (qa, da) = (self.qpos_adr, self.dof_adr);
        for (i, &a) in qa.iter().enumerate() {
            self.data.qpos_mut()[a] = q_rad[i];
        }
        for (i, &a) in da.iter().enumerate() {
            self.data.qvel_mut()[a] = dq_rad_s[i];
        }
        self.data.forward();
    }

    /// Each joint's motor `gear` (project order).
    pub fn gears(&self) -> [f64; JOINT_COUNT] {
        self.gear
    }

    /// Per joint, the model's armature (kg·m²), damping (N·m·s/rad) and friction loss (N·m):
    /// what MuJoCo applies itself.
    pub fn joint_dynamics(&self) -> [[f64; 3]; JOINT_COUNT] {
        let m = self.model();
        self.dof_adr.map(|d| {
            [
                m.dof_armature()[d],
                m.dof_damping()[d],
                m.dof_frictionloss()[d],
            ]
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::actuator::Actuators;
    use sim::joint::ActuatorCommand;

    const STAND: [f64; JOINT_COUNT] = [0.0, 0.8, 1.6, 0.0, 0.8, 1.6];

    fn body(m: &MjModel, name: &str) -> usize {
        m.name_to_id(MjtObjBase::mjOBJ_BODY, name).unwrap()
    }

    fn norm(v: [f64; 3]) -> f64 {
        (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
    }

    #[test]
    fn the_model_loads_with_the_papers_mass_and_six_joints() {
        let r = MjRobot::agile_pf().unwrap();
        let m = r.model();
        assert_eq!((m.ffi().nq, m.ffi().nv, m.ffi().nu), (13, 12, 6));
        assert!(r.is_floating());
        let total: f64 = m.body_mass().iter().sum();
        assert!((total - 13.0).abs() < 0.05, "total mass {total} kg");
        // Paper: about 1 kg of linkage (thighs and shanks) in all.
        let links: f64 = ["l_thigh", "l_shank", "r_thigh", "r_shank"]
            .iter()
            .map(|b| m.body_mass()[body(m, b)])
            .sum();
        assert!((links - 1.0).abs() < 0.1, "linkage {links} kg");
    }

    #[test]
    fn thigh_and_shank_are_0_2_m() {
        let r = MjRobot::agile_pf().unwrap();
        let m = r.model();
        for side in ["l", "r"] {
            // Knee axis from the hip pitch axis: the shank body's offset in the thigh.
            let thigh = norm(m.body_pos()[body(m, &format!("{side}_shank"))]);
            let foot = m
                .name_to_id(MjtObjBase::mjOBJ_GEOM, &format!("{side}_foot"))
                .unwrap();
            assert_eq!(
                m.geom_bodyid()[foot] as usize,
                body(m, &format!("{side}_shank"))
            );
            let shank = norm(m.geom_pos()[foot]);
            assert!((thigh - 0.2).abs() < 1e-9, "{side} thigh {thigh}");
            assert!((shank - 0.2).abs() < 1e-9, "{side} shank {shank}");
        }
    }

    #[test]
    fn joint_ranges_are_the_papers() {
        let r = MjRobot::agile_pf().unwrap();
        let m = r.model();
        let deg = |a: f64, b: f64| [a.to_radians(), b.to_radians()];
        let expected = [deg(-30.0, 30.0), deg(-122.0, 122.0), deg(0.0, 146.0)];
        for (i, name) in robots::agile_pf_joint_names().iter().enumerate() {
            let j = m.name_to_id(MjtObjBase::mjOBJ_JOINT, name).unwrap();
            assert!(m.jnt_limited()[j], "{name} unlimited");
            let got = m.jnt_range()[j];
            let want = expected[i % 3];
            assert!(
                (got[0] - want[0]).abs() < 1e-9 && (got[1] - want[1]).abs() < 1e-9,
                "{name}: {got:?} vs {want:?}"
            );
        }
    }

    #[test]
    fn joint_dynamics_match_the_gantry_simulators_actuator_parameters() {
        let r = MjRobot::agile_pf().unwrap();
        let m = r.model();
        let a = sim::config::SimConfig::shipped().actuator;
        for &d in &r.dof_adr {
            assert!((m.dof_armature()[d] - a.armature_kgm2).abs() < 1e-12);
            assert!((m.dof_damping()[d] - a.damping_nms_per_rad).abs() < 1e-12);
            assert!((m.dof_frictionloss()[d] - a.friction_nm).abs() < 1e-12);
        }
    }

    /// Top of the base box above the lowest point of the feet, m.
    fn height_m(r: &MjRobot) -> f64 {
        let m = r.model();
        let d = r.data();
        let gid = |n: &str| m.name_to_id(MjtObjBase::mjOBJ_GEOM, n).unwrap();
        let b = gid("base_box");
        let top = d.geom_xpos()[b][2] + m.geom_size()[b][2];
        let feet =
            ["l_foot", "r_foot"].map(|f| d.geom_xpos()[gid(f)][2] - m.geom_size()[gid(f)][0]);
        top - feet[0].min(feet[1])
    }

    #[test]
    fn standing_height_is_0_53_m_and_0_65_m_with_the_legs_extended() {
        let mut r = MjRobot::agile_pf().unwrap();
        r.place([0.0, 0.0, 1.0], &STAND);
        let h = height_m(&r);
        assert!((h - 0.53).abs() < 0.005, "standing height {h}");
        // The stand pose puts each foot straight under its hip.
        let f = r.data().site_xpos()[r
            .model()
            .name_to_id(MjtObjBase::mjOBJ_SITE, "l_foot")
            .unwrap()];
        assert!(f[0].abs() < 1e-9, "foot x {}", f[0]);
        r.place([0.0, 0.0, 1.0], &[0.0; JOINT_COUNT]);
        let h = height_m(&r);
        assert!((h - 0.65).abs() < 0.005, "extended height {h}");
    }

    fn hold_stand(r: &mut MjRobot, seconds: f64) -> f64 {
        let params = sim::config::SimConfig::shipped().actuator;
        let mut act = Actuators::uniform(params, r.timestep_s()).unwrap();
        let cmd = STAND.map(|q| ActuatorCommand::pd(q, 30.0, 1.5));
        let steps = (seconds / r.timestep_s()).round() as usize;
        for _ in 0..steps {
            let tau = act.torques(&cmd, &r.joint_q(), &r.joint_dq());
            r.step(&tau);
        }
        let q = r.joint_q();
        (0..JOINT_COUNT)
            .map(|i| (q[i] - STAND[i]).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn with_the_base_fixed_the_papers_pd_holds_the_stand_pose() {
        // The same model without the free joint and the hoist: the base is welded to the world.
        let xml = AGILE_PF_XML
            .replace(r#"<freejoint name="root"/>"#, "")
            .replace(
                r#"<body name="base" pos="0 0 0.30">"#,
                r#"<body name="base" pos="0 0 1.0">"#,
            );
        let start = xml.find("<equality>").unwrap();
        let end = xml.find("</equality>").unwrap() + "</equality>".len();
        let xml = format!("{}{}", &xml[..start], &xml[end..]);
        let xml = {
            let s = xml.find("<keyframe>").unwrap();
            let e = xml.find("</keyframe>").unwrap() + "</keyframe>".len();
            format!("{}{}", &xml[..s], &xml[e..])
        };
        let mut r = MjRobot::from_xml_str(&xml, "agile_pf.xml without freejoint").unwrap();
        assert!(!r.is_floating());
        r.place([0.0; 3], &[0.0; JOINT_COUNT]);
        let err = hold_stand(&mut r, 2.0);
        assert!(err < 0.05, "largest joint error after 2 s: {err} rad");
        let dq = r.joint_dq();
        assert!(dq.iter().all(|v| v.abs() < 0.01), "still moving: {dq:?}");
        // What is left is the static droop: the PD torque balances gravity (MuJoCo's bias
        // force at rest), to within the joints' friction loss.
        let q = r.joint_q();
        let bias = r.data().qfrc_bias();
        let friction = sim::config::SimConfig::shipped().actuator.friction_nm;
        for i in 0..JOINT_COUNT {
            let pd = 30.0 * (STAND[i] - q[i]);
            let g = bias[r.dof_adr[i]];
            assert!(
                (pd - g).abs() <= friction + 1e-3,
                "joint {i}: PD {pd} N·m vs gravity {g} N·m"
            );
        }
    }

    #[test]
    fn on_the_hoist_the_robot_stands_and_the_imu_reads_gravity() {
        let mut r = MjRobot::agile_pf().unwrap();
        r.place([0.0, 0.0, 0.296], &STAND);
        assert!(r.hoist_engaged());
        let err = hold_stand(&mut r, 2.0);
        assert!(err < 0.03, "largest joint error after 2 s: {err} rad");
        let p = r.base_position_m();
        assert!((p[2] - 0.296).abs() < 0.01, "base at {p:?}");
        let imu = r.imu();
        assert!((imu.accel_mps2[2] - 9.81).abs() < 0.05, "{imu:?}");
        assert!(imu.accel_mps2[0].abs() < 0.05 && imu.accel_mps2[1].abs() < 0.05);
        assert!((imu.quat_wxyz[0] - 1.0).abs() < 1e-3, "{imu:?}");
        assert!(imu.gyro_radps.iter().all(|w| w.abs() < 0.01));
    }

    /// The LimX TRON1 model from `../shared` (not ours, never committed), if present.
    fn tron1_xml() -> Option<std::path::PathBuf> {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(
            "../../../shared/assets/limx-pf-tron1/limxdynamics-robot-description/PF_TRON1A/xml/robot_nobasemesh.xml",
        );
        if p.exists() {
            Some(p)
        } else {
            eprintln!("skipped: {} not found", p.display());
            None
        }
    }

    #[test]
    fn another_robots_mjcf_loads_through_a_name_map_and_gets_a_hoist() {
        let Some(path) = tron1_xml() else { return };
        let j = ["abad_L", "hip_L", "knee_L", "abad_R", "hip_R", "knee_R"];
        let names = ModelNames {
            joints: j.map(|n| format!("{n}_Joint")),
            actuators: j.map(|n| format!("{n}_Joint")),
            gyro: "gyro".to_owned(),
            accelerometer: "acc".to_owned(),
            orientation: "quat".to_owned(),
        };
        let mut r = MjRobot::from_xml_file(&path, &names).unwrap();
        assert!(r.is_floating());
        assert!(r.hoist_engaged());
        // Held at its start height with its joints at 0 (the feet just touch, ORIGIN.txt).
        let start = r.base_position_m();
        r.place(start, &[0.0; JOINT_COUNT]);
        for _ in 0..1000 {
            r.step(&[0.0; JOINT_COUNT]);
        }
        let p = r.base_position_m();
        assert!((p[2] - start[2]).abs() < 0.01, "{start:?} -> {p:?}");
        let imu = r.imu();
        assert!((imu.accel_mps2[2] - 9.81).abs() < 0.3, "{imu:?}");
        // Released, with no torques, it drops.
        r.set_hoist(false);
        for _ in 0..1000 {
            r.step(&[0.0; JOINT_COUNT]);
        }
        assert!(
            r.base_position_m()[2] < start[2] - 0.05,
            "{:?}",
            r.base_position_m()
        );
        // A name that is not there is named in the error.
        let mut bad = names.clone();
        bad.gyro = "nope".to_owned();
        let e = MjRobot::from_xml_file(&path, &bad).unwrap_err().to_string();
        assert!(e.contains("sensor named `nope`"), "{e}");
    }

    #[test]
    fn a_kick_moves_the_released_base() {
        let mut r = MjRobot::agile_pf().unwrap();
        r.place([0.0, 0.0, 0.296], &STAND);
        hold_stand(&mut r, 0.5);
        assert!(r.set_hoist(false));
        let before = r.base_velocity_mps()[0];
        assert!(r.kick([0.5, 0.0, 0.0]));
        assert!((r.base_velocity_mps()[0] - before - 0.5).abs() < 1e-9);
        hold_stand(&mut r, 0.3);
        let p = r.base_position_m();
        assert!(
            p[0] > 0.05,
            "kicked forward at 0.5 m/s, base at {p:?} after 0.3 s"
        );
    }
}
