//! Uploaded bytes to an image: JPEG or PNG only, the pixel count checked from the header before any pixel is
//! decoded (decompression bombs), EXIF orientation applied so that the image is as a viewer shows it. The
//! intrinsics a client sends refer to that oriented image.

use std::io::Cursor;

use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader, Limits};

use crate::Error;

/// Whether an end-of-image marker (FF D9) follows the first start-of-scan (FF DA). Entropy-coded data cannot
/// hold FF D9 (an FF there is stuffed with 00 or starts a restart marker FF D0-D7), so its absence means the
/// file was cut. The JPEG decoder itself fills a cut image with grey and reports success.
fn jpeg_has_end_marker(bytes: &[u8]) -> bool {
    let Some(scan) = bytes.windows(2).position(|w| w == [0xFF, 0xDA]) else { return false };
    bytes[scan..].windows(2).any(|w| w == [0xFF, 0xD9])
}

/// Decodes `bytes` (JPEG or PNG) into an image of at most `max_pixels` pixels, EXIF orientation applied.
pub fn decode_image(bytes: &[u8], max_pixels: u64) -> Result<DynamicImage, Error> {
    if bytes.is_empty() {
        return Err(Error::InvalidImage("the image is empty".into()));
    }
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Error::InvalidImage(format!("cannot read the image header: {e}")))?;
    match reader.format() {
        Some(ImageFormat::Jpeg | ImageFormat::Png) => {}
        Some(other) => {
            return Err(Error::InvalidImage(format!("{other:?} is not supported; send JPEG or PNG")));
        }
        None => return Err(Error::InvalidImage("not a JPEG or PNG image".into())),
    }
    if reader.format() == Some(ImageFormat::Jpeg) && !jpeg_has_end_marker(bytes) {
        return Err(Error::InvalidImage(
            "the JPEG is truncated (no end-of-image marker after its scan)".into(),
        ));
    }
    let mut decoder = reader
        .into_decoder()
        .map_err(|e| Error::InvalidImage(format!("cannot read the image header: {e}")))?;
    let (width, height) = decoder.dimensions();
    if u64::from(width) * u64::from(height) > max_pixels {
        return Err(Error::ImageTooLarge { width, height, max_pixels });
    }
    if width == 0 || height == 0 {
        return Err(Error::InvalidImage(format!("the image is {width}x{height}")));
    }
    // Decoders also enforce an allocation cap: 4 bytes per pixel (RGBA8) plus slack for their buffers.
    let mut limits = Limits::default();
    limits.max_alloc = Some(max_pixels.saturating_mul(8));
    decoder.set_limits(limits).map_err(|e| Error::InvalidImage(format!("image exceeds limits: {e}")))?;
    let orientation =
        decoder.orientation().map_err(|e| Error::InvalidImage(format!("bad EXIF orientation: {e}")))?;
    let mut image = DynamicImage::from_decoder(decoder).map_err(|e| Error::InvalidImage(e.to_string()))?;
    image.apply_orientation(orientation);
    Ok(image)
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{GrayImage, Luma};

    fn png(width: u32, height: u32) -> Vec<u8> {
        let mut bytes = Vec::new();
        GrayImage::from_pixel(width, height, Luma([7]))
            .write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
            .expect("encode");
        bytes
    }

    #[test]
    fn decodes_png_and_checks_pixels_before_decoding() {
        let image = decode_image(&png(40, 30), 1200).expect("decodes");
        assert_eq!((image.width(), image.height()), (40, 30));
        let error = decode_image(&png(40, 30), 1199).expect_err("over the limit");
        assert_eq!(error.code(), "image_too_large");
    }

    #[test]
    fn rejects_empty_truncated_and_foreign_bytes() {
        let bytes = png(40, 30);
        for (name, input) in
            [("empty", &[][..]), ("truncated", &bytes[..bytes.len() / 2]), ("text", b"hello world")]
        {
            let error = decode_image(input, 1 << 20).expect_err(name);
            assert_eq!(error.code(), "invalid_image", "{name}");
        }
        let gif = b"GIF89a\x01\x00\x01\x00\x00\x00\x00;";
        assert!(decode_image(gif, 1 << 20).expect_err("gif").to_string().contains("not supported"));
    }

    /// Regression: the JPEG decoder filled a cut file with grey and reported success, so a truncated upload
    /// was localized instead of refused.
    #[test]
    fn truncated_jpeg_is_refused_not_filled_with_grey() {
        let mut jpeg = Vec::new();
        GrayImage::from_fn(64, 48, |x, y| Luma([(x * 4 + y) as u8]))
            .write_to(&mut Cursor::new(&mut jpeg), ImageFormat::Jpeg)
            .expect("encode");
        assert!(decode_image(&jpeg, 1 << 20).is_ok());
        let error = decode_image(&jpeg[..jpeg.len() * 2 / 3], 1 << 20).expect_err("truncated");
        assert!(error.to_string().contains("truncated"), "{error}");
    }

    #[test]
    fn exif_orientation_is_applied() {
        let mut jpeg = Vec::new();
        GrayImage::from_pixel(64, 48, Luma([100]))
            .write_to(&mut Cursor::new(&mut jpeg), ImageFormat::Jpeg)
            .expect("encode");
        // APP1 "Exif" with a big-endian TIFF header and one IFD entry: Orientation (0x0112), SHORT, 6 (rotate
        // 90 degrees clockwise to display).
        let tiff: [u8; 26] =
            [b'M', b'M', 0, 42, 0, 0, 0, 8, 0, 1, 0x01, 0x12, 0, 3, 0, 0, 0, 1, 0, 6, 0, 0, 0, 0, 0, 0];
        let mut app1 = vec![0xFF, 0xE1, 0, (2 + 6 + tiff.len()) as u8];
        app1.extend_from_slice(b"Exif\0\0");
        app1.extend_from_slice(&tiff);
        let with_exif: Vec<u8> = jpeg[..2].iter().chain(&app1).chain(&jpeg[2..]).copied().collect();
        let image = decode_image(&with_exif, 1 << 20).expect("decodes");
        assert_eq!((image.width(), image.height()), (48, 64), "rotated to display orientation");
    }
}
