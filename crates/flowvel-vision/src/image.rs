//! Grey images: a borrowed view with stride (a camera's Y plane, zero-copy)
//! and an owned buffer.

use crate::VisionError;

/// A borrowed 8-bit grey image; rows are `stride` bytes apart.
#[derive(Debug, Clone, Copy)]
pub struct GrayView<'a> {
    data: &'a [u8],
    width: usize,
    height: usize,
    stride: usize,
}

impl<'a> GrayView<'a> {
    pub fn new(data: &'a [u8], width: usize, height: usize, stride: usize) -> Result<Self, VisionError> {
        if width == 0 || height == 0 || stride < width {
            return Err(VisionError::BadParameter("image width, height and stride"));
        }
        let need = stride * (height - 1) + width;
        if data.len() < need {
            return Err(VisionError::BufferTooSmall { len: data.len(), width, height, stride });
        }
        Ok(Self { data, width, height, stride })
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Row `y` (exactly `width` bytes).
    #[inline]
    pub fn row(&self, y: usize) -> &'a [u8] {
        &self.data[y * self.stride..y * self.stride + self.width]
    }

    #[inline]
    pub fn get(&self, x: usize, y: usize) -> u8 {
        self.data[y * self.stride + x]
    }
}

/// An owned, tightly packed grey image.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GrayImage {
    pub data: Vec<u8>,
    pub width: usize,
    pub height: usize,
}

impl GrayImage {
    pub fn new(width: usize, height: usize) -> Self {
        Self { data: vec![0; width * height], width, height }
    }

    pub fn from_fn(width: usize, height: usize, mut f: impl FnMut(usize, usize) -> u8) -> Self {
        let mut img = Self::new(width, height);
        for y in 0..height {
            for x in 0..width {
                img.data[y * width + x] = f(x, y);
            }
        }
        img
    }

    pub fn view(&self) -> GrayView<'_> {
        GrayView { data: &self.data, width: self.width, height: self.height, stride: self.width }
    }
}
