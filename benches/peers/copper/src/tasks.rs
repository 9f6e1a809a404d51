//! The four stages as copper tasks, and the messages as copper payloads. The graphs name them
//! by path (`tasks::Sensor` in one process, `peers_copper::tasks::Sensor` split).

use cu29::bincode::de::{Decoder, read::Reader};
use cu29::bincode::enc::{Encoder, write::Writer};
use cu29::bincode::error::{DecodeError, EncodeError};
use cu29::bincode::{Decode, Encode};
use cu29::prelude::*;
use peers_common::pod::{Pod, as_bytes, from_bytes};
use peers_common::record::Results;
use peers_common::stages::{ControlStage, PolicyStage, SensorStage, SinkStage};
use peers_common::timing::{Grid, monotonic_ns};
use peers_common::{ImuSample, JointCommand, PolicyAction, SENSOR_PERIOD_NS, Window};
use std::sync::OnceLock;

static WARNINGS: OnceLock<Vec<String>> = OnceLock::new();

/// What the OS refused when the loop's thread was pinned: every stage's file names it.
pub fn set_warnings(w: Vec<String>) {
    let _ = WARNINGS.set(w);
}

fn cu(e: impl std::fmt::Display) -> CuError {
    CuError::from(e.to_string())
}

fn window() -> CuResult<Window> {
    Window::from_env().map_err(cu)
}

/// Stops the loop the way copper's own Ctrl-C handler does (it ends the loop after this
/// CopperList and stops every task, which writes its result file then).
fn stop_loop() {
    // SAFETY: raising a signal on this process; copper's handler for it is installed.
    unsafe { libc::raise(libc::SIGINT) };
}

/// How long the sensor keeps its loop running after its last sample (1 s of ticks): in a graph
/// split into processes its process has no sink to stop it, and the linger leaves the other
/// process time to take the last samples before the bridge's publisher goes away. In one
/// process the sink stops the loop first.
const SENSOR_LINGER_TICKS: u32 = 500;

/// How long the sink waits for a command once commands came (2 s): the producer has stopped
/// (in a split graph, a lost last sample must not hold the loop forever).
const SINK_IDLE_NS: u64 = 2_000_000_000;

fn write(results: &mut Results) -> CuResult<()> {
    results.warn(WARNINGS.get().cloned().unwrap_or_default());
    results.write().map(drop).map_err(cu)
}

/// Encodes and decodes a message as the bytes of its `#[repr(C)]` layout (copper logs every
/// payload), and gives it the traits copper asks of a payload.
macro_rules! payload {
    ($(#[$doc:meta])* $name:ident($ty:ty)) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, Default, Reflect)]
        pub struct $name(pub $ty);

        impl Encode for $name {
            fn encode<E: Encoder>(&self, encoder: &mut E) -> Result<(), EncodeError> {
                encoder.writer().write(as_bytes(&self.0))
            }
        }

        impl Decode<()> for $name {
            fn decode<D: Decoder<Context = ()>>(decoder: &mut D) -> Result<Self, DecodeError> {
                decode_pod(decoder).map($name)
            }
        }

        impl serde::Serialize for $name {
            fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_bytes(as_bytes(&self.0))
            }
        }

        impl<'de> serde::Deserialize<'de> for $name {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let bytes = <Vec<u8> as serde::Deserialize>::deserialize(d)?;
                from_bytes::<$ty>(&bytes).map($name).ok_or_else(|| {
                    serde::de::Error::invalid_length(bytes.len(), &stringify!($ty))
                })
            }
        }
    };
}

fn decode_pod<T: Pod, D: Decoder<Context = ()>>(decoder: &mut D) -> Result<T, DecodeError> {
    let mut buf = [0u8; 256];
    let bytes = buf
        .get_mut(..size_of::<T>())
        .ok_or(DecodeError::Other("message larger than 256 bytes"))?;
    decoder.claim_bytes_read(bytes.len())?;
    decoder.reader().read(bytes)?;
    from_bytes(bytes).ok_or(DecodeError::Other("message length"))
}

payload!(
    /// An IMU sample.
    Imu(ImuSample)
);
payload!(
    /// A policy action.
    Action(PolicyAction)
);
payload!(
    /// A joint command.
    Command(JointCommand)
);

/// The 500 Hz source. Copper calls it at the start of every CopperList, after its rate
/// limiter's sleep to the next 2 ms deadline; the lateness is taken against the same grid of
/// deadlines on copper's clock ([`Grid`]).
#[derive(Reflect)]
pub struct Sensor {
    #[reflect(ignore)]
    stage: SensorStage,
    #[reflect(ignore)]
    grid: Grid,
    after_last: u32,
}

impl Freezable for Sensor {}

impl CuSrcTask for Sensor {
    type Resources<'r> = ();
    type Output<'m> = output_msg!(Imu);

    fn new(_: Option<&ComponentConfig>, _: ()) -> CuResult<Self> {
        Ok(Sensor {
            stage: SensorStage::new(window()?),
            grid: Grid::default(),
            after_last: 0,
        })
    }

    fn process(&mut self, ctx: &CuContext, output: &mut Self::Output<'_>) -> CuResult<()> {
        if let Some(late) = self.grid.tick(ctx.now().as_nanos(), SENSOR_PERIOD_NS) {
            self.stage.woke(late);
        }
        match self.stage.sample() {
            Some(imu) => output.set_payload(Imu(imu)),
            None => {
                output.clear_payload();
                self.after_last += 1;
                if self.after_last == SENSOR_LINGER_TICKS {
                    stop_loop();
                }
            }
        }
        Ok(())
    }

    fn stop(&mut self, _: &CuContext) -> CuResult<()> {
        self.stage.results.set("missed_ticks", self.grid.missed);
        write(&mut self.stage.results)
    }
}

/// The 50 Hz policy: the network on every tenth sample, nothing sent on the others.
#[derive(Reflect)]
pub struct Policy {
    #[reflect(ignore)]
    stage: PolicyStage,
}

impl Freezable for Policy {}

impl CuTask for Policy {
    type Resources<'r> = ();
    type Input<'m> = input_msg!(Imu);
    type Output<'m> = output_msg!(Action);

    fn new(_: Option<&ComponentConfig>, _: ()) -> CuResult<Self> {
        Ok(Policy {
            stage: PolicyStage::new(window()?).map_err(|e| cu(format!("{e:#}")))?,
        })
    }

    fn process(
        &mut self,
        _: &CuContext,
        input: &Self::Input<'_>,
        output: &mut Self::Output<'_>,
    ) -> CuResult<()> {
        let now = monotonic_ns();
        match input.payload() {
            Some(imu) if SensorStage::for_policy(&imu.0) => {
                output.set_payload(Action(self.stage.step(&imu.0, now)));
            }
            _ => output.clear_payload(),
        }
        Ok(())
    }

    fn stop(&mut self, _: &CuContext) -> CuResult<()> {
        write(&mut self.stage.results)
    }
}

/// The 500 Hz control: the newest action applied to every sample, one command out.
#[derive(Reflect)]
pub struct Control {
    #[reflect(ignore)]
    stage: ControlStage,
}

impl Freezable for Control {}

impl CuTask for Control {
    type Resources<'r> = ();
    type Input<'m> = input_msg!('m, Imu, Action);
    type Output<'m> = output_msg!(Command);

    fn new(_: Option<&ComponentConfig>, _: ()) -> CuResult<Self> {
        Ok(Control {
            stage: ControlStage::new(window()?),
        })
    }

    fn process(
        &mut self,
        _: &CuContext,
        input: &Self::Input<'_>,
        output: &mut Self::Output<'_>,
    ) -> CuResult<()> {
        let now = monotonic_ns();
        let (imu, action) = *input;
        if let Some(a) = action.payload() {
            self.stage.on_action(a.0, now);
        }
        match imu.payload() {
            Some(imu) => {
                let cmd = self.stage.on_imu(&imu.0, now);
                output.set_payload(Command(cmd));
                self.stage.emitted(&cmd);
            }
            None => output.clear_payload(),
        }
        Ok(())
    }

    fn stop(&mut self, _: &CuContext) -> CuResult<()> {
        write(&mut self.stage.results)
    }
}

/// The recorder; once it has the command for the sensor's last sample, or nothing came for
/// 2 s after the first command, it stops the loop.
#[derive(Reflect)]
pub struct Sink {
    #[reflect(ignore)]
    stage: SinkStage,
    stopping: bool,
    last_ns: u64,
}

impl Freezable for Sink {}

impl CuSinkTask for Sink {
    type Resources<'r> = ();
    type Input<'m> = input_msg!(Command);

    fn new(_: Option<&ComponentConfig>, _: ()) -> CuResult<Self> {
        Ok(Sink {
            stage: SinkStage::new(window()?),
            stopping: false,
            last_ns: 0,
        })
    }

    fn process(&mut self, _: &CuContext, input: &Self::Input<'_>) -> CuResult<()> {
        let now = monotonic_ns();
        if let Some(cmd) = input.payload() {
            self.stage.on_command(&cmd.0, now);
            self.last_ns = now;
        }
        let idle = self.last_ns != 0 && now - self.last_ns > SINK_IDLE_NS;
        if (self.stage.done || idle) && !self.stopping {
            self.stopping = true;
            stop_loop();
        }
        Ok(())
    }

    fn stop(&mut self, _: &CuContext) -> CuResult<()> {
        write(&mut self.stage.results)
    }
}
