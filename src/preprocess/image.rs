//! Camera images -> pixel tensors: decode JPEG/PNG or take raw RGB8, stretch-resize to the model's size,
//! map to [-1, 1].

use std::io::Cursor;

use candle_core::{Device, Tensor};
use image::{ImageReader, Limits, RgbImage};

/// Largest side accepted, so a hostile header cannot make the decoder allocate gigabytes.
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// One camera's image as a robot sends it.
#[derive(Debug, Clone, Copy)]
pub enum ImageData<'a> {
    /// JPEG or PNG bytes.
    Encoded(&'a [u8]),
    /// Row-major H x W x 3.
    Raw { height: u32, width: u32, rgb8: &'a [u8] },
}

/// Decodes `data` and returns [3, size, size] f32 pixels in [-1, 1].
pub fn to_pixels(data: ImageData<'_>, size: usize) -> Result<Tensor, String> {
    let image = match data {
        ImageData::Encoded(bytes) => decode(bytes)?,
        ImageData::Raw { height, width, rgb8 } => {
            if height == 0 || width == 0 || height > MAX_IMAGE_SIDE || width > MAX_IMAGE_SIDE {
                return Err(format!("raw image is {height}x{width}; each side must be in 1..={MAX_IMAGE_SIDE}"));
            }
            let expected = height as usize * width as usize * 3;
            if rgb8.len() != expected {
                return Err(format!(
                    "raw image is {height}x{width}x3 = {expected} bytes, but rgb8 holds {}",
                    rgb8.len()
                ));
            }
            RgbImage::from_raw(width, height, rgb8.to_vec()).expect("length checked above")
        }
    };
    let resized = resize_bilinear(&image, size);
    let pixels: Vec<f32> = resized.iter().map(|&v| v / 255.0 * 2.0 - 1.0).collect();
    Tensor::from_vec(pixels, (3, size, size), &Device::Cpu).map_err(|e| e.to_string())
}

fn decode(bytes: &[u8]) -> Result<RgbImage, String> {
    let mut reader = ImageReader::new(Cursor::new(bytes)).with_guessed_format().map_err(|e| e.to_string())?;
    match reader.format() {
        Some(image::ImageFormat::Png | image::ImageFormat::Jpeg) => {}
        Some(other) => return Err(format!("{other:?} images are not accepted; send JPEG, PNG or raw RGB8")),
        None => return Err("unrecognised image header; send JPEG, PNG or raw RGB8".into()),
    }
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    reader.limits(limits);
    Ok(reader.decode().map_err(|e| format!("cannot decode: {e}"))?.to_rgb8())
}

/// Bilinear stretch-resize to `size` x `size` with half-pixel centres and no antialiasing, i.e.
/// `tf.image.resize(..., "bilinear")` as used to build SeeQ's training data (and torch's
/// `interpolate(mode="bilinear", align_corners=False)`). Written out because image crates antialias when
/// downscaling, which the reference does not. Returns CHW f32 values in [0, 255].
pub fn resize_bilinear(image: &RgbImage, size: usize) -> Vec<f32> {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let src = image.as_raw();
    let taps = |in_len: usize| -> Vec<(usize, usize, f32)> {
        let scale = in_len as f32 / size as f32;
        (0..size)
            .map(|o| {
                let s = ((o as f32 + 0.5) * scale - 0.5).max(0.0);
                let i0 = (s.floor() as usize).min(in_len - 1);
                let i1 = (i0 + 1).min(in_len - 1);
                (i0, i1, s - i0 as f32)
            })
            .collect()
    };
    let (xs, ys) = (taps(w), taps(h));
    let mut out = vec![0f32; 3 * size * size];
    for (oy, &(y0, y1, wy)) in ys.iter().enumerate() {
        for (ox, &(x0, x1, wx)) in xs.iter().enumerate() {
            for c in 0..3 {
                let at = |y: usize, x: usize| f32::from(src[(y * w + x) * 3 + c]);
                let top = at(y0, x0) + (at(y0, x1) - at(y0, x0)) * wx;
                let bottom = at(y1, x0) + (at(y1, x1) - at(y1, x0)) * wx;
                out[(c * size + oy) * size + ox] = top + (bottom - top) * wy;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_identity_and_maps_to_unit_range() {
        let img = RgbImage::from_fn(4, 4, |x, y| image::Rgb([(x * 60) as u8, (y * 60) as u8, 255]));
        let t = to_pixels(ImageData::Raw { height: 4, width: 4, rgb8: img.as_raw() }, 4).unwrap();
        let v: Vec<Vec<Vec<f32>>> = t.to_vec3().unwrap();
        assert_eq!(v[0][0][3], 180.0 / 255.0 * 2.0 - 1.0);
        assert_eq!(v[1][2][0], 120.0 / 255.0 * 2.0 - 1.0);
        assert_eq!(v[2][1][1], 1.0);
    }

    #[test]
    fn raw_size_mismatch_is_an_error() {
        let err = to_pixels(ImageData::Raw { height: 2, width: 2, rgb8: &[0; 11] }, 4).unwrap_err();
        assert!(err.contains("12 bytes"), "{err}");
    }

    #[test]
    fn garbage_bytes_are_an_error() {
        assert!(to_pixels(ImageData::Encoded(b"definitely not a png"), 4).is_err());
    }

    #[test]
    fn png_round_trips() {
        let img = RgbImage::from_fn(3, 2, |x, y| image::Rgb([x as u8 * 80, y as u8 * 100, 7]));
        let mut png = Vec::new();
        img.write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        let a = to_pixels(ImageData::Encoded(&png), 5).unwrap();
        let b = to_pixels(ImageData::Raw { height: 2, width: 3, rgb8: img.as_raw() }, 5).unwrap();
        assert_eq!(a.to_vec3::<f32>().unwrap(), b.to_vec3::<f32>().unwrap());
    }
}
