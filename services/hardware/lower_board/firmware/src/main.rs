//! Firmware for the DM-MC02 lower board (DAMIAO, STM32H723VGT6): USB CDC-ACM to the host
//! computer, FDCAN1 and FDCAN2 (classic CAN, 1 Mbit/s) to the six EC-A8112 actuators, and in
//! between the `lower_board` crate's [`Board`], the same code the host's tests and the
//! simulator run. Everything the board decides (cycles, motor modes, zeroing, the 20 ms command
//! timeout, silence and faults, feedback) is in that crate; this file only moves bytes, frames
//! and time between it and the peripherals.
//!
//! Tasks (one thread-mode executor, no priorities needed at these rates):
//!
//! - `usb_device`: the USB stack.
//! - `usb_io`: host packets (≤ 64 bytes) into [`HOST_RX`], and [`HOST_TX`] to the host in
//!   64-byte packets, a zero-length packet after a transfer that fills its last packet.
//! - `can_rx` (one per bus): received frames and bus errors into [`CAN_RX`].
//! - `main`: brings up the clocks, outputs, LED, USB and CAN in turn, starts the tasks and
//!   the watchdog, then runs the board loop (`board_loop`): waits for host bytes, a CAN
//!   frame or the board's next deadline (at most [`config::MAX_SLEEP_US`]), feeds the board,
//!   polls it, pets the watchdog and shows the board's state on the LED.
//!
//! Board facts (CubeMX projects for the DM-MC02, see README): HSE 24 MHz, SYSCLK 480 MHz;
//! USB_OTG_HS with its embedded full-speed PHY on PA11/PA12, no VBUS sense; FDCAN1 RX PD0 /
//! TX PD1, FDCAN2 RX PB5 / TX PB6 (FDCAN3 PD12/PD13 unused); 24 V outputs PC14, PC13 and 5 V
//! PC15, active high; a WS2812 LED on PA7 (SPI6 MOSI).

#![no_std]
#![no_main]

mod config;
mod led;

use embassy_executor::Spawner;
use embassy_futures::join::join;
use embassy_futures::select::{Either3, select3};
use embassy_stm32::can::config::TxBufferMode;
use embassy_stm32::can::{
    self, BufferedCan, BufferedCanReceiver, BufferedCanSender, CanConfigurator, Frame, RxBuf, TxBuf,
};
use embassy_stm32::gpio::{Level, Output, Speed};
use embassy_stm32::time::Hertz;
use embassy_stm32::usb::{self, Driver};
use embassy_stm32::wdg::IndependentWatchdog;
use embassy_stm32::{Peri, bind_interrupts, peripherals, spi};
use embassy_sync::blocking_mutex::raw::CriticalSectionRawMutex;
use embassy_sync::channel::Channel;
use embassy_time::{Instant, Timer};
use embassy_usb::class::cdc_acm::{self, CdcAcmClass};
use embassy_usb::driver::EndpointError;
use embassy_usb::{Builder, UsbDevice};
use lower_board::board::{Board, BoardIo, CanFrame};
use lower_board::protocol::MAX_FRAME_LEN;
use panic_halt as _;
use static_cell::StaticCell;

bind_interrupts!(struct Irqs {
    OTG_HS => usb::InterruptHandler<peripherals::USB_OTG_HS>;
    FDCAN1_IT0 => can::IT0InterruptHandler<peripherals::FDCAN1>;
    FDCAN1_IT1 => can::IT1InterruptHandler<peripherals::FDCAN1>;
    FDCAN2_IT0 => can::IT0InterruptHandler<peripherals::FDCAN2>;
    FDCAN2_IT1 => can::IT1InterruptHandler<peripherals::FDCAN2>;
});

type UsbDriver = Driver<'static, peripherals::USB_OTG_HS>;

/// Full-speed bulk endpoint size.
const USB_MPS: usize = 64;

/// One USB packet from the host.
struct HostPacket {
    len: u8,
    data: [u8; USB_MPS],
}

/// One complete frame for the host.
struct HostFrame {
    len: u8,
    data: [u8; MAX_FRAME_LEN],
}

/// What a CAN bus delivered.
enum CanEvent {
    Frame(CanFrame),
    /// The controller reported an error (no ACK, stuff, CRC, error passive, bus off).
    Error,
}

/// Host packets waiting for the board loop. Eight packets: two whole commands.
static HOST_RX: Channel<CriticalSectionRawMutex, HostPacket, 8> = Channel::new();
/// Frames waiting for USB. Full: the newest frame is dropped (the host sees a `seq` gap).
static HOST_TX: Channel<CriticalSectionRawMutex, HostFrame, 8> = Channel::new();
/// Frames and errors from both buses. 32: five cycles' replies.
static CAN_RX: Channel<CriticalSectionRawMutex, CanEvent, 32> = Channel::new();

/// The board's side of the peripherals, for one poll.
struct Io<'a> {
    can: &'a mut [BufferedCanSender; 2],
}

impl BoardIo for Io<'_> {
    fn can_send(&mut self, frame: &CanFrame) -> bool {
        let Some(sender) = self.can.get_mut(usize::from(frame.bus)) else {
            return false;
        };
        let Some(id) = embedded_can::StandardId::new(frame.id) else {
            return false;
        };
        match Frame::new_standard(id.as_raw(), frame.payload()) {
            Ok(f) => sender.try_write(f).is_ok(),
            Err(_) => false,
        }
    }

    fn host_send(&mut self, bytes: &[u8]) {
        let mut f = HostFrame {
            len: 0,
            data: [0; MAX_FRAME_LEN],
        };
        let n = bytes.len().min(MAX_FRAME_LEN);
        f.data[..n].copy_from_slice(&bytes[..n]);
        f.len = n as u8;
        // A full queue means USB is not being read: dropping is all there is to do.
        let _ = HOST_TX.try_send(f);
    }
}

fn now_us() -> u64 {
    Instant::now().as_micros()
}

fn rcc_config() -> embassy_stm32::Config {
    use embassy_stm32::rcc::*;
    let mut config = embassy_stm32::Config::default();
    config.rcc.hsi = Some(HSIPrescaler::DIV1);
    config.rcc.csi = false;
    config.rcc.hse = Some(Hse {
        freq: Hertz::mhz(24),
        mode: HseMode::Oscillator,
    });
    // USB's 48 MHz from HSI48, trimmed by the CRS from the host's start-of-frame packets.
    config.rcc.hsi48 = Some(Hsi48Config {
        sync_from_usb: true,
    });
    config.rcc.pll1 = Some(Pll {
        source: PllSource::HSE,
        prediv: PllPreDiv::DIV2,  // 12 MHz reference
        mul: PllMul::MUL40,       // 480 MHz VCO
        divp: Some(PllDiv::DIV1), // 480 MHz SYSCLK
        divq: Some(PllDiv::DIV4), // 120 MHz FDCAN kernel clock
        divr: None,
    });
    config.rcc.sys = Sysclk::PLL1_P;
    config.rcc.d1c_pre = AHBPrescaler::DIV1;
    config.rcc.ahb_pre = AHBPrescaler::DIV2; // 240 MHz
    config.rcc.apb1_pre = APBPrescaler::DIV2; // 120 MHz
    config.rcc.apb2_pre = APBPrescaler::DIV2;
    config.rcc.apb3_pre = APBPrescaler::DIV2;
    config.rcc.apb4_pre = APBPrescaler::DIV2;
    config.rcc.voltage_scale = VoltageScale::Scale0;
    config.rcc.supply_config = SupplyConfig::LDO;
    config.rcc.mux.fdcansel = mux::Fdcansel::PLL1_Q;
    config.rcc.mux.usbsel = mux::Usbsel::HSI48;
    config
}

#[embassy_executor::main]
async fn main(spawner: Spawner) {
    let p = embassy_stm32::init(rcc_config());
    let mut board = boot_board();
    // Held for the life of the firmware: dropping an output would float its pin.
    let _power = PowerOutputs::on(p.PC14, p.PC13, p.PC15);
    let mut led = status_led(p.SPI6, p.PA5, p.PA7);
    let (usb, class) = usb_cdc_acm(p.USB_OTG_HS, p.PA12, p.PA11);
    let [can1, can2] = can_buses(p.FDCAN1, p.PD0, p.PD1, p.FDCAN2, p.PB5, p.PB6);
    let mut senders = [can1.writer(), can2.writer()];

    spawner.spawn(usb_device(usb).unwrap());
    spawner.spawn(usb_io(class).unwrap());
    spawner.spawn(can_rx(0, can1.reader()).unwrap());
    spawner.spawn(can_rx(1, can2.reader()).unwrap());

    let mut watchdog = IndependentWatchdog::new(p.IWDG1, config::WATCHDOG_US);
    watchdog.unleash();
    // By reference: values moved into the loop's future would also stay in this one's.
    board_loop(&mut board, &mut senders, &mut watchdog, &mut led).await
}

/// The board logic for [`config::BOARD`], or, if it refuses that wiring table, a halt.
fn boot_board() -> Board {
    // The board boots in damping, motor mode entered at its first cycle (PROTOCOL.md 8.2).
    match Board::new(config::BOARD, now_us()) {
        Ok(b) => b,
        // A wiring table the board logic refuses is a build mistake: stop here, LED dark,
        // nothing on CAN (the watchdog is not started yet).
        Err(_) => loop {
            cortex_m::asm::wfi();
        },
    }
}

/// The board's power outputs, held so they stay driven.
struct PowerOutputs {
    _power_24v_1: Output<'static>,
    _power_24v_2: Output<'static>,
    _power_5v: Output<'static>,
}

impl PowerOutputs {
    /// The two 24 V outputs as [`config::POWER_24V_AT_BOOT`] says, the 5 V output on.
    fn on(
        pc14: Peri<'static, peripherals::PC14>,
        pc13: Peri<'static, peripherals::PC13>,
        pc15: Peri<'static, peripherals::PC15>,
    ) -> PowerOutputs {
        let level = if config::POWER_24V_AT_BOOT {
            Level::High
        } else {
            Level::Low
        };
        let _power_24v_1 = Output::new(pc14, level, Speed::Low);
        let _power_24v_2 = Output::new(pc13, level, Speed::Low);
        // The 5 V output feeds accessories (the WS2812 on some revisions); on.
        let _power_5v = Output::new(pc15, Level::High, Speed::Low);
        PowerOutputs {
            _power_24v_1,
            _power_24v_2,
            _power_5v,
        }
    }
}

/// The status LED: SPI6 on PA7 (MOSI), PA5 (SCK, unconnected).
fn status_led(
    spi6: Peri<'static, peripherals::SPI6>,
    pa5: Peri<'static, peripherals::PA5>,
    pa7: Peri<'static, peripherals::PA7>,
) -> led::Ws2812 {
    let mut spi_config = spi::Config::default();
    spi_config.frequency = Hertz(led::SPI_HZ);
    led::Ws2812::new(spi::Spi::new_blocking_txonly(spi6, pa5, pa7, spi_config))
}

/// USB CDC-ACM on OTG_HS with its internal full-speed PHY: the device to run and the class
/// to talk through.
fn usb_cdc_acm(
    otg: Peri<'static, peripherals::USB_OTG_HS>,
    dp: Peri<'static, peripherals::PA12>,
    dm: Peri<'static, peripherals::PA11>,
) -> (
    UsbDevice<'static, UsbDriver>,
    CdcAcmClass<'static, UsbDriver>,
) {
    static EP_OUT_BUF: StaticCell<[u8; 256]> = StaticCell::new();
    let mut usb_config = usb::Config::default();
    usb_config.vbus_detection = false;
    let driver = Driver::new_fs(otg, Irqs, dp, dm, EP_OUT_BUF.init([0; 256]), usb_config);
    let mut device = embassy_usb::Config::new(0x1209, 0x0001);
    device.manufacturer = Some("apf");
    device.product = Some("DM-MC02 apf lower board");
    device.serial_number = Some(embassy_stm32::uid::uid_hex());
    device.max_power = 100;
    device.max_packet_size_0 = 64;
    static CONFIG_DESC: StaticCell<[u8; 256]> = StaticCell::new();
    static BOS_DESC: StaticCell<[u8; 64]> = StaticCell::new();
    static MSOS_DESC: StaticCell<[u8; 0]> = StaticCell::new();
    static CONTROL_BUF: StaticCell<[u8; 64]> = StaticCell::new();
    static CDC_STATE: StaticCell<cdc_acm::State<'static>> = StaticCell::new();
    let mut builder = Builder::new(
        driver,
        device,
        CONFIG_DESC.init([0; 256]),
        BOS_DESC.init([0; 64]),
        MSOS_DESC.init([0; 0]),
        CONTROL_BUF.init([0; 64]),
    );
    let class = CdcAcmClass::new(
        &mut builder,
        CDC_STATE.init(cdc_acm::State::new()),
        USB_MPS as u16,
    );
    (builder.build(), class)
}

/// One buffered CAN bus: queued frames on each side of the hardware FIFOs.
type CanBus = BufferedCan<'static, 8, 16>;

/// FDCAN1 (RX PD0, TX PD1) and FDCAN2 (RX PB5, TX PB6), classic frames at 1 Mbit/s,
/// buffered: the interrupt moves frames between the three-deep hardware FIFOs and these
/// queues.
fn can_buses(
    fdcan1: Peri<'static, peripherals::FDCAN1>,
    pd0: Peri<'static, peripherals::PD0>,
    pd1: Peri<'static, peripherals::PD1>,
    fdcan2: Peri<'static, peripherals::FDCAN2>,
    pb5: Peri<'static, peripherals::PB5>,
    pb6: Peri<'static, peripherals::PB6>,
) -> [CanBus; 2] {
    static TX1: StaticCell<TxBuf<8>> = StaticCell::new();
    static RX1: StaticCell<RxBuf<16>> = StaticCell::new();
    static TX2: StaticCell<TxBuf<8>> = StaticCell::new();
    static RX2: StaticCell<RxBuf<16>> = StaticCell::new();
    let can1 = buffered_1mbit(CanConfigurator::new(fdcan1, pd0, pd1, Irqs), &TX1, &RX1);
    let can2 = buffered_1mbit(CanConfigurator::new(fdcan2, pb5, pb6, Irqs), &TX2, &RX2);
    [can1, can2]
}

/// `can` at 1 Mbit/s with a FIFO transmit buffer, in normal mode, over the queues in `tx`
/// and `rx` (each taken once).
fn buffered_1mbit(
    mut can: CanConfigurator<'static>,
    tx: &'static StaticCell<TxBuf<8>>,
    rx: &'static StaticCell<RxBuf<16>>,
) -> CanBus {
    can.set_bitrate(1_000_000);
    let c = can.config().set_tx_buffer_mode(TxBufferMode::Fifo);
    can.set_config(c);
    can.into_normal_mode()
        .buffered(tx.init(TxBuf::new()), rx.init(RxBuf::new()))
}

/// The board loop: waits for host bytes, a CAN frame or the board's next deadline, feeds the
/// board, polls it, pets the watchdog and refreshes the LED every [`led::PERIOD_US`].
async fn board_loop(
    board: &mut Board,
    senders: &mut [BufferedCanSender; 2],
    watchdog: &mut IndependentWatchdog<'static, peripherals::IWDG1>,
    led: &mut led::Ws2812,
) -> ! {
    let mut next_led_us = 0u64;
    loop {
        wait_and_feed(board).await;
        let now = now_us();
        board.poll(now, &mut Io { can: senders });
        watchdog.pet();
        if now >= next_led_us {
            led.show(board.led(now), now);
            next_led_us = now + led::PERIOD_US;
        }
    }
}

/// Waits for host bytes, a CAN event or the board's next deadline (at most
/// [`config::MAX_SLEEP_US`] away), then feeds the board that and whatever else is queued.
async fn wait_and_feed(board: &mut Board) {
    let deadline = board
        .next_deadline_us()
        .min(now_us() + config::MAX_SLEEP_US);
    let wake = Timer::at(Instant::from_micros(deadline));
    match select3(HOST_RX.receive(), CAN_RX.receive(), wake).await {
        Either3::First(packet) => board.on_host_bytes(&packet.data[..packet.len.into()], now_us()),
        Either3::Second(event) => feed_can(board, event),
        Either3::Third(()) => {}
    }
    // Whatever else arrived meanwhile, without waiting.
    while let Ok(packet) = HOST_RX.try_receive() {
        board.on_host_bytes(&packet.data[..packet.len.into()], now_us());
    }
    while let Ok(event) = CAN_RX.try_receive() {
        feed_can(board, event);
    }
}

fn feed_can(board: &mut Board, event: CanEvent) {
    match event {
        CanEvent::Frame(f) => board.on_can_frame(&f, now_us()),
        CanEvent::Error => board.can_error(),
    }
}

#[embassy_executor::task]
async fn usb_device(mut device: UsbDevice<'static, UsbDriver>) -> ! {
    device.run().await
}

/// Host packets in, host frames out.
#[embassy_executor::task]
async fn usb_io(class: CdcAcmClass<'static, UsbDriver>) {
    let (mut tx, mut rx) = class.split();
    let receive = async {
        let mut buf = [0u8; USB_MPS];
        loop {
            rx.wait_connection().await;
            loop {
                match rx.read_packet(&mut buf).await {
                    Ok(n) => {
                        let mut packet = HostPacket {
                            len: n as u8,
                            data: [0; USB_MPS],
                        };
                        packet.data[..n].copy_from_slice(&buf[..n]);
                        // The board loop is never slower than USB; if it were, the packet
                        // is lost and the frame it belonged to fails its CRC (counted).
                        let _ = HOST_RX.try_send(packet);
                    }
                    Err(EndpointError::BufferOverflow) => {}
                    Err(EndpointError::Disabled) => break,
                }
            }
        }
    };
    let send = async {
        loop {
            tx.wait_connection().await;
            // What was queued for a host that went away is stale.
            HOST_TX.clear();
            loop {
                let frame = HOST_TX.receive().await;
                if write_transfer(&mut tx, &frame.data[..frame.len.into()])
                    .await
                    .is_err()
                {
                    break;
                }
            }
        }
    };
    join(receive, send).await;
}

/// One frame as 64-byte packets; a length that is a multiple of 64 ends with a zero-length
/// packet so the host does not hold it back (PROTOCOL.md section 2).
async fn write_transfer(
    tx: &mut cdc_acm::Sender<'static, UsbDriver>,
    data: &[u8],
) -> Result<(), EndpointError> {
    for chunk in data.chunks(USB_MPS) {
        tx.write_packet(chunk).await?;
    }
    if !data.is_empty() && data.len().is_multiple_of(USB_MPS) {
        tx.write_packet(&[]).await?;
    }
    Ok(())
}

/// One bus's received frames and errors, into [`CAN_RX`].
#[embassy_executor::task(pool_size = 2)]
async fn can_rx(bus: u8, rx: BufferedCanReceiver) {
    loop {
        let event = match rx.receive().await {
            Ok(envelope) => match envelope.frame.id() {
                embedded_can::Id::Standard(id) => {
                    let data = envelope.frame.data();
                    let mut frame = CanFrame {
                        bus,
                        id: id.as_raw(),
                        len: data.len().min(8) as u8,
                        data: [0; 8],
                    };
                    frame.data[..usize::from(frame.len)]
                        .copy_from_slice(&data[..usize::from(frame.len)]);
                    CanEvent::Frame(frame)
                }
                // The motors speak standard ids only.
                embedded_can::Id::Extended(_) => continue,
            },
            Err(_) => CanEvent::Error,
        };
        // Full: the board loop is behind; a lost reply shows as a motor not answering.
        let _ = CAN_RX.try_send(event);
    }
}
