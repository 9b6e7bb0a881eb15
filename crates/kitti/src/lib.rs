//! KITTI object dataset: reading and writing every file of the layout, the field-of-view and
//! range filters, and (in [`eval`]) the official devkit's evaluation.
//!
//! Camera-frame labels are converted to the LiDAR [`geometry::Box3d`] here and nowhere else.

mod error;
mod frame;
mod label;
mod points;
mod split;
mod calib;
mod det2d;
pub mod eval;

pub use calib::{parse_calib, read_calib};
pub use det2d::{read_det2d_lines, Det2dFrame};
pub use error::{Error, Result};
pub use frame::{read_image, read_image_size, Frame, KittiRoot};
pub use label::{
    format_objects, object_from_det3d, parse_objects, read_objects, write_objects_atomic, Object, ScoreColumn,
};
pub use points::{fov_filter, parse_points, range_filter, read_points, MAX_COORD, POINT_CLOUD_RANGE};
pub use split::{list_ids, read_split};

/// Write `contents` to `path` atomically: a temporary file in the same folder, then a rename, so a
/// reader never sees half a file and an interrupted run leaves the old file intact.
pub fn write_atomic(path: &std::path::Path, contents: &[u8]) -> Result<()> {
    use std::io::Write;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let res = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(contents)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    res.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::file(path, format!("cannot write: {e}"))
    })
}
