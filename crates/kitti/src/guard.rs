//! Output guards: no command writes into the dataset's own folders or over one of its inputs.
//!
//! Paths are compared after resolving symlinks and `..` (`canonicalize`); an output that does not
//! exist yet is resolved through its nearest existing ancestor, the rest taken as written (a
//! component that does not exist cannot be a symlink).

use crate::{Error, Result};
use std::path::{Component, Path, PathBuf};

/// Refuse an output folder that
/// * is the dataset root `data_root` itself, or is (or is inside) its `training/`, `testing/` or
///   `ImageSets/` (velodyne, image_2, image_3, calib, label_2, ... all live there); when
///   `data_root` holds neither `training/` nor `testing/` it is a split folder itself and its
///   whole tree is refused;
/// * is, is inside or contains one of `inputs` (files or folders): a run would overwrite or mix
///   with what it reads, and a later run could read its own output as input.
///
/// A folder elsewhere under the dataset root (`ROOT/results/`) is allowed.
pub fn guard_output_dir(out: &Path, data_root: Option<&Path>, inputs: &[&Path]) -> Result<()> {
    let o = resolve(out);
    check_dataset(out, &o, data_root)?;
    for input in inputs {
        let i = resolve(input);
        if o == i {
            return Err(Error::file(out, format!("is the input {}: refusing to overwrite an input", input.display())));
        }
        if o.starts_with(&i) {
            return Err(Error::file(out, format!("is inside the input {}: refusing to write among the inputs", input.display())));
        }
        if i.starts_with(&o) {
            return Err(Error::file(out, format!("contains the input {}: refusing to write over the inputs", input.display())));
        }
    }
    Ok(())
}

/// Refuse an output file that is one of `inputs`, lies inside an input folder, or lies in one of
/// the dataset's folders (as [`guard_output_dir`] for its parent folder). A folder that holds the
/// file may contain inputs elsewhere (`--json ap.json` beside `KITTI/`).
pub fn guard_output_file(out: &Path, data_root: Option<&Path>, inputs: &[&Path]) -> Result<()> {
    let f = resolve(out);
    let parent = f.parent().map(Path::to_path_buf).unwrap_or_else(|| f.clone());
    check_dataset(out, &parent, data_root)?;
    for input in inputs {
        let i = resolve(input);
        if f == i {
            return Err(Error::file(out, format!("is the input {}: refusing to overwrite an input", input.display())));
        }
        if f.starts_with(&i) {
            return Err(Error::file(out, format!("is inside the input {}: refusing to write among the inputs", input.display())));
        }
    }
    Ok(())
}

/// `dir` (resolved) must not be the dataset root nor inside its own folders.
fn check_dataset(out: &Path, dir: &Path, data_root: Option<&Path>) -> Result<()> {
    let Some(root) = data_root else { return Ok(()) };
    let r = resolve(root);
    let splits: Vec<PathBuf> = ["training", "testing"].iter().map(|s| r.join(s)).filter(|p| p.is_dir()).collect();
    let refuse = |what: &Path| {
        Err(Error::file(out, format!("is inside the dataset folder {}: refusing to write into the dataset", what.display())))
    };
    if splits.is_empty() {
        // `data_root` is a split folder (velodyne/, calib/, ... directly in it).
        return if dir.starts_with(&r) { refuse(&r) } else { Ok(()) };
    }
    if dir == r {
        return Err(Error::file(out, format!("is the dataset root {}: refusing to write into the dataset", r.display())));
    }
    for p in splits.iter().chain(std::iter::once(&r.join("ImageSets"))) {
        if dir.starts_with(p) {
            return refuse(p);
        }
    }
    Ok(())
}

/// The canonical form of `p`; for a path that does not exist (yet), its nearest existing ancestor's
/// canonical form followed by the remaining components, `.` dropped and `..` applied.
fn resolve(p: &Path) -> PathBuf {
    if let Ok(c) = p.canonicalize() {
        return c;
    }
    let p = if p.is_absolute() {
        p.to_path_buf()
    } else {
        std::env::current_dir().map(|d| d.join(p)).unwrap_or_else(|_| p.to_path_buf())
    };
    let mut base = p.as_path();
    let mut rest = Vec::new();
    let canon = loop {
        match base.canonicalize() {
            Ok(c) => break c,
            Err(_) => match (base.parent(), base.file_name()) {
                (Some(parent), Some(name)) => {
                    rest.push(Component::Normal(name));
                    base = parent;
                }
                // `..` as the last component, or the filesystem root: keep them lexically.
                (Some(parent), None) => {
                    rest.push(Component::ParentDir);
                    base = parent;
                }
                (None, _) => break base.to_path_buf(),
            },
        }
    };
    let mut out = canon;
    for c in rest.into_iter().rev() {
        match c {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A KITTI root with training/{calib,velodyne,label_2}, testing/calib, ImageSets, and inputs.
    fn layout() -> tempfile::TempDir {
        let d = tempfile::tempdir().unwrap();
        for sub in ["kitti/training/calib", "kitti/training/velodyne", "kitti/training/label_2", "kitti/testing/calib", "kitti/ImageSets", "lidar", "rgb"] {
            std::fs::create_dir_all(d.path().join(sub)).unwrap();
        }
        std::fs::write(d.path().join("dets2d.txt"), "").unwrap();
        d
    }

    fn msg(r: Result<()>) -> String {
        r.expect_err("must be refused").to_string()
    }

    #[test]
    fn dataset_folders_are_refused_existing_or_not() {
        let d = layout();
        let root = d.path().join("kitti");
        for out in [
            "kitti",
            "kitti/training",
            "kitti/training/label_2",
            "kitti/training/velodyne/new/deeper",
            "kitti/testing",
            "kitti/testing/calib",
            "kitti/ImageSets",
            "kitti/results/../training/calib",
            "lidar/../kitti/training/image_2",
        ] {
            let e = msg(guard_output_dir(&d.path().join(out), Some(&root), &[]));
            assert!(e.contains("refusing to write into the dataset") && e.contains(out), "{out}: {e}");
        }
        // Elsewhere under the root, beside it, or with no root given: allowed.
        for out in ["kitti/results", "kitti/results/fused", "fused", "kitti/trainingX"] {
            guard_output_dir(&d.path().join(out), Some(&root), &[]).unwrap_or_else(|e| panic!("{out}: {e}"));
        }
        guard_output_dir(&d.path().join("kitti/training/label_2"), None, &[]).unwrap();
    }

    #[test]
    fn a_split_folder_given_as_the_root_is_refused_whole() {
        let d = layout();
        let root = d.path().join("kitti/training");
        for out in ["kitti/training", "kitti/training/label_2", "kitti/training/fused"] {
            let e = msg(guard_output_dir(&d.path().join(out), Some(&root), &[]));
            assert!(e.contains("refusing to write into the dataset"), "{out}: {e}");
        }
        guard_output_dir(&d.path().join("kitti/fused"), Some(&root), &[]).unwrap();
    }

    #[test]
    fn inputs_are_never_output_folders_nor_inside_them() {
        let d = layout();
        let p = |s: &str| d.path().join(s);
        let (lidar, rgb, dets) = (p("lidar"), p("rgb"), p("dets2d.txt"));
        let inputs = [lidar.as_path(), rgb.as_path(), dets.as_path()];
        for (out, what) in [
            ("lidar", "is the input"),
            ("rgb/./", "is the input"),
            ("lidar/fused", "is inside the input"),
            ("rgb/a/../b", "is inside the input"),
            ("dets2d.txt", "is the input"),
            (".", "contains the input"),
        ] {
            let e = msg(guard_output_dir(&p(out), None, &inputs));
            assert!(e.contains(what), "{out}: {e}");
        }
        guard_output_dir(&p("fused"), None, &inputs).unwrap();
        guard_output_dir(&p("lidar2"), None, &inputs).unwrap();
    }

    #[cfg(unix)]
    #[test]
    fn symlinks_are_resolved() {
        let d = layout();
        let p = |s: &str| d.path().join(s);
        // A link to the label folder, and a link to an input; outputs through them are refused.
        std::os::unix::fs::symlink(p("kitti/training/label_2"), p("labels")).unwrap();
        std::os::unix::fs::symlink(p("lidar"), p("lidar_link")).unwrap();
        let e = msg(guard_output_dir(&p("labels/new"), Some(&p("kitti")), &[]));
        assert!(e.contains("refusing to write into the dataset"), "{e}");
        let lidar = p("lidar");
        let e = msg(guard_output_dir(&p("lidar_link"), None, &[lidar.as_path()]));
        assert!(e.contains("is the input"), "{e}");
        // The input given through the link, the output by its real name.
        let link = p("lidar_link");
        let e = msg(guard_output_dir(&p("lidar"), None, &[link.as_path()]));
        assert!(e.contains("is the input"), "{e}");
    }

    #[test]
    fn output_files() {
        let d = layout();
        let p = |s: &str| d.path().join(s);
        let (gt, pred, split) = (p("kitti/training/label_2"), p("lidar"), p("kitti/ImageSets/val.txt"));
        std::fs::write(&split, "1\n").unwrap();
        let inputs = [gt.as_path(), pred.as_path(), split.as_path()];
        // A file beside the folders that hold the inputs is fine.
        guard_output_file(&p("ap.json"), None, &inputs).unwrap();
        guard_output_file(&p("out/new/ap.json"), None, &inputs).unwrap();
        for (out, what) in [
            ("lidar/ap.json", "is inside the input"),
            ("kitti/training/label_2/000001.txt", "is inside the input"),
            ("kitti/ImageSets/val.txt", "is the input"),
            ("lidar/sub/../ap.json", "is inside the input"),
        ] {
            let e = msg(guard_output_file(&p(out), None, &inputs));
            assert!(e.contains(what), "{out}: {e}");
        }
        let e = msg(guard_output_file(&p("kitti/training/ap.json"), Some(&p("kitti")), &[]));
        assert!(e.contains("refusing to write into the dataset"), "{e}");
        let e = msg(guard_output_file(&p("kitti/ap.json"), Some(&p("kitti")), &[]));
        assert!(e.contains("is the dataset root"), "{e}");
        guard_output_file(&p("kitti/results/ap.json"), Some(&p("kitti")), &[]).unwrap();
    }
}
