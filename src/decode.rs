//! Uploaded bytes to an image: JPEG or PNG only, bounded before any pixel is decoded (decompression bombs),
//! EXIF orientation applied so that the image is as a viewer shows it. The intrinsics a client sends refer to
//! that oriented image.
//!
//! What bounds the work of one decode (issue 18), all checked before the decoder inflates anything:
//! - the pixel count and the aspect ratio, from the header: the resize to the network's input allocates
//!   `width x input height x 16` bytes, so a 40 000 000 x 1 PNG (39 kB, within the pixel cap) asked for tens of
//!   gigabytes and aborted the process;
//! - PNG chunks the pipeline does not use are dropped before the decoder sees them: it inflates compressed
//!   ancillary chunks (iCCP colour profiles, zTXt and iTXt text) while it reads the header, before any limit set
//!   on it applies, so a 0.5 MB file whose profile inflates to 500 MB cost 500 MB per request;
//! - the decoder's allocation limit is given to the reader before the decoder is made.

use std::borrow::Cow;
use std::io::Cursor;

use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader, Limits};

use crate::Error;

/// Bounds on an uploaded image, checked from its header.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecodeLimits {
    /// Largest decoded image, in pixels (width x height after EXIF orientation). Default 40 000 000.
    pub max_pixels: u64,
    /// Largest ratio of the longer side to the shorter one. Default 4 (phones shoot 4:3 to 20:9, 2.2).
    pub max_aspect_ratio: f64,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        Self { max_pixels: 40_000_000, max_aspect_ratio: 4.0 }
    }
}

impl DecodeLimits {
    /// No bound (offline tools reading trusted files).
    pub const UNBOUNDED: Self = Self { max_pixels: u64::MAX, max_aspect_ratio: f64::INFINITY };

    /// Checks an image's dimensions against the limits.
    pub fn check(&self, width: u32, height: u32) -> Result<(), Error> {
        if width == 0 || height == 0 {
            return Err(Error::InvalidImage(format!("the image is {width}x{height}")));
        }
        if u64::from(width) * u64::from(height) > self.max_pixels {
            return Err(Error::ImageTooLarge { width, height, max_pixels: self.max_pixels });
        }
        let aspect_ratio = f64::from(width.max(height)) / f64::from(width.min(height));
        if aspect_ratio > self.max_aspect_ratio {
            return Err(Error::ImageShape { width, height, max_aspect_ratio: self.max_aspect_ratio });
        }
        Ok(())
    }
}

/// Whether an end-of-image marker (FF D9) follows the first start-of-scan (FF DA). Entropy-coded data cannot
/// hold FF D9 (an FF there is stuffed with 00 or starts a restart marker FF D0-D7), so its absence means the
/// file was cut. The JPEG decoder itself fills a cut image with grey and reports success.
fn jpeg_has_end_marker(bytes: &[u8]) -> bool {
    let Some(scan) = bytes.windows(2).position(|w| w == [0xFF, 0xDA]) else { return false };
    bytes[scan..].windows(2).any(|w| w == [0xFF, 0xD9])
}

/// The PNG chunks the pipeline uses: the image data and what decoding it needs, and eXIf (orientation,
/// uncompressed). Everything else (colour profiles, gamma, text, animation frames) changes nothing in the grey
/// network input.
const PNG_KEPT_CHUNKS: [&[u8; 4]; 6] = [b"IHDR", b"PLTE", b"tRNS", b"IDAT", b"IEND", b"eXIf"];
const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];

/// `bytes` (a PNG) with every chunk outside [`PNG_KEPT_CHUNKS`] removed; chunk CRCs cover only their own chunk,
/// so the rest stays valid. Borrowed when nothing is removed. A chunk that runs past the end is left for the
/// decoder to report as truncated.
fn png_used_chunks(bytes: &[u8]) -> Cow<'_, [u8]> {
    let mut kept: Option<Vec<u8>> = None;
    let mut at = PNG_SIGNATURE.len();
    while at + 8 <= bytes.len() {
        let length = u32::from_be_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]) as usize;
        let kind = &bytes[at + 4..at + 8];
        // Length, type, data, CRC.
        let end = at.saturating_add(12).saturating_add(length).min(bytes.len());
        let keep = PNG_KEPT_CHUNKS.iter().any(|k| k.as_slice() == kind);
        match (&mut kept, keep) {
            (Some(out), true) => out.extend_from_slice(&bytes[at..end]),
            (None, false) => kept = Some(bytes[..at].to_vec()),
            _ => {}
        }
        if kind == b"IEND" {
            break;
        }
        at = end;
    }
    match kept {
        Some(mut out) => {
            if at < bytes.len() && bytes.get(at + 4..at + 8) != Some(b"IEND") {
                out.extend_from_slice(&bytes[at..]);
            }
            Cow::Owned(out)
        }
        None => Cow::Borrowed(bytes),
    }
}

/// Decodes `bytes` (JPEG or PNG) into an image within `limits`, EXIF orientation applied.
pub fn decode_image(bytes: &[u8], limits: &DecodeLimits) -> Result<DynamicImage, Error> {
    if bytes.is_empty() {
        return Err(Error::InvalidImage("the image is empty".into()));
    }
    let format = image::guess_format(bytes).ok();
    match format {
        Some(ImageFormat::Jpeg | ImageFormat::Png) => {}
        Some(other) => {
            return Err(Error::InvalidImage(format!("{other:?} is not supported; send JPEG or PNG")));
        }
        None => return Err(Error::InvalidImage("not a JPEG or PNG image".into())),
    }
    if format == Some(ImageFormat::Jpeg) && !jpeg_has_end_marker(bytes) {
        return Err(Error::InvalidImage(
            "the JPEG is truncated (no end-of-image marker after its scan)".into(),
        ));
    }
    let bytes = if format == Some(ImageFormat::Png) { png_used_chunks(bytes) } else { Cow::Borrowed(bytes) };
    // Decoders enforce an allocation cap from the start: 4 bytes per pixel (RGBA8) plus slack for their buffers.
    let mut decoder_limits = Limits::default();
    decoder_limits.max_alloc = Some(limits.max_pixels.saturating_mul(8));
    let mut reader =
        ImageReader::with_format(Cursor::new(bytes.as_ref()), format.unwrap_or(ImageFormat::Png));
    reader.limits(decoder_limits);
    let decoder = reader
        .into_decoder()
        .map_err(|e| Error::InvalidImage(format!("cannot read the image header: {e}")))?;
    let (width, height) = decoder.dimensions();
    limits.check(width, height)?;
    let mut decoder = decoder;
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

    fn pixels(max_pixels: u64) -> DecodeLimits {
        DecodeLimits { max_pixels, ..DecodeLimits::default() }
    }

    fn png(width: u32, height: u32) -> Vec<u8> {
        let mut bytes = Vec::new();
        GrayImage::from_pixel(width, height, Luma([7]))
            .write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
            .expect("encode");
        bytes
    }

    #[test]
    fn decodes_png_and_checks_pixels_before_decoding() {
        let image = decode_image(&png(40, 30), &pixels(1200)).expect("decodes");
        assert_eq!((image.width(), image.height()), (40, 30));
        let error = decode_image(&png(40, 30), &pixels(1199)).expect_err("over the limit");
        assert_eq!(error.code(), "image_too_large");
    }

    #[test]
    fn rejects_empty_truncated_and_foreign_bytes() {
        let bytes = png(40, 30);
        for (name, input) in
            [("empty", &[][..]), ("truncated", &bytes[..bytes.len() / 2]), ("text", b"hello world")]
        {
            let error = decode_image(input, &pixels(1 << 20)).expect_err(name);
            assert_eq!(error.code(), "invalid_image", "{name}");
        }
        let gif = b"GIF89a\x01\x00\x01\x00\x00\x00\x00;";
        assert!(decode_image(gif, &pixels(1 << 20)).expect_err("gif").to_string().contains("not supported"));
    }

    /// Regression: the JPEG decoder filled a cut file with grey and reported success, so a truncated upload
    /// was localized instead of refused.
    #[test]
    fn truncated_jpeg_is_refused_not_filled_with_grey() {
        let mut jpeg = Vec::new();
        GrayImage::from_fn(64, 48, |x, y| Luma([(x * 4 + y) as u8]))
            .write_to(&mut Cursor::new(&mut jpeg), ImageFormat::Jpeg)
            .expect("encode");
        assert!(decode_image(&jpeg, &pixels(1 << 20)).is_ok());
        let error = decode_image(&jpeg[..jpeg.len() * 2 / 3], &pixels(1 << 20)).expect_err("truncated");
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
        let image = decode_image(&with_exif, &pixels(1 << 20)).expect("decodes");
        assert_eq!((image.width(), image.height()), (48, 64), "rotated to display orientation");
    }

    /// A PNG chunk: length, type, data, CRC-32 of type and data.
    fn chunk(kind: &[u8; 4], data: &[u8]) -> Vec<u8> {
        let mut crc = flate2::Crc::new();
        crc.update(kind);
        crc.update(data);
        let mut out = (data.len() as u32).to_be_bytes().to_vec();
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        out.extend_from_slice(&crc.sum().to_be_bytes());
        out
    }

    /// `png` with `extra` inserted right after IHDR (signature 8 bytes + IHDR chunk 25 bytes).
    fn with_chunk_after_header(png: &[u8], extra: &[u8]) -> Vec<u8> {
        [&png[..33], extra, &png[33..]].concat()
    }

    /// An iCCP chunk whose zlib stream inflates to `inflated_bytes` zero bytes.
    fn iccp_bomb(inflated_bytes: usize) -> Vec<u8> {
        use std::io::Write;
        let mut zlib = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::best());
        let zeros = vec![0u8; 1 << 20];
        for _ in 0..inflated_bytes.div_ceil(zeros.len()) {
            zlib.write_all(&zeros).expect("compress");
        }
        let mut data = b"bomb\0\0".to_vec(); // profile name, separator, compression method 0 (zlib)
        data.extend(zlib.finish().expect("compress"));
        chunk(b"iCCP", &data)
    }

    /// Regression (issue 18): a 40 000 000 x 1 PNG of 39 kB passed the pixel cap and aborted the process in the
    /// resize (width x input height x 16 bytes). It is refused from its header.
    #[test]
    fn png_of_40_megapixels_in_one_row_is_refused_from_its_header() {
        let mut bytes = Vec::new();
        let mut encoder = png::Encoder::new(&mut bytes, 40_000_000, 1);
        encoder.set_color(png::ColorType::Grayscale);
        encoder.set_compression(png::Compression::High);
        let mut writer = encoder.write_header().expect("header");
        writer.write_image_data(&vec![0u8; 40_000_000]).expect("data");
        writer.finish().expect("finish");
        assert!(bytes.len() < 100_000, "{} bytes", bytes.len());
        let error = decode_image(&bytes, &DecodeLimits::default()).expect_err("refused");
        assert_eq!(error.code(), "unsupported_image_shape", "{error}");
        assert!(error.to_string().contains("40000000x1"), "{error}");
        // Within the ratio, the pixel cap still holds; a 4:1 image is served.
        assert!(decode_image(&png(400, 100), &DecodeLimits::default()).is_ok());
        assert_eq!(
            decode_image(&png(401, 100), &DecodeLimits::default()).expect_err("4.01").code(),
            "unsupported_image_shape"
        );
    }

    /// Regression (issue 18): an iCCP profile was inflated while the decoder read the header, before its limits
    /// applied. Chunks the pipeline does not use are dropped before the decoder sees them.
    #[test]
    fn iccp_decompression_bomb_is_dropped_before_it_is_inflated() {
        let plain = png(40, 30);
        let bomb = with_chunk_after_header(&plain, &iccp_bomb(64 << 20));
        assert!(bomb.len() < 200_000, "{} bytes", bomb.len());
        let used = png_used_chunks(&bomb);
        assert_eq!(used.as_ref(), plain.as_slice(), "the iCCP chunk is removed, the rest kept byte for byte");
        let image = decode_image(&bomb, &DecodeLimits::default()).expect("decodes without the profile");
        assert_eq!((image.width(), image.height()), (40, 30));
        assert!(matches!(png_used_chunks(&plain), Cow::Borrowed(_)), "nothing to drop: no copy");
        let text = with_chunk_after_header(&plain, &chunk(b"tEXt", b"Comment\0hello"));
        assert_eq!(png_used_chunks(&text).as_ref(), plain.as_slice());
    }
}
