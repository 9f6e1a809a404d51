//! The way back: a recorded JSON message (`topics`' encoding) as the bus message it was, for
//! tools that turn a recording into another format (`apf log export --ros2`).
//!
//! Every field the JSON carries is read back; the names it adds for reading (`state_name`,
//! `mode_name`, `valid`, ...) are derived from the codes and ignored. A `null` float is the NaN
//! it was written for. A missing key, a value of the wrong type or out of its integer range is
//! an error naming the key's path (`joints[2].q_rad`): a file is untrusted input.

use crate::topics::{BUS_TOPICS, Sample};
use serde_json::Value;
use shm_types::{
    ControlStatus, Header, Heartbeat, ImuSample, JOINT_COUNT, JointCommand, JointSample,
    JointState, JointTarget, JoystickState, LatencySnapshot, OperatorCommand, PolicyAction,
    PublisherId, SwapRequest, fixed_str,
};

/// A recorded message that is not its topic's JSON.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{topic}: {path}: {what}")]
pub struct JsonDecodeError {
    /// The bus topic.
    pub topic: &'static str,
    /// The key's path in the message (`header.seq`, `joints[2].q_rad`).
    pub path: String,
    /// What is wrong with it.
    pub what: String,
}

/// One JSON object being read, with its path for errors.
struct Obj<'a> {
    topic: &'static str,
    path: String,
    v: &'a Value,
}

type R<T> = Result<T, JsonDecodeError>;

impl<'a> Obj<'a> {
    fn err<T>(&self, key: &str, what: impl Into<String>) -> R<T> {
        Err(JsonDecodeError {
            topic: self.topic,
            path: self.join(key),
            what: what.into(),
        })
    }

    fn join(&self, key: &str) -> String {
        if self.path.is_empty() {
            key.to_string()
        } else if key.starts_with('[') {
            format!("{}{key}", self.path)
        } else {
            format!("{}.{key}", self.path)
        }
    }

    fn get(&self, key: &str) -> R<&'a Value> {
        match self.v.get(key) {
            Some(x) => Ok(x),
            None => self.err(key, "missing"),
        }
    }

    fn child(&self, key: &str, v: &'a Value) -> R<Obj<'a>> {
        if !v.is_object() {
            return self.err(key, "not an object");
        }
        Ok(Obj {
            topic: self.topic,
            path: self.join(key),
            v,
        })
    }

    fn obj(&self, key: &str) -> R<Obj<'a>> {
        self.child(key, self.get(key)?)
    }

    /// `read(key)`, or the type's default where `key` is absent (a field older recordings
    /// lack).
    fn absent_as_zero<T: Default>(&self, key: &str, read: impl Fn(&Self, &str) -> R<T>) -> R<T> {
        if self.v.get(key).is_none() {
            Ok(T::default())
        } else {
            read(self, key)
        }
    }

    fn u64(&self, key: &str) -> R<u64> {
        match self.get(key)?.as_u64() {
            Some(n) => Ok(n),
            None => self.err(key, "not an unsigned integer"),
        }
    }

    fn u32(&self, key: &str) -> R<u32> {
        match u32::try_from(self.u64(key)?) {
            Ok(n) => Ok(n),
            Err(_) => self.err(key, "beyond 32 bits"),
        }
    }

    fn i32(&self, key: &str) -> R<i32> {
        match self.get(key)?.as_i64().map(i32::try_from) {
            Some(Ok(n)) => Ok(n),
            Some(Err(_)) => self.err(key, "beyond 32 bits"),
            None => self.err(key, "not an integer"),
        }
    }

    fn float(&self, key: &str, v: &Value) -> R<f32> {
        match v {
            Value::Null => Ok(f32::NAN),
            Value::Number(n) => Ok(n.as_f64().unwrap_or(f64::NAN) as f32),
            _ => self.err(key, "not a number"),
        }
    }

    fn f32(&self, key: &str) -> R<f32> {
        self.float(key, self.get(key)?)
    }

    fn array(&self, key: &str, n: usize) -> R<&'a [Value]> {
        match self.get(key)?.as_array() {
            Some(a) if a.len() == n => Ok(a),
            Some(a) => self.err(key, format!("{} items, not {n}", a.len())),
            None => self.err(key, "not an array"),
        }
    }

    fn f32s<const N: usize>(&self, key: &str) -> R<[f32; N]> {
        let a = self.array(key, N)?;
        let mut out = [0.0; N];
        for (i, x) in a.iter().enumerate() {
            out[i] = self.float(&format!("{key}[{i}]"), x)?;
        }
        Ok(out)
    }

    /// The `JOINT_COUNT` objects of `key`, each read by `f`.
    fn joints<T: Copy + Default>(
        &self,
        key: &str,
        f: impl Fn(&Obj<'a>) -> R<T>,
    ) -> R<[T; JOINT_COUNT]> {
        let a = self.array(key, JOINT_COUNT)?;
        let mut out = [T::default(); JOINT_COUNT];
        for (i, x) in a.iter().enumerate() {
            out[i] = f(&self.child(&format!("{key}[{i}]"), x)?)?;
        }
        Ok(out)
    }

    fn str(&self, key: &str) -> R<&'a str> {
        match self.get(key)?.as_str() {
            Some(s) => Ok(s),
            None => self.err(key, "not a string"),
        }
    }

    fn header(&self) -> R<Header> {
        let h = self.obj("header")?;
        Ok(Header {
            seq: h.u64("seq")?,
            sample_time_ns: h.u64("sample_time_ns")?,
            publish_time_ns: h.u64("publish_time_ns")?,
            publisher: PublisherId(h.u32("publisher")?),
            layout_version: h.u32("layout_version")?,
        })
    }
}

impl Sample {
    /// The message a JSON object of bus topic `topic_index` ([`BUS_TOPICS`]) was written
    /// from ([`Sample::write_json`]).
    pub fn from_json(topic_index: usize, v: &Value) -> Result<Sample, JsonDecodeError> {
        let topic = BUS_TOPICS.get(topic_index).copied().unwrap_or("?");
        let o = Obj {
            topic,
            path: String::new(),
            v,
        };
        if !v.is_object() {
            return o.err("(message)", "not a JSON object");
        }
        Ok(match topic_index {
            0 => Sample::Imu(imu(&o)?),
            1 => Sample::Joystick(JoystickState {
                header: o.header()?,
                vx_m_s: o.f32("vx_m_s")?,
                vy_m_s: o.f32("vy_m_s")?,
                yaw_rate_rad_s: o.f32("yaw_rate_rad_s")?,
                buttons: o.u32("buttons")?,
                connected: o.u32("connected")?,
                ..Default::default()
            }),
            2 => Sample::JointState(joint_state(&o)?),
            3 => Sample::JointCommand(joint_command(&o)?),
            4 => Sample::PolicyAction(policy_action(&o)?),
            5 => Sample::ControlStatus(control_status(&o)?),
            6 => Sample::Latency(latency(&o)?),
            7 => Sample::Heartbeat(Heartbeat {
                header: o.header()?,
                process: fixed_str(o.str("process")?),
                pid: o.u32("pid")?,
                state: o.u32("state")?,
                started_ns: o.u64("started_ns")?,
                errors: o.u64("errors")?,
            }),
            8 => Sample::SwapRequest(SwapRequest {
                header: o.header()?,
                policy_id: o.u32("policy_id")?,
                from_policy_id: o.u32("from_policy_id")?,
            }),
            9 => Sample::OperatorCommand(OperatorCommand {
                header: o.header()?,
                command: o.u32("command")?,
                ..Default::default()
            }),
            _ => return o.err("(message)", format!("no bus topic number {topic_index}")),
        })
    }
}

fn imu(o: &Obj<'_>) -> R<ImuSample> {
    Ok(ImuSample {
        header: o.header()?,
        quat_wxyz: o.f32s("quat_wxyz")?,
        gyro_rad_s: o.f32s("gyro_rad_s")?,
        accel_m_s2: o.f32s("accel_m_s2")?,
        device_time_us: o.u64("device_time_us")?,
        crc_errors: o.u32("crc_errors")?,
        framing_errors: o.u32("framing_errors")?,
    })
}

fn joint_state(o: &Obj<'_>) -> R<JointState> {
    Ok(JointState {
        header: o.header()?,
        joints: o.joints("joints", |j| {
            Ok(JointSample {
                q_rad: j.f32("q_rad")?,
                dq_rad_s: j.f32("dq_rad_s")?,
                torque_nm: j.f32("torque_nm")?,
                temperature_c: j.f32("temperature_c")?,
                status: j.u32("status")?,
                error_code: j.u32("error_code")?,
            })
        })?,
        board_time_us: o.u64("board_time_us")?,
        crc_errors: o.u32("crc_errors")?,
        framing_errors: o.u32("framing_errors")?,
    })
}

fn joint_command(o: &Obj<'_>) -> R<JointCommand> {
    Ok(JointCommand {
        header: o.header()?,
        joints: o.joints("joints", |j| {
            Ok(JointTarget {
                q_des_rad: j.f32("q_des_rad")?,
                dq_des_rad_s: j.f32("dq_des_rad_s")?,
                kp_nm_rad: j.f32("kp_nm_rad")?,
                kd_nm_s_rad: j.f32("kd_nm_s_rad")?,
                tau_ff_nm: j.f32("tau_ff_nm")?,
            })
        })?,
        mode: o.u32("mode")?,
        policy_id: o.u32("policy_id")?,
        action_seq: o.u64("action_seq")?,
        tick: o.u64("tick")?,
    })
}

fn policy_action(o: &Obj<'_>) -> R<PolicyAction> {
    Ok(PolicyAction {
        header: o.header()?,
        raw: o.f32s("raw")?,
        q_target_rad: o.f32s("q_target_rad")?,
        policy_id: o.u32("policy_id")?,
        flags: o.u32("flags")?,
        obs_start_ns: o.u64("obs_start_ns")?,
        obs_built_ns: o.u64("obs_built_ns")?,
        inference_start_ns: o.u64("inference_start_ns")?,
        inference_end_ns: o.u64("inference_end_ns")?,
        imu_seq: o.u64("imu_seq")?,
        joint_seq: o.u64("joint_seq")?,
        command: o.f32s("command")?,
        episode_step: o.u32("episode_step")?,
    })
}

fn control_status(o: &Obj<'_>) -> R<ControlStatus> {
    Ok(ControlStatus {
        header: o.header()?,
        state: o.u32("state")?,
        reason: o.u32("reason")?,
        fault_flags: o.u32("fault_flags")?,
        active_policy_id: o.u32("active_policy_id")?,
        state_since_ns: o.u64("state_since_ns")?,
        ticks: o.u64("ticks")?,
        missed_ticks: o.u64("missed_ticks")?,
        overrun_ticks: o.u64("overrun_ticks")?,
        late_wakeup_ticks: o.u64("late_wakeup_ticks")?,
        stale_actions: o.u64("stale_actions")?,
        invalid_actions: o.u64("invalid_actions")?,
        policy_swaps: o.u64("policy_swaps")?,
        estop_latched: o.u32("estop_latched")?,
        enable_source: o.u32("enable_source")?,
        operator_commands: o.u64("operator_commands")?,
        rejected_commands: o.u64("rejected_commands")?,
        send_failures: o.u64("send_failures")?,
        foreign_samples: o.u64("foreign_samples")?,
        link_reopens: o.u64("link_reopens")?,
        unchecked_actions: o.u64("unchecked_actions")?,
        // The lock's fields came to the log after the lock: a recording without them reads
        // as free, 0 (anything else missing is still an error).
        lock_state: o.absent_as_zero("lock_state", Obj::u32)?,
        lock_phase_error_ns: o.absent_as_zero("lock_phase_error_ns", Obj::i32)?,
        lock_lead_ns: o.absent_as_zero("lock_lead_ns", Obj::u64)?,
        lock_losses: o.absent_as_zero("lock_losses", Obj::u64)?,
    })
}

fn latency(o: &Obj<'_>) -> R<LatencySnapshot> {
    Ok(LatencySnapshot {
        header: o.header()?,
        stage: fixed_str(o.str("stage")?),
        count: o.u64("count")?,
        min_ns: o.u64("min_ns")?,
        p50_ns: o.u64("p50_ns")?,
        p90_ns: o.u64("p90_ns")?,
        p99_ns: o.u64("p99_ns")?,
        p999_ns: o.u64("p999_ns")?,
        max_ns: o.u64("max_ns")?,
        mean_ns: o.u64("mean_ns")?,
        interval_count: o.u64("interval_count")?,
        interval_ns: o.u64("interval_ns")?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sample of each topic with every field set to a value of its own.
    fn busy_samples() -> Vec<Sample> {
        let h = |k: u64| Header {
            seq: 7 + k,
            sample_time_ns: 1_000_000_123 + k,
            publish_time_ns: 1_000_000_456 + k,
            publisher: PublisherId(0x0003_0001),
            layout_version: shm_types::LAYOUT_VERSION,
        };
        let mut js = JointState {
            header: h(2),
            board_time_us: 99,
            crc_errors: 3,
            framing_errors: 4,
            ..Default::default()
        };
        for (i, j) in js.joints.iter_mut().enumerate() {
            j.q_rad = 0.1 * i as f32 - 0.2;
            j.dq_rad_s = -1.5 + i as f32;
            j.torque_nm = 2.25;
            j.temperature_c = 31.5;
            j.status = i as u32;
            j.error_code = 0;
        }
        js.joints[2].dq_rad_s = f32::NAN;
        let mut cmd = JointCommand {
            header: h(3),
            mode: 2,
            policy_id: 0x6604_f588,
            action_seq: 41,
            tick: 12_345,
            ..Default::default()
        };
        cmd.joints[5].kp_nm_rad = 40.0;
        cmd.joints[1].q_des_rad = -0.75;
        vec![
            Sample::Imu(ImuSample {
                header: h(0),
                quat_wxyz: [0.9, 0.1, -0.2, 0.3],
                gyro_rad_s: [0.01, -0.02, 0.5],
                accel_m_s2: [0.1, 0.2, 9.81],
                device_time_us: 123_456_789,
                crc_errors: 1,
                framing_errors: 2,
            }),
            Sample::Joystick(JoystickState {
                header: h(1),
                vx_m_s: 0.5,
                vy_m_s: -0.25,
                yaw_rate_rad_s: 0.125,
                buttons: 5,
                connected: 1,
                ..Default::default()
            }),
            Sample::JointState(js),
            Sample::JointCommand(cmd),
            Sample::PolicyAction(PolicyAction {
                header: h(4),
                raw: [0.5, -0.5, 1.0, -1.0, 0.25, -0.25],
                q_target_rad: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6],
                policy_id: 0x6604_f588,
                flags: 1,
                obs_start_ns: 10,
                obs_built_ns: 20,
                inference_start_ns: 30,
                inference_end_ns: 40,
                imu_seq: 50,
                joint_seq: 60,
                command: [0.3, 0.0, -0.1],
                episode_step: 17,
            }),
            Sample::ControlStatus(every_status_field(h(5))),
            Sample::Latency(LatencySnapshot {
                header: h(6),
                stage: fixed_str("control_tick"),
                count: 100,
                min_ns: 1,
                p50_ns: 2,
                p90_ns: 3,
                p99_ns: 4,
                p999_ns: 5,
                max_ns: 6,
                mean_ns: 3,
                interval_count: 50,
                interval_ns: 1_000_000_000,
            }),
            Sample::Heartbeat(Heartbeat {
                header: h(7),
                process: fixed_str("control"),
                pid: 4242,
                state: 1,
                started_ns: 77,
                errors: 0,
            }),
            Sample::SwapRequest(SwapRequest {
                header: h(8),
                policy_id: 0x4491_d12e,
                from_policy_id: 0xced2_40d9,
            }),
            Sample::OperatorCommand(OperatorCommand {
                header: h(9),
                command: shm_types::operator_commands::ESTOP,
                ..Default::default()
            }),
        ]
    }

    /// A control status with every field set to a value of its own, none the default. Written
    /// without `..Default::default()`, so a field added to `ControlStatus` must be given one
    /// here before the tests compile.
    fn every_status_field(header: Header) -> ControlStatus {
        ControlStatus {
            header,
            state: 2,
            reason: 3,
            fault_flags: 0x41,
            active_policy_id: 0x6604_f588,
            state_since_ns: 1_000_000_001,
            ticks: 5000,
            missed_ticks: 5,
            overrun_ticks: 2,
            late_wakeup_ticks: 3,
            stale_actions: 11,
            invalid_actions: 12,
            policy_swaps: 13,
            estop_latched: 1,
            enable_source: 3,
            operator_commands: 14,
            rejected_commands: 15,
            send_failures: 16,
            foreign_samples: 17,
            link_reopens: 18,
            unchecked_actions: 9,
            lock_state: shm_types::lock_states::LOCKED,
            lock_phase_error_ns: -1234,
            lock_lead_ns: 180_000,
            lock_losses: 19,
        }
    }

    /// The field names of a struct, as written in its definition: the list compiles only
    /// while it names every field (a pattern without `..`), so it cannot fall behind.
    macro_rules! field_names {
        ($ty:ident { $($f:ident),* $(,)? }) => {{
            #[allow(dead_code)]
            fn every_field_named(m: $ty) {
                let $ty { $($f: _),* } = m;
            }
            [$(stringify!($f)),*]
        }};
    }

    #[test]
    fn the_control_status_json_carries_every_field_under_its_own_name() {
        let names = field_names!(ControlStatus {
            header,
            state,
            reason,
            fault_flags,
            active_policy_id,
            state_since_ns,
            ticks,
            missed_ticks,
            overrun_ticks,
            late_wakeup_ticks,
            stale_actions,
            invalid_actions,
            policy_swaps,
            estop_latched,
            enable_source,
            operator_commands,
            rejected_commands,
            send_failures,
            foreign_samples,
            link_reopens,
            unchecked_actions,
            lock_state,
            lock_phase_error_ns,
            lock_lead_ns,
            lock_losses,
        });
        let header_names = field_names!(Header {
            seq,
            sample_time_ns,
            publish_time_ns,
            publisher,
            layout_version,
        });
        let h = |k: u64| Header {
            seq: 7 + k,
            sample_time_ns: 1_000_000_123 + k,
            publish_time_ns: 1_000_000_456 + k,
            publisher: PublisherId(0x0003_0001),
            layout_version: shm_types::LAYOUT_VERSION,
        };
        let s = every_status_field(h(5));
        let v: Value = serde_json::from_slice(&json(&Sample::ControlStatus(s))).unwrap();
        for n in names {
            let x = &v[n];
            assert!(
                x.is_number() || x.is_object(),
                "control_status JSON lacks {n}: {v}"
            );
            // Every value is set (not 0), so a key written from another field shows.
            assert_ne!(x, &Value::from(0), "control_status.{n}: {v}");
        }
        for n in header_names {
            assert!(v["header"][n].is_number(), "header.{n} missing: {v}");
        }
        // Each key reads back into its own field: the message comes back equal.
        let back = Sample::from_json(5, &v).unwrap();
        let Sample::ControlStatus(back) = back else {
            panic!("not a control status")
        };
        assert_eq!(back, s);
        // Keys beyond the fields are only the names derived from codes.
        let obj = v.as_object().unwrap();
        let mut extra: Vec<&str> = obj
            .keys()
            .map(String::as_str)
            .filter(|k| !names.contains(k))
            .collect();
        extra.sort_unstable();
        assert_eq!(extra, ["lock_state_name", "reason_name", "state_name"]);
    }

    fn json(s: &Sample) -> Vec<u8> {
        let mut buf = Vec::new();
        s.write_json(&mut buf).unwrap();
        buf
    }

    #[test]
    fn every_topic_reads_back_as_the_message_it_was_written_from() {
        for s in busy_samples() {
            let i = s.topic_index();
            let v: Value = serde_json::from_slice(&json(&s)).unwrap();
            let back = Sample::from_json(i, &v).unwrap();
            assert_eq!(back.topic_index(), i);
            // Same JSON again: every field came back (the NaN as NaN, written null again).
            assert_eq!(
                String::from_utf8(json(&back)).unwrap(),
                String::from_utf8(json(&s)).unwrap()
            );
        }
        let v: Value = serde_json::from_slice(&json(&busy_samples()[2])).unwrap();
        let Sample::JointState(js) = Sample::from_json(2, &v).unwrap() else {
            panic!("not a joint state")
        };
        assert!(js.joints[2].dq_rad_s.is_nan());
        assert_eq!(js.joints[1].q_rad, 0.1 * 1.0 - 0.2);
    }

    #[test]
    fn a_bad_message_names_the_key() {
        let s = &busy_samples()[2];
        let mut v: Value = serde_json::from_slice(&json(s)).unwrap();
        v["joints"][3]["status"] = Value::from(-1);
        let e = Sample::from_json(2, &v).unwrap_err();
        assert_eq!(
            e.to_string(),
            "joint_state: joints[3].status: not an unsigned integer"
        );
        v["joints"] = Value::from(vec![1, 2]);
        let e = Sample::from_json(2, &v).unwrap_err();
        assert_eq!(e.to_string(), "joint_state: joints: 2 items, not 6");
        let mut v: Value = serde_json::from_slice(&json(&busy_samples()[5])).unwrap();
        v["header"].as_object_mut().unwrap().remove("seq");
        let e = Sample::from_json(5, &v).unwrap_err();
        assert_eq!(e.to_string(), "control_status: header.seq: missing");
        v["header"] = Value::from(3);
        let e = Sample::from_json(5, &v).unwrap_err();
        assert_eq!(e.path, "header");
        let e = Sample::from_json(0, &Value::from("x")).unwrap_err();
        assert_eq!(e.to_string(), "imu: (message): not a JSON object");
        v["state"] = Value::from(1u64 << 40);
        assert!(Sample::from_json(5, &v).is_err());
        let mut v: Value = serde_json::from_slice(&json(&busy_samples()[5])).unwrap();
        v["lock_phase_error_ns"] = Value::from(1i64 << 40);
        let e = Sample::from_json(5, &v).unwrap_err();
        assert_eq!(
            e.to_string(),
            "control_status: lock_phase_error_ns: beyond 32 bits"
        );
        v["lock_phase_error_ns"] = Value::from(-5);
        v.as_object_mut().unwrap().remove("ticks");
        let e = Sample::from_json(5, &v).unwrap_err();
        assert_eq!(e.to_string(), "control_status: ticks: missing");
    }

    #[test]
    fn a_recording_from_before_the_lock_fields_reads_them_as_free() {
        let mut v: Value = serde_json::from_slice(&json(&busy_samples()[5])).unwrap();
        for key in [
            "lock_state",
            "lock_state_name",
            "lock_phase_error_ns",
            "lock_lead_ns",
            "lock_losses",
        ] {
            v.as_object_mut().unwrap().remove(key);
        }
        let Sample::ControlStatus(s) = Sample::from_json(5, &v).unwrap() else {
            panic!("not a control status");
        };
        assert_eq!(
            (
                s.lock_state,
                s.lock_phase_error_ns,
                s.lock_lead_ns,
                s.lock_losses
            ),
            (shm_types::lock_states::FREE, 0, 0, 0)
        );
        // Present but wrong is still refused.
        v["lock_losses"] = Value::from(-1);
        assert!(Sample::from_json(5, &v).is_err());
    }
}
