//! Scripted bus transactions for every outcome (embedded-hal-mock; `.done()`
//! fails the test when an expected transaction did not happen).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use embedded_hal::i2c::{ErrorKind, NoAcknowledgeSource};
use embedded_hal_mock::eh1::i2c::{Mock, Transaction as T};
use flowvel_sonar::{Error, MaxSonar, Reading, DEFAULT_ADDRESS as A, RANGE_COMMAND as CMD};

const NACK: ErrorKind = ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address);

fn done(s: MaxSonar<Mock>) {
    s.destroy().done();
}

#[test]
fn range_in_limits_is_stamped_at_the_echo() {
    let mut s = MaxSonar::new(Mock::new(&[T::write(A, vec![CMD]), T::read(A, vec![0x00, 0x7B])]), A, 0);
    s.start_ranging(1_000).unwrap();
    match s.read_range(91_000).unwrap() {
        Reading::Range(r) => {
            assert_eq!(r.range_cm, 123);
            assert!((r.range_m() - 1.23).abs() < 1e-12);
            // 2 x 1.23 m / 343 m/s = 7.17 ms after the ping.
            assert_eq!(r.stamp_us, 1_000 + 7_172);
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(s.stats().ranges, 1);
    done(s);
}

#[test]
fn limits_are_typed_outcomes() {
    let script = [
        T::write(A, vec![CMD]),
        T::read(A, vec![0x00, 20]), // minimum
        T::write(A, vec![CMD]),
        T::read(A, vec![0x02, 0xFD]), // 765: nothing in range
        T::write(A, vec![CMD]),
        T::read(A, vec![0xFF, 0xFF]), // garbage
        T::write(A, vec![CMD]),
        T::read(A, vec![0x00, 0x00]), // zero
    ];
    let mut s = MaxSonar::new(Mock::new(&script), A, 0);
    let mut t = 0;
    let mut next = |s: &mut MaxSonar<Mock>| {
        s.start_ranging(t).unwrap();
        t += 100_000;
        s.read_range(t).unwrap()
    };
    assert!(matches!(next(&mut s), Reading::BelowMinimum(r) if r.range_cm == 20));
    assert_eq!(next(&mut s), Reading::NoEcho);
    assert_eq!(next(&mut s), Reading::Invalid { raw: 0xFFFF });
    assert_eq!(next(&mut s), Reading::Invalid { raw: 0 });
    let st = s.stats();
    assert_eq!((st.below_minimum, st.no_echo, st.invalid, st.ranges), (1, 1, 2, 0));
    done(s);
}

#[test]
fn too_early_and_power_up_reads_never_touch_the_bus() {
    let mut s = MaxSonar::new(Mock::new(&[T::write(A, vec![CMD])]), A, 0);
    // After power-up the bytes are not a range: refuse without reading.
    assert_eq!(s.read_range(10).unwrap_err(), Error::NotStarted);
    s.start_ranging(0).unwrap();
    assert_eq!(s.read_range(50_000).unwrap_err(), Error::NotReady { remaining_us: 30_000 });
    assert!(!s.ready(79_999) && s.ready(80_000));
    done(s);
}

#[test]
fn nack_while_ranging_is_counted_and_retried() {
    let script = [
        T::write(A, vec![CMD]),
        T::read(A, vec![0, 0]).with_error(NACK), // still ranging at 80 ms
        T::read(A, vec![0x00, 0x64]),            // ready at 95 ms
        T::write(A, vec![CMD]).with_error(NACK), // a start refused
        T::write(A, vec![CMD]),
    ];
    let mut s = MaxSonar::new(Mock::new(&script), A, 0);
    s.start_ranging(0).unwrap();
    assert!(matches!(s.read_range(80_000), Err(Error::Bus(_))));
    assert!(matches!(s.read_range(95_000).unwrap(), Reading::Range(r) if r.range_cm == 100));
    assert!(s.start_ranging(96_000).is_err());
    s.start_ranging(97_000).unwrap();
    let st = s.stats();
    assert_eq!((st.nacks, st.bus_errors, st.starts, st.reads), (2, 0, 2, 1));
    done(s);
}

#[test]
fn poll_schedules_like_ardupilot_and_the_dead_rule_holds() {
    let script = [
        T::write(A, vec![CMD]),
        T::read(A, vec![0x00, 0x96]),
        T::write(A, vec![CMD]),
        T::read(A, vec![0, 0]).with_error(ErrorKind::Other), // the bus fails
        T::read(A, vec![0, 0]).with_error(NACK),
        T::read(A, vec![0, 0]).with_error(NACK),
    ];
    let mut s = MaxSonar::new(Mock::new(&script), A, 0);
    assert_eq!(s.poll(0).unwrap(), None); // starts
    assert_eq!(s.poll(50_000).unwrap(), None); // not ready: no bus traffic
    assert!(matches!(s.poll(100_000).unwrap(), Some(Reading::Range(r)) if r.range_cm == 150)); // read + restart
    assert!(!s.is_dead(350_000));
    assert!(s.poll(200_000).is_err());
    assert!(s.poll(300_000).is_err());
    assert!(s.poll(400_000).is_err());
    assert!(s.is_dead(400_001), "300 ms without a good reading");
    let st = s.stats();
    assert_eq!((st.bus_errors, st.nacks), (1, 2));
    done(s);
    // Never answered at all: dead 300 ms after start.
    let s = MaxSonar::new(Mock::new(&[]), A, 1_000);
    assert!(!s.is_dead(301_000) && s.is_dead(301_001));
    done(s);
}

#[test]
fn address_change() {
    let mut s = MaxSonar::new(Mock::new(&[T::write(A, vec![170, 165, 0xE4]), T::write(0x72, vec![CMD])]), A, 0);
    s.change_address(0x72).unwrap();
    assert_eq!(s.address(), 0x72);
    s.start_ranging(0).unwrap();
    for bad in [0x28u8, 0x52, 0x55, 0x00, 0x80, 0x7F] {
        assert_eq!(s.change_address(bad).unwrap_err(), Error::BadAddress(bad));
    }
    done(s);
}

/// A bus answering every read with fixed bytes.
struct Fixed([u8; 2]);

impl embedded_hal::i2c::ErrorType for Fixed {
    type Error = ErrorKind;
}

impl embedded_hal::i2c::I2c for Fixed {
    fn transaction(&mut self, _addr: u8, ops: &mut [embedded_hal::i2c::Operation<'_>]) -> Result<(), Self::Error> {
        for op in ops {
            if let embedded_hal::i2c::Operation::Read(buf) = op {
                buf.copy_from_slice(&self.0[..buf.len()]);
            }
        }
        Ok(())
    }
}

#[test]
fn every_two_byte_answer_is_classified() {
    for raw in 0..=u16::MAX {
        let mut s = MaxSonar::new(Fixed(raw.to_be_bytes()), A, 0);
        s.start_ranging(0).unwrap();
        let r = s.read_range(100_000).unwrap();
        let ok = match r {
            Reading::Range(x) => x.range_cm == raw && raw > 20 && raw < 765,
            Reading::BelowMinimum(x) => x.range_cm == raw && (1..=20).contains(&raw),
            Reading::NoEcho => raw == 765,
            Reading::Invalid { raw: v } => v == raw && (raw == 0 || raw > 765),
        };
        assert!(ok, "{raw}: {r:?}");
    }
}
