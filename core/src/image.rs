//! Images: RGB8, metric depth (f32 metres, invalid = NaN) and instance ids (u16), all
//! row-major with the top-left pixel first.

use serde::{Deserialize, Serialize};

/// What went wrong building an image from raw parts.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ImageError {
    #[error("{what}: {width_px}x{height_px} needs {expected} values, got {got}")]
    SizeMismatch { what: &'static str, width_px: u32, height_px: u32, expected: usize, got: usize },
}

macro_rules! plane {
    ($(#[$doc:meta])* $name:ident, $t:ty, $channels:expr, $what:expr) => {
        $(#[$doc])*
        #[derive(Clone, PartialEq, Serialize, Deserialize)]
        pub struct $name {
            pub width_px: u32,
            pub height_px: u32,
            pub data: Vec<$t>,
        }

        impl std::fmt::Debug for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                write!(f, "{}({}x{})", stringify!($name), self.width_px, self.height_px)
            }
        }

        impl $name {
            /// Values per pixel.
            pub const CHANNELS: usize = $channels;

            /// An image filled with one value.
            pub fn filled(width_px: u32, height_px: u32, value: $t) -> Self {
                Self {
                    width_px,
                    height_px,
                    data: vec![value; width_px as usize * height_px as usize * $channels],
                }
            }

            /// An image from raw row-major values; the length must match the size.
            pub fn from_raw(width_px: u32, height_px: u32, data: Vec<$t>) -> Result<Self, ImageError> {
                // Sizes may come from the wire: an overflowing product matches no data.
                let expected = (width_px as usize)
                    .checked_mul(height_px as usize)
                    .and_then(|n| n.checked_mul($channels))
                    .unwrap_or(usize::MAX);
                if data.len() != expected {
                    return Err(ImageError::SizeMismatch {
                        what: $what,
                        width_px,
                        height_px,
                        expected,
                        got: data.len(),
                    });
                }
                Ok(Self { width_px, height_px, data })
            }

            /// Index of the first value of pixel (col, row).
            #[inline]
            pub fn index(&self, col: u32, row: u32) -> usize {
                (row as usize * self.width_px as usize + col as usize) * $channels
            }

            pub fn pixel_count(&self) -> usize {
                self.width_px as usize * self.height_px as usize
            }
        }
    };
}

plane!(
    /// An 8-bit RGB image, 3 bytes per pixel.
    Rgb8Image, u8, 3, "rgb8"
);
plane!(
    /// Metric depth along the camera's optical axis (z), metres; NaN where unknown.
    DepthImage, f32, 1, "depth"
);
plane!(
    /// Instance ids per pixel (see the world's id table; 0 is nothing).
    InstanceImage, u16, 1, "instance"
);

impl Rgb8Image {
    pub fn get(&self, col: u32, row: u32) -> [u8; 3] {
        let i = self.index(col, row);
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    pub fn put(&mut self, col: u32, row: u32, rgb: [u8; 3]) {
        let i = self.index(col, row);
        self.data[i..i + 3].copy_from_slice(&rgb);
    }
}

impl DepthImage {
    pub fn get(&self, col: u32, row: u32) -> f32 {
        self.data[self.index(col, row)]
    }
}

impl InstanceImage {
    pub fn get(&self, col: u32, row: u32) -> u16 {
        self.data[self.index(col, row)]
    }

    /// The pixel of instance `id` nearest to the centroid of its mask (on the mask even
    /// when the centroid is not, as for an L shape), as `(col, row)`; `None` when the
    /// instance has no pixel.
    pub fn visible_pixel(&self, id: u16) -> Option<(u32, u32)> {
        let w = self.width_px as usize;
        let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
        for (i, &v) in self.data.iter().enumerate() {
            if v == id {
                sx += (i % w) as f64;
                sy += (i / w) as f64;
                n += 1;
            }
        }
        if n == 0 {
            return None;
        }
        let (cx, cy) = (sx / n as f64, sy / n as f64);
        let mut best: Option<(f64, usize)> = None;
        for (i, &v) in self.data.iter().enumerate() {
            if v == id {
                let d = ((i % w) as f64 - cx).hypot((i / w) as f64 - cy);
                if best.is_none_or(|b| d < b.0) {
                    best = Some((d, i));
                }
            }
        }
        best.map(|(_, i)| ((i % w) as u32, (i / w) as u32))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn from_raw_checks_size() {
        assert!(Rgb8Image::from_raw(2, 2, vec![0; 12]).is_ok());
        let err = DepthImage::from_raw(2, 2, vec![0.0; 3]).unwrap_err();
        assert_eq!(err.to_string(), "depth: 2x2 needs 4 values, got 3");
        let mut img = Rgb8Image::filled(3, 2, 0);
        img.put(2, 1, [1, 2, 3]);
        assert_eq!(img.get(2, 1), [1, 2, 3]);
        assert_eq!(img.data[15..18], [1, 2, 3]);
    }
}
