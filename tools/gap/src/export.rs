//! `apf gap export`: a report's identified joint models carried into the simulators.
//!
//! The diagnosis says how the real joint differs from its nominal model; the simulator's
//! files are taken to be that nominal, and each difference is added to them:
//!
//! - **MuJoCo** (`--mjcf MODEL.xml --out ALIGNED.xml`): per joint `armature`, `damping` and
//!   `frictionloss` get the difference the diagnosis found in inertia, damping and Coulomb
//!   friction (added to the value the joint has in the file, its default classes resolved);
//!   the joint's motor gets its `gear` scaled by the torque gain's ratio and a `forcerange` of
//!   the torque limit. What MJCF cannot say (delay, offset, the servo effects) goes in a
//!   comment block at the top of the model and in the simulator config.
//! - **The simulators' config** (`--sim-out ALIGNED_SIM.toml`, over `--sim-config SIM.toml` or
//!   the shipped `tools/sim/sim.toml`): a `[joints.<name>]` table per changed joint with
//!   every `[actuator]` key that differs, and the encoder `offset_rad`; `apf-sim` (the gantry)
//!   and `apf-sim-mujoco` both read it.
//!
//! Differences are added (inertia, damping, friction, gravity, delay, offset and the effects)
//! or applied as ratios (gain, torque and velocity limits), never written as the absolute
//! values the gap tool's plant uses: its inertia is the link's plus the rotor's where MuJoCo's
//! armature is the rotor's alone, and its delay counts from the logged command where the
//! simulator's counts from the motor. Only what changed from the nominal is touched.

use std::fmt::Write as _;
use std::ops::Range;

use sim::config::SimConfig;
use sim::joint::JointParams;

use crate::diagnose::ModelSet;
use crate::param::ParamKey;
use crate::plant::JointModel;

/// A report that cannot be exported onto a file, naming what.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{file}: {why}")]
pub struct ExportError {
    /// The file (the MJCF or the sim config).
    pub file: String,
    /// What is wrong.
    pub why: String,
}

/// One parameter the diagnosis changed on one joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamChange {
    /// The parameter.
    pub key: ParamKey,
    /// Its nominal value.
    pub nominal: f64,
    /// Its corrected value.
    pub corrected: f64,
}

impl ParamChange {
    /// Corrected minus nominal.
    pub fn delta(&self) -> f64 {
        self.corrected - self.nominal
    }

    /// Corrected over nominal (1 when the nominal is 0).
    pub fn ratio(&self) -> f64 {
        if self.nominal == 0.0 {
            1.0
        } else {
            self.corrected / self.nominal
        }
    }
}

/// The parameters of each joint whose corrected value differs from its nominal one, joints
/// in the report's order. Controller gains (kp, kd) are the recording's, not the joint's, and
/// are left out.
pub fn changes(models: &[(String, ModelSet)]) -> Vec<(String, Vec<ParamChange>)> {
    models
        .iter()
        .map(|(name, set)| {
            let c = ParamKey::ALL
                .into_iter()
                .filter(|k| !matches!(k, ParamKey::Kp | ParamKey::Kd))
                .map(|key| ParamChange {
                    key,
                    nominal: set.nominal.get(key),
                    corrected: set.corrected.get(key),
                })
                .filter(|c| (c.corrected - c.nominal).abs() > 1e-12 * c.nominal.abs().max(1e-9))
                .collect();
            (name.clone(), c)
        })
        .collect()
}

/// A number as written into the files: ten significant digits, no trailing zeros.
pub fn num(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = (9 - v.abs().log10().floor() as i32).clamp(0, 17) as usize;
    let s = format!("{v:.digits$}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    };
    if s == "-0" { "0".into() } else { s }
}

/// What the export did to the MJCF, for the user.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MjcfExport {
    /// The model with the changes and the comment block.
    pub xml: String,
    /// One line per attribute written (`l_knee damping 0.1 -> 0.15`).
    pub written: Vec<String>,
    /// What MJCF cannot hold (in the comment block too).
    pub not_in_mjcf: Vec<String>,
}

/// `models`' changes written into the MJCF text `xml` (named `file` in errors). Joints and
/// their motors are found by name (`<joint name=J>`, `<motor joint=J>` or `<general
/// joint=J>`); a changed joint the model lacks is an error listing the model's joints.
pub fn export_mjcf(
    xml: &str,
    file: &str,
    models: &[(String, ModelSet)],
    report_name: &str,
) -> Result<MjcfExport, ExportError> {
    let err = |why: String| ExportError {
        file: file.to_string(),
        why,
    };
    let doc = roxmltree::Document::parse(xml).map_err(|e| err(format!("not XML: {e}")))?;
    let root = doc.root_element();
    if root.tag_name().name() != "mujoco" {
        return Err(err(format!(
            "the root element is <{}>, not <mujoco>: not an MJCF model",
            root.tag_name().name()
        )));
    }
    let model = Mjcf::of(root);
    let mut edits: Vec<(Range<usize>, String)> = Vec::new();
    let mut out = MjcfExport::default();
    for (joint, list) in changes(models) {
        if list.is_empty() {
            continue;
        }
        let node = model
            .joints
            .iter()
            .find(|n| n.attribute("name") == Some(joint.as_str()))
            .ok_or_else(|| {
                let names: Vec<&str> = model
                    .joints
                    .iter()
                    .filter_map(|n| n.attribute("name"))
                    .collect();
                err(format!(
                    "the report changes joint `{joint}`, which the model does not have (its \
                     joints: {})",
                    names.join(", ")
                ))
            })?;
        let changed = JointChanges {
            joint: &joint,
            list: &list,
        };
        joint_edits(&model, *node, &changed, &mut edits, &mut out).map_err(err)?;
        motor_edits(&model, &changed, &mut edits, &mut out).map_err(err)?;
        out.not_in_mjcf.extend(not_in_mjcf(&joint, &list));
    }
    let at = start_tag_end(xml, root.range().start)
        .ok_or_else(|| err("the <mujoco> start tag does not end".into()))?;
    edits.push((at..at, export_note(report_name, &out)));
    edits.sort_by_key(|(r, _)| std::cmp::Reverse(r.start));
    let mut text = xml.to_string();
    for (r, s) in edits {
        text.replace_range(r, &s);
    }
    roxmltree::Document::parse(&text).map_err(|e| err(format!("the edited model: {e}")))?;
    out.xml = text;
    Ok(out)
}

/// What the export reads of a model: its default classes, its joints (outside `<default>`,
/// named) and its motors (`<motor>` or `<general>` in `<actuator>`).
struct Mjcf<'a, 'i> {
    defaults: Defaults<'a, 'i>,
    joints: Vec<NodeRef<'a, 'i>>,
    motors: Vec<NodeRef<'a, 'i>>,
}

impl<'a, 'i> Mjcf<'a, 'i> {
    fn of(root: NodeRef<'a, 'i>) -> Self {
        let in_default = |n: NodeRef<'_, '_>| n.ancestors().any(|a| a.has_tag_name("default"));
        let joints = root
            .descendants()
            .filter(|n| n.has_tag_name("joint") && !in_default(*n) && n.attribute("name").is_some())
            .collect();
        let motors = root
            .descendants()
            .filter(|n| {
                (n.has_tag_name("motor") || n.has_tag_name("general"))
                    && n.parent().is_some_and(|p| p.has_tag_name("actuator"))
            })
            .collect();
        Mjcf {
            defaults: Defaults::of(root),
            joints,
            motors,
        }
    }
}

/// One joint's changes.
struct JointChanges<'c> {
    joint: &'c str,
    list: &'c [ParamChange],
}

impl JointChanges<'_> {
    fn get(&self, k: ParamKey) -> Option<&ParamChange> {
        self.list.iter().find(|c| c.key == k)
    }
}

/// The joint element's edits: armature, damping and frictionloss with the differences added
/// (a negative result is an error: the model and the plant file disagree on the nominal).
fn joint_edits(
    model: &Mjcf<'_, '_>,
    node: NodeRef<'_, '_>,
    changed: &JointChanges<'_>,
    edits: &mut Vec<(Range<usize>, String)>,
    out: &mut MjcfExport,
) -> Result<(), String> {
    let joint = changed.joint;
    for (key, attr) in [
        (ParamKey::Inertia, "armature"),
        (ParamKey::Damping, "damping"),
        (ParamKey::Friction, "frictionloss"),
    ] {
        let Some(c) = changed.get(key) else { continue };
        let was = model
            .defaults
            .value(node, "joint", attr)
            .map(|v| parse_num(v, joint, attr))
            .transpose()?
            .unwrap_or(0.0);
        let now = was + c.delta();
        if now < 0.0 {
            return Err(format!(
                "joint `{joint}`: {attr} would be {} (the model's {} plus the diagnosis's \
                 {} {:+}): the model and the plant file disagree on the nominal",
                num(now),
                num(was),
                key.as_str(),
                c.delta()
            ));
        }
        edits.push(set_attr(node, attr, &num(now)));
        out.written
            .push(format!("{joint} {attr} {} -> {}", num(was), num(now)));
        if key == ParamKey::Friction {
            out.written.push(format!(
                "{joint} (frictionloss is MuJoCo's dry-friction constraint; the diagnosis's \
                 Coulomb friction is smoothed by tanh over {} rad/s: near standstill the two \
                 differ)",
                sim::joint::FRICTION_SMOOTHING_RAD_S
            ));
        }
    }
    Ok(())
}

/// The joint's motor's edits: its gear scaled by the torque gain, its force range by the
/// torque limit (or set to it when the model has none). A change with no motor driving the
/// joint is an error.
fn motor_edits(
    model: &Mjcf<'_, '_>,
    changed: &JointChanges<'_>,
    edits: &mut Vec<(Range<usize>, String)>,
    out: &mut MjcfExport,
) -> Result<(), String> {
    let joint = changed.joint;
    let gain = changed.get(ParamKey::Gain);
    let limit = changed.get(ParamKey::TorqueLimit);
    if gain.is_none() && limit.is_none() {
        return Ok(());
    }
    let motor = model
        .motors
        .iter()
        .find(|n| n.attribute("joint") == Some(joint))
        .ok_or_else(|| {
            format!(
                "joint `{joint}`: the report changes its torque gain or limit, and no \
                 <motor> or <general> in <actuator> drives it"
            )
        })?;
    let kind = motor.tag_name().name();
    let defaults = &model.defaults;
    if let Some(g) = gain {
        let was = match defaults.value(*motor, kind, "gear") {
            Some(v) => {
                let first = v.split_whitespace().next().unwrap_or("");
                parse_num(first, joint, "gear")?
            }
            None => 1.0,
        };
        let now = was * g.ratio();
        edits.push(set_attr(*motor, "gear", &num(now)));
        out.written
            .push(format!("{joint} motor gear {} -> {}", num(was), num(now)));
    }
    if let Some(l) = limit {
        let was = defaults
            .value(*motor, kind, "forcerange")
            .filter(|_| defaults.value(*motor, kind, "forcelimited") != Some("false"))
            .map(|v| {
                v.split_whitespace()
                    .filter_map(|x| x.parse::<f64>().ok())
                    .fold(0.0_f64, |a, x| a.max(x.abs()))
            })
            .filter(|v| *v > 0.0);
        let now = was.map_or(l.corrected, |w| w * l.ratio());
        let text = format!("{} {}", num(-now), num(now));
        edits.push(set_attr(*motor, "forcerange", &text));
        edits.push(set_attr(*motor, "forcelimited", "true"));
        out.written.push(format!(
            "{joint} motor forcerange {} -> ±{}",
            was.map_or("none".into(), |w| format!("±{}", num(w))),
            num(now)
        ));
    }
    Ok(())
}

/// The changes of `joint` MJCF cannot hold, one line each.
fn not_in_mjcf(joint: &str, list: &[ParamChange]) -> Vec<String> {
    list.iter()
        .filter(|c| {
            !matches!(
                c.key,
                ParamKey::Inertia
                    | ParamKey::Damping
                    | ParamKey::Friction
                    | ParamKey::Gain
                    | ParamKey::TorqueLimit
            )
        })
        .map(|c| {
            format!(
                "{joint} {} {} -> {} {} ({:+})",
                c.key.as_str(),
                num(c.nominal),
                num(c.corrected),
                c.key.unit(),
                c.delta()
            )
        })
        .collect()
}

/// The comment block right after the `<mujoco ...>` start tag: what was written, and what
/// MJCF cannot hold.
fn export_note(report_name: &str, out: &MjcfExport) -> String {
    let mut note = format!(
        "\n  <!-- apf gap export: the corrected joint models of {} written over this model \
         (differences from the nominal added).",
        comment_safe(report_name)
    );
    for w in &out.written {
        let _ = write!(note, "\n       {}", comment_safe(w));
    }
    if !out.not_in_mjcf.is_empty() {
        note.push_str(
            "\n       Not expressible in MJCF (in the sim config `apf gap export` writes with \
             sim-out, which apf-sim and apf-sim-mujoco apply; a trainer of its own must apply \
             them itself):",
        );
        for w in &out.not_in_mjcf {
            let _ = write!(note, "\n       {}", comment_safe(w));
        }
    }
    note.push_str(" -->");
    note
}

fn parse_num(v: &str, joint: &str, attr: &str) -> Result<f64, String> {
    v.trim()
        .parse::<f64>()
        .ok()
        .filter(|x| x.is_finite())
        .ok_or_else(|| format!("joint `{joint}`: {attr}=\"{v}\" is not a number"))
}

/// `--` may not appear in an XML comment.
fn comment_safe(s: &str) -> String {
    s.replace("--", "- -")
}

/// Byte offset just past the `>` ending the start tag that begins at `start`.
fn start_tag_end(xml: &str, start: usize) -> Option<usize> {
    let mut quote = None;
    for (i, c) in xml[start..].char_indices() {
        match (quote, c) {
            (None, '"' | '\'') => quote = Some(c),
            (Some(q), c) if c == q => quote = None,
            (None, '>') => return Some(start + i + 1),
            _ => {}
        }
    }
    None
}

/// Replace `attr`'s value on `node`, or add it after the tag name.
fn set_attr(node: roxmltree::Node<'_, '_>, attr: &str, value: &str) -> (Range<usize>, String) {
    match node.attributes().find(|a| a.name() == attr) {
        Some(a) => (a.range_value(), value.to_string()),
        None => {
            let at = node.range().start + 1 + node.tag_name().name().len();
            (at..at, format!(" {attr}=\"{value}\""))
        }
    }
}

/// MJCF default classes: `<default>` under `<mujoco>` is class `main`; nested ones name
/// theirs; an element takes its `class`, else its nearest body's `childclass`, else `main`,
/// and an attribute not set on a class comes from the class above it.
type NodeRef<'a, 'i> = roxmltree::Node<'a, 'i>;

struct Defaults<'a, 'i> {
    classes: Vec<(String, NodeRef<'a, 'i>)>,
}

impl<'a, 'i> Defaults<'a, 'i> {
    fn of(root: NodeRef<'a, 'i>) -> Self {
        let mut classes = Vec::new();
        for d in root.descendants().filter(|n| n.has_tag_name("default")) {
            let top = d.parent().is_some_and(|p| p.has_tag_name("mujoco"));
            let name = d
                .attribute("class")
                .map(str::to_string)
                .or_else(|| top.then(|| "main".to_string()));
            if let Some(name) = name {
                classes.push((name, d));
            }
        }
        Defaults { classes }
    }

    /// The value `node` (a `<kind>` element) has for `attr`: its own, else its class chain's.
    fn value(&self, node: NodeRef<'a, 'i>, kind: &str, attr: &str) -> Option<&'a str> {
        if let Some(v) = node.attribute(attr) {
            return Some(v);
        }
        let class = node
            .attribute("class")
            .or_else(|| node.ancestors().find_map(|a| a.attribute("childclass")))
            .unwrap_or("main");
        let mut d = self
            .classes
            .iter()
            .find(|(n, _)| n == class)
            .map(|(_, d)| *d);
        while let Some(def) = d {
            // The actuator shortcuts (`motor`, `position`, ...) all set `general`'s defaults.
            let own = def.children().find(|c| {
                c.is_element()
                    && (c.has_tag_name(kind)
                        || (kind != "joint"
                            && (c.has_tag_name("general") || c.has_tag_name("motor"))))
                    && c.attribute(attr).is_some()
            });
            if let Some(c) = own {
                return c.attribute(attr);
            }
            d = def.parent().filter(|p| p.has_tag_name("default"));
        }
        None
    }
}

/// The sim config `apf gap export` writes: `base` with a `[joints.<name>]` table for every
/// joint the report changed.
#[derive(Debug, Clone, PartialEq)]
pub struct SimExport {
    /// The TOML text.
    pub toml: String,
    /// One line per key written.
    pub written: Vec<String>,
    /// What the simulators do not apply.
    pub not_applied: Vec<String>,
}

/// `models`' changes over the sim config `base_text` (named `base_name`): per joint, its
/// `[actuator]` values (and any `[joints.<name>]` the base has) with the differences added.
/// Joints that are not the robot's are skipped with a line in `not_applied`.
pub fn export_sim_config(
    base_text: &str,
    base_name: &str,
    models: &[(String, ModelSet)],
    report_name: &str,
) -> Result<SimExport, ExportError> {
    let err = |file: &str, why: String| ExportError {
        file: file.to_string(),
        why,
    };
    let base =
        SimConfig::from_toml(base_text, base_name).map_err(|e| err(base_name, e.to_string()))?;
    let mut written = Vec::new();
    let mut not_applied = Vec::new();
    let mut overrides = base.joints.clone();
    for (joint, list) in changes(models) {
        if list.is_empty() {
            continue;
        }
        let Some(i) = robots::agile_pf_joint_names()
            .iter()
            .position(|n| *n == joint)
        else {
            not_applied.push(format!("{joint}: not a joint of the robot's sim config"));
            continue;
        };
        let was = base.actuator_of(i);
        let offset_was = base.encoder_offsets_rad()[i];
        let (now, offset) = apply(&was, offset_was, &list);
        not_applied.extend(unapplied(&joint, &list));
        let o = overrides.entry(joint.clone()).or_default();
        put_changed(&joint, (&was, offset_was), (&now, offset), o, &mut written);
    }
    let doc = with_joint_tables(base_text, &overrides).map_err(|e| err(base_name, e))?;
    let mut header = format!(
        "# apf gap export: the corrected joint models of {report_name} over {base_name}: per \
         joint the\n# [actuator] keys that differ ([joints.<name>], differences from the \
         nominal added).\n"
    );
    for w in &written {
        let _ = writeln!(header, "#   {w}");
    }
    for w in &not_applied {
        let _ = writeln!(header, "#   not applied: {w}");
    }
    let toml = format!("{header}\n{doc}");
    SimConfig::from_toml(&toml, "the exported sim config")
        .map_err(|e| err(base_name, format!("the exported config does not load: {e}")))?;
    Ok(SimExport {
        toml,
        written,
        not_applied,
    })
}

/// The changes of `joint` the simulators do not apply, one line each.
fn unapplied(joint: &str, list: &[ParamChange]) -> Vec<String> {
    let mut out = Vec::new();
    for c in list {
        if c.key == ParamKey::Backlash {
            out.push(format!(
                "{joint} backlash {} rad: neither simulator models a dead band",
                num(c.corrected)
            ));
        }
        if c.key == ParamKey::Gravity {
            out.push(format!(
                "{joint} gravity {:+} N·m: apf-sim adds it as gravity_nm; MuJoCo takes gravity \
                 from the bodies (change the link masses there)",
                c.delta()
            ));
        }
    }
    out
}

/// A joint parameter of the sim config: its key, its value, its override slot.
type ActuatorKey = (
    &'static str,
    fn(&JointParams) -> f64,
    fn(&mut sim::joint::JointOverride) -> &mut Option<f64>,
);

/// Every `[actuator]` key of a joint, in the order the lines are written.
const ACTUATOR_KEYS: [ActuatorKey; 13] = [
    (
        "armature_kgm2",
        |p| p.armature_kgm2,
        |o| &mut o.armature_kgm2,
    ),
    (
        "damping_nms_per_rad",
        |p| p.damping_nms_per_rad,
        |o| &mut o.damping_nms_per_rad,
    ),
    ("friction_nm", |p| p.friction_nm, |o| &mut o.friction_nm),
    ("gravity_nm", |p| p.gravity_nm, |o| &mut o.gravity_nm),
    (
        "torque_limit_nm",
        |p| p.torque_limit_nm,
        |o| &mut o.torque_limit_nm,
    ),
    (
        "no_load_speed_rad_s",
        |p| p.no_load_speed_rad_s,
        |o| &mut o.no_load_speed_rad_s,
    ),
    (
        "velocity_limit_rad_s",
        |p| p.velocity_limit_rad_s,
        |o| &mut o.velocity_limit_rad_s,
    ),
    ("torque_gain", |p| p.torque_gain, |o| &mut o.torque_gain),
    ("delay_s", |p| p.delay_s, |o| &mut o.delay_s),
    ("stribeck_nm", |p| p.stribeck_nm, |o| &mut o.stribeck_nm),
    (
        "stribeck_velocity_rad_s",
        |p| p.stribeck_velocity_rad_s,
        |o| &mut o.stribeck_velocity_rad_s,
    ),
    (
        "load_friction",
        |p| p.load_friction,
        |o| &mut o.load_friction,
    ),
    (
        "back_emf_nms_per_rad",
        |p| p.back_emf_nms_per_rad,
        |o| &mut o.back_emf_nms_per_rad,
    ),
];

/// Sets each key of `o` whose value changed from `was` to `now` (or that `o` already states),
/// with a line in `written` for each change. `(params, encoder offset)` both.
fn put_changed(
    joint: &str,
    (was, offset_was): (&JointParams, f64),
    (now, offset): (&JointParams, f64),
    o: &mut sim::joint::JointOverride,
    written: &mut Vec<String>,
) {
    let mut put = |key: &str, from: f64, to: f64, slot: &mut Option<f64>| {
        if to != from || slot.is_some() {
            *slot = Some(to);
        }
        if to != from {
            written.push(format!("{joint} {key} {} -> {}", num(from), num(to)));
        }
    };
    for (key, value, slot) in ACTUATOR_KEYS {
        put(key, value(was), value(now), slot(o));
    }
    put("offset_rad", offset_was, offset, &mut o.offset_rad);
}

/// The base text with its own `[joints.*]` tables replaced by `overrides` (the keys each
/// states); an error says why.
fn with_joint_tables(
    base_text: &str,
    overrides: &std::collections::BTreeMap<String, sim::joint::JointOverride>,
) -> Result<toml_edit::DocumentMut, String> {
    let mut doc: toml_edit::DocumentMut = base_text
        .parse()
        .map_err(|e: toml_edit::TomlError| e.to_string())?;
    let mut joints = toml_edit::Table::new();
    joints.set_implicit(true);
    for (name, o) in overrides {
        let mut t = toml_edit::Table::new();
        let v = toml::Value::try_from(o).map_err(|e| e.to_string())?;
        if let toml::Value::Table(kv) = v {
            for (k, v) in kv {
                if let toml::Value::Float(x) = v {
                    t.insert(&k, toml_edit::value(x));
                }
            }
        }
        if !t.is_empty() {
            joints.insert(name, toml_edit::Item::Table(t));
        }
    }
    doc.remove("joints");
    if !joints.is_empty() {
        doc.insert("joints", toml_edit::Item::Table(joints));
    }
    Ok(doc)
}

/// `was` (and its encoder offset) with the changes applied: differences added, gain and
/// limits scaled, the torque-speed slope `1/(no_load − full)` shifted.
fn apply(was: &JointParams, offset: f64, list: &[ParamChange]) -> (JointParams, f64) {
    let mut p = *was;
    let mut offset = offset;
    for c in list {
        let d = c.delta();
        match c.key {
            ParamKey::Inertia => p.armature_kgm2 += d,
            ParamKey::Damping => p.damping_nms_per_rad += d,
            ParamKey::Friction => p.friction_nm += d,
            ParamKey::Gravity => p.gravity_nm += d,
            ParamKey::TorqueLimit => p.torque_limit_nm *= c.ratio(),
            ParamKey::VelocityLimit => p.velocity_limit_rad_s *= c.ratio(),
            ParamKey::Gain => p.torque_gain *= c.ratio(),
            ParamKey::Delay => p.delay_s = (p.delay_s + d).max(0.0),
            ParamKey::Offset => offset += d,
            ParamKey::Stribeck => p.stribeck_nm += d,
            ParamKey::StribeckVelocity => p.stribeck_velocity_rad_s += d,
            ParamKey::LoadFriction => p.load_friction += d,
            ParamKey::Saturation => p.back_emf_nms_per_rad += d,
            ParamKey::TorqueSpeed => {
                let span = p.no_load_speed_rad_s - p.full_torque_speed_rad_s;
                let k = if span.is_finite() && span > 0.0 {
                    1.0 / span
                } else {
                    0.0
                };
                let k = (k + d).max(0.0);
                p.no_load_speed_rad_s = if k > 0.0 {
                    p.full_torque_speed_rad_s + 1.0 / k
                } else {
                    f64::INFINITY
                };
            }
            ParamKey::Kp | ParamKey::Kd | ParamKey::Backlash => {}
        }
    }
    (p, offset)
}

/// A corrected model's joint with its nominal: for tests and callers that build a
/// [`ModelSet`] by hand.
pub fn model_set(nominal: JointModel, corrected: JointModel) -> ModelSet {
    ModelSet {
        nominal,
        aligned: nominal,
        corrected,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nominal() -> JointModel {
        let mut m = JointModel::ZERO;
        for k in ParamKey::ALL {
            m.set(k, crate::plant::default_value(k, 30.0, 1.5).unwrap_or(0.0));
        }
        m.set(ParamKey::Inertia, 0.1);
        m.set(ParamKey::Damping, 0.1);
        m.set(ParamKey::Friction, 0.02);
        m.set(ParamKey::TorqueLimit, 90.0);
        m.set(ParamKey::VelocityLimit, 15.0);
        m.set(ParamKey::Kp, 30.0);
        m.set(ParamKey::Kd, 1.5);
        m
    }

    fn knee_models() -> Vec<(String, ModelSet)> {
        let n = nominal();
        let c = n
            .with(ParamKey::Damping, 0.15)
            .with(ParamKey::Inertia, 0.12)
            .with(ParamKey::Gain, 0.8)
            .with(ParamKey::TorqueLimit, 45.0)
            .with(ParamKey::Delay, 0.012)
            .with(ParamKey::Offset, 0.004)
            .with(ParamKey::TorqueSpeed, 0.05);
        vec![
            ("l_knee".to_string(), model_set(n, c)),
            ("r_knee".to_string(), model_set(n, n)),
        ]
    }

    const MJCF: &str = include_str!("../../../tools/sim_mujoco/models/agile_pf.xml");

    #[test]
    fn numbers_are_short_and_exact_enough() {
        assert_eq!(num(0.1 + 0.05), "0.15");
        assert_eq!(num(90.0), "90");
        assert_eq!(num(-45.0), "-45");
        assert_eq!(num(1.25e-5), "0.0000125");
        assert_eq!(num(0.0), "0");
    }

    #[test]
    fn the_changed_joint_gets_the_differences_over_its_defaults_and_nothing_else_moves() {
        let e = export_mjcf(MJCF, "agile_pf.xml", &knee_models(), "out.json").unwrap();
        let doc = roxmltree::Document::parse(&e.xml).unwrap();
        let joint = |name: &str| {
            doc.descendants()
                .find(|n| n.has_tag_name("joint") && n.attribute("name") == Some(name))
                .unwrap()
        };
        let knee = joint("l_knee");
        // The file's defaults: armature 0.07, damping 0.1 (plus 0.02 and 0.05).
        assert_eq!(knee.attribute("armature"), Some("0.09"));
        assert_eq!(knee.attribute("damping"), Some("0.15"));
        assert_eq!(
            knee.attribute("frictionloss"),
            None,
            "friction did not change"
        );
        assert_eq!(knee.attribute("range"), Some("0 2.548180707911721"));
        let other = joint("r_knee");
        assert_eq!(other.attribute("armature"), None);
        let motor = doc
            .descendants()
            .find(|n| n.has_tag_name("motor") && n.attribute("joint") == Some("l_knee"))
            .unwrap();
        assert_eq!(motor.attribute("gear"), Some("0.8"));
        assert_eq!(motor.attribute("forcerange"), Some("-45 45"));
        // What MJCF cannot hold is said, in the comment block too.
        for key in ["delay", "offset", "torque_speed"] {
            assert!(
                e.not_in_mjcf.iter().any(|l| l.contains(key)),
                "{key}: {:?}",
                e.not_in_mjcf
            );
        }
        assert!(e.xml.contains("<!-- apf gap export") && e.xml.contains("l_knee delay 0 -> 0.012"));
        // Everything else is byte for byte the file's.
        let plain = export_mjcf(MJCF, "m.xml", &[], "r").unwrap();
        let strip = |s: &str| {
            s.lines()
                .filter(|l| !l.contains("apf gap export"))
                .collect::<Vec<_>>()
                .join("\n")
        };
        assert_eq!(strip(&plain.xml), strip(MJCF));
    }

    #[test]
    fn a_joint_the_model_lacks_or_a_negative_result_is_named() {
        let mut models = knee_models();
        models[0].0 = "l_elbow".into();
        let e = export_mjcf(MJCF, "m.xml", &models, "r").unwrap_err();
        assert!(
            e.to_string().contains("m.xml")
                && e.why.contains("l_elbow")
                && e.why.contains("l_knee"),
            "{e}"
        );
        let n = nominal();
        let models = vec![(
            "l_knee".to_string(),
            model_set(n, n.with(ParamKey::Damping, -0.05)),
        )];
        let e = export_mjcf(MJCF, "m.xml", &models, "r").unwrap_err();
        assert!(e.why.contains("damping would be -0.05"), "{e}");
        let e = export_mjcf("<robot/>", "u.urdf", &models, "r").unwrap_err();
        assert!(e.why.contains("not an MJCF"), "{e}");
    }

    #[test]
    fn the_sim_config_gets_a_table_for_the_changed_joint_that_both_simulators_read() {
        let e = export_sim_config(
            sim::config::SHIPPED_TOML,
            "sim.toml",
            &knee_models(),
            "out.json",
        )
        .unwrap();
        let c = SimConfig::from_toml(&e.toml, "exported").unwrap();
        let (knee, base) = (c.actuator_of(2), c.actuator);
        assert!((knee.armature_kgm2 - 0.09).abs() < 1e-12);
        assert!((knee.damping_nms_per_rad - 0.15).abs() < 1e-12);
        assert!((knee.torque_gain - 0.8).abs() < 1e-12);
        assert!((knee.torque_limit_nm - 45.0).abs() < 1e-12);
        // The simulator's own 1 ms plus the 12 ms found.
        assert!((knee.delay_s - 0.013).abs() < 1e-12);
        // Its falloff slope 1/15 s/rad plus 0.05.
        assert!((1.0 / knee.no_load_speed_rad_s - (1.0 / 15.0 + 0.05)).abs() < 1e-9);
        assert_eq!(c.encoder_offsets_rad()[2], 0.004);
        assert_eq!(c.actuator_of(5), base, "r_knee unchanged");
        assert_eq!(base, SimConfig::shipped().actuator);
        // The shipped file's comments are kept.
        assert!(e.toml.contains("# The EC-A8112-P1-18 at every joint."));
        // Exporting over the export does not duplicate the table (and adds the differences
        // again: the export is the new nominal).
        let again = export_sim_config(&e.toml, "a.toml", &knee_models(), "out.json").unwrap();
        let c2 = SimConfig::from_toml(&again.toml, "again").unwrap();
        assert!((c2.actuator_of(2).damping_nms_per_rad - 0.2).abs() < 1e-12);
        let tables = again.toml.lines().filter(|l| l.trim() == "[joints.l_knee]");
        assert_eq!(tables.count(), 1);
    }
}
