//! Files the core reads itself: lat-long environment textures (OpenEXR and
//! Radiance RGBE). Kept apart from the stages, which never touch files.

use std::io::Read;
use std::path::Path;

use glam::Vec3;

use crate::types::EnvMap;

/// The formats [`read_latlong`] reads, as warnings name them.
pub const ENV_FORMATS: &str = "OpenEXR (.exr) and Radiance RGBE (.hdr)";

/// Reads a lat-long environment map: OpenEXR (its first RGB(A) layer) or
/// Radiance RGBE (`.hdr`, `.pic`), told apart by the file's first bytes (not
/// its extension).
///
/// # Errors
/// The file is missing, in neither format (the message names the formats
/// read), cannot be decoded, or holds a non-finite or negative texel (named
/// by its pixel position).
pub fn read_latlong(path: &Path) -> Result<EnvMap, String> {
    let mut head = [0u8; 10];
    let n = std::fs::File::open(path)
        .and_then(|mut f| {
            let mut n = 0;
            while n < head.len() {
                match f.read(&mut head[n..])? {
                    0 => break,
                    k => n += k,
                }
            }
            Ok(n)
        })
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let head = &head[..n];
    let map = if head.starts_with(&[0x76, 0x2f, 0x31, 0x01]) {
        read_exr(path)?
    } else if head.starts_with(b"#?") {
        read_hdr(path)?
    } else {
        return Err(format!("{}: neither an OpenEXR nor a Radiance RGBE file (hairgi reads {ENV_FORMATS})", path.display()));
    };
    check(path, map)
}

/// Reads the first RGB(A) layer of an OpenEXR file as a lat-long map.
///
/// # Errors
/// The file is missing, not an EXR, has no RGB channels, or holds a
/// non-finite or negative texel (named by its pixel position).
pub fn read_latlong_exr(path: &Path) -> Result<EnvMap, String> {
    check(path, read_exr(path)?)
}

fn read_exr(path: &Path) -> Result<EnvMap, String> {
    use exr::prelude::*;
    let image = read_first_rgba_layer_from_file(
        path,
        |resolution, _channels| EnvMap {
            width: resolution.width(),
            height: resolution.height(),
            texels: vec![Vec3::ZERO; resolution.width() * resolution.height()],
        },
        |map: &mut EnvMap, pos, (r, g, b, _a): (f32, f32, f32, f32)| {
            map.texels[pos.y() * map.width + pos.x()] = Vec3::new(r, g, b);
        },
    )
    .map_err(|e| format!("{}: OpenEXR: {e}", path.display()))?;
    Ok(image.layer_data.channel_data.pixels)
}

/// Radiance RGBE through the `image` crate's decoder (run-length encoded or
/// flat scanlines; the first row is the top of the image, as in OpenEXR).
fn read_hdr(path: &Path) -> Result<EnvMap, String> {
    use image::codecs::hdr::HdrDecoder;
    let file = std::fs::File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let decoder = HdrDecoder::new(std::io::BufReader::new(file)).map_err(|e| format!("{}: Radiance RGBE: {e}", path.display()))?;
    let image = image::DynamicImage::from_decoder(decoder).map_err(|e| format!("{}: Radiance RGBE: {e}", path.display()))?.into_rgb32f();
    let (width, height) = (image.width() as usize, image.height() as usize);
    let texels = image.pixels().map(|p| Vec3::new(p.0[0], p.0[1], p.0[2])).collect();
    Ok(EnvMap { width, height, texels })
}

fn check(path: &Path, map: EnvMap) -> Result<EnvMap, String> {
    if map.width == 0 || map.height == 0 {
        return Err(format!("{}: the image is empty", path.display()));
    }
    if let Some(i) = map.texels.iter().position(|t| !t.is_finite() || t.min_element() < 0.0) {
        return Err(format!(
            "{}: texel ({}, {}) is {:?}: an environment needs finite, non-negative values",
            path.display(),
            i % map.width,
            i / map.width,
            map.texels[i]
        ));
    }
    Ok(map)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_dir(tag: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("hairgi-io-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn round_trips_a_small_map() {
        use exr::prelude::*;
        let dir = temp_dir("exr");
        let path = dir.join("env.exr");
        write_rgba_file(&path, 4, 2, |x, y| (x as f32, y as f32, 0.5, 1.0)).unwrap();
        for map in [read_latlong_exr(&path).unwrap(), read_latlong(&path).unwrap()] {
            assert_eq!((map.width, map.height), (4, 2));
            assert_eq!(map.texels[4 + 3], Vec3::new(3.0, 1.0, 0.5)); // row 1, column 3
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn reads_radiance_rgbe_top_row_first() {
        use image::codecs::hdr::HdrEncoder;
        use image::Rgb;
        let dir = temp_dir("hdr");
        let (w, h) = (16usize, 8usize); // 16 wide: run-length encoded scanlines
        let pixels: Vec<Rgb<f32>> = (0..w * h).map(|i| Rgb([(i % w) as f32, (i / w) as f32, 0.25])).collect();
        let path = dir.join("sky.hdr");
        HdrEncoder::new(std::fs::File::create(&path).unwrap()).encode(&pixels, w, h).unwrap();
        // The extension does not matter: the first bytes do.
        let renamed = dir.join("sky.texture");
        std::fs::copy(&path, &renamed).unwrap();
        for p in [&path, &renamed] {
            let map = read_latlong(p).unwrap();
            assert_eq!((map.width, map.height), (w, h));
            // RGBE keeps 8 bits of mantissa: these small values are exact.
            assert_eq!(map.texels[0], Vec3::new(0.0, 0.0, 0.25));
            assert_eq!(map.texels[3 * w + 5], Vec3::new(5.0, 3.0, 0.25));
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn other_files_name_the_formats_read() {
        let dir = temp_dir("png");
        let path = dir.join("sky.png");
        std::fs::write(&path, b"\x89PNG\r\n\x1a\n....").unwrap();
        let e = read_latlong(&path).unwrap_err();
        assert!(e.contains("sky.png") && e.contains(".exr") && e.contains(".hdr"), "{e}");
        let bad = dir.join("bad.hdr");
        std::fs::write(&bad, b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 2 +X").unwrap();
        let e = read_latlong(&bad).unwrap_err();
        assert!(e.contains("bad.hdr") && e.contains("Radiance"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn missing_file_names_the_path() {
        for e in [read_latlong_exr(Path::new("/nonexistent/env.exr")).unwrap_err(), read_latlong(Path::new("/nonexistent/env.hdr")).unwrap_err()] {
            assert!(e.contains("/nonexistent/env."), "{e}");
        }
    }
}
