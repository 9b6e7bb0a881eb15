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
mod guard;
pub mod eval;

pub use calib::{parse_calib, read_calib};
pub use det2d::{parse_det2d_lines, read_det2d_lines, Det2dFrame};
pub use guard::{guard_output_dir, guard_output_file};
pub use error::{Error, Result};
pub use frame::{read_image, read_image_size, Frame, KittiRoot};
pub use label::{
    format_objects, object_from_det3d, parse_objects, read_objects, write_objects_atomic, Object, ScoreColumn,
};
pub use points::{fov_filter, parse_points, range_filter, read_points, MAX_COORD, POINT_CLOUD_RANGE};
pub use split::{list_ids, parse_split, read_split};

/// Write `contents` to `path` atomically: a temporary file in the same folder, then a rename, so a
/// reader never sees half a file and an interrupted run leaves the old file intact.
///
/// The temporary file has a random name and is created exclusively (`O_CREAT | O_EXCL`, retried on
/// a collision), so a file or symlink that someone placed at a name we might use is never opened,
/// followed or truncated. Its mode is 0666 less the umask, as `File::create` would give (tempfile's
/// default is 0600). The rename replaces a symlink at `path` itself rather than writing through it.
pub fn write_atomic(path: &std::path::Path, contents: &[u8]) -> Result<()> {
    use std::io::Write;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let prefix = format!(".{name}.");
    let mut builder = tempfile::Builder::new();
    builder.prefix(&prefix).suffix(".tmp");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    let res = (|| -> std::io::Result<()> {
        // Dropping the temporary file on any error below removes it.
        let mut tmp = builder.tempfile_in(dir)?;
        tmp.write_all(contents)?;
        tmp.as_file().sync_all()?;
        tmp.persist(path).map_err(|e| e.error)?;
        Ok(())
    })();
    res.map_err(|e| Error::file(path, format!("cannot write: {e}")))
}
