//! The status LED: a WS2812 on PA7, driven by SPI6's MOSI. Each WS2812 bit is one SPI byte
//! at [`SPI_HZ`] (133 ns per SPI bit): `0b1100_0000` is a 0 (267 ns high), `0b1111_1100` a 1
//! (800 ns high), inside the WS2812's ±150 ns around 400 and 800 ns. Trailing zero bytes
//! hold the line low past the 50 µs reset.
//!
//! | board state | LED |
//! | --- | --- |
//! | `Active` (commands arrive, some joint powered) | green |
//! | `Disabled` (commands arrive, every joint off) | blue |
//! | `TimedOut` (no command for 20 ms, damping; also after boot) | yellow, blinking at 1 Hz |
//! | `Fault` (a motor silent or in error, or CAN failing) | red, blinking at 4 Hz |

use embassy_stm32::mode::Blocking;
use embassy_stm32::spi::Spi;
use embassy_stm32::spi::mode::Master;
use lower_board::board::LedState;

/// SPI6 clock: 120 MHz APB4 divided by 16.
pub const SPI_HZ: u32 = 7_500_000;
/// How often the LED is refreshed, µs.
pub const PERIOD_US: u64 = 50_000;

const ZERO: u8 = 0b1100_0000;
const ONE: u8 = 0b1111_1100;
/// 60 µs of low line at 133 ns per bit.
const RESET_BYTES: usize = 57;

/// The LED.
pub struct Ws2812 {
    spi: Spi<'static, Blocking, Master>,
    buf: [u8; 24 + RESET_BYTES],
}

/// Green, red, blue (the WS2812's byte order), dim.
fn colour(state: LedState, now_us: u64) -> [u8; 3] {
    let blink = |period_us: u64| (now_us / (period_us / 2)).is_multiple_of(2);
    match state {
        LedState::Active => [24, 0, 0],
        LedState::Disabled => [0, 0, 24],
        LedState::TimedOut if blink(1_000_000) => [16, 24, 0],
        LedState::Fault if blink(250_000) => [0, 32, 0],
        LedState::TimedOut | LedState::Fault => [0, 0, 0],
    }
}

impl Ws2812 {
    /// An LED behind `spi` (TX only).
    pub fn new(spi: Spi<'static, Blocking, Master>) -> Ws2812 {
        Ws2812 {
            spi,
            buf: [0; 24 + RESET_BYTES],
        }
    }

    /// Show `state` (blinking by `now_us`). 81 bytes of SPI, about 90 µs, blocking.
    pub fn show(&mut self, state: LedState, now_us: u64) {
        for (i, byte) in colour(state, now_us).iter().enumerate() {
            for bit in 0..8 {
                self.buf[i * 8 + bit] = if byte & (0x80 >> bit) != 0 { ONE } else { ZERO };
            }
        }
        // An LED that cannot be written changes nothing else.
        let _ = self.spi.blocking_write(&self.buf);
    }
}
