//! MaxBotix I2CXL-MaxSonar-EZ4 (MB1242) driver (SPEC section 12).
//!
//! Protocol: write the single byte 0x51 to start a reading; about 80-100 ms
//! later read two bytes, high byte first: the range in centimetres. While
//! ranging the part ignores the bus (NACKs), and until the first range
//! command after power-up the bytes read are not a range. The driver never
//! sleeps: [`MaxSonar::start_ranging`] and [`MaxSonar::read_range`] are two
//! calls the loop schedules (or [`MaxSonar::poll`], which does what
//! ArduPilot's driver does: read when ready, start the next reading at
//! once). NACKs and timeouts are normal, counted events; a sensor without a
//! good reading for 300 ms is dead.
//!
//! The Raspberry Pi's I2C block mishandles clock stretching, which the
//! MB1242 uses above 50 kHz: run the bus at 50 kHz
//! (`dtparam=i2c_arm=on,i2c_arm_baudrate=50000` in config.txt) or use the
//! `i2c-gpio` overlay. The bus itself (linux-embedded-hal's `I2cdev` on
//! `/dev/i2c-1`) is wired only in the binary.

#![no_std]

use embedded_hal::i2c::{Error as _, ErrorKind, I2c, NoAcknowledgeSource};

/// Factory 7-bit address (0xE0 / 0xE1 in 8-bit form).
pub const DEFAULT_ADDRESS: u8 = 0x70;
/// Command byte: take a range reading.
pub const RANGE_COMMAND: u8 = 0x51;
/// Unlock bytes of the address change, followed by the new 8-bit address.
pub const ADDRESS_UNLOCK: [u8; 2] = [170, 165];
/// Earliest read after the range command, microseconds.
pub const CONVERSION_US: u64 = 80_000;
/// No good reading for this long: the sensor is dead (ArduPilot's rule).
pub const DEAD_AFTER_US: u64 = 300_000;
/// Speed of sound at 20 C, m/s: the echo of a range r returns after 2r/c.
const SOUND_M_S: f64 = 343.0;

/// Range limits of the part, centimetres.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Closer objects read as this (20 cm; some sheets say 25).
    pub min_cm: u16,
    /// Farthest reading: the part reports it when nothing echoes closer.
    pub max_cm: u16,
}

impl Default for Limits {
    fn default() -> Self {
        Self { min_cm: 20, max_cm: 765 }
    }
}

/// What a reading says.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reading {
    /// A range inside the limits.
    Range(RangeSample),
    /// At or below the minimum: something is closer than the part can tell.
    BelowMinimum(RangeSample),
    /// At the maximum: no echo inside the range.
    NoEcho,
    /// Bytes that are not a range (zero, or above the maximum): counted, ignored.
    Invalid { raw: u16 },
}

/// A range and the time it was valid: the echo's return, on the caller's clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeSample {
    pub range_cm: u16,
    /// Microseconds on the clock passed to the calls.
    pub stamp_us: u64,
}

impl RangeSample {
    pub fn range_m(&self) -> f64 {
        f64::from(self.range_cm) / 100.0
    }
}

/// Errors of the driver. `Bus` carries the HAL's error; NACKs are also
/// counted in [`Stats`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Error<E> {
    Bus(E),
    /// `read_range` before the conversion time has passed.
    NotReady {
        remaining_us: u64,
    },
    /// `read_range` with no reading started (after power-up the bytes are not a range).
    NotStarted,
    /// An address the part cannot take.
    BadAddress(u8),
}

/// Counters of everything that happened, for health and the doctor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Stats {
    pub starts: u32,
    pub reads: u32,
    pub ranges: u32,
    pub below_minimum: u32,
    pub no_echo: u32,
    pub invalid: u32,
    /// NACKs and other bus errors (the part NACKs while ranging).
    pub nacks: u32,
    pub bus_errors: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Idle,
    Ranging { since_us: u64 },
}

/// The driver; owns the bus until [`MaxSonar::destroy`].
#[derive(Debug)]
pub struct MaxSonar<I2C> {
    i2c: I2C,
    address: u8,
    limits: Limits,
    state: State,
    created_us: u64,
    last_good_us: Option<u64>,
    stats: Stats,
}

fn is_nack(kind: ErrorKind) -> bool {
    matches!(
        kind,
        ErrorKind::NoAcknowledge(
            NoAcknowledgeSource::Address | NoAcknowledgeSource::Data | NoAcknowledgeSource::Unknown
        )
    )
}

impl<I2C: I2c> MaxSonar<I2C> {
    /// A driver for the part at `address` (7-bit); `now_us` starts the dead-sensor clock.
    pub fn new(i2c: I2C, address: u8, now_us: u64) -> Self {
        Self::with_limits(i2c, address, Limits::default(), now_us)
    }

    pub fn with_limits(i2c: I2C, address: u8, limits: Limits, now_us: u64) -> Self {
        Self {
            i2c,
            address,
            limits,
            state: State::Idle,
            created_us: now_us,
            last_good_us: None,
            stats: Stats::default(),
        }
    }

    pub fn stats(&self) -> Stats {
        self.stats
    }

    pub fn address(&self) -> u8 {
        self.address
    }

    /// Gives the bus back.
    pub fn destroy(self) -> I2C {
        self.i2c
    }

    fn count_bus_error(&mut self, e: &I2C::Error) {
        if is_nack(e.kind()) {
            self.stats.nacks += 1;
        } else {
            self.stats.bus_errors += 1;
        }
    }

    /// Sends the range command. A NACK (for example while a previous reading
    /// is still running) is counted and returned; the state is unchanged.
    pub fn start_ranging(&mut self, now_us: u64) -> Result<(), Error<I2C::Error>> {
        match self.i2c.write(self.address, &[RANGE_COMMAND]) {
            Ok(()) => {
                self.stats.starts += 1;
                self.state = State::Ranging { since_us: now_us };
                Ok(())
            }
            Err(e) => {
                self.count_bus_error(&e);
                Err(Error::Bus(e))
            }
        }
    }

    /// Whether a reading is under way and old enough to be read.
    pub fn ready(&self, now_us: u64) -> bool {
        matches!(self.state, State::Ranging { since_us } if now_us.saturating_sub(since_us) >= CONVERSION_US)
    }

    /// Reads the range of the reading started earlier. A NACK means the part
    /// is still ranging: counted, and the reading stays pending.
    pub fn read_range(&mut self, now_us: u64) -> Result<Reading, Error<I2C::Error>> {
        let since = match self.state {
            State::Idle => return Err(Error::NotStarted),
            State::Ranging { since_us } => since_us,
        };
        let elapsed = now_us.saturating_sub(since);
        if elapsed < CONVERSION_US {
            return Err(Error::NotReady { remaining_us: CONVERSION_US - elapsed });
        }
        let mut buf = [0u8; 2];
        if let Err(e) = self.i2c.read(self.address, &mut buf) {
            self.count_bus_error(&e);
            return Err(Error::Bus(e));
        }
        self.stats.reads += 1;
        self.state = State::Idle;
        let raw = u16::from_be_bytes(buf);
        // The echo of range r is back 2r/c after the ping, at the start of ranging.
        let stamp = |cm: u16| since + (f64::from(cm) / 100.0 * 2.0 / SOUND_M_S * 1e6) as u64;
        let reading = if raw == 0 || raw > self.limits.max_cm {
            self.stats.invalid += 1;
            Reading::Invalid { raw }
        } else if raw == self.limits.max_cm {
            self.stats.no_echo += 1;
            Reading::NoEcho
        } else if raw <= self.limits.min_cm {
            self.stats.below_minimum += 1;
            Reading::BelowMinimum(RangeSample { range_cm: raw, stamp_us: stamp(raw) })
        } else {
            self.stats.ranges += 1;
            Reading::Range(RangeSample { range_cm: raw, stamp_us: stamp(raw) })
        };
        if matches!(reading, Reading::Range(_) | Reading::BelowMinimum(_) | Reading::NoEcho) {
            // A valid answer, even "nothing in range", shows the part is alive.
            self.last_good_us = Some(now_us);
        }
        Ok(reading)
    }

    /// One scheduler step: start a reading when idle; when one is ready,
    /// read it and start the next at once. Returns a reading when one was
    /// read; bus errors are counted and returned, and the next call retries.
    pub fn poll(&mut self, now_us: u64) -> Result<Option<Reading>, Error<I2C::Error>> {
        match self.state {
            State::Idle => self.start_ranging(now_us).map(|()| None),
            State::Ranging { .. } if self.ready(now_us) => {
                let r = self.read_range(now_us)?;
                // The next reading starts now; a NACK here is retried next call.
                let _ = self.start_ranging(now_us);
                Ok(Some(r))
            }
            State::Ranging { .. } => Ok(None),
        }
    }

    /// No valid answer for [`DEAD_AFTER_US`] (counted from construction
    /// until the first one).
    pub fn is_dead(&self, now_us: u64) -> bool {
        now_us.saturating_sub(self.last_good_us.unwrap_or(self.created_us)) > DEAD_AFTER_US
    }

    /// Changes the part's address (7-bit `new`): 170, 165, then the new
    /// address in 8-bit form. The part refuses 0x00, 0x50, 0xA4 and 0xAA
    /// (8-bit); so do we.
    pub fn change_address(&mut self, new: u8) -> Result<(), Error<I2C::Error>> {
        let eight = new.checked_shl(1).filter(|_| new < 0x80).ok_or(Error::BadAddress(new))?;
        if matches!(eight, 0x00 | 0x50 | 0xA4 | 0xAA) || !(0x08..=0x77).contains(&new) {
            return Err(Error::BadAddress(new));
        }
        match self.i2c.write(self.address, &[ADDRESS_UNLOCK[0], ADDRESS_UNLOCK[1], eight]) {
            Ok(()) => {
                self.address = new;
                Ok(())
            }
            Err(e) => {
                self.count_bus_error(&e);
                Err(Error::Bus(e))
            }
        }
    }
}
