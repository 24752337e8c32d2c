//! Files the core reads itself: lat-long environment textures (OpenEXR).
//! Kept apart from the stages, which never touch files.

use std::path::Path;

use glam::Vec3;

use crate::types::EnvMap;

/// Reads the first RGB(A) layer of an OpenEXR file as a lat-long map.
///
/// # Errors
/// The file is missing, not an EXR, has no RGB channels, or holds a
/// non-finite or negative texel (named by its pixel position).
pub fn read_latlong_exr(path: &Path) -> Result<EnvMap, String> {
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
    .map_err(|e| format!("{}: {e}", path.display()))?;
    let map = image.layer_data.channel_data.pixels;
    if let Some(i) = map.texels.iter().position(|t| !t.is_finite() || t.min_element() < 0.0) {
        return Err(format!(
            "{}: texel ({}, {}) is {:?}: an environment needs finite, non-negative values",
            path.display(),
            i % map.width,
            i / map.width,
            map.texels[i]
        ));
    }
    if map.width == 0 || map.height == 0 {
        return Err(format!("{}: the image is empty", path.display()));
    }
    Ok(map)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_a_small_map() {
        use exr::prelude::*;
        let dir = std::env::temp_dir().join(format!("hairgi-io-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("env.exr");
        write_rgba_file(&path, 4, 2, |x, y| (x as f32, y as f32, 0.5, 1.0)).unwrap();
        let map = read_latlong_exr(&path).unwrap();
        assert_eq!((map.width, map.height), (4, 2));
        assert_eq!(map.texels[4 + 3], Vec3::new(3.0, 1.0, 0.5)); // row 1, column 3
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn missing_file_names_the_path() {
        let e = read_latlong_exr(Path::new("/nonexistent/env.exr")).unwrap_err();
        assert!(e.contains("/nonexistent/env.exr"), "{e}");
    }
}
