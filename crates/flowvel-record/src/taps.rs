//! Pass-through wrappers that show the recorder what the loop reads and
//! writes, at the loop's boundary: the loop itself is unchanged, and with no
//! recorder they cost one branch.

use std::io;
use std::rc::Rc;

use embedded_hal::i2c::{ErrorType, I2c, Operation};
use flowvel_mavlink::Transport;
use flowvel_runtime::{Frame, FrameSource};

use crate::Recorder;

/// The autopilot link, recorded both ways.
#[derive(Debug)]
pub struct RecTransport<T> {
    pub inner: T,
    pub rec: Option<Rc<Recorder>>,
}

impl<T> RecTransport<T> {
    pub fn new(inner: T, rec: Option<Rc<Recorder>>) -> Self {
        Self { inner, rec }
    }
}

impl<T: Transport> Transport for RecTransport<T> {
    fn read_nb(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read_nb(buf)?;
        if let (Some(r), true) = (&self.rec, n > 0) {
            r.rx(&buf[..n.min(buf.len())]);
        }
        Ok(n)
    }
    fn write_frame(&mut self, frame: &[u8]) -> io::Result<()> {
        let res = self.inner.write_frame(frame);
        if let (Some(r), true) = (&self.rec, res.is_ok()) {
            r.tx(frame);
        }
        res
    }
    fn is_connected(&self) -> bool {
        self.inner.is_connected()
    }
}

/// The sonar's bus: every transaction and what it read.
#[derive(Debug)]
pub struct RecI2c<I> {
    pub inner: I,
    pub rec: Option<Rc<Recorder>>,
}

impl<I> RecI2c<I> {
    pub fn new(inner: I, rec: Option<Rc<Recorder>>) -> Self {
        Self { inner, rec }
    }
}

impl<I: I2c> ErrorType for RecI2c<I> {
    type Error = I::Error;
}

impl<I: I2c> I2c for RecI2c<I> {
    fn transaction(&mut self, address: u8, ops: &mut [Operation<'_>]) -> Result<(), Self::Error> {
        let res = self.inner.transaction(address, ops);
        if let Some(r) = &self.rec {
            let mut data = [0u8; 8];
            let mut n = 0;
            let mut write = false;
            for op in ops.iter() {
                match op {
                    Operation::Read(b) => {
                        let k = b.len().min(8 - n);
                        data[n..n + k].copy_from_slice(&b[..k]);
                        n += k;
                    }
                    Operation::Write(_) => write = true,
                }
            }
            r.i2c(res.is_ok(), write && n == 0, &data[..n]);
        }
        res
    }
}

/// The camera, each frame recorded as the loop takes it.
#[derive(Debug)]
pub struct RecFrames<'a, F> {
    pub inner: &'a mut F,
    pub rec: Option<&'a Recorder>,
}

impl<F: FrameSource> FrameSource for RecFrames<'_, F> {
    fn take(&mut self) -> Option<Frame<'_>> {
        let dropped = self.inner.dropped();
        let f = self.inner.take()?;
        if let Some(r) = self.rec {
            r.frame(&f, dropped);
        }
        Some(f)
    }
    fn dropped(&self) -> u64 {
        self.inner.dropped()
    }
}
