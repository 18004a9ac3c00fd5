//! RGB images in memory and their conversion to and from OpenCV matrices and image files.

use std::path::Path;

use opencv::core::{Mat, Size, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};

use crate::Error;

/// `len` bytes are a `width` x `height` interleaved RGB image.
fn check_rgb_len(width: usize, height: usize, len: usize) -> Result<(), Error> {
    if len != width * height * 3 {
        return Err(Error::Image(format!(
            "{len} bytes for a {width}x{height} RGB image"
        )));
    }
    Ok(())
}

/// An 8-bit interleaved RGB image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    /// Wraps interleaved RGB bytes; checks the length.
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self, Error> {
        check_rgb_len(width, height, data.len())?;
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// The image borrowed, for code that only reads it.
    pub fn view(&self) -> RgbView<'_> {
        RgbView {
            width: self.width,
            height: self.height,
            data: &self.data,
        }
    }

    /// A continuous 8UC3 matrix in RGB order (copied).
    pub fn to_mat_rgb(&self) -> Result<Mat, Error> {
        self.view().to_mat_rgb()
    }

    /// An 8UC1 grey matrix.
    pub fn to_gray(&self) -> Result<Mat, Error> {
        self.view().to_gray()
    }

    /// From an 8UC3 matrix in BGR order (as OpenCV reads files).
    pub fn from_mat_bgr(m: &Mat) -> Result<Self, Error> {
        if m.typ() != opencv::core::CV_8UC3 {
            return Err(Error::Image(format!(
                "expected an 8-bit 3-channel image, got type {}",
                m.typ()
            )));
        }
        let mut rgb = Mat::default();
        imgproc::cvt_color(m, &mut rgb, imgproc::COLOR_BGR2RGB, 0)?;
        let rgb = if rgb.is_continuous() {
            rgb
        } else {
            rgb.try_clone()?
        };
        Self::new(
            m.cols() as usize,
            m.rows() as usize,
            rgb.data_bytes()?.to_vec(),
        )
    }

    /// Reads a PNG/JPEG/... file; unreadable, empty or truncated (JPEG without its end marker)
    /// files are errors.
    pub fn read(path: &Path) -> Result<Self, Error> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        if bytes.is_empty() {
            return Err(Error::Image(format!("{}: empty file", path.display())));
        }
        if jpeg_is_truncated(&bytes) {
            // libjpeg decodes a cut file without an error, filling the rest with grey: a frame
            // that is partly not the scene must not be localized.
            return Err(Error::Image(format!(
                "{}: truncated JPEG (no end-of-image marker)",
                path.display()
            )));
        }
        let buf = Vector::<u8>::from_slice(&bytes);
        let m = imgcodecs::imdecode(&buf, imgcodecs::IMREAD_COLOR)
            .map_err(|e| Error::Image(format!("{}: cannot decode: {e}", path.display())))?;
        if m.empty() {
            return Err(Error::Image(format!(
                "{}: not a readable image",
                path.display()
            )));
        }
        Self::from_mat_bgr(&m)
    }

    /// Writes the image (format from the extension: .png, .jpg, ...).
    pub fn write(&self, path: &Path) -> Result<(), Error> {
        let rgb = self.to_mat_rgb()?;
        let mut bgr = Mat::default();
        imgproc::cvt_color(&rgb, &mut bgr, imgproc::COLOR_RGB2BGR, 0)?;
        let ok = imgcodecs::imwrite(path.to_string_lossy().as_ref(), &bgr, &Vector::new())?;
        if !ok {
            return Err(Error::Image(format!("cannot write {}", path.display())));
        }
        Ok(())
    }

    /// Encoded bytes in a format given by its extension (".png", ".jpg"); `quality` for JPEG.
    pub fn encode(&self, ext: &str, quality: Option<i32>) -> Result<Vec<u8>, Error> {
        let rgb = self.to_mat_rgb()?;
        let mut bgr = Mat::default();
        imgproc::cvt_color(&rgb, &mut bgr, imgproc::COLOR_RGB2BGR, 0)?;
        let mut params = Vector::<i32>::new();
        if let Some(q) = quality {
            params.push(imgcodecs::IMWRITE_JPEG_QUALITY);
            params.push(q);
        }
        let mut buf = Vector::<u8>::new();
        imgcodecs::imencode(ext, &bgr, &mut buf, &params)?;
        Ok(buf.to_vec())
    }

    /// Resized copy (area interpolation when shrinking, linear when enlarging).
    pub fn resized(&self, width: usize, height: usize) -> Result<Self, Error> {
        if width == self.width && height == self.height {
            return Ok(self.clone());
        }
        self.view().resized(width, height)
    }
}

/// An 8-bit interleaved RGB image borrowed from elsewhere (a frame in shared memory, a render),
/// read in place: the extractors and global descriptors take this, so a stage never copies its
/// input frame out first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RgbView<'a> {
    pub width: usize,
    pub height: usize,
    pub data: &'a [u8],
}

impl<'a> RgbView<'a> {
    /// Borrows interleaved RGB bytes; checks the length.
    pub fn new(width: usize, height: usize, data: &'a [u8]) -> Result<Self, Error> {
        check_rgb_len(width, height, data.len())?;
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// A continuous 8UC3 matrix in RGB order (copied).
    pub fn to_mat_rgb(&self) -> Result<Mat, Error> {
        let flat = Mat::from_slice(self.data)?;
        Ok(flat.reshape(3, self.height as i32)?.try_clone()?)
    }

    /// An 8UC1 grey matrix (converted straight from the borrowed bytes).
    pub fn to_gray(&self) -> Result<Mat, Error> {
        // A matrix header over the borrowed bytes (no copy), converted from there.
        let flat = Mat::from_slice(self.data)?;
        let rgb = flat.reshape(3, self.height as i32)?;
        let mut g = Mat::default();
        imgproc::cvt_color(&rgb, &mut g, imgproc::COLOR_RGB2GRAY, 0)?;
        Ok(g)
    }

    /// Resized copy (area interpolation when shrinking, linear when enlarging).
    pub fn resized(&self, width: usize, height: usize) -> Result<RgbImage, Error> {
        if width == self.width && height == self.height {
            return RgbImage::new(width, height, self.data.to_vec());
        }
        let flat = Mat::from_slice(self.data)?;
        let src = flat.reshape(3, self.height as i32)?;
        let mut dst = Mat::default();
        let interp = if width < self.width {
            imgproc::INTER_AREA
        } else {
            imgproc::INTER_LINEAR
        };
        imgproc::resize(
            &src,
            &mut dst,
            Size::new(width as i32, height as i32),
            0.0,
            0.0,
            interp,
        )?;
        RgbImage::new(width, height, dst.data_bytes()?.to_vec())
    }
}

/// A JPEG (starts with SOI) without the end-of-image marker of its first image: the file was cut.
/// The segments before the scan are skipped by their lengths (an EXIF thumbnail has its own end
/// marker there); in the scan data a 0xFF byte is always stuffed, so 0xFF 0xD9 after the start of
/// scan can only be the marker. Data after the image (motion photos, MPF previews) does not matter.
/// Structures this does not follow are left to the decoder.
fn jpeg_is_truncated(b: &[u8]) -> bool {
    if !b.starts_with(&[0xFF, 0xD8]) {
        return false;
    }
    let mut i = 2;
    loop {
        if i + 4 > b.len() {
            return true; // cut inside the headers
        }
        if b[i] != 0xFF {
            return false;
        }
        let m = b[i + 1];
        if m == 0xFF {
            i += 1; // fill byte
            continue;
        }
        if m == 0x01 || m == 0xD8 || (0xD0..=0xD7).contains(&m) {
            i += 2; // markers without a length
            continue;
        }
        if m == 0xD9 {
            return false;
        }
        let len = u16::from_be_bytes([b[i + 2], b[i + 3]]) as usize;
        if m == 0xDA {
            let scan = (i + 2 + len).min(b.len());
            return !b[scan..].windows(2).any(|w| w == [0xFF, 0xD9]);
        }
        i += 2 + len;
    }
}
