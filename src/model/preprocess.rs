//! Photo to network input, as the trainer does it (training/src/ascore_train/data.py `read_gray_image`):
//! grayscale with PIL's ITU-R 601-2 integer luma, bilinear (triangle, antialiased) resize to the contract's
//! fixed size, `x/255*2-1`. The intrinsics follow the resize: K scaled by (new width / old width, new height /
//! old height), as the trainer's `Intrinsics.resized`.

use std::borrow::Cow;

use image::{DynamicImage, GrayImage, imageops::FilterType};

use super::Contract;
use crate::Error;
use crate::geometry::Camera;

/// The network input for one photo and the intrinsics of that input.
#[derive(Debug, Clone)]
pub struct ModelInput {
    /// `1 x 1 x height x width` values, row-major.
    pub image_b1hw: Vec<f32>,
    /// Intrinsics of the resized input image (the photo's, scaled).
    pub camera: Camera,
}

/// PIL's `convert("L")`: L = (19595 R + 38470 G + 7471 B + 2^15) >> 16, i.e. 0.299 R + 0.587 G + 0.114 B
/// rounded (Pillow, libImaging/Convert.c). The image crate's own `to_luma8` uses Rec. 709 weights instead.
/// A grayscale input is used as it is; an RGB8 one is read in place; other formats convert to RGB8 first.
fn luma_601(image: &DynamicImage) -> Cow<'_, GrayImage> {
    let converted;
    let rgb = match image {
        DynamicImage::ImageLuma8(gray) => return Cow::Borrowed(gray),
        DynamicImage::ImageRgb8(rgb) => rgb,
        other => {
            converted = other.to_rgb8();
            &converted
        }
    };
    let (width, height) = rgb.dimensions();
    let luma = rgb
        .pixels()
        .map(|p| {
            let [r, g, b] = p.0.map(u32::from);
            // At most (19595 + 38470 + 7471) * 255 + 2^15 < 2^24, so the shifted value fits a u8.
            ((19595 * r + 38470 * g + 7471 * b + 0x8000) >> 16) as u8
        })
        .collect();
    Cow::Owned(
        GrayImage::from_raw(width, height, luma).unwrap_or_else(|| unreachable!("one luma value per pixel")),
    )
}

/// Converts `image` (already EXIF-oriented) with intrinsics `camera` (of that image) to the model's input.
pub fn preprocess(image: &DynamicImage, camera: &Camera, contract: &Contract) -> Result<ModelInput, Error> {
    let (width, height) = (contract.input.width as u32, contract.input.height as u32);
    let gray = luma_601(image);
    let (source_width, source_height) = gray.dimensions();
    let resized = if (source_width, source_height) == (width, height) {
        gray
    } else {
        Cow::Owned(image::imageops::resize(gray.as_ref(), width, height, FilterType::Triangle))
    };
    let image_b1hw = resized.as_raw().iter().map(|&v| f32::from(v) / 255.0 * 2.0 - 1.0).collect();
    let camera = camera
        .scaled(f64::from(width) / f64::from(source_width), f64::from(height) / f64::from(source_height))?;
    Ok(ModelInput { image_b1hw, camera })
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{Rgb, RgbImage};

    #[test]
    fn luma_matches_pillow() {
        // Values from Pillow 13: Image.new("RGB", (1, 1), c).convert("L").getpixel((0, 0)).
        let cases = [
            ([255, 0, 0], 76),
            ([0, 255, 0], 150),
            ([0, 0, 255], 29),
            ([255, 255, 255], 255),
            ([12, 200, 99], 132),
        ];
        for (rgb, expected) in cases {
            let image = DynamicImage::ImageRgb8(RgbImage::from_pixel(1, 1, Rgb(rgb)));
            assert_eq!(luma_601(&image).get_pixel(0, 0).0[0], expected, "{rgb:?}");
        }
    }
}
